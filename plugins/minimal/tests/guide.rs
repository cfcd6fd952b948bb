//! The guide's example is this crate, verbatim, and it works: built by cargo as a workspace
//! cdylib, loaded by the host, run on a cloud.

use bedscan_pipeline::plugin_host::{self, PluginError};
use bedscan_pipeline::{labels, Frame, PointCloud};
use serde_json::json;

const GUIDE: &str = include_str!("../../../docs/writing-a-plugin.md");
const SOURCE: &str = include_str!("../src/lib.rs");
const MANIFEST: &str = include_str!("../Cargo.toml");

/// The fenced block that follows the line `<!-- file: NAME -->` in the guide.
fn guide_block(name: &str) -> String {
    let marker = format!("<!-- file: {name} -->");
    let start = GUIDE
        .find(&marker)
        .unwrap_or_else(|| panic!("the guide has no {marker}"));
    let rest = &GUIDE[start + marker.len()..];
    let open = rest.find("```").unwrap();
    let body_start = open + rest[open..].find('\n').unwrap() + 1;
    let body_len = rest[body_start..].find("\n```").unwrap() + 1;
    rest[body_start..body_start + body_len].to_string()
}

#[test]
fn the_guide_shows_this_crate_verbatim() {
    assert_eq!(
        guide_block("src/lib.rs"),
        SOURCE,
        "docs/writing-a-plugin.md and plugins/minimal/src/lib.rs differ"
    );
    // The guide's Cargo.toml is the standalone version of ours: same [lib] section.
    let guide_manifest = guide_block("Cargo.toml");
    let lib_section = |m: &str| {
        m[m.find("[lib]").unwrap()..]
            .lines()
            .take(3)
            .collect::<Vec<_>>()
            .join("\n")
    };
    assert_eq!(lib_section(&guide_manifest), lib_section(MANIFEST));
}

#[test]
fn the_guide_plugin_runs_in_the_host() {
    let path = bedscan_plugin::testing::workspace_cdylib("bedscan_minimal").unwrap();
    let plugin = plugin_host::load(&path).unwrap();
    assert_eq!(plugin.name, "minimal");
    assert_eq!(plugin.version, env!("CARGO_PKG_VERSION"));
    let instance = plugin
        .create(&json!({"tolerance_m": 0.05, "noise_above_m": 4.0}))
        .unwrap();
    let cloud = PointCloud::from_xyz(
        Frame::World,
        vec![0.0; 4],
        vec![0.0; 4],
        vec![0.01, 1.0, 5.0, -0.04],
    );
    let out = instance.segment(&cloud, None).unwrap();
    assert_eq!(
        out.labels,
        vec![labels::GROUND, labels::OTHER, labels::NOISE, labels::GROUND]
    );
    // Its own checks reach the user.
    let lidar = PointCloud {
        frame: Frame::Lidar,
        ..cloud
    };
    let err = instance.segment(&lidar, None).unwrap_err();
    assert!(
        err.to_string().contains("needs a cloud in frame W"),
        "{err}"
    );
    let err = plugin
        .create(&json!({"tolerance_m": 0.0, "noise_above_m": 4.0}))
        .unwrap_err();
    assert!(
        matches!(err, PluginError::Create { .. }) && err.to_string().contains("tolerance_m"),
        "{err}"
    );
}
