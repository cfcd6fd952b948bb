//! The one interface every stage implements (built-in or plugin host).
//!
//! A stage is a config struct (its YAML options, `deny_unknown_fields`, doc comments that are
//! also the user docs in `bedscan stages`), a constructor that validates the options, a port
//! declaration, and `run`. Stages are pure: they read their inputs and return an [`Output`];
//! the engine handles `inputs:`, `dump:`, timing, progress and the report.

use std::sync::Arc;

use schemars::JsonSchema;
use serde::de::DeserializeOwned;

use crate::data::{Input, Output, Ports};
use crate::error::StageError;
use crate::stream::StreamingStage;

/// Context when a stage is built from its options (by `run` and by `validate`).
#[derive(Clone, Debug, Default)]
pub struct BuildContext {
    /// The stage's id in the pipeline file.
    pub stage_id: String,
    /// True under `bedscan validate`: check everything, open nothing that costs (a plugin is
    /// still loaded and its `create` dry-run).
    pub validate_only: bool,
    /// The directory of the top pipeline file (what `${pipeline_dir}` is), when there is one.
    pub pipeline_dir: Option<std::path::PathBuf>,
    /// Problems that only a run settles (see [`BuildContext::defer_to_run`]).
    pub deferred: std::sync::Arc<std::sync::Mutex<Vec<StageError>>>,
}

impl BuildContext {
    /// A problem of the options that the user settles when running (a param given on the
    /// command line, like the platform-angle source): an error for a run; under `bedscan
    /// validate` it is kept (the plan shows it as a warning) and the stage builds anyway.
    pub fn defer_to_run(&self, error: StageError) -> Result<(), StageError> {
        if !self.validate_only {
            return Err(error);
        }
        self.deferred
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(error);
        Ok(())
    }
}

/// Context while a stage runs.
#[derive(Clone, Debug, Default)]
pub struct RunContext {
    pub stage_id: String,
    pub progress: Progress,
    /// Where a stage writes a file of its own (a calibration file...): the engine commits it
    /// together with the run's dumps and report.json at the end of a successful run, or
    /// removes it (`RunContext::default()` commits at once). Declare the path in
    /// [`Stage::output_files`] so the run checks it before any work starts.
    pub outputs: crate::atomic::StagedOutputs,
}

/// Progress reporting for long stages. A no-op unless the engine attached a bar (stderr is a
/// terminal), so stages can call it unconditionally.
#[derive(Clone, Debug, Default)]
pub struct Progress(pub Option<indicatif::ProgressBar>);

impl Progress {
    pub fn none() -> Self {
        Progress(None)
    }
    pub fn set_length(&self, len: u64) {
        if let Some(b) = &self.0 {
            b.set_length(len);
        }
    }
    pub fn inc(&self, delta: u64) {
        if let Some(b) = &self.0 {
            b.inc(delta);
        }
    }
}

/// A pipeline stage. Register it once in `bedscan_stages::register_builtin`.
pub trait Stage: Send + Sync + Sized + 'static {
    /// The stage's options as written in YAML. Use `#[serde(deny_unknown_fields)]` and doc
    /// comments on every field: they are the documentation `bedscan stages` prints.
    type Config: DeserializeOwned + JsonSchema;
    /// The `type:` of the stage in pipeline files.
    const TYPE: &'static str;
    /// One line for `bedscan stages`.
    const SUMMARY: &'static str;

    /// Validates the options and builds the stage. Name the option in errors
    /// ([`StageError::param`]).
    fn new(config: Self::Config, ctx: &BuildContext) -> Result<Self, StageError>;

    /// What the stage consumes and produces (may depend on its options).
    fn ports(&self) -> Ports;

    /// Runs the stage on its inputs.
    fn run(&self, input: &Input, ctx: &RunContext) -> Result<Output, StageError>;

    /// Optional: the stage's incremental form, for a streaming run ([`crate::stream`]): it
    /// works on the capture's bytes (a source) or on its one input's rows while the sweep is
    /// recorded, and its `finish` must return exactly what `run` returns on the whole input.
    /// `None` (the default): the stage runs with `run` once the sweep has ended.
    fn streaming(self: Arc<Self>, ctx: &RunContext) -> Option<Box<dyn StreamingStage>> {
        let _ = ctx;
        None
    }

    /// The files the stage will write through [`RunContext::outputs`], each with what it is
    /// ("the calibration file"): the engine checks them before the run starts.
    fn output_files(&self) -> Vec<(std::path::PathBuf, String)> {
        vec![]
    }
}
