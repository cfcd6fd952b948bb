//! bedscan engine: the point cloud, the stage interface, the data that flows between
//! stages, shared geometry, YAML pipelines ([`config`]), planning ([`plan`]), the parallel
//! executor ([`exec`]) and LAS I/O ([`las`]).
//!
//! ```no_run
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! use bedscan_pipeline::{config::Pipeline, exec::RunOptions, Registry};
//! let registry = Registry::new(); // bedscan_stages::builtin_registry() in practice
//! let pipeline = Pipeline::load("measure.yaml".as_ref(), &["capture=x.cola".to_string()])?;
//! let plan = pipeline.plan(&registry)?; // every check `bedscan validate` does
//! let result = plan.run(&RunOptions { out_dir: Some("out".into()), ..Default::default() })?;
//! let _bed = &result.outputs["corners"]; // Arc<Output>
//! # Ok(()) }
//! ```

pub mod atomic;
pub mod calibration;
pub mod cloud;
pub mod config;
pub mod data;
pub mod error;
pub mod exec;
pub mod geom;
pub mod input;
pub mod labels;
pub mod las;
pub mod measurement;
pub mod parallel;
pub mod plan;
pub mod plugin_host;
pub mod registry;
pub mod scans;
pub mod stage;
pub mod stream;
pub mod yaml;

pub use cloud::{Frame, PointCloud};
pub use data::{Input, InputPort, Need, Output, PortType, Ports};
pub use error::StageError;
pub use registry::Registry;
pub use scans::{ScanInfo, ScanTable};
pub use stage::{BuildContext, RunContext, Stage};

/// Why [`run_file`] failed.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The pipeline file is invalid (every problem, with file:line:column).
    #[error("{0}")]
    Config(#[from] config::ConfigErrors),
    /// A stage or an output failed while running.
    #[error("{0}")]
    Run(#[from] exec::RunError),
}

/// Loads, checks and runs a pipeline file; writes `out_dir/report.json`.
pub fn run_file(
    path: &std::path::Path,
    registry: &Registry,
    sets: &[String],
    out_dir: Option<&std::path::Path>,
) -> Result<exec::RunResult, Error> {
    let plan = config::Pipeline::load(path, sets)?.plan(registry)?;
    let options = exec::RunOptions {
        out_dir: out_dir.map(|d| d.to_path_buf()),
        ..Default::default()
    };
    Ok(plan.run(&options)?)
}
