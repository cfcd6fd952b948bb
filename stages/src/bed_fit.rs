//! Fits used by `bed_corners`: a plane fit that models the scanner's noise along the beams,
//! and a robust estimate of a board's top edge.
//!
//! **Why not plain TLS.** A LiDAR point is `p = o + (range + e) d` with the error `e` along the
//! beam `d`, not isotropic. Total least squares minimises orthogonal distances, so it treats
//! the noise as if it were isotropic; on a wall seen obliquely the beams cross the wall at
//! different angles across it, the orthogonal spread grows with `|n . d|`, and the fitted
//! normal tilts toward the beams (a ~1 mm change of a heavy bed's length). Here the residual
//! is measured along the beam, `e_i = (n . p_i - c) / (n . d_i)` (the range error that puts
//! the point on the plane), which is the maximum-likelihood fit for Gaussian range noise,
//! solved by Gauss-Newton from the TLS start. Its covariance gives the plane's 1-sigma.

use bedscan_pipeline::geom::fit_plane;
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

/// A plane fitted along the beams, with its uncertainty.
#[derive(Clone, Debug)]
pub struct RayPlane {
    /// Unit normal (orientation as chosen by the caller's `orient`).
    pub normal: Vector3<f64>,
    /// `normal . p = offset` on the plane (metres).
    pub offset: f64,
    /// Two unit vectors spanning the plane; `covariance` is expressed with them.
    pub tangent: [Vector3<f64>; 2],
    /// Covariance of (rotation of the normal toward `tangent[0]`, toward `tangent[1]`
    /// (radians), offset (metres)).
    pub covariance: Matrix3<f64>,
    /// Points used in the final fit (after trimming outliers).
    pub used: usize,
    /// RMS of the range residuals along the beams (metres): the scanner's noise estimate.
    pub sigma_range_m: f64,
    /// RMS of the orthogonal distances (metres).
    pub rms_m: f64,
    /// Standard deviations of the points along the plane's two main in-plane axes, metres
    /// (how wide and long the surface is; small = too thin to define a plane).
    pub spread_m: [f64; 2],
}

impl RayPlane {
    /// The plane moved by a tangent perturbation `delta` = (rot0, rot1, offset).
    pub fn perturbed(&self, delta: &Vector3<f64>) -> (Vector3<f64>, f64) {
        let n = (self.normal + self.tangent[0] * delta[0] + self.tangent[1] * delta[1]).normalize();
        (n, self.offset + delta[2])
    }

    pub fn distance(&self, p: &Vector3<f64>) -> f64 {
        self.normal.dot(p) - self.offset
    }
}

/// How a plane is fitted.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum FitModel {
    /// Residuals along the beams from `sensor` (the scanner's noise model).
    Rays { sensor: [f64; 3] },
    /// Orthogonal residuals (when the beam geometry is unknown).
    Tls,
}

/// Fits a plane to `points`. `orient` is a direction the normal should point along
/// (`normal . orient >= 0`). Outliers beyond `trim_sigma` robust sigmas are dropped and the
/// plane refitted, first on orthogonal distances, then on the model's own residuals. Returns
/// `None` when fewer than 3 points or a degenerate set remain.
pub fn fit_plane_model(
    points: &[Vector3<f64>],
    model: FitModel,
    orient: Vector3<f64>,
    trim_sigma: f64,
) -> Option<RayPlane> {
    // Each point's beam direction is computed once here, not on every Gauss-Newton step and
    // trimming pass (the floor's ~10^5 points go through some twenty of them): the same
    // function of the same point, so the same bits. The passes keep indices into it, not
    // copies (fresh multi-megabyte copies cost more in page faults than the sums).
    let samples: Vec<Sample> = points
        .par_iter()
        .map(|p| Sample {
            p: *p,
            d: beam(p, model),
        })
        .collect();
    let set = Samples(&samples);
    let all: Vec<u32> = (0..points.len() as u32).collect();
    // The beam model's residual (orthogonal distance / cos of the incidence) can be lowered
    // by tilting the plane away from the beams: on a face seen at grazing incidence a few
    // stray points of a neighbouring surface, with residuals amplified by 1 / cos, would pull
    // it by degrees before they could be trimmed. So the set is cleaned on a plain fit first.
    let start = solve(set, &all, FitModel::Tls, orient, None)?;
    let (kept, start) = trimmed(set, all, FitModel::Tls, orient, trim_sigma, start)?;
    if model == FitModel::Tls {
        return finish(set, &kept, model, start.0, start.1);
    }
    let start = solve(set, &kept, model, orient, Some(start))?;
    let (kept, (normal, offset)) = trimmed(set, kept, model, orient, trim_sigma, start)?;
    finish(set, &kept, model, normal, offset)
}

/// A point and its beam's unit direction from the sensor (`None` for TLS, or a point at the
/// sensor).
#[derive(Clone, Copy)]
struct Sample {
    p: Vector3<f64>,
    d: Option<Vector3<f64>>,
}

/// The points of one fit; the passes select among them by index.
#[derive(Clone, Copy)]
struct Samples<'a>(&'a [Sample]);

impl<'a> Samples<'a> {
    fn at<'i>(self, idx: &'i [u32]) -> impl Iterator<Item = Vector3<f64>> + Clone + 'i
    where
        'a: 'i,
    {
        let all = self.0;
        idx.iter().map(move |&i| all[i as usize].p)
    }
}

/// A plane as (unit normal, offset): `normal . p = offset`.
type Plane = (Vector3<f64>, f64);

/// Up to two trimming passes with a robust (MAD) scale of `model`'s residuals: each keeps
/// the points of `set` within `trim_sigma` scales of the current plane and refits. Dust
/// and stray points of a neighbouring surface that slipped into the label must not pull it.
/// `kept` indexes the points of the current plane's fit.
fn trimmed(
    set: Samples<'_>,
    mut kept: Vec<u32>,
    model: FitModel,
    orient: Vector3<f64>,
    trim_sigma: f64,
    (mut normal, mut offset): Plane,
) -> Option<(Vec<u32>, Plane)> {
    let points = set.0;
    let mut residuals: Vec<f64> = Vec::new();
    let mut abs: Vec<f64> = Vec::new();
    for _ in 0..2 {
        points
            .par_iter()
            .map(|s| residual(&normal, offset, s, model))
            .collect_into_vec(&mut residuals);
        residuals
            .par_iter()
            .map(|r| r.abs())
            .collect_into_vec(&mut abs);
        let limit = trim_sigma * 1.4826 * median(&mut abs).max(1e-6);
        let next: Vec<u32> = (0..points.len() as u32)
            .filter(|&i| residuals[i as usize].abs() <= limit)
            .collect();
        if next.len() == kept.len() {
            break;
        }
        kept = next;
        (normal, offset) = solve(set, &kept, model, orient, Some((normal, offset)))?;
    }
    Some((kept, (normal, offset)))
}

fn beam(p: &Vector3<f64>, model: FitModel) -> Option<Vector3<f64>> {
    match model {
        FitModel::Rays { sensor } => (p - Vector3::from(sensor)).try_normalize(1e-9),
        FitModel::Tls => None,
    }
}

/// Residual of `s`: along its beam for the ray model, orthogonal for TLS.
fn residual(n: &Vector3<f64>, c: f64, s: &Sample, model: FitModel) -> f64 {
    let ortho = n.dot(&s.p) - c;
    match (model, s.d) {
        // Beams that graze the plane say little about it; clamp so one cannot dominate.
        (FitModel::Rays { .. }, Some(d)) => ortho / clamp_cos(n.dot(&d)),
        _ => ortho,
    }
}

const MIN_COS: f64 = 0.05;

fn clamp_cos(cos: f64) -> f64 {
    if cos.abs() < MIN_COS {
        MIN_COS.copysign(cos)
    } else {
        cos
    }
}

fn tangent_basis(n: &Vector3<f64>) -> [Vector3<f64>; 2] {
    let helper = if n.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let t0 = n.cross(&helper).normalize();
    [t0, n.cross(&t0)]
}

fn oriented(n: Vector3<f64>, c: f64, orient: &Vector3<f64>) -> (Vector3<f64>, f64) {
    if n.dot(orient) < 0.0 {
        (-n, -c)
    } else {
        (n, c)
    }
}

/// Normal equations (J^T J, J^T r, sum r^2) of the ray residuals at plane (n, c), over the
/// points `idx` of `set`.
fn normal_equations(
    set: Samples<'_>,
    idx: &[u32],
    n: &Vector3<f64>,
    c: f64,
    basis: &[Vector3<f64>; 2],
    model: FitModel,
) -> (Matrix3<f64>, Vector3<f64>, f64) {
    // Summed chunk by chunk, then the chunks in order: the same bits on any thread count and
    // in every run (a fold over rayon's adaptive splits is not), so a capture measured twice
    // gives the identical result.
    let points = set.0;
    let chunk_sums: Vec<(Matrix3<f64>, Vector3<f64>, f64)> = idx
        .par_chunks(SUM_CHUNK)
        .map(|chunk| {
            chunk.iter().fold(
                (Matrix3::zeros(), Vector3::zeros(), 0.0),
                |(mut jtj, mut jtr, mut ss), &i| {
                    let s = &points[i as usize];
                    let p = &s.p;
                    let d = match model {
                        FitModel::Rays { .. } => s.d.unwrap_or(*n),
                        FitModel::Tls => *n,
                    };
                    let cos = clamp_cos(n.dot(&d));
                    let ortho = n.dot(p) - c;
                    let r = ortho / cos;
                    // d r / d n = p / cos - ortho d / cos^2, along each tangent direction.
                    let dn = p / cos - d * (ortho / (cos * cos));
                    let j = Vector3::new(dn.dot(&basis[0]), dn.dot(&basis[1]), -1.0 / cos);
                    jtj += j * j.transpose();
                    jtr += j * r;
                    ss += r * r;
                    (jtj, jtr, ss)
                },
            )
        })
        .collect();
    chunk_sums
        .into_iter()
        .fold((Matrix3::zeros(), Vector3::zeros(), 0.0), |a, b| {
            (a.0 + b.0, a.1 + b.1, a.2 + b.2)
        })
}

/// Points per partial sum of [`normal_equations`].
const SUM_CHUNK: usize = 4096;

/// The plane of the points `idx` of `set` under `model`: TLS, or Gauss-Newton on the beam
/// residuals from `start` (or from the TLS plane).
fn solve(
    set: Samples<'_>,
    idx: &[u32],
    model: FitModel,
    orient: Vector3<f64>,
    start: Option<Plane>,
) -> Option<Plane> {
    let (mut n, mut c) = match (model, start) {
        (FitModel::Rays { .. }, Some(start)) => start,
        _ => {
            let tls = fit_plane(set.at(idx))?;
            oriented(tls.normal, tls.offset, &orient)
        }
    };
    if model == FitModel::Tls {
        return Some((n, c));
    }
    // The problem is nearly linear: a few steps converge (to 1e-9 rad and 10 nm).
    for _ in 0..8 {
        let basis = tangent_basis(&n);
        let (jtj, jtr, _) = normal_equations(set, idx, &n, c, &basis, model);
        let step = jtj.try_inverse()? * (-jtr);
        n = (n + basis[0] * step[0] + basis[1] * step[1]).normalize();
        c += step[2];
        if step[0].abs() < 1e-9 && step[1].abs() < 1e-9 && step[2].abs() < 1e-8 {
            break;
        }
    }
    Some(oriented(n, c, &orient))
}

fn finish(
    set: Samples<'_>,
    idx: &[u32],
    model: FitModel,
    normal: Vector3<f64>,
    offset: f64,
) -> Option<RayPlane> {
    let m = idx.len();
    if m < 4 {
        return None;
    }
    let tangent = tangent_basis(&normal);
    let (jtj, _, ss) = normal_equations(set, idx, &normal, offset, &tangent, model);
    let sigma2 = ss / (m - 3) as f64;
    let covariance = jtj.try_inverse()? * sigma2;
    let rms_m = (set
        .at(idx)
        .map(|p| (normal.dot(&p) - offset).powi(2))
        .sum::<f64>()
        / m as f64)
        .sqrt();
    let tls = fit_plane(set.at(idx))?;
    Some(RayPlane {
        normal,
        offset,
        tangent,
        covariance,
        used: m,
        sigma_range_m: sigma2.sqrt(),
        rms_m,
        spread_m: [
            tls.eigenvalues[2].max(0.0).sqrt(),
            tls.eigenvalues[1].max(0.0).sqrt(),
        ],
    })
}

/// Median of `values` (reorders them); 0 for an empty slice.
pub fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mid = values.len() / 2;
    let (_, m, _) = values.select_nth_unstable_by(mid, f64::total_cmp);
    let upper = *m;
    if values.len() % 2 == 1 {
        upper
    } else {
        let lower = values[..mid]
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max);
        0.5 * (lower + upper)
    }
}

/// The top edge of a board: height above the floor and its 1-sigma (metres).
#[derive(Clone, Debug)]
pub struct TopEdge {
    pub height_m: f64,
    /// All of `sigma`'s parts together.
    pub sigma_m: f64,
    pub sigma: EdgeSigma,
    /// Beams (or strip points) that took part in the fit.
    pub beams: usize,
    /// How much the edge moves per metre the face plane moves outward (the mean over the
    /// beams crossing the face within 2 cm of the edge of where they cross it), and where
    /// on the face those beams cross (their mean): the face plane's uncertainty there, times
    /// this lever, is the height's `face_m` part. 0 and the origin for a strip's height.
    pub face_lever: f64,
    pub edge_point: Vector3<f64>,
}

/// The parts of a board height's 1-sigma (metres), independent and added in quadrature.
#[derive(Clone, Copy, Debug, Default)]
pub struct EdgeSigma {
    /// The fit's own: the posterior spread of the edge given the beams' range noise, or the
    /// strip plane's covariance at the strip.
    pub fit_m: f64,
    /// Delete-one-block jackknife over stretches along the board: how much the height
    /// depends on which beams happen to cross near the edge, and on misfits the noise model
    /// does not describe (on the simulator's walls this part is as large as the fit's).
    pub jackknife_m: f64,
    /// What the inner face plane's uncertainty moves the height by.
    pub face_m: f64,
    /// What the floor plane's uncertainty moves the height by, at this board.
    pub floor_m: f64,
}

impl EdgeSigma {
    pub fn total(&self) -> f64 {
        (self.fit_m.powi(2) + self.jackknife_m.powi(2) + self.face_m.powi(2) + self.floor_m.powi(2))
            .sqrt()
    }
}

/// Stretches along a board for the heights' jackknife ([`EdgeSigma::jackknife_m`]).
pub const JACKKNIFE_BLOCKS: usize = 8;

/// The delete-one-block jackknife's standard deviation of the estimates `leave_out` (each
/// without one block).
pub fn jackknife_sigma(leave_out: &[f64]) -> f64 {
    let n = leave_out.len();
    if n < 2 {
        return 0.0;
    }
    let mean = leave_out.iter().sum::<f64>() / n as f64;
    ((n - 1) as f64 / n as f64 * leave_out.iter().map(|x| (x - mean).powi(2)).sum::<f64>()).sqrt()
}

/// What [`top_edge`] needs to know about one board.
pub struct BoardGeometry {
    pub sensor: Vector3<f64>,
    /// Inner face: unit normal pointing out of the bed, `face_normal . p = face_offset`.
    pub face_normal: Vector3<f64>,
    pub face_offset: f64,
    /// Floor: unit normal pointing up, `floor_normal . p = floor_offset`.
    pub floor_normal: Vector3<f64>,
    pub floor_offset: f64,
    /// Unit direction along the board and the span (min, max) of the board's interior part
    /// along it (corners excluded).
    pub along: Vector3<f64>,
    pub span: [f64; 2],
    /// Thickest board top considered (metres).
    pub max_thickness_m: f64,
    /// Range noise (metres), from the face fit.
    pub sigma_range_m: f64,
    /// Starting estimate of the edge's height (metres), e.g. high in the wall's points.
    pub top_guess_m: f64,
}

/// Robust top edge of a board from the beams near it.
///
/// Heights alone cannot separate the edge from the board's top strip (a strip of mass M at
/// height T looks, to first order, like a face reaching T + M / density), and their maximum
/// moves with the noise. But only the *range* is noisy: each beam's direction is exact, so the
/// height `h_f` where a beam crosses the inner face plane is noise-free. For an edge at `T`
/// a beam with `h_f < T` must return the face range; one with `h_f > T` must pass over the
/// face and either land on the top strip (the plane `T` above the floor, within
/// `max_thickness_m` outside the face) or go on beyond the board. The edge is the `T` that
/// minimises the truncated squared range misfit of every beam crossing the face plane near the
/// top (a grid search then a finer one), so every beam counts, dust and all, and nothing
/// depends on the point density.
pub fn top_edge(points: &[Vector3<f64>], g: &BoardGeometry) -> Option<TopEdge> {
    search_top_edge(points, g, true)
}

/// [`top_edge`]'s height alone, without its 1-sigma (which costs nine more searches): for
/// propagating the planes' uncertainty.
pub fn top_edge_height(points: &[Vector3<f64>], g: &BoardGeometry) -> Option<f64> {
    search_top_edge(points, g, false).map(|e| e.height_m)
}

fn search_top_edge(
    points: &[Vector3<f64>],
    g: &BoardGeometry,
    with_sigma: bool,
) -> Option<TopEdge> {
    struct Beam {
        range: f64,
        face_range: f64,
        h_face: f64,
        dir: Vector3<f64>,
        /// Which of [`JACKKNIFE_BLOCKS`] stretches along the board it crosses the face in.
        block: usize,
    }
    let up_s = g.floor_normal.dot(&g.sensor) - g.floor_offset;
    let guess = g.top_guess_m;
    // Only beams crossing the face plane within NEAR_M of the guessed top are ever used
    // (`near`, and `on_face` within it). Most of the sweep's beams cross it far from there:
    // they are ruled out first in exact-enough arithmetic without the square root (the
    // crossing's height and place along the board are ratios of dot products), with a
    // margin a million times the rounding, and the rest are computed as before.
    let depth = g.face_offset - g.face_normal.dot(&g.sensor);
    let (along_s, margin) = (g.along.dot(&g.sensor), 1e-6);
    let crosses_near_top = |v: &Vector3<f64>| {
        let nv = g.face_normal.dot(v);
        if nv <= 0.0 || depth <= 0.0 {
            return false; // a cos <= 0 or a face behind the sensor: dropped below anyway
        }
        let h = up_s + depth * g.floor_normal.dot(v) / nv;
        let a = along_s + depth * g.along.dot(v) / nv;
        (h - guess).abs() < NEAR_M + margin && a >= g.span[0] - margin && a <= g.span[1] + margin
    };
    let beams: Vec<Beam> = points
        .par_iter()
        .filter_map(|p| {
            let v = p - g.sensor;
            if !crosses_near_top(&v) {
                return None;
            }
            let range = v.norm();
            let dir = v / range;
            let cos = g.face_normal.dot(&dir);
            // Beams from the bed's side travel outward through the inner face.
            if cos < 0.05 {
                return None;
            }
            let face_range = (g.face_offset - g.face_normal.dot(&g.sensor)) / cos;
            let q = g.sensor + dir * face_range;
            let a = g.along.dot(&q);
            let share = (a - g.span[0]) / (g.span[1] - g.span[0]);
            let h_face = up_s + g.floor_normal.dot(&dir) * face_range;
            (face_range > 0.0
                && a >= g.span[0]
                && a <= g.span[1]
                && (h_face - guess).abs() < NEAR_M)
                .then(|| Beam {
                    range,
                    face_range,
                    h_face,
                    dir,
                    block: ((share * JACKKNIFE_BLOCKS as f64) as usize).min(JACKKNIFE_BLOCKS - 1),
                })
        })
        .collect();
    let on_face = beams
        .iter()
        .filter(|b| {
            (b.range - b.face_range).abs() < 3.0 * g.sigma_range_m
                && (b.h_face - g.top_guess_m).abs() < 0.15
        })
        .count();
    if on_face < 20 {
        return None;
    }
    let cap = 3.0 * g.sigma_range_m;
    let near = &beams;
    let cost_without = |t: f64, skip: Option<usize>| -> f64 {
        near.iter()
            .filter(|b| Some(b.block) != skip)
            .map(|b| {
                if b.h_face < t {
                    let r = b.range - b.face_range;
                    (r * r).min(cap * cap)
                } else {
                    // Over the face: the top strip at height t, if the beam reaches it within
                    // the board's thickness, else anywhere beyond the face.
                    let down = -g.floor_normal.dot(&b.dir);
                    let strip = if down > 1e-6 {
                        b.face_range + (b.h_face - t) / down
                    } else {
                        f64::INFINITY
                    };
                    let out = g.face_normal.dot(&(g.sensor + b.dir * strip)) - g.face_offset;
                    if out <= g.max_thickness_m && (b.range - strip).abs() < cap {
                        (b.range - strip).powi(2)
                    } else if b.range > b.face_range + cap {
                        0.0
                    } else {
                        cap * cap
                    }
                }
            })
            .sum()
    };
    let cost = |t: f64| cost_without(t, None);
    let best = |skip: Option<usize>| -> f64 {
        let search = |lo: f64, hi: f64, step: f64| -> f64 {
            let n = ((hi - lo) / step).round() as usize;
            (0..=n)
                .into_par_iter()
                .map(|i| lo + i as f64 * step)
                .map(|t| (cost_without(t, skip), t))
                .reduce(
                    || (f64::INFINITY, 0.0),
                    |a, b| if b.0 < a.0 { b } else { a },
                )
                .1
        };
        let coarse = search(guess - 0.1, guess + 0.1, 0.004);
        let medium = search(coarse - 0.005, coarse + 0.005, 0.0005);
        search(medium - 0.0006, medium + 0.0006, 0.0001)
    };
    let t = best(None);
    if !with_sigma {
        return Some(TopEdge {
            height_m: t,
            sigma_m: 0.0,
            sigma: EdgeSigma::default(),
            beams: near.len(),
            face_lever: 0.0,
            edge_point: Vector3::zeros(),
        });
    }
    // Delete-one-block jackknife over stretches along the board: how much the edge depends
    // on which beams happen to cross near it.
    let leave_out: Vec<f64> = (0..JACKKNIFE_BLOCKS).map(|i| best(Some(i))).collect();
    // 1-sigma of the fit itself: the spread of the posterior exp(-misfit / 2 sigma^2) over
    // the edge's height near the least misfit (flat prior). The misfit is truncated and steps
    // where a beam changes side, so a curvature at the minimum would not do: this integrates
    // over the steps. The planes' own uncertainty is added by the caller ([`top_edge`] is
    // re-run on perturbed planes).
    let c0 = cost(t);
    let s2 = g.sigma_range_m * g.sigma_range_m;
    let grid: Vec<(f64, f64)> = (0..=POSTERIOR_STEPS)
        .into_par_iter()
        .map(|i| {
            let x =
                t - POSTERIOR_HALF_M + i as f64 * (2.0 * POSTERIOR_HALF_M / POSTERIOR_STEPS as f64);
            (x, (-(cost(x) - c0) / (2.0 * s2)).exp())
        })
        .collect();
    let total: f64 = grid.iter().map(|(_, w)| w).sum();
    let mean = grid.iter().map(|(x, w)| x * w).sum::<f64>() / total;
    // (The estimate stays the least misfit: the posterior's mean is as good on the
    // simulator's walls and moves with the truncation.)
    let var = grid
        .iter()
        .map(|(x, w)| (x - mean).powi(2) * w)
        .sum::<f64>()
        / total;
    let sigma = EdgeSigma {
        // Not below the finest search step.
        fit_m: var.sqrt().max(0.0001),
        jackknife_m: jackknife_sigma(&leave_out),
        ..Default::default()
    };
    // A beam crosses the face at height up_s + (up . dir) (offset - n . sensor) / (n . dir):
    // moving the face by d moves that by d (up . dir) / (n . dir), several times d for the
    // steep beams that see a board from above.
    let pinning: Vec<&Beam> = near
        .iter()
        .filter(|b| (b.h_face - t).abs() < 0.02)
        .collect();
    let count = pinning.len().max(1) as f64;
    let face_lever = pinning
        .iter()
        .map(|b| g.floor_normal.dot(&b.dir) / g.face_normal.dot(&b.dir))
        .sum::<f64>()
        / count;
    let edge_point = pinning
        .iter()
        .map(|b| g.sensor + b.dir * b.face_range)
        .sum::<Vector3<f64>>()
        / count;
    Some(TopEdge {
        height_m: t,
        sigma_m: sigma.total(),
        sigma,
        beams: near.len(),
        face_lever,
        edge_point,
    })
}

/// The posterior of [`top_edge`]'s height is integrated over +- this (metres) around the least
/// misfit, in this many steps (0.5 mm): far wider than the edge's sigma.
const POSTERIOR_HALF_M: f64 = 0.04;
const POSTERIOR_STEPS: usize = 160;

/// [`top_edge`] uses the beams crossing the face plane within this of the guessed top
/// (metres): the coarse search's 0.1 m either side, the fine ones' and the posterior's
/// windows within it.
const NEAR_M: f64 = 0.25;

/// What [`inner_edge`] needs to know about a board whose inner face the sensor cannot see.
pub struct StripGeometry {
    pub sensor: Vector3<f64>,
    /// The board's top strip: unit normal up, `strip_normal . p = strip_offset`.
    pub strip_normal: Vector3<f64>,
    pub strip_offset: f64,
    /// Horizontal unit vector across the board, pointing out of the bed.
    pub outward: Vector3<f64>,
    /// Unit direction along the board and the span (min, max) used along it.
    pub along: Vector3<f64>,
    pub span: [f64; 2],
    /// Starting estimate of the inner edge (`outward . p`), metres: beams crossing from
    /// 10 cm inside it to 10 cm beyond the thickest board are used.
    pub guess: f64,
    /// Thickest board top considered (metres).
    pub max_thickness_m: f64,
    pub sigma_range_m: f64,
}

/// The inner edge of a board's top strip found by [`inner_edge`].
#[derive(Clone, Debug)]
pub struct InnerEdge {
    /// Horizontal unit vector across the board, out of the bed (the given one turned by
    /// the edge's yaw), and the unit direction along the edge.
    pub outward: Vector3<f64>,
    pub along: Vector3<f64>,
    /// `outward . p` of the edge (metres) and its approximate 1-sigma.
    pub offset: f64,
    pub sigma_m: f64,
}

/// The inner edge of a board's top strip, a line across which the beams change from passing
/// into the bed to landing on the strip, when the sensor cannot use the board's inner face
/// and sees its top. Same principle as [`top_edge`]: each beam's direction is exact, so
/// where it crosses the strip's plane is known without noise. A beam crossing the plane on
/// the strip, between its inner edge and its outer edge, must return the strip's range; one
/// crossing beyond the outer edge (to the outer face, the ground) must return from further
/// away, and so must one crossing inside the bed: when the sensor is outside the board it
/// goes on into the bed, when it is inside it meets the inner face below the edge (taken
/// perpendicular to the strip), at a range that grows from the strip's as it crosses further
/// from the edge (a beam just inside the edge returns almost the strip's range: counting it
/// as on the strip would move the edge inward by several millimetres).
///
/// 1. For a given yaw of the edge, a first strip is the interval of crossings with the
///    least truncated squared misfit (inner face ignored): with the beams sorted by where
///    they cross, a maximum-sum run of each beam's gain (its misfit outside the interval
///    minus inside), so both edges are found exactly, not on a grid.
/// 2. The yaw is `yaw_outward` when given (e.g. the board's outer face), else the one whose
///    run gains most within 1 degree of the given axes (the middle of the near-best ones):
///    every beam along the whole strip takes part.
/// 3. The inner edge is refined with the full misfit, inner face included.
pub fn inner_edge(
    points: &[Vector3<f64>],
    g: &StripGeometry,
    yaw_outward: Option<Vector3<f64>>,
) -> Option<InnerEdge> {
    struct Beam {
        /// Where it crosses the strip's plane: across (from `guess`) and along (from the
        /// span's middle), metres.
        across: f64,
        along: f64,
        /// Measured range minus the range to the strip's plane (metres).
        r: f64,
        /// Its direction's components along `outward` and `along`.
        d_out: f64,
        d_along: f64,
        /// Misfit outside the strip minus on it, inner face ignored.
        gain: f64,
    }
    let cap = 3.0 * g.sigma_range_m;
    let cap2 = cap * cap;
    let mid = 0.5 * (g.span[0] + g.span[1]);
    // Outside the strip a beam must pass it; one that stops short (dust) misfits either way.
    let passing = |r: f64| if r > cap { 0.0 } else { cap2 };
    let beams: Vec<Beam> = points
        .par_iter()
        .filter_map(|p| {
            let v = p - g.sensor;
            let range = v.norm();
            let dir = v / range;
            let cos = g.strip_normal.dot(&dir);
            // Beams come down onto the strip.
            if cos > -0.05 {
                return None;
            }
            let strip_range = (g.strip_offset - g.strip_normal.dot(&g.sensor)) / cos;
            let q = g.sensor + dir * strip_range;
            let a = g.along.dot(&q);
            let across = g.outward.dot(&q) - g.guess;
            if strip_range <= 0.0
                || a < g.span[0]
                || a > g.span[1]
                || across < -0.1
                || across > g.max_thickness_m + 0.1
            {
                return None;
            }
            let r = range - strip_range;
            Some(Beam {
                across,
                along: a - mid,
                r,
                d_out: g.outward.dot(&dir),
                d_along: g.along.dot(&dir),
                gain: passing(r) - (r * r).min(cap2),
            })
        })
        .collect();
    if beams.iter().filter(|b| b.gain > 0.0).count() < 20 {
        return None;
    }
    // The best run at yaw `psi` (radians): (gain, inner edge, outer edge) across the turned
    // axis, each midway between the run's end beam and its neighbour outside.
    let run = |psi: f64| -> (f64, f64, f64) {
        let (s, c) = psi.sin_cos();
        let mut turned: Vec<(f64, f64)> = beams
            .iter()
            .map(|b| (c * b.across + s * b.along, b.gain))
            .collect();
        turned.sort_by(|p, q| p.0.total_cmp(&q.0));
        let (mut best, mut best_run, mut sum, mut start) = (f64::NEG_INFINITY, (0, 0), 0.0, 0);
        for (i, b) in turned.iter().enumerate() {
            if sum <= 0.0 {
                sum = 0.0;
                start = i;
            }
            sum += b.1;
            if sum > best {
                best = sum;
                best_run = (start, i);
            }
        }
        let (i0, i1) = best_run;
        let inner = match i0 {
            0 => turned[0].0,
            i => 0.5 * (turned[i - 1].0 + turned[i].0),
        };
        let outer = turned
            .get(i1 + 1)
            .map_or(turned[i1].0, |b| 0.5 * (b.0 + turned[i1].0));
        (best, inner, outer)
    };
    let psi = match yaw_outward {
        Some(w) => {
            let w = w * w.dot(&g.outward).signum();
            w.dot(&g.along).atan2(w.dot(&g.outward))
        }
        None => {
            // Coarse then fine; the middle of the yaws within half a beam's gain of the best
            // (the gain is flat over a range of yaws that the beams cannot tell apart).
            let search = |lo: f64, hi: f64, steps: usize| -> f64 {
                let step = (hi - lo) / steps as f64;
                let gains: Vec<(f64, f64)> = (0..=steps)
                    .into_par_iter()
                    .map(|i| {
                        let psi = lo + i as f64 * step;
                        (run(psi).0, psi)
                    })
                    .collect();
                let top = gains.iter().map(|g| g.0).fold(f64::NEG_INFINITY, f64::max);
                let near: Vec<f64> = gains
                    .iter()
                    .filter(|g| g.0 >= top - 0.5 * cap2)
                    .map(|g| g.1)
                    .collect();
                let (lo, hi) = near
                    .iter()
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |a, &p| {
                        (a.0.min(p), a.1.max(p))
                    });
                0.5 * (lo + hi)
            };
            let degree = 1f64.to_radians();
            let coarse = search(-degree, degree, 40);
            search(coarse - 0.1 * degree, coarse + 0.1 * degree, 100)
        }
    };
    let (_, first, outer) = run(psi);
    let (s, c) = psi.sin_cos();
    // 3. The full misfit near the first edge, the inner face below it included.
    let near: Vec<(f64, &Beam)> = beams
        .iter()
        .map(|b| (c * b.across + s * b.along, b))
        .filter(|(x, _)| (x - first).abs() < 0.03 && *x < outer)
        .collect();
    let cost = |edge: f64| -> f64 {
        near.iter()
            .map(|(x, b)| {
                if *x >= edge {
                    (b.r * b.r).min(cap2)
                } else {
                    let d_out = c * b.d_out + s * b.d_along;
                    if d_out > 1e-6 {
                        // Toward the board: it meets the inner face this much further on.
                        let extra = (edge - x) / d_out;
                        ((b.r - extra).powi(2)).min(cap2)
                    } else {
                        passing(b.r)
                    }
                }
            })
            .sum()
    };
    let steps = 120;
    let (lo, step) = (first - 0.008, 0.0001);
    let costs: Vec<(f64, f64)> = (0..=steps)
        .into_par_iter()
        .map(|i| {
            let e = lo + i as f64 * step;
            (cost(e), e)
        })
        .collect();
    let least = costs.iter().map(|c| c.0).fold(f64::INFINITY, f64::min);
    let best: Vec<f64> = costs
        .iter()
        .filter(|c| c.0 <= least + 1e-12)
        .map(|c| c.1)
        .collect();
    let edge = 0.5 * (best[0] + best[best.len() - 1]);
    let outward = g.outward * c + g.along * s;
    let along = g.along * c - g.outward * s;
    // Approximate 1-sigma: the beams within 1 cm of the edge locate it to about their
    // spacing across it each (a documented approximation).
    let pinning = near
        .iter()
        .filter(|(x, _)| (x - edge).abs() < 0.01)
        .count()
        .max(1);
    // `edge` is measured from the point `guess` across, the span's middle along.
    let offset = outward.dot(&(g.outward * g.guess + g.along * mid)) + edge;
    Some(InnerEdge {
        outward,
        along,
        offset,
        sigma_m: (0.02 / pinning as f64).max(0.0003),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    /// A board x = 2 (normal +x), 2 m long and 0.8 m high, seen from above and aside with
    /// 12 mm noise along the beams. The beams cross it at very different angles from its
    /// bottom to its top, which is what tilts a TLS fit about the board's long axis.
    fn oblique_wall(seed: u64) -> Vec<Vector3<f64>> {
        let sensor = Vector3::new(0.0, 0.0, 3.0);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let noise = Normal::new(0.0, 0.012).unwrap();
        (0..8000)
            .map(|_| {
                let target =
                    Vector3::new(2.0, rng.random_range(1.0..3.0), rng.random_range(0.0..0.8));
                let d = (target - sensor).normalize();
                target + d * noise.sample(&mut rng)
            })
            .collect()
    }

    /// Where the fitted plane meets the floor line z = 0 at y = 2 (true: x = 2): the
    /// quantity a bed corner, and so the length, inherits.
    fn bottom_x(fit: &RayPlane) -> f64 {
        (fit.offset - fit.normal.y * 2.0) / fit.normal.x
    }

    #[test]
    fn ray_fit_removes_the_tilt_tls_has_on_an_oblique_wall() {
        let sensor = [0.0, 0.0, 3.0];
        let (mut tls_bias, mut ray_bias) = (0.0, 0.0);
        let runs = 24;
        for seed in 0..runs {
            let pts = oblique_wall(seed);
            let tls = fit_plane_model(&pts, FitModel::Tls, Vector3::x(), 4.0).unwrap();
            let ray = fit_plane_model(&pts, FitModel::Rays { sensor }, Vector3::x(), 4.0).unwrap();
            tls_bias += (bottom_x(&tls) - 2.0) / runs as f64;
            ray_bias += (bottom_x(&ray) - 2.0) / runs as f64;
            assert!(
                (ray.sigma_range_m - 0.012).abs() < 0.001,
                "range sigma {}",
                ray.sigma_range_m
            );
        }
        // Expected TLS bias: sigma^2 E[(n.d)(z.d)] / var(z) * 0.4 m, about 0.4 mm; the
        // standard error of each mean here is about 0.06 mm.
        assert!(ray_bias.abs() < 0.0002, "ray bias {ray_bias}");
        assert!(
            tls_bias.abs() > 0.0002 && tls_bias.abs() > 2.0 * ray_bias.abs(),
            "tls bias {tls_bias}, ray bias {ray_bias}"
        );
    }

    #[test]
    fn a_fit_gives_the_same_bits_on_any_thread_count() {
        // Enough points for many partial sums; rayon splits them differently per pool size
        // and run, the result must not see it.
        let pts: Vec<Vector3<f64>> = (0..12).flat_map(oblique_wall).collect();
        let model = FitModel::Rays {
            sensor: [0.0, 0.0, 3.0],
        };
        let fit = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let p = pool.install(|| fit_plane_model(&pts, model, Vector3::x(), 3.5).unwrap());
            let mut bits: Vec<u64> = p.normal.iter().map(|v| v.to_bits()).collect();
            bits.push(p.offset.to_bits());
            bits.extend(p.covariance.iter().map(|v| v.to_bits()));
            bits.push(p.sigma_range_m.to_bits());
            bits
        };
        let one = fit(1);
        for threads in [2, 3, 4, 2, 3] {
            assert_eq!(fit(threads), one, "{threads} threads");
        }
    }

    #[test]
    fn ray_fit_covariance_matches_the_scatter_over_seeds() {
        let sensor = [0.0, 0.0, 3.0];
        let fits: Vec<RayPlane> = (100..130)
            .map(|s| {
                fit_plane_model(
                    &oblique_wall(s),
                    FitModel::Rays { sensor },
                    Vector3::x(),
                    4.0,
                )
                .unwrap()
            })
            .collect();
        let mean = fits.iter().map(|f| f.offset).sum::<f64>() / fits.len() as f64;
        let spread = (fits.iter().map(|f| (f.offset - mean).powi(2)).sum::<f64>()
            / (fits.len() - 1) as f64)
            .sqrt();
        let predicted = fits[0].covariance[(2, 2)].sqrt();
        // 30 samples: the empirical sigma is within about 25% of the truth.
        assert!(
            spread / predicted > 0.6 && spread / predicted < 1.5,
            "spread {spread} predicted {predicted}"
        );
    }

    #[test]
    fn trimming_ignores_dust_in_the_label() {
        let sensor = [0.0, 0.0, 3.0];
        let mut pts = oblique_wall(7);
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        for _ in 0..120 {
            pts.push(Vector3::new(
                rng.random_range(1.5..1.95),
                rng.random_range(1.0..3.0),
                rng.random_range(0.0..0.8),
            ));
        }
        let fit = fit_plane_model(&pts, FitModel::Rays { sensor }, Vector3::x(), 3.5).unwrap();
        assert!((fit.offset - 2.0).abs() < 0.002, "offset {}", fit.offset);
        assert!(fit.used < pts.len());
    }

    #[test]
    fn median_of_even_and_odd_sets() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [4.0, 1.0, 3.0, 2.0]), 2.5);
        assert_eq!(median(&mut []), 0.0);
    }
}
