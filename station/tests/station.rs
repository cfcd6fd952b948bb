//! The station core against a replaying scanner link: a measurement of a simulated truck,
//! the archive and its re-run, a restart, and each fault.

mod common;

use std::time::{Duration, Instant};

use bedscan_pipeline::config::Pipeline;
use bedscan_pipeline::exec::RunOptions;
use bedscan_pipeline::stream::report_without_timings;
use bedscan_station::{archive, FailureKind, Status, TriggerError};
use common::*;

#[test]
fn a_measurement_is_archived_rerun_identically_and_survives_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let file = station_file(dir.path(), UNTIL_ALPHA, "");
    let (station, _) = start(&file, FakeFaults::default());
    let id = station.trigger("light").unwrap();
    assert_eq!(id, 1);
    // One at a time: a second request while the first runs is refused with its id.
    assert_eq!(station.trigger("heavy"), Err(TriggerError::Busy(1)));
    match station.trigger("tipper") {
        Err(TriggerError::UnknownTruck { known, .. }) => assert_eq!(known, ["heavy", "light"]),
        other => panic!("{other:?}"),
    }
    let record = wait_final(&station, id, true);
    assert_eq!(record.status, Status::Done, "{record:#?}");
    assert_eq!(record.failure, None);
    let measurement = record.measurement.clone().unwrap();
    assert_close_to_truth(&measurement, &bay().truth);

    // The capture is the stream exactly as served: the sweep up to the end angle.
    let folder = dir.path().join("archive/000001");
    let capture = std::fs::read(folder.join(archive::CAPTURE_FILE)).unwrap();
    assert!(bay().capture.starts_with(&capture) && capture.len() > bay().capture.len() * 9 / 10);
    assert_eq!(record.sweep.bytes as usize, capture.len());
    assert!(record.sweep.last_alpha_deg.unwrap() >= 89.0);
    for f in [
        "record.json",
        "capture.cola",
        "report.json",
        "calibration.yaml",
        "rerun.sh",
        "bed-top.svg",
        "bed-side.svg",
    ] {
        assert!(
            record.files.iter().any(|n| n == f),
            "{f} not in {:?}",
            record.files
        );
    }
    assert!(!folder.join(archive::PARTIAL_CAPTURE_FILE).exists());
    let t = &record.times;
    let (last, published) = (t.last_telegram_unix_s.unwrap(), t.published_unix_s.unwrap());
    assert!(
        t.first_telegram_unix_s.unwrap() <= last && last <= t.processing_started_unix_s.unwrap()
    );
    assert!(
        t.processing_ended_unix_s.unwrap() <= published && published <= t.pictures_unix_s.unwrap()
    );
    assert!((record.latency_ms.unwrap() - (published - last) * 1000.0).abs() < 1e-6);

    // The archived record is the served one.
    let on_disk: bedscan_station::MeasurementRecord =
        serde_json::from_slice(&std::fs::read(folder.join("record.json")).unwrap()).unwrap();
    assert_eq!(on_disk, station.get(id).unwrap());

    // The bay's calibration changes later: the archive kept the one used.
    let calibration_used = std::fs::read(folder.join("calibration.yaml")).unwrap();
    assert_eq!(calibration_used, std::fs::read(&bay().calibration).unwrap());

    // Re-run offline exactly as rerun.sh does (from the folder, its --set list): identical.
    let sets: Vec<String> = record.provenance["sets"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            let s = s.as_str().unwrap();
            for name in ["capture=", "calibration="] {
                if let Some(rel) = s.strip_prefix(name) {
                    return format!("{name}{}", folder.join(rel).display());
                }
            }
            s.to_string()
        })
        .collect();
    let copy = folder.join(
        record.provenance["truck_pipeline"]["copy"]
            .as_str()
            .unwrap(),
    );
    let registry = bedscan_stages::builtin_registry();
    let rerun = Pipeline::load(&copy, &sets)
        .unwrap()
        .plan(&registry)
        .unwrap()
        .run(&RunOptions::default())
        .unwrap();
    let again = rerun
        .records
        .iter()
        .rev()
        .find_map(|r| r.measurement.clone())
        .unwrap();
    assert_same_measurement(&again, &measurement, "measurement");
    // The station measured while the sweep arrived (docs/streaming.md): decode, deskew and
    // transform streamed, and the report is the offline run's.
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(folder.join("report.json")).unwrap()).unwrap();
    let streamed = &report["streaming"]["stages"];
    for stage in ["decode", "deskew", "transform"] {
        let s = &streamed[stage];
        assert!(
            s["pushes"].as_u64().unwrap() > 0 && s.get("ran_at_end").is_none(),
            "{stage}: {streamed}"
        );
    }
    assert_eq!(
        report_without_timings(&report),
        report_without_timings(&rerun.report)
    );
    let script = std::fs::read_to_string(folder.join("rerun.sh")).unwrap();
    assert!(
        script.contains("run pipeline/trucks/light.yaml")
            && script.contains("--set capture=capture.cola"),
        "{script}"
    );

    // A restart: the archive and its ids survive.
    station.shutdown();
    drop(station);
    let (station, _) = start(&file, FakeFaults::default());
    assert_eq!(station.get(1).unwrap(), on_disk);
    assert_eq!(station.latest(Some(Status::Done)).unwrap().id, 1);
    assert_eq!(station.health()["archive"]["next_id"], 2);
    let next = station.trigger("light").unwrap();
    assert_eq!(next, 2);
    assert_eq!(wait_final(&station, next, false).status, Status::Done);
    assert_eq!(
        station.list(10).iter().map(|r| r.id).collect::<Vec<_>>(),
        [2, 1]
    );
}

#[test]
fn an_unreachable_scanner_is_retried_with_backoff_and_a_request_fails_fast() {
    let dir = tempfile::tempdir().unwrap();
    let file = station_file(dir.path(), UNTIL_ALPHA, "");
    let (station, faults) = start(
        &file,
        FakeFaults {
            unreachable: true,
            ..Default::default()
        },
    );
    let h = wait_health(&station, "retrying", |h| {
        h["scanner"]["failed_attempts"].as_u64() >= Some(2)
    });
    assert_eq!(h["scanner"]["state"], "retrying");
    assert_eq!(h["status"], "degraded");
    assert!(
        h["scanner"]["last_error"]
            .as_str()
            .unwrap()
            .contains("connection refused"),
        "{h:#}"
    );
    assert!(
        h["scanner"]["next_attempt_unix_s"].as_f64().unwrap()
            > h["scanner"]["last_error_unix_s"].as_f64().unwrap()
    );
    let t0 = Instant::now();
    let id = station.trigger("light").unwrap();
    let r = wait_final(&station, id, false);
    assert!(
        t0.elapsed() < Duration::from_secs(5),
        "not fast: {:?}",
        t0.elapsed()
    );
    assert_eq!(r.status, Status::Failed);
    assert!(
        r.error.as_deref().unwrap().contains("scanner unreachable"),
        "{r:#?}"
    );
    assert_eq!(r.failure, Some(FailureKind::ScannerUnreachable));
    assert_eq!(r.error_code, Some(10));
    assert!(r.measurement.is_none());
    assert!(dir.path().join("archive/000001/FAILED.txt").is_file());
    // The scanner comes back: the background retry connects without a request.
    faults.lock().unwrap().unreachable = false;
    wait_health(&station, "connected", |h| {
        h["scanner"]["state"] == "connected"
    });
    let id = station.trigger("light").unwrap();
    assert_eq!(wait_final(&station, id, false).status, Status::Done);
}

/// Runs one measurement with `faults` and returns its record; then checks that the station
/// is still up (the next measurement, without faults, is done).
fn failed_with(faults: FakeFaults, sweep: &str, extra: &str) -> bedscan_station::MeasurementRecord {
    let dir = tempfile::tempdir().unwrap();
    let file = station_file(dir.path(), sweep, extra);
    let (station, handle) = start(&file, faults);
    let id = station.trigger("light").unwrap();
    let r = wait_final(&station, id, false);
    assert_eq!(r.status, Status::Failed, "{r:#?}");
    assert!(
        r.measurement.is_none(),
        "a failed measurement publishes no result"
    );
    let folder = dir.path().join(format!("archive/{id:06}"));
    assert!(folder.join("FAILED.txt").is_file());
    assert!(!folder.join("report.json").exists());
    *handle.lock().unwrap() = FakeFaults::default();
    assert_recovers(&station);
    r
}

/// The station is still up: its next measurement is done.
fn assert_recovers(station: &bedscan_station::Station) {
    let next = station.trigger("light").unwrap();
    let ok = wait_final(station, next, false);
    assert_eq!(
        ok.status,
        Status::Done,
        "the station did not recover: {ok:#?}"
    );
}

#[test]
fn a_connection_lost_mid_sweep_fails_keeping_the_partial_capture() {
    let r = failed_with(
        FakeFaults {
            close_after: Some(40),
            ..Default::default()
        },
        UNTIL_ALPHA,
        "",
    );
    let e = r.error.as_deref().unwrap();
    assert!(
        e.contains("connection to the scanner lost") && e.contains(archive::PARTIAL_CAPTURE_FILE),
        "{e}"
    );
    assert_eq!(r.sweep.frames, 40);
    assert_eq!(r.failure, Some(FailureKind::ConnectionLost));
    assert!(
        r.files.iter().any(|f| f == archive::PARTIAL_CAPTURE_FILE),
        "{:?}",
        r.files
    );
    assert!(!r.files.iter().any(|f| f == archive::CAPTURE_FILE));
}

#[test]
fn a_stalled_stream_times_out() {
    let r = failed_with(
        FakeFaults {
            stall_after: Some(30),
            ..Default::default()
        },
        UNTIL_ALPHA,
        "",
    );
    let e = r.error.as_deref().unwrap();
    assert!(e.contains("stalled") && e.contains("0.5 s"), "{e}");
    assert_eq!(r.sweep.scans, 30);
    assert_eq!(r.failure, Some(FailureKind::Stalled));
}

#[test]
fn telegram_loss_above_the_limit_fails_and_is_counted() {
    let r = failed_with(
        FakeFaults {
            drop_every: Some(20),
            ..Default::default()
        },
        UNTIL_ALPHA,
        "",
    );
    let e = r.error.as_deref().unwrap();
    assert!(
        e.contains("scans were lost") && e.contains("max_loss_fraction"),
        "{e}"
    );
    assert!(r.sweep.scans_missing >= 5, "{:?}", r.sweep);
    assert_eq!(r.failure, Some(FailureKind::TelegramsLost));
}

#[test]
fn a_panic_in_a_measurement_fails_it_and_the_station_stays_up() {
    let r = failed_with(
        FakeFaults {
            panic_after: Some(10),
            ..Default::default()
        },
        UNTIL_ALPHA,
        "",
    );
    assert!(
        r.error
            .as_deref()
            .unwrap()
            .contains("panicked: fake link: injected panic"),
        "{r:#?}"
    );
    assert_eq!(r.failure, Some(FailureKind::Internal));
}

#[test]
fn a_failing_platform_hook_fails_the_measurement_with_its_stderr_and_the_motor_is_stopped() {
    let dir = tempfile::tempdir().unwrap();
    let stopped = dir.path().join("stopped");
    let extra = format!(
        "platform:\n  start: {{ command: \"echo start $$ >> {log}; test ! -e {fail} || {{ echo motor drive fault E42 >&2; exit 1; }}\" }}\n  stop: {{ command: [touch, {stopped}], timeout_s: 5 }}\n",
        log = dir.path().join("log").display(),
        fail = dir.path().join("fail").display(),
        stopped = stopped.display()
    );
    let file = station_file(dir.path(), UNTIL_ALPHA, &extra);
    let (station, _) = start(
        &file,
        FakeFaults {
            close_after: Some(20),
            ..Default::default()
        },
    );
    // The sweep fails: the stop hook still runs.
    let id = station.trigger("light").unwrap();
    assert_eq!(wait_final(&station, id, false).status, Status::Failed);
    assert!(
        stopped.exists(),
        "the platform was not stopped after a failed sweep"
    );
    // The start hook fails: its stderr is the reason.
    std::fs::write(dir.path().join("fail"), "").unwrap();
    let id = station.trigger("light").unwrap();
    let r = wait_final(&station, id, false);
    assert!(
        r.error
            .as_deref()
            .unwrap()
            .contains("motor drive fault E42"),
        "{r:#?}"
    );
    assert_eq!(r.failure, Some(FailureKind::PlatformHook));
}

#[test]
fn a_sweep_by_seconds_ends_on_the_scanner_clock() {
    let dir = tempfile::tempdir().unwrap();
    let file = station_file(dir.path(), "{ seconds: 2.0, stall_timeout_s: 0.5 }", "");
    let (station, _) = start(&file, FakeFaults::default());
    let id = station.trigger("light").unwrap();
    let r = wait_final(&station, id, false);
    // 2 s of 25 Hz scans, whatever the pipeline then makes of a partial sweep.
    assert!(
        (r.sweep.seconds - 2.0).abs() < 0.05 && r.sweep.scans == 51,
        "{:?}",
        r.sweep
    );
}

/// A scanner moved since the calibration (here: the calibration says it hangs 80 mm lower
/// than it does): the truck pipeline's ground check fails the measurement with
/// "recalibrate", and `/health` says so until a measurement passes the check again.
#[test]
fn a_moved_scanner_fails_the_ground_check_and_health_says_recalibrate() {
    let dir = tempfile::tempdir().unwrap();
    let mut cal = bedscan_pipeline::calibration::Calibration::load(&bay().calibration).unwrap();
    let mut rows = cal.world_from_rotation;
    rows[2][3] += 0.08;
    let (offset, slope) = (cal.range_offset_m, cal.range_offset_slope_m_per_deg);
    cal = bedscan_pipeline::calibration::Calibration::from_world_from_rotation(
        bedscan_pipeline::calibration::from_rows(&rows),
    );
    cal.range_offset_m = offset;
    cal.range_offset_slope_m_per_deg = slope;
    let bumped = dir.path().join("bumped.yaml");
    cal.save(&bumped).unwrap();
    let file = station_file(dir.path(), UNTIL_ALPHA, "");
    let text = std::fs::read_to_string(&file).unwrap().replace(
        &bay().calibration.display().to_string(),
        &bumped.display().to_string(),
    );
    std::fs::write(&file, text).unwrap();
    let (station, _) = start(&file, FakeFaults::default());
    let id = station.trigger("light").unwrap();
    let r = wait_final(&station, id, false);
    assert_eq!(r.status, Status::Failed, "{r:#?}");
    assert!(
        r.error.as_deref().unwrap().contains("recalibrate"),
        "{r:#?}"
    );
    let h = station.health();
    assert_eq!(h["status"], "degraded", "{h:#}");
    assert!(
        h["problems"]
            .as_array()
            .unwrap()
            .iter()
            .any(|p| p.as_str().unwrap().contains("recalibrate")),
        "{h:#}"
    );
}

/// A full disk during a measurement fails that measurement with the reason, publishes
/// nothing and leaves the station up: once there is room again the next one is done.
///
/// The disk fills by the process's file-size limit (RLIMIT_FSIZE), which needs no root (a
/// small tmpfs does): past it every write fails (EFBIG, "File too large") through the same
/// `io::Error` path a full disk's ENOSPC takes. The limit holds for the whole process, so
/// the measurement runs in a child of this test binary, the `#[ignore]`d test below.
#[test]
fn a_full_disk_fails_the_measurement_and_the_station_stays_up() {
    let child = std::process::Command::new(std::env::current_exe().unwrap())
        .args([
            "--ignored",
            "--exact",
            "full_disk_in_this_process",
            "--nocapture",
        ])
        .env(FULL_DISK_CHILD, "1")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&child.stderr);
    assert!(
        child.status.success() && String::from_utf8_lossy(&child.stdout).contains("1 passed"),
        "the full-disk measurement: {:?}\n{stderr}",
        child.status
    );
}

const FULL_DISK_CHILD: &str = "BEDSCAN_TEST_FULL_DISK_CHILD";

/// Sets this process's soft file-size limit (bytes).
fn set_file_size_limit(bytes: libc::rlim_t) {
    let mut limit = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: plain system calls on a struct this function owns.
    unsafe {
        assert_eq!(libc::getrlimit(libc::RLIMIT_FSIZE, &mut limit), 0);
        limit.rlim_cur = bytes.min(limit.rlim_max);
        assert_eq!(libc::setrlimit(libc::RLIMIT_FSIZE, &limit), 0);
    }
}

#[test]
#[ignore = "lowers its own process's file-size limit; run by a_full_disk_fails_the_measurement_and_the_station_stays_up"]
fn full_disk_in_this_process() {
    assert!(
        std::env::var_os(FULL_DISK_CHILD).is_some(),
        "run by a_full_disk_fails_the_measurement_and_the_station_stays_up, in its own process"
    );
    let dir = tempfile::tempdir().unwrap();
    let file = station_file(dir.path(), UNTIL_ALPHA, "");
    let (station, _) = start(&file, FakeFaults::default());
    // A write past the limit raises SIGXFSZ, which would end the process: ignored, the write
    // fails with EFBIG instead.
    // SAFETY: sets a signal's disposition to ignore; no handler runs.
    unsafe { libc::signal(libc::SIGXFSZ, libc::SIG_IGN) };
    // Room for the station's small files (records, ids), not for a sweep's capture.
    let capture_bytes = bay().capture.len() as libc::rlim_t;
    set_file_size_limit(capture_bytes / 4);
    let id = station.trigger("light").unwrap();
    let r = wait_final(&station, id, false);
    set_file_size_limit(libc::RLIM_INFINITY);
    assert_eq!(r.status, Status::Failed, "{r:#?}");
    assert!(
        r.measurement.is_none(),
        "a failed measurement publishes no result"
    );
    let e = r.error.as_deref().unwrap();
    assert!(
        e.contains("File too large") && e.contains(archive::PARTIAL_CAPTURE_FILE),
        "the error names the file and the reason: {e}"
    );
    assert_eq!(r.failure, Some(FailureKind::Archive), "{r:#?}");
    let folder = dir.path().join(format!("archive/{id:06}"));
    assert!(folder.join("FAILED.txt").is_file());
    assert!(!folder.join("report.json").exists());
    assert!(!folder.join(archive::CAPTURE_FILE).exists());
    let hidden: Vec<_> = std::fs::read_dir(&folder)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n.starts_with('.'))
        .collect();
    assert!(hidden.is_empty(), "temporary files left: {hidden:?}");
    // The station is up: with room again the next measurement is done.
    assert_recovers(&station);
    println!("full disk: {e}");
}
