//! `STATION.yaml`: what one bay's station service needs. Read with the engine's YAML tree
//! ([`bedscan_pipeline::yaml`]), so every error names file:line:column, and checked like a
//! pipeline: unknown keys are rejected, and every truck pipeline must validate with the
//! station's params (`bedscan station --check`).
//!
//! Relative paths in the file (calibration, trucks, archive) are relative to the station
//! file's own directory, so the service does not depend on its working directory.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use bedscan_pipeline::config::{ConfigError, ConfigErrors, Pipeline};
use bedscan_pipeline::yaml::{self, Mark, Node};
use bedscan_pipeline::Registry;
use serde::Deserialize;

use crate::modbus::{ModbusConfig, ModbusSettings};
use crate::opcua::{OpcuaConfig, OpcuaSettings};

/// The station file as written.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StationFile {
    /// HTTP address the API and the operator page listen on (`0.0.0.0:8080`).
    pub listen: String,
    pub scanner: ScannerConfig,
    /// The calibration file `pipelines/calibrate.yaml` wrote for this bay.
    pub calibration: String,
    /// A calibration older than this is reported as stale (`/health`, and a warning on
    /// every measurement). Default: no limit.
    #[serde(default)]
    pub calibration_max_age_days: Option<f64>,
    /// Truck type name -> pipeline file.
    pub trucks: BTreeMap<String, String>,
    /// The bay's pipeline params, as `bedscan run --set` takes them: a pipeline param
    /// (`region_min: [..]`) or one stage option (`deskew.sign: -1`). Applied to every truck.
    #[serde(default)]
    pub params: BTreeMap<String, serde_json::Value>,
    pub sweep: SweepConfig,
    /// Commands that start and stop the platform's motor around a sweep.
    #[serde(default)]
    pub platform: Option<PlatformConfig>,
    /// Folder of the archive: one sub-folder per measurement.
    pub archive: String,
    /// A Modbus TCP server for the loading robot's PLC (docs/robot-interface.md).
    #[serde(default)]
    pub modbus: Option<ModbusConfig>,
    /// An OPC UA server for the loading robot's PLC (docs/robot-interface.md).
    #[serde(default)]
    pub opcua: Option<OpcuaConfig>,
}

/// CoLa dialect of the scanner's port.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum DialectChoice {
    /// Ask the device (the client detects the answer's framing).
    Auto,
    ColaA,
    ColaB,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScannerConfig {
    /// `HOST:PORT` or `HOST` (then 2111 for CoLa-A, 2112 for CoLa-B).
    pub address: String,
    #[serde(default = "default_dialect")]
    pub dialect: DialectChoice,
    /// Seconds to wait for the TCP connection and each SOPAS answer.
    #[serde(default = "default_connect_timeout_s")]
    pub connect_timeout_s: f64,
    /// First wait before reconnecting after a failure, seconds; it doubles up to
    /// `retry_max_s`.
    #[serde(default = "default_retry_initial_s")]
    pub retry_initial_s: f64,
    #[serde(default = "default_retry_max_s")]
    pub retry_max_s: f64,
    /// While idle, check the connection this often (seconds), so `/health` notices a
    /// scanner that went away.
    #[serde(default = "default_check_interval_s")]
    pub check_interval_s: f64,
}

/// When a sweep ends: give exactly one of `until_alpha_deg` and `seconds`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepConfig {
    /// End at the first scan whose platform angle (from the telegrams' encoder block, with
    /// the truck pipeline's `deskew` settings) reaches this angle, degrees.
    #[serde(default)]
    pub until_alpha_deg: Option<f64>,
    /// End after this many seconds on the scanner's clock (telegram stamps).
    #[serde(default)]
    pub seconds: Option<f64>,
    /// A sweep that has not ended after this many seconds of wall time fails.
    #[serde(default = "default_max_seconds")]
    pub max_seconds: f64,
    /// No telegram for this long (seconds, wall time) fails the sweep as stalled.
    #[serde(default = "default_stall_timeout_s")]
    pub stall_timeout_s: f64,
    /// Largest share of scans lost in the stream (scan counter gaps) or unreadable
    /// before the sweep fails (0..1).
    #[serde(default = "default_max_loss_fraction")]
    pub max_loss_fraction: f64,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlatformConfig {
    #[serde(default)]
    pub start: Option<HookConfig>,
    #[serde(default)]
    pub stop: Option<HookConfig>,
}

/// A command run around a sweep. A non-zero exit, or no exit within the timeout (the
/// command is killed), fails the measurement with the command's stderr.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HookConfig {
    /// A list (program and arguments, run directly) or a string (run by `sh -c`).
    pub command: HookCommand,
    #[serde(default = "default_hook_timeout_s")]
    pub timeout_s: f64,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(untagged)]
pub enum HookCommand {
    Shell(String),
    Argv(Vec<String>),
}

fn default_dialect() -> DialectChoice {
    DialectChoice::Auto
}
fn default_connect_timeout_s() -> f64 {
    3.0
}
fn default_retry_initial_s() -> f64 {
    1.0
}
fn default_retry_max_s() -> f64 {
    30.0
}
fn default_check_interval_s() -> f64 {
    5.0
}
fn default_max_seconds() -> f64 {
    120.0
}
fn default_stall_timeout_s() -> f64 {
    2.0
}
fn default_max_loss_fraction() -> f64 {
    0.01
}
fn default_hook_timeout_s() -> f64 {
    10.0
}

/// How a sweep ends.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SweepEnd {
    UntilAlphaDeg(f64),
    Seconds(f64),
}

/// A checked station file, paths resolved.
#[derive(Clone, Debug)]
pub struct StationConfig {
    /// The station file.
    pub file: PathBuf,
    pub listen: SocketAddr,
    pub scanner: ScannerConfig,
    /// `HOST:PORT` with the default port filled in.
    pub scanner_address: String,
    pub calibration: PathBuf,
    pub calibration_max_age: Option<Duration>,
    /// Truck type -> pipeline file (resolved), with where the entry is written.
    pub trucks: BTreeMap<String, (PathBuf, Mark)>,
    /// The params as `name=value` overrides, with where each is written.
    pub params: Vec<(String, Mark)>,
    pub sweep_end: SweepEnd,
    pub sweep: SweepConfig,
    pub platform_start: Option<HookConfig>,
    pub platform_stop: Option<HookConfig>,
    pub archive: PathBuf,
    /// The Modbus TCP server, when the file has a `modbus:` block.
    pub modbus: Option<ModbusSettings>,
    /// The OPC UA server, when the file has an `opcua:` block.
    pub opcua: Option<OpcuaSettings>,
}

impl StationConfig {
    /// Reads and checks a station file (not the truck pipelines: see [`Self::check_trucks`]).
    pub fn load(path: &Path) -> Result<StationConfig, ConfigErrors> {
        let root = yaml::parse_file(path).map_err(|e| ConfigError::new(&e.mark, e.message))?;
        let file: StationFile = yaml::from_node(&root).map_err(|e| {
            let mark = e.mark.clone().unwrap_or_else(|| root.mark.clone());
            let mut err = ConfigError::new(&mark, e.message.clone());
            // An unknown field's help is the nearest field of the map it is in.
            err.help = e.help.clone().or_else(|| {
                e.message
                    .starts_with("unknown field `")
                    .then(|| "see docs/station.md for the keys of a station file".into())
            });
            ConfigErrors::from(err)
        })?;
        let dir = path
            .parent()
            .filter(|d| !d.as_os_str().is_empty())
            .unwrap_or(Path::new("."))
            .to_path_buf();
        let resolve = |p: &str| -> PathBuf {
            let p = Path::new(p);
            if p.is_absolute() {
                p.to_path_buf()
            } else {
                dir.join(p)
            }
        };
        let at = |keys: &[&str]| -> Mark {
            let mut node = &root;
            for k in keys {
                match node.get(k) {
                    Some(n) => node = n,
                    None => break,
                }
            }
            node.mark.clone()
        };
        // Where a map's key is written (for errors about the key itself).
        let key_mark = |map: &str, key: &str| -> Mark {
            root.get(map)
                .and_then(Node::as_map)
                .and_then(|m| m.iter().find(|(k, _)| k.as_str() == Some(key)))
                .map_or_else(|| at(&[map]), |(k, _)| k.mark.clone())
        };
        let mut errors = vec![];

        let listen = match file.listen.parse::<SocketAddr>() {
            Ok(a) => Some(a),
            Err(e) => {
                errors.push(
                    ConfigError::new(&at(&["listen"]), format!("`listen: {}`: {e}", file.listen))
                        .help("give an IP address and a port, e.g. `0.0.0.0:8080`"),
                );
                None
            }
        };

        let scanner_address = match scanner_address(&file.scanner) {
            Ok(a) => a,
            Err(message) => {
                errors.push(ConfigError::new(&at(&["scanner", "address"]), message));
                String::new()
            }
        };
        let s = &file.scanner;
        for (name, value) in [
            ("connect_timeout_s", s.connect_timeout_s),
            ("retry_initial_s", s.retry_initial_s),
            ("retry_max_s", s.retry_max_s),
            ("check_interval_s", s.check_interval_s),
        ] {
            if !(value.is_finite() && value > 0.0) {
                errors.push(ConfigError::new(
                    &at(&["scanner", name]),
                    format!("`{name}: {value}`: must be a positive number of seconds"),
                ));
            }
        }
        if s.retry_max_s < s.retry_initial_s {
            errors.push(ConfigError::new(
                &at(&["scanner", "retry_max_s"]),
                "`retry_max_s` must be at least `retry_initial_s`",
            ));
        }

        let calibration_max_age = match file.calibration_max_age_days {
            Some(d) if d.is_finite() && d > 0.0 => Some(Duration::from_secs_f64(d * 86400.0)),
            Some(d) => {
                errors.push(ConfigError::new(
                    &at(&["calibration_max_age_days"]),
                    format!("`calibration_max_age_days: {d}`: must be a positive number of days"),
                ));
                None
            }
            None => None,
        };

        let mut trucks = BTreeMap::new();
        if file.trucks.is_empty() {
            errors.push(
                ConfigError::new(&at(&["trucks"]), "`trucks` names no truck type")
                    .help("add `NAME: path/to/truck-pipeline.yaml` for each truck type of the bay"),
            );
        }
        for (name, pipeline) in &file.trucks {
            let mark = key_mark("trucks", name);
            if name.is_empty()
                || !name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
            {
                errors.push(ConfigError::new(
                    &mark,
                    format!("truck type `{name}`: use letters, digits, `-`, `_` and `.` only"),
                ));
            }
            let resolved = resolve(pipeline);
            if !resolved.is_file() {
                errors.push(
                    ConfigError::new(
                        &at(&["trucks", name]),
                        format!("truck `{name}`: pipeline {} not found", resolved.display()),
                    )
                    .help("paths in a station file are relative to the station file"),
                );
            }
            trucks.insert(name.clone(), (resolved, mark));
        }

        let mut params = vec![];
        for (key, value) in &file.params {
            let mark = key_mark("params", key);
            // JSON is YAML flow syntax: the override parses back to the same value and type.
            let text = match value {
                serde_json::Value::Null => "null".to_string(),
                v => v.to_string(),
            };
            params.push((format!("{key}={text}"), mark));
        }

        let sw = &file.sweep;
        let sweep_end = match (sw.until_alpha_deg, sw.seconds) {
            (Some(a), None) if a.is_finite() => Some(SweepEnd::UntilAlphaDeg(a)),
            (None, Some(t)) if t.is_finite() && t > 0.0 => Some(SweepEnd::Seconds(t)),
            (Some(_), Some(_)) | (None, None) => {
                errors.push(ConfigError::new(
                    &at(&["sweep"]),
                    "`sweep` needs exactly one of `until_alpha_deg` and `seconds`",
                ));
                None
            }
            _ => {
                errors.push(ConfigError::new(
                    &at(&["sweep"]),
                    "`until_alpha_deg` must be a finite angle, `seconds` a positive duration",
                ));
                None
            }
        };
        for (name, value) in [
            ("max_seconds", sw.max_seconds),
            ("stall_timeout_s", sw.stall_timeout_s),
        ] {
            if !(value.is_finite() && value > 0.0) {
                errors.push(ConfigError::new(
                    &at(&["sweep", name]),
                    format!("`{name}: {value}`: must be a positive number of seconds"),
                ));
            }
        }
        if !(0.0..=1.0).contains(&sw.max_loss_fraction) {
            errors.push(ConfigError::new(
                &at(&["sweep", "max_loss_fraction"]),
                format!(
                    "`max_loss_fraction: {}`: must be within 0..1",
                    sw.max_loss_fraction
                ),
            ));
        }

        let (platform_start, platform_stop) = match &file.platform {
            Some(p) => (p.start.clone(), p.stop.clone()),
            None => (None, None),
        };
        for (which, hook) in [("start", &platform_start), ("stop", &platform_stop)] {
            if let Some(h) = hook {
                let empty = match &h.command {
                    HookCommand::Shell(s) => s.trim().is_empty(),
                    HookCommand::Argv(v) => v.is_empty() || v[0].is_empty(),
                };
                if empty {
                    errors.push(ConfigError::new(
                        &at(&["platform", which, "command"]),
                        format!("platform `{which}`: the command is empty"),
                    ));
                }
                if !(h.timeout_s.is_finite() && h.timeout_s > 0.0) {
                    errors.push(ConfigError::new(
                        &at(&["platform", which, "timeout_s"]),
                        format!(
                            "platform `{which}`: `timeout_s` must be a positive number of seconds"
                        ),
                    ));
                }
            }
        }

        let modbus = file.modbus.as_ref().and_then(|m| {
            let names: Vec<&str> = file.trucks.keys().map(String::as_str).collect();
            m.check(&names)
                .map_err(|problems| {
                    for (key, message) in problems {
                        errors.push(ConfigError::new(&at(&["modbus", &key]), message));
                    }
                })
                .ok()
        });

        let opcua = file.opcua.as_ref().and_then(|o| {
            o.check(&dir)
                .map_err(|problems| {
                    for (key, message) in problems {
                        errors.push(ConfigError::new(&at(&["opcua", &key]), message));
                    }
                })
                .ok()
        });

        if !errors.is_empty() {
            return Err(ConfigErrors(errors));
        }
        Ok(StationConfig {
            file: path.to_path_buf(),
            listen: listen.expect("checked"),
            scanner_address,
            scanner: file.scanner.clone(),
            calibration: resolve(&file.calibration),
            calibration_max_age,
            trucks,
            params,
            sweep_end: sweep_end.expect("checked"),
            sweep: file.sweep.clone(),
            platform_start,
            platform_stop,
            archive: resolve(&file.archive),
            modbus,
            opcua,
        })
    }

    /// The `--set` list for a truck pipeline run on `capture` with `calibration`: the
    /// station's params, then the capture and the calibration (which no param may replace).
    pub fn sets(&self, capture: &Path, calibration: &Path) -> Vec<String> {
        self.params
            .iter()
            .map(|(s, _)| s.clone())
            .chain([
                format!("capture={}", capture.display()),
                "encoder=".to_string(),
                format!("calibration={}", calibration.display()),
            ])
            .collect()
    }

    /// Loads the truck pipeline of `truck` with the station's params (errors about a param
    /// point at the station file's `params:` entry).
    pub fn truck_pipeline(
        &self,
        truck: &str,
        capture: &Path,
        calibration: &Path,
    ) -> Result<Pipeline, ConfigErrors> {
        let (path, mark) = self.trucks.get(truck).ok_or_else(|| {
            ConfigError::new(
                &Mark::new(&self.file.display().to_string().into(), 1, 1),
                format!("unknown truck type `{truck}`"),
            )
        })?;
        Pipeline::load(path, &self.sets(capture, calibration))
            .map_err(|e| self.blame(truck, mark, e))
    }

    /// Checks that every truck pipeline validates with the station's params (what
    /// `bedscan station --check` does); returns the plans' warnings.
    pub fn check_trucks(&self, registry: &Registry) -> Result<Vec<String>, ConfigErrors> {
        let mut errors = vec![];
        let mut warnings = vec![];
        // Validation opens nothing costly: a placeholder capture is enough.
        let capture = self.archive.join("capture.cola");
        for (truck, (_, mark)) in &self.trucks {
            match self
                .truck_pipeline(truck, &capture, &self.calibration)
                .and_then(|p| p.validate(registry).map_err(|e| self.blame(truck, mark, e)))
            {
                Ok(plan) => warnings.extend(
                    plan.warnings
                        .iter()
                        .map(|w| format!("truck `{truck}`: {w}")),
                ),
                Err(mut e) => errors.append(&mut e.0),
            }
        }
        if !self.calibration.is_file() {
            warnings.push(format!(
                "the calibration file {} does not exist yet: run pipelines/calibrate.yaml with --set calibration={} before measuring",
                self.calibration.display(),
                self.calibration.display()
            ));
        }
        if errors.is_empty() {
            Ok(warnings)
        } else {
            Err(ConfigErrors(errors))
        }
    }

    /// A truck pipeline's errors, said from the station's point of view: an error in a
    /// `--set` the station made points at the station file's params entry.
    fn blame(&self, truck: &str, truck_mark: &Mark, errors: ConfigErrors) -> ConfigErrors {
        let mut out = vec![];
        for mut e in errors.0 {
            let from_set = e
                .mark
                .as_ref()
                .is_some_and(|m| m.file.starts_with("--set "));
            if from_set {
                let text = e
                    .mark
                    .as_ref()
                    .map(|m| m.file[6..].to_string())
                    .unwrap_or_default();
                let param = self.params.iter().find(|(s, _)| *s == text);
                e.mark = Some(param.map_or_else(|| truck_mark.clone(), |(_, m)| m.clone()));
                e.message = format!("truck `{truck}`: params: {}", e.message);
            } else {
                e.message = format!("truck `{truck}` (station {}): {}", truck_mark, e.message);
            }
            out.push(e);
        }
        ConfigErrors(out)
    }
}

/// `HOST:PORT`, with the dialect's default port when none is given.
fn scanner_address(s: &ScannerConfig) -> Result<String, String> {
    let a = s.address.trim();
    if a.is_empty() {
        return Err("`scanner.address` is empty: give the scanner's HOST or HOST:PORT".into());
    }
    let has_port = a.rsplit_once(':').is_some_and(|(host, port)| {
        !host.is_empty() && !host.ends_with(':') && port.parse::<u16>().is_ok()
    }) && !(a.starts_with('[') && a.ends_with(']'));
    if has_port {
        return Ok(a.to_string());
    }
    let port = match s.dialect {
        DialectChoice::ColaA => 2111,
        DialectChoice::ColaB => 2112,
        DialectChoice::Auto => {
            return Err(format!(
                "`scanner.address: {a}` has no port: give HOST:PORT, or a dialect (CoLa-A uses 2111, CoLa-B 2112)"
            ))
        }
    };
    Ok(format!("{a}:{port}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    const GOOD: &str = "listen: 127.0.0.1:0\nscanner: { address: 10.0.0.2, dialect: cola-b }\ncalibration: cal.yaml\ntrucks: { light: t.yaml }\nparams: { region_min: [-1, -1, -0.5], deskew.sign: 1 }\nsweep: { until_alpha_deg: 89.5 }\narchive: archive\n";

    #[test]
    fn a_good_file_resolves_paths_ports_and_params() {
        let dir = tempfile::tempdir().unwrap();
        write(dir.path(), "t.yaml", "name: t\n");
        let p = write(dir.path(), "station.yaml", GOOD);
        let c = StationConfig::load(&p).unwrap();
        assert_eq!(c.scanner_address, "10.0.0.2:2112");
        assert_eq!(c.archive, dir.path().join("archive"));
        assert_eq!(c.calibration, dir.path().join("cal.yaml"));
        assert_eq!(c.sweep_end, SweepEnd::UntilAlphaDeg(89.5));
        let sets: Vec<&str> = c.params.iter().map(|(s, _)| s.as_str()).collect();
        assert_eq!(sets, ["deskew.sign=1", "region_min=[-1,-1,-0.5]"]);
        assert_eq!(c.trucks["light"].0, dir.path().join("t.yaml"));
    }

    #[test]
    fn errors_name_line_and_column() {
        let dir = tempfile::tempdir().unwrap();
        write(dir.path(), "t.yaml", "name: t\n");
        let bad = GOOD.replace("archive: archive", "archiv: archive");
        let e = StationConfig::load(&write(dir.path(), "s.yaml", &bad)).unwrap_err();
        assert_eq!(e.0[0].line_col(), Some((7, 1)), "{e}");
        assert!(e.to_string().contains("did you mean `archive`"), "{e}");

        // A misspelled key inside a block gets the nearest key of that block.
        let bad = GOOD.replace("dialect: cola-b", "dialekt: cola-b");
        let e = StationConfig::load(&write(dir.path(), "s.yaml", &bad)).unwrap_err();
        assert!(e.to_string().contains("did you mean `dialect`"), "{e}");

        let bad = GOOD.replace("dialect: cola-b", "dialect: cola-c");
        let e = StationConfig::load(&write(dir.path(), "s.yaml", &bad)).unwrap_err();
        assert!(e.to_string().contains("unknown variant `cola-c`"), "{e}");
        assert_eq!(e.0[0].line_col(), Some((2, 40)), "{e}");

        let bad = GOOD
            .replace("until_alpha_deg: 89.5", "until_alpha_deg: 89.5, seconds: 3")
            .replace("listen: 127.0.0.1:0", "listen: nowhere")
            .replace("t.yaml", "missing.yaml");
        let e = StationConfig::load(&write(dir.path(), "s.yaml", &bad)).unwrap_err();
        let text = e.to_string();
        assert_eq!(e.0.len(), 3, "{text}");
        assert!(text.contains("s.yaml:1:9: `listen: nowhere`"), "{text}");
        assert!(text.contains("missing.yaml not found"), "{text}");
        assert!(
            text.contains("exactly one of `until_alpha_deg` and `seconds`"),
            "{text}"
        );

        let bad = GOOD.replace("address: 10.0.0.2, dialect: cola-b", "address: 10.0.0.2");
        let e = StationConfig::load(&write(dir.path(), "s.yaml", &bad)).unwrap_err();
        assert!(e.to_string().contains("has no port"), "{e}");
    }
}
