//! `bedscan evaluate [--count N] [--seed S] [--trucks light,heavy,foam_bed] [--bias-mm B]
//! [--calibration pipeline|truth] [--segmenter builtin,bands] [--json] [--set k=v]...`
//!
//! `bedscan evaluate --calibration-accuracy [--seeds N] [--calibration-scene FILE]
//! [--random-bays]`: the calibration pipeline alone, over seeds x both scanner modes x bias 0
//! and `--bias-mm`, or over N random bays with clutter.

use std::path::PathBuf;

use bedscan_eval::calibration::{calibration_table, evaluate_calibration, CalibrationOptions};
use bedscan_eval::{evaluate, table, EvalOptions, EvalRequest};
use bedscan_sim::Mode;

use crate::Failure;

pub const ABOUT: &str =
    "Simulate scenes, run calibration and measurement pipelines on each, compare with the truth (Table 3)";

#[derive(clap::Args)]
pub struct Args {
    /// Number of truck scenes.
    #[arg(long, default_value_t = 20)]
    pub count: usize,
    /// Seed of the scene randomisation (offsets, yaw, simulator seeds).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Truck types, cycled over the scenes.
    #[arg(long, value_delimiter = ',', default_value = "light,heavy,foam_bed")]
    pub trucks: Vec<String>,
    /// Systematic range bias of the scanner in every sweep, millimetres.
    #[arg(long, default_value_t = 0.0)]
    pub bias_mm: f64,
    /// Range noise (1 sigma), millimetres.
    #[arg(long, default_value_t = 12.0)]
    pub sigma_mm: f64,
    /// Share of dust beams, percent.
    #[arg(long, default_value_t = 1.0)]
    pub dust_percent: f64,
    /// Largest |yaw| of a parked truck, degrees.
    #[arg(long, default_value_t = 5.0)]
    pub max_yaw_deg: f64,
    /// Where the calibration comes from: `pipeline` (simulated calibration sweep through
    /// pipelines/calibrate.yaml) or `truth` (the simulator's transform, no range offset).
    #[arg(long, default_value = "pipeline")]
    pub calibration: String,
    /// The repository's pipelines directory.
    #[arg(long, default_value = "pipelines")]
    pub pipelines: PathBuf,
    /// Segmenters to compare on the same recordings: `builtin` (the truck pipeline's
    /// segment_bed) and/or plugin names (`bands`), each found like the plugin stage's `name:`
    /// (BEDSCAN_PLUGIN_PATH, then next to this executable: build a shipped plugin first, e.g.
    /// `cargo build --release -p bedscan-plugin-bands`). `NAME:SCRIPT` gives a plugin its
    /// script: `python:my_segmenter.py` runs that file's `segment` function (docs/python.md).
    #[arg(long, value_delimiter = ',', default_value = "builtin")]
    pub segmenter: Vec<String>,
    /// Override for the truck pipelines (or, with --calibration-accuracy, the calibration
    /// pipeline), e.g. `--set corners.repark_omega_deg=2` (repeatable).
    #[arg(long = "set")]
    pub sets: Vec<String>,
    /// Override for every simulated scene (truck and calibration sweeps), `path.to.key=value`
    /// (a YAML value), e.g. `--scene-set beam.footprint=spot` for the beam's footprint
    /// (docs/footprint.md) (repeatable).
    #[arg(long = "scene-set")]
    pub scene_sets: Vec<String>,
    /// Evaluate the calibration pipeline alone: the calibration scene over `--seeds` seeds x
    /// both scanner modes x range bias 0 and `--bias-mm` (20 mm when 0), errors against the
    /// truth next to the reported 1-sigma.
    #[arg(long)]
    pub calibration_accuracy: bool,
    /// With --calibration-accuracy: the calibration scene.
    #[arg(long, default_value = "pipelines/scenes/bay-calibration.yaml")]
    pub calibration_scene: PathBuf,
    /// With --calibration-accuracy: the scanner's range error per degree of beam angle
    /// (mm/deg), in every run.
    #[arg(long, default_value_t = 0.0)]
    pub bias_slope_mm_per_deg: f64,
    /// With --calibration-accuracy: seeds 1..=N.
    #[arg(long, default_value_t = 5)]
    pub seeds: u64,
    /// With --calibration-accuracy: one random bay with clutter per seed (scanner height and
    /// position, target sizes, a gantry, walls, a parked truck, spare boards, pallets) instead
    /// of the calibration scene's bay, whose sensor, platform and range model are kept; modes
    /// and biases take turns over the seeds.
    #[arg(long)]
    pub random_bays: bool,
    /// Keep the simulated recordings here (default: a temporary directory).
    #[arg(long)]
    pub work: Option<PathBuf>,
    /// Print the evaluation as JSON instead of the table.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: Args) -> Result<(), Failure> {
    if args.calibration_accuracy {
        return run_calibration_accuracy(args);
    }
    let request = EvalRequest {
        count: args.count,
        seed: args.seed,
        trucks: args.trucks,
        bias_mm: args.bias_mm,
        sigma_mm: args.sigma_mm,
        dust_percent: args.dust_percent,
        max_yaw_deg: args.max_yaw_deg,
        calibration: args.calibration,
        pipelines: args.pipelines,
        segmenters: args.segmenter,
        sets: args.sets,
        scene_sets: args.scene_sets,
        plugin_sets: vec![],
    };
    // Its errors name the field first: as an option here.
    let options = EvalOptions::from_request(request).map_err(|e| Failure::invalid(format!("--{e}")))?;
    let (_temp, work) = work_dir(args.work)?;
    let registry = bedscan_stages::builtin_registry();
    let evaluation = evaluate(&options, &registry, &work).map_err(Failure::invalid)?;
    print_as(args.json, &evaluation, table)?;
    for seg in &evaluation.segmenters {
        if seg.summary.failed > 0 {
            return Err(Failure::run(format!(
                "{}: {} of {} scenes gave no result",
                seg.segmenter, seg.summary.failed, seg.summary.scenes
            )));
        }
    }
    Ok(())
}

/// `--work DIR`, or a temporary directory (kept alive by the returned guard).
fn work_dir(work: Option<PathBuf>) -> Result<(tempfile::TempDir, PathBuf), Failure> {
    bedscan_eval::work_dir(work).map_err(Failure::run)
}

/// JSON with `--json`, else the text table.
fn print_as<T: serde::Serialize>(json: bool, value: &T, text: fn(&T) -> String) -> Result<(), Failure> {
    if json {
        outln!("{}", serde_json::to_string_pretty(value).map_err(Failure::run)?);
    } else {
        out!("{}", text(value));
    }
    Ok(())
}

fn run_calibration_accuracy(args: Args) -> Result<(), Failure> {
    let bias_mm = if args.bias_mm == 0.0 { 20.0 } else { args.bias_mm };
    let options = CalibrationOptions {
        scene: args.calibration_scene,
        pipeline: args.pipelines.join("calibrate.yaml"),
        modes: vec![Mode::Hz25Step025, Mode::Hz50Step05],
        seeds: (1..=args.seeds).collect(),
        biases_m: vec![0.0, bias_mm / 1000.0],
        bias_slope_m_per_deg: args.bias_slope_mm_per_deg / 1000.0,
        sigma_m: args.sigma_mm / 1000.0,
        dust_fraction: args.dust_percent / 100.0,
        sets: args.sets,
        random_bays: args.random_bays,
    };
    let (_temp, work) = work_dir(args.work)?;
    let registry = bedscan_stages::builtin_registry();
    let evaluation = evaluate_calibration(&options, &registry, &work).map_err(Failure::invalid)?;
    print_as(args.json, &evaluation, calibration_table)?;
    if evaluation.summary.failed > 0 {
        return Err(Failure::run(format!(
            "{} of {} calibration runs failed",
            evaluation.summary.failed, evaluation.summary.runs
        )));
    }
    Ok(())
}
