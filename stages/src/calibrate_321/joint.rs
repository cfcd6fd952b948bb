//! The joint least-squares fit of three planes and the scanner's range offset b.
//!
//! Every point is `p = o + range * d` (o the beam origin, d the beam direction in R). With
//! `measured range = true range + b` the true point is `q = p - b d`. b is observable because
//! the planes are seen over a range of incidence angles: a point moves b along its own beam,
//! i.e. `b cos(incidence)` off its plane.
//!
//! 1. Start ([`Moments`], [`best_offset`]): for a fixed b each plane is the total least
//!    squares plane of its corrected points, so the orthogonal-residual minimum over b is the
//!    minimum of the profile `S(b) = sum_k lambda_min(scatter_k(b))`, with
//!    `scatter_k(b) = S_pp - b (S_pd + S_pd^T) + b^2 S_dd` from moments gathered once.
//! 2. Estimate ([`fit_in_range`]): the scanner's noise is along the beam, and orthogonal
//!    residuals of such points bias a plane fit at the sigma^2 level (0.3 mm in b at 12 mm
//!    noise, measured). So the final fit is Gauss-Newton on the range residual
//!    `e = (n . p - offset) / (n . d) - b` (measured range minus the range at which the beam
//!    meets the plane), which is the maximum-likelihood residual for range noise, over every
//!    point, in f64 with parallel reductions.
//!
//! Optionally the range error also has a part linear in the SICK beam angle theta:
//! `measured = true + b + s (theta - 90 deg)` (some units drift by a few mm across the fan).
//! The ground, seen over the whole fan, makes s observable; it is one more column of the same
//! Gauss-Newton fit.
//!
//! The 1-sigma of all parameters is the sandwich `H^-1 (sum e^2 J J^T) H^-1` at the optimum
//! (robust to noise that varies with range or incidence).

use bedscan_pipeline::parallel::ordered_fold;
use nalgebra::{DMatrix, Matrix3, SymmetricEigen, Vector3};

use super::frame::Plane;

/// Per-point access to the calibration cloud: the point and its beam direction in R.
pub struct Beams<'a> {
    pub x: &'a [f32],
    pub y: &'a [f32],
    pub z: &'a [f32],
    /// Per-point platform angle alpha and SICK beam angle theta (degrees); `None` when the
    /// range offset is not estimated (directions are then zero).
    pub directions: Option<(&'a [f32], &'a [f32])>,
}

impl Beams<'_> {
    #[inline]
    pub fn point(&self, i: usize) -> Vector3<f64> {
        Vector3::new(self.x[i] as f64, self.y[i] as f64, self.z[i] as f64)
    }

    /// d = Rz(alpha) (0, cos theta, sin theta) (frames.md "Beam direction in L", "L to R").
    #[inline]
    pub fn direction(&self, i: usize) -> Vector3<f64> {
        let Some((alpha_deg, beam_angle_deg)) = self.directions else {
            return Vector3::zeros();
        };
        let (sa, ca) = (alpha_deg[i] as f64).to_radians().sin_cos();
        let (st, ct) = (beam_angle_deg[i] as f64).to_radians().sin_cos();
        Vector3::new(-sa * ct, ca * ct, st)
    }

    /// The SICK beam angle minus 90 deg (straight ahead), degrees: what the range slope
    /// multiplies. 0 without directions.
    #[inline]
    pub fn angle_from_ahead_deg(&self, i: usize) -> f64 {
        self.directions
            .map_or(0.0, |(_, beam_angle_deg)| beam_angle_deg[i] as f64 - 90.0)
    }
}

/// The scanner's systematic range error: `offset_m + slope_m_per_deg (theta - 90 deg)`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RangeBias {
    pub offset_m: f64,
    pub slope_m_per_deg: f64,
}

impl RangeBias {
    /// The error of point `i`'s range, metres.
    #[inline]
    pub fn at(&self, beams: &Beams, i: usize) -> f64 {
        self.offset_m + self.slope_m_per_deg * beams.angle_from_ahead_deg(i)
    }
}

/// Centred first and second moments of the points p and directions d of one plane.
#[derive(Clone, Debug)]
pub struct Moments {
    pub mean_p: Vector3<f64>,
    pub mean_d: Vector3<f64>,
    /// sum (p - mean_p)(p - mean_p)^T
    pub s_pp: Matrix3<f64>,
    /// sum (p - mean_p)(d - mean_d)^T
    pub s_pd: Matrix3<f64>,
    /// sum (d - mean_d)(d - mean_d)^T
    pub s_dd: Matrix3<f64>,
}

type Sums = (Matrix3<f64>, Matrix3<f64>, Matrix3<f64>);

fn add_sums(a: Sums, b: Sums) -> Sums {
    (a.0 + b.0, a.1 + b.1, a.2 + b.2)
}

impl Moments {
    /// Two passes (means, then centred sums) keep the sums exact far from the origin.
    pub fn gather(beams: &Beams, indices: &[u32]) -> Moments {
        let count = indices.len();
        let zero = || (Vector3::zeros(), Vector3::zeros());
        // Fixed chunks in order (`ordered_fold`): the same sums at any number of threads.
        let (sp, sd) = ordered_fold(
            indices,
            zero,
            |(sp, sd), &i| {
                (
                    sp + beams.point(i as usize),
                    sd + beams.direction(i as usize),
                )
            },
            |a, b| (a.0 + b.0, a.1 + b.1),
        );
        let n = count.max(1) as f64;
        let (mean_p, mean_d) = (sp / n, sd / n);
        let zero3 = || (Matrix3::zeros(), Matrix3::zeros(), Matrix3::zeros());
        let (s_pp, s_pd, s_dd) = ordered_fold(
            indices,
            zero3,
            |acc, &i| {
                let p = beams.point(i as usize) - mean_p;
                let d = beams.direction(i as usize) - mean_d;
                add_sums(
                    acc,
                    (p * p.transpose(), p * d.transpose(), d * d.transpose()),
                )
            },
            add_sums,
        );
        Moments {
            mean_p,
            mean_d,
            s_pp,
            s_pd,
            s_dd,
        }
    }

    /// Scatter matrix of the corrected points q = p - b d.
    pub fn scatter(&self, b: f64) -> Matrix3<f64> {
        self.s_pp - (self.s_pd + self.s_pd.transpose()) * b + self.s_dd * (b * b)
    }

    /// The TLS plane of the corrected points and its eigen-decomposition.
    pub fn plane(&self, b: f64) -> PlaneAt {
        let eig = SymmetricEigen::new(self.scatter(b));
        let mut order = [0usize, 1, 2];
        order.sort_by(|&a, &c| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[c]));
        let normal = eig.eigenvectors.column(order[0]).normalize();
        let centroid = self.mean_p - self.mean_d * b;
        PlaneAt {
            plane: Plane {
                normal,
                offset: normal.dot(&centroid),
            },
            centroid,
            tangents: [
                eig.eigenvectors.column(order[1]).normalize(),
                eig.eigenvectors.column(order[2]).normalize(),
            ],
            eigenvalues: order.map(|k| eig.eigenvalues[k].max(0.0)),
        }
    }
}

/// A plane fitted at a given b.
#[derive(Clone, Debug)]
pub struct PlaneAt {
    pub plane: Plane,
    pub centroid: Vector3<f64>,
    /// In-plane eigenvectors of the scatter (used as the normal's perturbation basis).
    pub tangents: [Vector3<f64>; 2],
    /// Scatter eigenvalues, ascending: [0] is the residual sum of squares.
    pub eigenvalues: [f64; 3],
}

/// Minimises the profile S(b) over [-b_max, b_max]: a grid scan, then golden section in the
/// best grid cell. S is smooth; the grid guards against a poor start.
pub fn best_offset(moments: &[Moments], b_max: f64) -> f64 {
    let cost = |b: f64| {
        moments
            .iter()
            .map(|m| m.plane(b).eigenvalues[0])
            .sum::<f64>()
    };
    const STEPS: usize = 80;
    let step = 2.0 * b_max / STEPS as f64;
    let (mut best_k, mut best) = (0, f64::INFINITY);
    for k in 0..=STEPS {
        let c = cost(-b_max + k as f64 * step);
        if c < best {
            (best_k, best) = (k, c);
        }
    }
    let center = -b_max + best_k as f64 * step;
    let (mut lo, mut hi) = ((center - step).max(-b_max), (center + step).min(b_max));
    let ratio = (5f64.sqrt() - 1.0) / 2.0;
    let (mut x1, mut x2) = (hi - ratio * (hi - lo), lo + ratio * (hi - lo));
    let (mut f1, mut f2) = (cost(x1), cost(x2));
    // 1e-8 m is far below anything the data can resolve.
    while hi - lo > 1e-8 {
        if f1 < f2 {
            hi = x2;
            (x2, f2) = (x1, f1);
            x1 = hi - ratio * (hi - lo);
            f1 = cost(x1);
        } else {
            lo = x1;
            (x1, f1) = (x2, f2);
            x2 = lo + ratio * (hi - lo);
            f2 = cost(x2);
        }
    }
    (lo + hi) / 2.0
}

/// The plane tilted by `delta[0..2]` along `tangents` about `centroid` and shifted by
/// `delta[2]` along its normal (the covariance's basis).
pub fn perturbed(pa: &PlaneAt, delta: [f64; 3]) -> Plane {
    let shift = -pa.plane.distance(&pa.centroid);
    let normal =
        (pa.plane.normal + pa.tangents[0] * delta[0] + pa.tangents[1] * delta[1]).normalize();
    Plane {
        normal,
        offset: normal.dot(&pa.centroid) + shift + delta[2],
    }
}

/// One plane of the range-space fit: `normal . p = normal . centroid + shift`, with the
/// normal's perturbation basis. `centroid` is fixed while iterating (it only conditions the
/// offset).
fn plane_through(normal: Vector3<f64>, centroid: Vector3<f64>, shift: f64) -> PlaneAt {
    let helper = if normal.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let t1 = normal.cross(&helper).normalize();
    let t2 = normal.cross(&t1);
    PlaneAt {
        plane: Plane {
            normal,
            offset: normal.dot(&centroid) + shift,
        },
        centroid,
        tangents: [t1, t2],
        eigenvalues: [0.0; 3],
    }
}

/// Per-plane sums of one Gauss-Newton pass over (tilt 1, tilt 2, shift, b, s).
#[derive(Clone, Copy)]
struct RangeSums {
    jtj: nalgebra::Matrix5<f64>,
    jte: nalgebra::Vector5<f64>,
    /// sum e^2 J J^T: the "meat" of the sandwich covariance.
    meat: nalgebra::Matrix5<f64>,
    sse_range: f64,
    sse_normal: f64,
    count: usize,
}

impl RangeSums {
    fn zero() -> Self {
        RangeSums {
            jtj: nalgebra::Matrix5::zeros(),
            jte: nalgebra::Vector5::zeros(),
            meat: nalgebra::Matrix5::zeros(),
            sse_range: 0.0,
            sse_normal: 0.0,
            count: 0,
        }
    }
    fn add(mut self, o: RangeSums) -> Self {
        self.jtj += o.jtj;
        self.jte += o.jte;
        self.meat += o.meat;
        self.sse_range += o.sse_range;
        self.sse_normal += o.sse_normal;
        self.count += o.count;
        self
    }
}

/// The residual of a point in range units: measured range minus the range at which its beam
/// meets the plane, minus b: `e = (n . p - offset) / (n . d) - b`. Range noise is the
/// scanner's noise, so this is the maximum-likelihood residual; orthogonal residuals of points
/// whose noise is along their beams bias a plane fit at the sigma^2 level.
#[inline]
pub fn range_residual(plane: &Plane, p: &Vector3<f64>, d: &Vector3<f64>, b: f64) -> Option<f64> {
    let c = plane.normal.dot(d);
    (c.abs() > 1e-6).then(|| plane.distance(p) / c - b)
}

/// Which parts of the range error [`fit_in_range`] estimates (the others stay at the start).
#[derive(Clone, Copy, Debug)]
pub struct Estimate {
    pub offset: bool,
    pub slope: bool,
}

/// The result of [`fit_in_range`].
pub struct RangeFit {
    pub planes: Vec<PlaneAt>,
    pub bias: RangeBias,
    /// Covariance of (tilt 1, tilt 2, shift) per plane, then b and s when estimated
    /// (sandwich).
    pub covariance: Option<DMatrix<f64>>,
    /// Per plane: points used, RMS in range (m), RMS orthogonal to the plane (m).
    pub stats: Vec<(usize, f64, f64)>,
    pub iterations: usize,
}

/// Gauss-Newton over the range residuals of every point of every plane, jointly with the
/// parts of the range error in `estimate`. Points seen more obliquely than
/// `min_cos_incidence` are skipped (their footprint is long and their range residual
/// leverages the normal too much).
pub fn fit_in_range(
    beams: &Beams,
    sets: &[Vec<u32>],
    start: &[Plane],
    start_bias: RangeBias,
    estimate: Estimate,
    min_cos_incidence: f64,
) -> RangeFit {
    let mut planes: Vec<PlaneAt> = start
        .iter()
        .zip(sets)
        .map(|(pl, set)| {
            let mean = set
                .iter()
                .fold(Vector3::zeros(), |a, &i| a + beams.point(i as usize))
                / set.len().max(1) as f64;
            plane_through(pl.normal, mean, -pl.distance(&mean))
        })
        .collect();
    let mut bias = start_bias;
    // Parameters: 3 per plane, then b, then s (those estimated). Column 3 of a point's
    // Jacobian is b's, column 4 s'.
    let plane_params = 3 * planes.len();
    let globals: Vec<usize> = [(3, estimate.offset), (4, estimate.slope)]
        .into_iter()
        .filter_map(|(column, on)| on.then_some(column))
        .collect();
    let np = plane_params + globals.len();
    let index = |k: usize, a: usize| -> Option<usize> {
        if a < 3 {
            Some(3 * k + a)
        } else {
            globals
                .iter()
                .position(|&c| c == a)
                .map(|g| plane_params + g)
        }
    };
    let mut iterations = 0;
    loop {
        iterations += 1;
        let sums: Vec<RangeSums> = planes
            .iter()
            .zip(sets)
            .map(|(pa, set)| {
                ordered_fold(
                    set,
                    RangeSums::zero,
                    |mut acc, &i| {
                        let i = i as usize;
                        let (p, d) = (beams.point(i), beams.direction(i));
                        let c = pa.plane.normal.dot(&d);
                        if c.abs() < min_cos_incidence {
                            return acc;
                        }
                        let b = bias.at(beams, i);
                        let e = pa.plane.distance(&p) / c - b;
                        // The point where the beam meets the plane, relative to the centroid.
                        let x = p - d * (e + b) - pa.centroid;
                        let j = nalgebra::Vector5::new(
                            pa.tangents[0].dot(&x) / c,
                            pa.tangents[1].dot(&x) / c,
                            -1.0 / c,
                            -1.0,
                            -beams.angle_from_ahead_deg(i),
                        );
                        let jjt = j * j.transpose();
                        acc.jtj += jjt;
                        acc.jte += j * e;
                        acc.meat += jjt * (e * e);
                        acc.sse_range += e * e;
                        acc.sse_normal += (e * c) * (e * c);
                        acc.count += 1;
                        acc
                    },
                    RangeSums::add,
                )
            })
            .collect();
        let mut h = DMatrix::<f64>::zeros(np, np);
        let mut g = nalgebra::DVector::<f64>::zeros(np);
        let mut meat = DMatrix::<f64>::zeros(np, np);
        for (k, s) in sums.iter().enumerate() {
            for a in 0..5 {
                let Some(ia) = index(k, a) else { continue };
                g[ia] += s.jte[a];
                for c in 0..5 {
                    let Some(ic) = index(k, c) else { continue };
                    h[(ia, ic)] += s.jtj[(a, c)];
                    meat[(ia, ic)] += s.meat[(a, c)];
                }
            }
        }
        let stats = sums
            .iter()
            .map(|s| {
                (
                    s.count,
                    (s.sse_range / s.count.max(1) as f64).sqrt(),
                    (s.sse_normal / s.count.max(1) as f64).sqrt(),
                )
            })
            .collect();
        let Some(h_inv) = h.clone().try_inverse() else {
            return RangeFit {
                planes,
                bias,
                covariance: None,
                stats,
                iterations,
            };
        };
        let step = -(&h_inv * g);
        // Converged (or out of iterations): the covariance belongs to the current estimate.
        if step.amax() < 1e-10 || iterations >= 20 {
            let covariance = Some(&h_inv * meat * &h_inv);
            return RangeFit {
                planes,
                bias,
                covariance,
                stats,
                iterations,
            };
        }
        for (k, pa) in planes.iter_mut().enumerate() {
            let moved = perturbed(pa, [step[3 * k], step[3 * k + 1], step[3 * k + 2]]);
            *pa = plane_through(moved.normal, pa.centroid, -moved.distance(&pa.centroid));
        }
        if let Some(i) = index(0, 3) {
            bias.offset_m += step[i];
        }
        if let Some(i) = index(0, 4) {
            bias.slope_m_per_deg += step[i];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// x, y, z, alpha, theta columns.
    type Columns = (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>);

    /// Points of one plane seen from the origin along known beams, with a range bias.
    fn biased_plane(
        normal: Vector3<f64>,
        offset: f64,
        bias: f64,
        alphas: &[f32],
        thetas: &[f32],
    ) -> Columns {
        let (mut x, mut y, mut z, mut a, mut t) = (vec![], vec![], vec![], vec![], vec![]);
        for &alpha in alphas {
            for &theta in thetas {
                let beams = Beams {
                    x: &[0.0],
                    y: &[0.0],
                    z: &[0.0],
                    directions: Some((&[alpha], &[theta])),
                };
                let d = beams.direction(0);
                let denom = normal.dot(&d);
                if denom.abs() < 0.2 {
                    continue;
                }
                let range = offset / denom;
                if range <= 0.0 {
                    continue;
                }
                let p = d * (range + bias);
                x.push(p.x as f32);
                y.push(p.y as f32);
                z.push(p.z as f32);
                a.push(alpha);
                t.push(theta);
            }
        }
        (x, y, z, a, t)
    }

    #[test]
    fn noiseless_bias_is_recovered_by_the_profile_and_by_gauss_newton() {
        let alphas: Vec<f32> = (0..60).map(|k| k as f32 * 3.0).collect();
        let thetas: Vec<f32> = (0..100).map(|k| -45.0 + k as f32 * 2.7).collect();
        let truth = [
            (Vector3::new(0.05, 0.02, 1.0).normalize(), 2.5),
            (Vector3::new(1.0, 0.1, 0.0).normalize(), 1.8),
            (Vector3::new(-0.1, 1.0, 0.05).normalize(), 1.2),
        ];
        let (mut x, mut y, mut z, mut a, mut t, mut sets) =
            (vec![], vec![], vec![], vec![], vec![], vec![]);
        for (n, d) in truth {
            let (px, py, pz, pa, pt) = biased_plane(n, d, 0.02, &alphas, &thetas);
            sets.push((x.len() as u32..(x.len() + px.len()) as u32).collect::<Vec<u32>>());
            x.extend(px);
            y.extend(py);
            z.extend(pz);
            a.extend(pa);
            t.extend(pt);
        }
        let beams = Beams {
            x: &x,
            y: &y,
            z: &z,
            directions: Some((&a, &t)),
        };
        let moments: Vec<Moments> = sets.iter().map(|s| Moments::gather(&beams, s)).collect();
        let b = best_offset(&moments, 0.1);
        assert!((b - 0.02).abs() < 1e-4, "profile b = {b}");
        // Without the offset the bent planes fit much worse than with it.
        let with: f64 = moments.iter().map(|m| m.plane(b).eigenvalues[0]).sum();
        let without: f64 = moments.iter().map(|m| m.plane(0.0).eigenvalues[0]).sum();
        assert!(without > 100.0 * with.max(1e-12), "{without} vs {with}");
        // Gauss-Newton from a rough start (the planes at b = 0, b = 0) lands on the truth.
        let start: Vec<Plane> = moments.iter().map(|m| m.plane(0.0).plane).collect();
        let only_offset = Estimate {
            offset: true,
            slope: false,
        };
        let fit = fit_in_range(
            &beams,
            &sets,
            &start,
            RangeBias::default(),
            only_offset,
            0.2,
        );
        assert!(
            (fit.bias.offset_m - 0.02).abs() < 1e-5,
            "GN b = {}",
            fit.bias.offset_m
        );
        assert!(fit.iterations < 10, "{} iterations", fit.iterations);
        for (pa, (n, d)) in fit.planes.iter().zip(truth) {
            assert!(pa.plane.normal.dot(&n).abs() > 1.0 - 1e-9);
            assert!((pa.plane.offset.abs() - d).abs() < 1e-5);
        }
        let cov = fit.covariance.unwrap();
        assert!(cov.iter().all(|v| v.is_finite()) && cov[(9, 9)] < 1e-10);
        // With b held at 0 the fit has 9 parameters and keeps b = 0.
        let none = Estimate {
            offset: false,
            slope: false,
        };
        let fixed = fit_in_range(&beams, &sets, &start, RangeBias::default(), none, 0.2);
        assert_eq!(fixed.bias, RangeBias::default());
        assert_eq!(fixed.covariance.unwrap().nrows(), 9);
        // Estimating a slope too finds none here (11 parameters).
        let both = Estimate {
            offset: true,
            slope: true,
        };
        let fit = fit_in_range(&beams, &sets, &start, RangeBias::default(), both, 0.2);
        assert!((fit.bias.offset_m - 0.02).abs() < 1e-5);
        assert!(fit.bias.slope_m_per_deg.abs() < 1e-7);
        assert_eq!(fit.covariance.unwrap().nrows(), 11);
    }
}
