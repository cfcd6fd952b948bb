//! The OPC UA front-end as the robot's PLC sees it, driven by a real OPC UA client
//! (async-opcua's) on 127.0.0.1: call `Measure`, wait for done, read the result and compare
//! it with `GET /measurements/{id}` of the HTTP API beside it; the security settings
//! (anonymous only when enabled, a password from a file over an encrypted channel); a broken
//! client leaves the station up.

mod common;

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use bedscan_station::opcua::{nodes, NAMESPACE};
use bedscan_station::tcp::TcpLink;
use bedscan_station::{ScannerLink, Station, StationConfig, Status};
use common::*;
use opcua::client::{ClientBuilder, IdentityToken, Session};
use opcua::crypto::SecurityPolicy;
use opcua::types::{
    AttributeId, CallMethodRequest, DataValue, EUInformation, MessageSecurityMode, NodeId,
    ReadValueId, StatusCode, TimestampsToReturn, Variant,
};

/// A station with its OPC UA server and HTTP API on free ports, served from a runtime of
/// its own.
struct Plc {
    url: String,
    http: SocketAddr,
    station: Arc<Station>,
    runtime: tokio::runtime::Runtime,
    dir: std::path::PathBuf,
    stops: Vec<tokio::sync::oneshot::Sender<()>>,
}

impl Drop for Plc {
    fn drop(&mut self) {
        for stop in self.stops.drain(..) {
            let _ = stop.send(());
        }
        self.station.shutdown();
    }
}

fn serve(config: StationConfig, link: Box<dyn ScannerLink>) -> Plc {
    let settings = config.opcua.clone().expect("an opcua block");
    let dir = config.file.parent().unwrap().to_path_buf();
    let station = Arc::new(Station::start(config, link).unwrap());
    let runtime = runtime();
    let listener = runtime
        .block_on(tokio::net::TcpListener::bind(settings.listen))
        .unwrap();
    let settings = settings.bound_to(&listener);
    let url = settings.url();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    runtime.spawn(bedscan_station::opcua::serve(
        station.clone(),
        settings,
        listener,
        async move {
            let _ = stopped.await;
        },
    ));
    let http_listener = runtime
        .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
        .unwrap();
    let http = http_listener.local_addr().unwrap();
    let (http_stop, http_stopped) = tokio::sync::oneshot::channel::<()>();
    runtime.spawn(bedscan_station::http::serve(
        station.clone(),
        http_listener,
        async move {
            let _ = http_stopped.await;
        },
    ));
    Plc {
        url,
        http,
        station,
        runtime,
        dir,
        stops: vec![stop, http_stop],
    }
}

impl Plc {
    /// A session, or the status the server refused it with.
    fn connect(
        &self,
        security: (SecurityPolicy, MessageSecurityMode),
        identity: IdentityToken,
    ) -> Result<Arc<Session>, String> {
        let pki = self.dir.join("client-pki");
        self.runtime.block_on(async {
            let mut client = ClientBuilder::new()
                .application_name("bedscan test PLC")
                .application_uri("urn:bedscan:test-plc")
                .pki_dir(pki)
                .create_sample_keypair(true)
                .trust_server_certs(true)
                .session_retry_limit(0)
                .client()
                .map_err(|e| format!("{e:?}"))?;
            let (session, event_loop) = client
                .connect_to_matching_endpoint(
                    (self.url.as_str(), security.0.to_str(), security.1),
                    identity,
                )
                .await
                .map_err(|e| e.to_string())?;
            let event_loop = event_loop.spawn();
            tokio::select! {
                _ = session.wait_for_connection() => Ok(session),
                ended = event_loop => Err(format!("{ended:?}")),
                _ = tokio::time::sleep(Duration::from_secs(60)) => Err("timed out".into()),
            }
        })
    }

    fn ns(&self, session: &Session) -> u16 {
        self.runtime
            .block_on(session.get_namespace_index(NAMESPACE))
            .unwrap()
    }

    /// Reads `names` in one request.
    fn read(&self, session: &Session, names: &[&str]) -> Vec<DataValue> {
        let ns = self.ns(session);
        let ids: Vec<ReadValueId> = names
            .iter()
            .map(|n| ReadValueId {
                node_id: NodeId::new(ns, *n),
                attribute_id: AttributeId::Value as u32,
                ..Default::default()
            })
            .collect();
        let values = self
            .runtime
            .block_on(session.read(&ids, TimestampsToReturn::Both, 0.0))
            .unwrap();
        for (v, n) in values.iter().zip(names) {
            assert_eq!(v.status(), StatusCode::Good, "{n}: {v:?}");
        }
        values
    }

    fn measure(&self, session: &Session, truck: Variant) -> Result<u32, StatusCode> {
        let ns = self.ns(session);
        let r = self
            .runtime
            .block_on(session.call_one(CallMethodRequest {
                object_id: NodeId::new(ns, nodes::BEDSCAN),
                method_id: NodeId::new(ns, nodes::MEASURE),
                input_arguments: Some(vec![truck]),
            }))
            .unwrap();
        if !r.status_code.is_good() {
            return Err(r.status_code);
        }
        match r.output_arguments.as_deref() {
            Some([Variant::UInt32(id)]) => Ok(*id),
            other => panic!("Measure returned {other:?}"),
        }
    }

    /// Polls State until measurement `id` is final.
    fn wait_final(&self, session: &Session, id: u32) -> String {
        let t0 = Instant::now();
        loop {
            let v = self.read(session, &[nodes::MEASUREMENT_ID, nodes::STATE]);
            let state = text(&v[1]);
            if as_u32(&v[0]) == id && (state == "done" || state == "failed") {
                return state;
            }
            assert!(t0.elapsed() < Duration::from_secs(300), "not final: {v:?}");
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

fn text(v: &DataValue) -> String {
    match &v.value {
        Some(Variant::String(s)) => s.as_ref().to_string(),
        other => panic!("not a string: {other:?}"),
    }
}

fn as_u32(v: &DataValue) -> u32 {
    match v.value {
        Some(Variant::UInt32(x)) => x,
        ref other => panic!("not a UInt32: {other:?}"),
    }
}

fn doubles(v: &DataValue) -> Vec<f64> {
    match &v.value {
        Some(Variant::Double(x)) => vec![*x],
        Some(Variant::Array(a)) => a
            .values
            .iter()
            .map(|x| match x {
                Variant::Double(x) => *x,
                other => panic!("not a double: {other:?}"),
            })
            .collect(),
        other => panic!("not doubles: {other:?}"),
    }
}

const RESULT: [(&str, &str); 16] = [
    (nodes::A, "a_mm"),
    (nodes::B, "b_mm"),
    (nodes::C, "c_mm"),
    (nodes::D, "d_mm"),
    (nodes::LENGTH, "length_mm"),
    (nodes::WIDTH, "width_mm"),
    (nodes::HEIGHT, "height_mm"),
    (nodes::OMEGA, "omega_deg"),
    (nodes::SIGMA_A, "sigma.a_mm"),
    (nodes::SIGMA_B, "sigma.b_mm"),
    (nodes::SIGMA_C, "sigma.c_mm"),
    (nodes::SIGMA_D, "sigma.d_mm"),
    (nodes::SIGMA_LENGTH, "sigma.length_mm"),
    (nodes::SIGMA_WIDTH, "sigma.width_mm"),
    (nodes::SIGMA_HEIGHT, "sigma.height_mm"),
    (nodes::SIGMA_OMEGA, "sigma.omega_deg"),
];

/// The result block, read in one request, against the HTTP API's record of `id`.
fn assert_result_is_the_http_record(plc: &Plc, session: &Session, id: u32) {
    let mut names = vec![nodes::RESULT_VALID, nodes::RESULT_ID, nodes::REPARK];
    names.extend(RESULT.iter().map(|(n, _)| *n));
    let values = plc.read(session, &names);
    let (code, body) = http(plc.http, "GET", &format!("/measurements/{id}"), "");
    assert_eq!(code, 200, "{body}");
    let record = json(&body);
    let m = &record["measurement"];
    assert_eq!(values[0].value, Some(Variant::Boolean(true)));
    assert_eq!(as_u32(&values[1]), id);
    assert_eq!(
        values[2].value,
        Some(Variant::Boolean(m["repark"].as_bool().unwrap()))
    );
    for (v, (name, key)) in values[3..].iter().zip(RESULT) {
        let expected = key.split('.').fold(m, |j, k| &j[k]).as_array().map_or_else(
            || vec![key.split('.').fold(m, |j, k| &j[k]).as_f64().unwrap()],
            |a| a.iter().map(|x| x.as_f64().unwrap()).collect(),
        );
        // The same f64s: OPC UA's Double carries them whole.
        assert_eq!(doubles(v), expected, "{name}");
        // The source timestamp is when the measurement was published.
        let published = record["times"]["published_unix_s"].as_f64().unwrap();
        let ts = v.source_timestamp.expect("a source timestamp");
        let unix = (ts.ticks() - 116_444_736_000_000_000) as f64 / 1e7;
        assert!(
            (unix - published).abs() < 1e-3,
            "{name}: {unix} vs {published}"
        );
    }
}

#[test]
fn a_plc_calls_measure_over_opcua_and_reads_what_the_http_api_serves() {
    let dir = tempfile::tempdir().unwrap();
    let (_emulator, config) = emulated_bay(
        dir.path(),
        "opcua: { endpoint: \"opc.tcp://127.0.0.1:0\", anonymous: true, security: [none] }\n",
    );
    let link = TcpLink::new(&config);
    let plc = serve(config, Box::new(link));
    let session = plc
        .connect(
            (SecurityPolicy::None, MessageSecurityMode::None),
            IdentityToken::Anonymous,
        )
        .unwrap();

    let v = plc.read(
        &session,
        &[
            nodes::STATE,
            nodes::RESULT_VALID,
            nodes::TRUCK_TYPES,
            nodes::CALIBRATION_OK,
        ],
    );
    assert_eq!(text(&v[0]), "none");
    assert_eq!(v[1].value, Some(Variant::Boolean(false)));
    assert_eq!(
        v[2].value,
        Some(Variant::from(vec![
            "heavy".to_string(),
            "light".to_string()
        ]))
    );
    assert_eq!(v[3].value, Some(Variant::Boolean(true)));
    // The units, as OPC UA's EngineeringUnits properties (UNECE codes).
    let ns = plc.ns(&session);
    for (node, name, unit_id) in [
        (nodes::A, "mm", 5066068),
        (nodes::LENGTH, "mm", 5066068),
        (nodes::OMEGA, "deg", 17476),
    ] {
        let v = plc
            .runtime
            .block_on(session.read(
                &[ReadValueId {
                    node_id: NodeId::new(ns, format!("{node}.EngineeringUnits")),
                    attribute_id: AttributeId::Value as u32,
                    ..Default::default()
                }],
                TimestampsToReturn::Neither,
                0.0,
            ))
            .unwrap();
        let Some(Variant::ExtensionObject(eo)) = &v[0].value else {
            panic!("{node}: {v:?}");
        };
        let eu = eo.inner_as::<EUInformation>().expect("EUInformation");
        assert_eq!(eu.display_name.text.as_ref(), name, "{node}");
        assert_eq!(eu.unit_id, unit_id, "{node}");
    }

    // Refusals: an unknown truck type, a wrong argument type; nothing starts.
    assert_eq!(
        plc.measure(&session, "nope".into()),
        Err(StatusCode::BadInvalidArgument)
    );
    assert_eq!(
        plc.measure(&session, 7i32.into()),
        Err(StatusCode::BadTypeMismatch)
    );
    assert!(plc.station.latest(None).is_none());

    let id = plc.measure(&session, "light".into()).unwrap();
    assert_eq!(id as u64, plc.station.latest(None).unwrap().id);
    // While it runs, another call is refused as busy.
    match plc.measure(&session, "light".into()) {
        Err(StatusCode::BadResourceUnavailable) => {}
        other if plc.station.get(id as u64).unwrap().status.is_final() => {
            eprintln!("(the measurement ended before the busy check: {other:?})")
        }
        other => panic!("a second Measure while one runs: {other:?}"),
    }
    assert_eq!(plc.wait_final(&session, id), "done");
    let record = plc.station.get(id as u64).unwrap();
    assert_eq!(record.status, Status::Done, "{record:#?}");
    assert_result_is_the_http_record(&plc, &session, id);
    // Corner A against the simulator's truth.
    let a = doubles(&plc.read(&session, &[nodes::A])[0]);
    for k in 0..3 {
        assert!(
            (a[k] - bay().truth.a_mm[k]).abs() < 6.0,
            "A[{k}] {a:?} vs {:?}",
            bay().truth
        );
    }

    // A second measurement: the result is invalid from the call's answer on, until done.
    let second = plc.measure(&session, "light".into()).unwrap();
    assert_eq!(second, id + 1);
    let v = plc.read(&session, &[nodes::RESULT_VALID, nodes::RESULT_ID]);
    let state = plc.station.get(second as u64).unwrap().status;
    if !state.is_final() {
        assert_eq!(v[0].value, Some(Variant::Boolean(false)), "{v:?}");
        assert_eq!(as_u32(&v[1]), 0);
    }
    assert_eq!(plc.wait_final(&session, second), "done");
    assert_result_is_the_http_record(&plc, &session, second);
}

#[test]
fn anonymous_only_when_enabled_passwords_from_a_file_and_bad_clients_leave_it_up() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("robot.pass"), "correct horse\n").unwrap();
    // A user who logs in with a certificate (and signs with its key) instead of a password.
    let user = opcua::types::ApplicationDescription {
        application_uri: "urn:bedscan:test-plc-user".into(),
        application_name: "test PLC user".into(),
        ..Default::default()
    };
    let (user_cert, user_key) = (
        dir.path().join("plc-user.der"),
        dir.path().join("plc-user.pem"),
    );
    opcua::crypto::CertificateStore::create_certificate_and_key(
        &user.into(),
        true,
        &user_cert,
        &user_key,
    )
    .unwrap();
    let file = station_file(
        dir.path(),
        UNTIL_ALPHA,
        "opcua:\n  endpoint: opc.tcp://127.0.0.1:0/bedscan\n  users: { robot: { password_file: robot.pass } }\n  certificate_users: { plc: plc-user.der }\n  trust_client_certs: true\n",
    );
    let config = StationConfig::load(&file).unwrap();
    let plc = serve(config, Box::new(FakeLink::new(FakeFaults::default())));
    let secure = (
        SecurityPolicy::Basic256Sha256,
        MessageSecurityMode::SignAndEncrypt,
    );
    // No endpoint without security, no anonymous login, no wrong password.
    let e = plc
        .connect(
            (SecurityPolicy::None, MessageSecurityMode::None),
            IdentityToken::Anonymous,
        )
        .err()
        .expect("no None endpoint");
    assert!(e.contains("matching endpoint"), "{e}");
    let e = plc
        .connect(secure, IdentityToken::Anonymous)
        .err()
        .expect("no anonymous login");
    assert!(e.contains("Rejected"), "anonymous: {e}");
    let e = plc
        .connect(
            secure,
            IdentityToken::UserName("robot".into(), "wrong".to_string().into()),
        )
        .err()
        .expect("no login with a wrong password");
    assert!(
        e.contains("BadIdentityTokenRejected"),
        "wrong password: {e}"
    );

    // Clients that send garbage or half a Hello and go away.
    use std::io::Write;
    let addr = plc.url.trim_start_matches("opc.tcp://");
    let addr = &addr[..addr.find('/').unwrap()];
    let mut garbage = std::net::TcpStream::connect(addr).unwrap();
    garbage.write_all(&[0xff; 300]).unwrap();
    drop(garbage);
    let mut half = std::net::TcpStream::connect(addr).unwrap();
    half.write_all(b"HELF\x38\x00\x00\x00\x00\x00").unwrap();
    drop(half);

    let session = plc
        .connect(
            secure,
            IdentityToken::UserName("robot".into(), "correct horse".to_string().into()),
        )
        .unwrap();
    let id = plc.measure(&session, "light".into()).unwrap();
    assert_eq!(plc.wait_final(&session, id), "done");
    let v = plc.read(&session, &[nodes::RESULT_VALID, nodes::SCANNER_STATE]);
    assert_eq!(v[0].value, Some(Variant::Boolean(true)));
    assert!(!text(&v[1]).is_empty());
    // A session that goes away mid-life does not stop the station or other sessions.
    drop(session);
    let again = plc
        .connect(
            secure,
            IdentityToken::UserName("robot".into(), "correct horse".to_string().into()),
        )
        .unwrap();
    assert_eq!(text(&plc.read(&again, &[nodes::STATE])[0]), "done");
    // The certificate user.
    let by_cert = plc
        .connect(
            secure,
            IdentityToken::new_x509_path(&user_cert, &user_key).unwrap(),
        )
        .unwrap();
    assert_eq!(text(&plc.read(&by_cert, &[nodes::STATE])[0]), "done");
    // A certificate that is not a user's is refused.
    let stranger = opcua::types::ApplicationDescription {
        application_uri: "urn:bedscan:test-stranger".into(),
        application_name: "stranger".into(),
        ..Default::default()
    };
    let (cert, key) = (
        dir.path().join("stranger.der"),
        dir.path().join("stranger.pem"),
    );
    opcua::crypto::CertificateStore::create_certificate_and_key(
        &stranger.into(),
        true,
        &cert,
        &key,
    )
    .unwrap();
    let e = plc
        .connect(secure, IdentityToken::new_x509_path(&cert, &key).unwrap())
        .err()
        .expect("no login with a stranger's certificate");
    assert!(
        e.contains("Rejected") || e.contains("Invalid"),
        "stranger: {e}"
    );
}

#[test]
fn a_reader_polling_during_updates_never_sees_a_mixed_result() {
    let dir = tempfile::tempdir().unwrap();
    let file = station_file(
        dir.path(),
        UNTIL_ALPHA,
        "opcua: { endpoint: \"opc.tcp://127.0.0.1:0\", anonymous: true, security: [none] }\n",
    );
    let link = FakeLink::new(FakeFaults::default());
    let faults = link.faults.clone();
    let plc = serve(StationConfig::load(&file).unwrap(), Box::new(link));
    let none = (SecurityPolicy::None, MessageSecurityMode::None);
    let trigger = plc.connect(none, IdentityToken::Anonymous).unwrap();
    let reader = plc.connect(none, IdentityToken::Anonymous).unwrap();
    let names = [
        nodes::MEASUREMENT_ID,
        nodes::STATE,
        nodes::RESULT_VALID,
        nodes::RESULT_ID,
        nodes::A,
        nodes::LENGTH,
        nodes::OMEGA,
    ];
    let mut snapshots = vec![];
    // Three measurements, the middle one failing (connection lost mid-sweep), read all the
    // time by a second session.
    for fail in [false, true, false] {
        faults.lock().unwrap().close_after = fail.then_some(40);
        let id = plc.measure(&trigger, "light".into()).unwrap();
        loop {
            let v = plc.read(&reader, &names);
            let last = as_u32(&v[0]) == id && matches!(text(&v[1]).as_str(), "done" | "failed");
            snapshots.push(v);
            if last {
                break;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }
    assert!(snapshots.len() > 10, "{} snapshots", snapshots.len());
    let records: Vec<_> = (1..=3).map(|id| plc.station.get(id).unwrap()).collect();
    assert_eq!(records[1].status, Status::Failed);
    let mut valid = 0;
    for v in &snapshots {
        let result_id = as_u32(&v[3]);
        if v[2].value == Some(Variant::Boolean(true)) {
            // Valid: the figures are those of the measurement it names, the latest, done.
            valid += 1;
            assert_eq!(result_id, as_u32(&v[0]));
            assert_eq!(text(&v[1]), "done");
            let m = records[result_id as usize - 1].figures().unwrap().figures;
            assert_eq!(doubles(&v[4]), m.a_mm.to_vec());
            assert_eq!(doubles(&v[5]), [m.length_mm]);
            assert_eq!(doubles(&v[6]), [m.omega_deg]);
        } else {
            assert_eq!(result_id, 0, "an invalid result is cleared: {v:?}");
            assert_eq!(doubles(&v[4]), [0.0; 3]);
            assert_eq!(doubles(&v[5]), [0.0]);
        }
    }
    assert!(valid >= 2, "{valid} valid snapshots");
}
