//! Test-only calibration sweeps: a ground and two hung boards seen by an LMS1xx on a rotating
//! platform, ray-cast beam by beam (every beam its own alpha), with range noise, a constant
//! range bias and dust. W is the scene frame: ground z = 0, board 2 contains the x axis,
//! board 3 passes through the origin, so the true W is known exactly whatever the board tilts.

use bedscan_pipeline::{Frame, PointCloud};
use nalgebra::{Matrix3, Matrix4, Rotation3, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::frame::{nearest_rotation, pose};

/// The two LMS1xx modes: (beams, step deg, scan rate Hz).
pub const MODE_025_25HZ: (usize, f64, f64) = (1081, 0.25, 25.0);
pub const MODE_05_50HZ: (usize, f64, f64) = (541, 0.5, 50.0);

#[derive(Clone, Debug)]
pub struct Sweep {
    pub seed: u64,
    pub mode: (usize, f64, f64),
    /// Platform rate, deg/s, over a half turn.
    pub rate_deg_s: f64,
    pub sigma_m: f64,
    pub bias_m: f64,
    pub dust: f64,
    /// Board tilts (deg): board 2 about x (stays on the x axis), board 3 about z and y.
    pub tilt_deg: f64,
    /// Extra: a second board parallel to board 2 (near-parallel refusal tests), its angle to
    /// board 2 in degrees.
    pub extra_board_deg: Option<f64>,
    /// Leave board 3 out (missing-board tests).
    pub without_board_y: bool,
}

impl Sweep {
    pub fn new(seed: u64, mode: (usize, f64, f64), bias_m: f64) -> Self {
        Sweep {
            seed,
            mode,
            rate_deg_s: 30.0,
            sigma_m: 0.012,
            bias_m,
            dust: 0.01,
            tilt_deg: 2.0,
            extra_board_deg: None,
            without_board_y: false,
        }
    }
}

pub struct Generated {
    pub cloud: PointCloud,
    /// The true p_R = rotation_from_world * p_W.
    pub rotation_from_world: Matrix4<f64>,
    /// Plane ids of the boards (board 2, board 3) as written in the cloud.
    pub board_ids: [u16; 2],
}

struct Surface {
    normal: Vector3<f64>,
    point: Vector3<f64>,
    /// In-plane bounds: (axis, min, max) twice.
    bounds: [(Vector3<f64>, f64, f64); 2],
    id: u16,
}

impl Surface {
    fn hit(&self, o: &Vector3<f64>, d: &Vector3<f64>) -> Option<f64> {
        let denom = self.normal.dot(d);
        if denom.abs() < 1e-9 {
            return None;
        }
        let t = self.normal.dot(&(self.point - o)) / denom;
        if t <= 0.05 {
            return None;
        }
        let p = o + d * t;
        self.bounds
            .iter()
            .all(|(axis, lo, hi)| (*lo..=*hi).contains(&axis.dot(&(p - self.point))))
            .then_some(t)
    }
}

fn board(normal: Vector3<f64>, along: Vector3<f64>, along_range: (f64, f64), id: u16) -> Surface {
    let up = normal.cross(&along).normalize();
    let up = if up.z < 0.0 { -up } else { up };
    let along = up.cross(&normal).normalize();
    let along = if along.dot(&Vector3::new(1.0, 1.0, 0.0)) < 0.0 {
        -along
    } else {
        along
    };
    Surface {
        normal,
        point: Vector3::zeros(),
        bounds: [(along, along_range.0, along_range.1), (up, 0.35, 2.35)],
        id,
    }
}

pub fn generate(s: &Sweep) -> Generated {
    let mut rng = ChaCha8Rng::seed_from_u64(s.seed);
    let noise = Normal::new(0.0, s.sigma_m).unwrap();
    let mut jitter = |scale: f64| (rng.random::<f64>() * 2.0 - 1.0) * scale;
    // The paper's pose (its printed T_RW, orthonormalised), perturbed a few degrees per seed.
    let paper = Matrix3::new(
        0.017, -0.998, 0.010, -0.999, -0.017, -0.017, 0.017, -0.009, -0.999,
    );
    let tilt = Rotation3::new(Vector3::new(jitter(0.05), jitter(0.05), jitter(0.3))).into_inner();
    let rot_rw = nearest_rotation(&paper).unwrap() * tilt;
    let sensor_w = Vector3::new(1.3 + jitter(0.2), 1.1 + jitter(0.2), 2.7 + jitter(0.1));
    let t_rw = pose(&rot_rw, &(-(rot_rw * sensor_w)));
    let rot_wr = rot_rw.transpose();
    let t_wr = -(rot_wr * t_rw.fixed_view::<3, 1>(0, 3));

    let tilt = s.tilt_deg.to_radians();
    // Board 2 keeps the x axis: its normal only tilts about x.
    let a2 = jitter(tilt);
    let n2 = Vector3::new(0.0, a2.cos(), a2.sin());
    let (b3, c3) = (jitter(tilt), jitter(tilt));
    let n3 = Vector3::new(b3.cos() * c3.cos(), b3.sin() * c3.cos(), c3.sin());
    let board_ids: [u16; 2] = if s.seed.is_multiple_of(2) {
        [2, 3]
    } else {
        [3, 2]
    };
    let ground = Surface {
        normal: Vector3::z(),
        point: Vector3::new(1.0, 1.0, 0.0),
        bounds: [(Vector3::x(), -5.0, 5.0), (Vector3::y(), -5.0, 5.0)],
        id: 1,
    };
    let mut surfaces = vec![ground, board(n2, Vector3::x(), (0.3, 2.3), board_ids[0])];
    if !s.without_board_y {
        surfaces.push(board(n3, Vector3::y(), (0.3, 2.3), board_ids[1]));
    }
    if let Some(angle) = s.extra_board_deg {
        // A second board hanging beside board 2, turned by `angle` about the vertical.
        let a = angle.to_radians();
        let n = Vector3::new(-a.sin(), a.cos(), 0.0);
        let mut extra = board(n, Vector3::x(), (2.6, 4.6), 4);
        extra.point = Vector3::new(0.0, 0.15, 0.0);
        surfaces.push(extra);
    }

    let (beams, step, rate_hz) = s.mode;
    let scans = (180.0 / s.rate_deg_s * rate_hz) as usize;
    let dt_beam = step / 360.0 / rate_hz;
    let r_platform = 0.0168;
    let (mut x, mut y, mut z) = (vec![], vec![], vec![]);
    let (mut alpha_col, mut theta_col, mut range_col, mut ids) = (vec![], vec![], vec![], vec![]);
    for scan in 0..scans {
        let t_scan = scan as f64 / rate_hz;
        for beam in 0..beams {
            let alpha = (s.rate_deg_s * (t_scan + beam as f64 * dt_beam)).to_radians();
            let theta = (-45.0 + beam as f64 * step).to_radians();
            let (sa, ca) = alpha.sin_cos();
            let o_r = Vector3::new(ca * r_platform, sa * r_platform, 0.0);
            let d_r = Vector3::new(-sa * theta.cos(), ca * theta.cos(), theta.sin());
            let (o_w, d_w) = (rot_wr * o_r + t_wr, rot_wr * d_r);
            let Some((t, surface)) = surfaces
                .iter()
                .filter_map(|sf| sf.hit(&o_w, &d_w).map(|t| (t, sf)))
                .min_by(|a, b| a.0.total_cmp(&b.0))
            else {
                continue;
            };
            let dusty = rng.random::<f64>() < s.dust;
            let range = if dusty {
                0.3 + rng.random::<f64>() * (t - 0.3).max(0.0)
            } else {
                t + s.bias_m + noise.sample(&mut rng)
            };
            let p_r = o_r + d_r * range;
            let p_w = rot_wr * p_r + t_wr;
            // RANSAC-like labels: a beam on a surface keeps its plane when it lies in the band
            // around the (biased) surface; dust joins any plane it happens to lie close to.
            let id = if dusty {
                surfaces
                    .iter()
                    .find(|sf| sf.normal.dot(&(p_w - sf.point)).abs() < 0.04)
                    .map_or(0, |sf| sf.id)
            } else if ((range - t - s.bias_m) * surface.normal.dot(&d_w)).abs() < 3.5 * s.sigma_m {
                surface.id
            } else {
                0
            };
            x.push(p_r.x as f32);
            y.push(p_r.y as f32);
            z.push(p_r.z as f32);
            alpha_col.push(alpha.to_degrees() as f32);
            theta_col.push(theta.to_degrees() as f32);
            range_col.push(range as f32);
            ids.push(id);
        }
    }
    let mut cloud = PointCloud::from_xyz(Frame::Rotation, x, y, z);
    cloud.alpha_deg = Some(alpha_col.into());
    cloud.beam_angle_deg = Some(theta_col.into());
    cloud.range_m = Some(range_col.into());
    cloud.plane_id = Some(ids.into());
    Generated {
        cloud,
        rotation_from_world: t_rw,
        board_ids,
    }
}
