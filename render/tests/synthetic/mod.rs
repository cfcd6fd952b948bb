//! A synthetic, exactly known bed (the paper's foam model size) with labelled points, for the
//! render tests and benchmark.

use bedscan_pipeline::labels;
use bedscan_pipeline::measurement::{BedFigures, Measurement};
use bedscan_pipeline::{Frame, PointCloud};
use nalgebra::Vector3;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

pub type V3 = Vector3<f64>;

pub struct Bed {
    pub a: V3,
    pub b: V3,
    pub c: V3,
    pub d: V3,
    pub fwd: V3,
    pub left: V3,
    pub length: f64,
    pub width: f64,
    pub height: f64,
    pub omega_deg: f64,
}

impl Bed {
    /// The paper's foam model size, rear-left corner at `b`, cab toward +y turned by omega.
    pub fn new(b: V3, omega_deg: f64) -> Self {
        let (length, width, height) = (2.0095, 1.8124, 0.5023);
        let w = omega_deg.to_radians();
        let fwd = V3::new(-w.sin(), w.cos(), 0.0);
        let left = V3::z().cross(&fwd);
        let a = b + fwd * length;
        Bed {
            a,
            b,
            c: b - left * width,
            d: a - left * width,
            fwd,
            left,
            length,
            width,
            height,
            omega_deg,
        }
    }

    pub fn measurement(&self) -> Measurement {
        let mm = |p: V3| [p.x * 1000.0, p.y * 1000.0, p.z * 1000.0];
        Measurement {
            figures: BedFigures {
                a_mm: mm(self.a),
                b_mm: mm(self.b),
                c_mm: mm(self.c),
                d_mm: mm(self.d),
                length_mm: self.length * 1000.0,
                width_mm: self.width * 1000.0,
                height_mm: self.height * 1000.0,
                omega_deg: self.omega_deg,
            },
            repark: false,
            sigma: BedFigures {
                length_mm: 1.0,
                width_mm: 1.0,
                height_mm: 1.0,
                omega_deg: 0.01,
                ..Default::default()
            },
            source: "synthetic".into(),
            quality: serde_json::json!({"height_per_wall_mm": {"front": 502.0, "left": 502.5}}),
        }
    }

    /// Floor, four walls, ground around, a cab and dust, labelled, with 5 mm noise.
    pub fn cloud(&self, seed: u64) -> PointCloud {
        self.cloud_with_step(seed, 0.02)
    }

    /// The same with surface points every `step` metres.
    pub fn cloud_with_step(&self, seed: u64, step: f64) -> PointCloud {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let noise = Normal::new(0.0, 0.005).unwrap();
        let mut points = Vec::new();
        let mut label = Vec::new();
        let mut push = |p: V3, l: u8, rng: &mut ChaCha8Rng| {
            points.push(p + V3::new(noise.sample(rng), noise.sample(rng), noise.sample(rng)));
            label.push(l);
        };
        let grid = |n: f64| (0..=(n / step) as usize).map(move |i| i as f64 * step);
        for s in grid(self.length) {
            for t in grid(self.width) {
                push(
                    self.b + self.fwd * s - self.left * t,
                    labels::BED_FLOOR,
                    &mut rng,
                );
            }
            for h in grid(self.height) {
                push(
                    self.b + self.fwd * s + V3::z() * h,
                    labels::WALL_LEFT,
                    &mut rng,
                );
                push(
                    self.c + self.fwd * s + V3::z() * h,
                    labels::WALL_RIGHT,
                    &mut rng,
                );
            }
        }
        for t in grid(self.width) {
            for h in grid(self.height) {
                push(
                    self.a - self.left * t + V3::z() * h,
                    labels::WALL_FRONT,
                    &mut rng,
                );
                push(
                    self.b - self.left * t + V3::z() * h,
                    labels::WALL_REAR,
                    &mut rng,
                );
            }
        }
        let centre = (self.a + self.c) / 2.0;
        for _ in 0..20_000 {
            let p = centre
                + V3::new(
                    rng.random_range(-4.0..4.0),
                    rng.random_range(-4.0..4.0),
                    0.0,
                );
            let inside = (p - self.b).dot(&self.fwd).abs() <= self.length + 1.2
                && (p - centre).dot(&self.left).abs() <= self.width;
            if !inside {
                push(p, labels::GROUND, &mut rng);
            }
        }
        for _ in 0..3_000 {
            let s = rng.random_range(0.1..1.1);
            let t = rng.random_range(0.0..self.width);
            let h = rng.random_range(0.0..1.5);
            push(
                self.a + self.fwd * s - self.left * t + V3::z() * h,
                labels::CAB,
                &mut rng,
            );
        }
        for _ in 0..200 {
            push(
                centre
                    + V3::new(
                        rng.random_range(-1.0..1.0),
                        rng.random_range(-1.0..1.0),
                        rng.random_range(0.0..2.0),
                    ),
                labels::NOISE,
                &mut rng,
            );
        }
        let mut cloud = PointCloud::from_points(Frame::World, &points);
        cloud.label = Some(label.into());
        cloud
    }
}
