//! The executor: runs a [`Plan`] on a rayon pool. Every stage whose inputs are ready is
//! spawned at once, so independent branches overlap; a stage feeding several branches runs
//! once and its `Arc`ed output is shared.
//!
//! A run's files (LAS dumps, files stages write through [`RunContext::outputs`], report.json)
//! are checked before any stage starts ([`Plan::output_targets`]), written to temporary files
//! while it runs (dumps by their own tasks, off the critical path), and renamed into place
//! together when the whole run succeeded, or not at all ([`crate::atomic`]). A relative
//! `dump:` path is inside the run's output directory.

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use serde::Serialize;

use crate::atomic::StagedOutputs;
use crate::data::{Input, Output, PortType};
use crate::error::StageError;
use crate::plan::Plan;
use crate::stage::{Progress, RunContext};
use crate::yaml::Mark;

/// How to run a plan.
#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    /// Where `report.json` goes; `None` writes no report.
    pub out_dir: Option<PathBuf>,
    /// Progress bars on stderr (only shown when stderr is a terminal).
    pub progress: bool,
    /// Worker threads; `None` uses rayon's global pool (one per core).
    pub threads: Option<usize>,
}

/// What one stage did. Times are seconds since the run started.
#[derive(Clone, Debug, Serialize)]
pub struct StageRecord {
    pub id: String,
    #[serde(rename = "type")]
    pub type_name: String,
    pub inputs: Vec<String>,
    pub start_s: f64,
    pub end_s: f64,
    pub wall_s: f64,
    /// Points of all input clouds together.
    pub points_in: usize,
    /// Points of the output cloud (0 without one).
    pub points_out: usize,
    pub outputs: Vec<PortType>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dump: Option<DumpRecord>,
    pub summary: serde_json::Value,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub measurement: Option<serde_json::Value>,
    /// The stage's warnings ([`Output::warnings`]).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
}

/// A LAS/LAZ dump written by the run.
#[derive(Clone, Debug, Serialize)]
pub struct DumpRecord {
    pub path: PathBuf,
    pub points: usize,
    pub bytes: u64,
    pub start_s: f64,
    pub end_s: f64,
}

/// A run that went through.
pub struct RunResult {
    /// Every stage's output bundle by stage id.
    pub outputs: BTreeMap<String, Arc<Output>>,
    /// Per-stage records in pipeline-file order.
    pub records: Vec<StageRecord>,
    /// The stages' warnings, "stage `id`: ...", in pipeline-file order. report.json's
    /// `warnings` holds the plan's warnings (`Plan::warnings`, known before the run) and these.
    pub warnings: Vec<String>,
    /// The content of report.json.
    pub report: serde_json::Value,
    /// Where report.json was written.
    pub report_path: Option<PathBuf>,
}

/// Why a run stopped.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// A stage returned an error (or its dump could not be written).
    #[error("stage `{}` ({}, {}) failed: {}", .0.id, .0.type_name, .0.mark, .0.error)]
    Stage(Box<StageFailure>),
    /// A stage panicked; `error` holds the panic message.
    #[error("stage `{}` ({}, {}) panicked: {} (a bug in the stage: please report it)", .0.id, .0.type_name, .0.mark, .0.error)]
    Panic(Box<StageFailure>),
    /// An output of the run cannot be written (checked before any stage runs).
    #[error("the run did not start: {0}")]
    OutputCheck(StageError),
    /// Writing or committing the outputs failed; none of them was kept.
    #[error("writing outputs failed (no output of this run was kept): {0}")]
    Output(StageError),
    #[error("cannot start {0} worker threads")]
    Pool(String),
    /// The pipeline cannot run as a stream, or the stream was used after it failed.
    #[error("streaming: {0}")]
    Streaming(String),
}

/// Which stage failed, where it is defined, and why.
#[derive(Debug)]
pub struct StageFailure {
    pub id: String,
    pub type_name: String,
    pub mark: Mark,
    pub error: StageError,
}

impl StageFailure {
    fn new(spec: &crate::config::StageSpec, mark: Mark, error: StageError) -> Box<Self> {
        Box::new(StageFailure {
            id: spec.id.clone(),
            type_name: spec.type_name.clone(),
            mark,
            error,
        })
    }
}

impl RunError {
    /// The id of the stage that failed, if a stage did.
    pub fn stage_id(&self) -> Option<&str> {
        match self {
            RunError::Stage(f) | RunError::Panic(f) => Some(&f.id),
            _ => None,
        }
    }
}

struct State {
    outputs: Vec<Option<Arc<Output>>>,
    waiting_on: Vec<usize>,
    records: Vec<Option<StageRecord>>,
    dumps: Vec<(usize, DumpRecord)>,
    failure: Option<RunError>,
}

struct Shared<'p> {
    plan: &'p Plan,
    t0: Instant,
    bars: Option<indicatif::MultiProgress>,
    /// Every file of the run, committed together at its end.
    outputs: StagedOutputs,
    out_dir: Option<&'p Path>,
    state: Mutex<State>,
}

impl Shared<'_> {
    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        // A panic while holding the lock is caught per stage; the state is still consistent.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }
    fn now(&self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }
    fn fail(&self, e: RunError) {
        let mut st = self.lock();
        if st.failure.is_none() {
            st.failure = Some(e);
        }
    }
}

impl Plan {
    /// Runs the plan. On success every dump and `report.json` are in place; on failure none
    /// of this run's output files exist.
    pub fn run(&self, options: &RunOptions) -> Result<RunResult, RunError> {
        let extra = serde_json::Map::new();
        match options.threads {
            None => self.run_in_pool(options, &extra),
            Some(n) => {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(n.max(1))
                    .build()
                    .map_err(|e| RunError::Pool(format!("{n}: {e}")))?;
                pool.install(|| self.run_in_pool(options, &extra))
            }
        }
    }

    /// Every file a run of this plan writes, with what it is: report.json (with an output
    /// directory), the dumps, and the files stages declare ([`crate::Stage::output_files`]).
    pub fn output_targets(&self, out_dir: Option<&Path>) -> Vec<(PathBuf, String)> {
        let mut targets = vec![];
        if let Some(dir) = out_dir {
            targets.push((dir.join("report.json"), "the run's report".to_string()));
        }
        for (i, planned) in self.stages.iter().enumerate() {
            if let Some(path) = self.dump_path(i, out_dir) {
                targets.push((path, format!("the dump of stage `{}`", planned.spec.id)));
            }
            for (path, what) in planned.stage.output_files() {
                targets.push((path, format!("{what} of stage `{}`", planned.spec.id)));
            }
        }
        targets
    }

    /// Where stage `i`'s dump goes: its `dump:` path, inside `out_dir` when relative.
    pub fn dump_path(&self, i: usize, out_dir: Option<&Path>) -> Option<PathBuf> {
        let (path, _) = self.stages[i].spec.dump.as_ref()?;
        Some(match out_dir {
            Some(dir) if path.is_relative() => dir.join(path),
            _ => path.clone(),
        })
    }

    /// Checks every output location of a run before it starts: no two outputs share a path,
    /// and each can be written ([`crate::atomic::check_output_path`]).
    pub fn check_outputs(&self, out_dir: Option<&Path>) -> Result<(), StageError> {
        let targets = self.output_targets(out_dir);
        let mut seen: std::collections::HashMap<&Path, &str> = Default::default();
        for (path, what) in &targets {
            if let Some(first) = seen.insert(path.as_path(), what) {
                return Err(StageError::file(
                    path,
                    format!("is written twice in one run ({first} and {what}): give each output its own path"),
                ));
            }
            crate::atomic::check_output_path(path, what)?;
        }
        Ok(())
    }

    /// [`Plan::run`] in the current pool, with `report_extra` as more top-level keys of
    /// report.json (a streaming run's `streaming` record).
    pub(crate) fn run_in_pool(
        &self,
        options: &RunOptions,
        report_extra: &serde_json::Map<String, serde_json::Value>,
    ) -> Result<RunResult, RunError> {
        let out_dir = options.out_dir.as_deref();
        self.check_outputs(out_dir).map_err(RunError::OutputCheck)?;
        let n = self.stages.len();
        let show_bars = options.progress && std::io::stderr().is_terminal();
        let shared = Shared {
            plan: self,
            t0: Instant::now(),
            bars: show_bars.then(indicatif::MultiProgress::new),
            outputs: StagedOutputs::transaction(),
            out_dir,
            state: Mutex::new(State {
                outputs: vec![None; n],
                waiting_on: self.stages.iter().map(|s| s.upstream.len()).collect(),
                records: vec![None; n],
                dumps: vec![],
                failure: None,
            }),
        };
        let started_unix = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64());
        rayon::scope(|scope| {
            for i in self
                .order
                .iter()
                .copied()
                .filter(|&i| self.stages[i].upstream.is_empty())
            {
                spawn_stage(scope, &shared, i);
            }
        });
        let wall_s = shared.now();
        let files = shared.outputs;
        let state = shared.state.into_inner().unwrap_or_else(|p| p.into_inner());
        if let Some(failure) = state.failure {
            files.discard(); // removes the staged files
            return Err(failure);
        }
        let mut records: Vec<StageRecord> = state
            .records
            .into_iter()
            .map(|r| r.expect("every stage ran"))
            .collect();
        for (i, record) in state.dumps {
            records[i].dump = Some(record);
        }
        let outputs: BTreeMap<String, Arc<Output>> = self
            .stages
            .iter()
            .zip(state.outputs)
            .map(|(s, o)| (s.spec.id.clone(), o.expect("every stage ran")))
            .collect();
        let warnings: Vec<String> = records
            .iter()
            .flat_map(|r| {
                r.warnings
                    .iter()
                    .map(move |w| format!("stage `{}`: {w}", r.id))
            })
            .collect();
        let mut report = serde_json::json!({
            "pipeline": self.pipeline.name,
            "description": self.pipeline.description,
            "file": self.pipeline.file,
            "params": self.pipeline.params_json(),
            "started_unix_s": started_unix,
            "wall_s": wall_s,
            "threads": rayon::current_num_threads(),
            "stages": records,
            "warnings": self
                .warnings
                .iter()
                .map(|w| w.to_string())
                .chain(warnings.iter().cloned())
                .collect::<Vec<_>>(),
        });
        if let Some(map) = report.as_object_mut() {
            map.extend(report_extra.clone());
        }
        let report_path = out_dir.map(|dir| dir.join("report.json"));
        let committed = match &report_path {
            Some(path) => {
                let text = serde_json::to_vec_pretty(&report).expect("JSON values serialize");
                files.write_bytes(path, &text)
            }
            None => Ok(()),
        }
        .and_then(|()| files.commit());
        if let Err(e) = committed {
            files.discard();
            return Err(RunError::Output(e));
        }
        Ok(RunResult {
            outputs,
            records,
            warnings,
            report,
            report_path,
        })
    }
}

fn spawn_stage<'s>(scope: &rayon::Scope<'s>, shared: &'s Shared<'s>, i: usize) {
    scope.spawn(move |scope| {
        let planned = &shared.plan.stages[i];
        let spec = &planned.spec;
        let input = {
            let st = shared.lock();
            if st.failure.is_some() {
                return; // the run is stopping: start nothing new
            }
            Input::new(
                planned
                    .upstream
                    .iter()
                    .map(|&j| {
                        (
                            shared.plan.stages[j].spec.id.clone(),
                            st.outputs[j].clone().expect("upstream ran"),
                        )
                    })
                    .collect(),
            )
        };
        let points_in: usize = input.clouds().map(|(_, c)| c.len()).sum();
        let bar = shared.bars.as_ref().map(|m| {
            let bar = m.add(indicatif::ProgressBar::new_spinner());
            bar.set_message(format!("{} ({})", spec.id, spec.type_name));
            bar.enable_steady_tick(std::time::Duration::from_millis(120));
            bar
        });
        let ctx = RunContext {
            stage_id: spec.id.clone(),
            progress: Progress(bar.clone()),
            outputs: shared.outputs.clone(),
        };
        let start_s = shared.now();
        let result = std::panic::catch_unwind(AssertUnwindSafe(|| planned.stage.run(&input, &ctx)));
        let end_s = shared.now();
        if let Some(bar) = bar {
            bar.finish_and_clear();
        }
        let output = match result {
            Ok(Ok(output)) => match check_output(&output, &planned.ports.outputs) {
                Ok(()) => Arc::new(output),
                Err(error) => {
                    return shared.fail(RunError::Stage(StageFailure::new(
                        spec,
                        spec.mark.clone(),
                        error,
                    )))
                }
            },
            Ok(Err(error)) => {
                // An option the stage blames is pointed at where it is written, with the
                // pipeline param that sets it.
                let mark = crate::plan::option_mark(spec, &error);
                let error = match (crate::plan::stage_error_help(spec, &error), error) {
                    (Some(help), StageError::Param { param, message }) => StageError::Param {
                        param,
                        message: format!("{message}\n  help: {help}"),
                    },
                    (_, error) => error,
                };
                return shared.fail(RunError::Stage(StageFailure::new(spec, mark, error)));
            }
            Err(panic) => {
                let message = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "unknown panic".into());
                return shared.fail(RunError::Panic(StageFailure::new(
                    spec,
                    spec.mark.clone(),
                    StageError::failed(message),
                )));
            }
        };
        let record = StageRecord {
            id: spec.id.clone(),
            type_name: spec.type_name.clone(),
            inputs: spec.inputs.iter().map(|(id, _)| id.clone()).collect(),
            start_s,
            end_s,
            wall_s: end_s - start_s,
            points_in,
            points_out: output.cloud.as_ref().map_or(0, |c| c.len()),
            outputs: output.types(),
            dump: None,
            summary: output.summary.clone(),
            measurement: output
                .measurement
                .as_ref()
                .and_then(|m| serde_json::to_value(&**m).ok()),
            warnings: output.warnings.clone(),
        };
        if let (Some(path), Some(cloud)) = (shared.plan.dump_path(i, shared.out_dir), &output.cloud)
        {
            let cloud = cloud.clone();
            scope.spawn(move |_| write_dump(shared, i, &path, &cloud));
        }
        let ready: Vec<usize> = {
            let mut st = shared.lock();
            st.outputs[i] = Some(output);
            st.records[i] = Some(record);
            planned
                .downstream
                .iter()
                .copied()
                .filter(|&d| {
                    st.waiting_on[d] -= 1;
                    st.waiting_on[d] == 0
                })
                .collect()
        };
        for d in ready {
            spawn_stage(scope, shared, d);
        }
    });
}

/// A stage must return what it declared (downstream stages rely on it).
fn check_output(output: &Output, declared: &[PortType]) -> Result<(), StageError> {
    let has = output.types();
    match declared.iter().find(|t| !has.contains(t)) {
        Some(t) => Err(StageError::failed(format!(
            "declared a {} output but returned none",
            t.name()
        ))),
        None => match &output.cloud {
            Some(c) => c
                .check_lengths()
                .map_err(|e| StageError::failed(format!("returned a broken cloud: {e}"))),
            None => Ok(()),
        },
    }
}

fn write_dump(shared: &Shared<'_>, i: usize, path: &Path, cloud: &crate::cloud::PointCloud) {
    if shared.lock().failure.is_some() {
        return;
    }
    let start_s = shared.now();
    let staged = crate::las::stage_las(path, cloud).and_then(|staged| {
        let bytes = staged.len();
        shared.outputs.add(staged).map(|()| bytes)
    });
    match staged {
        Ok(bytes) => {
            let record = DumpRecord {
                path: path.to_path_buf(),
                points: cloud.len(),
                bytes,
                start_s,
                end_s: shared.now(),
            };
            shared.lock().dumps.push((i, record));
        }
        Err(e) => {
            let spec = &shared.plan.stages[i].spec;
            let mark = spec
                .dump
                .as_ref()
                .map_or_else(|| spec.mark.clone(), |(_, m)| m.clone());
            shared.fail(RunError::Stage(StageFailure::new(
                spec,
                mark,
                StageError::failed(format!("dump: {e}")),
            )));
        }
    }
}
