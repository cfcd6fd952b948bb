//! Shared test fixtures: a simulated bay (truck sweep with ground truth and the true
//! calibration), station files, and a scanner link that replays the sweep with faults.

#![allow(dead_code)]

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use bedscan_pipeline::calibration::{from_rows, Calibration};
use bedscan_pipeline::measurement::BedFigures;
use bedscan_station::{LinkError, MeasurementRecord, ScannerLink, Station, StationConfig};

pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .canonicalize()
        .unwrap()
}

/// A simulated light-truck sweep of the bundled bay (the platform turns 2x faster than the
/// scene says, to keep debug-build tests quick), with its truth and true calibration.
pub struct Bay {
    pub dir: PathBuf,
    pub capture: Vec<u8>,
    pub frames: Arc<Vec<Vec<u8>>>,
    pub truth: BedFigures,
    pub calibration: PathBuf,
    /// The bay's encoder block (ticks per revolution, ticks at alpha = 0): params of the
    /// bay, which the truck pipelines do not default.
    pub ticks_per_rev: u32,
    pub zero_ticks: i64,
}

/// The bay, simulated once per test binary.
pub fn bay() -> &'static Bay {
    static BAY: OnceLock<Bay> = OnceLock::new();
    BAY.get_or_init(|| {
        let root = workspace_root();
        let mut scene =
            bedscan_sim::Scene::load(&root.join("pipelines/scenes/bay-light-truck.yaml")).unwrap();
        let speedup = 2.0;
        scene.platform.rate_deg_s *= speedup;
        if let Some(r) = scene.platform.ripple.as_mut() {
            r.amplitude_deg_s *= speedup;
            r.period_s /= speedup;
        }
        let sim = bedscan_sim::simulate(&scene).unwrap();
        let dir = std::env::temp_dir().join(format!("bedscan-station-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut cal =
            Calibration::from_world_from_rotation(from_rows(&sim.truth.world_from_rotation));
        cal.range_offset_m = sim.truth.sensor.range_bias_m;
        cal.range_offset_slope_m_per_deg = sim.truth.sensor.range_bias_slope_m_per_deg;
        let calibration = dir.join("calibration.yaml");
        cal.save(&calibration).unwrap();
        assert_eq!(
            sim.truth.sensor.dialect, "cola-a",
            "the fake link splits CoLa-A frames"
        );
        let frames: Vec<Vec<u8>> = sim
            .capture
            .split_inclusive(|&b| b == 0x03)
            .map(|f| f.to_vec())
            .collect();
        Bay {
            dir,
            capture: sim.capture.clone(),
            frames: Arc::new(frames),
            truth: sim.truth.bed.as_ref().unwrap().figures.clone(),
            calibration,
            ticks_per_rev: sim.truth.encoder.ticks_per_rev.expect("a telegram encoder"),
            zero_ticks: sim.truth.encoder.zero_ticks.expect("a telegram encoder"),
        }
    })
}

/// A station file for the bay in `dir` (archive `dir/archive`), with `extra` appended
/// (YAML, e.g. a `platform:` block) and `sweep` as the sweep block.
pub fn station_file(dir: &Path, sweep: &str, extra: &str) -> PathBuf {
    let root = workspace_root();
    let text = format!(
        "listen: 127.0.0.1:0\nscanner: {{ address: 127.0.0.1:2111, dialect: cola-a, retry_initial_s: 0.2, retry_max_s: 1, check_interval_s: 0.2 }}\ncalibration: {cal}\ntrucks:\n  light: {root}/pipelines/trucks/light.yaml\n  heavy: {root}/pipelines/trucks/heavy.yaml\nparams:\n  region_min: [-1.0, -0.5, -0.5]\n  ticks_per_rev: {ticks}\n  zero_ticks: {zero}\nsweep: {sweep}\narchive: {archive}\n{extra}",
        cal = bay().calibration.display(),
        root = root.display(),
        archive = dir.join("archive").display(),
        ticks = bay().ticks_per_rev,
        zero = bay().zero_ticks,
    );
    let path = dir.join("station.yaml");
    std::fs::write(&path, text).unwrap();
    path
}

pub const UNTIL_ALPHA: &str = "{ until_alpha_deg: 89.0, stall_timeout_s: 0.5, max_seconds: 60 }";

/// Faults of the [`FakeLink`], changeable while it runs.
#[derive(Clone, Debug, Default)]
pub struct FakeFaults {
    /// `connect` fails (connection refused).
    pub unreachable: bool,
    /// Close the connection after this many frames of a sweep.
    pub close_after: Option<usize>,
    /// Send nothing more after this many frames of a sweep.
    pub stall_after: Option<usize>,
    /// Leave out every n-th frame (scans lost in the stream).
    pub drop_every: Option<usize>,
    /// Panic after this many frames.
    pub panic_after: Option<usize>,
    /// Pause between frames.
    pub pace: Duration,
}

/// A scanner link that serves the bay's sweep from memory, with [`FakeFaults`].
pub struct FakeLink {
    pub frames: Arc<Vec<Vec<u8>>>,
    pub faults: Arc<Mutex<FakeFaults>>,
    pub connects: Arc<Mutex<u32>>,
    connected: bool,
    streaming: bool,
    sent: usize,
    position: usize,
}

impl FakeLink {
    pub fn new(faults: FakeFaults) -> FakeLink {
        FakeLink {
            frames: bay().frames.clone(),
            faults: Arc::new(Mutex::new(faults)),
            connects: Arc::new(Mutex::new(0)),
            connected: false,
            streaming: false,
            sent: 0,
            position: 0,
        }
    }
}

impl ScannerLink for FakeLink {
    fn address(&self) -> String {
        "fake:2111".into()
    }
    fn connect(&mut self) -> Result<String, LinkError> {
        *self.connects.lock().unwrap() += 1;
        if self.faults.lock().unwrap().unreachable {
            return Err(LinkError::Unreachable(
                "fake:2111: connection refused".into(),
            ));
        }
        self.connected = true;
        Ok("fake LMS111".into())
    }
    fn is_connected(&self) -> bool {
        self.connected
    }
    fn check(&mut self) -> Result<(), LinkError> {
        if self.faults.lock().unwrap().unreachable {
            self.connected = false;
            return Err(LinkError::Lost("fake:2111: reset".into()));
        }
        Ok(())
    }
    fn start_stream(&mut self) -> Result<(), LinkError> {
        self.streaming = true;
        self.sent = 0;
        self.position = 0;
        Ok(())
    }
    fn next_frame(&mut self, timeout: Duration) -> Result<Option<Vec<u8>>, LinkError> {
        let faults = self.faults.lock().unwrap().clone();
        if !self.connected || !self.streaming {
            return Err(LinkError::Lost("not streaming".into()));
        }
        if faults.close_after.is_some_and(|n| self.sent >= n) {
            self.connected = false;
            return Err(LinkError::Lost(
                "fake:2111: connection reset by peer".into(),
            ));
        }
        if faults.panic_after.is_some_and(|n| self.sent >= n) {
            panic!("fake link: injected panic");
        }
        if faults.stall_after.is_some_and(|n| self.sent >= n) || self.position >= self.frames.len()
        {
            std::thread::sleep(timeout);
            return Ok(None);
        }
        if let Some(n) = faults.drop_every {
            if self.position > 0 && self.position.is_multiple_of(n) {
                self.position += 1;
            }
        }
        if !faults.pace.is_zero() {
            std::thread::sleep(faults.pace);
        }
        let frame = self.frames.get(self.position).cloned();
        self.position += 1;
        self.sent += 1;
        Ok(frame)
    }
    fn stop_stream(&mut self) -> Result<(), LinkError> {
        self.streaming = false;
        Ok(())
    }
    fn close(&mut self) {
        self.connected = false;
        self.streaming = false;
    }
}

/// Starts a station on `file` with a fake link.
pub fn start(file: &Path, faults: FakeFaults) -> (Station, Arc<Mutex<FakeFaults>>) {
    let link = FakeLink::new(faults);
    let handle = link.faults.clone();
    let config = StationConfig::load(file).unwrap();
    (Station::start(config, Box::new(link)).unwrap(), handle)
}

/// Waits until measurement `id` is final (and, if `pictures`, its pictures are written).
pub fn wait_final(station: &Station, id: u64, pictures: bool) -> MeasurementRecord {
    let t0 = Instant::now();
    loop {
        let r = station.get(id).expect("the record exists");
        let pictures_done = !pictures
            || r.times.pictures_unix_s.is_some()
            || r.status != bedscan_station::Status::Done;
        if r.status.is_final() && pictures_done {
            return r;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(300),
            "measurement {id} did not end: {r:?}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Waits until `check` holds for the station's health.
pub fn wait_health(
    station: &Station,
    what: &str,
    check: impl Fn(&serde_json::Value) -> bool,
) -> serde_json::Value {
    let t0 = Instant::now();
    loop {
        let h = station.health();
        if check(&h) {
            return h;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "health never showed {what}: {h:#}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Every figure within what the truck pipelines reach on the bundled scenes (README
/// "Accuracy": worst 2.2 mm, 0.033 deg) with room for this coarser sweep.
pub fn assert_close_to_truth(measurement: &serde_json::Value, truth: &BedFigures) {
    let f = |k: &str| {
        measurement[k]
            .as_f64()
            .unwrap_or_else(|| panic!("{k} missing: {measurement:#}"))
    };
    for (key, value, limit) in [
        ("length_mm", truth.length_mm, 4.0),
        ("width_mm", truth.width_mm, 4.0),
        ("height_mm", truth.height_mm, 4.0),
        ("omega_deg", truth.omega_deg, 0.05),
    ] {
        assert!(
            (f(key) - value).abs() <= limit,
            "{key}: measured {} vs true {value}",
            f(key)
        );
    }
    for i in 0..3 {
        let a = measurement["a_mm"][i].as_f64().unwrap();
        assert!(
            (a - truth.a_mm[i]).abs() <= 4.0,
            "A[{i}]: measured {a} vs true {}",
            truth.a_mm[i]
        );
    }
}

/// Two measurements agree: same keys, same booleans and strings, numbers equal to 1e-9
/// relative. (Not bit for bit: the engine's parallel sums may round differently between
/// runs in the last bits of quality and sigma figures.)
pub fn assert_same_measurement(a: &serde_json::Value, b: &serde_json::Value, path: &str) {
    use serde_json::Value as J;
    match (a, b) {
        (J::Number(x), J::Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!(
                (x - y).abs() <= 1e-9 * x.abs().max(1.0),
                "{path}: {x} vs {y}"
            );
        }
        (J::Array(x), J::Array(y)) => {
            assert_eq!(x.len(), y.len(), "{path}");
            for (i, (x, y)) in x.iter().zip(y).enumerate() {
                assert_same_measurement(x, y, &format!("{path}[{i}]"));
            }
        }
        (J::Object(x), J::Object(y)) => {
            assert_eq!(
                x.keys().collect::<Vec<_>>(),
                y.keys().collect::<Vec<_>>(),
                "{path}"
            );
            for (k, v) in x {
                assert_same_measurement(v, &y[k], &format!("{path}.{k}"));
            }
        }
        _ => assert_eq!(a, b, "{path}"),
    }
}

/// One HTTP/1.1 request; returns the status and the body.
pub fn http(addr: SocketAddr, method: &str, path: &str, body: &str) -> (u16, String) {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    )
    .unwrap();
    let mut response = String::new();
    s.read_to_string(&mut response).unwrap();
    let status = response[9..12].parse().unwrap();
    let body = response
        .split_once("\r\n\r\n")
        .map_or("", |(_, b)| b)
        .to_string();
    (status, body)
}

pub fn json(text: &str) -> serde_json::Value {
    serde_json::from_str(text).unwrap_or_else(|e| panic!("{e}: {text}"))
}

/// A runtime of the test's own for a front-end server (Modbus, OPC UA, HTTP).
pub fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap()
}

/// The bay's sweep served by the scanner emulator (20x speed) on a free port of 127.0.0.1,
/// and the station config of a station file in `dir` (with `extra`) that records from it.
pub fn emulated_bay(dir: &Path, extra: &str) -> (bedscan_scanner::Emulator, StationConfig) {
    let recording = Arc::new(
        bedscan_scanner::Recording::from_bytes(&bay().capture, "bay-light-truck").unwrap(),
    );
    let options = bedscan_scanner::EmulatorOptions {
        speed: 20.0,
        ..Default::default()
    };
    let emulator = bedscan_scanner::Emulator::start(recording, "127.0.0.1:0", options).unwrap();
    let file = station_file(dir, UNTIL_ALPHA, extra);
    let text = std::fs::read_to_string(&file)
        .unwrap()
        .replace("127.0.0.1:2111", &emulator.addr().to_string());
    std::fs::write(&file, text).unwrap();
    (emulator, StationConfig::load(&file).unwrap())
}
