//! The capture against the truth: decode the telegrams with the codec, deskew them by
//! frames.md (written out here, independently of the simulator), and check that every beam
//! lies on a true surface. Plus determinism and the range model's statistics.

use std::path::PathBuf;

use bedscan_pipeline::calibration::from_rows;
use bedscan_sim::scene::{
    BoxObject, CalibrationTarget, CsvEncoder, EncoderSpec, Mode, Object, RangeModel,
};
use bedscan_sim::world::World;
use bedscan_sim::{simulate, Scene, Simulation};
use nalgebra::{Matrix3, Vector3, Vector4};

fn load(name: &str) -> Scene {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../pipelines/scenes")
        .join(name);
    Scene::load(&path).unwrap_or_else(|e| panic!("{e}"))
}

/// The bay with the light truck plus the calibration target and a pillar: every kind of
/// surface (plane, boxes, tilted boards, wheels). A fast half-turn keeps it small.
fn busy_scene(mode: Mode, seconds: f64) -> Scene {
    let mut scene = load("bay-light-truck.yaml");
    let cal = load("bay-calibration.yaml");
    let target: CalibrationTarget = cal
        .objects
        .iter()
        .find_map(|o| {
            if let Object::CalibrationTarget(t) = o {
                Some(t.clone())
            } else {
                None
            }
        })
        .unwrap();
    scene.objects.push(Object::CalibrationTarget(target));
    scene.objects.push(Object::Box(BoxObject {
        centre_m: [6.0, 6.0, 1.5],
        size_m: [0.4, 0.4, 3.0],
        yaw_deg: 20.0,
        rssi: 90,
        label: 1,
    }));
    scene.sensor.mode = mode;
    if mode != Mode::Hz25Step025 {
        scene.sensor.scan_period_us = 0; // the bay's 40020 us is a 25 Hz period
    }
    scene.platform.rate_deg_s = 180.0 / seconds;
    scene.validate().unwrap();
    scene
}

/// Parses encoder.csv (`time_us,alpha_deg`).
fn parse_encoder(csv: &str) -> Vec<(f64, f64)> {
    let mut lines = csv.lines();
    assert_eq!(lines.next(), Some("time_us,alpha_deg"));
    lines
        .map(|l| {
            let (t, a) = l.split_once(',').unwrap();
            (
                t.parse::<i64>().unwrap() as f64 * 1e-6,
                a.parse::<f64>().unwrap(),
            )
        })
        .collect()
}

/// Linear interpolation, never extrapolation.
fn interpolate(samples: &[(f64, f64)], t: f64) -> Option<f64> {
    let k = samples.partition_point(|(ts, _)| *ts <= t);
    if k == 0 || k == samples.len() {
        return None;
    }
    let ((t0, a0), (t1, a1)) = (samples[k - 1], samples[k]);
    Some(a0 + (a1 - a0) * (t - t0) / (t1 - t0))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// A deskewed beam: its ray in W and the decoded range.
struct Beam {
    scan: usize,
    index: usize,
    origin_w: Vector3<f64>,
    dir_w: Vector3<f64>,
    range_m: f64,
}

/// frames.md, step by step, from the decoded telegrams and the encoder log only.
fn deskew(sim: &Simulation, r_m: f64, time_offset_s: f64) -> Vec<Beam> {
    let capture = bedscan_sick::decode_stream(&sim.capture).unwrap();
    assert_eq!(capture.stats.dropped, 0);
    let scans = &capture.scans;
    // f_scan from the telegrams' own (unwrapped) stamps: the median period.
    let period_s = median(
        scans
            .windows(2)
            .map(|w| (w[1].time_us - w[0].time_us) as f64 * 1e-6)
            .collect(),
    );
    let encoder = parse_encoder(sim.encoder_csv.as_ref().unwrap());
    let world_from_rotation = from_rows(&sim.truth.world_from_rotation);
    let rot = world_from_rotation.fixed_view::<3, 3>(0, 0).into_owned();
    let mut out = Vec::new();
    for (k, rec) in scans.iter().enumerate() {
        let dist = rec.scan.channel("DIST1").unwrap();
        let dt = dist.angle_step as f64 * 1e-4 / 360.0 * period_s;
        for i in 0..dist.data.len() {
            if dist.data[i] == 0 {
                continue;
            }
            let t = rec.time_us as f64 * 1e-6 + time_offset_s + i as f64 * dt;
            let alpha = interpolate(&encoder, t)
                .expect("the encoder log covers every beam")
                .to_radians();
            let theta = dist.angle_deg(i).to_radians();
            let rz = Matrix3::new(
                alpha.cos(),
                -alpha.sin(),
                0.0,
                alpha.sin(),
                alpha.cos(),
                0.0,
                0.0,
                0.0,
                1.0,
            );
            let d_l = Vector3::new(0.0, theta.cos(), theta.sin());
            // p_R = Rz(alpha) (range d_L + (r, 0, 0)); p_W = world_from_rotation p_R.
            let origin_r = rz * Vector3::new(r_m, 0.0, 0.0);
            let origin_w =
                (world_from_rotation * Vector4::new(origin_r.x, origin_r.y, origin_r.z, 1.0)).xyz();
            out.push(Beam {
                scan: k,
                index: i,
                origin_w,
                dir_w: rot * rz * d_l,
                range_m: dist.range_m(i),
            });
        }
    }
    out
}

fn check_beams_lie_on_true_surfaces(scene: &Scene) {
    let sim = simulate(scene).unwrap();
    let world = World::build(scene).unwrap();
    let scene_from_world = world.world_from_scene.try_inverse().unwrap();
    let beams = deskew(&sim, scene.sensor.r_m, scene.sensor.time_offset_s);
    let n = sim.beams.beams_per_scan;
    let in_range = sim
        .beams
        .true_range_m
        .iter()
        .filter(|r| r.is_finite() && **r <= scene.range.max_range_m)
        .count();
    assert_eq!(
        beams.len(),
        in_range,
        "noise-free: every surface within range echoes, nothing else"
    );
    assert!(beams.len() > 1000, "{}", beams.len());
    let mut worst_surface: f64 = 0.0;
    let mut worst_range: f64 = 0.0;
    let mut labels_seen = std::collections::BTreeSet::new();
    for b in &beams {
        let j = b.scan * n + b.index;
        let true_range = sim.beams.true_range_m[j];
        // The decoded value is the true range rounded to the telegram's 1 mm step.
        worst_range = worst_range.max((b.range_m - true_range).abs());
        // The deskewed ray, at the true range, is on a true surface (checked with signed
        // distances, not with the ray caster).
        let p_w = b.origin_w + b.dir_w * true_range;
        let p_s = (scene_from_world * Vector4::new(p_w.x, p_w.y, p_w.z, 1.0)).xyz();
        let on: Vec<_> = world
            .primitives
            .iter()
            .filter(|p| p.shape.signed_distance(&p_s).abs() < 1e-6)
            .collect();
        let nearest = world
            .primitives
            .iter()
            .map(|p| p.shape.signed_distance(&p_s).abs())
            .fold(f64::INFINITY, f64::min);
        worst_surface = worst_surface.max(nearest);
        assert!(
            !on.is_empty(),
            "scan {} beam {}: {nearest:.3e} m from every surface",
            b.scan,
            b.index
        );
        // The per-beam label is the class of a surface the point is on.
        let label = sim.beams.label[j];
        assert!(
            on.iter().any(|p| p.label == label),
            "scan {} beam {}: label {label}",
            b.scan,
            b.index
        );
        labels_seen.insert(label);
    }
    assert!(worst_surface < 1e-6, "{worst_surface:e}");
    assert!(worst_range <= 0.0005 + 1e-9, "{worst_range}");
    eprintln!("{} beams: worst distance to a surface {worst_surface:.2e} m, worst range rounding {worst_range:.2e} m, labels {labels_seen:?}", beams.len());
    // The sweep really saw the ground, the bed floor, all four walls, the cab and others.
    for l in [2u8, 64, 65, 66, 67, 68, 69, 1] {
        assert!(
            labels_seen.contains(&l),
            "label {l} never hit: {labels_seen:?}"
        );
    }
}

fn noise_free(mut scene: Scene) -> Scene {
    scene.range = RangeModel::noise_free();
    scene.platform.ripple = None;
    scene.platform.encoder = EncoderSpec {
        csv: Some(CsvEncoder {
            sample_rate_hz: 200.0,
            tick_deg: 0.0,
        }),
        telegram: None,
    };
    scene
}

#[test]
fn noise_free_capture_deskews_onto_the_true_surfaces_cola_a_1081_beams() {
    // The bay's stamps start near the u32 wrap and its period is 40020 us, not nominal.
    let mut scene = noise_free(busy_scene(Mode::Hz25Step025, 2.0));
    scene.sensor.dialect = bedscan_sim::scene::DialectName::ColaA;
    check_beams_lie_on_true_surfaces(&scene);
}

#[test]
fn noise_free_capture_deskews_onto_the_true_surfaces_cola_b_541_beams_with_time_offset() {
    let mut scene = noise_free(busy_scene(Mode::Hz50Step05, 2.0));
    scene.sensor.dialect = bedscan_sim::scene::DialectName::ColaB;
    scene.sensor.time_offset_s = 0.0021;
    check_beams_lie_on_true_surfaces(&scene);
}

#[test]
fn telegram_encoder_block_gives_alpha_by_frames_md_across_both_wraps() {
    // The bay scene: stamps and encoder ticks both wrap during the sweep.
    let mut scene = load("bay-light-truck.yaml");
    scene.platform.end_angle_deg = None;
    scene.platform.duration_s = Some(1.0);
    scene.sensor.first_stamp_us = u32::MAX - 300_000;
    // Start 2000 ticks below the u32 wrap (alpha starts at -90 deg = -36000 ticks).
    scene.platform.encoder.telegram.as_mut().unwrap().zero_ticks = (1i64 << 32) + 36_000 - 2_000;
    let enc = scene.platform.encoder.telegram.clone().unwrap();
    let sim = simulate(&scene).unwrap();
    assert!(sim.encoder_csv.is_none(), "the angle is in the telegrams");
    let capture = bedscan_sick::decode_stream(&sim.capture).unwrap();
    assert_eq!(capture.stats.time_wraps, 1);
    let n = sim.beams.beams_per_scan;
    let mut raw_ticks = Vec::new();
    for (k, rec) in capture.scans.iter().enumerate() {
        assert_eq!(rec.scan.encoders.len(), 1);
        raw_ticks.push(rec.scan.encoders[0].position);
        // Unwrap like the stamps: first raw value kept, then signed 32-bit steps.
        let ticks = raw_ticks
            .iter()
            .skip(1)
            .zip(&raw_ticks)
            .fold(raw_ticks[0] as i64, |acc, (b, a)| {
                acc + b.wrapping_sub(*a) as i32 as i64
            });
        let alpha =
            enc.sign as f64 * (ticks - enc.zero_ticks) as f64 * 360.0 / enc.ticks_per_rev as f64;
        // Beam 0 is measured at the stamp (time_offset 0): the true alpha is in the truth.
        let truth_alpha = sim.beams.alpha_deg[k * n];
        assert!(
            (alpha - truth_alpha).abs() <= 0.5 * 360.0 / enc.ticks_per_rev as f64 + 1e-9,
            "scan {k}: {alpha} vs {truth_alpha}"
        );
        assert_eq!(
            rec.time_us,
            scene.sensor.first_stamp_us as i64 + k as i64 * scene.sensor.period_us() as i64
        );
    }
    assert!(
        raw_ticks.windows(2).any(|w| w[1] < w[0]),
        "the tick counter wrapped"
    );
}

#[test]
fn same_seed_same_bytes_whatever_the_threads_other_seed_other_bytes() {
    let mut scene = load("bay-heavy-truck.yaml");
    scene.platform.end_angle_deg = None;
    scene.platform.duration_s = Some(0.3);
    let a = simulate(&scene).unwrap();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let b = pool.install(|| simulate(&scene).unwrap());
    assert_eq!(a.capture, b.capture);
    assert_eq!(a.truth, b.truth);
    scene.seed += 1;
    let c = simulate(&scene).unwrap();
    assert_ne!(a.capture, c.capture);
    assert_eq!(
        a.truth.bed, c.truth.bed,
        "the geometry does not depend on the seed"
    );
}

#[test]
fn range_model_statistics() {
    let mut scene = noise_free(busy_scene(Mode::Hz50Step05, 2.0));
    scene.range = RangeModel {
        sigma_m: 0.012,
        bias_m: 0.02,
        bias_slope_m_per_deg: 1e-4,
        dropout_fraction: 0.05,
        dust_fraction: 0.01,
        dust_range_m: [0.3, 1.0],
        ..RangeModel::default()
    };
    let sim = simulate(&scene).unwrap();
    let capture = bedscan_sick::decode_stream(&sim.capture).unwrap();
    let n = sim.beams.beams_per_scan;
    let (mut residuals, mut dropouts, mut dust, mut hits) = (Vec::new(), 0usize, 0usize, 0usize);
    for (k, rec) in capture.scans.iter().enumerate() {
        let dist = rec.scan.channel("DIST1").unwrap();
        let rssi = rec.scan.channel("RSSI1").unwrap();
        for i in 0..dist.data.len() {
            let j = k * n + i;
            let truth = sim.beams.true_range_m[j];
            if !(truth.is_finite() && truth < scene.range.max_range_m) {
                continue;
            }
            hits += 1;
            if dist.data[i] == 0 {
                dropouts += 1;
            } else if sim.beams.label[j] == bedscan_pipeline::labels::NOISE {
                dust += 1;
                assert!(dist.range_m(i) <= 1.0005 && dist.range_m(i) >= 0.2995);
                assert_eq!(rssi.data[i], scene.range.dust_rssi);
            } else {
                let bias = scene.range.bias_at(dist.angle_deg(i));
                residuals.push(dist.range_m(i) - truth - bias);
            }
        }
    }
    let m = residuals.len() as f64;
    let mean = residuals.iter().sum::<f64>() / m;
    let sd = (residuals.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / m).sqrt();
    eprintln!(
        "{hits} hits: residual mean {mean:.5} m, sd {sd:.5} m, dropouts {dropouts}, dust {dust}"
    );
    // 1 mm rounding adds 0.29 mm of spread; tolerances are several standard errors.
    assert!(mean.abs() < 0.0005, "bias removed exactly: mean {mean}");
    assert!((sd - 0.012).abs() < 0.0005, "sd {sd}");
    let dropout_share = dropouts as f64 / hits as f64;
    assert!((dropout_share - 0.05).abs() < 0.006, "{dropout_share}");
    assert!(dust > 0 && (dust as f64 / hits as f64) < 0.011, "{dust}");
    let no_echo = sim.beams.label.iter().filter(|l| **l == 0).count();
    assert_eq!(
        no_echo,
        sim.truth.counts.no_echo_dropout + sim.truth.counts.no_echo_out_of_range
    );
}
