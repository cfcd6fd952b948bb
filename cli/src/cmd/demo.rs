//! `bedscan demo [--out DIR]`: the first five minutes. Simulates a calibration sweep and a
//! truck sweep of the bundled loading bay, runs the calibration pipeline and then a truck
//! pipeline through the engine, exactly as `bedscan run` would, and compares the measurement
//! with the simulator's truth in a table like the paper's Table 3. Everything it makes goes
//! into one folder: the sweeps, both runs' report.json, the LAS dumps, the pictures and
//! `demo.json` (the comparison).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use bedscan_pipeline::calibration::{from_rows, Calibration};
use bedscan_pipeline::config::Pipeline;
use bedscan_pipeline::exec::{RunOptions, RunResult};
use bedscan_pipeline::measurement::Measurement;
use bedscan_pipeline::Frame;
use bedscan_render::RenderOptions;
use bedscan_sim::{Scene, Simulation, Truth};
use nalgebra::{Matrix3, Vector3};
use serde_json::json;

use crate::Failure;

pub const ABOUT: &str =
    "Simulate the bundled bay, calibrate, measure a truck bed; print measured vs true, write reports, LAS dumps and pictures";

#[derive(clap::Args)]
pub struct Args {
    /// Output folder (created; files in it are replaced).
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
    /// Scene of the calibration sweep.
    #[arg(long, default_value = "pipelines/scenes/bay-calibration.yaml")]
    pub calibration_scene: PathBuf,
    /// Scene of the truck sweep.
    #[arg(long, default_value = "pipelines/scenes/bay-light-truck.yaml")]
    pub truck_scene: PathBuf,
    /// The calibration pipeline.
    #[arg(long, default_value = "pipelines/calibrate.yaml")]
    pub calibration_pipeline: PathBuf,
    /// The truck pipeline (one file per truck type).
    #[arg(long, default_value = "pipelines/trucks/light.yaml")]
    pub truck_pipeline: PathBuf,
    /// Turn the platform this many times faster than the scenes say (the same sweep in
    /// that many times fewer scans): a coarser, quicker demo.
    #[arg(long, default_value_t = 1.0)]
    pub speedup: f64,
    /// Override a param of the truck pipeline (`name=value`, as `bedscan run --set`).
    #[arg(long = "set", value_name = "K=V")]
    pub sets: Vec<String>,
    /// Worker threads (default: one per core).
    #[arg(long)]
    pub threads: Option<usize>,
}

/// A bundled file: as given when it exists (relative to the working directory), otherwise
/// the same relative path inside the source tree, so `bedscan demo` also works outside the
/// repository root.
fn bundled(path: &Path) -> PathBuf {
    if path.exists() || path.is_absolute() {
        return path.to_path_buf();
    }
    let in_tree = Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(path);
    if in_tree.exists() {
        in_tree
    } else {
        path.to_path_buf()
    }
}

pub fn run(args: Args) -> Result<(), Failure> {
    if !(args.speedup.is_finite() && args.speedup >= 1.0) {
        return Err(Failure::invalid(format!(
            "--speedup {}: must be a number >= 1",
            args.speedup
        )));
    }
    let t0 = Instant::now();
    let cal_scene = load_scene(&bundled(&args.calibration_scene), args.speedup)?;
    let truck_scene = load_scene(&bundled(&args.truck_scene), args.speedup)?;
    let out = args.out.clone();
    std::fs::create_dir_all(&out)
        .map_err(|e| Failure::run(format!("{}: cannot create: {e}", out.display())))?;

    // 1. The two sweeps, simulated side by side.
    let (cal_sim, truck_sim) = rayon::join(
        || bedscan_sim::simulate(&cal_scene),
        || bedscan_sim::simulate(&truck_scene),
    );
    let cal_sim = cal_sim.map_err(|e| {
        Failure::run(format!(
            "simulating {}: {e}",
            args.calibration_scene.display()
        ))
    })?;
    let truck_sim = truck_sim
        .map_err(|e| Failure::run(format!("simulating {}: {e}", args.truck_scene.display())))?;
    let cal_dir = out.join("sweeps/calibration");
    let truck_dir = out.join("sweeps/truck");
    for (sim, dir) in [(&cal_sim, &cal_dir), (&truck_sim, &truck_dir)] {
        sim.write_dir(dir)
            .map_err(|e| Failure::run(format!("writing {}: {e}", dir.display())))?;
    }
    let t_sim = t0.elapsed().as_secs_f64();
    outln!(
        "bedscan demo: simulated `{}` ({} beams) and `{}` ({} beams) in {t_sim:.2} s",
        cal_sim.truth.scene,
        cal_sim.truth.counts.beams,
        truck_sim.truth.scene,
        truck_sim.truth.counts.beams
    );

    // 2. Calibration: the pipeline writes the calibration file the truck pipeline reads.
    let calibration_file = out.join("calibration.yaml");
    let mut cal_sets = sweep_params(&cal_dir, &cal_sim);
    cal_sets.push(("calibration".into(), calibration_file.display().to_string()));
    let t1 = Instant::now();
    let cal_run = run_pipeline(
        &bundled(&args.calibration_pipeline),
        &cal_sets,
        &[],
        &out.join("calibration"),
        &[("ransac_planes", out.join("calibration-planes.las"))],
        args.threads,
    )?;
    let t_cal = t1.elapsed().as_secs_f64();
    let calibration = match find_output(&cal_run, |o| o.calibration.clone()) {
        Some(c) => c,
        None => Arc::new(Calibration::load(&calibration_file).map_err(Failure::run)?),
    };
    let cal_check = compare_calibration(&calibration, &cal_sim.truth);
    outln!(
        "calibration ({t_cal:.2} s): rotation error {:.4} deg, origin error {:.2} mm, range offset {:.2} ± {:.2} mm (true {:.2} mm)",
        cal_check.rotation_error_deg,
        cal_check.origin_error_mm,
        calibration.range_offset_m * 1000.0,
        calibration.range_offset_sigma_m * 1000.0,
        cal_sim.truth.sensor.range_bias_m * 1000.0
    );

    // 3. The truck: decode, deskew, transform with the calibration, clean, segment, measure.
    let mut truck_sets = sweep_params(&truck_dir, &truck_sim);
    truck_sets.push(("calibration".into(), calibration_file.display().to_string()));
    let t2 = Instant::now();
    let truck_run = run_pipeline(
        &bundled(&args.truck_pipeline),
        &truck_sets,
        &args.sets,
        &out.join("truck"),
        &[
            ("transform", out.join("truck-raw.las")),
            ("sor", out.join("truck-cleaned.las")),
            ("segment_bed", out.join("truck-segmented.las")),
        ],
        args.threads,
    )?;
    let t_truck = t2.elapsed().as_secs_f64();
    let measurement = find_output(&truck_run, |o| o.measurement.clone()).ok_or_else(|| {
        Failure::run(format!(
            "{}: no stage produced a measurement",
            args.truck_pipeline.display()
        ))
    })?;
    let truth = truck_sim.truth.bed.as_ref().ok_or_else(|| {
        Failure::run(format!(
            "{}: the scene has no truck bed",
            args.truck_scene.display()
        ))
    })?;
    let rows = table_rows(&measurement, &truth.figures);
    outln!(
        "truck `{}` ({t_truck:.2} s), measured against the simulator's truth:",
        truth.truck_kind
    );
    out!("{}", format_table(&rows));
    outln!("  (the paper's worst errors, Table 3: length 15.3, width 14.1, height 12.0, A 16.8 mm, omega 0.18 deg)");
    if measurement.repark {
        outln!(
            "  repark: |omega| is over the truck type's threshold: the truck must be re-parked"
        );
    }

    // 4. Pictures of what was measured.
    let mut files: Vec<PathBuf> = vec![];
    let opts = RenderOptions::default();
    let segmented = find_output(&truck_run, |o| {
        o.cloud
            .clone()
            .filter(|c| c.frame == Frame::World && c.label.is_some() && o.measurement.is_none())
    });
    // The truck pipeline may clean by labelling (segment_bed marks dust as noise) rather
    // than with an `sor` stage: then the cleaned dump is the segmented cloud without noise.
    let cleaned_path = out.join("truck-cleaned.las");
    let has_cleaned = truck_run.records.iter().any(|r| r.dump.as_ref().is_some_and(|d| d.path == cleaned_path));
    if let (false, Some(cloud)) = (has_cleaned, &segmented) {
        let keep: Vec<bool> = cloud.labels_or_default().iter().map(|&l| l != bedscan_pipeline::labels::NOISE).collect();
        bedscan_pipeline::las::write_las(&cleaned_path, &cloud.filter(&keep)).map_err(Failure::run)?;
        files.push(cleaned_path);
    }
    if let Some(cloud) = &segmented {
        files.extend(picture(
            &out.join("bed-top.svg"),
            bedscan_render::bed_top_view(cloud, &measurement, &opts),
        )?);
        files.extend(picture(
            &out.join("bed-side.svg"),
            bedscan_render::bed_side_view(cloud, &measurement, &opts),
        )?);
    } else {
        eprintln!("warning: the truck pipeline has no labelled cloud in W: no bed pictures");
    }
    if let Some(planes_cloud) = find_output(&cal_run, |o| {
        o.cloud.clone().filter(|c| c.plane_id.is_some())
    }) {
        files.extend(picture(
            &out.join("calibration.svg"),
            bedscan_render::calibration_view(&planes_cloud, &calibration, &opts),
        )?);
    }

    // 5. demo.json: the comparison, next to the two report.json.
    let summary = json!({
        "calibration_scene": cal_sim.truth.scene,
        "truck_scene": truck_sim.truth.scene,
        "truck_kind": truth.truck_kind,
        "speedup": args.speedup,
        "calibration": {
            "rotation_error_deg": cal_check.rotation_error_deg,
            "origin_error_mm": cal_check.origin_error_mm,
            "range_offset_mm": calibration.range_offset_m * 1000.0,
            "range_offset_sigma_mm": calibration.range_offset_sigma_m * 1000.0,
            "true_range_bias_mm": cal_sim.truth.sensor.range_bias_m * 1000.0,
        },
        "measurement": &*measurement,
        "truth": truth,
        "rows": rows.iter().map(|r| json!({
            "figure": r.name, "unit": r.unit, "measured": r.measured, "truth": r.truth,
            "error": r.measured - r.truth, "sigma": r.sigma,
        })).collect::<Vec<_>>(),
        "seconds": { "simulate": t_sim, "calibration": t_cal, "truck": t_truck, "total": t0.elapsed().as_secs_f64() },
    });
    let demo_json = out.join("demo.json");
    let text = serde_json::to_string_pretty(&summary).map_err(Failure::run)?;
    bedscan_pipeline::atomic::write_bytes_atomic(&demo_json, text.as_bytes())
        .map_err(Failure::run)?;
    files.push(demo_json);
    for run in [&cal_run, &truck_run] {
        files.extend(run.report_path.iter().cloned());
        files.extend(
            run.records
                .iter()
                .filter_map(|r| r.dump.as_ref().map(|d| d.path.clone())),
        );
    }
    files.push(calibration_file);
    outln!("wrote:");
    let cwd = std::env::current_dir().unwrap_or_default();
    for f in &files {
        outln!("  {}", f.strip_prefix(&cwd).unwrap_or(f).display());
    }
    outln!("done in {:.2} s", t0.elapsed().as_secs_f64());
    Ok(())
}

fn load_scene(path: &Path, speedup: f64) -> Result<Scene, Failure> {
    let mut scene =
        Scene::load(path).map_err(|e| Failure::invalid(format!("{}: {e}", path.display())))?;
    if speedup != 1.0 {
        // Same angles, `speedup` times faster: fewer scans, so a quicker run.
        scene.platform.rate_deg_s *= speedup;
        if let Some(d) = scene.platform.duration_s.as_mut() {
            *d /= speedup;
        }
        if let Some(r) = scene.platform.ripple.as_mut() {
            r.amplitude_deg_s *= speedup;
            r.period_s /= speedup;
        }
    }
    Ok(scene)
}

/// The params a pipeline needs for a simulated sweep: the capture, the encoder log (empty
/// when the angle is in the telegrams) and the sensor settings truth.json records (what a
/// user reads off the hardware: r, time offset, encoder ticks).
fn sweep_params(dir: &Path, sim: &Simulation) -> Vec<(String, String)> {
    let truth = &sim.truth;
    let encoder = if sim.encoder_csv.is_some() { dir.join("encoder.csv").display().to_string() } else { String::new() };
    let angle_source = match (encoder.is_empty(), truth.encoder.ticks_per_rev) {
        (false, _) => "encoder_log",
        (true, Some(_)) => "encoder_block",
        (true, None) => "auto",
    };
    let mut params = vec![
        ("capture".to_string(), dir.join("capture.cola").display().to_string()),
        ("angle_source".to_string(), angle_source.to_string()),
        ("encoder".to_string(), encoder),
        ("r_m".to_string(), truth.sensor.r_m.to_string()),
        ("time_offset_s".to_string(), truth.sensor.time_offset_s.to_string()),
    ];
    if angle_source == "encoder_block" {
        if let Some(ticks) = truth.encoder.ticks_per_rev {
            params.push(("ticks_per_rev".to_string(), ticks.to_string()));
        }
        if let Some(zero) = truth.encoder.zero_ticks {
            params.push(("zero_ticks".to_string(), zero.to_string()));
        }
    }
    params
}

/// Loads, plans and runs a pipeline, with a LAS dump for the first stage of each listed type.
fn run_pipeline(
    path: &Path,
    sets: &[(String, String)],
    extra_sets: &[String],
    out_dir: &Path,
    dumps: &[(&str, PathBuf)],
    threads: Option<usize>,
) -> Result<RunResult, Failure> {
    let registry = bedscan_stages::builtin_registry();
    // Pass only the params the pipeline declares (a truck type need not have them all).
    let declared = Pipeline::load(path, &[])?;
    let sets: Vec<String> = sets
        .iter()
        .filter(|(name, _)| declared.params.iter().any(|(p, _)| p == name))
        .map(|(name, value)| format!("{name}={value}"))
        .chain(extra_sets.iter().cloned())
        .collect();
    let mut pipeline = Pipeline::load(path, &sets)?;
    for (type_name, dump) in dumps {
        if let Some(stage) = pipeline
            .stages
            .iter_mut()
            .find(|s| s.type_name == *type_name)
        {
            let mark = stage.mark.clone();
            // A relative dump path would be inside the run's own folder.
            let dump = std::path::absolute(dump).unwrap_or_else(|_| dump.clone());
            stage.dump = Some((dump, mark));
        }
    }
    let plan = pipeline.plan(&registry)?;
    for w in &plan.warnings {
        eprintln!("warning: {w}");
    }
    let options = RunOptions {
        out_dir: Some(out_dir.to_path_buf()),
        progress: true,
        threads,
    };
    let result = plan
        .run(&options)
        .map_err(|e| Failure::run(format!("{}: {e}", path.display())))?;
    for w in &result.warnings {
        eprintln!("warning: {w}");
    }
    Ok(result)
}

/// The first value `get` finds in a run's outputs, in pipeline-file order from the last
/// stage back (the most processed value wins).
fn find_output<T>(
    run: &RunResult,
    get: impl Fn(&bedscan_pipeline::Output) -> Option<Arc<T>>,
) -> Option<Arc<T>> {
    run.records
        .iter()
        .rev()
        .find_map(|r| run.outputs.get(&r.id).and_then(|o| get(o)))
}

/// Writes the picture as SVG and, beside it, as PNG (for viewers without SVG). Without any
/// font installed the PNG is left out with a warning (its labels would be missing); the SVG
/// has them.
fn picture(
    path: &Path,
    svg: Result<String, bedscan_pipeline::StageError>,
) -> Result<Vec<PathBuf>, Failure> {
    let svg = svg.map_err(|e| Failure::run(format!("{}: {e}", path.display())))?;
    bedscan_render::write_svg(path, &svg).map_err(Failure::run)?;
    let mut files = vec![path.to_path_buf()];
    if bedscan_render::png_fonts_installed() {
        let png = path.with_extension("png");
        bedscan_render::write_png(&png, &svg).map_err(Failure::run)?;
        files.push(png);
    } else {
        eprintln!(
            "warning: {}: no PNG beside it: no font is installed for its labels (e.g. apt-get install fonts-dejavu-core)",
            path.display()
        );
    }
    Ok(files)
}

struct CalibrationCheck {
    rotation_error_deg: f64,
    origin_error_mm: f64,
}

/// Angle of the rotation between the estimated and the true W, and the distance between the
/// estimated and the true origin o2 (in R).
fn compare_calibration(cal: &Calibration, truth: &Truth) -> CalibrationCheck {
    let est = cal.world_from_rotation();
    let tru = from_rows(&truth.world_from_rotation);
    let r_est: Matrix3<f64> = est.fixed_view::<3, 3>(0, 0).into_owned();
    let r_tru: Matrix3<f64> = tru.fixed_view::<3, 3>(0, 0).into_owned();
    let cos = (((r_est * r_tru.transpose()).trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
    let o_est: Vector3<f64> = cal.origin_in_rotation();
    let o_tru: Vector3<f64> = from_rows(&truth.rotation_from_world)
        .fixed_view::<3, 1>(0, 3)
        .into_owned();
    CalibrationCheck {
        rotation_error_deg: cos.acos().to_degrees(),
        origin_error_mm: (o_est - o_tru).norm() * 1000.0,
    }
}

/// One line of the Table-3-like comparison.
struct Row {
    name: &'static str,
    unit: &'static str,
    measured: f64,
    truth: f64,
    sigma: f64,
}

fn table_rows(m: &Measurement, truth: &bedscan_pipeline::measurement::BedFigures) -> Vec<Row> {
    let (f, s) = (&m.figures, &m.sigma);
    let row = |name, unit, measured, truth, sigma| Row {
        name,
        unit,
        measured,
        truth,
        sigma,
    };
    vec![
        row("length", "mm", f.length_mm, truth.length_mm, s.length_mm),
        row("width", "mm", f.width_mm, truth.width_mm, s.width_mm),
        row("height", "mm", f.height_mm, truth.height_mm, s.height_mm),
        row("A x", "mm", f.a_mm[0], truth.a_mm[0], s.a_mm[0]),
        row("A y", "mm", f.a_mm[1], truth.a_mm[1], s.a_mm[1]),
        row("A z", "mm", f.a_mm[2], truth.a_mm[2], s.a_mm[2]),
        row("omega", "deg", f.omega_deg, truth.omega_deg, s.omega_deg),
    ]
}

fn format_table(rows: &[Row]) -> String {
    let mut t = format!(
        "  {:<8} {:>4} {:>11} {:>11} {:>9} {:>9}\n",
        "figure", "unit", "measured", "true", "error", "1 sigma"
    );
    for r in rows {
        let digits = if r.unit == "deg" { 3 } else { 1 };
        t.push_str(&format!(
            "  {:<8} {:>4} {:>11.d$} {:>11.d$} {:>+9.d$} {:>9.d$}\n",
            r.name,
            r.unit,
            r.measured,
            r.truth,
            r.measured - r.truth,
            r.sigma,
            d = digits
        ));
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;
    use bedscan_pipeline::measurement::BedFigures;

    #[test]
    fn table_shows_signed_errors() {
        let truth = BedFigures {
            length_mm: 2009.5,
            omega_deg: 1.0,
            ..Default::default()
        };
        let m = Measurement {
            figures: BedFigures {
                length_mm: 2007.0,
                omega_deg: 1.02,
                ..Default::default()
            },
            repark: false,
            sigma: BedFigures::default(),
            source: String::new(),
            quality: serde_json::Value::Null,
        };
        let t = format_table(&table_rows(&m, &truth));
        assert!(
            t.lines().nth(1).unwrap().contains("2007.0") && t.contains("-2.5"),
            "{t}"
        );
        assert!(t.lines().last().unwrap().contains("+0.020"), "{t}");
    }
}
