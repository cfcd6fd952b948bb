//! A streaming run equals `Plan::run` on a file holding the same bytes: simulated and real
//! captures, both dialects, with and without an encoder block, any chunking (seeded
//! proptest), captures that end early, bad bytes mid-stream.

use std::path::{Path, PathBuf};

use bedscan_pipeline::calibration::Calibration;
use bedscan_pipeline::config::Pipeline;
use bedscan_pipeline::exec::{RunError, RunOptions, RunResult};
use bedscan_pipeline::plan::Plan;
use bedscan_pipeline::stream::report_without_timings as stable;
use bedscan_sick::{encode_scan_into, Channel, Dialect, Encoder, ScanData};
use bedscan_sim::scene::EncoderSpec;
use bedscan_sim::Scene;
use proptest::prelude::*;
use serde_json::Value;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn plan(pipeline: &str, sets: &[String]) -> Plan {
    Pipeline::load(&repo().join(pipeline), sets)
        .unwrap_or_else(|e| panic!("{e}"))
        .plan(&bedscan_stages::builtin_registry())
        .unwrap_or_else(|e| panic!("{e}"))
}

fn options(out: &Path) -> RunOptions {
    RunOptions {
        out_dir: Some(out.to_path_buf()),
        threads: Some(2),
        ..Default::default()
    }
}

/// Pushes `bytes` in chunks of the sizes given (cycled), then finishes.
fn stream(plan: &Plan, bytes: &[u8], sizes: &[usize], out: &Path) -> Result<RunResult, RunError> {
    let mut run = plan.start_streaming(&options(out))?;
    let mut at = 0;
    for &n in sizes.iter().cycle() {
        if at >= bytes.len() {
            break;
        }
        let end = (at + n.max(1)).min(bytes.len());
        run.push(&bytes[at..end])?;
        at = end;
    }
    run.finish()
}

/// Every frame of a capture pushed on its own, as a scanner sends them.
fn telegram_sizes(bytes: &[u8]) -> Vec<usize> {
    let cap = bedscan_sick::decode_bytes(
        bytes,
        &bedscan_sick::DecodeOptions {
            on_error: bedscan_sick::OnError::Skip,
            max_drop_fraction: 1.0,
        },
    )
    .unwrap();
    let mut starts: Vec<usize> = cap.scans.iter().map(|s| s.byte_offset as usize).collect();
    starts.push(bytes.len());
    // What comes before the first scan (the start-up answers), then one frame at a time.
    let mut sizes: Vec<usize> = (starts[0] > 0).then_some(starts[0]).into_iter().collect();
    sizes.extend(starts.windows(2).map(|w| w[1] - w[0]));
    sizes
}

/// The two results are the same: every stage's output and report.json on disk.
fn assert_same(batch: &RunResult, streamed: &RunResult) {
    assert_eq!(
        batch.outputs.keys().collect::<Vec<_>>(),
        streamed.outputs.keys().collect::<Vec<_>>()
    );
    for (id, b) in &batch.outputs {
        let s = &streamed.outputs[id];
        assert!(b.cloud == s.cloud, "stage `{id}`: the clouds differ");
        assert!(b.scans == s.scans, "stage `{id}`: the scan tables differ");
        assert_eq!(b.summary, s.summary, "stage `{id}`: summary");
        assert_eq!(b.warnings, s.warnings, "stage `{id}`: warnings");
        assert_eq!(
            b.measurement
                .as_ref()
                .map(|m| serde_json::to_value(&**m).unwrap()),
            s.measurement
                .as_ref()
                .map(|m| serde_json::to_value(&**m).unwrap()),
            "stage `{id}`: measurement"
        );
    }
    assert_eq!(batch.warnings, streamed.warnings);
    assert_eq!(stable(&batch.report), stable(&streamed.report));
    let on_disk = |r: &RunResult| -> Value {
        serde_json::from_slice(&std::fs::read(r.report_path.as_ref().unwrap()).unwrap()).unwrap()
    };
    assert_eq!(stable(&on_disk(batch)), stable(&on_disk(streamed)));
    assert!(streamed.report["streaming"]["bytes"].as_u64().unwrap() > 0);
}

/// Either both failed with the same error or both gave the same result.
fn assert_same_outcome(
    batch: &Result<RunResult, RunError>,
    streamed: &Result<RunResult, RunError>,
) {
    match (batch, streamed) {
        (Ok(b), Ok(s)) => assert_same(b, s),
        (Err(b), Err(s)) => assert_eq!(b.to_string(), s.to_string()),
        (b, s) => panic!(
            "batch {:?}, streamed {:?}",
            b.as_ref().err().map(|e| e.to_string()),
            s.as_ref().err().map(|e| e.to_string())
        ),
    }
}

/// A simulated truck sweep and its calibration (the simulator's own transform) in `dir`.
struct Truck {
    capture: PathBuf,
    calibration: PathBuf,
    encoder: Option<PathBuf>,
}

fn simulate(scene: &Scene, dir: &Path) -> Truck {
    let sim = bedscan_sim::simulate(scene).unwrap();
    sim.write_dir(dir).unwrap();
    let calibration = dir.join("calibration.yaml");
    let m = bedscan_pipeline::calibration::from_rows(&sim.truth.world_from_rotation);
    let mut cal = Calibration::from_world_from_rotation(m);
    cal.range_offset_m = scene.range.bias_m;
    cal.save(&calibration).unwrap();
    let encoder = dir.join("encoder.csv");
    Truck {
        capture: dir.join("capture.cola"),
        calibration,
        encoder: encoder.exists().then_some(encoder),
    }
}

fn light_truck(dialect: &str) -> Scene {
    let mut scene = Scene::load(&repo().join("pipelines/scenes/bay-light-truck.yaml")).unwrap();
    scene.sensor.dialect = serde_yaml_ng::from_str(dialect).unwrap();
    scene.platform.duration_s = None;
    scene
}

fn truck_sets(t: &Truck) -> Vec<String> {
    let mut sets = vec![
        format!("capture={}", t.capture.display()),
        format!("calibration={}", t.calibration.display()),
    ];
    match &t.encoder {
        Some(e) => sets.push(format!("encoder={}", e.display())),
        // The bay scene's telegram encoder block (pipelines/scenes/bay-light-truck.yaml):
        // measure-base.yaml no longer assumes the simulated bay's encoder.
        None => {
            sets.push("ticks_per_rev=144000".into());
            sets.push("zero_ticks=4294990000".into());
        }
    }
    sets
}

/// The light-truck pipeline on a simulated sweep: batch, then streamed telegram by
/// telegram, in small random pieces and all at once; the same result every time.
fn truck_pipeline_streams_exactly(dialect: &str) {
    let dir = tempfile::tempdir().unwrap();
    let t = simulate(&light_truck(dialect), dir.path());
    let plan = plan("pipelines/trucks/light.yaml", &truck_sets(&t));
    let batch = plan.run(&options(&dir.path().join("batch"))).unwrap();
    assert!(batch.outputs["corners"].measurement.is_some());
    let bytes = std::fs::read(&t.capture).unwrap();
    for (k, sizes) in [
        telegram_sizes(&bytes),
        vec![1460, 37, 4096],
        vec![bytes.len()],
    ]
    .iter()
    .enumerate()
    {
        let out = dir.path().join(format!("stream{k}"));
        let streamed = stream(&plan, &bytes, sizes, &out).unwrap();
        assert_same(&batch, &streamed);
        let record = &streamed.report["streaming"]["stages"];
        for id in ["decode", "deskew", "transform"] {
            assert!(record[id].get("ran_at_end").is_none(), "{id}: {record}");
        }
    }
}

#[test]
fn truck_pipeline_streams_exactly_cola_a() {
    truck_pipeline_streams_exactly("cola-a");
}

#[test]
fn truck_pipeline_streams_exactly_cola_b() {
    truck_pipeline_streams_exactly("cola-b");
}

/// A short sweep (2 s of the light truck) for the many-case tests below.
fn short_sweep(dialect: &str, encoder: &str) -> Scene {
    let mut scene = light_truck(dialect);
    scene.platform.end_angle_deg = Some(scene.platform.start_angle_deg + 24.0);
    if encoder == "csv" {
        scene.platform.encoder = EncoderSpec::default();
    }
    scene
}

/// decode -> deskew -> transform (the streaming stages) with a dump of the W cloud.
fn scanner_plan(t: &Truck, dir: &Path, on_error: &str, rate: bool) -> Plan {
    let mut sets = vec![
        format!("capture={}", t.capture.display()),
        format!("out_las={}", dir.join("w.las").display()),
        format!("on_error={on_error}"),
        format!("calibration={}", t.calibration.display()),
    ];
    match (&t.encoder, rate) {
        (_, true) => sets.push("rate_deg_s=12.0".into()),
        (Some(e), false) => sets.push(format!("encoder={}", e.display())),
        (None, false) => {
            sets.push("ticks_per_rev=144000".into());
            sets.push("zero_ticks=4294990000".into());
        }
    }
    plan("stages/tests/data/stream-w.yaml", &sets)
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 24,
        rng_seed: proptest::test_runner::RngSeed::Fixed(16),
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    /// Any chunking of simulated captures, both dialects, platform angle from the encoder
    /// block, an encoder log or a constant rate; cut short or with a byte changed.
    #[test]
    fn any_chunking_of_a_simulated_sweep(
        dialect in prop_oneof![Just("cola-a"), Just("cola-b")],
        angle in prop_oneof![Just("block"), Just("csv"), Just("rate")],
        sizes in prop::collection::vec(1usize..6000, 1..6),
        damage in prop_oneof![Just(None), (0.0..1.0f64, any::<u8>()).prop_map(Some)],
        cut in prop_oneof![Just(None), (0.05..1.0f64).prop_map(Some)],
        skip in any::<bool>(),
    ) {
        let dir = tempfile::tempdir().unwrap();
        let t = simulate(&short_sweep(dialect, if angle == "csv" { "csv" } else { "block" }), dir.path());
        let mut bytes = std::fs::read(&t.capture).unwrap();
        if let Some((at, x)) = damage {
            let i = (at * bytes.len() as f64) as usize % bytes.len();
            bytes[i] ^= x.max(1);
        }
        if let Some(keep) = cut {
            bytes.truncate((keep * bytes.len() as f64) as usize);
        }
        std::fs::write(&t.capture, &bytes).unwrap();
        let plan = scanner_plan(&t, dir.path(), if skip { "skip" } else { "fail" }, angle == "rate");
        let batch = plan.run(&options(&dir.path().join("batch")));
        let streamed = stream(&plan, &bytes, &sizes, &dir.path().join("stream"));
        assert_same_outcome(&batch, &streamed);
    }
}

/// A byte changed mid-stream fails the push of the telegram it is in (not the end), with
/// the batch run's error: same telegram index, same byte offset.
#[test]
fn a_bad_telegram_fails_its_push_with_the_batch_error() {
    let dir = tempfile::tempdir().unwrap();
    let t = simulate(&short_sweep("cola-b", "block"), dir.path());
    let mut bytes = std::fs::read(&t.capture).unwrap();
    let sizes = telegram_sizes(&bytes);
    let tenth: usize = sizes[..10].iter().sum();
    bytes[tenth + 40] ^= 0x20; // inside telegram 10: its checksum no longer fits
    std::fs::write(&t.capture, &bytes).unwrap();
    let plan = scanner_plan(&t, dir.path(), "fail", false);
    let batch = plan
        .run(&options(&dir.path().join("batch")))
        .err()
        .unwrap()
        .to_string();
    assert!(batch.contains("telegram 10 at byte offset"), "{batch}");
    let mut run = plan
        .start_streaming(&options(&dir.path().join("s")))
        .unwrap();
    let mut at = 0;
    let mut failed_at = None;
    for (k, n) in sizes.iter().enumerate() {
        if let Err(e) = run.push(&bytes[at..at + n]) {
            assert_eq!(e.to_string(), batch);
            failed_at = Some(k);
            break;
        }
        at += n;
    }
    // The frame is judged when the next one starts (its length might have been corrupted).
    assert_eq!(failed_at, Some(11));
    let again = run.push(b"more").err().unwrap().to_string();
    assert!(
        again.contains("already failed") && again.contains("telegram 10"),
        "{again}"
    );
    assert!(!dir.path().join("s/report.json").exists());
}

/// Frames of a synthetic LMS1xx capture with chosen stamps (microseconds) and encoder ticks.
fn synthetic(stamps: &[u32], dialect: Dialect) -> Vec<u8> {
    let mut out = Vec::new();
    for (k, &t) in stamps.iter().enumerate() {
        let mut s = ScanData::lms1xx_template();
        s.scan_counter = k as u16;
        s.telegram_counter = k as u16;
        s.time_since_startup_us = t;
        s.encoders = vec![Encoder {
            position: 10_000 + 400 * k as u32,
            speed: 0,
        }];
        let data = (0..181)
            .map(|i| 2000 + ((i * 13 + k * 7) % 900) as u16)
            .collect();
        s.channels_16bit = vec![Channel::new("DIST1", -450000, 15000, data)];
        encode_scan_into(&s, dialect, &mut out).unwrap();
    }
    out
}

fn synthetic_plan(dir: &Path, bytes: &[u8]) -> Plan {
    let capture = dir.join("capture.cola");
    std::fs::write(&capture, bytes).unwrap();
    let cal = dir.join("calibration.yaml");
    Calibration::from_world_from_rotation(nalgebra::Matrix4::identity())
        .save(&cal)
        .unwrap();
    plan(
        "stages/tests/data/stream-w.yaml",
        &[
            format!("capture={}", capture.display()),
            format!("out_las={}", dir.join("w.las").display()),
            format!("calibration={}", cal.display()),
            "ticks_per_rev=144000".into(),
        ],
    )
}

/// Scan periods that jitter (20000 or 20001 us, as a real LMS1xx's): the running median of
/// the first telegrams differs from the capture's, so the decoder must rebuild those scans
/// at the end and deskew and transform redo them; the result is still the batch one.
#[test]
fn scans_built_with_a_wrong_period_are_rebuilt() {
    let dir = tempfile::tempdir().unwrap();
    let mut t = 1_000_000u32;
    let stamps: Vec<u32> = (0..120)
        .map(|k| {
            t += if k < 30 || k % 3 == 0 { 20_000 } else { 20_001 };
            t
        })
        .collect();
    let bytes = synthetic(&stamps, Dialect::ColaB);
    let plan = synthetic_plan(dir.path(), &bytes);
    let batch = plan.run(&options(&dir.path().join("batch"))).unwrap();
    let streamed = stream(
        &plan,
        &bytes,
        &telegram_sizes(&bytes),
        &dir.path().join("s"),
    )
    .unwrap();
    assert_same(&batch, &streamed);
    let record = &streamed.report["streaming"]["stages"];
    let revised = record["decode"]["revised_scans"].as_u64().unwrap();
    assert!(revised > 10, "{record}");
    assert!(
        record["deskew"]["revised_scans"].as_u64().unwrap() > 0,
        "{record}"
    );
}

/// A stamp that goes back: deskew cannot go on while streaming, runs at the end, and fails
/// there exactly as in a batch run.
#[test]
fn a_stage_that_cannot_stream_runs_at_the_end() {
    let dir = tempfile::tempdir().unwrap();
    let mut stamps: Vec<u32> = (0..40).map(|k| 1_000_000 + 20_000 * k).collect();
    stamps[25] = stamps[24] - 5_000;
    let bytes = synthetic(&stamps, Dialect::ColaA);
    let plan = synthetic_plan(dir.path(), &bytes);
    let batch = plan
        .run(&options(&dir.path().join("batch")))
        .err()
        .unwrap()
        .to_string();
    assert!(batch.contains("does not increase"), "{batch}");
    let mut run = plan
        .start_streaming(&options(&dir.path().join("s")))
        .unwrap();
    for chunk in bytes.chunks(700) {
        run.push(chunk).unwrap(); // not the source's error: the run goes on
    }
    assert_eq!(run.streaming_stages(), ["decode"]);
    assert_eq!(run.finish().err().unwrap().to_string(), batch);
}

/// The real LMS111 recording (the scanner's start-up answers, then scans whose stamps
/// jitter): streamed telegram by telegram and in TCP-sized pieces, as the batch run.
#[test]
fn a_real_lms111_recording_streams_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let capture = repo().join("scanner/tests/data/lms111-start.cola");
    let bytes = std::fs::read(&capture).unwrap();
    let cal = dir.path().join("calibration.yaml");
    Calibration::from_world_from_rotation(nalgebra::Matrix4::identity())
        .save(&cal)
        .unwrap();
    let plan = plan(
        "stages/tests/data/stream-w.yaml",
        &[
            format!("capture={}", capture.display()),
            format!("out_las={}", dir.path().join("w.las").display()),
            format!("calibration={}", cal.display()),
            "rate_deg_s=10.0".into(),
        ],
    );
    let batch = plan.run(&options(&dir.path().join("batch"))).unwrap();
    assert!(batch.outputs["decode"].cloud.as_ref().unwrap().len() > 1000);
    for sizes in [telegram_sizes(&bytes), vec![1460], vec![1, 2, 3, 500]] {
        let streamed = stream(&plan, &bytes, &sizes, &dir.path().join("s")).unwrap();
        assert_same(&batch, &streamed);
    }
}
