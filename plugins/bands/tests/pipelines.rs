//! Whole pipelines through the engine with each shipped plugin: `pipelines/compare-segmenters.yaml`
//! (segment_bed and bands side by side, both measured) and a truck pipeline whose segmenter
//! is the C example, on the simulated lab foam bed model.

use std::path::{Path, PathBuf};

use bedscan_pipeline::measurement::Measurement;
use bedscan_sim::{simulate, Scene, Truth};
use nalgebra::Vector3;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Simulates the lab foam bed scene into `dir`; returns its truth and the `--set`s that point
/// a pipeline at the recording (true calibration, range bias corrected as calibration would).
fn foam_recording(dir: &Path) -> (Truth, Vec<String>) {
    let scene = Scene::load(&repo().join("pipelines/scenes/paper-lab-foam-bed.yaml")).unwrap();
    let sim = simulate(&scene).unwrap();
    sim.write_dir(dir).unwrap();
    let t = sim.truth.clone();
    let w = &t.world_from_rotation;
    let sets = vec![
        format!("capture={}", dir.join("capture.cola").display()),
        format!("encoder={}", dir.join("encoder.csv").display()),
        format!("r_m={}", t.sensor.r_m),
        format!("time_offset_s={}", t.sensor.time_offset_s),
        format!("range_offset_m={}", t.sensor.range_bias_m),
        format!("world_from_rotation={}", serde_json::to_string(w).unwrap()),
        format!("sensor_position=[{}, {}, {}]", w[0][3], w[1][3], w[2][3]),
        "calibration=".into(), // the matrix above instead of a calibration file
    ];
    (t, sets)
}

/// Twice the README's worst errors ("Accuracy", `evaluate --count 20`, seeds 1-3) of corner
/// A, length, width, height (mm) and omega (deg): the built-in segmenter's with
/// `--calibration truth` (as here), and the `bands` rows. The C example is held to the
/// built-in's.
const BUILTIN_BOUND: [f64; 5] = [3.8, 4.2, 2.2, 3.4, 0.046];
const BANDS_BOUND: [f64; 5] = [6.4, 4.4, 4.2, 3.4, 0.052];

fn assert_within(name: &str, errors: [f64; 5], bound: [f64; 5]) {
    for (k, figure) in ["A", "length", "width", "height", "omega"]
        .iter()
        .enumerate()
    {
        assert!(
            errors[k] <= bound[k],
            "{name} {figure}: error {} (bound {}); all: {errors:?}",
            errors[k],
            bound[k]
        );
    }
}

/// Errors against the truth: corner A (mm, 3-D), length, width, height (mm), omega (deg).
fn errors(m: &Measurement, truth: &Truth) -> [f64; 5] {
    let t = &truth.bed.as_ref().unwrap().figures;
    let f = &m.figures;
    let d = |a: [f64; 3], b: [f64; 3]| (Vector3::from(a) - Vector3::from(b)).norm();
    [
        d(f.a_mm, t.a_mm),
        (f.length_mm - t.length_mm).abs(),
        (f.width_mm - t.width_mm).abs(),
        (f.height_mm - t.height_mm).abs(),
        (f.omega_deg - t.omega_deg).abs(),
    ]
}

#[test]
fn compare_segmenters_runs_both_branches_and_reports_both_measurements() {
    let dir = tempfile::tempdir().unwrap();
    let (truth, mut sets) = foam_recording(dir.path());
    let bands = bedscan_plugin::testing::workspace_cdylib("bedscan_bands").unwrap();
    sets.push("plugin=".into());
    sets.push(format!("plugin_path={}", bands.display()));
    // A test binary has no plugin worker (the `bedscan` command is its own): in process.
    sets.push("segment_plugin.isolation=in_process".into());
    let out = dir.path().join("out");
    let registry = bedscan_stages::builtin_registry();
    let result = bedscan_pipeline::run_file(
        &repo().join("pipelines/compare-segmenters.yaml"),
        &registry,
        &sets,
        Some(&out),
    )
    .unwrap();
    for (id, bound) in [
        ("measure_builtin", BUILTIN_BOUND),
        ("measure_plugin", BANDS_BOUND),
    ] {
        let m = result.outputs[id].measurement.as_ref().unwrap();
        let e = errors(m, &truth);
        eprintln!("{id}: A, length, width, height (mm), omega (deg): {e:.3?}");
        assert_within(id, e, bound);
    }
    // Both branches read the same cloud and the plugin's labels reached bed_corners.
    let labelled = result.outputs["segment_plugin"].cloud.as_ref().unwrap();
    let world = result.outputs["world"].cloud.as_ref().unwrap();
    assert!(
        std::sync::Arc::ptr_eq(&labelled.x, &world.x),
        "the plugin branch copied the coordinates"
    );
    assert_eq!(result.outputs["segment_plugin"].summary["plugin"], "bands");
    assert!(out.join("report.json").is_file());
}

#[test]
fn a_truck_pipeline_runs_with_the_c_plugin() {
    let dir = tempfile::tempdir().unwrap();
    let (truth, sets) = foam_recording(dir.path());
    // This pipeline takes the matrix only: it has no `calibration` param to empty.
    let sets: Vec<String> = sets
        .into_iter()
        .filter(|s| !s.starts_with("calibration="))
        .collect();
    let plugin = bedscan_plugin::testing::build_c_plugin(
        &repo().join("plugins/c-example/box_rule.c"),
        "box_rule",
        &[],
        dir.path(),
    )
    .unwrap();
    // The rule needs the expected bed box: here the true corners' bounding box, as a bay
    // operator would enter it for a fixed parking spot.
    let bed = &truth.bed.as_ref().unwrap().figures;
    let corners = [bed.a_mm, bed.b_mm, bed.c_mm, bed.d_mm];
    let lo = |k: usize| corners.iter().map(|c| c[k]).fold(f64::INFINITY, f64::min) / 1000.0;
    let hi = |k: usize| {
        corners
            .iter()
            .map(|c| c[k])
            .fold(f64::NEG_INFINITY, f64::max)
            / 1000.0
    };
    let top = lo(2) + truth.bed.as_ref().unwrap().figures.height_mm / 1000.0;
    let pipeline = format!(
        r#"
name: foam-with-box-rule
description: The lab foam bed measured with the C example segmenter.
params:
  capture: ""
  encoder: ""
  r_m: 0.0168
  time_offset_s: 0.0
  range_offset_m: 0.0
  world_from_rotation: null
  sensor_position: null
stages:
  decode: {{ type: decode_sick, file: "${{capture}}" }}
  deskew:
    type: deskew
    inputs: [decode]
    encoder_log: ${{encoder}}
    r_m: ${{r_m}}
    time_offset_s: ${{time_offset_s}}
    range_offset_m: ${{range_offset_m}}
  world: {{ type: transform, inputs: [deskew], world_from_rotation: "${{world_from_rotation}}" }}
  segment:
    type: plugin
    inputs: [world]
    path: {path}
    isolation: in_process
    bed_min: [{x0}, {y0}, {z0}]
    bed_max: [{x1}, {y1}, {z1}]
    cab_toward: "-y"
    tolerance_m: 0.04
  measure:
    type: bed_corners
    inputs: [segment]
    sensor_position: "${{sensor_position}}"
    length_mm: [1900, 2100]
    width_mm: [1700, 1900]
    height_mm: [450, 550]
    repark_omega_deg: 1.0
"#,
        path = plugin.display(),
        x0 = lo(0),
        y0 = lo(1),
        z0 = lo(2),
        x1 = hi(0),
        y1 = hi(1),
        z1 = top,
    );
    let file = dir.path().join("foam-box-rule.yaml");
    std::fs::write(&file, pipeline).unwrap();
    let registry = bedscan_stages::builtin_registry();
    let result = bedscan_pipeline::run_file(&file, &registry, &sets, None).unwrap();
    assert_eq!(result.outputs["segment"].summary["plugin"], "box_rule");
    let m = result.outputs["measure"].measurement.as_ref().unwrap();
    let e = errors(m, &truth);
    eprintln!("box_rule: A, length, width, height (mm), omega (deg): {e:.3?}");
    assert_within("box_rule", e, BUILTIN_BOUND);
}

#[test]
fn a_segment_bed_stage_becomes_the_plugin_with_two_sets() {
    let bands = bedscan_plugin::testing::workspace_cdylib("bedscan_bands").unwrap();
    let sets = vec![
        "segment_builtin.type=plugin".to_string(),
        "ticks_per_rev=144000".into(),
        "world_from_rotation=[[1,0,0,0],[0,1,0,0],[0,0,1,3],[0,0,0,1]]".into(),
        "sensor_position=[0, 0, 3]".into(),
        "calibration=".into(),
        format!("segment_builtin.path={}", bands.display()),
        "segment_builtin.isolation=in_process".into(),
        "segment_plugin.isolation=in_process".into(),
        "plugin=".into(),
        format!("plugin_path={}", bands.display()),
    ];
    let registry = bedscan_stages::builtin_registry();
    let pipeline = bedscan_pipeline::config::Pipeline::load(
        &repo().join("pipelines/compare-segmenters.yaml"),
        &sets,
    )
    .unwrap();
    // Validation builds every stage: the plugin is loaded and its create dry-run on the
    // options written for segment_bed.
    pipeline.validate(&registry).unwrap();
    let spec = pipeline.stage("segment_builtin").unwrap();
    assert_eq!(spec.type_name, "plugin");
}
