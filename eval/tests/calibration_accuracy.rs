//! The calibration pipeline (`pipelines/calibrate.yaml`) on simulated calibration sweeps,
//! against the simulator's truth: the frame, the range offset and whether the reported
//! 1-sigma is honest.
//!
//! The sweeps behind the README's calibration-accuracy table (5 seeds x both modes x bias
//! 0 / 20 mm, the paper's lab and the bundled bay) hold every figure of it to twice the
//! README's; they are `#[ignore]`d in the default suite and run by `.ci/run`
//! (`cargo test -p bedscan-eval --test calibration_accuracy -- --ignored --nocapture`; the
//! same sweeps through the CLI: `bedscan evaluate --calibration-accuracy`).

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
        random_bays: false,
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

/// The calibration accuracy targets: rotation 0.02 deg, origin 2 mm, range offset 1 mm.
fn assert_within_targets(e: &CalibrationEvaluation) {
    let s = &e.summary;
    assert!(
        s.worst_rotation_deg <= 0.02 && s.worst_origin_mm <= 2.0 && s.worst_offset_mm <= 1.0,
        "{s:?}"
    );
}

/// The numbers of one cell of a README table row, in order ("0.0075 deg (z 1.0, rms 0.6)"
/// gives 0.0075, 1.0, 0.6).
fn numbers(cell: &str) -> Vec<f64> {
    cell.split(|c: char| !(c.is_ascii_digit() || c == '.' || c == '-'))
        .filter_map(|w| w.trim_matches('.').parse().ok())
        .collect()
}

/// The README's calibration-accuracy row whose first cell starts with `scene`: per cell its
/// numbers (worst rotation, origin, offset each with z and rms; then the reported 1-sigmas).
fn readme_row(scene: &str) -> Vec<Vec<f64>> {
    let readme = std::fs::read_to_string(repo("README.md")).unwrap();
    let row = readme
        .lines()
        .find(|l| l.starts_with(&format!("| {scene}")))
        .unwrap_or_else(|| panic!("README: no calibration-accuracy row `{scene}`"));
    row.split('|')
        .map(str::trim)
        .filter(|c| !c.is_empty())
        .skip(1)
        .map(numbers)
        .collect()
}

/// Every figure of the README's row for this sweep: each worst error, its z and the RMS of z
/// within twice the README's, and the largest reported 1-sigma within twice the README's (a
/// figure printed as 0 bounds at its last printed digit).
fn assert_as_the_readme_says(scene: &str, e: &CalibrationEvaluation) {
    let row = readme_row(scene);
    assert_eq!(row.len(), 4, "README row `{scene}`: {row:?}");
    let s = &e.summary;
    let largest = |f: fn(&bedscan_eval::calibration::CalibrationRun) -> f64| {
        e.runs.iter().map(f).fold(0.0, f64::max)
    };
    let measured = [
        [s.worst_rotation_deg, s.worst_rotation_z, s.rms_rotation_z],
        [s.worst_origin_mm, s.worst_origin_z, s.rms_origin_z],
        [s.worst_offset_mm, s.worst_offset_z, s.rms_offset_z],
        [
            largest(|r| r.rotation_sigma_deg),
            largest(|r| r.origin_sigma_mm),
            largest(|r| r.offset_sigma_mm),
        ],
    ];
    let names = [
        ["worst rotation deg", "its z", "rotation z rms"],
        ["worst origin mm", "its z", "origin z rms"],
        ["worst offset mm", "its z", "offset z rms"],
        ["rotation sigma deg", "origin sigma mm", "offset sigma mm"],
    ];
    for (k, cell) in row.iter().enumerate() {
        assert!(cell.len() >= 3, "README row `{scene}` cell {k}: {cell:?}");
        for j in 0..3 {
            let bound = (2.0 * cell[j]).max(if k == 0 || (k == 3 && j == 0) {
                0.0001
            } else {
                0.01
            });
            assert!(
                measured[k][j] <= bound,
                "{scene}: {} {} against the README's {} (bound {bound}); {s:?}",
                names[k][j],
                measured[k][j],
                cell[j]
            );
        }
    }
}

/// The README's calibration-accuracy table, row by row, from the sweeps it names (run by
/// `.ci/run`: `cargo test -p bedscan-eval --test calibration_accuracy -- --ignored`).
#[test]
#[ignore = "20 calibration sweeps per scene: run by .ci/run"]
fn paper_lab_as_the_readme_says() {
    let e = full_sweep("pipelines/scenes/paper-lab-calibration.yaml", 0.0);
    assert_honest(&e);
    assert_within_targets(&e);
    assert_as_the_readme_says("paper's lab", &e);
}

#[test]
#[ignore = "20 calibration sweeps per scene: run by .ci/run"]
fn bundled_bay_as_the_readme_says() {
    let e = full_sweep("pipelines/scenes/bay-calibration.yaml", 0.0);
    assert_honest(&e);
    assert_within_targets(&e);
    assert_as_the_readme_says("bundled bay", &e);
    assert!(e.runs.iter().all(|r| r.warnings.is_empty()), "{:?}", e.runs);
}

/// The bay again with its scanner's range error slope (0.05 mm/deg), which calibrate.yaml
/// estimates: the frame is as good as without it (the README's figures for the bay hold).
#[test]
#[ignore = "20 calibration sweeps per scene: run by .ci/run"]
fn bay_with_a_range_slope_as_the_readme_says() {
    let e = full_sweep("pipelines/scenes/bay-calibration.yaml", 5e-5);
    assert_honest(&e);
    assert_within_targets(&e);
    assert_as_the_readme_says("bundled bay", &e);
    assert!(
        e.runs
            .iter()
            .all(|r| (r.slope_mm_per_deg - 0.05).abs() < 0.005),
        "{:?}",
        e.runs
    );
}

/// One calibration sweep of `scene` at 12 deg/s, 50 Hz (a quicker sweep than the bay's 4 deg/s,
/// so the frame's sigma is about twice the bay's), through pipelines/calibrate.yaml with every
/// default: the calibration file and its errors against the truth.
fn calibrate_scene(
    scene: &bedscan_sim::Scene,
) -> (
    bedscan_pipeline::calibration::Calibration,
    bedscan_eval::calibration::CalibrationErrors,
) {
    let mut scene = scene.clone();
    scene.platform.rate_deg_s = 12.0;
    scene.sensor.mode = Mode::Hz50Step05;
    scene.sensor.scan_period_us = 20010;
    let sim = bedscan_sim::simulate(&scene).unwrap();
    let dir = tempfile::tempdir().unwrap();
    sim.write_dir(dir.path()).unwrap();
    let t = &sim.truth;
    let cal_file = dir.path().join("calibration.yaml");
    let sets = vec![
        format!("capture={}", dir.path().join("capture.cola").display()),
        format!("calibration={}", cal_file.display()),
        format!("ticks_per_rev={}", t.encoder.ticks_per_rev.unwrap()),
        format!("zero_ticks={}", t.encoder.zero_ticks.unwrap()),
        format!("time_offset_s={}", t.sensor.time_offset_s),
        format!("r_m={}", t.sensor.r_m),
    ];
    bedscan_pipeline::run_file(
        &repo("pipelines/calibrate.yaml"),
        &bedscan_stages::builtin_registry(),
        &sets,
        None,
    )
    .unwrap_or_else(|e| panic!("{}: {e}", scene.name));
    let cal = bedscan_pipeline::calibration::Calibration::load(&cal_file).unwrap();
    let errors = bedscan_eval::calibration::compare(&cal, t);
    (cal, errors)
}

/// Errors within 4 reported sigmas (rotation, origin, offset).
fn assert_within_sigma(name: &str, e: &bedscan_eval::calibration::CalibrationErrors) {
    assert!(
        e.rotation_err_deg < 4.0 * e.rotation_sigma_deg
            && e.origin_err_mm < 4.0 * e.origin_sigma_mm
            && e.offset_err_mm < 4.0 * e.offset_sigma_mm,
        "{name}: {e:?}"
    );
}

/// The bundled clutter scenes calibrate with every default of calibrate.yaml, and the
/// calibration names the planes it rejected with the reason that tells them apart.
#[test]
fn clutter_scenes_calibrate_and_say_what_they_rejected() {
    for (file, reason) in [
        (
            "bay-calibration-gantry.yaml",
            "on the mount's side of the scanner",
        ),
        (
            "bay-calibration-walls.yaml",
            "not a corner seen from inside",
        ),
        (
            "bay-calibration-parked-truck.yaml",
            "above the ground and smaller",
        ),
        ("bay-calibration-second-boards.yaml", "not at right angles"),
    ] {
        let scene = bedscan_sim::Scene::load(&repo(&format!("pipelines/scenes/{file}"))).unwrap();
        let (cal, errors) = calibrate_scene(&scene);
        assert_within_sigma(file, &errors);
        let rejected = cal.diagnostics["rejected_planes"].as_array().unwrap();
        assert!(
            rejected
                .iter()
                .any(|r| r["reason"].as_str().unwrap().contains(reason)),
            "{file}: no plane rejected as `{reason}`: {rejected:#?}"
        );
    }
}

/// A bay nobody tuned anything to (bedscan_eval::bays): its own scanner height and target,
/// a gantry, walls, a parked truck, spare boards and pallets at random.
#[test]
fn a_random_bay_with_clutter_calibrates() {
    let base = bedscan_sim::Scene::load(&repo("pipelines/scenes/bay-calibration.yaml")).unwrap();
    for seed in [11, 12] {
        let (bay, design) = bedscan_eval::bays::random_bay(&base, seed);
        let (cal, errors) = calibrate_scene(&bay);
        assert_within_sigma(&format!("{design:?}"), &errors);
        assert!(cal.diagnostics["rejected_planes"].as_array().unwrap().len() >= 3);
    }
}

/// A dusty bay and a noisy scanner: 5 % dust (returns 0.3-3 m from the scanner, where every
/// beam passes, so it is dense there and each scan's dust lies in that scan's plane) and
/// 25 mm range noise. calibrate.yaml's dust_filter takes the lone returns before RANSAC
/// (which found slabs of dust that cut a board apart: "a board is missing"), and the
/// noise-adaptive bands keep each plane whole: the calibration is within its sigma.
#[test]
fn a_dusty_bay_with_a_noisy_scanner_calibrates_within_its_sigma() {
    let mut scene =
        bedscan_sim::Scene::load(&repo("pipelines/scenes/bay-calibration.yaml")).unwrap();
    scene.range.dust_fraction = 0.05;
    scene.range.sigma_m = 0.025;
    let (_, errors) = calibrate_scene(&scene);
    assert_within_sigma("5 % dust, 25 mm noise", &errors);
}
