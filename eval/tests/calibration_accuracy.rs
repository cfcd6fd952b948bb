//! The calibration pipeline (`pipelines/calibrate.yaml`) on simulated calibration sweeps,
//! against the simulator's truth: the frame, the range offset and whether the reported
//! 1-sigma is honest.
//!
//! The long runner (5 seeds x both modes x bias 0 / 20 mm, the paper's lab and the bundled
//! bay) is `cargo test --release -p bedscan-eval --test calibration_accuracy -- --ignored
//! --nocapture`, or the same through the CLI: `bedscan evaluate --calibration-accuracy`.

use std::path::{Path, PathBuf};

use bedscan_eval::calibration::{
    calibration_table, evaluate_calibration, CalibrationEvaluation, CalibrationOptions,
};
use bedscan_sim::Mode;

fn repo(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(path)
}

fn run(
    scene: &str,
    modes: Vec<Mode>,
    seeds: Vec<u64>,
    biases_m: Vec<f64>,
    bias_slope_m_per_deg: f64,
) -> CalibrationEvaluation {
    let options = CalibrationOptions {
        scene: repo(scene),
        pipeline: repo("pipelines/calibrate.yaml"),
        modes,
        seeds,
        biases_m,
        bias_slope_m_per_deg,
        sigma_m: 0.012,
        dust_fraction: 0.01,
        sets: vec![],
    };
    let work = tempfile::tempdir().unwrap();
    let e =
        evaluate_calibration(&options, &bedscan_stages::builtin_registry(), work.path()).unwrap();
    println!("{}", calibration_table(&e));
    assert_eq!(e.summary.failed, 0, "{:?}", e.runs);
    e
}

/// The reported sigma is honest: no error beyond 4 sigma (for a handful of runs of a
/// Gaussian estimator the largest |z| stays under 3.5 with high probability).
fn assert_honest(e: &CalibrationEvaluation) {
    let s = &e.summary;
    assert!(
        s.worst_rotation_z < 4.0 && s.worst_origin_z < 4.0 && s.worst_offset_z < 4.0,
        "errors beyond 4 reported sigmas: {s:?}"
    );
}

/// One bay sweep with a 20 mm range bias and the bay scanner's 0.05 mm/deg slope, in the
/// default suite: offset and slope are recovered, and the frame is as precise as the bay's
/// target allows (a 4 m board 9 m away, swept at 4 deg/s: ~0.005 deg, ~0.5 mm) with no
/// weak-target warning.
#[test]
fn bay_sweep_through_the_calibration_pipeline() {
    let e = run(
        "pipelines/scenes/bay-calibration.yaml",
        vec![Mode::Hz50Step05],
        vec![1],
        vec![0.02],
        5e-5,
    );
    assert_honest(&e);
    let r = &e.runs[0];
    assert!(r.offset_err_mm < 1.0, "{r:?}");
    assert!((r.slope_mm_per_deg - 0.05).abs() < 0.005, "{r:?}");
    // The geometry's precision, as the fit reports it (a change here means a change in what
    // the estimator uses).
    assert!(
        r.rotation_sigma_deg > 0.002 && r.rotation_sigma_deg < 0.01,
        "{r:?}"
    );
    assert!(r.origin_sigma_mm > 0.2 && r.origin_sigma_mm < 1.0, "{r:?}");
    assert!(
        r.rotation_err_deg <= 0.02 && r.origin_err_mm <= 2.0,
        "{r:?}"
    );
    assert!(r.warnings.is_empty(), "{r:?}");
}

/// 5 seeds x both scanner modes x range bias 0 / 20 mm.
fn full_sweep(scene: &str, bias_slope_m_per_deg: f64) -> CalibrationEvaluation {
    run(
        scene,
        vec![Mode::Hz25Step025, Mode::Hz50Step05],
        (1..=5).collect(),
        vec![0.0, 0.02],
        bias_slope_m_per_deg,
    )
}

/// The issue's limits: rotation 0.02 deg, origin 2 mm, range offset 1 mm.
fn assert_within_limits(e: &CalibrationEvaluation) {
    let s = &e.summary;
    assert!(
        s.worst_rotation_deg <= 0.02 && s.worst_origin_mm <= 2.0 && s.worst_offset_mm <= 1.0,
        "{s:?}"
    );
}

#[test]
#[ignore]
fn paper_lab_meets_the_issue_limits_over_seeds_modes_and_bias() {
    let e = full_sweep("pipelines/scenes/paper-lab-calibration.yaml", 0.0);
    assert_honest(&e);
    assert_within_limits(&e);
}

/// The bay again with its scanner's range error slope (0.05 mm/deg), which calibrate.yaml
/// estimates: the frame is as good as without it.
#[test]
#[ignore]
fn bay_with_a_range_slope_stays_within_the_reported_sigma() {
    let e = full_sweep("pipelines/scenes/bay-calibration.yaml", 5e-5);
    assert_honest(&e);
    assert_within_limits(&e);
    assert!(
        e.runs
            .iter()
            .all(|r| (r.slope_mm_per_deg - 0.05).abs() < 0.005),
        "{:?}",
        e.runs
    );
}

#[test]
#[ignore]
fn bay_meets_the_issue_limits_over_seeds_modes_and_bias() {
    let e = full_sweep("pipelines/scenes/bay-calibration.yaml", 0.0);
    assert_honest(&e);
    assert_within_limits(&e);
    assert!(e.runs.iter().all(|r| r.warnings.is_empty()), "{:?}", e.runs);
}
