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
) -> CalibrationEvaluation {
    let options = CalibrationOptions {
        scene: repo(scene),
        pipeline: repo("pipelines/calibrate.yaml"),
        modes,
        seeds,
        biases_m,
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

/// One bay sweep with a 20 mm range bias, in the default suite: the bay's target is 9 m from
/// the scanner, so the frame is only as good as its reported sigma (~0.025 deg, ~1 mm; see
/// the module docs of calibrate_321), but the offset is well within 1 mm.
#[test]
fn bay_sweep_through_the_calibration_pipeline() {
    let e = run(
        "pipelines/scenes/bay-calibration.yaml",
        vec![Mode::Hz50Step05],
        vec![1],
        vec![0.02],
    );
    assert_honest(&e);
    let r = &e.runs[0];
    assert!(r.offset_err_mm < 1.0, "{r:?}");
    // The geometry's precision, as the fit reports it (a change here means a change in what
    // the estimator uses).
    assert!(
        r.rotation_sigma_deg > 0.01 && r.rotation_sigma_deg < 0.04,
        "{r:?}"
    );
    assert!(r.origin_sigma_mm > 0.5 && r.origin_sigma_mm < 2.0, "{r:?}");
}

/// 5 seeds x both scanner modes x range bias 0 / 20 mm.
fn full_sweep(scene: &str) -> CalibrationEvaluation {
    run(
        scene,
        vec![Mode::Hz25Step025, Mode::Hz50Step05],
        (1..=5).collect(),
        vec![0.0, 0.02],
    )
}

#[test]
#[ignore]
fn paper_lab_meets_the_issue_limits_over_seeds_modes_and_bias() {
    let e = full_sweep("pipelines/scenes/paper-lab-calibration.yaml");
    assert_honest(&e);
    let s = &e.summary;
    assert!(
        s.worst_rotation_deg <= 0.02 && s.worst_origin_mm <= 2.0 && s.worst_offset_mm <= 1.0,
        "{s:?}"
    );
}

#[test]
#[ignore]
fn bay_errors_stay_within_the_reported_sigma_over_seeds_modes_and_bias() {
    let e = full_sweep("pipelines/scenes/bay-calibration.yaml");
    assert_honest(&e);
    assert!(e.summary.worst_offset_mm <= 1.0, "{:?}", e.summary);
}
