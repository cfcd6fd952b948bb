//! `plugin`: runs a segmenter from a shared library (plugin ABI v1, see
//! `docs/writing-a-plugin.md`). The library is loaded and its `create` run on the stage's
//! options when the pipeline is built, so `bedscan validate` catches a missing, stale or
//! misconfigured plugin before anything runs. The output is the input cloud with the
//! plugin's labels (the `segment_bed` label set), plus a plane set when the plugin returns
//! planes, so it drops in where `segment_bed` is.
//!
//! By default the plugin runs in a worker child process (`isolation: process`): a crash or
//! hang inside it fails this stage's run with the signal or exit code and the end of the
//! plugin's output, and bedscan carries on (the next cloud gets a fresh worker).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use bedscan_pipeline::geom::PlaneSet;
use bedscan_pipeline::plugin_host::{self, Instance, PluginError, PluginInfo, Segmented};
use bedscan_pipeline::{
    labels, BuildContext, Input, Need, Output, PortType, Ports, RunContext, Stage, StageError,
};
use schemars::JsonSchema;
use serde::Deserialize;

/// Options of the `plugin` stage. Give `path` or `name`. Every other option belongs to the
/// plugin: it is passed to the plugin's `create` as a JSON object, and the plugin rejects
/// what it does not know (at `bedscan validate` already). That is why this struct has no
/// `deny_unknown_fields`: the unknown fields are the plugin's.
#[derive(Debug, Deserialize, JsonSchema)]
pub struct PluginConfig {
    /// Path of the plugin library (relative paths are relative to the working directory).
    /// Empty string: not given.
    #[serde(default)]
    pub path: Option<PathBuf>,
    /// Name of the plugin, looked up as `libbedscan_<name>.so` (Linux; `.dylib` on macOS,
    /// `bedscan_<name>.dll` on Windows) in each directory of `BEDSCAN_PLUGIN_PATH` in order,
    /// then next to the `bedscan` executable. Letters, digits and `_` only. Empty string: not
    /// given.
    #[serde(default)]
    pub name: Option<String>,
    /// Where the plugin runs. `process` (the default): in a worker child process of bedscan,
    /// so that a crash of the plugin (segfault, abort, stack overflow, `exit()`) or a hang
    /// fails this stage with an error naming the plugin, the signal or exit code and the end
    /// of its output, while bedscan (and a station) carries on; the cloud reaches the worker
    /// through shared memory (one copy). `in_process`: in bedscan's own process, a little
    /// faster, but a crashing plugin takes bedscan down with it.
    #[serde(default)]
    pub isolation: Isolation,
    /// With `isolation: process`: the longest one call into the plugin (loading and
    /// creating it, or segmenting one cloud) may take, in seconds; past it the worker is
    /// killed and the stage fails. Default 60; 0: no limit.
    #[serde(default)]
    pub timeout_s: Option<f64>,
    /// The plugin's own options (any other key of the stage), e.g. `region_min: [..]`.
    #[serde(flatten)]
    pub options: serde_json::Map<String, serde_json::Value>,
}

/// Where a plugin runs (the `isolation` option).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Isolation {
    /// In a worker child process.
    #[default]
    Process,
    /// In bedscan's own process.
    InProcess,
}

/// The default `timeout_s`: generous for a slow research segmenter on a large cloud, short
/// enough that a hung plugin does not stall a station for long.
const DEFAULT_TIMEOUT_S: f64 = 60.0;

pub struct PluginStage {
    info: PluginInfo,
    runner: Runner,
}

enum Runner {
    InProcess(Instance),
    #[cfg(unix)]
    Isolated(Box<plugin_host::isolated::IsolatedInstance>),
}

/// Host errors as stage errors: a plugin that cannot be found blames the option that named
/// it; everything else already names the file.
fn stage_error(err: PluginError, option: &str) -> StageError {
    match err {
        PluginError::MissingFile { .. }
        | PluginError::NameNotFound { .. }
        | PluginError::NotAFile { .. }
        | PluginError::BadName { .. } => StageError::param(option, err.to_string()),
        other => StageError::failed(other.to_string()),
    }
}

impl Stage for PluginStage {
    type Config = PluginConfig;
    const TYPE: &'static str = "plugin";
    const SUMMARY: &'static str =
        "Segment with a plugin (shared library, C ABI): labels like segment_bed, from another algorithm";

    fn new(config: PluginConfig, ctx: &BuildContext) -> Result<Self, StageError> {
        // An empty string is "not given" (a pipeline param left empty).
        let path = config.path.filter(|p| !p.as_os_str().is_empty());
        let name = config.name.filter(|n| !n.is_empty());
        let (path, option) = match (&path, &name) {
            (Some(_), Some(_)) => {
                return Err(StageError::param("path", "give `path` or `name`, not both"))
            }
            (None, None) => {
                return Err(StageError::param(
                    "path",
                    "give the plugin's `path` or its `name`",
                ))
            }
            (Some(path), None) => (path.clone(), "path"),
            (None, Some(name)) => (
                plugin_host::resolve_name(name, &plugin_host::search_dirs())
                    .map_err(|e| stage_error(e, "name"))?,
                "name",
            ),
        };
        let timeout = match (config.isolation, config.timeout_s) {
            (Isolation::InProcess, Some(_)) => {
                return Err(StageError::param(
                    "timeout_s",
                    "a plugin in bedscan's process cannot be stopped: `timeout_s` needs `isolation: process`",
                ))
            }
            (_, Some(t)) if !(t >= 0.0 && t.is_finite()) => {
                return Err(StageError::param(
                    "timeout_s",
                    "must be a number of seconds, 0 or more (0: no limit)",
                ))
            }
            (_, t) => {
                let t = t.unwrap_or(DEFAULT_TIMEOUT_S);
                (t > 0.0).then(|| Duration::from_secs_f64(t))
            }
        };
        let options = serde_json::Value::Object(config.options);
        // Also under `validate`: the dry run of create is how option errors surface early.
        let (info, runner) = match config.isolation {
            Isolation::InProcess => {
                let plugin = plugin_host::load(&path).map_err(|e| stage_error(e, option))?;
                let instance = plugin_host::plugin_options(
                    &plugin.info,
                    &options,
                    ctx.pipeline_dir.as_deref(),
                )
                .and_then(|options| plugin.create(&options))
                .map_err(|e| stage_error(e, option))?;
                (plugin.info.clone(), Runner::InProcess(instance))
            }
            #[cfg(unix)]
            Isolation::Process => {
                let instance = plugin_host::isolated::IsolatedInstance::start(
                    &path,
                    &options,
                    ctx.pipeline_dir.as_deref(),
                    timeout,
                )
                .map_err(|e| stage_error(e, option))?;
                (
                    instance.info().clone(),
                    Runner::Isolated(Box::new(instance)),
                )
            }
            #[cfg(not(unix))]
            Isolation::Process => {
                let _ = timeout;
                return Err(StageError::param(
                    "isolation",
                    "process isolation is only available on Unix: use `isolation: in_process`",
                ));
            }
        };
        Ok(PluginStage { info, runner })
    }

    fn ports(&self) -> Ports {
        let mut outputs = vec![PortType::Cloud];
        if self.info.returns_planes {
            outputs.push(PortType::Planes);
        }
        Ports::new(
            &[
                (PortType::Cloud, Need::One),
                (PortType::Planes, Need::Optional),
            ],
            &outputs,
        )
    }

    fn run(&self, input: &Input, _ctx: &RunContext) -> Result<Output, StageError> {
        let cloud = input.cloud()?;
        let planes = input.planes_opt().map(|p| &**p);
        let segmented: Segmented = match &self.runner {
            Runner::InProcess(instance) => instance.segment(cloud, planes),
            #[cfg(unix)]
            Runner::Isolated(instance) => instance.segment(cloud, planes),
        }
        .map_err(|e| stage_error(e, "path"))?;
        // Counted by code first, then named: not a map lookup with string compares per point
        // (this is part of every plugin call's overhead, plugins/python/bench/call_overhead.py).
        let mut by_code = [0usize; 256];
        for &l in &segmented.labels {
            by_code[l as usize] += 1;
        }
        let counts: BTreeMap<&str, usize> = (0..=255u8)
            .filter(|&l| by_code[l as usize] > 0)
            .map(|l| {
                let name = labels::name(l).expect("the host checked every label");
                (name, by_code[l as usize])
            })
            .collect();
        let summary = serde_json::json!({
            "plugin": self.info.name,
            "version": self.info.version,
            "path": self.info.path,
            "isolation": match self.runner {
                Runner::InProcess(_) => "in_process",
                #[cfg(unix)]
                Runner::Isolated(_) => "process",
            },
            "points": cloud.len(),
            "labels": counts,
            "planes": segmented.planes.len(),
        });
        let mut labelled = cloud.with_labels(segmented.labels);
        let planes = if self.info.returns_planes {
            // Point k's plane id is the 1-based index of the first plane with its label.
            let mut plane_of_label = [0u16; 256];
            for (k, (_, label)) in segmented.planes.iter().enumerate().rev() {
                if *label != labels::NEVER_CLASSIFIED {
                    plane_of_label[*label as usize] = (k + 1) as u16;
                }
            }
            let label_col = labelled.label.clone().expect("just set");
            labelled = labelled.with_plane_ids(
                label_col
                    .iter()
                    .map(|&l| plane_of_label[l as usize])
                    .collect(),
            );
            Some(Arc::new(PlaneSet {
                frame: cloud.frame,
                planes: segmented.planes.into_iter().map(|(p, _)| p).collect(),
            }))
        } else {
            None
        };
        Ok(Output {
            cloud: Some(Arc::new(labelled)),
            planes,
            summary,
            ..Default::default()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bedscan_pipeline::registry::BuildError;
    use bedscan_pipeline::{Frame, PointCloud};
    use serde_json::json;
    use std::path::Path;

    /// The shipped C example, compiled into a temp dir that lives as long as the test binary
    /// (plugins are never unloaded).
    fn box_rule() -> PathBuf {
        static PATH: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
        PATH.get_or_init(|| {
            let dir = Box::leak(Box::new(tempfile::tempdir().unwrap()));
            let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("../plugins/c-example/box_rule.c");
            bedscan_plugin::testing::build_c_plugin(&src, "box_rule", &[], dir.path()).unwrap()
        })
        .clone()
    }

    fn options(path: &Path) -> serde_json::Value {
        json!({
            "path": path, "bed_min": [0.0, 0.0, 1.0], "bed_max": [4.0, 2.0, 1.5],
            "cab_toward": "+x", "tolerance_m": 0.05,
            // A test binary has no plugin worker; isolation is tested in the pipeline crate
            // and end to end through the `bedscan` command.
            "isolation": "in_process",
        })
    }

    fn build(
        options: serde_json::Value,
        validate_only: bool,
    ) -> Result<Box<dyn bedscan_pipeline::registry::DynStage>, BuildError> {
        let registry = crate::builtin_registry();
        let ctx = BuildContext {
            stage_id: "segment".into(),
            validate_only,
            ..Default::default()
        };
        let options = bedscan_pipeline::yaml::Node::from_json(&options);
        registry.get("plugin").unwrap().build(&options, &ctx)
    }

    #[test]
    fn the_c_example_labels_a_cloud_through_the_stage() {
        let stage = build(options(&box_rule()), false).unwrap();
        assert_eq!(stage.ports().outputs, vec![PortType::Cloud]);
        let pts = [
            [2.0, 1.0, 1.0],  // floor
            [4.0, 1.0, 1.2],  // front wall (cab toward +x)
            [0.0, 1.0, 1.2],  // rear wall
            [2.0, 2.0, 1.2],  // left wall (+y for a truck facing +x)
            [2.0, 0.0, 1.3],  // right wall
            [5.0, 1.0, 2.0],  // cab
            [8.0, 8.0, 0.01], // ground
            [2.0, 1.0, 3.0],  // above the bed: other
        ];
        let cloud = PointCloud::from_points(Frame::World, &pts.map(nalgebra::Vector3::from));
        let out = stage
            .run(&Input::single(Output::cloud(cloud)), &RunContext::default())
            .unwrap();
        let got = out.cloud.unwrap().label.clone().unwrap();
        use labels::*;
        assert_eq!(
            &*got,
            &[BED_FLOOR, WALL_FRONT, WALL_REAR, WALL_LEFT, WALL_RIGHT, CAB, GROUND, OTHER]
        );
        assert_eq!(out.summary["plugin"], "box_rule");
        assert_eq!(out.summary["labels"]["bed floor"], 1);
    }

    #[test]
    fn validate_dry_runs_create_on_the_options() {
        let mut bad = options(&box_rule());
        bad["tolerance_mm"] = json!(5);
        let err = build(bad, true).err().unwrap().to_string();
        assert!(
            err.contains("unknown option `tolerance_mm`") && err.contains("box_rule"),
            "{err}"
        );
        let mut bad = options(&box_rule());
        bad["cab_toward"] = json!("up");
        let err = build(bad, true).err().unwrap().to_string();
        assert!(err.contains("option `cab_toward`"), "{err}");
    }

    #[test]
    fn path_and_name_are_checked() {
        let err = build(json!({"bed_min": [0, 0, 0]}), true)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("`path`") && err.contains("`name`"), "{err}");
        let err = build(json!({"path": "a.so", "name": "a"}), true)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("not both"), "{err}");
        let err = build(json!({"path": "/nonexistent/libbedscan_x.so"}), true)
            .err()
            .unwrap()
            .to_string();
        assert!(
            err.contains("option `path`") && err.contains("/nonexistent/libbedscan_x.so"),
            "{err}"
        );
        let err = build(json!({"name": "surely_not_installed"}), true)
            .err()
            .unwrap()
            .to_string();
        assert!(
            err.contains("option `name`") && err.contains("libbedscan_surely_not_installed"),
            "{err}"
        );
    }

    #[test]
    fn isolation_options_are_checked() {
        let mut bad = options(&box_rule());
        bad["timeout_s"] = json!(5);
        let err = build(bad, true).err().unwrap().to_string();
        assert!(
            err.contains("option `timeout_s`") && err.contains("isolation: process"),
            "{err}"
        );
        let mut bad = options(&box_rule());
        bad["isolation"] = json!("sandbox");
        let err = build(bad, true).err().unwrap().to_string();
        assert!(
            err.contains("sandbox") && err.contains("in_process"),
            "{err}"
        );
        let mut bad = options(&box_rule());
        bad["isolation"] = json!("process");
        bad["timeout_s"] = json!(-1);
        let err = build(bad, true).err().unwrap().to_string();
        assert!(err.contains("option `timeout_s`"), "{err}");
    }

    #[test]
    fn a_cloud_in_another_frame_is_the_plugins_error() {
        let stage = build(options(&box_rule()), false).unwrap();
        let cloud = PointCloud::from_xyz(Frame::Lidar, vec![0.0], vec![0.0], vec![0.0]);
        let err = stage
            .run(&Input::single(Output::cloud(cloud)), &RunContext::default())
            .err()
            .unwrap();
        assert!(
            err.to_string().contains("needs a cloud in frame W"),
            "{err}"
        );
    }
}
