//! The footprint model inside a whole sweep (docs/footprint.md): off by default and then the
//! same bytes as before; on, deterministic whatever the threads, equal to the thin beam on
//! open surfaces and different at the boards' edges.

use std::path::PathBuf;

use bedscan_sim::footprint::{BeamModel, Footprint};
use bedscan_sim::scene::RangeModel;
use bedscan_sim::{simulate, Scene};

/// The heavy truck, noise-free, a short sweep across the bed's middle.
fn heavy(beam: Option<BeamModel>) -> Scene {
    let path =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../pipelines/scenes/bay-heavy-truck.yaml");
    let mut scene = Scene::load(&path).unwrap();
    scene.platform.start_angle_deg = 0.0;
    scene.platform.end_angle_deg = None;
    scene.platform.duration_s = Some(0.4);
    scene.platform.ripple = None;
    scene.platform.encoder = bedscan_sim::scene::EncoderSpec::default();
    scene.sensor.mode = bedscan_sim::Mode::Hz50Step05;
    scene.sensor.scan_period_us = 0;
    scene.range = RangeModel::noise_free();
    if let Some(beam) = beam {
        scene.beam = beam;
    }
    scene
}

fn spot() -> BeamModel {
    BeamModel {
        footprint: Footprint::Spot,
        ..BeamModel::default()
    }
}

#[test]
fn an_explicit_thin_beam_gives_the_default_bytes() {
    let default = simulate(&heavy(None)).unwrap();
    let explicit = simulate(&heavy(Some(BeamModel::default()))).unwrap();
    assert_eq!(default.capture, explicit.capture);
    let yaml = heavy(None).to_yaml_string();
    assert!(
        yaml.contains("footprint: none"),
        "the scene says which beam it used"
    );
}

#[test]
fn the_spot_gives_the_same_bytes_whatever_the_threads() {
    let scene = heavy(Some(spot()));
    let a = simulate(&scene).unwrap();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let b = pool.install(|| simulate(&scene).unwrap());
    assert_eq!(a.capture, b.capture);
    assert_eq!(a.truth, b.truth);
}

#[test]
fn the_spot_agrees_with_the_thin_beam_on_open_surfaces_and_not_at_edges() {
    let thin = simulate(&heavy(None)).unwrap();
    let wide = simulate(&heavy(Some(spot()))).unwrap();
    // The same beams, same truth; only the reported ranges differ.
    assert_eq!(thin.beams.true_range_m.len(), wide.beams.true_range_m.len());
    let decode = |capture: &[u8]| -> Vec<f64> {
        let capture = bedscan_sick::decode_stream(capture).unwrap();
        capture
            .scans
            .iter()
            .flat_map(|rec| {
                let dist = rec.scan.channel("DIST1").unwrap();
                dist.data
                    .iter()
                    .map(|&v| v as f64 * 1e-3)
                    .collect::<Vec<_>>()
            })
            .collect()
    };
    let (a, b) = (decode(&thin.capture), decode(&wide.capture));
    assert_eq!(a.len(), b.len());
    let both: Vec<(f64, f64)> = a
        .iter()
        .zip(&b)
        .filter(|(x, y)| **x > 0.0 && **y > 0.0)
        .map(|(x, y)| (*x, *y))
        .collect();
    let same = both.iter().filter(|(x, y)| (x - y).abs() <= 0.002).count();
    let far = both.iter().filter(|(x, y)| (x - y).abs() > 0.05).count();
    // Most of the bay is open floor, ground and board faces; edges are a small share, but
    // every board's top and every corner of the bed (floor meeting a wall, the spot on
    // both) adds some: here about 10 % of the beams change by more than 2 mm, and 1 % (the
    // boards' tops in front of the ground beyond: 2.5 m) by more than 5 cm.
    assert!(
        same as f64 > 0.85 * both.len() as f64,
        "{same} of {}",
        both.len()
    );
    assert!(far > 20, "only {far} beams changed by more than 5 cm");
}
