//! One sweep: beam timing and platform motion exactly as frames.md states them, ray casting
//! in parallel over telegrams, the range model, telegram encoding and the truth.
//!
//! Beam i of telegram k: SICK angle theta_i = start + i * step; time
//! t = stamp_k + time_offset + i * dt with dt = (step / 360 deg) * scan period; platform angle
//! alpha(t); optical centre Rz(alpha) (r, 0, 0) and direction Rz(alpha) (0, cos theta, sin theta)
//! in R; both mapped into the scene by the mounting.

use std::path::Path;

use bedscan_pipeline::atomic::write_bytes_atomic;
use bedscan_pipeline::calibration::to_rows;
use bedscan_pipeline::labels;
use bedscan_pipeline::measurement::BedFigures;
use bedscan_sick::{Channel, Encoder, ScanData};
use nalgebra::{Matrix3, Matrix4, Vector3, Vector4};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use rayon::prelude::*;

use crate::error::SimError;
use crate::footprint::Spot;
use crate::scene::{Object, RssiChannel, Scene, TelegramEncoder};
use crate::truth::{
    BedTruth, Counts, EncoderTruth, PlaneTruth, PlatformTruth, SensorTruth, TargetTruth, Truth,
};
use crate::world::{Plane, World};

/// The per-beam label file [`Simulation::write_dir`] writes (see [`Truth::beam_labels_file`]).
pub const BEAM_LABELS_FILE: &str = "beam_labels.u8";

/// Per-beam truth, telegram-major (`index = telegram * beams_per_scan + beam`).
#[derive(Clone, Debug, Default)]
pub struct BeamTruth {
    pub beams_per_scan: usize,
    /// Distance from the optical centre to the first surface along the beam, metres (NaN:
    /// nothing is hit). Dust and dropouts do not change it.
    pub true_range_m: Vec<f64>,
    /// Label of the echo: the surface's class, [`labels::NOISE`] for dust, 0 for no echo.
    pub label: Vec<u8>,
    /// Scene object index of the surface hit (u16::MAX: none).
    pub object: Vec<u16>,
    /// True platform angle at the beam's time, degrees.
    pub alpha_deg: Vec<f64>,
    /// Beam time on the unwrapped time line, seconds.
    pub time_s: Vec<f64>,
}

/// A simulated recording, in memory.
#[derive(Clone, Debug)]
pub struct Simulation {
    /// The telegrams, back to back, as the scanner streams them.
    pub capture: Vec<u8>,
    /// encoder.csv (`time_us,alpha_deg`), unless the angle is in the telegrams.
    pub encoder_csv: Option<String>,
    pub truth: Truth,
    pub beams: BeamTruth,
    /// The scene, as simulated (YAML).
    pub scene_yaml: String,
}

/// The platform's true motion.
#[derive(Clone, Copy, Debug)]
pub struct Motion {
    /// The first stamp, seconds on the unwrapped line.
    pub t0_s: f64,
    pub start_deg: f64,
    pub rate_deg_s: f64,
    pub ripple_amplitude_deg_s: f64,
    pub ripple_period_s: f64,
    pub ripple_phase_rad: f64,
}

impl Motion {
    pub fn new(scene: &Scene) -> Motion {
        let p = &scene.platform;
        let (a, per, ph) = p.ripple.as_ref().map_or((0.0, 1.0, 0.0), |r| {
            (r.amplitude_deg_s, r.period_s, r.phase_deg.to_radians())
        });
        Motion {
            t0_s: scene.sensor.first_stamp_us as f64 * 1e-6,
            start_deg: p.start_angle_deg,
            rate_deg_s: p.rate_deg_s,
            ripple_amplitude_deg_s: a,
            ripple_period_s: per,
            ripple_phase_rad: ph,
        }
    }

    /// alpha(t), degrees: the integral of the rate from t0.
    #[inline]
    pub fn alpha_deg(&self, t_s: f64) -> f64 {
        let tau = t_s - self.t0_s;
        let mut alpha = self.start_deg + self.rate_deg_s * tau;
        if self.ripple_amplitude_deg_s != 0.0 {
            let w = std::f64::consts::TAU / self.ripple_period_s;
            alpha += self.ripple_amplitude_deg_s / w
                * (self.ripple_phase_rad.cos() - (w * tau + self.ripple_phase_rad).cos());
        }
        alpha
    }
}

/// Unwrapped encoder ticks at platform angle `alpha_deg` (inverse of frames.md's formula).
pub fn ticks_at(enc: &TelegramEncoder, alpha_deg: f64) -> i64 {
    enc.zero_ticks + enc.sign as i64 * (alpha_deg * enc.ticks_per_rev as f64 / 360.0).round() as i64
}

/// The fixed per-scene quantities every scan needs.
struct Setup<'a> {
    scene: &'a Scene,
    world: World,
    motion: Motion,
    rot: Matrix3<f64>,
    trans: Vector3<f64>,
    cos_sin_theta: Vec<(f64, f64)>,
    theta_deg: Vec<f64>,
    period_us: u64,
    dt_s: f64,
    /// The beam's spot (`None`: the thin beam).
    spot: Option<Spot>,
}

/// What one telegram produced.
struct ScanOut {
    bytes: Vec<u8>,
    true_range_m: Vec<f64>,
    label: Vec<u8>,
    object: Vec<u16>,
    alpha_deg: Vec<f64>,
    time_s: Vec<f64>,
    counts: Counts,
}

/// Simulates the scene's sweep. Deterministic: the same scene and seed give the same bytes
/// whatever the thread count (each telegram draws from its own ChaCha stream).
pub fn simulate(scene: &Scene) -> Result<Simulation, SimError> {
    scene.validate()?;
    let world = World::build(scene)?;
    let mode = scene.sensor.mode;
    let n_beams = mode.beams();
    let period_us = scene.sensor.period_us() as u64;
    let step_deg = mode.step_1e4deg() as f64 * 1e-4;
    let theta_deg: Vec<f64> = (0..n_beams)
        .map(|i| (mode.start_1e4deg() as f64 + i as f64 * mode.step_1e4deg() as f64) * 1e-4)
        .collect();
    let mount = world.scene_from_rotation;
    let setup = Setup {
        scene,
        motion: Motion::new(scene),
        rot: mount.fixed_view::<3, 3>(0, 0).into_owned(),
        trans: mount.fixed_view::<3, 1>(0, 3).into_owned(),
        cos_sin_theta: theta_deg
            .iter()
            .map(|t| (t.to_radians().cos(), t.to_radians().sin()))
            .collect(),
        theta_deg,
        period_us,
        dt_s: step_deg / 360.0 * period_us as f64 * 1e-6,
        spot: Spot::new(&scene.beam),
        world,
    };
    let duration = scene.duration_s();
    let n_scans = ((duration * 1e6 / period_us as f64).ceil() as usize).max(1);

    let scans: Vec<ScanOut> = (0..n_scans)
        .into_par_iter()
        .map(|k| simulate_scan(&setup, k))
        .collect::<Result<_, _>>()?;

    let mut capture = Vec::with_capacity(scans.iter().map(|s| s.bytes.len()).sum());
    let total = n_scans * n_beams;
    let mut beams = BeamTruth {
        beams_per_scan: n_beams,
        true_range_m: Vec::with_capacity(total),
        label: Vec::with_capacity(total),
        object: Vec::with_capacity(total),
        alpha_deg: Vec::with_capacity(total),
        time_s: Vec::with_capacity(total),
    };
    let mut counts = Counts {
        telegrams: n_scans,
        ..Counts::default()
    };
    for s in scans {
        capture.extend_from_slice(&s.bytes);
        beams.true_range_m.extend_from_slice(&s.true_range_m);
        beams.label.extend_from_slice(&s.label);
        beams.object.extend_from_slice(&s.object);
        beams.alpha_deg.extend_from_slice(&s.alpha_deg);
        beams.time_s.extend_from_slice(&s.time_s);
        counts.beams += s.counts.beams;
        counts.echoes += s.counts.echoes;
        counts.no_echo_out_of_range += s.counts.no_echo_out_of_range;
        counts.no_echo_dropout += s.counts.no_echo_dropout;
        counts.no_echo_weak += s.counts.no_echo_weak;
        counts.dust += s.counts.dust;
        for (k, v) in s.counts.by_label {
            *counts.by_label.entry(k).or_default() += v;
        }
    }
    let last_beam_s = beams.time_s.last().copied().unwrap_or(setup.motion.t0_s);
    let encoder_csv = scene
        .platform
        .encoder
        .csv
        .as_ref()
        .map(|c| encoder_log(&setup, c, last_beam_s));
    let truth = truth(&setup, counts, n_scans, last_beam_s)?;
    Ok(Simulation {
        capture,
        encoder_csv,
        truth,
        beams,
        scene_yaml: scene.to_yaml_string(),
    })
}

fn simulate_scan(s: &Setup, k: usize) -> Result<ScanOut, SimError> {
    let scene = s.scene;
    let range = &scene.range;
    let n = s.cos_sin_theta.len();
    let stamp_us = scene.sensor.first_stamp_us as u64 + k as u64 * s.period_us;
    let stamp_s = stamp_us as f64 * 1e-6;
    let r = scene.sensor.r_m;
    let mut rng = ChaCha8Rng::seed_from_u64(scene.seed);
    rng.set_stream(k as u64);
    let mut out = ScanOut {
        bytes: Vec::new(),
        true_range_m: Vec::with_capacity(n),
        label: Vec::with_capacity(n),
        object: Vec::with_capacity(n),
        alpha_deg: Vec::with_capacity(n),
        time_s: Vec::with_capacity(n),
        counts: Counts {
            beams: n,
            ..Counts::default()
        },
    };
    let mut dist = Vec::with_capacity(n);
    let mut rssi = Vec::with_capacity(n);
    let mut sub_hits = Vec::new();
    for i in 0..n {
        let t = stamp_s + scene.sensor.time_offset_s + i as f64 * s.dt_s;
        let alpha = s.motion.alpha_deg(t);
        let (sa, ca) = alpha.to_radians().sin_cos();
        let (ct, st) = s.cos_sin_theta[i];
        let origin = s.rot * Vector3::new(r * ca, r * sa, 0.0) + s.trans;
        let dir = s.rot * Vector3::new(-sa * ct, ca * ct, st);
        // Four draws per beam whatever happens, so one beam's fate never shifts another's.
        let u_drop: f64 = rng.random();
        let u_dust: f64 = rng.random();
        let u_dust_range: f64 = rng.random();
        let gauss: f64 = rng.sample(StandardNormal);
        let hit = s.world.cast(&origin, &dir);
        let true_range = hit.map_or(f64::NAN, |(d, _)| d);
        // What the scanner detects: the nearest surface for a thin beam; with a spot, the
        // first echo of its sub-rays strong enough to trigger (the spot's scan-plane normal
        // is the platform's radial direction, perpendicular to every beam).
        let echo = match &s.spot {
            None => hit,
            Some(spot) => {
                let across = s.rot * Vector3::new(ca, sa, 0.0);
                spot.echo(&s.world, &origin, &dir, &across, &mut sub_hits)
            }
        };
        let (mut raw, mut value, mut label, mut object) = (0u16, 0u16, 0u8, u16::MAX);
        if u_drop < range.dropout_fraction {
            out.counts.no_echo_dropout += 1;
        } else {
            let dust_range = range.dust_range_m[0]
                + u_dust_range * (range.dust_range_m[1] - range.dust_range_m[0]);
            // Dust only shows when it is in front of the surface (or nothing is hit).
            let dust_in_front = true_range.is_nan() || dust_range < true_range;
            if u_dust < range.dust_fraction && dust_in_front {
                raw = quantise_mm(dust_range);
                value = range.dust_rssi;
                label = labels::NOISE;
                out.counts.dust += 1;
            } else if let Some((d, p)) =
                echo.filter(|(d, _)| *d <= range.max_range_m && *d >= range.min_range_m)
            {
                let measured = d + range.bias_at(s.theta_deg[i]) + range.sigma_m * gauss;
                raw = quantise_mm(measured);
                let prim = &s.world.primitives[p];
                value = prim.rssi;
                label = prim.label;
                object = prim.object;
                *out.counts
                    .by_label
                    .entry(labels::name(label).unwrap_or("other").to_string())
                    .or_default() += 1;
            } else if echo.is_none() && hit.is_some() {
                out.counts.no_echo_weak += 1;
            } else {
                out.counts.no_echo_out_of_range += 1;
            }
        }
        if raw != 0 {
            out.counts.echoes += 1;
        }
        if label == labels::NOISE {
            object = u16::MAX;
        }
        dist.push(raw);
        rssi.push(value);
        out.true_range_m.push(true_range);
        out.label.push(label);
        out.object.push(object);
        out.alpha_deg.push(alpha);
        out.time_s.push(t);
    }
    out.bytes = bedscan_sick::encode_scan(
        &telegram(s, k, stamp_us, dist, rssi),
        scene.sensor.dialect.dialect(),
    )
    .map_err(|e| SimError::invalid("sensor", format!("telegram {k} cannot be encoded: {e}")))?;
    Ok(out)
}

/// Range in metres to a raw 1 mm telegram value (scale factor 1): never 0, which means "no
/// echo", and never beyond the u16 range.
fn quantise_mm(range_m: f64) -> u16 {
    (range_m * 1000.0).round().clamp(1.0, u16::MAX as f64) as u16
}

fn telegram(s: &Setup, k: usize, stamp_us: u64, dist: Vec<u16>, rssi: Vec<u16>) -> ScanData {
    let sensor = &s.scene.sensor;
    let mode = sensor.mode;
    let channel = |name: &str, data: Vec<u16>| Channel {
        name: name.to_string(),
        scale_factor: 1.0,
        scale_offset: 0.0,
        start_angle: mode.start_1e4deg(),
        angle_step: mode.step_1e4deg(),
        data,
    };
    let raw_stamp = stamp_us as u32; // the device's u32 counter wraps
                                     // The scanner sends a scan once its 270 deg are measured.
    let sweep_us = (s.cos_sin_theta.len() as f64 * s.dt_s * 1e6).round() as u32;
    let encoders = s
        .scene
        .platform
        .encoder
        .telegram
        .as_ref()
        .map(|enc| {
            let alpha = s.motion.alpha_deg(stamp_us as f64 * 1e-6);
            vec![Encoder {
                position: ticks_at(enc, alpha) as u32,
                speed: 0,
            }]
        })
        .unwrap_or_default();
    let mut channels_16bit = vec![channel("DIST1", dist)];
    let mut channels_8bit = Vec::new();
    match sensor.rssi_channel {
        RssiChannel::None => {}
        RssiChannel::Bits16 => channels_16bit.push(channel("RSSI1", rssi)),
        RssiChannel::Bits8 => channels_8bit.push(channel(
            "RSSI1",
            rssi.into_iter().map(|v| v.min(255)).collect(),
        )),
    }
    let counter = sensor.first_scan_counter.wrapping_add(k as u16);
    ScanData {
        serial_number: sensor.serial_number,
        telegram_counter: counter,
        scan_counter: counter,
        time_since_startup_us: raw_stamp,
        time_of_transmission_us: raw_stamp.wrapping_add(sweep_us + 1000),
        scan_frequency: (mode.scan_frequency_hz() * 100.0).round() as u32,
        measurement_frequency: (mode.measurement_frequency_hz() / 100.0).round() as u32,
        encoders,
        channels_16bit,
        channels_8bit,
        ..ScanData::lms1xx_template()
    }
}

/// encoder.csv: samples on an integer-microsecond grid covering every beam (one sample
/// beyond each end, so deskew never needs to extrapolate).
fn encoder_log(s: &Setup, c: &crate::scene::CsvEncoder, last_beam_s: f64) -> String {
    let step_us = ((1e6 / c.sample_rate_hz).round() as i64).max(1);
    let first_beam_us =
        s.scene.sensor.first_stamp_us as i64 + (s.scene.sensor.time_offset_s * 1e6).floor() as i64;
    let start = (first_beam_us - step_us).max(0);
    let end = (last_beam_s * 1e6).ceil() as i64 + step_us;
    let mut out = String::with_capacity(((end - start) / step_us) as usize * 24 + 32);
    out.push_str("time_us,alpha_deg\n");
    let mut t = start;
    while t <= end {
        let mut alpha = s.motion.alpha_deg(t as f64 * 1e-6);
        if c.tick_deg > 0.0 {
            alpha = (alpha / c.tick_deg).round() * c.tick_deg;
        }
        // 1e-9 deg is 1e-10 m at 6 m: far below the 1e-6 m the tests demand.
        out.push_str(&format!("{t},{alpha:.9}\n"));
        t += step_us;
    }
    out
}

fn rigid_inverse(m: &Matrix4<f64>) -> Matrix4<f64> {
    let rt = m.fixed_view::<3, 3>(0, 0).transpose();
    let t = -(rt * m.fixed_view::<3, 1>(0, 3));
    let mut inv = Matrix4::identity();
    inv.fixed_view_mut::<3, 3>(0, 0).copy_from(&rt);
    inv.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
    inv
}

/// A plane `n . p = d` in frame A, given `b_from_a`, written in frame B.
fn transform_plane(plane: &Plane, b_from_a: &Matrix4<f64>) -> PlaneTruth {
    let rot = b_from_a.fixed_view::<3, 3>(0, 0);
    let t = b_from_a.fixed_view::<3, 1>(0, 3);
    let n = rot * plane.normal;
    PlaneTruth {
        normal: [n.x, n.y, n.z],
        offset_m: plane.offset + n.dot(&t),
    }
}

fn truth(s: &Setup, counts: Counts, n_scans: usize, last_beam_s: f64) -> Result<Truth, SimError> {
    let scene = s.scene;
    let sensor = &scene.sensor;
    let mode = sensor.mode;
    let world_from_rotation = s.world.world_from_rotation();
    let rotation_from_world = rigid_inverse(&world_from_rotation);
    let world_from_scene = s.world.world_from_scene;
    let rotation_from_scene = rigid_inverse(&s.world.scene_from_rotation);
    let calibration_target = s.world.calibration_planes.map(|planes| {
        let o2 = rotation_from_world * Vector4::new(0.0, 0.0, 0.0, 1.0);
        TargetTruth {
            planes_r: planes.map(|p| transform_plane(&p, &rotation_from_scene)),
            planes_w: planes.map(|p| transform_plane(&p, &world_from_scene)),
            origin_r_m: [o2.x, o2.y, o2.z],
            board_angle_deg: planes[1]
                .normal
                .dot(&planes[2].normal)
                .abs()
                .acos()
                .to_degrees(),
        }
    });
    let mut beds = Vec::new();
    for (k, object) in scene.objects.iter().enumerate() {
        if let Object::Truck(t) = object {
            let geom = t.bed_geometry();
            let to_w = |p: &Vector3<f64>| (world_from_scene * p.push(1.0)).xyz();
            let [a, b, c, d] = geom.corners.map(|p| to_w(&p));
            let rot = world_from_scene.fixed_view::<3, 3>(0, 0);
            let forward = rot * geom.forward;
            let mut heights = geom.wall_heights_m.map(|h| h * 1000.0);
            let figures = BedFigures {
                a_mm: mm(&a),
                b_mm: mm(&b),
                c_mm: mm(&c),
                d_mm: mm(&d),
                length_mm: ((b - a).norm() + (c - d).norm()) * 500.0,
                width_mm: ((d - a).norm() + (c - b).norm()) * 500.0,
                height_mm: median4(&mut heights),
                omega_deg: omega_deg(&(b - a)),
            };
            beds.push(BedTruth {
                figures,
                truck_kind: serde_json::to_value(t.kind)
                    .ok()
                    .and_then(|v| v.as_str().map(str::to_string))
                    .unwrap_or_default(),
                wall_heights_mm: geom.wall_heights_m.map(|h| h * 1000.0),
                forward_w: [forward.x, forward.y, forward.z],
                object: k,
            });
        }
    }
    let mut beds = beds.into_iter();
    let enc = &scene.platform.encoder;
    let encoder = match (&enc.csv, &enc.telegram) {
        (Some(c), _) => EncoderTruth {
            source: "csv".into(),
            file: Some("encoder.csv".into()),
            sample_rate_hz: Some(c.sample_rate_hz),
            tick_deg: Some(c.tick_deg),
            ticks_per_rev: None,
            zero_ticks: None,
            sign: None,
        },
        (None, Some(t)) => EncoderTruth {
            source: "telegram".into(),
            file: None,
            sample_rate_hz: None,
            tick_deg: None,
            ticks_per_rev: Some(t.ticks_per_rev),
            zero_ticks: Some(t.zero_ticks),
            sign: Some(t.sign),
        },
        (None, None) => return Err(SimError::invalid("platform.encoder", "no encoder")),
    };
    Ok(Truth {
        scene: scene.name.clone(),
        seed: scene.seed,
        world_from_rotation: to_rows(&world_from_rotation),
        rotation_from_world: to_rows(&rotation_from_world),
        sensor: SensorTruth {
            mode: mode.name().to_string(),
            beams: mode.beams(),
            start_angle_deg: mode.start_1e4deg() as f64 * 1e-4,
            step_deg: mode.step_1e4deg() as f64 * 1e-4,
            scan_frequency_hz: 1e6 / s.period_us as f64,
            scan_period_us: s.period_us as u32,
            measurement_frequency_hz: mode.measurement_frequency_hz(),
            dialect: serde_json::to_value(sensor.dialect)
                .ok()
                .and_then(|v| v.as_str().map(str::to_string))
                .unwrap_or_default(),
            r_m: sensor.r_m,
            time_offset_s: sensor.time_offset_s,
            first_stamp_us: sensor.first_stamp_us,
            last_stamp_us: sensor.first_stamp_us as u64 + (n_scans as u64 - 1) * s.period_us,
            range_bias_m: scene.range.bias_m,
            range_bias_slope_m_per_deg: scene.range.bias_slope_m_per_deg,
            range_sigma_m: scene.range.sigma_m,
        },
        encoder,
        platform: PlatformTruth {
            rate_deg_s: scene.platform.rate_deg_s,
            start_angle_deg: scene.platform.start_angle_deg,
            end_angle_deg: s.motion.alpha_deg(last_beam_s),
            duration_s: last_beam_s - s.motion.t0_s,
            ripple_amplitude_deg_s: s.motion.ripple_amplitude_deg_s,
        },
        counts,
        calibration_target,
        bed: beds.next(),
        other_beds: beds.collect(),
        beam_labels_file: BEAM_LABELS_FILE.to_string(),
    })
}

fn mm(p: &Vector3<f64>) -> [f64; 3] {
    [p.x * 1000.0, p.y * 1000.0, p.z * 1000.0]
}

fn median4(v: &mut [f64; 4]) -> f64 {
    v.sort_by(f64::total_cmp);
    (v[1] + v[2]) / 2.0
}

/// frames.md omega: the signed angle, counter-clockwise about +z, from +y to the line AB
/// projected on x-y, taken as a line, in (-90, 90] degrees.
pub fn omega_deg(ab: &Vector3<f64>) -> f64 {
    // Rotating +y counter-clockwise by w gives (-sin w, cos w).
    let mut w = (-ab.x).atan2(ab.y).to_degrees();
    if w > 90.0 {
        w -= 180.0;
    } else if w <= -90.0 {
        w += 180.0;
    }
    w
}

impl Simulation {
    /// Writes `DIR/capture.cola`, `DIR/encoder.csv` (csv encoder only), `DIR/truth.json`,
    /// `DIR/beam_labels.u8` and `DIR/scene.yaml`, each atomically.
    pub fn write_dir(&self, dir: &Path) -> Result<(), SimError> {
        std::fs::create_dir_all(dir)
            .map_err(|e| SimError::file(dir, format!("cannot create directory: {e}")))?;
        write_bytes_atomic(&dir.join("capture.cola"), &self.capture)?;
        if let Some(csv) = &self.encoder_csv {
            write_bytes_atomic(&dir.join("encoder.csv"), csv.as_bytes())?;
        }
        let truth = serde_json::to_string_pretty(&self.truth)
            .map_err(|e| SimError::file(dir.join("truth.json"), e))?;
        write_bytes_atomic(&dir.join("truth.json"), truth.as_bytes())?;
        write_bytes_atomic(&dir.join(BEAM_LABELS_FILE), &self.beams.label)?;
        write_bytes_atomic(&dir.join("scene.yaml"), self.scene_yaml.as_bytes())?;
        Ok(())
    }
}
