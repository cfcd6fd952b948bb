//! `plugin`: runs a segmenter from a shared library (plugin ABI v1, see
//! `docs/writing-a-plugin.md`). The library is loaded and its `create` run on the stage's
//! options when the pipeline is built, so `bedscan validate` catches a missing, stale or
//! misconfigured plugin before anything runs. The output is the input cloud with the
//! plugin's labels (the `segment_bed` label set), plus a plane set when the plugin returns
//! planes, so it drops in where `segment_bed` is.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

use bedscan_pipeline::geom::PlaneSet;
use bedscan_pipeline::plugin_host::{self, Instance, Plugin, PluginError};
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
    #[serde(default)]
    pub path: Option<PathBuf>,
    /// Name of the plugin, looked up as `libbedscan_<name>.so` (Linux; `.dylib` on macOS,
    /// `bedscan_<name>.dll` on Windows) in each directory of `BEDSCAN_PLUGIN_PATH` in order,
    /// then next to the `bedscan` executable. Letters, digits and `_` only.
    #[serde(default)]
    pub name: Option<String>,
    /// The plugin's own options (any other key of the stage), e.g. `region_min: [..]`.
    #[serde(flatten)]
    pub options: serde_json::Map<String, serde_json::Value>,
}

pub struct PluginStage {
    plugin: Arc<Plugin>,
    instance: Instance,
}

/// Host errors as stage errors: a plugin that cannot be found blames the option that named
/// it; everything else already names the file.
fn stage_error(err: PluginError, option: &str) -> StageError {
    match err {
        PluginError::MissingFile { .. }
        | PluginError::NameNotFound { .. }
        | PluginError::BadName { .. } => StageError::param(option, err.to_string()),
        other => StageError::failed(other.to_string()),
    }
}

impl Stage for PluginStage {
    type Config = PluginConfig;
    const TYPE: &'static str = "plugin";
    const SUMMARY: &'static str =
        "Segment with a plugin (shared library, C ABI): labels like segment_bed, from another algorithm";

    fn new(config: PluginConfig, _ctx: &BuildContext) -> Result<Self, StageError> {
        let (path, option) = match (&config.path, &config.name) {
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
        let plugin = plugin_host::load(&path).map_err(|e| stage_error(e, option))?;
        // Also under `validate`: the dry run of create is how option errors surface early.
        let instance = plugin
            .create(&serde_json::Value::Object(config.options))
            .map_err(|e| stage_error(e, option))?;
        Ok(PluginStage { plugin, instance })
    }

    fn ports(&self) -> Ports {
        let mut outputs = vec![PortType::Cloud];
        if self.plugin.returns_planes {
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
        let segmented = self
            .instance
            .segment(cloud, input.planes_opt().map(|p| &**p))
            .map_err(|e| stage_error(e, "path"))?;
        let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
        for &l in &segmented.labels {
            *counts
                .entry(labels::name(l).expect("the host checked every label"))
                .or_default() += 1;
        }
        let summary = serde_json::json!({
            "plugin": self.plugin.name,
            "version": self.plugin.version,
            "path": self.plugin.path,
            "points": cloud.len(),
            "labels": counts,
            "planes": segmented.planes.len(),
        });
        let mut labelled = cloud.with_labels(segmented.labels);
        let planes = if self.plugin.returns_planes {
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
