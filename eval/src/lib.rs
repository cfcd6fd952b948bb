//! `bedscan evaluate`: simulated scenes (random truck offsets and yaw, both scanner modes,
//! noise, dust, range bias) run through the real pipelines and engine (calibration, then the
//! truck type's measurement pipeline), compared with the simulator's exact truth. The table
//! follows the paper's Table 3: measured, truth and error per figure, with worst and mean.

use std::path::{Path, PathBuf};

use bedscan_pipeline::calibration::{from_rows, Calibration};
use bedscan_pipeline::measurement::{BedFigures, Measurement};
use bedscan_pipeline::Registry;
use bedscan_sim::scene::Scene;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use serde_yaml_ng::Value;

/// Where the calibration each truck sweep uses comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CalibrationSource {
    /// A simulated calibration sweep of the same bay through `pipelines/calibrate.yaml`
    /// (transform and range offset estimated).
    Pipeline,
    /// The simulator's true world_from_rotation, no range offset (isolates the measurement).
    Truth,
}

/// What to evaluate.
#[derive(Clone, Debug)]
pub struct EvalOptions {
    /// Number of truck scenes.
    pub count: usize,
    pub seed: u64,
    /// Truck types, cycled: `light`, `heavy`, `foam_bed`.
    pub trucks: Vec<String>,
    /// Systematic range bias of the scanner (metres), in calibration and truck sweeps alike.
    pub bias_m: f64,
    pub sigma_m: f64,
    pub dust_fraction: f64,
    /// Largest |yaw| of a truck off straight (degrees).
    pub max_yaw_deg: f64,
    /// Largest offset of a truck from the bay's default spot, across and along (metres).
    pub max_offset_m: [f64; 2],
    pub calibration: CalibrationSource,
    /// The repository's `pipelines/` directory (scenes, calibrate.yaml, trucks/).
    pub pipelines_dir: PathBuf,
    /// Extra `--set` overrides for the truck pipelines (e.g. another segmenter).
    pub truck_sets: Vec<String>,
}

/// One scene's outcome.
#[derive(Clone, Debug, Serialize)]
pub struct SceneResult {
    pub index: usize,
    pub truck: String,
    pub mode: String,
    pub yaw_deg: f64,
    pub offset_m: [f64; 2],
    pub truth: BedFigures,
    /// `None` when the pipeline failed (`error` says why).
    pub measurement: Option<Measurement>,
    pub error: Option<String>,
    /// |measured - truth|: length, width, height (mm), |A - A_true| (mm), omega (deg).
    pub abs_errors: Option<[f64; 5]>,
}

#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    pub scenes: usize,
    pub failed: usize,
    /// Worst and mean of `abs_errors` over the scenes that gave a result.
    pub worst: [f64; 5],
    pub mean: [f64; 5],
}

#[derive(Clone, Debug, Serialize)]
pub struct Evaluation {
    pub calibration: CalibrationSource,
    pub bias_m: f64,
    pub sigma_m: f64,
    pub dust_fraction: f64,
    pub results: Vec<SceneResult>,
    pub summary: Summary,
}

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("{0}")]
    Setup(String),
}

fn setup(e: impl std::fmt::Display) -> EvalError {
    EvalError::Setup(e.to_string())
}

fn scene_file(kind: &str) -> Result<&'static str, EvalError> {
    Ok(match kind {
        "light" => "bay-light-truck.yaml",
        "heavy" => "bay-heavy-truck.yaml",
        "foam_bed" => "bay-foam-bed.yaml",
        other => {
            return Err(setup(format!(
                "unknown truck type `{other}` (light, heavy, foam_bed)"
            )))
        }
    })
}

fn truck_pipeline(kind: &str) -> &'static str {
    match kind {
        "light" => "trucks/light.yaml",
        "heavy" => "trucks/heavy.yaml",
        _ => "trucks/paper-foam-model.yaml",
    }
}

fn set(v: &mut Value, path: &[&str], value: Value) {
    let mut cur = v;
    for key in &path[..path.len() - 1] {
        cur = &mut cur[*key];
    }
    cur[path[path.len() - 1]] = value;
}

/// The bundled bay scene with this run's sensor mode, range model and seed.
fn bay_scene(
    dir: &Path,
    file: &str,
    o: &EvalOptions,
    mode: &str,
    seed: u64,
) -> Result<Value, EvalError> {
    let path = dir.join("scenes").join(file);
    let scene = Scene::load(&path).map_err(setup)?;
    let mut v: Value = serde_yaml_ng::from_str(&scene.to_yaml_string()).map_err(setup)?;
    set(&mut v, &["seed"], seed.into());
    set(&mut v, &["sensor", "mode"], mode.into());
    // The bay scenes run a slightly slow 25 Hz unit; keep that 0.05% drift in either mode.
    let period: u32 = if mode.starts_with("50hz") {
        20010
    } else {
        40020
    };
    set(&mut v, &["sensor", "scan_period_us"], period.into());
    set(&mut v, &["range", "sigma_m"], o.sigma_m.into());
    set(&mut v, &["range", "bias_m"], o.bias_m.into());
    set(&mut v, &["range", "bias_slope_m_per_deg"], 0.0.into());
    set(&mut v, &["range", "dust_fraction"], o.dust_fraction.into());
    Ok(v)
}

fn simulate_to(v: &Value, dir: &Path) -> Result<bedscan_sim::truth::Truth, String> {
    let text = serde_yaml_ng::to_string(v).map_err(|e| e.to_string())?;
    let scene = Scene::from_yaml_str(&text).map_err(|e| e.to_string())?;
    let sim = bedscan_sim::simulate::simulate(&scene).map_err(|e| e.to_string())?;
    sim.write_dir(dir).map_err(|e| e.to_string())?;
    Ok(sim.truth)
}

fn encoder_sets(dir: &Path, truth: &bedscan_sim::truth::Truth) -> Vec<String> {
    let e = &truth.encoder;
    let mut sets = vec![];
    if let Some(file) = &e.file {
        sets.push(format!("encoder={}", dir.join(file).display()));
    }
    if let Some(t) = e.ticks_per_rev {
        sets.push(format!("ticks_per_rev={t}"));
    }
    if let Some(z) = e.zero_ticks {
        sets.push(format!("zero_ticks={z}"));
    }
    sets.push(format!("r_m={}", truth.sensor.r_m));
    sets
}

/// Runs the evaluation.
pub fn evaluate(
    o: &EvalOptions,
    registry: &Registry,
    work: &Path,
) -> Result<Evaluation, EvalError> {
    if o.trucks.is_empty() || o.count == 0 {
        return Err(setup(
            "nothing to evaluate: give at least one truck type and a count > 0",
        ));
    }
    for t in &o.trucks {
        scene_file(t)?;
    }
    if o.calibration == CalibrationSource::Pipeline && registry.get("calibrate_321").is_none() {
        return Err(setup(
            "the calibrate_321 stage is not built in: use --calibration truth",
        ));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(o.seed);
    let mut results = vec![];
    for index in 0..o.count {
        let truck = o.trucks[index % o.trucks.len()].clone();
        let mode = if index % 2 == 0 {
            "25hz-0.25deg"
        } else {
            "50hz-0.5deg"
        };
        let yaw_deg = rng.random_range(-o.max_yaw_deg..=o.max_yaw_deg);
        let offset_m = [
            rng.random_range(-o.max_offset_m[0]..=o.max_offset_m[0]),
            rng.random_range(-o.max_offset_m[1]..=o.max_offset_m[1]),
        ];
        let seed = rng.random::<u64>() >> 1;
        let result = run_scene(
            o, registry, work, index, &truck, mode, yaw_deg, offset_m, seed,
        );
        results.push(match result {
            Ok(r) => r,
            Err((truth, error)) => SceneResult {
                index,
                truck,
                mode: mode.into(),
                yaw_deg,
                offset_m,
                truth: truth.map(|t| *t).unwrap_or_default(),
                measurement: None,
                error: Some(error),
                abs_errors: None,
            },
        });
    }
    let ok: Vec<[f64; 5]> = results.iter().filter_map(|r| r.abs_errors).collect();
    let worst = std::array::from_fn(|k| ok.iter().map(|e| e[k]).fold(0.0, f64::max));
    let mean =
        std::array::from_fn(|k| ok.iter().map(|e| e[k]).sum::<f64>() / ok.len().max(1) as f64);
    Ok(Evaluation {
        calibration: o.calibration,
        bias_m: o.bias_m,
        sigma_m: o.sigma_m,
        dust_fraction: o.dust_fraction,
        summary: Summary {
            scenes: results.len(),
            failed: results.len() - ok.len(),
            worst,
            mean,
        },
        results,
    })
}

type SceneFailure = (Option<Box<BedFigures>>, String);

#[allow(clippy::too_many_arguments)]
fn run_scene(
    o: &EvalOptions,
    registry: &Registry,
    work: &Path,
    index: usize,
    truck: &str,
    mode: &str,
    yaw_deg: f64,
    offset_m: [f64; 2],
    seed: u64,
) -> Result<SceneResult, SceneFailure> {
    let fail = |truth: Option<Box<BedFigures>>, stage: &str, e: &dyn std::fmt::Display| {
        (truth, format!("{stage}: {e}"))
    };
    let dir = work.join(format!("scene-{index:03}"));
    let (cal_dir, truck_dir) = (dir.join("calibration"), dir.join("truck"));
    // The truck sweep: the bay's scene with the truck moved and turned.
    let mut v = bay_scene(
        &o.pipelines_dir,
        scene_file(truck).map_err(|e| (None, e.to_string()))?,
        o,
        mode,
        seed,
    )
    .map_err(|e| (None, e.to_string()))?;
    let objects = v["objects"]
        .as_sequence_mut()
        .ok_or((None, "scene has no objects".to_string()))?;
    let truck_obj = objects
        .iter_mut()
        .find(|ob| ob["type"].as_str() == Some("truck"))
        .ok_or((None, "scene has no truck".to_string()))?;
    let heading = truck_obj["heading_deg"].as_f64().unwrap_or(-90.0);
    // Straight is cab toward -y (heading -90); omega = heading + 90.
    truck_obj["heading_deg"] = (-90.0 + yaw_deg).into();
    let _ = heading;
    for key in ["centre_m", "corner_a_m"] {
        if let Some(seq) = truck_obj[key].as_sequence_mut() {
            let x = seq[0].as_f64().unwrap_or(0.0) + offset_m[0];
            let y = seq[1].as_f64().unwrap_or(0.0) + offset_m[1];
            *seq = vec![x.into(), y.into()];
        }
    }
    let truth = simulate_to(&v, &truck_dir).map_err(|e| fail(None, "simulate truck", &e))?;
    let bed = truth
        .bed
        .as_ref()
        .ok_or((None, "truth has no bed".to_string()))?
        .figures
        .clone();
    // The calibration of the same bay, same scanner and bias.
    let cal_file = dir.join("calibration.yaml");
    match o.calibration {
        CalibrationSource::Truth => {
            let cal = Calibration::from_world_from_rotation(from_rows(&truth.world_from_rotation));
            cal.save(&cal_file)
                .map_err(|e| fail(Some(Box::new(bed.clone())), "calibration", &e))?;
        }
        CalibrationSource::Pipeline => {
            let cv = bay_scene(
                &o.pipelines_dir,
                "bay-calibration.yaml",
                o,
                mode,
                seed ^ 0x5eed,
            )
            .map_err(|e| (Some(Box::new(bed.clone())), e.to_string()))?;
            let ct = simulate_to(&cv, &cal_dir)
                .map_err(|e| fail(Some(Box::new(bed.clone())), "simulate calibration", &e))?;
            let mut sets = encoder_sets(&cal_dir, &ct);
            sets.push(format!(
                "capture={}",
                cal_dir.join("capture.cola").display()
            ));
            sets.push(format!("calibration={}", cal_file.display()));
            bedscan_pipeline::run_file(
                &o.pipelines_dir.join("calibrate.yaml"),
                registry,
                &sets,
                None,
            )
            .map_err(|e| fail(Some(Box::new(bed.clone())), "calibration pipeline", &e))?;
        }
    }
    let mut sets = encoder_sets(&truck_dir, &truth);
    sets.push(format!(
        "capture={}",
        truck_dir.join("capture.cola").display()
    ));
    sets.push(format!("calibration={}", cal_file.display()));
    sets.extend(o.truck_sets.iter().cloned());
    let run = bedscan_pipeline::run_file(
        &o.pipelines_dir.join(truck_pipeline(truck)),
        registry,
        &sets,
        None,
    )
    .map_err(|e| fail(Some(Box::new(bed.clone())), "truck pipeline", &e))?;
    let m = run
        .outputs
        .values()
        .find_map(|out| out.measurement.clone())
        .ok_or((
            Some(Box::new(bed.clone())),
            "the truck pipeline gave no measurement".to_string(),
        ))?;
    let f = &m.figures;
    let a_err = ((f.a_mm[0] - bed.a_mm[0]).powi(2)
        + (f.a_mm[1] - bed.a_mm[1]).powi(2)
        + (f.a_mm[2] - bed.a_mm[2]).powi(2))
    .sqrt();
    let abs_errors = [
        (f.length_mm - bed.length_mm).abs(),
        (f.width_mm - bed.width_mm).abs(),
        (f.height_mm - bed.height_mm).abs(),
        a_err,
        (f.omega_deg - bed.omega_deg).abs(),
    ];
    Ok(SceneResult {
        index,
        truck: truck.into(),
        mode: mode.into(),
        yaw_deg,
        offset_m,
        truth: bed,
        measurement: Some((*m).clone()),
        error: None,
        abs_errors: Some(abs_errors),
    })
}

/// The Table-3-like text table.
pub fn table(e: &Evaluation) -> String {
    let mut s = String::new();
    s.push_str(&format!(
        "calibration: {:?}, range sigma {:.1} mm, bias {:.1} mm, dust {:.1}%\n",
        e.calibration,
        e.sigma_m * 1000.0,
        e.bias_m * 1000.0,
        e.dust_fraction * 100.0
    ));
    s.push_str(&format!(
        "{:>3} {:<8} {:<12} {:>6} | {:>18} {:>18} {:>16} | {:>26} | {:>15}\n",
        "#",
        "truck",
        "mode",
        "yaw",
        "length mm m/t/err",
        "width mm m/t/err",
        "height m/t/err",
        "A (x, y, z) mm / err",
        "omega m/t/err"
    ));
    for r in &e.results {
        match (&r.measurement, r.abs_errors) {
            (Some(m), Some(err)) => {
                let f = &m.figures;
                let t = &r.truth;
                s.push_str(&format!(
                    "{:>3} {:<8} {:<12} {:>6.2} | {:>7.1} {:>7.1} {:>4.1} {:>7.1} {:>7.1} {:>4.1} {:>6.1} {:>5.1} {:>4.1} | ({:>6.1}, {:>6.1}, {:>5.1}) {:>5.1} | {:>5.2} {:>5.2} {:>4.2}\n",
                    r.index, r.truck, r.mode, r.yaw_deg,
                    f.length_mm, t.length_mm, err[0], f.width_mm, t.width_mm, err[1], f.height_mm, t.height_mm, err[2],
                    f.a_mm[0], f.a_mm[1], f.a_mm[2], err[3], f.omega_deg, t.omega_deg, err[4]
                ));
            }
            _ => s.push_str(&format!(
                "{:>3} {:<8} {:<12} {:>6.2} | FAILED: {}\n",
                r.index,
                r.truck,
                r.mode,
                r.yaw_deg,
                r.error.as_deref().unwrap_or("?")
            )),
        }
    }
    let sm = &e.summary;
    s.push_str(&format!(
        "worst error: length {:.1} mm, width {:.1} mm, height {:.1} mm, A {:.1} mm, omega {:.3} deg\n",
        sm.worst[0], sm.worst[1], sm.worst[2], sm.worst[3], sm.worst[4]
    ));
    s.push_str(&format!(
        "mean error:  length {:.1} mm, width {:.1} mm, height {:.1} mm, A {:.1} mm, omega {:.3} deg\n",
        sm.mean[0], sm.mean[1], sm.mean[2], sm.mean[3], sm.mean[4]
    ));
    s.push_str(&format!("scenes: {}, failed: {}\n", sm.scenes, sm.failed));
    s
}
