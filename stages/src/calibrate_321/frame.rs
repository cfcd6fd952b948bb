//! The 321 frame W from three planes (frames.md "Calibration"), the paper's special points and
//! angles, and the paper's linear solve from point pairs. Pure f64 math, metres.

use nalgebra::{Matrix3, Matrix4, Vector3};

/// A plane `normal . p = offset`, `|normal| = 1`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Plane {
    pub normal: Vector3<f64>,
    pub offset: f64,
}

impl Plane {
    /// From `a x + b y + c z + d = 0` (the paper's form; the coefficients need not be unit).
    pub fn from_equation(coefficients: [f64; 4]) -> Option<Plane> {
        let n = Vector3::new(coefficients[0], coefficients[1], coefficients[2]);
        let len = n.norm();
        if len.is_nan() || len <= 1e-12 || !coefficients[3].is_finite() {
            return None;
        }
        Some(Plane {
            normal: n / len,
            offset: -coefficients[3] / len,
        })
    }

    #[inline]
    pub fn distance(&self, p: &Vector3<f64>) -> f64 {
        self.normal.dot(p) - self.offset
    }

    /// The normal flipped, if needed, to point to the side of the plane where `p` is.
    pub fn normal_toward(&self, p: &Vector3<f64>) -> Vector3<f64> {
        if self.distance(p) >= 0.0 {
            self.normal
        } else {
            -self.normal
        }
    }
}

/// Angle between two planes, degrees in [0, 90] (normals taken as lines).
pub fn plane_angle_deg(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.dot(b).abs().min(1.0).acos().to_degrees()
}

/// Why a frame cannot be built.
#[derive(Clone, Debug, PartialEq)]
pub enum FrameError {
    /// Two of the planes are closer to parallel than allowed: (role a, role b, angle deg).
    NearParallel(&'static str, &'static str, f64),
    /// The sensor lies (almost) on a plane, so "the sensor's side" means nothing.
    SensorOnPlane(&'static str, f64),
    /// y = z x x points away from the sensor's side of plane 2.
    WrongWayRound,
}

impl std::fmt::Display for FrameError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FrameError::NearParallel(a, b, angle) => write!(
                f,
                "{a} and {b} are near-parallel ({angle:.2} deg apart), so their intersection is \
                 ill-defined; hang the board square to the others (see min_plane_angle_deg)"
            ),
            FrameError::SensorOnPlane(role, dist) => write!(
                f,
                "the sensor lies {:.1} mm from {role}: cannot tell which side of it the sensor is on",
                dist * 1000.0
            ),
            FrameError::WrongWayRound => write!(
                f,
                "boards given the wrong way round: with plane 2 as the board over x and plane 3 as \
                 the board over y, y = z x x points away from the sensor's side of plane 2 \
                 (a left-handed setup); swap the two boards (or their hints)"
            ),
        }
    }
}

pub const ROLE_NAMES: [&str; 3] = [
    "plane 1 (ground)",
    "plane 2 (board over x)",
    "plane 3 (board over y)",
];

/// W built from three planes: its axes and origin written in R.
#[derive(Clone, Debug)]
pub struct Frame321 {
    pub x: Vector3<f64>,
    pub y: Vector3<f64>,
    pub z: Vector3<f64>,
    pub origin: Vector3<f64>,
}

impl Frame321 {
    /// Builds W by the rules of frames.md. `sensor` is the sensor position in R (the origin of R
    /// up to the platform radius). Refuses pairs of planes closer than `min_angle_deg` to
    /// parallel.
    pub fn build(
        planes: &[Plane; 3],
        sensor: &Vector3<f64>,
        min_angle_deg: f64,
    ) -> Result<Frame321, FrameError> {
        for (a, b) in [(0, 1), (0, 2), (1, 2)] {
            let angle = plane_angle_deg(&planes[a].normal, &planes[b].normal);
            if angle < min_angle_deg {
                return Err(FrameError::NearParallel(
                    ROLE_NAMES[a],
                    ROLE_NAMES[b],
                    angle,
                ));
            }
        }
        for (k, plane) in planes.iter().enumerate() {
            let dist = plane.distance(sensor);
            // A sensor within a millimetre of a plane cannot be on a definite side of it.
            if dist.abs() < 1e-3 {
                return Err(FrameError::SensorOnPlane(ROLE_NAMES[k], dist));
            }
        }
        let z = planes[0].normal_toward(sensor);
        let board_x_side = planes[1].normal_toward(sensor);
        let board_y_side = planes[2].normal_toward(sensor);
        let mut x = planes[0].normal.cross(&planes[1].normal).normalize();
        if x.dot(&board_y_side) < 0.0 {
            x = -x;
        }
        let y = z.cross(&x);
        if y.dot(&board_x_side) <= 0.0 {
            return Err(FrameError::WrongWayRound);
        }
        // The angle checks above bound the determinant away from zero.
        let origin = bedscan_pipeline::geom::intersect_three_planes(
            [planes[0].normal, planes[1].normal, planes[2].normal],
            [planes[0].offset, planes[1].offset, planes[2].offset],
            1e-9,
        )
        .ok_or(FrameError::NearParallel(ROLE_NAMES[0], ROLE_NAMES[1], 0.0))?;
        Ok(Frame321 { x, y, z, origin })
    }

    /// The rotation part of `rotation_from_world`: W's axes as columns.
    pub fn rotation(&self) -> Matrix3<f64> {
        Matrix3::from_columns(&[self.x, self.y, self.z])
    }

    /// p_R = rotation_from_world * p_W (the paper's printed T).
    pub fn rotation_from_world(&self) -> Matrix4<f64> {
        pose(&self.rotation(), &self.origin)
    }

    /// p_W = world_from_rotation * p_R.
    pub fn world_from_rotation(&self) -> Matrix4<f64> {
        let rt = self.rotation().transpose();
        pose(&rt, &(-(rt * self.origin)))
    }
}

/// A 4x4 rigid motion from a rotation and a translation.
pub fn pose(rotation: &Matrix3<f64>, translation: &Vector3<f64>) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(rotation);
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(translation);
    m
}

/// The nearest rotation to `m` (polar decomposition by SVD), for matrices that are rounded or
/// solved linearly and so not quite orthonormal.
pub fn nearest_rotation(m: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    let svd = m.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut fix = Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        fix[(2, 2)] = -1.0;
    }
    Some(u * fix * v_t)
}

/// The paper's decomposition (its section 3.1): world_from_rotation = Rx(theta_x) Rz(theta_z)
/// Ry(theta_y) Trans(delta). Returns (theta_x, theta_z, theta_y) in degrees and delta (metres).
/// Near theta_z = +-90 deg the split between theta_x and theta_y is ill-conditioned (gimbal
/// lock); the angles are a reference, the matrices are the calibration.
pub fn paper_angles(world_from_rotation: &Matrix4<f64>) -> ([f64; 3], Vector3<f64>) {
    let r = world_from_rotation.fixed_view::<3, 3>(0, 0).into_owned();
    let t = world_from_rotation.fixed_view::<3, 1>(0, 3).into_owned();
    // Rx(a) Rz(c) Ry(b): row 0 = (cos c cos b, -sin c, cos c sin b); column 1 = (-sin c,
    // cos a cos c, sin a cos c).
    let theta_z = (-r[(0, 1)]).clamp(-1.0, 1.0).asin();
    let theta_y = r[(0, 2)].atan2(r[(0, 0)]);
    let theta_x = r[(2, 1)].atan2(r[(1, 1)]);
    let delta = r.transpose() * t;
    (
        [
            theta_x.to_degrees(),
            theta_z.to_degrees(),
            theta_y.to_degrees(),
        ],
        delta,
    )
}

#[cfg(test)]
/// Rx(a) Rz(c) Ry(b), angles in degrees (the inverse of [`paper_angles`]' rotation).
pub fn paper_rotation(theta_x_deg: f64, theta_z_deg: f64, theta_y_deg: f64) -> Matrix3<f64> {
    let rx = nalgebra::Rotation3::from_axis_angle(&Vector3::x_axis(), theta_x_deg.to_radians());
    let rz = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), theta_z_deg.to_radians());
    let ry = nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), theta_y_deg.to_radians());
    (rx * rz * ry).into_inner()
}

/// The paper's equation (3) solved from point pairs: the affine `rotation_from_world` with
/// `A * p_W = p_R`. Four pairs (o2, E, F, G) solve it exactly; more are solved in least
/// squares. `None` when the world points do not span 3-D.
pub fn affine_from_pairs(
    world: &[Vector3<f64>],
    rotation: &[Vector3<f64>],
) -> Option<Matrix4<f64>> {
    if world.len() != rotation.len() || world.len() < 4 {
        return None;
    }
    // Rows [p_W, 1] -> p_R: normal equations of a 4-unknown LS per output coordinate.
    let mut ata = Matrix4::<f64>::zeros();
    let mut atb = nalgebra::Matrix4x3::<f64>::zeros();
    for (w, r) in world.iter().zip(rotation) {
        let a = nalgebra::Vector4::new(w.x, w.y, w.z, 1.0);
        ata += a * a.transpose();
        atb += a * r.transpose();
    }
    // A tiny determinant relative to the scale of the points means coplanar world points.
    let scale = ata.diagonal().max().max(1e-300);
    if ata.determinant().abs() < 1e-12 * scale.powi(4) {
        return None;
    }
    let x = ata.try_inverse()? * atb; // 4x3: column j gives output coordinate j
    let mut m = Matrix4::identity();
    for i in 0..3 {
        for j in 0..4 {
            m[(i, j)] = x[(j, i)];
        }
    }
    Some(m)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The paper's printed T (section 4.1): rotation_from_world, millimetres.
    pub(crate) fn paper_t_rw() -> Matrix4<f64> {
        Matrix4::new(
            0.017, -0.998, 0.010, 1745.167, //
            -0.999, -0.017, -0.017, 1180.291, //
            0.017, -0.009, -0.999, 2693.927, //
            0.0, 0.0, 0.0, 1.0,
        )
    }

    #[test]
    fn equations_4_to_6_reproduce_table_2() {
        let planes = [
            Plane::from_equation([-0.009, 0.017, 0.998, -2696.908]).unwrap(),
            Plane::from_equation([0.999, 0.017, 0.042, -1875.577]).unwrap(),
            Plane::from_equation([-0.017, 0.999, 0.028, -1225.352]).unwrap(),
        ];
        let frame = Frame321::build(&planes, &Vector3::zeros(), 30.0).unwrap();
        let table2_o2 = Vector3::new(1745.17, 1180.29, 2693.93);
        assert!(
            (frame.origin - table2_o2).norm() < 5.0,
            "o2 {:?}",
            frame.origin
        );
        // frames.md's check value for the rounded coefficients.
        assert!((frame.origin - Vector3::new(1743.9, 1180.6, 2697.9)).norm() < 0.2);
        let printed = paper_t_rw();
        let r = frame.rotation();
        for i in 0..3 {
            for j in 0..3 {
                assert!(
                    (r[(i, j)] - printed[(i, j)]).abs() < 0.002,
                    "element ({i},{j}): {} vs {}",
                    r[(i, j)],
                    printed[(i, j)]
                );
            }
        }
        let rigid = frame.world_from_rotation() * frame.rotation_from_world();
        assert!((rigid - Matrix4::identity()).abs().max() < 1e-9);
    }

    #[test]
    fn table_2_point_pairs_give_the_printed_matrix() {
        let world = [
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(1168.95, 0.0, 0.0),
            Vector3::new(0.0, 1728.22, 0.0),
            Vector3::new(0.0, 0.0, 2667.77),
        ];
        let rotation = [
            Vector3::new(1745.17, 1180.29, 2693.93),
            Vector3::new(1764.64, 11.68, 2714.34),
            Vector3::new(17.27, 1151.21221, 2677.68),
            Vector3::new(1771.02, 1134.13, 26.68),
        ];
        let t = affine_from_pairs(&world, &rotation).unwrap();
        let printed = paper_t_rw();
        for i in 0..3 {
            for j in 0..3 {
                assert!(
                    (t[(i, j)] - printed[(i, j)]).abs() < 0.002,
                    "({i},{j}) {} vs {}",
                    t[(i, j)],
                    printed[(i, j)]
                );
            }
            assert!(
                (t[(i, 3)] - printed[(i, 3)]).abs() < 0.01,
                "translation {i}: {} vs {}",
                t[(i, 3)],
                printed[(i, 3)]
            );
        }
        // Coplanar world points cannot determine T.
        let flat = [world[0], world[1], world[2], world[1] + world[2]];
        assert!(affine_from_pairs(&flat, &rotation).is_none());
    }

    #[test]
    fn paper_angles_invert_the_paper_product() {
        let r = paper_rotation(12.0, -35.0, 70.0);
        let t = Vector3::new(0.3, -1.2, 2.0);
        let m = pose(&r, &(r * t));
        let (angles, delta) = paper_angles(&m);
        assert!(
            (angles[0] - 12.0).abs() < 1e-9
                && (angles[1] + 35.0).abs() < 1e-9
                && (angles[2] - 70.0).abs() < 1e-9,
            "{angles:?}"
        );
        assert!((delta - t).norm() < 1e-12);
    }

    #[test]
    fn frame_rules_and_refusals() {
        // Sensor at (1, 2, 3) in an axis-aligned world seen from R = W shifted.
        let sensor = Vector3::new(1.0, 2.0, 3.0);
        let ground = Plane {
            normal: Vector3::z(),
            offset: 0.0,
        };
        let board_x = Plane {
            normal: Vector3::y(),
            offset: 0.0,
        };
        let board_y = Plane {
            normal: -Vector3::x(),
            offset: 0.0,
        };
        let f = Frame321::build(&[ground, board_x, board_y], &sensor, 30.0).unwrap();
        assert!(
            (f.x - Vector3::x()).norm() < 1e-12
                && (f.y - Vector3::y()).norm() < 1e-12
                && (f.z - Vector3::z()).norm() < 1e-12
        );
        assert!(f.origin.norm() < 1e-12);
        assert_eq!(
            Frame321::build(&[ground, board_y, board_x], &sensor, 30.0).unwrap_err(),
            FrameError::WrongWayRound
        );
        let tilted = Plane {
            normal: Vector3::new(0.2, 1.0, 0.0).normalize(),
            offset: 0.0,
        };
        match Frame321::build(&[ground, board_x, tilted], &sensor, 30.0).unwrap_err() {
            FrameError::NearParallel(a, b, angle) => {
                assert_eq!((a, b), (ROLE_NAMES[1], ROLE_NAMES[2]));
                assert!((angle - 0.2f64.atan().to_degrees()).abs() < 1e-9);
            }
            e => panic!("{e}"),
        }
        let through = Plane {
            normal: Vector3::z(),
            offset: 3.0,
        };
        assert!(matches!(
            Frame321::build(&[through, board_x, board_y], &sensor, 30.0),
            Err(FrameError::SensorOnPlane(..))
        ));
    }
}
