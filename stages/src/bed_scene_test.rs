//! Test-only synthetic truck scenes for `segment_bed` and `bed_corners`: boxes (floor slab,
//! four boards with thickness, cab, chassis, wheels, an optional occluder) and the ground,
//! ray cast from one sensor position, noise along the beam, dust (short random ranges).
//! The real simulator (`bedscan-sim`) is the referee in the evaluation; this small caster
//! keeps the stage tests self-contained and fast.

use bedscan_pipeline::measurement::BedFigures;
use bedscan_pipeline::{Frame, PointCloud};
use nalgebra::{Rotation3, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;

#[derive(Clone, Debug)]
pub struct TruckSpec {
    /// Inner length, width, board height (m).
    pub length: f64,
    pub width: f64,
    pub board: f64,
    pub thickness: f64,
    /// Floor height above ground (0 = the bed stands on the ground, no cab, no chassis).
    pub floor: f64,
    /// Centre of the inner floor rectangle in W (x, y) and yaw of the bed (rad): the truck faces
    /// -y rotated by yaw about +z, so omega = yaw.
    pub centre: [f64; 2],
    pub yaw: f64,
}

#[derive(Clone, Debug)]
pub struct ScanSpec {
    pub sensor: [f64; 3],
    pub step_deg: f64,
    pub sigma: f64,
    pub dust: f64,
    pub seed: u64,
    /// A box (local truck frame) that hides part of a wall.
    pub occluder: Option<([f64; 3], [f64; 3])>,
}

struct Aabb {
    min: Vector3<f64>,
    max: Vector3<f64>,
}

impl Aabb {
    fn new(min: [f64; 3], max: [f64; 3]) -> Self {
        Aabb {
            min: min.into(),
            max: max.into(),
        }
    }
    /// Slab test: distance along the ray to the entry point.
    fn hit(&self, o: &Vector3<f64>, d: &Vector3<f64>) -> Option<f64> {
        let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
        for k in 0..3 {
            if d[k].abs() < 1e-12 {
                if o[k] < self.min[k] || o[k] > self.max[k] {
                    return None;
                }
                continue;
            }
            let (a, b) = ((self.min[k] - o[k]) / d[k], (self.max[k] - o[k]) / d[k]);
            t0 = t0.max(a.min(b));
            t1 = t1.min(a.max(b));
        }
        (t0 <= t1 && t0 > 0.0).then_some(t0)
    }
}

/// Local frame: u forward (toward the cab), v left, z up; origin at the inner floor centre on
/// the ground.
fn boxes(t: &TruckSpec, occluder: &Option<([f64; 3], [f64; 3])>) -> Vec<Aabb> {
    let (hl, hw, th, f, top) = (
        t.length / 2.0,
        t.width / 2.0,
        t.thickness,
        t.floor,
        t.floor + t.board,
    );
    let mut b = vec![
        Aabb::new([-hl - th, hw, f], [hl + th, hw + th, top]),
        Aabb::new([-hl - th, -hw - th, f], [hl + th, -hw, top]),
        Aabb::new([hl, -hw, f], [hl + th, hw, top]),
        Aabb::new([-hl - th, -hw, f], [-hl, hw, top]),
    ];
    if f > 0.0 {
        let gap = 0.25;
        b.push(Aabb::new(
            [-hl - th, -hw - th, f - 0.12],
            [hl + th, hw + th, f],
        ));
        b.push(Aabb::new(
            [hl + th + gap, -hw, 0.6],
            [hl + th + gap + 1.9, hw, top + 0.9],
        ));
        b.push(Aabb::new([-hl, -0.45, 0.45], [hl + 2.0, 0.45, f - 0.12]));
        // Wheels 1 m tall, or up to the floor slab's underside when that is lower (they
        // never reach into the bed).
        let wheel_top = (f - 0.12).min(1.0);
        for &u in &[-hl + 0.8, hl - 0.5, hl + th + gap + 1.0] {
            for &side in &[-1.0, 1.0] {
                let v0 = side * (hw - 0.1);
                b.push(Aabb::new(
                    [u - 0.5, v0.min(v0 - side * 0.35), 0.0],
                    [u + 0.5, v0.max(v0 - side * 0.35), wheel_top],
                ));
            }
        }
    }
    if let Some((lo, hi)) = occluder {
        b.push(Aabb::new(*lo, *hi));
    }
    b
}

/// Truth figures per frames.md (A front-left, B rear-left, C rear-right, D front-right).
pub fn truth(t: &TruckSpec) -> BedFigures {
    let world = |u: f64, v: f64| {
        let p = local_to_world(t) * Vector3::new(u, v, 0.0);
        [
            (p.x + t.centre[0]) * 1000.0,
            (p.y + t.centre[1]) * 1000.0,
            t.floor * 1000.0,
        ]
    };
    let (hl, hw) = (t.length / 2.0, t.width / 2.0);
    BedFigures {
        a_mm: world(hl, hw),
        b_mm: world(-hl, hw),
        c_mm: world(-hl, -hw),
        d_mm: world(hl, -hw),
        length_mm: t.length * 1000.0,
        width_mm: t.width * 1000.0,
        height_mm: t.board * 1000.0,
        omega_deg: t.yaw.to_degrees(),
    }
}

/// Local (u, v, z) to W rotation: forward u = -y rotated by yaw.
fn local_to_world(t: &TruckSpec) -> Rotation3<f64> {
    Rotation3::from_axis_angle(&Vector3::z_axis(), t.yaw + std::f64::consts::PI)
        * Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2)
}

/// Ray casts the scene; returns the cloud in W.
pub fn scan(t: &TruckSpec, s: &ScanSpec) -> PointCloud {
    let rot = local_to_world(t);
    let inv = rot.inverse();
    let centre = Vector3::new(t.centre[0], t.centre[1], 0.0);
    let sensor = Vector3::from(s.sensor);
    let o_local = inv * (sensor - centre);
    let bx = boxes(t, &s.occluder);
    let n_az = (360.0 / s.step_deg) as usize;
    let n_el = (80.0 / s.step_deg) as usize;
    let pts: Vec<Vector3<f64>> = (0..n_az)
        .into_par_iter()
        .flat_map_iter(|ia| {
            let mut rng =
                ChaCha8Rng::seed_from_u64(s.seed.wrapping_mul(1_000_003).wrapping_add(ia as u64));
            let noise = Normal::new(0.0, s.sigma.max(1e-12)).unwrap();
            let bx = &bx;
            (0..n_el).filter_map(move |ie| {
                let az = (ia as f64 * s.step_deg).to_radians();
                let el = (-88.0 + ie as f64 * s.step_deg).to_radians();
                let d_world = Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
                let d = inv * d_world;
                let mut best = if d.z < 0.0 {
                    -o_local.z / d.z
                } else {
                    f64::INFINITY
                };
                for b in bx {
                    if let Some(h) = b.hit(&o_local, &d) {
                        best = best.min(h);
                    }
                }
                if !best.is_finite() || best > 40.0 {
                    return None;
                }
                let range = if rng.random::<f64>() < s.dust {
                    rng.random_range(0.3..best)
                } else {
                    best + noise.sample(&mut rng)
                };
                Some(sensor + d_world * range)
            })
        })
        .collect();
    PointCloud::from_points(Frame::World, &pts)
}

/// A heavy-ish truck and a sensor above and beside the bed.
pub fn heavy(yaw_deg: f64, offset: [f64; 2]) -> TruckSpec {
    TruckSpec {
        length: 9.6,
        width: 2.4,
        board: 0.8,
        thickness: 0.05,
        floor: 1.3,
        centre: [3.0 + offset[0], 7.0 + offset[1]],
        yaw: yaw_deg.to_radians(),
    }
}

pub fn light(yaw_deg: f64, offset: [f64; 2]) -> TruckSpec {
    TruckSpec {
        length: 4.2,
        width: 2.1,
        board: 0.5,
        thickness: 0.04,
        floor: 0.9,
        centre: [3.0 + offset[0], 5.0 + offset[1]],
        yaw: yaw_deg.to_radians(),
    }
}

/// The paper's foam bed model standing on the floor.
pub fn foam(yaw_deg: f64) -> TruckSpec {
    TruckSpec {
        length: 2.0095,
        width: 1.8124,
        board: 0.5023,
        thickness: 0.03,
        floor: 0.0,
        centre: [2.3712 - 0.9062, 1.2143 + 1.00475],
        yaw: yaw_deg.to_radians(),
    }
}

pub fn scan_spec(sensor: [f64; 3], seed: u64) -> ScanSpec {
    ScanSpec {
        sensor,
        step_deg: 0.3,
        sigma: 0.012,
        dust: 0.01,
        seed,
        occluder: None,
    }
}
