//! The OPC UA front-end for the loading robot's PLC (`opcua:` in the station file): one
//! `Bedscan` object with a `Measure(TruckType)` method, the state, the latest measurement's
//! figures (AnalogItems with EngineeringUnits mm and deg, source timestamp = when the
//! measurement was published), the scanner's and the calibration's health. The server is
//! async-opcua's; this file holds its config, the address space and the follower that keeps
//! the variables in step with the station.
//!
//! docs/robot-interface.md has the address space for integrators; [`nodes`] is the same
//! list in code, and the test below checks every node id in it against the document.
//!
//! Consistency: every update writes all the variables it changes in one call, under the
//! address space's write lock, and one Read request is answered under one read lock: a Read
//! of the whole result in one request never mixes two measurements.

use std::collections::BTreeMap;
use std::net::{SocketAddr, ToSocketAddrs};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use bedscan_pipeline::measurement::Measurement;
use opcua::crypto::SecurityPolicy;
use opcua::server::address_space::{AccessLevel, MethodBuilder, ObjectBuilder, VariableBuilder};
use opcua::server::diagnostics::NamespaceMetadata;
use opcua::server::node_manager::memory::{simple_node_manager, SimpleNodeManager};
use opcua::server::{
    ServerBuilder, ServerEndpoint, ServerHandle, ServerUserToken, ANONYMOUS_USER_TOKEN_ID,
};
use opcua::types::{
    Argument, DataTypeId, DataValue, DateTime, EUInformation, ExtensionObject, LocalizedText,
    MessageSecurityMode, NodeId, ObjectId, ObjectTypeId, QualifiedName, StatusCode, VariableTypeId,
    Variant,
};
use serde::Deserialize;

use crate::record::{MeasurementRecord, Status};
use crate::station::{Station, TriggerError};

/// The namespace of the `Bedscan` object's nodes. Its index is the server's to give: a
/// client looks it up in the server's NamespaceArray by this URI.
pub const NAMESPACE: &str = "urn:bedscan:station";

/// `opcua:` in the station file.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OpcuaConfig {
    /// `opc.tcp://HOST:PORT` (an optional path after it): the address the server listens on
    /// and the URL it gives clients in its endpoint descriptions.
    pub endpoint: String,
    /// Let clients in without credentials. Default false: a client must log in as one of
    /// `users` or `certificate_users`.
    #[serde(default)]
    pub anonymous: bool,
    /// User name -> where its password is (`password_file` or `password_env`); there is no
    /// default password.
    #[serde(default)]
    pub users: BTreeMap<String, UserConfig>,
    /// User name -> its X.509 certificate (DER or PEM file): the client signs with the
    /// certificate's private key to log in as that user.
    #[serde(default)]
    pub certificate_users: BTreeMap<String, String>,
    /// The endpoints offered: `none`, `basic256sha256-sign`, `basic256sha256-sign-encrypt`,
    /// `aes256sha256rsapss-sign-encrypt`. Default: `[basic256sha256-sign-encrypt]`.
    #[serde(default = "default_security")]
    pub security: Vec<SecurityChoice>,
    /// The library's PKI folder: `own/cert.der` and `private/private.pem` (the server's
    /// certificate and key, created self-signed at the first start when missing),
    /// `trusted/` (client certificates allowed to open a secure channel), `rejected/`
    /// (where an unknown client's certificate lands; move it to `trusted/` to allow it).
    /// Default `opcua-pki` beside the station file.
    #[serde(default = "default_pki_dir")]
    pub pki_dir: String,
    /// Trust every client certificate (commissioning only: anyone may then open a secure
    /// channel). Default false.
    #[serde(default)]
    pub trust_client_certs: bool,
}

/// Where a user's password is: exactly one of the two.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UserConfig {
    /// A file holding the password (one line; the trailing newline is not part of it).
    #[serde(default)]
    pub password_file: Option<String>,
    /// An environment variable holding the password.
    #[serde(default)]
    pub password_env: Option<String>,
}

/// An endpoint's security policy and mode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SecurityChoice {
    None,
    Basic256sha256Sign,
    Basic256sha256SignEncrypt,
    Aes256sha256rsapssSignEncrypt,
}

impl SecurityChoice {
    fn policy_mode(self) -> (SecurityPolicy, MessageSecurityMode) {
        match self {
            SecurityChoice::None => (SecurityPolicy::None, MessageSecurityMode::None),
            SecurityChoice::Basic256sha256Sign => {
                (SecurityPolicy::Basic256Sha256, MessageSecurityMode::Sign)
            }
            SecurityChoice::Basic256sha256SignEncrypt => (
                SecurityPolicy::Basic256Sha256,
                MessageSecurityMode::SignAndEncrypt,
            ),
            SecurityChoice::Aes256sha256rsapssSignEncrypt => (
                SecurityPolicy::Aes256Sha256RsaPss,
                MessageSecurityMode::SignAndEncrypt,
            ),
        }
    }

    fn id(self) -> &'static str {
        match self {
            SecurityChoice::None => "none",
            SecurityChoice::Basic256sha256Sign => "basic256sha256-sign",
            SecurityChoice::Basic256sha256SignEncrypt => "basic256sha256-sign-encrypt",
            SecurityChoice::Aes256sha256rsapssSignEncrypt => "aes256sha256rsapss-sign-encrypt",
        }
    }
}

fn default_security() -> Vec<SecurityChoice> {
    vec![SecurityChoice::Basic256sha256SignEncrypt]
}

fn default_pki_dir() -> String {
    "opcua-pki".into()
}

/// The checked `opcua:` block.
#[derive(Clone, Debug)]
pub struct OpcuaSettings {
    /// What the server binds.
    pub listen: SocketAddr,
    /// The endpoint URL's host, port and path, as given.
    pub host: String,
    pub port: u16,
    pub path: String,
    pub anonymous: bool,
    /// User name -> password (read from its file or variable when the file was loaded).
    pub users: BTreeMap<String, String>,
    /// User name -> certificate file.
    pub certificate_users: BTreeMap<String, PathBuf>,
    pub security: Vec<SecurityChoice>,
    pub pki_dir: PathBuf,
    pub trust_client_certs: bool,
}

impl OpcuaSettings {
    /// With `listener`'s port when the endpoint gave port 0 (a free port, for tests): the
    /// endpoint descriptions must name the port clients reach.
    pub fn bound_to(mut self, listener: &tokio::net::TcpListener) -> Self {
        if self.port == 0 {
            if let Ok(a) = listener.local_addr() {
                self.port = a.port();
            }
        }
        self
    }

    /// Who may log in, on which endpoints: `anonymous, 1 user, 0 certificate users;
    /// endpoints none, basic256sha256-sign-encrypt`.
    pub fn describe(&self) -> String {
        let endpoints: Vec<&str> = self.security.iter().map(|s| s.id()).collect();
        format!(
            "{}{} user{}, {} certificate user{}; endpoints {}",
            if self.anonymous { "anonymous, " } else { "" },
            self.users.len(),
            if self.users.len() == 1 { "" } else { "s" },
            self.certificate_users.len(),
            if self.certificate_users.len() == 1 {
                ""
            } else {
                "s"
            },
            endpoints.join(", ")
        )
    }

    /// The endpoint URL clients connect to.
    pub fn url(&self) -> String {
        format!("opc.tcp://{}:{}{}", self.host, self.port, self.path)
    }
}

/// Splits `opc.tcp://HOST:PORT[/PATH]`.
fn parse_endpoint(url: &str) -> Result<(String, u16, String), String> {
    let rest = url
        .strip_prefix("opc.tcp://")
        .ok_or("it must start with `opc.tcp://`")?;
    let (authority, path) = match rest.find('/') {
        Some(i) => (&rest[..i], &rest[i..]),
        None => (rest, "/"),
    };
    let (host, port) = authority
        .rsplit_once(':')
        .ok_or("it has no port: give `opc.tcp://HOST:PORT`, e.g. `opc.tcp://0.0.0.0:4840`")?;
    let port: u16 = port
        .parse()
        .map_err(|_| format!("`{port}` is not a port number"))?;
    let host = host.trim_start_matches('[').trim_end_matches(']');
    if host.is_empty() {
        return Err("it has no host".into());
    }
    Ok((host.to_string(), port, path.to_string()))
}

impl OpcuaConfig {
    /// Checks the block; relative paths are relative to `dir` (the station file's folder).
    /// Errors name the key.
    pub fn check(&self, dir: &Path) -> Result<OpcuaSettings, Vec<(String, String)>> {
        let resolve = |p: &str| {
            let p = Path::new(p);
            if p.is_absolute() {
                p.to_path_buf()
            } else {
                dir.join(p)
            }
        };
        let mut errors: Vec<(String, String)> = vec![];
        let endpoint = parse_endpoint(&self.endpoint).and_then(|(host, port, path)| {
            let listen = (host.as_str(), port)
                .to_socket_addrs()
                .map_err(|e| format!("cannot resolve `{host}`: {e}"))?
                .next()
                .ok_or_else(|| format!("`{host}` resolves to no address"))?;
            Ok((listen, host, port, path))
        });
        let endpoint = match endpoint {
            Ok(e) => Some(e),
            Err(e) => {
                errors.push((
                    "endpoint".into(),
                    format!("`opcua.endpoint: {}`: {e}", self.endpoint),
                ));
                None
            }
        };
        let mut users = BTreeMap::new();
        for (name, u) in &self.users {
            let password = match (&u.password_file, &u.password_env) {
                (Some(file), None) => {
                    let path = resolve(file);
                    std::fs::read_to_string(&path)
                        .map(|s| s.trim_end_matches(['\r', '\n']).to_string())
                        .map_err(|e| format!("`opcua.users.{name}.password_file`: cannot read {}: {e}", path.display()))
                }
                (None, Some(var)) => std::env::var(var).map_err(|_| {
                    format!("`opcua.users.{name}.password_env`: the environment variable `{var}` is not set")
                }),
                _ => Err(format!(
                    "`opcua.users.{name}`: give exactly one of `password_file` and `password_env` (there is no default password)"
                )),
            };
            match password {
                Ok(p) if p.is_empty() => errors.push((
                    "users".into(),
                    format!("`opcua.users.{name}`: the password is empty"),
                )),
                Ok(p) => {
                    users.insert(name.clone(), p);
                }
                Err(e) => errors.push(("users".into(), e)),
            }
        }
        let mut certificate_users = BTreeMap::new();
        for (name, file) in &self.certificate_users {
            let path = resolve(file);
            if path.is_file() {
                certificate_users.insert(name.clone(), path);
            } else {
                errors.push((
                    "certificate_users".into(),
                    format!(
                        "`opcua.certificate_users.{name}`: {} is not a file (the user's X.509 certificate, DER or PEM)",
                        path.display()
                    ),
                ));
            }
        }
        if self.security.is_empty() {
            errors.push((
                "security".into(),
                "`opcua.security` is empty: give at least one endpoint, e.g. `[basic256sha256-sign-encrypt]`".into(),
            ));
        }
        let secure = self.security.iter().any(|s| *s != SecurityChoice::None);
        let credentials = !self.users.is_empty() || !self.certificate_users.is_empty();
        if !self.anonymous && !credentials {
            errors.push((
                "anonymous".into(),
                "`opcua:` lets no one in: set `anonymous: true`, or give `users` (password) or `certificate_users`".into(),
            ));
        }
        if !secure && credentials {
            errors.push((
                "security".into(),
                "`opcua.security` has only `none`: a password or a user certificate would travel in clear; add `basic256sha256-sign-encrypt`".into(),
            ));
        }
        if !errors.is_empty() {
            return Err(errors);
        }
        let (listen, host, port, path) = endpoint.expect("checked");
        Ok(OpcuaSettings {
            listen,
            host,
            port,
            path,
            anonymous: self.anonymous,
            users,
            certificate_users,
            security: self.security.clone(),
            pki_dir: resolve(&self.pki_dir),
            trust_client_certs: self.trust_client_certs,
        })
    }
}

/// The node ids (string ids in [`NAMESPACE`]).
pub mod nodes {
    /// The object everything is under (organized by the Objects folder).
    pub const BEDSCAN: &str = "Bedscan";
    /// `Measure(TruckType: String) -> MeasurementId: UInt32`.
    pub const MEASURE: &str = "Bedscan.Measure";
    /// The truck types `Measure` takes (String[]).
    pub const TRUCK_TYPES: &str = "Bedscan.TruckTypes";
    /// The latest measurement: `none`, `recording`, `processing`, `done`, `failed` (String).
    pub const STATE: &str = "Bedscan.State";
    /// The same as the Modbus state register: 0 none .. 4 failed (UInt16).
    pub const STATE_CODE: &str = "Bedscan.StateCode";
    /// The latest measurement's id (UInt32, as in the HTTP API).
    pub const MEASUREMENT_ID: &str = "Bedscan.MeasurementId";
    /// Why the latest measurement failed: the code (UInt16, 0 when it did not) and words.
    pub const ERROR_CODE: &str = "Bedscan.ErrorCode";
    pub const ERROR: &str = "Bedscan.Error";
    /// The result: true while it holds the latest measurement's figures (Boolean).
    pub const RESULT_VALID: &str = "Bedscan.Result.Valid";
    pub const RESULT: &str = "Bedscan.Result";
    /// The measurement whose figures these are (UInt32, 0 when none) and its truck type.
    pub const RESULT_ID: &str = "Bedscan.Result.MeasurementId";
    pub const RESULT_TRUCK_TYPE: &str = "Bedscan.Result.TruckType";
    /// Corners (Double[3]: x, y, z in mm, frame W).
    pub const A: &str = "Bedscan.Result.A";
    pub const B: &str = "Bedscan.Result.B";
    pub const C: &str = "Bedscan.Result.C";
    pub const D: &str = "Bedscan.Result.D";
    /// Double, mm.
    pub const LENGTH: &str = "Bedscan.Result.Length";
    pub const WIDTH: &str = "Bedscan.Result.Width";
    pub const HEIGHT: &str = "Bedscan.Result.Height";
    /// Double, deg.
    pub const OMEGA: &str = "Bedscan.Result.Omega";
    /// Boolean: the truck must re-park.
    pub const REPARK: &str = "Bedscan.Result.Repark";
    /// 1-sigmas: Double[3] per corner, Double for the sizes (mm) and omega (deg).
    pub const SIGMA_A: &str = "Bedscan.Result.SigmaA";
    pub const SIGMA_B: &str = "Bedscan.Result.SigmaB";
    pub const SIGMA_C: &str = "Bedscan.Result.SigmaC";
    pub const SIGMA_D: &str = "Bedscan.Result.SigmaD";
    pub const SIGMA_LENGTH: &str = "Bedscan.Result.SigmaLength";
    pub const SIGMA_WIDTH: &str = "Bedscan.Result.SigmaWidth";
    pub const SIGMA_HEIGHT: &str = "Bedscan.Result.SigmaHeight";
    pub const SIGMA_OMEGA: &str = "Bedscan.Result.SigmaOmega";
    /// `/health`'s `status` (`ok` / `degraded`) and `problems` (String[]).
    pub const HEALTH: &str = "Bedscan.Health";
    pub const HEALTH_STATUS: &str = "Bedscan.Health.Status";
    pub const HEALTH_PROBLEMS: &str = "Bedscan.Health.Problems";
    /// Scanner: `connecting`, `connected`, `streaming`, `retrying`; the last error.
    pub const SCANNER_STATE: &str = "Bedscan.Health.ScannerState";
    pub const SCANNER_ERROR: &str = "Bedscan.Health.ScannerError";
    /// Calibration: true when it has no problem; the age in days (Double, -1 when the file is
    /// missing); the problem's words.
    pub const CALIBRATION_OK: &str = "Bedscan.Health.CalibrationOk";
    pub const CALIBRATION_AGE_DAYS: &str = "Bedscan.Health.CalibrationAgeDays";
    pub const CALIBRATION_PROBLEM: &str = "Bedscan.Health.CalibrationProblem";
}

/// UNECE Recommendation 20 units, as OPC UA's EUInformation carries them: the code's
/// letters packed into the unit id.
const UNECE: &str = "http://www.opcfoundation.org/UA/units/un/cefact";

fn unit(code: &str, name: &str, description: &str) -> EUInformation {
    EUInformation {
        namespace_uri: UNECE.into(),
        unit_id: code.bytes().fold(0i32, |id, b| (id << 8) | b as i32),
        display_name: LocalizedText::new("", name),
        description: LocalizedText::new("", description),
    }
}

/// The server's view of one station: node ids in its namespace and the node manager.
struct Space {
    ns: u16,
    manager: Arc<SimpleNodeManager>,
    handle: ServerHandle,
}

impl Space {
    fn id(&self, name: &str) -> NodeId {
        NodeId::new(self.ns, name)
    }

    /// A browse name in the station's namespace (`ns:Name`, what a browse path names).
    fn name(&self, name: &str) -> QualifiedName {
        QualifiedName::new(self.ns, name)
    }

    /// Adds the `Bedscan` object and its nodes.
    fn build(&self, truck_types: &[String]) {
        let mut space = self.manager.address_space().write();
        let bedscan = self.id(nodes::BEDSCAN);
        ObjectBuilder::new(&bedscan, self.name("Bedscan"), "Bedscan")
            .organized_by(ObjectId::ObjectsFolder)
            .has_type_definition(ObjectTypeId::BaseObjectType)
            .insert(&mut *space);
        for (folder, name) in [(nodes::RESULT, "Result"), (nodes::HEALTH, "Health")] {
            ObjectBuilder::new(&self.id(folder), self.name(name), name)
                .component_of(bedscan.clone())
                .has_type_definition(ObjectTypeId::FolderType)
                .insert(&mut *space);
        }
        MethodBuilder::new(&self.id(nodes::MEASURE), self.name("Measure"), "Measure")
            .component_of(bedscan.clone())
            .executable(true)
            .user_executable(true)
            .input_args(
                &mut *space,
                &self.id("Bedscan.Measure.InputArguments"),
                &[Argument {
                    name: "TruckType".into(),
                    data_type: DataTypeId::String.into(),
                    value_rank: -1,
                    array_dimensions: None,
                    description: LocalizedText::new(
                        "",
                        "a truck type of the station file (Bedscan.TruckTypes)",
                    ),
                }],
            )
            .output_args(
                &mut *space,
                &self.id("Bedscan.Measure.OutputArguments"),
                &[Argument {
                    name: "MeasurementId".into(),
                    data_type: DataTypeId::UInt32.into(),
                    value_rank: -1,
                    array_dimensions: None,
                    description: LocalizedText::new("", "the new measurement's id"),
                }],
            )
            .insert(&mut *space);

        let parent_of = |name: &str| {
            if name.starts_with("Bedscan.Result.") {
                self.id(nodes::RESULT)
            } else if name.starts_with("Bedscan.Health.") {
                self.id(nodes::HEALTH)
            } else {
                bedscan.clone()
            }
        };
        let plain: [(&str, DataTypeId, Variant); 16] = [
            (
                nodes::TRUCK_TYPES,
                DataTypeId::String,
                truck_types.to_vec().into(),
            ),
            (nodes::STATE, DataTypeId::String, "none".into()),
            (nodes::STATE_CODE, DataTypeId::UInt16, 0u16.into()),
            (nodes::MEASUREMENT_ID, DataTypeId::UInt32, 0u32.into()),
            (nodes::ERROR_CODE, DataTypeId::UInt16, 0u16.into()),
            (nodes::ERROR, DataTypeId::String, "".into()),
            (nodes::RESULT_VALID, DataTypeId::Boolean, false.into()),
            (nodes::RESULT_ID, DataTypeId::UInt32, 0u32.into()),
            (nodes::RESULT_TRUCK_TYPE, DataTypeId::String, "".into()),
            (nodes::REPARK, DataTypeId::Boolean, false.into()),
            (nodes::HEALTH_STATUS, DataTypeId::String, "".into()),
            (
                nodes::HEALTH_PROBLEMS,
                DataTypeId::String,
                Vec::<String>::new().into(),
            ),
            (nodes::SCANNER_STATE, DataTypeId::String, "".into()),
            (nodes::SCANNER_ERROR, DataTypeId::String, "".into()),
            (nodes::CALIBRATION_OK, DataTypeId::Boolean, false.into()),
            (nodes::CALIBRATION_PROBLEM, DataTypeId::String, "".into()),
        ];
        for (name, data_type, value) in plain {
            let array = matches!(value, Variant::Array(_));
            let browse = name.rsplit('.').next().unwrap_or(name);
            let mut v = VariableBuilder::new(&self.id(name), self.name(browse), browse)
                .component_of(parent_of(name))
                .has_type_definition(VariableTypeId::BaseDataVariableType)
                .data_type(data_type)
                .access_level(AccessLevel::CURRENT_READ)
                .user_access_level(AccessLevel::CURRENT_READ)
                .value(value);
            if array {
                v = v.value_rank(1);
            }
            v.insert(&mut *space);
        }
        // (node, UNECE code, name, description, Double[3] or Double)
        let analog: [(&str, &str, &str, &str, bool); 17] = [
            (nodes::A, "MMT", "mm", "millimetre", true),
            (nodes::B, "MMT", "mm", "millimetre", true),
            (nodes::C, "MMT", "mm", "millimetre", true),
            (nodes::D, "MMT", "mm", "millimetre", true),
            (nodes::LENGTH, "MMT", "mm", "millimetre", false),
            (nodes::WIDTH, "MMT", "mm", "millimetre", false),
            (nodes::HEIGHT, "MMT", "mm", "millimetre", false),
            (nodes::OMEGA, "DD", "deg", "degree [unit of angle]", false),
            (nodes::SIGMA_A, "MMT", "mm", "millimetre", true),
            (nodes::SIGMA_B, "MMT", "mm", "millimetre", true),
            (nodes::SIGMA_C, "MMT", "mm", "millimetre", true),
            (nodes::SIGMA_D, "MMT", "mm", "millimetre", true),
            (nodes::SIGMA_LENGTH, "MMT", "mm", "millimetre", false),
            (nodes::SIGMA_WIDTH, "MMT", "mm", "millimetre", false),
            (nodes::SIGMA_HEIGHT, "MMT", "mm", "millimetre", false),
            (
                nodes::SIGMA_OMEGA,
                "DD",
                "deg",
                "degree [unit of angle]",
                false,
            ),
            (nodes::CALIBRATION_AGE_DAYS, "DAY", "d", "day", false),
        ];
        for (name, code, unit_name, description, array) in analog {
            let browse = name.rsplit('.').next().unwrap_or(name);
            let id = self.id(name);
            let value: Variant = if array {
                vec![0.0f64; 3].into()
            } else {
                0.0f64.into()
            };
            let mut v = VariableBuilder::new(&id, self.name(browse), browse)
                .component_of(parent_of(name))
                .has_type_definition(VariableTypeId::AnalogItemType)
                .data_type(DataTypeId::Double)
                .access_level(AccessLevel::CURRENT_READ)
                .user_access_level(AccessLevel::CURRENT_READ)
                .value(value);
            if array {
                v = v.value_rank(1).array_dimensions(&[3]);
            }
            v.insert(&mut *space);
            VariableBuilder::new(
                &self.id(&format!("{name}.EngineeringUnits")),
                "EngineeringUnits",
                "EngineeringUnits",
            )
            .property_of(id.clone())
            .has_type_definition(VariableTypeId::PropertyType)
            .data_type(DataTypeId::EUInformation)
            .access_level(AccessLevel::CURRENT_READ)
            .user_access_level(AccessLevel::CURRENT_READ)
            .value(ExtensionObject::from_message(unit(
                code,
                unit_name,
                description,
            )))
            .insert(&mut *space);
        }
    }

    /// Writes `values`, all in one update.
    fn set(&self, values: Vec<(&str, Variant)>, source: Option<DateTime>) {
        let now = DateTime::now();
        let updates: Vec<(NodeId, DataValue)> = values
            .into_iter()
            .map(|(name, value)| {
                let dv = DataValue {
                    value: Some(value),
                    status: Some(StatusCode::Good),
                    source_timestamp: Some(source.unwrap_or(now)),
                    source_picoseconds: None,
                    server_timestamp: Some(now),
                    server_picoseconds: None,
                };
                (self.id(name), dv)
            })
            .collect();
        if let Err(e) = self.manager.set_values(
            self.handle.subscriptions(),
            updates.iter().map(|(id, dv)| (id, None, dv.clone())),
        ) {
            tracing::error!("opcua: cannot update the address space: {e}");
        }
    }
}

/// Unix seconds as an OPC UA DateTime (100 ns ticks since 1601-01-01).
fn unix_to_datetime(s: f64) -> Option<DateTime> {
    const UNIX_EPOCH_TICKS: i64 = 116_444_736_000_000_000;
    s.is_finite()
        .then(|| DateTime::from(UNIX_EPOCH_TICKS + (s * 1e7).round() as i64))
}

/// What the follower last wrote, to write only what changed (subscribers get one data change
/// per new value, with the timestamps of the change).
#[derive(Default, PartialEq)]
struct Shown {
    state: Option<(u64, Status, Option<u16>)>,
    result: Option<u64>,
    health: String,
}

fn state_words(status: Status) -> (&'static str, u16) {
    match status {
        Status::Recording => ("recording", 1),
        Status::Processing => ("processing", 2),
        Status::Done => ("done", 3),
        Status::Failed => ("failed", 4),
    }
}

/// The result block's values for `record` (done) or the cleared block.
fn result_values(
    record: Option<(&MeasurementRecord, &Measurement)>,
) -> Vec<(&'static str, Variant)> {
    let (valid, id, truck, f, s, repark) = match record {
        Some((r, m)) => (
            true,
            r.id as u32,
            r.truck_type.clone(),
            m.figures.clone(),
            m.sigma.clone(),
            m.repark,
        ),
        None => (
            false,
            0,
            String::new(),
            Default::default(),
            Default::default(),
            false,
        ),
    };
    let v3 = |a: [f64; 3]| -> Variant { a.to_vec().into() };
    vec![
        (nodes::RESULT_VALID, valid.into()),
        (nodes::RESULT_ID, id.into()),
        (nodes::RESULT_TRUCK_TYPE, truck.into()),
        (nodes::A, v3(f.a_mm)),
        (nodes::B, v3(f.b_mm)),
        (nodes::C, v3(f.c_mm)),
        (nodes::D, v3(f.d_mm)),
        (nodes::LENGTH, f.length_mm.into()),
        (nodes::WIDTH, f.width_mm.into()),
        (nodes::HEIGHT, f.height_mm.into()),
        (nodes::OMEGA, f.omega_deg.into()),
        (nodes::REPARK, repark.into()),
        (nodes::SIGMA_A, v3(s.a_mm)),
        (nodes::SIGMA_B, v3(s.b_mm)),
        (nodes::SIGMA_C, v3(s.c_mm)),
        (nodes::SIGMA_D, v3(s.d_mm)),
        (nodes::SIGMA_LENGTH, s.length_mm.into()),
        (nodes::SIGMA_WIDTH, s.width_mm.into()),
        (nodes::SIGMA_HEIGHT, s.height_mm.into()),
        (nodes::SIGMA_OMEGA, s.omega_deg.into()),
    ]
}

/// The follower: writes the station's state into the address space.
struct Follower {
    space: Space,
    station: Arc<Station>,
    shown: Mutex<Shown>,
}

impl Follower {
    /// Brings the variables up to the station's state.
    fn refresh(&self) {
        let mut shown = self.shown.lock().unwrap_or_else(|p| p.into_inner());
        refresh(&self.space, &self.station, &mut shown);
    }
}

fn refresh(space: &Space, station: &Station, shown: &mut Shown) {
    let latest = station.latest(None);
    let state = latest.as_ref().map(|r| (r.id, r.status, r.error_code));
    let mut values: Vec<(&str, Variant)> = vec![];
    let mut source = None;
    if state != shown.state {
        let (words, code) = latest
            .as_ref()
            .map_or(("none", 0), |r| state_words(r.status));
        values.extend([
            (nodes::STATE, words.into()),
            (nodes::STATE_CODE, code.into()),
            (
                nodes::MEASUREMENT_ID,
                (state.map_or(0, |s| s.0) as u32).into(),
            ),
            (
                nodes::ERROR_CODE,
                latest
                    .as_ref()
                    .and_then(|r| r.error_code)
                    .unwrap_or(0)
                    .into(),
            ),
            (
                nodes::ERROR,
                latest
                    .as_ref()
                    .and_then(|r| r.error.clone())
                    .unwrap_or_default()
                    .into(),
            ),
        ]);
        shown.state = state;
    }
    // The result block holds the latest measurement's figures while it is done; a new
    // measurement clears it (Valid false) in the same update that shows its state.
    let done = latest.as_ref().and_then(|r| Some((r, r.figures()?)));
    let result = done.as_ref().map(|(r, _)| r.id);
    if result != shown.result {
        values.extend(result_values(done.as_ref().map(|(r, m)| (*r, m))));
        source = done
            .as_ref()
            .and_then(|(r, _)| r.times.published_unix_s.or(r.times.processing_ended_unix_s))
            .and_then(unix_to_datetime);
        shown.result = result;
    }
    if !values.is_empty() {
        space.set(values, source);
    }
    let health = station.health();
    let scanner = &health["scanner"];
    let calibration = &health["calibration"];
    let strings = |v: &serde_json::Value| -> Vec<String> {
        v.as_array()
            .map(|a| {
                a.iter()
                    .filter_map(|s| s.as_str().map(String::from))
                    .collect()
            })
            .unwrap_or_default()
    };
    let text = |v: &serde_json::Value| v.as_str().unwrap_or("").to_string();
    let health_values: Vec<(&str, Variant)> = vec![
        (nodes::HEALTH_STATUS, text(&health["status"]).into()),
        (nodes::HEALTH_PROBLEMS, strings(&health["problems"]).into()),
        (nodes::SCANNER_STATE, text(&scanner["state"]).into()),
        (nodes::SCANNER_ERROR, text(&scanner["last_error"]).into()),
        (
            nodes::CALIBRATION_OK,
            calibration["problem"].is_null().into(),
        ),
        (
            nodes::CALIBRATION_AGE_DAYS,
            calibration["age_days"].as_f64().unwrap_or(-1.0).into(),
        ),
        (
            nodes::CALIBRATION_PROBLEM,
            text(&calibration["problem"]).into(),
        ),
    ];
    // The age moves all the time: compare it to 0.01 day, so subscribers hear of real changes.
    let key = format!(
        "{:?} {:.2}",
        &health_values[..health_values.len() - 2],
        calibration["age_days"].as_f64().unwrap_or(-1.0)
    ) + &text(&calibration["problem"]);
    if key != shown.health {
        shown.health = key;
        space.set(health_values, None);
    }
}

/// The `Measure` method: starts a measurement, returns its id; a refusal is a Bad status
/// with the reason in the server's log.
fn measure(station: &Station, args: &[Variant]) -> Result<Vec<Variant>, StatusCode> {
    let truck = match args {
        [Variant::String(s)] => s.as_ref().to_string(),
        [_] => return Err(StatusCode::BadTypeMismatch),
        _ => return Err(StatusCode::BadArgumentsMissing),
    };
    match station.trigger(&truck) {
        Ok(id) => {
            tracing::info!("opcua: measurement {id} ({truck}) triggered");
            Ok(vec![Variant::UInt32(id as u32)])
        }
        // One is running: the PLC waits for State done/failed and calls again.
        Err(TriggerError::Busy(_)) => Err(StatusCode::BadResourceUnavailable),
        Err(TriggerError::UnknownTruck { .. }) => Err(StatusCode::BadInvalidArgument),
        Err(TriggerError::Stopping) => Err(StatusCode::BadShutdown),
        Err(TriggerError::Archive(e)) => {
            tracing::error!("opcua: trigger refused: {e}");
            Err(StatusCode::BadInternalError)
        }
    }
}

/// The server builder for `settings`: endpoints, user tokens, the PKI folder.
fn builder(settings: &OpcuaSettings) -> ServerBuilder {
    let mut tokens: Vec<String> = vec![];
    let mut builder = ServerBuilder::new()
        .application_name("bedscan station")
        .application_uri("urn:bedscan:station:server")
        .product_uri("urn:bedscan")
        .host(settings.host.clone())
        .port(settings.port)
        .pki_dir(settings.pki_dir.clone())
        .create_sample_keypair(true)
        .trust_client_certs(settings.trust_client_certs)
        .discovery_urls(vec![settings.url()])
        .diagnostics_enabled(false);
    for (name, password) in &settings.users {
        let id = format!("user-{name}");
        builder = builder.add_user_token(
            &id,
            ServerUserToken::user_pass(name.as_str(), password.as_str()),
        );
        tokens.push(id);
    }
    for (name, cert) in &settings.certificate_users {
        let id = format!("x509-{name}");
        builder = builder.add_user_token(&id, ServerUserToken::x509(name.as_str(), cert));
        tokens.push(id);
    }
    for choice in &settings.security {
        let (policy, mode) = choice.policy_mode();
        // Credentials only where they are encrypted on the wire.
        let mut ids: Vec<String> = if *choice == SecurityChoice::None {
            vec![]
        } else {
            tokens.clone()
        };
        if settings.anonymous {
            ids.push(ANONYMOUS_USER_TOKEN_ID.to_string());
        }
        builder = builder.add_endpoint(
            choice.id(),
            ServerEndpoint::new(settings.path.clone(), policy, mode, &ids),
        );
    }
    builder
}

/// Serves the `Bedscan` object on `listener` until `shutdown` resolves. A client's fault (a
/// bad message, a disconnect) ends its own connection only.
pub async fn serve(
    station: Arc<Station>,
    settings: OpcuaSettings,
    listener: tokio::net::TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), String> {
    let settings = settings.bound_to(&listener);
    let (server, handle) = builder(&settings)
        .with_node_manager(simple_node_manager(
            NamespaceMetadata {
                namespace_uri: NAMESPACE.to_owned(),
                ..Default::default()
            },
            "bedscan",
        ))
        .build()
        .map_err(|e| format!("the OPC UA server's configuration: {e}"))?;
    let manager = handle
        .node_managers()
        .get_of_type::<SimpleNodeManager>()
        .ok_or("the OPC UA node manager is missing")?;
    let ns = handle
        .get_namespace_index(NAMESPACE)
        .ok_or("the OPC UA namespace is missing")?;
    let follower = Arc::new(Follower {
        space: Space {
            ns,
            manager: manager.clone(),
            handle: handle.clone(),
        },
        station: station.clone(),
        shown: Mutex::new(Shown::default()),
    });
    let trucks: Vec<String> = station.config().trucks.keys().cloned().collect();
    follower.space.build(&trucks);
    follower.refresh();
    {
        // Weak: the node manager holds the callback, the follower holds the node manager.
        let weak = Arc::downgrade(&follower);
        manager
            .inner()
            .add_method_callback(follower.space.id(nodes::MEASURE), move |args| {
                let follower = weak.upgrade().ok_or(StatusCode::BadShutdown)?;
                let answer = measure(&follower.station, args);
                // The new record is in the station already: a client that reads after
                // this answer sees its state and the result cleared.
                follower.refresh();
                answer
            });
    }
    // Follow the station: every record or health change.
    let following = {
        let follower = follower.clone();
        tokio::spawn(async move {
            let mut changes = follower.station.subscribe();
            loop {
                // Health (calibration age, scanner retries) also changes without a record.
                tokio::select! {
                    changed = changes.changed() => if changed.is_err() { break },
                    _ = tokio::time::sleep(std::time::Duration::from_secs(5)) => {}
                }
                let f = follower.clone();
                let _ = tokio::task::spawn_blocking(move || f.refresh()).await;
            }
        })
    };
    let token = handle.token().clone();
    tokio::spawn(async move {
        shutdown.await;
        token.cancel();
    });
    let result = server.run_with(listener).await;
    following.abort();
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(yaml: &str) -> OpcuaConfig {
        serde_json::from_value(serde_json::from_str::<serde_json::Value>(yaml).unwrap()).unwrap()
    }

    #[test]
    fn endpoints_parse_and_credentials_are_required() {
        assert_eq!(
            parse_endpoint("opc.tcp://127.0.0.1:4840").unwrap(),
            ("127.0.0.1".into(), 4840, "/".into())
        );
        assert_eq!(
            parse_endpoint("opc.tcp://localhost:4841/bedscan").unwrap(),
            ("localhost".into(), 4841, "/bedscan".into())
        );
        assert!(parse_endpoint("http://x:1").is_err());
        assert!(parse_endpoint("opc.tcp://x")
            .unwrap_err()
            .contains("no port"));
        let dir = tempfile::tempdir().unwrap();
        let e = config(r#"{"endpoint": "opc.tcp://127.0.0.1:4840"}"#)
            .check(dir.path())
            .unwrap_err();
        assert!(e[0].1.contains("lets no one in"), "{e:?}");
        let e = config(r#"{"endpoint": "opc.tcp://127.0.0.1:4840", "users": {"robot": {}}}"#)
            .check(dir.path())
            .unwrap_err();
        assert!(e[0].1.contains("no default password"), "{e:?}");
        let e = config(
            r#"{"endpoint": "opc.tcp://127.0.0.1:4840", "security": ["none"],
                "users": {"robot": {"password_env": "BEDSCAN_TEST_SURELY_UNSET"}}}"#,
        )
        .check(dir.path())
        .unwrap_err();
        assert!(
            e.iter()
                .any(|e| e.1.contains("`BEDSCAN_TEST_SURELY_UNSET` is not set")),
            "{e:?}"
        );
        assert!(e.iter().any(|e| e.1.contains("in clear")), "{e:?}");
        std::fs::write(dir.path().join("robot.pass"), "s3cret\n").unwrap();
        let s = config(
            r#"{"endpoint": "opc.tcp://127.0.0.1:4840", "users": {"robot": {"password_file": "robot.pass"}}}"#,
        )
        .check(dir.path())
        .unwrap();
        assert_eq!(s.users["robot"], "s3cret");
        assert!(!s.anonymous);
        assert_eq!(s.pki_dir, dir.path().join("opcua-pki"));
    }

    #[test]
    fn units_are_unece_codes() {
        // OPC UA Part 8: unitId = the code's characters, packed big-endian.
        assert_eq!(unit("MMT", "mm", "").unit_id, 5066068);
        assert_eq!(unit("DD", "deg", "").unit_id, 17476);
    }

    #[test]
    fn every_node_is_in_the_document() {
        let doc = include_str!("../../docs/robot-interface.md");
        for id in [
            nodes::BEDSCAN,
            nodes::MEASURE,
            nodes::TRUCK_TYPES,
            nodes::STATE,
            nodes::STATE_CODE,
            nodes::MEASUREMENT_ID,
            nodes::ERROR_CODE,
            nodes::ERROR,
            nodes::RESULT,
            nodes::RESULT_VALID,
            nodes::RESULT_ID,
            nodes::RESULT_TRUCK_TYPE,
            nodes::A,
            nodes::B,
            nodes::C,
            nodes::D,
            nodes::LENGTH,
            nodes::WIDTH,
            nodes::HEIGHT,
            nodes::OMEGA,
            nodes::REPARK,
            nodes::SIGMA_A,
            nodes::SIGMA_B,
            nodes::SIGMA_C,
            nodes::SIGMA_D,
            nodes::SIGMA_LENGTH,
            nodes::SIGMA_WIDTH,
            nodes::SIGMA_HEIGHT,
            nodes::SIGMA_OMEGA,
            nodes::HEALTH,
            nodes::HEALTH_STATUS,
            nodes::HEALTH_PROBLEMS,
            nodes::SCANNER_STATE,
            nodes::SCANNER_ERROR,
            nodes::CALIBRATION_OK,
            nodes::CALIBRATION_AGE_DAYS,
            nodes::CALIBRATION_PROBLEM,
        ] {
            let row = format!("| `{id}` |");
            assert!(doc.contains(&row), "docs/robot-interface.md lacks `{row}`");
        }
        assert!(doc.contains(NAMESPACE));
    }
}
