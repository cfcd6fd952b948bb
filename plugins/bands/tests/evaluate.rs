//! `bedscan evaluate --segmenter builtin,bands`: both segmenters measure the same simulated
//! recordings, and a plugin that is not built is one clear error up front.

use std::path::{Path, PathBuf};

use bedscan_eval::{comparison_table, evaluate, table, CalibrationSource, EvalOptions};

fn options(segmenters: &[&str], plugin_dirs: Vec<PathBuf>) -> EvalOptions {
    EvalOptions {
        count: 1,
        seed: 3,
        trucks: vec!["foam_bed".into()],
        bias_m: 0.0,
        sigma_m: 0.012,
        dust_fraction: 0.01,
        max_yaw_deg: 3.0,
        max_offset_m: [0.3, 0.3],
        calibration: CalibrationSource::Truth,
        pipelines_dir: Path::new(env!("CARGO_MANIFEST_DIR")).join("../../pipelines"),
        truck_sets: vec![],
        scene_sets: vec![],
        segmenters: segmenters.iter().map(|s| s.to_string()).collect(),
        plugin_dirs,
        // A test binary has no plugin worker (the `bedscan` command is its own).
        plugin_sets: vec!["segment.isolation=in_process".into()],
    }
}

#[test]
fn both_segmenters_measure_the_same_recording() {
    let bands = bedscan_plugin::testing::workspace_cdylib("bedscan_bands").unwrap();
    let dirs = vec![bands.parent().unwrap().to_path_buf()];
    let work = tempfile::tempdir().unwrap();
    let registry = bedscan_stages::builtin_registry();
    let e = evaluate(
        &options(&["builtin", "bands"], dirs),
        &registry,
        work.path(),
    )
    .unwrap();
    let [builtin, plugin] = &e.segmenters[..] else {
        panic!("two segmenters expected, got {}", e.segmenters.len());
    };
    assert_eq!(builtin.segmenter, "builtin");
    assert!(builtin.plugin_path.is_none());
    assert_eq!(plugin.plugin_path.as_deref(), Some(bands.as_path()));
    // Same scene, same truth; each measured it (the foam bed is 2009.5 mm long).
    let (b, p) = (&builtin.results[0], &plugin.results[0]);
    assert_eq!(b.truth.length_mm, p.truth.length_mm);
    // Twice the worst errors the README reports for each segmenter over seeds 1-3 (length,
    // width, height, corner A in mm, omega in deg): `--calibration truth` for the built-in,
    // the `bands` rows for the plugin.
    let readme_worst = [
        ("builtin", b, [2.1, 1.1, 1.7, 1.9, 0.023]),
        ("bands", p, [2.2, 2.1, 1.7, 3.2, 0.026]),
    ];
    for (name, r, worst) in readme_worst {
        let err = r
            .abs_errors
            .unwrap_or_else(|| panic!("{name}: {:?}", r.error));
        for (k, figure) in ["length", "width", "height", "A", "omega"]
            .iter()
            .enumerate()
        {
            assert!(
                err[k] <= 2.0 * worst[k],
                "{name} {figure}: error {} against the README's worst {}",
                err[k],
                worst[k]
            );
        }
    }
    // The measurements differ: the plugin's labels, not the built-in's, reached bed_corners.
    let length = |r: &bedscan_eval::SceneResult| r.measurement.as_ref().unwrap().figures.length_mm;
    assert_ne!(length(b), length(p));
    let text = table(&e);
    assert!(text.contains("segmenter: builtin") && text.contains("segmenter: bands"));
    let side_by_side = comparison_table(&e);
    assert!(side_by_side.contains("bands / builtin"), "{side_by_side}");
}

#[test]
fn a_plugin_that_is_not_built_is_a_clear_error() {
    let registry = bedscan_stages::builtin_registry();
    let work = tempfile::tempdir().unwrap();
    let empty = tempfile::tempdir().unwrap();
    let dirs = vec![empty.path().to_path_buf()];
    let err = evaluate(
        &options(&["builtin", "bands"], dirs.clone()),
        &registry,
        work.path(),
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("segmenter `bands`")
            && err.contains("libbedscan_bands")
            && err.contains("cargo build --release -p bedscan-plugin-bands"),
        "{err}"
    );
    let err = evaluate(
        &options(&["no_such_plugin"], dirs.clone()),
        &registry,
        work.path(),
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("segmenter `no_such_plugin`"), "{err}");
    let err = evaluate(
        &options(&["builtin", "builtin"], dirs),
        &registry,
        work.path(),
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("given twice"), "{err}");
}
