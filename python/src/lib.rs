//! `bedscan._native`: the Rust half of the `bedscan` Python package.
//!
//! Each function calls the same library code as the `bedscan` command (pipeline, sim and
//! eval crates), with the GIL released while it works, and hands back plain values: JSON
//! text for reports, raw column bytes for clouds. `bedscan/__init__.py` turns those into
//! dicts and numpy arrays and checks what the user passes in, so this module needs no numpy
//! headers and stays a thin adapter.
//!
//! Without the `python` feature (maturin turns it on) the crate is empty, so that
//! `cargo test --workspace` builds it without Python.
#![cfg(feature = "python")]

use std::ffi::OsString;
use std::path::PathBuf;

use bedscan_eval::calibration::{evaluate_calibration, CalibrationOptions};
use bedscan_eval::{evaluate as evaluate_trucks, EvalOptions, EvalRequest};
use bedscan_pipeline::config::Pipeline;
use bedscan_pipeline::exec::RunOptions;
use bedscan_pipeline::{las, plugin_host, Frame, PointCloud};
use bedscan_sim::{simulate as simulate_scene, Mode, Scene};
use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use pyo3::types::{PyByteArray, PyBytes, PyDict};

create_exception!(
    bedscan,
    BedscanError,
    PyException,
    "Any error of bedscan; its message is the one the `bedscan` command prints."
);
create_exception!(
    bedscan,
    PipelineError,
    BedscanError,
    "The pipeline file or a param is invalid (file:line:column, stage and option named): \
     what `bedscan validate` reports, and `bedscan run` exits 2 for."
);
create_exception!(
    bedscan,
    RunError,
    BedscanError,
    "A run failed: a stage returned an error (the stage, its type and where it is defined \
     are named) or an output could not be written; nothing was written."
);
create_exception!(
    bedscan,
    SceneError,
    BedscanError,
    "A simulator scene is invalid, or its recording could not be written."
);
create_exception!(
    bedscan,
    LasError,
    BedscanError,
    "A LAS/LAZ file cannot be read or written (the file is named)."
);
create_exception!(
    bedscan,
    EvaluateError,
    BedscanError,
    "An evaluation cannot be set up (unknown truck type, plugin not built, bad option)."
);

/// Runs a pipeline file, like `bedscan run PIPELINE --set ... [--out DIR]`, and returns
/// report.json's content as JSON text (written to `out/report.json` when `out` is given).
#[pyfunction]
#[pyo3(signature = (pipeline, sets, out=None, threads=None))]
fn run(
    py: Python<'_>,
    pipeline: PathBuf,
    sets: Vec<String>,
    out: Option<PathBuf>,
    threads: Option<usize>,
) -> PyResult<String> {
    py.detach(|| {
        let registry = bedscan_stages::builtin_registry();
        let plan = Pipeline::load(&pipeline, &sets)
            .and_then(|p| p.plan(&registry))
            .map_err(|e| PipelineError::new_err(e.to_string()))?;
        let options = RunOptions {
            out_dir: out,
            progress: false,
            threads,
        };
        let result = plan
            .run(&options)
            .map_err(|e| RunError::new_err(e.to_string()))?;
        Ok(result.report.to_string())
    })
}

/// Checks a pipeline file like `bedscan validate`; returns the plan's warnings.
#[pyfunction]
#[pyo3(signature = (pipeline, sets))]
fn validate(py: Python<'_>, pipeline: PathBuf, sets: Vec<String>) -> PyResult<Vec<String>> {
    py.detach(|| {
        let registry = bedscan_stages::builtin_registry();
        let plan = Pipeline::load(&pipeline, &sets)
            .and_then(|p| p.validate(&registry))
            .map_err(|e| PipelineError::new_err(e.to_string()))?;
        Ok(plan.warnings.iter().map(|w| w.to_string()).collect())
    })
}

/// One column of a cloud: its name, numpy dtype name and values (native byte order).
type RawColumn<'py> = (&'static str, &'static str, Bound<'py, PyByteArray>);

/// A bytearray holding `values` (native byte order), filled in place: one copy.
fn column_bytes<'py, T: Copy, const N: usize>(
    py: Python<'py>,
    values: &[T],
    to_bytes: fn(T) -> [u8; N],
) -> PyResult<Bound<'py, PyByteArray>> {
    PyByteArray::new_with(py, values.len() * N, |buf| {
        for (dst, &v) in buf.chunks_exact_mut(N).zip(values) {
            dst.copy_from_slice(&to_bytes(v));
        }
        Ok(())
    })
}

/// Reads a LAS/LAZ file: (frame letter, columns).
#[pyfunction]
fn read_las<'py>(py: Python<'py>, path: PathBuf) -> PyResult<(String, Vec<RawColumn<'py>>)> {
    let cloud = py
        .detach(|| las::read_las(&path))
        .map_err(|e| LasError::new_err(e.to_string()))?;
    let mut columns = vec![
        (
            "x",
            "float32",
            column_bytes(py, &cloud.x, f32::to_ne_bytes)?,
        ),
        (
            "y",
            "float32",
            column_bytes(py, &cloud.y, f32::to_ne_bytes)?,
        ),
        (
            "z",
            "float32",
            column_bytes(py, &cloud.z, f32::to_ne_bytes)?,
        ),
    ];
    macro_rules! optional {
        ($($field:ident: $ty:ident as $dtype:literal),* $(,)?) => {$(
            if let Some(c) = &cloud.$field {
                columns.push((stringify!($field), $dtype, column_bytes(py, c, $ty::to_ne_bytes)?));
            }
        )*};
    }
    optional!(
        intensity: u16 as "uint16",
        time_s: f64 as "float64",
        alpha_deg: f32 as "float32",
        beam_angle_deg: f32 as "float32",
        range_m: f32 as "float32",
        scan_index: u32 as "uint32",
        beam_index: u16 as "uint16",
        label: u8 as "uint8",
        plane_id: u16 as "uint16",
    );
    Ok((cloud.frame.letter().to_string(), columns))
}

/// `bytes` (native byte order, as numpy's `tobytes()`) as `n` values.
fn from_bytes<T, const N: usize>(
    name: &str,
    bytes: &[u8],
    n: usize,
    from: fn([u8; N]) -> T,
) -> PyResult<Vec<T>> {
    if bytes.len() != n * N {
        return Err(LasError::new_err(format!(
            "column `{name}`: {} bytes for {n} points of {N} bytes each",
            bytes.len()
        )));
    }
    Ok(bytes
        .chunks_exact(N)
        .map(|c| from(c.try_into().expect("chunks of N bytes")))
        .collect())
}

/// Writes a cloud to a LAS/LAZ file (atomically). `columns` maps the column names of
/// [`read_las`] to their bytes, already of the right dtype and `n` points long.
#[pyfunction]
fn write_las(
    py: Python<'_>,
    path: PathBuf,
    frame: &str,
    n: usize,
    columns: &Bound<'_, PyDict>,
) -> PyResult<()> {
    let frame = match frame {
        "L" => Frame::Lidar,
        "R" => Frame::Rotation,
        "W" => Frame::World,
        "?" => Frame::Unknown,
        other => {
            return Err(LasError::new_err(format!(
            "frame {other:?}: use \"L\" (LiDAR), \"R\" (rotation centre), \"W\" (world) or \"?\""
        )))
        }
    };
    let bytes = |name: &str| -> PyResult<Option<Vec<u8>>> {
        match columns.get_item(name)? {
            Some(v) => Ok(Some(v.cast::<PyBytes>()?.as_bytes().to_vec())),
            None => Ok(None),
        }
    };
    let required = |name: &str| -> PyResult<Vec<f32>> {
        let b = bytes(name)?
            .ok_or_else(|| LasError::new_err(format!("the cloud has no `{name}` column")))?;
        from_bytes(name, &b, n, f32::from_ne_bytes)
    };
    let mut cloud = PointCloud::from_xyz(frame, required("x")?, required("y")?, required("z")?);
    macro_rules! optional {
        ($($field:ident: $ty:ident),* $(,)?) => {$(
            if let Some(b) = bytes(stringify!($field))? {
                cloud.$field = Some(from_bytes(stringify!($field), &b, n, $ty::from_ne_bytes)?.into());
            }
        )*};
    }
    optional!(
        intensity: u16,
        time_s: f64,
        alpha_deg: f32,
        beam_angle_deg: f32,
        range_m: f32,
        scan_index: u32,
        beam_index: u16,
        label: u8,
        plane_id: u16,
    );
    py.detach(|| las::write_las(&path, &cloud))
        .map_err(|e| LasError::new_err(e.to_string()))
}

/// Simulates one sweep of a scene file into `out` (capture.cola, encoder.csv when the angle
/// is not in the telegrams, truth.json, beam_labels.u8, scene.yaml), like `bedscan simulate`;
/// returns truth.json's content as JSON text.
#[pyfunction]
#[pyo3(signature = (scene, out, seed=None))]
fn simulate(py: Python<'_>, scene: PathBuf, out: PathBuf, seed: Option<u64>) -> PyResult<String> {
    py.detach(|| {
        let mut scene = Scene::load(&scene).map_err(|e| SceneError::new_err(e.to_string()))?;
        if let Some(seed) = seed {
            scene.seed = seed;
        }
        let sim = simulate_scene(&scene).map_err(|e| SceneError::new_err(e.to_string()))?;
        sim.write_dir(&out)
            .map_err(|e| SceneError::new_err(e.to_string()))?;
        serde_json::to_string(&sim.truth).map_err(|e| SceneError::new_err(e.to_string()))
    })
}

/// Simulates truck scenes, calibrates and measures each, and compares with the truth, like
/// `bedscan evaluate --json`; returns that JSON text. `request` is [`EvalRequest`] as JSON
/// (the options of `bedscan evaluate`, in its units), `work` keeps the recordings.
#[pyfunction]
#[pyo3(signature = (request, work=None))]
fn evaluate(py: Python<'_>, request: &str, work: Option<PathBuf>) -> PyResult<String> {
    let request: EvalRequest = serde_json::from_str(request)
        .map_err(|e| EvaluateError::new_err(format!("evaluate's options: {e}")))?;
    let options =
        EvalOptions::from_request(request).map_err(|e| EvaluateError::new_err(e.to_string()))?;
    py.detach(|| {
        let (_temp, work) = work_dir(work)?;
        let registry = bedscan_stages::builtin_registry();
        let evaluation = evaluate_trucks(&options, &registry, &work)
            .map_err(|e| EvaluateError::new_err(e.to_string()))?;
        serde_json::to_string(&evaluation).map_err(|e| EvaluateError::new_err(e.to_string()))
    })
}

/// The options of `bedscan evaluate --calibration-accuracy`.
#[derive(FromPyObject)]
#[pyo3(from_item_all)]
struct CalibrationArgs {
    scene: PathBuf,
    pipeline: PathBuf,
    seeds: u64,
    bias_mm: f64,
    bias_slope_mm_per_deg: f64,
    sigma_mm: f64,
    dust_percent: f64,
    sets: Vec<String>,
    random_bays: bool,
    work: Option<PathBuf>,
}

/// The calibration pipeline alone over seeds x both scanner modes x range bias 0 and
/// `bias_mm`, like `bedscan evaluate --calibration-accuracy --json`; returns that JSON text.
#[pyfunction]
fn evaluate_calibration_accuracy(py: Python<'_>, args: CalibrationArgs) -> PyResult<String> {
    let options = CalibrationOptions {
        scene: args.scene,
        pipeline: args.pipeline,
        modes: vec![Mode::Hz25Step025, Mode::Hz50Step05],
        seeds: (1..=args.seeds).collect(),
        biases_m: vec![0.0, args.bias_mm / 1000.0],
        bias_slope_m_per_deg: args.bias_slope_mm_per_deg / 1000.0,
        sigma_m: args.sigma_mm / 1000.0,
        dust_fraction: args.dust_percent / 100.0,
        sets: args.sets,
        random_bays: args.random_bays,
    };
    py.detach(|| {
        let (_temp, work) = work_dir(args.work)?;
        let registry = bedscan_stages::builtin_registry();
        let evaluation = evaluate_calibration(&options, &registry, &work)
            .map_err(|e| EvaluateError::new_err(e.to_string()))?;
        serde_json::to_string(&evaluation).map_err(|e| EvaluateError::new_err(e.to_string()))
    })
}

/// `work`, or a temporary directory (kept alive by the returned guard).
fn work_dir(work: Option<PathBuf>) -> PyResult<(tempfile::TempDir, PathBuf)> {
    bedscan_eval::work_dir(work).map_err(EvaluateError::new_err)
}

/// The worker process of `isolation: process` plugins: the module registers
/// `python -c "import bedscan._native as n; n._plugin_worker()"` as the worker command.
/// Serves the host on stdin until it closes, then ends the process.
#[pyfunction]
fn _plugin_worker(py: Python<'_>) -> PyResult<()> {
    let code = py.detach(plugin_host::worker::serve);
    std::process::exit(i32::from(code))
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    // Relative BEDSCAN_PLUGIN_PATH entries are from the directory of the import, whatever
    // os.chdir does later (docs/python.md).
    let _ = plugin_host::start_dir();
    let executable: PathBuf = py.import("sys")?.getattr("executable")?.extract()?;
    if !executable.as_os_str().is_empty() {
        plugin_host::isolated::set_worker_command(plugin_host::isolated::WorkerCommand {
            program: executable,
            args: vec![
                OsString::from("-c"),
                OsString::from("import bedscan._native as n; n._plugin_worker()"),
            ],
        });
    }
    for (name, ty) in [
        ("BedscanError", py.get_type::<BedscanError>()),
        ("PipelineError", py.get_type::<PipelineError>()),
        ("RunError", py.get_type::<RunError>()),
        ("SceneError", py.get_type::<SceneError>()),
        ("LasError", py.get_type::<LasError>()),
        ("EvaluateError", py.get_type::<EvaluateError>()),
    ] {
        m.add(name, ty)?;
    }
    m.add_function(wrap_pyfunction!(run, m)?)?;
    m.add_function(wrap_pyfunction!(validate, m)?)?;
    m.add_function(wrap_pyfunction!(read_las, m)?)?;
    m.add_function(wrap_pyfunction!(write_las, m)?)?;
    m.add_function(wrap_pyfunction!(simulate, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate_calibration_accuracy, m)?)?;
    m.add_function(wrap_pyfunction!(_plugin_worker, m)?)?;
    Ok(())
}
