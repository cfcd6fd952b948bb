//! End to end with the real stages: `decode_sick` and `deskew` read what `write_dir` wrote,
//! and every deskewed point, mapped to W with truth.json's `world_from_rotation`, lies on the
//! true surface its beam hit. The decoded range is the true range rounded to 1 mm and the
//! cloud stores f32 coordinates, so the bound is 0.5 mm + f32 rounding (the exact, 1e-6 m
//! check of the ray itself is in tests/capture.rs).

use std::path::PathBuf;

use bedscan_pipeline::calibration::from_rows;
use bedscan_pipeline::{BuildContext, Input, RunContext, Stage};
use bedscan_sim::scene::{CsvEncoder, EncoderSpec, RangeModel};
use bedscan_sim::world::World;
use bedscan_sim::{simulate, Scene, Truth};
use bedscan_stages::decode_sick::{DecodeSick, DecodeSickConfig};
use bedscan_stages::deskew::{Deskew, DeskewConfig};
use nalgebra::Vector4;
use serde_json::json;

#[test]
fn decode_sick_and_deskew_put_every_point_on_its_true_surface() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../pipelines/scenes/paper-lab-foam-bed.yaml");
    let mut scene = Scene::load(&path).unwrap();
    scene.platform.end_angle_deg = None;
    scene.platform.duration_s = Some(1.0);
    scene.platform.rate_deg_s = 150.0;
    scene.range = RangeModel::noise_free();
    scene.platform.encoder = EncoderSpec {
        csv: Some(CsvEncoder {
            sample_rate_hz: 100.0,
            tick_deg: 0.0,
        }),
        telegram: None,
    };
    let sim = simulate(&scene).unwrap();
    let dir = tempfile::tempdir().unwrap();
    sim.write_dir(dir.path()).unwrap();
    let truth = Truth::load(&dir.path().join("truth.json")).unwrap();
    assert_eq!(truth, sim.truth, "truth.json round-trips");

    let decode: DecodeSickConfig =
        serde_json::from_value(json!({ "file": dir.path().join("capture.cola") })).unwrap();
    let decoded = DecodeSick::new(decode, &BuildContext::default())
        .unwrap()
        .run(&Input::default(), &RunContext::default())
        .unwrap();
    let deskew: DeskewConfig = serde_json::from_value(json!({
        "encoder_log": dir.path().join("encoder.csv"),
        "r_m": truth.sensor.r_m,
        "time_offset_s": truth.sensor.time_offset_s,
    }))
    .unwrap();
    let out = Deskew::new(deskew, &BuildContext::default())
        .unwrap()
        .run(&Input::single(decoded), &RunContext::default())
        .unwrap();
    let cloud = out.cloud.unwrap();
    assert_eq!(
        cloud.len(),
        sim.truth.counts.echoes,
        "every echo is deskewed, none dropped"
    );

    let world = World::build(&scene).unwrap();
    let world_from_rotation = from_rows(&truth.world_from_rotation);
    let scene_from_world = world.world_from_scene.try_inverse().unwrap();
    let (scans, beams) = (
        cloud.scan_index.as_ref().unwrap(),
        cloud.beam_index.as_ref().unwrap(),
    );
    let labels = std::fs::read(dir.path().join(&truth.beam_labels_file)).unwrap();
    assert_eq!(labels, sim.beams.label);
    let mut worst: f64 = 0.0;
    for i in 0..cloud.len() {
        let p_r = cloud.point(i);
        let p_w = world_from_rotation * Vector4::new(p_r.x, p_r.y, p_r.z, 1.0);
        let p_s = scene_from_world * p_w;
        let j = scans[i] as usize * sim.beams.beams_per_scan + beams[i] as usize;
        let object = sim.beams.object[j];
        assert_ne!(labels[j], 0, "an echo has a label");
        // Distance to the nearest solid of the object the beam hit.
        let d = world
            .primitives
            .iter()
            .filter(|p| p.object == object)
            .map(|p| p.shape.signed_distance(&p_s.xyz()).abs())
            .fold(f64::INFINITY, f64::min);
        worst = worst.max(d);
    }
    eprintln!(
        "{} points: worst distance to the true surface {worst:.2e} m",
        cloud.len()
    );
    assert!(worst < 0.0005 + 2e-5, "{worst}");
}
