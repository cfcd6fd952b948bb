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
use nalgebra::{Vector3, Vector4};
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

/// Largest mean distance of a patch of the wall from the plane fitted to all of it, and the
/// RMS distance. The wall is cut into 4 x 4 patches along its two in-plane axes; averaging
/// over a patch removes the range noise, so what is left is the shape of the surface.
fn wall_bend_and_rms(cloud: &bedscan_pipeline::PointCloud) -> (f64, f64) {
    let points: Vec<Vector3<f64>> = (0..cloud.len()).map(|i| cloud.point(i)).collect();
    let fit = bedscan_pipeline::geom::fit_plane(points.iter().copied()).unwrap();
    let (along, up) = (fit.eigenvectors[2], fit.eigenvectors[1]);
    let coord = |axis: &Vector3<f64>| {
        let v: Vec<f64> = points
            .iter()
            .map(|p| axis.dot(&(p - fit.centroid)))
            .collect();
        let (lo, hi) = v
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
                (a.min(x), b.max(x))
            });
        v.into_iter()
            .map(|x| (((x - lo) / (hi - lo) * 4.0) as usize).min(3))
            .collect::<Vec<_>>()
    };
    let (cell_u, cell_v) = (coord(&along), coord(&up));
    let mut sum = [[(0.0, 0usize); 4]; 4];
    for (i, p) in points.iter().enumerate() {
        let s = &mut sum[cell_u[i]][cell_v[i]];
        s.0 += fit.normal.dot(&(p - fit.centroid));
        s.1 += 1;
    }
    let bend = sum
        .iter()
        .flatten()
        .filter(|(_, n)| *n >= 100)
        .map(|(s, n)| (s / *n as f64).abs())
        .fold(0.0, f64::max);
    (bend, fit.rms())
}

#[test]
fn a_flat_wall_is_flat_with_deskew_and_bent_without() {
    use bedscan_sim::scene::{BoxObject, Mounting, Object, Platform, TelegramEncoder};
    // The scanner hangs 3 m up, 2 m from a 6 m wide, 5 m tall wall; the platform turns at
    // 45 deg/s, so it turns 1.8 deg during one 25 Hz scan and the beams of one scan that hit
    // the wall (from its foot to above the scanner, about 100 deg of the fan) differ in
    // alpha by 0.5 deg. The simulator's default range model: 12 mm noise, 1 mm steps.
    let scene = Scene::new(
        "flat-wall",
        Platform::sweep(45.0, -50.0, 50.0).with_encoder(EncoderSpec {
            csv: None,
            telegram: Some(TelegramEncoder {
                ticks_per_rev: 3_600_000,
                zero_ticks: 1_000_000,
                sign: 1,
            }),
        }),
        Mounting::hanging([0.0, 0.0, 3.0], 0.0, 0.0, 0.0),
    )
    .with_seed(11)
    .with_object(Object::Box(BoxObject {
        centre_m: [0.0, 2.1, 2.5],
        size_m: [6.0, 0.2, 5.0],
        yaw_deg: 0.0,
        rssi: 100,
        label: 1,
    }));
    assert_eq!(scene.range.sigma_m, 0.012, "the LMS1xx noise model");
    let sim = simulate(&scene).unwrap();
    let capture =
        bedscan_sick::decode_bytes(&sim.capture, &bedscan_sick::DecodeOptions::default()).unwrap();
    let decode: DecodeSickConfig = serde_json::from_value(json!({ "file": "-" })).unwrap();
    let (cloud_l, table, _) = DecodeSick::new(decode, &BuildContext::default())
        .unwrap()
        .build(&capture)
        .unwrap();
    let deskew: DeskewConfig = serde_json::from_value(json!({
        "ticks_per_rev": 3_600_000.0,
        "zero_ticks": 1_000_000,
        "r_m": sim.truth.sensor.r_m,
        // The last telegram has no later encoder sample: its beams are dropped.
        "max_drop_share": 0.05,
    }))
    .unwrap();
    let deskew = Deskew::new(deskew, &BuildContext::default()).unwrap();

    let (per_beam, _) = deskew.apply(&cloud_l, Some(&table)).unwrap();
    // Without deskew: every beam of a telegram gets the angle of the telegram's stamp.
    let scan = cloud_l.scan_index.as_ref().unwrap();
    let mut per_scan = cloud_l.clone();
    per_scan.time_s = Some(
        scan.iter()
            .map(|&k| table.scans[k as usize].time_s)
            .collect(),
    );
    let (per_scan, _) = deskew.apply(&per_scan, Some(&table)).unwrap();

    let (bend, rms) = wall_bend_and_rms(&per_beam);
    let (bend_without, rms_without) = wall_bend_and_rms(&per_scan);
    eprintln!(
        "{} wall points; deskewed: bend {:.2} mm, rms {:.2} mm; one angle per scan: bend {:.2} mm, rms {:.2} mm",
        per_beam.len(),
        bend * 1e3,
        rms * 1e3,
        bend_without * 1e3,
        rms_without * 1e3
    );
    assert!(per_beam.len() > 15_000, "{}", per_beam.len());
    // Flat within noise: the residuals are the range noise projected on the wall normal
    // (at most sigma), and no patch mean is off by more than a few of its standard errors
    // (about 1300 points of 10 mm noise per patch: 0.3 mm).
    assert!(rms <= 0.012, "rms {rms}");
    assert!(bend < 0.0015, "bend {bend}");
    // Without deskew the wall twists (beams later in a scan are placed at too small an
    // angle), far beyond the noise of a patch mean (measured: 5.7 mm against 0.6 mm).
    assert!(bend_without > 0.004, "bend without deskew {bend_without}");
    assert!(bend_without > 5.0 * bend);
}
