//! The [`Station`] handle: the measurement state machine, the history and the health of one
//! bay, independent of any front-end. One worker thread owns the scanner link and runs one
//! measurement at a time; every front-end (HTTP today) calls the handle.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use bedscan_pipeline::stream::StreamingRun;
use bedscan_pipeline::Registry;
use serde::Serialize;
use serde_json::json;
use tokio::sync::watch;

use crate::archive::{self, Archive};
use crate::config::{StationConfig, SweepEnd};
use crate::hooks::run_hook;
use crate::link::{LinkError, ScannerLink};
use crate::process::{finish_streaming, run_truck_pipeline, start_streaming, write_pictures};
use crate::record::{unix_now, Failure, FailureKind, MeasurementRecord, Status, SweepStats, Times};
use crate::sweep::{self, EncoderAngle, SweepError, SweepPlan};

/// Why a measurement could not be started.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum TriggerError {
    /// One is running (the robot asks again when it is final).
    #[error("measurement {0} is still running: wait until it is done or failed")]
    Busy(u64),
    #[error("unknown truck type `{truck}`: the station knows {}", known.join(", "))]
    UnknownTruck { truck: String, known: Vec<String> },
    #[error("the station is stopping")]
    Stopping,
    #[error("{0}")]
    Archive(String),
}

/// The scanner connection as `/health` shows it.
#[derive(Clone, Debug, Serialize)]
pub struct ScannerHealth {
    pub address: String,
    /// `connecting`, `connected`, `streaming` (a sweep is being recorded) or `retrying`
    /// (unreachable or lost: the next attempt is at `next_attempt_unix_s`).
    pub state: &'static str,
    /// The device's name, once connected.
    pub device: Option<String>,
    /// Since when the state holds.
    pub since_unix_s: f64,
    pub last_error: Option<String>,
    pub last_error_unix_s: Option<f64>,
    pub next_attempt_unix_s: Option<f64>,
    /// Failed connection attempts since the last success.
    pub failed_attempts: u32,
}

struct State {
    records: BTreeMap<u64, MeasurementRecord>,
    next_id: u64,
    current: Option<u64>,
    scanner: ScannerHealth,
}

struct Shared {
    config: StationConfig,
    archive: Archive,
    state: Mutex<State>,
    changes: watch::Sender<u64>,
    stop: AtomicBool,
    started_unix_s: f64,
    startup_warnings: Vec<String>,
    pictures: Mutex<Vec<JoinHandle<()>>>,
    /// Held while a record is written (see [`Shared::update`]).
    writing: Mutex<()>,
}

enum Command {
    Measure(u64),
    Stop,
}

/// A running station. Cheap to share (`Arc<Station>`); every method is quick (no I/O beyond
/// a record file), so front-ends can call it from async code.
pub struct Station {
    shared: Arc<Shared>,
    commands: mpsc::Sender<Command>,
    worker: Mutex<Option<JoinHandle<()>>>,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, State> {
        // The worker catches panics; the state stays consistent even if one poisoned it.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn notify(&self) {
        self.changes.send_modify(|v| *v += 1);
    }

    /// Changes a record: with `persist`, the new record is written to the archive first and
    /// only then replaces the served one (what a client reads is on disk). A final status
    /// ends the station's current measurement. Every subscriber is told. Returns the new
    /// record.
    fn update(
        &self,
        id: u64,
        persist: bool,
        change: impl FnOnce(&mut MeasurementRecord),
    ) -> Option<MeasurementRecord> {
        // One writer at a time, so the last record written is the newest.
        let _writing = self.writing.lock().unwrap_or_else(|p| p.into_inner());
        let mut record = self.lock().records.get(&id)?.clone();
        change(&mut record);
        if persist {
            if let Err(e) = self.archive.write_record(&record) {
                tracing::error!("measurement {id}: {e}");
            }
        }
        {
            let mut st = self.lock();
            if record.status.is_final() && st.current == Some(id) {
                st.current = None;
            }
            st.records.insert(id, record.clone());
        }
        self.notify();
        Some(record)
    }

    fn scanner(&self, change: impl FnOnce(&mut ScannerHealth)) {
        change(&mut self.lock().scanner);
        self.notify();
    }

    /// Fails a measurement: its reason is the record's error, nothing is published as a
    /// result, `FAILED.txt` (written first) says why.
    fn fail(&self, id: u64, failure: Failure) {
        let Failure {
            kind,
            message: error,
        } = failure;
        tracing::warn!("measurement {id} failed: {error}");
        let folder = self.archive.folder(id);
        let Some(mut failed) = self.lock().records.get(&id).cloned() else {
            return;
        };
        failed.error = Some(error.clone());
        failed.set_failure(kind);
        if let Err(e) = self.archive.mark_failed(&failed) {
            tracing::error!("measurement {id}: {e}");
        }
        self.update(id, true, |r| {
            r.status = Status::Failed;
            r.error = Some(error);
            r.set_failure(kind);
            r.measurement = None;
            r.times.published_unix_s = Some(unix_now());
            r.files = list_files(&folder);
        });
    }
}

/// The files of a measurement folder, sorted (temporary files left out).
fn list_files(folder: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(folder)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| e.file_type().is_ok_and(|t| t.is_file()))
        .filter_map(|e| e.file_name().to_str().map(str::to_string))
        .filter(|n| !n.starts_with('.'))
        .collect();
    names.sort();
    names
}

impl Station {
    /// Opens the archive (ids continue after the highest one in it), and starts the worker,
    /// which connects to the scanner at once and keeps retrying with backoff.
    pub fn start(config: StationConfig, link: Box<dyn ScannerLink>) -> Result<Station, String> {
        let opened = Archive::open(&config.archive)?;
        for w in &opened.warnings {
            tracing::warn!("{w}");
        }
        let now = unix_now();
        let scanner = ScannerHealth {
            address: link.address(),
            state: "connecting",
            device: None,
            since_unix_s: now,
            last_error: None,
            last_error_unix_s: None,
            next_attempt_unix_s: None,
            failed_attempts: 0,
        };
        let shared = Arc::new(Shared {
            config,
            archive: opened.archive,
            state: Mutex::new(State {
                records: opened.records.into_iter().map(|r| (r.id, r)).collect(),
                next_id: opened.next_id,
                current: None,
                scanner,
            }),
            changes: watch::channel(0).0,
            stop: AtomicBool::new(false),
            started_unix_s: now,
            startup_warnings: opened.warnings,
            pictures: Mutex::new(vec![]),
            writing: Mutex::new(()),
        });
        let (commands, receiver) = mpsc::channel();
        let worker_shared = shared.clone();
        let worker = std::thread::Builder::new()
            .name("station-worker".into())
            .spawn(move || Worker::new(worker_shared, link).run(receiver))
            .map_err(|e| format!("cannot start the station's worker thread: {e}"))?;
        Ok(Station {
            shared,
            commands,
            worker: Mutex::new(Some(worker)),
        })
    }

    pub fn config(&self) -> &StationConfig {
        &self.shared.config
    }

    /// Starts a measurement of a truck of type `truck_type`; returns its id at once. The
    /// record is `recording` until the sweep is recorded, then `processing`, then `done`
    /// or `failed`.
    pub fn trigger(&self, truck_type: &str) -> Result<u64, TriggerError> {
        if self.shared.stop.load(Ordering::Relaxed) {
            return Err(TriggerError::Stopping);
        }
        if !self.shared.config.trucks.contains_key(truck_type) {
            return Err(TriggerError::UnknownTruck {
                truck: truck_type.to_string(),
                known: self.shared.config.trucks.keys().cloned().collect(),
            });
        }
        let record = {
            let mut st = self.shared.lock();
            if let Some(id) = st.current {
                return Err(TriggerError::Busy(id));
            }
            let id = st.next_id;
            self.shared
                .archive
                .create(id)
                .map_err(TriggerError::Archive)?;
            let record = MeasurementRecord {
                id,
                status: Status::Recording,
                truck_type: truck_type.to_string(),
                measurement: None,
                warnings: vec![],
                error: None,
                failure: None,
                error_code: None,
                files: vec![],
                times: Times {
                    requested_unix_s: unix_now(),
                    ..Default::default()
                },
                latency_ms: None,
                sweep: SweepStats::default(),
                provenance: serde_json::Value::Null,
            };
            self.shared
                .archive
                .write_record(&record)
                .map_err(TriggerError::Archive)?;
            st.next_id += 1;
            st.current = Some(id);
            st.records.insert(id, record.clone());
            record
        };
        self.shared.notify();
        if self.commands.send(Command::Measure(record.id)).is_err() {
            self.shared.fail(
                record.id,
                Failure::new(FailureKind::Internal, "the station's worker is not running"),
            );
            return Err(TriggerError::Stopping);
        }
        Ok(record.id)
    }

    /// The record of measurement `id`.
    pub fn get(&self, id: u64) -> Option<MeasurementRecord> {
        self.shared.lock().records.get(&id).cloned()
    }

    /// The newest measurement (any status), or the newest with `status`.
    pub fn latest(&self, status: Option<Status>) -> Option<MeasurementRecord> {
        let st = self.shared.lock();
        st.records
            .values()
            .rev()
            .find(|r| status.is_none_or(|s| r.status == s))
            .cloned()
    }

    /// The newest `limit` measurements, newest first.
    pub fn list(&self, limit: usize) -> Vec<MeasurementRecord> {
        self.shared
            .lock()
            .records
            .values()
            .rev()
            .take(limit)
            .cloned()
            .collect()
    }

    /// The path of file `name` of measurement `id`, if the record lists it.
    pub fn file(&self, id: u64, name: &str) -> Option<PathBuf> {
        let st = self.shared.lock();
        let r = st.records.get(&id)?;
        r.files
            .iter()
            .any(|f| f == name)
            .then(|| self.shared.archive.folder(id).join(name))
    }

    /// A counter that changes whenever a record or the health changes (`changed().await`).
    pub fn subscribe(&self) -> watch::Receiver<u64> {
        self.shared.changes.subscribe()
    }

    /// True once [`Station::shutdown`] was called.
    pub fn is_stopping(&self) -> bool {
        self.shared.stop.load(Ordering::Relaxed)
    }

    /// The station's health: scanner connection, calibration file and age, busy or not.
    pub fn health(&self) -> serde_json::Value {
        let config = &self.shared.config;
        let (scanner, current, count, next_id, latest_done, latest_final) = {
            let st = self.shared.lock();
            let current = st
                .current
                .and_then(|id| st.records.get(&id))
                .map(|r| (r.id, r.status));
            let latest_done = st
                .records
                .values()
                .rev()
                .find(|r| r.status == Status::Done)
                .cloned();
            let latest_final = st
                .records
                .values()
                .rev()
                .find(|r| r.status.is_final())
                .cloned();
            (
                st.scanner.clone(),
                current,
                st.records.len(),
                st.next_id,
                latest_done,
                latest_final,
            )
        };
        let now = unix_now();
        let calibration =
            calibration_health(config, now, latest_done.as_ref(), latest_final.as_ref());
        let mut problems = vec![];
        if scanner.state == "retrying" {
            problems.push(format!(
                "scanner {}: {}",
                scanner.address,
                scanner.last_error.as_deref().unwrap_or("not connected")
            ));
        }
        if let Some(p) = calibration["problem"].as_str() {
            problems.push(p.to_string());
        }
        json!({
            "status": if problems.is_empty() { "ok" } else { "degraded" },
            "problems": problems,
            "busy": current.is_some(),
            "state": current.map_or("idle", |(_, s)| match s { Status::Recording => "recording", _ => "processing" }),
            "current": current.map(|(id, _)| id),
            "scanner": scanner,
            "calibration": calibration,
            "archive": { "folder": self.shared.archive.root, "measurements": count, "next_id": next_id },
            "trucks": config.trucks.keys().collect::<Vec<_>>(),
            "station_file": config.file,
            "started_unix_s": self.shared.started_unix_s,
            "uptime_s": now - self.shared.started_unix_s,
            "startup_warnings": self.shared.startup_warnings,
            "version": env!("CARGO_PKG_VERSION"),
        })
    }

    /// Stops the station: a running sweep fails ("the station is stopping"), the worker and
    /// the picture threads are joined. Idempotent.
    pub fn shutdown(&self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        let _ = self.commands.send(Command::Stop);
        if let Some(worker) = self.worker.lock().unwrap_or_else(|p| p.into_inner()).take() {
            let _ = worker.join();
        }
        let pictures: Vec<_> = self
            .shared
            .pictures
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .drain(..)
            .collect();
        for p in pictures {
            let _ = p.join();
        }
        self.shared.notify();
    }
}

impl Drop for Station {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// The calibration file, its age, and what the latest measurement's report said of it
/// (`latest`: the latest done; `latest_final`: the latest done or failed, whose ground check
/// may have refused the calibration).
fn calibration_health(
    config: &StationConfig,
    now: f64,
    latest: Option<&MeasurementRecord>,
    latest_final: Option<&MeasurementRecord>,
) -> serde_json::Value {
    let path = &config.calibration;
    let modified = std::fs::metadata(path)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map(|d| d.as_secs_f64());
    let age_s = modified.map(|m| (now - m).max(0.0));
    let max_age_s = config.calibration_max_age.map(|d| d.as_secs_f64());
    let stale = matches!((age_s, max_age_s), (Some(a), Some(m)) if a > m);
    let problem = match (modified, stale) {
        (None, _) => Some(format!(
            "calibration file {} is missing: run pipelines/calibrate.yaml for this bay",
            path.display()
        )),
        (Some(_), true) => Some(format!(
            "calibration file {} is {:.0} days old, older than calibration_max_age_days ({:.0}): recalibrate the bay",
            path.display(),
            age_s.unwrap_or(0.0) / 86400.0,
            max_age_s.unwrap_or(0.0) / 86400.0
        )),
        _ => None,
    };
    // The truck pipeline's ground check (ground_check) compares every sweep's ground with the
    // calibration: a failure ("recalibrate") or a warning on the latest measurement says the
    // scanner moved since, however young the file is.
    let problem = problem.or_else(|| {
        let r = latest_final?;
        let seen = match r.status {
            Status::Failed => r.error.as_deref().filter(|e| e.contains("recalibrate")),
            _ => r
                .warnings
                .iter()
                .map(String::as_str)
                .find(|w| w.contains("the calibration may be stale")),
        }?;
        Some(format!("measurement {}: {seen}", r.id))
    });
    // What the truck pipeline reported about the calibration (its quality keys, e.g. a
    // ground-drift check), generically: any quality entry that names it.
    let reported = latest.and_then(|r| {
        let quality = r.measurement.as_ref()?.get("quality")?.as_object()?;
        let keys: serde_json::Map<String, serde_json::Value> = quality
            .iter()
            .filter(|(k, _)| {
                ["calibration", "drift", "ground"]
                    .iter()
                    .any(|w| k.contains(w))
            })
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        let warnings: Vec<&String> = r
            .warnings
            .iter()
            .filter(|w| w.contains("calibration") || w.contains("drift"))
            .collect();
        Some(json!({ "measurement": r.id, "quality": keys, "warnings": warnings }))
    });
    json!({
        "file": path,
        "exists": modified.is_some(),
        "modified_unix_s": modified,
        "age_days": age_s.map(|a| a / 86400.0),
        "max_age_days": max_age_s.map(|m| m / 86400.0),
        "stale": stale,
        "problem": problem,
        "latest_report": reported,
    })
}

/// The worker thread: owns the scanner link, keeps it connected while idle (with backoff),
/// and runs the measurements one at a time.
struct Worker {
    shared: Arc<Shared>,
    link: Box<dyn ScannerLink>,
    registry: Registry,
    backoff: Duration,
    next_attempt: Instant,
    next_check: Instant,
}

impl Worker {
    fn new(shared: Arc<Shared>, link: Box<dyn ScannerLink>) -> Worker {
        let backoff = Duration::from_secs_f64(shared.config.scanner.retry_initial_s);
        Worker {
            shared,
            link,
            registry: bedscan_stages::builtin_registry(),
            backoff,
            next_attempt: Instant::now(),
            next_check: Instant::now(),
        }
    }

    fn run(mut self, commands: mpsc::Receiver<Command>) {
        loop {
            if self.shared.stop.load(Ordering::Relaxed) {
                break;
            }
            let now = Instant::now();
            if !self.link.is_connected() && now >= self.next_attempt {
                let _ = self.connect();
            } else if self.link.is_connected() && now >= self.next_check {
                self.next_check =
                    now + Duration::from_secs_f64(self.shared.config.scanner.check_interval_s);
                if let Err(e) = self.link.check() {
                    self.lost(&e);
                }
            }
            let next = if self.link.is_connected() {
                self.next_check
            } else {
                self.next_attempt
            };
            let wait = next
                .saturating_duration_since(Instant::now())
                .max(Duration::from_millis(10));
            match commands.recv_timeout(wait) {
                Ok(Command::Measure(id)) => self.measure(id),
                Ok(Command::Stop) | Err(mpsc::RecvTimeoutError::Disconnected) => break,
                Err(mpsc::RecvTimeoutError::Timeout) => {}
            }
        }
        self.link.close();
    }

    /// One connection attempt; on failure the next is scheduled with doubled backoff.
    fn connect(&mut self) -> Result<(), LinkError> {
        match self.link.connect() {
            Ok(device) => {
                self.backoff = Duration::from_secs_f64(self.shared.config.scanner.retry_initial_s);
                self.next_check = Instant::now()
                    + Duration::from_secs_f64(self.shared.config.scanner.check_interval_s);
                tracing::info!("scanner {} connected: {device}", self.link.address());
                self.shared.scanner(|s| {
                    s.state = "connected";
                    s.device = Some(device);
                    s.since_unix_s = unix_now();
                    s.next_attempt_unix_s = None;
                    s.failed_attempts = 0;
                });
                Ok(())
            }
            Err(e) => {
                self.link.close();
                let wait = self.backoff;
                self.next_attempt = Instant::now() + wait;
                let max = Duration::from_secs_f64(self.shared.config.scanner.retry_max_s);
                self.backoff = (self.backoff * 2).min(max);
                tracing::warn!("{e}; next attempt in {:.1} s", wait.as_secs_f64());
                let message = e.to_string();
                self.shared.scanner(|s| {
                    let now = unix_now();
                    if s.state != "retrying" {
                        s.since_unix_s = now;
                    }
                    s.state = "retrying";
                    s.last_error = Some(message);
                    s.last_error_unix_s = Some(now);
                    s.next_attempt_unix_s = Some(now + wait.as_secs_f64());
                    s.failed_attempts += 1;
                });
                Err(e)
            }
        }
    }

    /// The connection broke: close it and reconnect at once (then with backoff).
    fn lost(&mut self, e: &LinkError) {
        self.link.close();
        self.backoff = Duration::from_secs_f64(self.shared.config.scanner.retry_initial_s);
        self.next_attempt = Instant::now();
        let message = e.to_string();
        self.shared.scanner(|s| {
            let now = unix_now();
            s.state = "retrying";
            s.since_unix_s = now;
            s.last_error = Some(message);
            s.last_error_unix_s = Some(now);
            s.next_attempt_unix_s = Some(now);
        });
    }

    fn measure(&mut self, id: u64) {
        let outcome = std::panic::catch_unwind(AssertUnwindSafe(|| self.measure_inner(id)));
        let error = match outcome {
            Ok(Ok(())) => None,
            Ok(Err(e)) => Some(e),
            Err(panic) => {
                let message = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "unknown panic".into());
                // The link may be mid-stream: start from a fresh connection.
                self.link.close();
                self.next_attempt = Instant::now();
                Some(Failure::new(FailureKind::Internal, format!("the measurement panicked: {message} (a bug: please report it with this measurement's archive folder)")))
            }
        };
        match error {
            Some(e) => self.shared.fail(id, e),
            None => {
                // Published as done: the station is free (the pictures may still be drawn).
                debug_assert!(self.shared.lock().current != Some(id));
            }
        }
    }

    fn measure_inner(&mut self, id: u64) -> Result<(), Failure> {
        use FailureKind as Kind;
        let shared = self.shared.clone();
        let config = &shared.config;
        let archive = &shared.archive;
        let folder = archive.folder(id);
        let truck = shared
            .lock()
            .records
            .get(&id)
            .map(|r| r.truck_type.clone())
            .ok_or_else(|| Failure::new(Kind::Internal, "no record"))?;
        let mut warnings = vec![];

        // 1. What the run will use, copied into the folder first: the calibration as it is
        //    now, and the truck pipeline with its `extends:` chain.
        let calibration_bytes = std::fs::read(&config.calibration).map_err(|e| {
            format!(
                "calibration file {}: cannot read it ({e}): run pipelines/calibrate.yaml for this bay first",
                config.calibration.display()
            )
        })
        .map_err(Failure::of(Kind::Calibration))?;
        let calibration_age_days = std::fs::metadata(&config.calibration)
            .and_then(|m| m.modified())
            .ok()
            .and_then(|t| t.elapsed().ok())
            .map(|d| d.as_secs_f64() / 86400.0);
        if let (Some(age), Some(max)) = (calibration_age_days, config.calibration_max_age) {
            let max = max.as_secs_f64() / 86400.0;
            if age > max {
                warnings.push(format!(
                    "station: the calibration is {age:.0} days old, older than calibration_max_age_days ({max:.0}): recalibrate the bay"
                ));
            }
        }
        archive
            .write(id, archive::CALIBRATION_FILE, &calibration_bytes)
            .map_err(Failure::of(Kind::Archive))?;
        let (truck_file, _) = &config.trucks[&truck];
        let copies = archive::snapshot_pipeline(truck_file, &folder.join(archive::PIPELINE_DIR))
            .map_err(Failure::of(Kind::Pipeline))?;
        let pipeline_copy = format!("{}/{}", archive::PIPELINE_DIR, copies[0].copy);
        let capture = folder.join(archive::CAPTURE_FILE);
        let pipeline = bedscan_pipeline::config::Pipeline::load(
            &folder.join(&pipeline_copy),
            &config.sets(&capture, &folder.join(archive::CALIBRATION_FILE)),
        )
        .map_err(|e| format!("truck pipeline `{truck}` ({}): {e}", truck_file.display()))
        .map_err(Failure::of(Kind::Pipeline))?;
        pipeline
            .validate(&self.registry)
            .map_err(|e| format!("truck pipeline `{truck}` ({}): {e}", truck_file.display()))
            .map_err(Failure::of(Kind::Pipeline))?;
        let angle = EncoderAngle::from_pipeline(&pipeline);
        if matches!(config.sweep_end, SweepEnd::UntilAlphaDeg(_)) && angle.is_none() {
            return Err(Failure::new(Kind::Pipeline, format!(
                "sweep.until_alpha_deg needs the platform angle from the encoder block, but truck pipeline `{truck}` sets no deskew `ticks_per_rev`: set it (params: ticks_per_rev) or end sweeps by `seconds`"
            )));
        }
        let rerun_sets = config.sets(
            Path::new(archive::CAPTURE_FILE),
            Path::new(archive::CALIBRATION_FILE),
        );
        archive
            .write(
                id,
                archive::RERUN_FILE,
                archive::rerun_script(id, &pipeline_copy, &rerun_sets).as_bytes(),
            )
            .map_err(Failure::of(Kind::Archive))?;
        let provenance = json!({
            "station_file": config.file,
            "truck_pipeline": { "file": truck_file, "copy": pipeline_copy, "files": copies },
            "calibration": {
                "file": config.calibration,
                "copy": archive::CALIBRATION_FILE,
                "sha256": archive::sha256_hex(&calibration_bytes),
                "age_days": calibration_age_days,
            },
            "sets": rerun_sets,
            "rerun": format!("sh {}", archive::RERUN_FILE),
        });
        shared.update(id, true, |r| {
            r.provenance = provenance;
            r.files = list_files(&folder);
        });

        // 2. The scanner: a request reconnects at once if the link is down.
        if !self.link.is_connected() {
            self.connect().map_err(|e| {
                let next = self
                    .shared
                    .lock()
                    .scanner
                    .next_attempt_unix_s
                    .map(|t| t - unix_now())
                    .unwrap_or(0.0);
                Failure::new(
                    link_failure(&e),
                    format!(
                        "{e} (the station retries in the background, next attempt in {next:.1} s)"
                    ),
                )
            })?;
        }

        // 3. The sweep, between the platform hooks.
        if let Some(hook) = &config.platform_start {
            run_hook("start", hook).map_err(Failure::of(Kind::PlatformHook))?;
        }
        let mut stats = SweepStats::default();
        let mut times = shared.lock().records[&id].times.clone();
        // The pipeline works on the sweep while it arrives; one that cannot stream runs on
        // the archived capture instead, with the same result (docs/streaming.md).
        let mut streaming = start_streaming(&pipeline, &self.registry, &folder)
            .map_err(|e| tracing::info!("measurement {id}: the pipeline runs after the sweep: {e}"))
            .ok();
        let recorded = self.record_sweep(id, angle, &mut stats, &mut times, &mut streaming);
        let stopped = match &config.platform_stop {
            Some(hook) => run_hook("stop", hook),
            None => Ok(()),
        };
        let partial = folder.join(archive::PARTIAL_CAPTURE_FILE);
        shared.update(id, false, |r| {
            r.sweep = stats.clone();
            r.times = times.clone();
        });
        if let Err(mut e) =
            recorded.and_then(|_| stopped.clone().map_err(Failure::of(Kind::PlatformHook)))
        {
            if let Err(hook) = stopped {
                if !e.message.contains(&hook) {
                    e.message = format!("{}; and {hook}", e.message);
                }
            }
            if partial.exists() {
                e.message = format!(
                    "{} (the partial capture is kept as {})",
                    e.message,
                    archive::PARTIAL_CAPTURE_FILE
                );
            }
            return Err(e);
        }
        std::fs::rename(&partial, &capture)
            .map_err(|e| format!("cannot rename the capture into place: {e}"))
            .map_err(Failure::of(Kind::Archive))?;
        if let Some(bad) = &stats.first_bad_frame {
            warnings.push(format!(
                "{} of the sweep's {} frames did not decode (within sweep.max_loss_fraction); the first is {bad}",
                stats.bad_frames, stats.frames
            ));
        }

        // 4. The truck pipeline on the archived capture.
        shared.update(id, true, |r| {
            r.status = Status::Processing;
            r.times.processing_started_unix_s = Some(unix_now());
            r.files = list_files(&folder);
        });
        let processed = match streaming {
            Some(run) => finish_streaming(&pipeline, run),
            None => run_truck_pipeline(&pipeline, &self.registry, &folder),
        };
        let processed = processed
            .map_err(|e| format!("truck pipeline `{truck}`: {e}"))
            .map_err(Failure::of(Kind::Pipeline))?;
        let ended = unix_now();

        // 5. Publish the figures, then draw the pictures on their own thread.
        warnings.extend(processed.warnings.iter().cloned());
        let published = shared.update(id, true, |r| {
            let now = unix_now();
            r.status = Status::Done;
            r.measurement = Some(processed.measurement_json.clone());
            r.warnings = warnings;
            r.times.processing_ended_unix_s = Some(ended);
            r.times.published_unix_s = Some(now);
            r.latency_ms = r.times.last_telegram_unix_s.map(|t| (now - t) * 1000.0);
            r.files = list_files(&folder);
        });
        tracing::info!(
            "measurement {id} ({truck}) done, {:.0} ms after the last telegram",
            published.and_then(|r| r.latency_ms).unwrap_or(f64::NAN)
        );
        if let Some(cloud) = processed.labelled {
            let (shared, measurement) = (self.shared.clone(), processed.measurement);
            let handle = std::thread::Builder::new()
                .name(format!("pictures-{id}"))
                .spawn(move || {
                    let folder = shared.archive.folder(id);
                    let drawn = std::panic::catch_unwind(AssertUnwindSafe(|| {
                        write_pictures(&folder, &cloud, &measurement)
                    }));
                    let problem = match drawn {
                        Ok(Ok(_)) => None,
                        Ok(Err(e)) => Some(e),
                        Err(_) => Some("drawing panicked".to_string()),
                    };
                    shared.update(id, true, |r| {
                        r.files = list_files(&folder);
                        r.times.pictures_unix_s = Some(unix_now());
                        if let Some(p) = problem {
                            r.warnings.push(format!("station: no pictures: {p}"));
                        }
                    });
                });
            if let Ok(h) = handle {
                let mut pictures = self
                    .shared
                    .pictures
                    .lock()
                    .unwrap_or_else(|p| p.into_inner());
                pictures.retain(|h| !h.is_finished());
                pictures.push(h);
            }
        }
        Ok(())
    }

    /// Subscribes, records into `capture.partial.cola` until the sweep ends, unsubscribes.
    fn record_sweep(
        &mut self,
        id: u64,
        angle: Option<EncoderAngle>,
        stats: &mut SweepStats,
        times: &mut Times,
        streaming: &mut Option<StreamingRun<'static>>,
    ) -> Result<(), Failure> {
        let shared = self.shared.clone();
        let partial = shared
            .archive
            .folder(id)
            .join(archive::PARTIAL_CAPTURE_FILE);
        let file = File::create(&partial).map_err(|e| {
            Failure::new(
                FailureKind::Archive,
                format!("{}: cannot create: {e}", partial.display()),
            )
        })?;
        let mut out = BufWriter::new(file);
        times.recording_started_unix_s = Some(unix_now());
        shared.update(id, false, |r| r.times = times.clone());
        if let Err(e) = self.link.start_stream() {
            self.lost(&e);
            return Err(Failure::new(link_failure(&e), e.to_string()));
        }
        shared.scanner(|s| s.state = "streaming");
        let plan = SweepPlan {
            end: shared.config.sweep_end,
            angle,
            config: &shared.config.sweep,
            stop: &shared.stop,
        };
        let result = sweep::record(
            self.link.as_mut(),
            &plan,
            &mut Tee {
                out: &mut out,
                streaming,
            },
            stats,
            times,
            &mut |stats| {
                shared.update(id, false, |r| r.sweep = stats.clone());
            },
        );
        let flushed =
            std::io::Write::flush(&mut out).map_err(|e| format!("cannot write the capture: {e}"));
        drop(out);
        match &result {
            Err(SweepError::Link(e)) => self.lost(e),
            // A hung device would not answer the unsubscribe either: re-open the connection.
            Err(e @ SweepError::Stalled(..)) => self.lost(&LinkError::Lost(e.to_string())),
            _ => match self.link.stop_stream() {
                Ok(()) => shared.scanner(|s| s.state = "connected"),
                Err(e) => self.lost(&e),
            },
        }
        result.map_err(|e| Failure::new(sweep_failure(&e), e.to_string()))?;
        flushed.map_err(Failure::of(FailureKind::Archive))
    }
}

/// Writes the capture and gives the streaming run the same bytes. A push that fails (a bad
/// telegram the pipeline does not skip) ends the streaming: the pipeline then runs on the
/// archived capture and reports that telegram as `bedscan run` does.
struct Tee<'a, W: Write> {
    out: W,
    streaming: &'a mut Option<StreamingRun<'static>>,
}

impl<W: Write> Write for Tee<'_, W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.out.write(buf)?;
        if let Some(run) = self.streaming.as_mut() {
            if run.push(&buf[..n]).is_err() {
                *self.streaming = None;
            }
        }
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}

/// The kind of a scanner link failure.
fn link_failure(e: &LinkError) -> FailureKind {
    match e {
        LinkError::Unreachable(_) => FailureKind::ScannerUnreachable,
        LinkError::Lost(_) => FailureKind::ConnectionLost,
        LinkError::Device(_) => FailureKind::ScannerDevice,
    }
}

/// The kind of a sweep failure.
fn sweep_failure(e: &SweepError) -> FailureKind {
    match e {
        SweepError::Link(e) => link_failure(e),
        SweepError::Stalled(..) => FailureKind::Stalled,
        SweepError::Loss { .. } => FailureKind::TelegramsLost,
        SweepError::TooLong(..) | SweepError::NoEncoder(_) => FailureKind::SweepIncomplete,
        SweepError::Write(_) => FailureKind::Archive,
        SweepError::Stopping => FailureKind::Stopped,
    }
}
