//! `bedscan evaluate [--count N] [--seed S] [--trucks light,heavy,foam_bed] [--bias-mm B]
//! [--calibration pipeline|truth] [--json] [--set k=v]...`

use std::path::PathBuf;

use bedscan_eval::{evaluate, table, CalibrationSource, EvalOptions};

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
    /// Override for the truck pipelines, e.g. `--set segment.type=plugin` (repeatable).
    #[arg(long = "set")]
    pub sets: Vec<String>,
    /// Keep the simulated recordings here (default: a temporary directory).
    #[arg(long)]
    pub work: Option<PathBuf>,
    /// Print the evaluation as JSON instead of the table.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: Args) -> Result<(), Failure> {
    let calibration = match args.calibration.as_str() {
        "pipeline" => CalibrationSource::Pipeline,
        "truth" => CalibrationSource::Truth,
        other => return Err(Failure::invalid(format!("--calibration {other}: use pipeline or truth"))),
    };
    let options = EvalOptions {
        count: args.count,
        seed: args.seed,
        trucks: args.trucks,
        bias_m: args.bias_mm / 1000.0,
        sigma_m: args.sigma_mm / 1000.0,
        dust_fraction: args.dust_percent / 100.0,
        max_yaw_deg: args.max_yaw_deg,
        max_offset_m: [0.5, 1.0],
        calibration,
        pipelines_dir: args.pipelines,
        truck_sets: args.sets,
    };
    let temp = tempfile::tempdir().map_err(|e| Failure::run(format!("cannot create a work directory: {e}")))?;
    let work = args.work.unwrap_or_else(|| temp.path().to_path_buf());
    let registry = bedscan_stages::builtin_registry();
    let evaluation = evaluate(&options, &registry, &work).map_err(Failure::invalid)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&evaluation).map_err(Failure::run)?);
    } else {
        print!("{}", table(&evaluation));
    }
    if evaluation.summary.failed > 0 {
        return Err(Failure::run(format!("{} of {} scenes gave no result", evaluation.summary.failed, evaluation.summary.scenes)));
    }
    Ok(())
}
