//! Accuracy of the calibration pipeline itself: a calibration scene simulated with several
//! seeds, both scanner modes and range biases, each sweep run through
//! `pipelines/calibrate.yaml` (decode, deskew, sor, ransac_planes, calibrate_321), the
//! written calibration compared with the simulator's true transform and bias. Reports the
//! errors next to the 1-sigma the calibration file claims, so one can see whether the claimed
//! uncertainty is honest.

use std::path::{Path, PathBuf};

use bedscan_pipeline::calibration::{from_rows, Calibration};
use bedscan_pipeline::Registry;
use bedscan_sim::scene::{Mode, Scene};
use nalgebra::Matrix3;
use serde::Serialize;

use crate::{encoder_sets, setup, EvalError};

/// What to run: every combination of `modes` x `biases_m` x `seeds`.
#[derive(Clone, Debug)]
pub struct CalibrationOptions {
    /// The calibration scene (e.g. `pipelines/scenes/bay-calibration.yaml`).
    pub scene: PathBuf,
    /// The calibration pipeline (`pipelines/calibrate.yaml`).
    pub pipeline: PathBuf,
    pub modes: Vec<Mode>,
    pub seeds: Vec<u64>,
    /// Constant range biases of the scanner, metres.
    pub biases_m: Vec<f64>,
    /// The scanner's range error per degree of SICK angle from 90 deg, metres (every run).
    pub bias_slope_m_per_deg: f64,
    pub sigma_m: f64,
    pub dust_fraction: f64,
    /// Extra `--set` overrides for the calibration pipeline.
    pub sets: Vec<String>,
    /// Instead of `scene`'s own bay: one random bay with clutter per seed
    /// ([`crate::bays::random_bay`], `scene` gives the sensor, platform and range model), the
    /// modes and biases taking turns over the seeds.
    pub random_bays: bool,
}

/// One calibration run against the truth, with what the calibration file claims.
#[derive(Clone, Debug, Serialize)]
pub struct CalibrationRun {
    pub mode: String,
    pub seed: u64,
    pub bias_mm: f64,
    /// `None` when the pipeline failed (`error` says why).
    pub error: Option<String>,
    /// Angle of the rotation between estimated and true rotation_from_world, degrees.
    pub rotation_err_deg: f64,
    /// |o2 estimated - o2 true| in R, millimetres.
    pub origin_err_mm: f64,
    /// |range offset estimated - true bias|, millimetres.
    pub offset_err_mm: f64,
    /// The estimated range error slope, mm per degree (0 when not estimated).
    pub slope_mm_per_deg: f64,
    /// The reported 1-sigma of the rotation angle, degrees: sqrt((sx^2 + sy^2 + sz^2) / 2)
    /// from the three axes' direction sigmas (a small rotation by t moves the three axes by a
    /// total squared angle of 2 t^2).
    pub rotation_sigma_deg: f64,
    /// The reported 1-sigma of the origin (total over the three axes), millimetres.
    pub origin_sigma_mm: f64,
    /// The reported 1-sigma of the range offset, millimetres.
    pub offset_sigma_mm: f64,
    /// The calibration's weak-target warnings (`diagnostics.warnings`).
    pub warnings: Vec<String>,
    /// The random bay, with `random_bays`.
    pub bay: Option<crate::bays::BayDesign>,
}

/// Worst errors and the largest error-to-sigma ratios over the runs that succeeded.
#[derive(Clone, Debug, Serialize)]
pub struct CalibrationSummary {
    pub runs: usize,
    pub failed: usize,
    pub worst_rotation_deg: f64,
    pub worst_origin_mm: f64,
    pub worst_offset_mm: f64,
    /// max over runs of error / reported sigma (about 3 at most when the sigma is honest).
    pub worst_rotation_z: f64,
    pub worst_origin_z: f64,
    pub worst_offset_z: f64,
    /// RMS over runs of error / reported sigma (about 1 when the sigma is honest).
    pub rms_rotation_z: f64,
    pub rms_origin_z: f64,
    pub rms_offset_z: f64,
    /// Runs within 0.01 deg and 1 mm (rotation and origin).
    pub within_bar: usize,
}

#[derive(Clone, Debug, Serialize)]
pub struct CalibrationEvaluation {
    pub scene: PathBuf,
    pub sigma_m: f64,
    pub dust_fraction: f64,
    pub bias_slope_m_per_deg: f64,
    pub runs: Vec<CalibrationRun>,
    pub summary: CalibrationSummary,
}

/// The scene with this run's mode, seed and range model. A scene whose scanner runs off its
/// nominal period keeps that drift in the other mode.
fn scene_for(base: &Scene, mode: Mode, seed: u64, bias_m: f64, o: &CalibrationOptions) -> Scene {
    let mut scene = base.clone();
    scene.seed = seed;
    scene.sensor.mode = mode;
    scene.sensor.scan_period_us = period_in_mode(base, mode);
    scene.range.sigma_m = o.sigma_m;
    scene.range.bias_m = bias_m;
    scene.range.bias_slope_m_per_deg = o.bias_slope_m_per_deg;
    scene.range.dust_fraction = o.dust_fraction;
    scene
}

/// The scan period (us) of `base`'s scanner in `mode`: 0 (nominal) for a nominal scanner, and
/// for one that runs off its nominal period (the bay's 25 Hz unit is 0.05% slow) that same
/// drift in `mode`.
pub(crate) fn period_in_mode(base: &Scene, mode: Mode) -> u32 {
    if base.sensor.scan_period_us == 0 {
        return 0;
    }
    let drift = base.sensor.period_us() as f64 * base.sensor.mode.scan_frequency_hz() / 1e6;
    (drift * 1e6 / mode.scan_frequency_hz()).round() as u32
}

fn run_one(
    scene: &Scene,
    o: &CalibrationOptions,
    registry: &Registry,
    dir: &Path,
) -> Result<CalibrationRun, String> {
    let sim = bedscan_sim::simulate::simulate(scene).map_err(|e| format!("simulate: {e}"))?;
    sim.write_dir(dir).map_err(|e| format!("simulate: {e}"))?;
    let truth = &sim.truth;
    let cal_file = dir.join("calibration.yaml");
    let mut sets = encoder_sets(dir, truth);
    sets.push(format!("capture={}", dir.join("capture.cola").display()));
    sets.push(format!("calibration={}", cal_file.display()));
    sets.push(format!("time_offset_s={}", truth.sensor.time_offset_s));
    sets.extend(o.sets.iter().cloned());
    bedscan_pipeline::run_file(&o.pipeline, registry, &sets, None)
        .map_err(|e| format!("calibration pipeline: {e}"))?;
    let cal = Calibration::load(&cal_file).map_err(|e| e.to_string())?;
    let e = compare(&cal, truth);
    Ok(CalibrationRun {
        mode: scene.sensor.mode.name().into(),
        seed: scene.seed,
        bias_mm: scene.range.bias_m * 1e3,
        error: None,
        rotation_err_deg: e.rotation_err_deg,
        origin_err_mm: e.origin_err_mm,
        offset_err_mm: e.offset_err_mm,
        slope_mm_per_deg: cal.range_offset_slope_m_per_deg * 1e3,
        rotation_sigma_deg: e.rotation_sigma_deg,
        origin_sigma_mm: e.origin_sigma_mm,
        offset_sigma_mm: e.offset_sigma_mm,
        warnings: serde_json::from_value(cal.diagnostics["warnings"].clone()).unwrap_or_default(),
        bay: None,
    })
}

/// A calibration against the truth of its sweep, next to the 1-sigma it reports.
#[derive(Clone, Debug, Serialize)]
pub struct CalibrationErrors {
    /// Angle of the rotation between estimated and true rotation_from_world, degrees.
    pub rotation_err_deg: f64,
    /// |o2 estimated - o2 true| in R, millimetres.
    pub origin_err_mm: f64,
    /// |range offset estimated - true bias|, millimetres.
    pub offset_err_mm: f64,
    /// Reported 1-sigma of the rotation angle (see [`CalibrationRun::rotation_sigma_deg`]).
    pub rotation_sigma_deg: f64,
    pub origin_sigma_mm: f64,
    pub offset_sigma_mm: f64,
}

pub fn compare(cal: &Calibration, truth: &bedscan_sim::truth::Truth) -> CalibrationErrors {
    let (est, truth_t) = (
        cal.rotation_from_world(),
        from_rows(&truth.rotation_from_world),
    );
    let rotation =
        |m: &nalgebra::Matrix4<f64>| -> Matrix3<f64> { m.fixed_view::<3, 3>(0, 0).into() };
    let cos =
        (((rotation(&est).transpose() * rotation(&truth_t)).trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
    let origin_true = truth_t.fixed_view::<3, 1>(0, 3).into_owned();
    let sigma = &cal.diagnostics["sigma"];
    let axis = |k: &str| sigma["axes_deg"][k].as_f64().unwrap_or(f64::NAN);
    CalibrationErrors {
        rotation_err_deg: cos.acos().to_degrees(),
        origin_err_mm: (cal.origin_in_rotation() - origin_true).norm() * 1e3,
        offset_err_mm: (cal.range_offset_m - truth.sensor.range_bias_m).abs() * 1e3,
        rotation_sigma_deg: ((axis("x").powi(2) + axis("y").powi(2) + axis("z").powi(2)) / 2.0)
            .sqrt(),
        origin_sigma_mm: sigma["origin_total_mm"].as_f64().unwrap_or(f64::NAN),
        offset_sigma_mm: cal.range_offset_sigma_m * 1e3,
    }
}

/// Runs every combination; a failed run is recorded, not fatal.
pub fn evaluate_calibration(
    o: &CalibrationOptions,
    registry: &Registry,
    work: &Path,
) -> Result<CalibrationEvaluation, EvalError> {
    if o.modes.is_empty() || o.seeds.is_empty() || o.biases_m.is_empty() {
        return Err(setup("nothing to evaluate: give modes, seeds and biases"));
    }
    crate::require_files(
        std::slice::from_ref(&o.pipeline),
        "--pipelines",
        o.pipeline.parent().unwrap_or(Path::new("")),
    )?;
    crate::require_files(
        std::slice::from_ref(&o.scene),
        "--calibration-scene",
        &o.scene,
    )?;
    let base = Scene::load(&o.scene).map_err(setup)?;
    let has_target = base
        .objects
        .iter()
        .any(|ob| matches!(ob, bedscan_sim::Object::CalibrationTarget(_)));
    if !has_target {
        return Err(setup(format!(
            "{}: the scene has no calibration_target",
            o.scene.display()
        )));
    }
    let failed = |mode: Mode, seed: u64, bias_m: f64, error: String| CalibrationRun {
        mode: mode.name().into(),
        seed,
        bias_mm: bias_m * 1e3,
        error: Some(error),
        rotation_err_deg: f64::NAN,
        origin_err_mm: f64::NAN,
        offset_err_mm: f64::NAN,
        slope_mm_per_deg: f64::NAN,
        rotation_sigma_deg: f64::NAN,
        origin_sigma_mm: f64::NAN,
        offset_sigma_mm: f64::NAN,
        warnings: vec![],
        bay: None,
    };
    let mut runs = vec![];
    if o.random_bays {
        for (k, &seed) in o.seeds.iter().enumerate() {
            let mode = o.modes[k % o.modes.len()];
            let bias_m = o.biases_m[(k / o.modes.len()) % o.biases_m.len()];
            let (bay, design) = crate::bays::random_bay(&base, seed);
            let scene = scene_for(&bay, mode, seed, bias_m, o);
            let dir = work.join(format!("random-bay-{seed}"));
            let mut run = run_one(&scene, o, registry, &dir)
                .unwrap_or_else(|error| failed(mode, seed, bias_m, error));
            run.bay = Some(design);
            runs.push(run);
        }
    } else {
        for &mode in &o.modes {
            for &bias_m in &o.biases_m {
                for &seed in &o.seeds {
                    let scene = scene_for(&base, mode, seed, bias_m, o);
                    let dir = work.join(format!(
                        "calibration-{}-{}mm-{seed}",
                        mode.name(),
                        bias_m * 1e3
                    ));
                    runs.push(
                        run_one(&scene, o, registry, &dir)
                            .unwrap_or_else(|error| failed(mode, seed, bias_m, error)),
                    );
                }
            }
        }
    }
    let ok: Vec<&CalibrationRun> = runs.iter().filter(|r| r.error.is_none()).collect();
    let worst = |f: &dyn Fn(&CalibrationRun) -> f64| crate::worst_of(ok.iter().map(|r| f(r)));
    let rms = |f: &dyn Fn(&CalibrationRun) -> f64| {
        (ok.iter().map(|r| f(r).powi(2)).sum::<f64>() / ok.len().max(1) as f64).sqrt()
    };
    let summary = CalibrationSummary {
        runs: runs.len(),
        failed: runs.len() - ok.len(),
        worst_rotation_deg: worst(&|r| r.rotation_err_deg),
        worst_origin_mm: worst(&|r| r.origin_err_mm),
        worst_offset_mm: worst(&|r| r.offset_err_mm),
        worst_rotation_z: worst(&|r| r.rotation_err_deg / r.rotation_sigma_deg),
        worst_origin_z: worst(&|r| r.origin_err_mm / r.origin_sigma_mm),
        worst_offset_z: worst(&|r| r.offset_err_mm / r.offset_sigma_mm),
        rms_rotation_z: rms(&|r| r.rotation_err_deg / r.rotation_sigma_deg),
        rms_origin_z: rms(&|r| r.origin_err_mm / r.origin_sigma_mm),
        rms_offset_z: rms(&|r| r.offset_err_mm / r.offset_sigma_mm),
        within_bar: ok
            .iter()
            .filter(|r| r.rotation_err_deg <= 0.01 && r.origin_err_mm <= 1.0)
            .count(),
    };
    Ok(CalibrationEvaluation {
        scene: o.scene.clone(),
        sigma_m: o.sigma_m,
        dust_fraction: o.dust_fraction,
        bias_slope_m_per_deg: o.bias_slope_m_per_deg,
        runs,
        summary,
    })
}

/// One line per run, then the worst cases.
pub fn calibration_table(e: &CalibrationEvaluation) -> String {
    let mut s = format!(
        "calibration scene {}: range sigma {:.1} mm, dust {:.1}%, bias slope {:.3} mm/deg\n",
        e.scene.display(),
        e.sigma_m * 1e3,
        e.dust_fraction * 1e2,
        e.bias_slope_m_per_deg * 1e3
    );
    s.push_str(&format!(
        "{:<12} {:>5} {:>7} | {:>9} {:>9} {:>5} | {:>7} {:>7} {:>5} | {:>7} {:>7} {:>5}\n",
        "mode",
        "seed",
        "bias",
        "rot deg",
        "sigma",
        "z",
        "o2 mm",
        "sigma",
        "z",
        "b mm",
        "sigma",
        "z"
    ));
    for r in &e.runs {
        if let Some(err) = &r.error {
            s.push_str(&format!(
                "{:<12} {:>5} {:>7.1} | FAILED: {err}\n",
                r.mode, r.seed, r.bias_mm
            ));
            continue;
        }
        s.push_str(&format!(
            "{:<12} {:>5} {:>7.1} | {:>9.5} {:>9.5} {:>5.2} | {:>7.3} {:>7.3} {:>5.2} | {:>7.3} {:>7.3} {:>5.2}\n",
            r.mode,
            r.seed,
            r.bias_mm,
            r.rotation_err_deg,
            r.rotation_sigma_deg,
            r.rotation_err_deg / r.rotation_sigma_deg,
            r.origin_err_mm,
            r.origin_sigma_mm,
            r.origin_err_mm / r.origin_sigma_mm,
            r.offset_err_mm,
            r.offset_sigma_mm,
            r.offset_err_mm / r.offset_sigma_mm,
        ));
        if let Some(bay) = &r.bay {
            s.push_str(&format!(
                "    bay {}: scanner at ({:.1}, {:.1}, {:.1}) m, boards {:.1} x {:.1} m and {:.1} x {:.1} m; {}\n",
                bay.seed,
                bay.scanner_m[0],
                bay.scanner_m[1],
                bay.scanner_m[2],
                bay.boards_m[0][1],
                bay.boards_m[0][2],
                bay.boards_m[1][1],
                bay.boards_m[1][2],
                bay.clutter.join(", ")
            ));
        }
        for w in &r.warnings {
            s.push_str(&format!("    warning: {w}\n"));
        }
    }
    let m = &e.summary;
    if m.failed == m.runs {
        s.push_str(&format!(
            "no results: all {} calibration runs failed, so there is no worst error\n",
            m.runs
        ));
        return s;
    }
    s.push_str(&format!(
        "error / sigma RMS: rotation {:.2}, origin {:.2}, offset {:.2}; within 0.01 deg and 1 mm: {} of {}\n",
        m.rms_rotation_z,
        m.rms_origin_z,
        m.rms_offset_z,
        m.within_bar,
        m.runs - m.failed
    ));
    s.push_str(&format!(
        "worst: rotation {:.5} deg (z {:.2}), origin {:.3} mm (z {:.2}), offset {:.3} mm (z {:.2}); runs {}, failed {}\n",
        m.worst_rotation_deg,
        m.worst_rotation_z,
        m.worst_origin_mm,
        m.worst_origin_z,
        m.worst_offset_mm,
        m.worst_offset_z,
        m.runs,
        m.failed
    ));
    s
}
