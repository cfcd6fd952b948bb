//! The bands plugin through the host on ray-cast synthetic trucks: a sensor above the bay,
//! rays on an azimuth/elevation grid, range noise along the ray, dust; the truck's bed (floor,
//! four boards with real thickness), cab and chassis are boxes in the truck's frame. Checks
//! that every labelled surface lies on the true inner face and that the faces refitted from
//! the labels are within millimetres of the truth, for raised beds and a bed on the ground,
//! yawed and offset.

use bedscan_pipeline::geom::fit_plane;
use bedscan_pipeline::plugin_host::{self, Instance};
use bedscan_pipeline::{labels, Frame, PointCloud};
use nalgebra::{Vector2, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde_json::json;

#[derive(Clone, Copy)]
struct Truck {
    centre: [f64; 2],
    /// Heading of the forward (cab) direction, degrees from +x.
    heading_deg: f64,
    length: f64,
    width: f64,
    board_h: f64,
    floor_h: f64,
    thickness: f64,
    cab: bool,
}

impl Truck {
    fn forward(&self) -> Vector2<f64> {
        let a = self.heading_deg.to_radians();
        Vector2::new(a.cos(), a.sin())
    }
    /// Boxes in the truck frame (u forward, v left, z up): [min, max].
    fn boxes(&self) -> Vec<([f64; 3], [f64; 3])> {
        let (l, w, t, hf, hb) = (
            self.length / 2.0,
            self.width / 2.0,
            self.thickness,
            self.floor_h,
            self.board_h,
        );
        let mut b = vec![
            ([l, -w - t, hf], [l + t, w + t, hf + hb]), // front board
            ([-l - t, -w - t, hf], [-l, w + t, hf + hb]), // rear board
            ([-l, w, hf], [l, w + t, hf + hb]),         // left board
            ([-l, -w - t, hf], [l, -w, hf + hb]),       // right board
        ];
        if hf > 0.0 {
            b.push(([-l - t, -w - t, hf - 0.1], [l + t, w + t, hf])); // floor slab
            b.push(([-l, -0.5, 0.45], [l, 0.5, hf - 0.1])); // chassis
        }
        if self.cab {
            b.push(([l + t + 0.3, -w, 0.5], [l + t + 2.3, w, hf + hb + 1.2]));
        }
        b
    }
    /// The true inner faces: (label, inward unit normal, offset) in W, and the floor.
    fn faces(&self) -> Vec<(u8, Vector3<f64>, f64)> {
        let f = self.forward();
        let left = Vector2::new(-f.y, f.x);
        let c = Vector2::from(self.centre);
        let n3 = |v: Vector2<f64>| Vector3::new(v.x, v.y, 0.0);
        let face = |lab: u8, inward: Vector2<f64>, dist: f64| {
            // Plane through c - inward * dist with normal `inward`.
            let p = c - inward * dist;
            (lab, n3(inward), inward.dot(&p))
        };
        vec![
            face(labels::WALL_FRONT, -f, self.length / 2.0),
            face(labels::WALL_REAR, f, self.length / 2.0),
            face(labels::WALL_LEFT, -left, self.width / 2.0),
            face(labels::WALL_RIGHT, left, self.width / 2.0),
            (labels::BED_FLOOR, Vector3::z(), self.floor_h),
        ]
    }
}

/// Ray-casts the truck from `sensor`, with Gaussian range noise `sigma` and `dust` share of
/// short random returns.
fn scan(truck: &Truck, sensor: [f64; 3], sigma: f64, dust: f64, seed: u64) -> PointCloud {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let noise = Normal::new(0.0, sigma).unwrap();
    let s = Vector3::from(sensor);
    let f = truck.forward();
    let left = Vector2::new(-f.y, f.x);
    let c = Vector2::from(truck.centre);
    let to_truck = |p: Vector3<f64>| {
        let d = Vector2::new(p.x, p.y) - c;
        Vector3::new(d.dot(&f), d.dot(&left), p.z)
    };
    let dir_to_truck =
        |d: Vector3<f64>| Vector3::new(d.x * f.x + d.y * f.y, d.x * left.x + d.y * left.y, d.z);
    let boxes = truck.boxes();
    let (mut xs, mut ys, mut zs) = (vec![], vec![], vec![]);
    for ia in 0..720 {
        let az = (ia as f64 * 0.5).to_radians();
        for ie in 0..400 {
            // Elevation from straight down (-90 deg) to 10 deg below the horizon.
            let el = (-89.9 + ie as f64 * 0.2).to_radians();
            let d = Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
            // Ground z = 0 and the boxes, nearest hit.
            let mut best = if d.z < 0.0 { -s.z / d.z } else { f64::INFINITY };
            let (o, dt) = (to_truck(s), dir_to_truck(d));
            for (lo, hi) in &boxes {
                let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
                for k in 0..3 {
                    let inv = 1.0 / dt[k];
                    let (a, b) = ((lo[k] - o[k]) * inv, (hi[k] - o[k]) * inv);
                    t0 = t0.max(a.min(b));
                    t1 = t1.min(a.max(b));
                }
                if t0 <= t1 && t0 > 0.0 {
                    best = best.min(t0);
                }
            }
            if !best.is_finite() || best > 25.0 {
                continue;
            }
            let r = if rng.random::<f64>() < dust {
                rng.random_range(0.3..3.0)
            } else {
                best + noise.sample(&mut rng)
            };
            let p = s + d * r;
            xs.push(p.x as f32);
            ys.push(p.y as f32);
            zs.push(p.z as f32);
        }
    }
    PointCloud::from_xyz(Frame::World, xs, ys, zs)
}

fn bands() -> std::sync::Arc<plugin_host::Plugin> {
    plugin_host::load(&bedscan_plugin::testing::workspace_cdylib("bedscan_bands").unwrap()).unwrap()
}

fn instance(floor_height: [f64; 2]) -> Instance {
    bands()
        .create(&json!({
            "region_min": [-6.0, -4.0, -0.5], "region_max": [8.0, 4.0, 4.5],
            "cab_toward": "+x", "floor_height_m": floor_height,
        }))
        .unwrap()
}

/// Checks labels against the true faces; returns the worst plane offset error (m).
fn check(truck: &Truck, cloud: &PointCloud, labels_out: &[u8]) -> f64 {
    let mut worst: f64 = 0.0;
    for (lab, normal, offset) in truck.faces() {
        let pts: Vec<Vector3<f64>> = (0..cloud.len())
            .filter(|&i| labels_out[i] == lab)
            .map(|i| cloud.point(i))
            .collect();
        let name = labels::name(lab).unwrap();
        assert!(pts.len() >= 100, "{name}: only {} points", pts.len());
        let far = pts
            .iter()
            .filter(|p| (normal.dot(p) - offset).abs() > 0.05)
            .count();
        assert!(
            far * 100 <= pts.len(),
            "{name}: {far} of {} points are over 5 cm off the true face",
            pts.len()
        );
        let fit = fit_plane(pts.iter().copied()).unwrap();
        let n = if fit.normal.dot(&normal) < 0.0 {
            -fit.normal
        } else {
            fit.normal
        };
        assert!(
            n.dot(&normal) > 0.9997,
            "{name}: refitted normal is {:.2} deg off",
            n.dot(&normal).acos().to_degrees()
        );
        let err = (normal.dot(&fit.centroid) - offset).abs();
        eprintln!(
            "{name}: {} points, offset error {:.1} mm, normal {:.3} deg",
            pts.len(),
            err * 1e3,
            n.dot(&normal).min(1.0).acos().to_degrees()
        );
        worst = worst.max(err);
    }
    worst
}

#[test]
fn a_raised_bed_yawed_and_offset_is_labelled_on_its_true_faces() {
    let truck = Truck {
        centre: [0.6, -0.4],
        heading_deg: 3.5,
        length: 4.2,
        width: 2.1,
        board_h: 0.5,
        floor_h: 1.0,
        thickness: 0.04,
        cab: true,
    };
    let cloud = scan(&truck, [0.2, -0.2, 5.5], 0.012, 0.01, 7);
    let out = instance([0.3, 2.0]).segment(&cloud, None).unwrap();
    let worst = check(&truck, &cloud, &out.labels);
    assert!(worst < 0.004, "worst face offset error {worst} m");
    assert!(out.labels.contains(&labels::CAB), "no cab found");
    assert!(out.labels.contains(&labels::GROUND));
    // The planes it returns are the five surfaces, each labelled.
    let planes: Vec<u8> = out.planes.iter().map(|(_, l)| *l).collect();
    assert_eq!(
        planes,
        vec![
            labels::BED_FLOOR,
            labels::WALL_FRONT,
            labels::WALL_REAR,
            labels::WALL_LEFT,
            labels::WALL_RIGHT
        ]
    );
}

#[test]
fn a_bed_on_the_ground_without_a_cab() {
    let truck = Truck {
        centre: [1.0, 0.3],
        heading_deg: -2.0,
        length: 2.0095,
        width: 1.8124,
        board_h: 0.5023,
        floor_h: 0.0,
        thickness: 0.05,
        cab: false,
    };
    let cloud = scan(&truck, [1.3, 0.6, 3.0], 0.012, 0.005, 11);
    let out = instance([-0.05, 0.05]).segment(&cloud, None).unwrap();
    let worst = check(&truck, &cloud, &out.labels);
    assert!(worst < 0.004, "worst face offset error {worst} m");
}

#[test]
fn a_region_without_a_truck_is_a_clear_error() {
    let truck = Truck {
        centre: [30.0, 30.0],
        heading_deg: 0.0,
        length: 4.0,
        width: 2.0,
        board_h: 0.5,
        floor_h: 1.0,
        thickness: 0.04,
        cab: false,
    };
    let cloud = scan(&truck, [0.0, 0.0, 5.0], 0.012, 0.0, 3);
    let err = instance([0.3, 2.0]).segment(&cloud, None).unwrap_err();
    assert!(err.to_string().contains("bed floor"), "{err}");
}
