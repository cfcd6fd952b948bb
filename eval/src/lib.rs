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
use serde::{Deserialize, Serialize};
use serde_yaml_ng::Value;

pub mod bays;
pub mod calibration;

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

impl CalibrationSource {
    /// The source a user names: `pipeline` or `truth` (`bedscan evaluate --calibration`,
    /// Python's `bedscan.evaluate(calibration=...)`).
    pub fn parse(name: &str) -> Result<Self, EvalError> {
        match name {
            "pipeline" => Ok(CalibrationSource::Pipeline),
            "truth" => Ok(CalibrationSource::Truth),
            other => Err(setup(format!(
                "calibration {other:?}: use \"pipeline\" (a simulated calibration sweep through calibrate.yaml) or \"truth\" (the simulator's true transform)"
            ))),
        }
    }
}

/// What a user asks `evaluate` for, in the units the command line and Python take
/// (millimetres, percent, the calibration source by name); [`EvalOptions::from_request`]
/// checks it and converts it. Python passes it as JSON, hence `Deserialize`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalRequest {
    pub count: usize,
    pub seed: u64,
    pub trucks: Vec<String>,
    pub bias_mm: f64,
    pub sigma_mm: f64,
    pub dust_percent: f64,
    pub max_yaw_deg: f64,
    /// `pipeline` or `truth` ([`CalibrationSource::parse`]).
    pub calibration: String,
    /// The repository's `pipelines/` directory.
    pub pipelines: PathBuf,
    pub segmenters: Vec<String>,
    /// `--set` overrides of the truck pipelines.
    pub sets: Vec<String>,
    pub scene_sets: Vec<String>,
    pub plugin_sets: Vec<String>,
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
    /// Extra `--set` overrides for the truck pipelines.
    pub truck_sets: Vec<String>,
    /// Overrides of the simulated scenes (truck and calibration sweeps), `path.to.key=value`
    /// with a YAML value, after this run's own settings: e.g. `beam.footprint=spot` runs every
    /// sweep with the beam's footprint (docs/footprint.md).
    pub scene_sets: Vec<String>,
    /// The segmenters to compare on the same recordings: `builtin` (the truck pipeline's own
    /// `segment_bed`) or the name of a segmenter plugin, which replaces the `segment` stage
    /// (`segment.type=plugin`) and gets the same options. Empty: `builtin` only.
    pub segmenters: Vec<String>,
    /// Where plugins are looked up, in order (the CLI passes
    /// `bedscan_pipeline::plugin_host::search_dirs()`: BEDSCAN_PLUGIN_PATH, then the
    /// executable's directory).
    pub plugin_dirs: Vec<PathBuf>,
    /// Extra `--set` overrides for the plugin segmenters only (after the ones that swap the
    /// plugin in), e.g. `segment.isolation=in_process` where no plugin worker is registered.
    pub plugin_sets: Vec<String>,
}

impl EvalOptions {
    /// The options of a user's request: the calibration source parsed, millimetres and
    /// percent converted, trucks placed up to 0.5 m across and 1 m along, plugins looked up
    /// where the command looks ([`plugin_host::search_dirs`]).
    ///
    /// [`plugin_host::search_dirs`]: bedscan_pipeline::plugin_host::search_dirs
    pub fn from_request(r: EvalRequest) -> Result<Self, EvalError> {
        Ok(EvalOptions {
            count: r.count,
            seed: r.seed,
            trucks: r.trucks,
            bias_m: r.bias_mm / 1000.0,
            sigma_m: r.sigma_mm / 1000.0,
            dust_fraction: r.dust_percent / 100.0,
            max_yaw_deg: r.max_yaw_deg,
            max_offset_m: [0.5, 1.0],
            calibration: CalibrationSource::parse(&r.calibration)?,
            pipelines_dir: r.pipelines,
            truck_sets: r.sets,
            scene_sets: r.scene_sets,
            segmenters: r.segmenters,
            plugin_dirs: bedscan_pipeline::plugin_host::search_dirs(),
            plugin_sets: r.plugin_sets,
        })
    }
}

/// The name under which [`EvalOptions::segmenters`] means the pipeline's own segmenter.
pub const BUILTIN_SEGMENTER: &str = "builtin";

/// The `--set`s that make a truck pipeline use `segmenter`, with the plugin file it resolved
/// to. A plugin is looked up by the `plugin` stage's file-name convention in `dirs`; a plugin
/// that is not found is an error saying how to build it.
///
/// `NAME:SCRIPT` also gives the plugin its `script` option (the `python` plugin's file of the
/// segment function, e.g. `python:my_segmenter.py`), resolved against the working directory.
fn segmenter_sets(
    segmenter: &str,
    dirs: &[PathBuf],
) -> Result<(Vec<String>, Option<PathBuf>), EvalError> {
    if segmenter == BUILTIN_SEGMENTER {
        return Ok((vec![], None));
    }
    let (name, script) = match segmenter.split_once(':') {
        Some((name, script)) => {
            let file = std::fs::canonicalize(script).map_err(|e| {
                setup(format!(
                    "segmenter `{segmenter}`: script {script}: {e} (give NAME:SCRIPT with a path from the working directory)"
                ))
            })?;
            (name, Some(file))
        }
        None => (segmenter, None),
    };
    use bedscan_pipeline::plugin_host;
    // The error says how to build a plugin that ships with bedscan.
    let path = plugin_host::resolve_name(name, dirs)
        .map_err(|e| setup(format!("segmenter `{segmenter}`: {e}")))?;
    // Loading it here turns a stale or broken plugin into one clear error up front instead
    // of one failure per scene.
    plugin_host::load(&path).map_err(|e| setup(format!("segmenter `{segmenter}`: {e}")))?;
    let mut sets = vec![
        "segment.type=plugin".into(),
        format!("segment.path={}", path.display()),
    ];
    if let Some(script) = script {
        sets.push(format!("segment.script={}", script.display()));
    }
    Ok((sets, Some(path)))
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
    /// (measured - truth) / reported 1-sigma for the same figures (A: the RMS over its x, y
    /// and z), so their RMS over scenes says whether the sigma is honest.
    pub z: Option<[f64; 5]>,
    /// The calibration the scene used against its sweep's truth (pipeline calibration only).
    pub calibration: Option<calibration::CalibrationErrors>,
    /// Each wall's height against the truth: front, rear, left, right (when measured).
    pub walls: Option<[WallResult; 4]>,
}

/// The four walls, in truth.json's `wall_heights_mm` order, under the names `bed_corners`
/// reports them by (`quality.wall_heights`).
pub const WALLS: [&str; 4] = ["front wall", "rear wall", "left wall", "right wall"];

/// One wall's height: measured, true, the reported 1-sigma and the error in sigmas.
#[derive(Clone, Debug, Serialize)]
pub struct WallResult {
    pub measured_mm: f64,
    pub truth_mm: f64,
    pub sigma_mm: f64,
    /// measured - truth.
    pub error_mm: f64,
    /// error / sigma.
    pub z: f64,
}

/// One wall over the scenes.
#[derive(Clone, Debug, Serialize)]
pub struct WallSummary {
    pub wall: String,
    /// Largest |error| and the mean |error|, mm.
    pub worst_mm: f64,
    pub mean_mm: f64,
    /// Mean reported 1-sigma, mm.
    pub mean_sigma_mm: f64,
    /// RMS of error / sigma (about 1 when the sigma is honest).
    pub z_rms: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct Summary {
    pub scenes: usize,
    pub failed: usize,
    /// Worst and mean of `abs_errors` over the scenes that gave a result.
    pub worst: [f64; 5],
    pub mean: [f64; 5],
    /// RMS of `z` over the scenes that gave a result (about 1 when the sigma is honest).
    pub z_rms: [f64; 5],
    /// RMS over the scenes of the calibration's error / its reported sigma: rotation, origin.
    pub calibration_z_rms: Option<[f64; 2]>,
    /// Each wall's height errors (empty when no scene reported wall heights).
    pub walls: Vec<WallSummary>,
}

/// One segmenter's results on every scene.
#[derive(Clone, Debug, Serialize)]
pub struct SegmenterEvaluation {
    /// `builtin` or the plugin's name.
    pub segmenter: String,
    /// The plugin file used (plugins only).
    pub plugin_path: Option<PathBuf>,
    pub results: Vec<SceneResult>,
    pub summary: Summary,
}

#[derive(Clone, Debug, Serialize)]
pub struct Evaluation {
    pub calibration: CalibrationSource,
    pub bias_m: f64,
    pub sigma_m: f64,
    pub dust_fraction: f64,
    /// In the order of [`EvalOptions::segmenters`]; all ran on the same recordings and
    /// calibrations.
    pub segmenters: Vec<SegmenterEvaluation>,
}

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("{0}")]
    Setup(String),
}

pub(crate) fn setup(e: impl std::fmt::Display) -> EvalError {
    EvalError::Setup(e.to_string())
}

/// An error naming every file of `files` that is missing, where it was looked for (relative
/// paths from the working directory) and which option moves the search: started outside the
/// repository, every scene would otherwise fail alone.
pub(crate) fn require_files(
    files: &[PathBuf],
    option: &str,
    given: &Path,
) -> Result<(), EvalError> {
    let mut missing: Vec<String> = vec![];
    for f in files {
        let shown = f.display().to_string();
        if !f.is_file() && !missing.contains(&shown) {
            missing.push(shown);
        }
    }
    if missing.is_empty() {
        return Ok(());
    }
    let cwd = std::env::current_dir().map_or("?".into(), |d| d.display().to_string());
    Err(setup(format!(
        "{option} {}: not found: {} (relative to the working directory {cwd}); start bedscan in the repository's root or give {option} with the path of the repository's pipelines/ directory",
        given.display(),
        missing.join(", ")
    )))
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

/// The bundled bay scene with this run's sensor mode, range model and seed. The scene's own
/// scanner stays what it is where the run does not set it: its drift off the nominal scan
/// period (in either mode) and its range error slope (`--scene-set
/// range.bias_slope_m_per_deg=0` for a scanner without one).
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
    let period = calibration::period_in_mode(&scene, serde_yaml_ng::from_str(mode).map_err(setup)?);
    set(&mut v, &["sensor", "scan_period_us"], period.into());
    set(&mut v, &["range", "sigma_m"], o.sigma_m.into());
    set(&mut v, &["range", "bias_m"], o.bias_m.into());
    set(&mut v, &["range", "dust_fraction"], o.dust_fraction.into());
    for (path, value) in scene_overrides(&o.scene_sets)? {
        let keys: Vec<&str> = path.split('.').collect();
        set(&mut v, &keys, value);
    }
    Ok(v)
}

/// `--scene-set path.to.key=value` as (path, YAML value).
fn scene_overrides(sets: &[String]) -> Result<Vec<(String, Value)>, EvalError> {
    sets.iter()
        .map(|s| {
            let (path, value) = s
                .split_once('=')
                .filter(|(p, _)| !p.is_empty())
                .ok_or_else(|| {
                    setup(format!(
                        "--scene-set `{s}`: expected path.to.key=value, e.g. beam.footprint=spot"
                    ))
                })?;
            let value: Value = serde_yaml_ng::from_str(value)
                .map_err(|e| setup(format!("--scene-set `{s}`: the value is not YAML: {e}")))?;
            Ok((path.to_string(), value))
        })
        .collect()
}

/// Every scene override applied to `file`, parsed as a scene: a bad key or value is one
/// setup error naming the option, not a failure of every scene.
fn check_scene_sets(o: &EvalOptions, file: &str) -> Result<(), EvalError> {
    if o.scene_sets.is_empty() {
        return Ok(());
    }
    let v = bay_scene(&o.pipelines_dir, file, o, "25hz-0.25deg", 0)?;
    let text = serde_yaml_ng::to_string(&v).map_err(setup)?;
    Scene::from_yaml_str_named(&text, file)
        .map(|_| ())
        .map_err(|e| setup(format!("--scene-set {}: {e}", o.scene_sets.join(" "))))
}

fn simulate_to(v: &Value, dir: &Path) -> Result<bedscan_sim::truth::Truth, String> {
    let text = serde_yaml_ng::to_string(v).map_err(|e| e.to_string())?;
    let scene = Scene::from_yaml_str(&text).map_err(|e| e.to_string())?;
    let sim = bedscan_sim::simulate::simulate(&scene).map_err(|e| e.to_string())?;
    sim.write_dir(dir).map_err(|e| e.to_string())?;
    Ok(sim.truth)
}

pub(crate) fn encoder_sets(dir: &Path, truth: &bedscan_sim::truth::Truth) -> Vec<String> {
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

/// Where an evaluation keeps its recordings: `work`, or a new temporary directory (removed
/// when the returned guard drops; keep it alive for the evaluation).
pub fn work_dir(work: Option<PathBuf>) -> Result<(tempfile::TempDir, PathBuf), String> {
    let temp = tempfile::tempdir().map_err(|e| format!("cannot create a work directory: {e}"))?;
    let work = work.unwrap_or_else(|| temp.path().to_path_buf());
    Ok((temp, work))
}

/// Runs the evaluation: every scene is simulated (and calibrated) once, then measured by
/// each segmenter.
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
    let mut needed = vec![];
    for t in &o.trucks {
        needed.push(Path::new("scenes").join(scene_file(t)?));
        needed.push(PathBuf::from(truck_pipeline(t)));
    }
    if o.calibration == CalibrationSource::Pipeline {
        needed.push(PathBuf::from("scenes/bay-calibration.yaml"));
        needed.push(PathBuf::from("calibrate.yaml"));
    }
    let needed: Vec<PathBuf> = needed.iter().map(|f| o.pipelines_dir.join(f)).collect();
    require_files(&needed, "--pipelines", &o.pipelines_dir)?;
    check_scene_sets(o, scene_file(&o.trucks[0])?)?;
    if o.calibration == CalibrationSource::Pipeline && registry.get("calibrate_321").is_none() {
        return Err(setup(
            "the calibrate_321 stage is not built in: use --calibration truth",
        ));
    }
    let names: Vec<String> = if o.segmenters.is_empty() {
        vec![BUILTIN_SEGMENTER.into()]
    } else {
        o.segmenters.clone()
    };
    let mut segmenters = vec![];
    for name in &names {
        if names.iter().filter(|n| *n == name).count() > 1 {
            return Err(setup(format!("segmenter `{name}` is given twice")));
        }
        let (mut sets, plugin_path) = segmenter_sets(name, &o.plugin_dirs)?;
        if plugin_path.is_some() {
            sets.extend(o.plugin_sets.iter().cloned());
        }
        segmenters.push((name.clone(), sets, plugin_path, vec![]));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(o.seed);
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
        let failed = |truth: Option<Box<BedFigures>>, error: String| SceneResult {
            index,
            truck: truck.clone(),
            mode: mode.into(),
            yaw_deg,
            offset_m,
            truth: truth.map(|t| *t).unwrap_or_default(),
            measurement: None,
            error: Some(error),
            abs_errors: None,
            z: None,
            calibration: None,
            walls: None,
        };
        match prepare_scene(
            o, registry, work, index, &truck, mode, yaw_deg, offset_m, seed,
        ) {
            Ok(prepared) => {
                for (_, sets, _, results) in &mut segmenters {
                    let result = measure_scene(o, registry, &prepared, sets).map(|m| {
                        let abs_errors = Some(abs_errors(&m.figures, &prepared.bed));
                        let z = Some(z_scores(&m, &prepared.bed));
                        let walls = wall_results(&m, &prepared.wall_heights_mm);
                        SceneResult {
                            index,
                            truck: truck.clone(),
                            mode: mode.into(),
                            yaw_deg,
                            offset_m,
                            truth: prepared.bed.clone(),
                            measurement: Some(m),
                            error: None,
                            abs_errors,
                            z,
                            calibration: prepared.calibration.clone(),
                            walls,
                        }
                    });
                    results.push(result.unwrap_or_else(|(truth, error)| failed(truth, error)));
                }
            }
            Err((truth, error)) => {
                for (_, _, _, results) in &mut segmenters {
                    results.push(failed(truth.clone(), error.clone()));
                }
            }
        }
    }
    Ok(Evaluation {
        calibration: o.calibration,
        bias_m: o.bias_m,
        sigma_m: o.sigma_m,
        dust_fraction: o.dust_fraction,
        segmenters: segmenters
            .into_iter()
            .map(|(segmenter, _, plugin_path, results)| SegmenterEvaluation {
                segmenter,
                plugin_path,
                summary: summarise(&results),
                results,
            })
            .collect(),
    })
}

/// The largest value, 0 for none; NaN if any value is NaN. `f64::max` would drop a NaN (a
/// missing sigma or a failed figure) and let a worst case or an honesty check pass unseen.
pub(crate) fn worst_of(values: impl IntoIterator<Item = f64>) -> f64 {
    values.into_iter().fold(0.0, |worst, v| {
        if v.is_nan() || worst.is_nan() {
            f64::NAN
        } else {
            worst.max(v)
        }
    })
}

fn summarise(results: &[SceneResult]) -> Summary {
    let ok: Vec<[f64; 5]> = results.iter().filter_map(|r| r.abs_errors).collect();
    let worst = std::array::from_fn(|k| worst_of(ok.iter().map(|e| e[k])));
    let mean =
        std::array::from_fn(|k| ok.iter().map(|e| e[k]).sum::<f64>() / ok.len().max(1) as f64);
    let rms = |values: &[f64]| {
        (values.iter().map(|v| v * v).sum::<f64>() / values.len().max(1) as f64).sqrt()
    };
    let zs: Vec<[f64; 5]> = results.iter().filter_map(|r| r.z).collect();
    let z_rms = std::array::from_fn(|k| rms(&zs.iter().map(|z| z[k]).collect::<Vec<_>>()));
    let cals: Vec<&calibration::CalibrationErrors> = results
        .iter()
        .filter_map(|r| r.calibration.as_ref())
        .collect();
    let calibration_z_rms = (!cals.is_empty()).then(|| {
        [
            rms(&cals
                .iter()
                .map(|c| c.rotation_err_deg / c.rotation_sigma_deg)
                .collect::<Vec<_>>()),
            rms(&cals
                .iter()
                .map(|c| c.origin_err_mm / c.origin_sigma_mm)
                .collect::<Vec<_>>()),
        ]
    });
    let with_walls: Vec<&[WallResult; 4]> =
        results.iter().filter_map(|r| r.walls.as_ref()).collect();
    let walls = if with_walls.is_empty() {
        vec![]
    } else {
        let n = with_walls.len() as f64;
        WALLS
            .iter()
            .enumerate()
            .map(|(k, name)| WallSummary {
                wall: name.to_string(),
                worst_mm: worst_of(with_walls.iter().map(|w| w[k].error_mm.abs())),
                mean_mm: with_walls.iter().map(|w| w[k].error_mm.abs()).sum::<f64>() / n,
                mean_sigma_mm: with_walls.iter().map(|w| w[k].sigma_mm).sum::<f64>() / n,
                z_rms: rms(&with_walls.iter().map(|w| w[k].z).collect::<Vec<_>>()),
            })
            .collect()
    };
    Summary {
        scenes: results.len(),
        failed: results.len() - ok.len(),
        worst,
        mean,
        z_rms,
        calibration_z_rms,
        walls,
    }
}

/// Each wall's height from the measurement's `quality.wall_heights` against the truth
/// (`None` when the measurement does not report them).
fn wall_results(m: &Measurement, truth_mm: &[f64; 4]) -> Option<[WallResult; 4]> {
    let reported = m.quality.get("wall_heights")?;
    let walls: Vec<WallResult> = WALLS
        .iter()
        .zip(truth_mm)
        .map(|(name, &truth_mm)| {
            let w = reported.get(*name)?;
            let measured_mm = w.get("height_mm")?.as_f64()?;
            let sigma_mm = w.get("sigma_mm")?.as_f64()?;
            let error_mm = measured_mm - truth_mm;
            Some(WallResult {
                measured_mm,
                truth_mm,
                sigma_mm,
                error_mm,
                z: error_mm / sigma_mm,
            })
        })
        .collect::<Option<_>>()?;
    walls.try_into().ok()
}

/// (measured - truth) / 1-sigma: length, width, height, A (RMS over x, y, z), omega.
fn z_scores(m: &Measurement, bed: &BedFigures) -> [f64; 5] {
    let (f, s) = (&m.figures, &m.sigma);
    let z = |e: f64, sigma: f64| e / sigma;
    let a = ((0..3)
        .map(|k| z(f.a_mm[k] - bed.a_mm[k], s.a_mm[k]).powi(2))
        .sum::<f64>()
        / 3.0)
        .sqrt();
    [
        z(f.length_mm - bed.length_mm, s.length_mm),
        z(f.width_mm - bed.width_mm, s.width_mm),
        z(f.height_mm - bed.height_mm, s.height_mm),
        a,
        z(f.omega_deg - bed.omega_deg, s.omega_deg),
    ]
}

/// |measured - truth|: length, width, height (mm), |A - A_true| (mm), omega (deg).
fn abs_errors(f: &BedFigures, bed: &BedFigures) -> [f64; 5] {
    let a_err = ((f.a_mm[0] - bed.a_mm[0]).powi(2)
        + (f.a_mm[1] - bed.a_mm[1]).powi(2)
        + (f.a_mm[2] - bed.a_mm[2]).powi(2))
    .sqrt();
    [
        (f.length_mm - bed.length_mm).abs(),
        (f.width_mm - bed.width_mm).abs(),
        (f.height_mm - bed.height_mm).abs(),
        a_err,
        (f.omega_deg - bed.omega_deg).abs(),
    ]
}

type SceneFailure = (Option<Box<BedFigures>>, String);

/// A simulated truck sweep with its calibration, ready for any segmenter.
struct PreparedScene {
    truck: String,
    bed: BedFigures,
    /// True board heights: front, rear, left, right (mm).
    wall_heights_mm: [f64; 4],
    calibration: Option<calibration::CalibrationErrors>,
    /// The `--set`s pointing the truck pipeline at the recording and the calibration.
    sets: Vec<String>,
}

#[allow(clippy::too_many_arguments)]
fn prepare_scene(
    o: &EvalOptions,
    registry: &Registry,
    work: &Path,
    index: usize,
    truck: &str,
    mode: &str,
    yaw_deg: f64,
    offset_m: [f64; 2],
    seed: u64,
) -> Result<PreparedScene, SceneFailure> {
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
    // Straight is cab toward -y (heading -90); omega = heading + 90.
    truck_obj["heading_deg"] = (-90.0 + yaw_deg).into();
    for key in ["centre_m", "corner_a_m"] {
        if let Some(seq) = truck_obj[key].as_sequence_mut() {
            let x = seq[0].as_f64().unwrap_or(0.0) + offset_m[0];
            let y = seq[1].as_f64().unwrap_or(0.0) + offset_m[1];
            *seq = vec![x.into(), y.into()];
        }
    }
    let truth = simulate_to(&v, &truck_dir).map_err(|e| fail(None, "simulate truck", &e))?;
    let bed_truth = truth
        .bed
        .as_ref()
        .ok_or((None, "truth has no bed".to_string()))?;
    let (bed, wall_heights_mm) = (bed_truth.figures.clone(), bed_truth.wall_heights_mm);
    let with_bed = || Some(Box::new(bed.clone()));
    // The calibration of the same bay, same scanner and bias.
    let cal_file = dir.join("calibration.yaml");
    let calibration_errors = match o.calibration {
        CalibrationSource::Truth => {
            // The simulator's true frame and range model: what a perfect calibration finds.
            let mut cal =
                Calibration::from_world_from_rotation(from_rows(&truth.world_from_rotation));
            cal.range_offset_m = truth.sensor.range_bias_m;
            cal.range_offset_slope_m_per_deg = truth.sensor.range_bias_slope_m_per_deg;
            cal.save(&cal_file)
                .map_err(|e| fail(with_bed(), "calibration", &e))?;
            None
        }
        CalibrationSource::Pipeline => {
            let cv = bay_scene(
                &o.pipelines_dir,
                "bay-calibration.yaml",
                o,
                mode,
                seed ^ 0x5eed,
            )
            .map_err(|e| (with_bed(), e.to_string()))?;
            let ct = simulate_to(&cv, &cal_dir)
                .map_err(|e| fail(with_bed(), "simulate calibration", &e))?;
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
            .map_err(|e| fail(with_bed(), "calibration pipeline", &e))?;
            let cal = Calibration::load(&cal_file)
                .map_err(|e| fail(with_bed(), "calibration pipeline", &e))?;
            Some(calibration::compare(&cal, &ct))
        }
    };
    let mut sets = encoder_sets(&truck_dir, &truth);
    sets.push(format!(
        "capture={}",
        truck_dir.join("capture.cola").display()
    ));
    sets.push(format!("calibration={}", cal_file.display()));
    sets.extend(o.truck_sets.iter().cloned());
    Ok(PreparedScene {
        truck: truck.into(),
        bed,
        wall_heights_mm,
        calibration: calibration_errors,
        sets,
    })
}

/// Runs the scene's truck pipeline with one segmenter's `--set`s.
fn measure_scene(
    o: &EvalOptions,
    registry: &Registry,
    scene: &PreparedScene,
    segmenter_sets: &[String],
) -> Result<Measurement, SceneFailure> {
    let with_bed = || Some(Box::new(scene.bed.clone()));
    let mut sets = scene.sets.clone();
    sets.extend(segmenter_sets.iter().cloned());
    let run = bedscan_pipeline::run_file(
        &o.pipelines_dir.join(truck_pipeline(&scene.truck)),
        registry,
        &sets,
        None,
    )
    .map_err(|e| (with_bed(), format!("truck pipeline: {e}")))?;
    // The last stage that gives one (ground_check after bed_corners) has the final word.
    let m = run
        .records
        .iter()
        .rev()
        .find_map(|r| {
            run.outputs
                .get(&r.id)
                .and_then(|out| out.measurement.clone())
        })
        .ok_or((
            with_bed(),
            "the truck pipeline gave no measurement".to_string(),
        ))?;
    Ok((*m).clone())
}

/// The Table-3-like text table of each segmenter, then (with several) their summaries side
/// by side.
pub fn table(e: &Evaluation) -> String {
    let mut s = format!(
        "calibration: {:?}, range sigma {:.1} mm, bias {:.1} mm, dust {:.1}%\n",
        e.calibration,
        e.sigma_m * 1000.0,
        e.bias_m * 1000.0,
        e.dust_fraction * 100.0
    );
    for seg in &e.segmenters {
        s.push_str(&format!("\nsegmenter: {}", seg.segmenter));
        if let Some(path) = &seg.plugin_path {
            s.push_str(&format!(" ({})", path.display()));
        }
        s.push('\n');
        s.push_str(&segmenter_table(seg));
    }
    if e.segmenters.len() > 1 {
        s.push('\n');
        s.push_str(&comparison_table(e));
    }
    s
}

/// Worst and mean error per figure of every segmenter, and each one's ratio to the first.
pub fn comparison_table(e: &Evaluation) -> String {
    const FIGURES: [&str; 5] = ["length mm", "width mm", "height mm", "A mm", "omega deg"];
    let mut s = format!("{:<28}", "worst / mean error");
    for f in FIGURES {
        s.push_str(&format!(" | {f:>15}"));
    }
    s.push_str(" | failed\n");
    let Some(first) = e.segmenters.first() else {
        return s;
    };
    let row = |label: &str, worst: [f64; 5], mean: [f64; 5], tail: String, ratio: bool| {
        let mut line = format!("{label:<28}");
        for k in 0..5 {
            line.push_str(&if ratio {
                format!(" | {:>6.2}x {:>6.2}x", worst[k], mean[k])
            } else if k == 4 {
                format!(" | {:>7.3} {:>7.3}", worst[k], mean[k])
            } else {
                format!(" | {:>7.1} {:>7.1}", worst[k], mean[k])
            });
        }
        line.push_str(&format!(" | {tail}\n"));
        line
    };
    for seg in &e.segmenters {
        let m = &seg.summary;
        if m.failed == m.scenes {
            s.push_str(&format!(
                "{:<28} | no results ({} of {} failed)\n",
                seg.segmenter, m.failed, m.scenes
            ));
            continue;
        }
        s.push_str(&row(
            &seg.segmenter,
            m.worst,
            m.mean,
            format!("{} of {}", m.failed, m.scenes),
            false,
        ));
    }
    let base = &first.summary;
    for seg in &e.segmenters[1..] {
        let m = &seg.summary;
        if m.failed == m.scenes || base.failed == base.scenes {
            continue; // no ratio of or to nothing
        }
        let ratio = |a: [f64; 5], b: [f64; 5]| std::array::from_fn(|k| a[k] / b[k]);
        s.push_str(&row(
            &format!("{} / {}", seg.segmenter, first.segmenter),
            ratio(m.worst, base.worst),
            ratio(m.mean, base.mean),
            String::new(),
            true,
        ));
    }
    s
}

/// One segmenter's rows and its worst and mean errors.
fn segmenter_table(e: &SegmenterEvaluation) -> String {
    let mut s = String::new();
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
    if e.results.iter().any(|r| r.walls.is_some()) {
        s.push_str("  # wall height error mm (1-sigma mm): front, rear, left, right\n");
        for r in &e.results {
            if let Some(walls) = &r.walls {
                let cells: Vec<String> = walls
                    .iter()
                    .map(|w| format!("{:>+6.1} ({:>4.1})", w.error_mm, w.sigma_mm))
                    .collect();
                s.push_str(&format!(
                    "{:>3} {:<8} {:<12} | {}\n",
                    r.index,
                    r.truck,
                    r.mode,
                    cells.join("  ")
                ));
            }
        }
    }
    let sm = &e.summary;
    if sm.failed == sm.scenes {
        s.push_str(&format!(
            "no results: none of the {} scenes gave a measurement, so there is no worst or mean error\n",
            sm.scenes
        ));
        return s;
    }
    s.push_str(&format!(
        "worst error: length {:.1} mm, width {:.1} mm, height {:.1} mm, A {:.1} mm, omega {:.3} deg\n",
        sm.worst[0], sm.worst[1], sm.worst[2], sm.worst[3], sm.worst[4]
    ));
    s.push_str(&format!(
        "mean error:  length {:.1} mm, width {:.1} mm, height {:.1} mm, A {:.1} mm, omega {:.3} deg\n",
        sm.mean[0], sm.mean[1], sm.mean[2], sm.mean[3], sm.mean[4]
    ));
    s.push_str(&format!(
        "error / sigma RMS: length {:.2}, width {:.2}, height {:.2}, A {:.2}, omega {:.2}\n",
        sm.z_rms[0], sm.z_rms[1], sm.z_rms[2], sm.z_rms[3], sm.z_rms[4]
    ));
    if !sm.walls.is_empty() {
        s.push_str("wall height  worst / mean error mm, mean 1-sigma mm, error / sigma RMS:");
        for w in &sm.walls {
            s.push_str(&format!(
                " {} {:.1} / {:.1}, {:.1}, {:.2};",
                w.wall.trim_end_matches(" wall"),
                w.worst_mm,
                w.mean_mm,
                w.mean_sigma_mm,
                w.z_rms
            ));
        }
        s.pop();
        s.push('\n');
    }
    if let Some([rotation, origin]) = sm.calibration_z_rms {
        s.push_str(&format!(
            "calibration error / sigma RMS: rotation {rotation:.2}, origin {origin:.2}\n"
        ));
    }
    s.push_str(&format!("scenes: {}, failed: {}\n", sm.scenes, sm.failed));
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_segmenter_s_missing_script_is_named_before_the_plugin_is_looked_up() {
        let e = segmenter_sets("python:no/such/seg.py", &[])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("segmenter `python:no/such/seg.py`: script no/such/seg.py"),
            "{e}"
        );
        let e = segmenter_sets("python", &[]).unwrap_err().to_string();
        assert!(
            e.contains("--manifest-path plugins/python/Cargo.toml"),
            "{e}"
        );
    }

    #[test]
    fn a_calibration_source_is_parsed_by_name_and_a_wrong_one_lists_both() {
        assert_eq!(
            CalibrationSource::parse("pipeline").unwrap(),
            CalibrationSource::Pipeline
        );
        assert_eq!(
            CalibrationSource::parse("truth").unwrap(),
            CalibrationSource::Truth
        );
        let e = CalibrationSource::parse("Truth").unwrap_err().to_string();
        assert!(
            e.starts_with("calibration \"Truth\": use \"pipeline\" (")
                && e.contains("or \"truth\" ("),
            "{e}"
        );
    }

    #[test]
    fn a_request_in_user_units_becomes_options_in_metres() {
        // As Python sends it.
        let request = |calibration: &str| -> EvalRequest {
            serde_json::from_str(&format!(
                r#"{{"count": 3, "seed": 7, "trucks": ["heavy"], "bias_mm": 20.0, "sigma_mm": 12.0,
                "dust_percent": 1.0, "max_yaw_deg": 5.0, "calibration": "{calibration}",
                "pipelines": "pipelines", "segmenters": [], "sets": ["a=1"], "scene_sets": [],
                "plugin_sets": []}}"#
            ))
            .unwrap()
        };
        let o = EvalOptions::from_request(request("truth")).unwrap();
        assert_eq!(
            (o.count, o.seed, o.calibration),
            (3, 7, CalibrationSource::Truth)
        );
        assert_eq!((o.bias_m, o.sigma_m, o.dust_fraction), (0.02, 0.012, 0.01));
        assert_eq!(o.truck_sets, ["a=1"]);
        let e = EvalOptions::from_request(request("file"))
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("calibration \"file\": use"), "{e}");
    }

    fn options(pipelines_dir: PathBuf) -> EvalOptions {
        EvalOptions {
            count: 2,
            seed: 1,
            trucks: vec!["light".into()],
            bias_m: 0.0,
            sigma_m: 0.012,
            dust_fraction: 0.01,
            max_yaw_deg: 5.0,
            max_offset_m: [0.5, 1.0],
            calibration: CalibrationSource::Pipeline,
            pipelines_dir,
            truck_sets: vec![],
            scene_sets: vec![],
            segmenters: vec![],
            plugin_dirs: vec![],
            plugin_sets: vec![],
        }
    }

    #[test]
    fn a_wrong_pipelines_dir_says_where_it_looked() {
        let dir = tempfile::tempdir().unwrap();
        let nowhere = dir.path().join("nowhere");
        let registry = Registry::new();
        let e = evaluate(&options(nowhere.clone()), &registry, dir.path())
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with(&format!("--pipelines {}: not found: ", nowhere.display())),
            "{e}"
        );
        for file in [
            "scenes/bay-light-truck.yaml",
            "trucks/light.yaml",
            "calibrate.yaml",
        ] {
            assert!(
                e.contains(&nowhere.join(file).display().to_string()),
                "{file}: {e}"
            );
        }
        assert!(e.contains("give --pipelines"), "{e}");
    }

    #[test]
    fn a_bad_scene_override_is_one_error_naming_it() {
        let pipelines = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../pipelines");
        let dir = tempfile::tempdir().unwrap();
        // Checked before any stage is needed: an empty registry will do.
        for (set, says) in [
            ("beam.footprnt=spot", "footprnt"),
            ("beam.footprint=wide", "wide"),
            ("beam.rings=0", "beam.rings"),
            ("no-equals-sign", "path.to.key=value"),
        ] {
            let o = EvalOptions {
                scene_sets: vec![set.into()],
                ..options(pipelines.clone())
            };
            let e = evaluate(&o, &Registry::new(), dir.path())
                .unwrap_err()
                .to_string();
            assert!(e.contains("--scene-set") && e.contains(says), "{set}: {e}");
        }
    }

    #[test]
    fn wall_heights_are_compared_wall_by_wall() {
        let quality = serde_json::json!({"wall_heights": {
            "front wall": {"height_mm": 801.0, "sigma_mm": 0.5},
            "rear wall": {"height_mm": 798.0, "sigma_mm": 1.0},
            "left wall": {"height_mm": 800.0, "sigma_mm": 2.0},
            "right wall": {"height_mm": 803.0, "sigma_mm": 1.5},
        }});
        let m = Measurement {
            figures: BedFigures::default(),
            repark: false,
            sigma: BedFigures::default(),
            source: String::new(),
            quality,
        };
        let walls = wall_results(&m, &[800.0; 4]).unwrap();
        let z: Vec<f64> = walls.iter().map(|w| w.z).collect();
        assert_eq!(z, vec![2.0, -2.0, 0.0, 2.0]);
        let mut no_walls = m.clone();
        no_walls.quality = serde_json::json!({});
        assert!(wall_results(&no_walls, &[800.0; 4]).is_none());
    }

    #[test]
    fn a_summary_over_no_results_says_there_are_none() {
        let failed = SceneResult {
            index: 0,
            truck: "light".into(),
            mode: "25hz-0.25deg".into(),
            yaw_deg: 0.0,
            offset_m: [0.0; 2],
            truth: BedFigures::default(),
            measurement: None,
            error: Some("calibration pipeline: no plane".into()),
            abs_errors: None,
            z: None,
            calibration: None,
            walls: None,
        };
        let seg = |name: &str| SegmenterEvaluation {
            segmenter: name.into(),
            plugin_path: None,
            summary: summarise(std::slice::from_ref(&failed)),
            results: vec![failed.clone()],
        };
        let e = Evaluation {
            calibration: CalibrationSource::Pipeline,
            bias_m: 0.0,
            sigma_m: 0.012,
            dust_fraction: 0.01,
            segmenters: vec![seg("builtin"), seg("bands")],
        };
        let text = table(&e);
        assert!(!text.contains("worst error"), "{text}");
        assert!(
            text.contains("no results: none of the 1 scenes gave a measurement"),
            "{text}"
        );
        assert!(text.contains("no results (1 of 1 failed)"), "{text}");
        assert!(
            !text.contains("NaN") && !text.contains(" / builtin"),
            "{text}"
        );
    }

    #[test]
    fn a_nan_is_the_worst_case_not_dropped() {
        assert_eq!(worst_of([]), 0.0);
        assert_eq!(worst_of([0.5, 2.0, 1.0]), 2.0);
        assert!(worst_of([0.5, f64::NAN, 1.0]).is_nan());
        assert!(worst_of([f64::NAN, 3.0]).is_nan());
        assert_eq!(worst_of([f64::INFINITY, 1.0]), f64::INFINITY);
    }
}
