//! What the station knows of one measurement: the record served by
//! `GET /measurements/{id}` and kept as `record.json` in its archive folder.

use serde::{Deserialize, Serialize};

/// Where a measurement is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    /// The sweep is being recorded.
    Recording,
    /// The sweep is recorded; the truck pipeline runs.
    Processing,
    /// The figures are published (`measurement`).
    Done,
    /// It failed: `error` says why; nothing is published as a result.
    Failed,
}

impl Status {
    pub fn is_final(self) -> bool {
        matches!(self, Status::Done | Status::Failed)
    }
}

/// Why a measurement failed, as a stable number for machines (the PLC's error code, OPC UA's
/// `ErrorCode`); the record's `error` has the words. `docs/station.md` lists the codes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FailureKind {
    /// The scanner could not be reached, or refused the start-up.
    ScannerUnreachable,
    /// The connection broke during the sweep.
    ConnectionLost,
    /// The scanner answered, but wrongly (an `sFA` error, its error state).
    ScannerDevice,
    /// No telegram for `sweep.stall_timeout_s`.
    Stalled,
    /// More scans lost or unreadable than `sweep.max_loss_fraction`.
    TelegramsLost,
    /// The sweep did not end within `sweep.max_seconds`, or had no platform angle.
    SweepIncomplete,
    /// A platform hook failed.
    PlatformHook,
    /// The calibration file is missing or unreadable.
    Calibration,
    /// The truck pipeline failed to load or to run (a stage error, a plugin crash).
    Pipeline,
    /// The archive could not be written (a full disk, permissions).
    Archive,
    /// The station stopped during the measurement (also: found interrupted at a restart).
    Stopped,
    /// Anything else: a bug (a panic); please report it with the archive folder.
    Internal,
}

impl FailureKind {
    /// The number the robot interfaces publish (10 and up; 1..9 are refused triggers).
    pub fn code(self) -> u16 {
        match self {
            FailureKind::ScannerUnreachable => 10,
            FailureKind::ConnectionLost => 11,
            FailureKind::ScannerDevice => 12,
            FailureKind::Stalled => 13,
            FailureKind::TelegramsLost => 14,
            FailureKind::SweepIncomplete => 15,
            FailureKind::PlatformHook => 16,
            FailureKind::Calibration => 17,
            FailureKind::Pipeline => 18,
            FailureKind::Archive => 19,
            FailureKind::Stopped => 20,
            FailureKind::Internal => 99,
        }
    }

    pub const ALL: [FailureKind; 12] = [
        FailureKind::ScannerUnreachable,
        FailureKind::ConnectionLost,
        FailureKind::ScannerDevice,
        FailureKind::Stalled,
        FailureKind::TelegramsLost,
        FailureKind::SweepIncomplete,
        FailureKind::PlatformHook,
        FailureKind::Calibration,
        FailureKind::Pipeline,
        FailureKind::Archive,
        FailureKind::Stopped,
        FailureKind::Internal,
    ];
}

/// A failed measurement step: what kind of failure, and the words.
#[derive(Clone, Debug, PartialEq)]
pub struct Failure {
    pub kind: FailureKind,
    pub message: String,
}

impl Failure {
    pub fn new(kind: FailureKind, message: impl Into<String>) -> Failure {
        Failure {
            kind,
            message: message.into(),
        }
    }

    /// For `map_err`: a message of this kind.
    pub fn of(kind: FailureKind) -> impl Fn(String) -> Failure {
        move |message| Failure { kind, message }
    }
}

/// Wall-clock times of a measurement's steps, Unix seconds (`None`: not reached).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Times {
    /// The request arrived.
    pub requested_unix_s: f64,
    /// The subscription to the scan telegrams was sent (after the platform's start hook).
    #[serde(default)]
    pub recording_started_unix_s: Option<f64>,
    /// The first scan telegram of the sweep arrived.
    #[serde(default)]
    pub first_telegram_unix_s: Option<f64>,
    /// The sweep's last telegram arrived.
    #[serde(default)]
    pub last_telegram_unix_s: Option<f64>,
    /// The truck pipeline started / ended.
    #[serde(default)]
    pub processing_started_unix_s: Option<f64>,
    #[serde(default)]
    pub processing_ended_unix_s: Option<f64>,
    /// The result (done or failed) was published.
    #[serde(default)]
    pub published_unix_s: Option<f64>,
    /// The pictures were written.
    #[serde(default)]
    pub pictures_unix_s: Option<f64>,
}

/// What the sweep's stream held.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SweepStats {
    /// Bytes received (all kept in the capture).
    pub bytes: u64,
    /// Frames received (every telegram).
    pub frames: u64,
    /// Scan (`LMDscandata`) telegrams.
    pub scans: u64,
    /// Frames that did not decode.
    pub bad_frames: u64,
    /// Scans missing by the scan counter (telegrams the device never sent or lost), not
    /// counting the unreadable ones (`bad_frames`).
    pub scans_missing: u64,
    /// The first frame that did not decode: its telegram index and byte offset in the
    /// capture and what is wrong (as `bedscan run` on the capture says it).
    #[serde(default)]
    pub first_bad_frame: Option<String>,
    /// Platform angle of the first and last scan, degrees (with an encoder block).
    #[serde(default)]
    pub first_alpha_deg: Option<f64>,
    #[serde(default)]
    pub last_alpha_deg: Option<f64>,
    /// Scanner-clock seconds from the first to the last scan.
    pub seconds: f64,
}

/// One measurement, as served and archived.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MeasurementRecord {
    pub id: u64,
    pub status: Status,
    pub truck_type: String,
    /// The report's measurement (`a_mm` .. `omega_deg`, `repark`, `sigma`, `quality`);
    /// only when `status` is `done`.
    pub measurement: Option<serde_json::Value>,
    /// The run's warnings (report.json's) and the station's own (a stale calibration).
    #[serde(default)]
    pub warnings: Vec<String>,
    /// Why it failed.
    pub error: Option<String>,
    /// What kind of failure; only when `failed`.
    #[serde(default)]
    pub failure: Option<FailureKind>,
    /// `failure` as its number (`FailureKind::code`), for clients that switch on numbers.
    #[serde(default)]
    pub error_code: Option<u16>,
    /// Files in the measurement's archive folder (served under `files/`).
    #[serde(default)]
    pub files: Vec<String>,
    pub times: Times,
    /// Milliseconds from the sweep's last telegram to the published result.
    #[serde(default)]
    pub latency_ms: Option<f64>,
    #[serde(default)]
    pub sweep: SweepStats,
    /// The truck pipeline and calibration used, and the `--set` list (see `rerun.sh`).
    #[serde(default)]
    pub provenance: serde_json::Value,
}

impl MeasurementRecord {
    /// Sets why the record failed: `failure` and its `error_code` together.
    pub fn set_failure(&mut self, kind: FailureKind) {
        self.failure = Some(kind);
        self.error_code = Some(kind.code());
    }

    /// The measurement of a done record, typed (the robot interfaces' figures).
    pub fn figures(&self) -> Option<bedscan_pipeline::measurement::Measurement> {
        if self.status != Status::Done {
            return None;
        }
        serde_json::from_value(self.measurement.clone()?).ok()
    }
}

/// Seconds since the Unix epoch, now.
pub fn unix_now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failure_codes_are_distinct_and_clear_of_the_refused_trigger_codes() {
        let mut codes: Vec<u16> = FailureKind::ALL.iter().map(|k| k.code()).collect();
        assert!(codes.iter().all(|&c| c >= 10), "{codes:?}");
        codes.sort_unstable();
        codes.dedup();
        assert_eq!(codes.len(), FailureKind::ALL.len());
    }

    #[test]
    fn a_failure_kind_is_snake_case_in_json() {
        let json = serde_json::to_string(&FailureKind::ScannerUnreachable).unwrap();
        assert_eq!(json, "\"scanner_unreachable\"");
    }
}
