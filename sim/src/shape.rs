//! Analytic surfaces the scanner can hit: an infinite plane, an oriented box and a finite
//! cylinder with caps, all in the scene frame (metres). Each has a ray intersection (the ray
//! caster) and a signed distance (an independent code path, used by tests to check that hit
//! points really lie on a surface).

use nalgebra::{Matrix3, Vector3};

/// A solid or a half-space, in the scene frame.
#[derive(Clone, Debug, PartialEq)]
pub enum Shape {
    /// The half-space `normal . p <= offset` (its surface is the plane `normal . p = offset`).
    Plane { normal: Vector3<f64>, offset: f64 },
    /// A box: `local = rows * (p - centre)` lies within `±half` on every axis. `rows` holds the
    /// box's three unit axes as rows (a rotation, scene to box).
    Box {
        centre: Vector3<f64>,
        rows: Matrix3<f64>,
        half: Vector3<f64>,
    },
    /// A cylinder around the local z axis (`rows` as for the box), radius `radius`, from
    /// local z = -half_length to +half_length, closed by flat caps.
    Cylinder {
        centre: Vector3<f64>,
        rows: Matrix3<f64>,
        radius: f64,
        half_length: f64,
    },
}

/// Rays never hit anything closer than this to their origin (metres): the scanner's window.
pub const MIN_HIT_DISTANCE_M: f64 = 1e-6;

impl Shape {
    /// An oriented box from its centre, its axes (unit, orthogonal; as columns of `axes`) and
    /// its full size along them.
    pub fn oriented_box(centre: Vector3<f64>, axes: Matrix3<f64>, size: Vector3<f64>) -> Shape {
        Shape::Box {
            centre,
            rows: axes.transpose(),
            half: size * 0.5,
        }
    }

    /// Distance along the ray `origin + t * dir` (`dir` unit) to the first surface point with
    /// `t > MIN_HIT_DISTANCE_M`, if any. A ray starting inside a solid hits its surface from
    /// the inside (the scanner's window would be inside the object: scenes forbid that).
    pub fn intersect(&self, origin: &Vector3<f64>, dir: &Vector3<f64>) -> Option<f64> {
        match self {
            Shape::Plane { normal, offset } => {
                let denom = normal.dot(dir);
                if denom.abs() < 1e-15 {
                    return None;
                }
                let t = (offset - normal.dot(origin)) / denom;
                (t > MIN_HIT_DISTANCE_M).then_some(t)
            }
            Shape::Box { centre, rows, half } => {
                let o = rows * (origin - centre);
                let d = rows * dir;
                slab_interval(&o, &d, half).and_then(|(near, far)| first_positive(near, far))
            }
            Shape::Cylinder {
                centre,
                rows,
                radius,
                half_length,
            } => {
                let o = rows * (origin - centre);
                let d = rows * dir;
                cylinder_interval(&o, &d, *radius, *half_length)
                    .and_then(|(near, far)| first_positive(near, far))
            }
        }
    }

    /// At a point `p` on the surface: the outward unit normal, which face it is on (an id
    /// unique within the shape) and whether that face is flat (the footprint model groups a
    /// spot's returns per face, and takes a shortcut on flat ones).
    pub fn surface_at(&self, p: &Vector3<f64>) -> (Vector3<f64>, u8, bool) {
        match self {
            Shape::Plane { normal, .. } => (*normal, 0, true),
            Shape::Box { centre, rows, half } => {
                let q = rows * (p - centre);
                // The face the point is nearest to (on it: at distance 0).
                let k = (0..3)
                    .max_by(|&a, &b| (q[a].abs() - half[a]).total_cmp(&(q[b].abs() - half[b])))
                    .unwrap_or(0);
                let sign = if q[k] >= 0.0 { 1.0 } else { -1.0 };
                let normal = rows.row(k).transpose() * sign;
                (normal, 2 * k as u8 + u8::from(sign > 0.0), true)
            }
            Shape::Cylinder {
                centre,
                rows,
                radius,
                half_length,
            } => {
                let l = rows * (p - centre);
                let radial = (l.x * l.x + l.y * l.y).sqrt();
                if l.z.abs() - half_length > radial - radius {
                    let sign = if l.z >= 0.0 { 1.0 } else { -1.0 };
                    (
                        rows.row(2).transpose() * sign,
                        1 + u8::from(sign > 0.0),
                        true,
                    )
                } else {
                    let n = rows.transpose() * Vector3::new(l.x, l.y, 0.0);
                    (n.try_normalize(1e-12).unwrap_or_else(Vector3::x), 0, false)
                }
            }
        }
    }

    /// Signed distance of `p` from the surface: negative inside the solid, zero on it.
    pub fn signed_distance(&self, p: &Vector3<f64>) -> f64 {
        match self {
            Shape::Plane { normal, offset } => normal.dot(p) - offset,
            Shape::Box { centre, rows, half } => {
                let q = (rows * (p - centre)).abs() - half;
                let outside = q.map(|v| v.max(0.0)).norm();
                outside + q.max().min(0.0)
            }
            Shape::Cylinder {
                centre,
                rows,
                radius,
                half_length,
            } => {
                let l = rows * (p - centre);
                let radial = (l.x * l.x + l.y * l.y).sqrt() - radius;
                let axial = l.z.abs() - half_length;
                let outside = (radial.max(0.0).powi(2) + axial.max(0.0).powi(2)).sqrt();
                outside + radial.max(axial).min(0.0)
            }
        }
    }
}

/// The first of the entry/exit distances in front of the origin.
fn first_positive(near: f64, far: f64) -> Option<f64> {
    if near > MIN_HIT_DISTANCE_M {
        Some(near)
    } else if far > MIN_HIT_DISTANCE_M {
        Some(far)
    } else {
        None
    }
}

/// Entry and exit distances of a ray through the axis-aligned box `±half` (slab method).
fn slab_interval(o: &Vector3<f64>, d: &Vector3<f64>, half: &Vector3<f64>) -> Option<(f64, f64)> {
    let mut near = f64::NEG_INFINITY;
    let mut far = f64::INFINITY;
    for k in 0..3 {
        if d[k].abs() < 1e-15 {
            // Parallel to this slab: inside it or never.
            if o[k].abs() > half[k] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / d[k];
        let (mut t0, mut t1) = ((-half[k] - o[k]) * inv, (half[k] - o[k]) * inv);
        if t0 > t1 {
            std::mem::swap(&mut t0, &mut t1);
        }
        near = near.max(t0);
        far = far.min(t1);
        if near > far {
            return None;
        }
    }
    Some((near, far))
}

/// Entry and exit distances of a ray through the capped cylinder around local z.
fn cylinder_interval(
    o: &Vector3<f64>,
    d: &Vector3<f64>,
    radius: f64,
    half_length: f64,
) -> Option<(f64, f64)> {
    // Interval inside the infinite cylinder x^2 + y^2 <= radius^2.
    let a = d.x * d.x + d.y * d.y;
    let c = o.x * o.x + o.y * o.y - radius * radius;
    let (mut near, mut far) = if a < 1e-15 {
        if c > 0.0 {
            return None;
        }
        (f64::NEG_INFINITY, f64::INFINITY)
    } else {
        let b = o.x * d.x + o.y * d.y;
        let disc = b * b - a * c;
        if disc < 0.0 {
            return None;
        }
        let s = disc.sqrt();
        // Numerically stable roots: avoid cancelling b against s.
        let q = -(b + b.signum() * s);
        let (r0, r1) = if q == 0.0 { (0.0, 0.0) } else { (q / a, c / q) };
        (r0.min(r1), r0.max(r1))
    };
    // Intersect with the slab between the caps.
    if d.z.abs() < 1e-15 {
        if o.z.abs() > half_length {
            return None;
        }
    } else {
        let (mut t0, mut t1) = ((-half_length - o.z) / d.z, (half_length - o.z) / d.z);
        if t0 > t1 {
            std::mem::swap(&mut t0, &mut t1);
        }
        near = near.max(t0);
        far = far.min(t1);
    }
    (near <= far).then_some((near, far))
}

/// A rotation about +z by `angle` (radians).
pub fn rot_z(angle: f64) -> Matrix3<f64> {
    let (s, c) = angle.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// A rotation about +x by `angle` (radians).
pub fn rot_x(angle: f64) -> Matrix3<f64> {
    let (s, c) = angle.sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
}

/// A rotation about +y by `angle` (radians).
pub fn rot_y(angle: f64) -> Matrix3<f64> {
    let (s, c) = angle.sin_cos();
    Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
}

/// A rotation about the unit axis `axis` by `angle` (radians).
pub fn rot_axis(axis: &Vector3<f64>, angle: f64) -> Matrix3<f64> {
    nalgebra::Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(*axis), angle).into_inner()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit(x: f64, y: f64, z: f64) -> Vector3<f64> {
        Vector3::new(x, y, z).normalize()
    }

    #[test]
    fn plane_hit_lies_on_the_plane_and_rays_away_miss() {
        let ground = Shape::Plane {
            normal: Vector3::z(),
            offset: 0.0,
        };
        let o = Vector3::new(1.0, 2.0, 3.0);
        let d = unit(0.3, -0.2, -1.0);
        let t = ground.intersect(&o, &d).unwrap();
        assert!(ground.signed_distance(&(o + d * t)).abs() < 1e-12);
        assert!(ground.intersect(&o, &unit(0.0, 0.0, 1.0)).is_none());
        assert!(ground.intersect(&o, &unit(1.0, 0.0, 0.0)).is_none());
    }

    #[test]
    fn rotated_box_entry_point_is_on_its_surface() {
        let axes = rot_z(0.4) * rot_x(0.1);
        let b = Shape::oriented_box(
            Vector3::new(3.0, 1.0, 0.5),
            axes,
            Vector3::new(2.0, 0.5, 1.0),
        );
        let o = Vector3::new(0.0, 0.0, 2.0);
        let d = (Vector3::new(3.0, 1.0, 0.5) - o).normalize();
        let t = b.intersect(&o, &d).unwrap();
        let p = o + d * t;
        assert!(b.signed_distance(&p).abs() < 1e-12);
        // Slightly before the entry point is outside, slightly after is inside.
        assert!(b.signed_distance(&(o + d * (t - 1e-3))) > 0.0);
        assert!(b.signed_distance(&(o + d * (t + 1e-3))) < 0.0);
        // A ray pointing away misses; from inside, the exit point is returned.
        assert!(b.intersect(&o, &-d).is_none());
        let inside = Vector3::new(3.0, 1.0, 0.5);
        let exit = b.intersect(&inside, &d).unwrap();
        assert!(b.signed_distance(&(inside + d * exit)).abs() < 1e-12);
    }

    #[test]
    fn surface_normals_point_out_of_the_face_hit() {
        let b = Shape::oriented_box(
            Vector3::new(1.0, 2.0, 0.5),
            rot_z(0.3),
            Vector3::new(2.0, 0.4, 1.0),
        );
        let o = Vector3::new(1.0, 2.0, 5.0);
        let t = b.intersect(&o, &-Vector3::z()).unwrap();
        let (n, top, planar) = b.surface_at(&(o - Vector3::z() * t));
        assert!((n - Vector3::z()).norm() < 1e-12 && planar);
        let side = Vector3::new(1.0, 2.0, 0.5) + rot_z(0.3) * Vector3::new(0.0, -3.0, 0.0);
        let d = (Vector3::new(1.0, 2.0, 0.5) - side).normalize();
        let (n, face, _) = b.surface_at(&(side + d * b.intersect(&side, &d).unwrap()));
        assert!((n - rot_z(0.3) * -Vector3::y()).norm() < 1e-9);
        assert_ne!(face, top);
    }

    #[test]
    fn cylinder_side_and_cap_hits() {
        // A wheel: axis along scene y, radius 0.5, width 0.3, centre at z = 0.5.
        let rows = rot_x(std::f64::consts::FRAC_PI_2).transpose();
        let wheel = Shape::Cylinder {
            centre: Vector3::new(0.0, 0.0, 0.5),
            rows,
            radius: 0.5,
            half_length: 0.15,
        };
        // From the side (along x): hits the tread at x = -0.5.
        let o = Vector3::new(-3.0, 0.0, 0.5);
        let t = wheel.intersect(&o, &Vector3::x()).unwrap();
        assert!((t - 2.5).abs() < 1e-12);
        // Along the axis: hits the cap at y = -0.15.
        let o = Vector3::new(0.1, -2.0, 0.6);
        let t = wheel.intersect(&o, &Vector3::y()).unwrap();
        assert!((t - 1.85).abs() < 1e-12);
        assert!(wheel.signed_distance(&(o + Vector3::y() * t)).abs() < 1e-12);
        // Oblique rays: every hit is on the surface.
        for k in 0..50 {
            let a = k as f64 * 0.37;
            let o = Vector3::new(2.0 * a.cos(), 1.5 * (a * 1.3).sin(), 1.2);
            let d = (Vector3::new(0.05 * a.sin(), 0.1, 0.4) - o).normalize();
            if let Some(t) = wheel.intersect(&o, &d) {
                assert!(wheel.signed_distance(&(o + d * t)).abs() < 1e-12, "ray {k}");
            }
        }
        // Misses above.
        assert!(wheel
            .intersect(&Vector3::new(-3.0, 0.0, 1.2), &Vector3::x())
            .is_none());
    }
}
