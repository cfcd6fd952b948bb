//! `ransac_planes`: extracts up to N planes, one after another, each from the points no
//! earlier plane took.
//!
//! For each plane: hypotheses are planes through 3 random remaining points; a hypothesis'
//! score is the number of remaining points within `distance_threshold` of it. The best
//! hypothesis (highest score, the earliest on a tie) is refit by total least squares
//! (centred, f64: [`bedscan_pipeline::geom::fit_plane`]) to its inliers, and the inliers are
//! selected again with the refit plane (PCL's `optimizeModelCoefficients` then
//! `selectWithinDistance`; Open3D instead keeps the hypothesis' inliers). A plane with fewer
//! than `min_inliers` inliers ends the extraction.
//!
//! **Iterations.** At most `max_iterations` hypotheses per plane. With `confidence` p < 1 the
//! search stops early, as PCL's and Open3D's RANSAC do, after the first hypothesis i for which
//! `i + 1 >= log(1 - p) / log(1 - w^3)`, w the best inlier fraction so far: the number of
//! draws after which a plane at least that good would have been drawn with probability p.
//! `confidence: 1.0` runs all `max_iterations`.
//!
//! **Normal constraint.** `normal: horizontal` only accepts hypotheses whose normal is within
//! `normal_eps_deg` of the cloud frame's z axis (floors, the ground); `vertical` only those
//! within `normal_eps_deg` of perpendicular to it (walls, boards). Draws that fail the
//! constraint or are degenerate (collinear points) are redrawn and do not count as
//! iterations (at most [`DRAWS_PER_HYPOTHESIS`] draws per hypothesis).
//!
//! **Noise-adaptive band.** With `threshold_sigmas: k`, `distance_threshold` is only the
//! search band (hypotheses are scored with it); each plane then measures its own noise: the
//! robust sigma (1.4826 x the median absolute distance) of the points within the band around
//! the refit plane, and the band becomes k sigma (at least [`ADAPTIVE_FLOOR_M`], at most
//! `max_distance_threshold`), refit and measured again until the band settles (at most
//! [`ADAPTIVE_ROUNDS`] rounds). So a noisy or dark target keeps its tails (which a fixed band
//! would leave behind as a second "plane") and a sharp one takes no clutter. A band that starts
//! too narrow (1.6 sigma) grows to k sigma in two or three rounds.
//!
//! **Determinism.** Hypothesis i of plane j draws its points from its own ChaCha8 stream,
//! (seed, stream j * 2^32 + i), never from a generator shared between threads; scores are
//! integer counts; the adaptive stop is evaluated in hypothesis order. The result depends
//! on the seed only, not on the number of threads or how rayon splits the work.
//!
//! **Speed.** Scoring is the whole cost (1000 hypotheses x 10^6 points = 10^9 distances).
//! Points are kept as centred f32 columns and scored in cache-sized blocks against a batch
//! of hypotheses at a time, so each block is read from memory once per batch, in parallel
//! over blocks. The f32 distance error (~1e-6 m) only affects which hypothesis wins; the
//! reported inliers are selected in f64.

use bedscan_pipeline::data::{Need, PortType};
use bedscan_pipeline::geom::{fit_plane, PlaneModel, PlaneSet};
use bedscan_pipeline::{
    BuildContext, Input, Output, PointCloud, Ports, RunContext, Stage, StageError,
};
use nalgebra::Vector3;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::json;

/// Smallest adaptive band (metres): twice the LMS1xx's 1 mm range resolution.
pub const ADAPTIVE_FLOOR_M: f64 = 0.002;
/// Most measure-and-refit rounds of the adaptive band.
pub const ADAPTIVE_ROUNDS: usize = 6;

/// Draws (random triples) allowed per hypothesis before it counts as failed.
pub const DRAWS_PER_HYPOTHESIS: usize = 100;
/// Hypotheses scored per pass over the points (the adaptive stop ignores the surplus).
const HYPOTHESES_PER_PASS: usize = 32;
/// Hypotheses of the first pass: a dominant plane (the ground) then needs a handful in all
/// (99.9 % confidence at a 90 % inlier share: 6), so 32 would score mostly surplus.
const FIRST_PASS_HYPOTHESES: usize = 8;
/// Points per parallel scoring task (12 bytes each: fits in L2).
const POINTS_PER_TASK: usize = 8192;

/// Which plane orientations are accepted, in the cloud's frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum NormalConstraint {
    /// Any orientation.
    #[default]
    Any,
    /// Normal within `normal_eps_deg` of the z axis (floors, the ground).
    Horizontal,
    /// Normal within `normal_eps_deg` of the x-y plane (walls, boards).
    Vertical,
}

/// Options of the `ransac_planes` stage.
#[derive(Clone, Debug, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RansacPlanesConfig {
    /// Largest number of planes to extract, one after another on the remaining points.
    #[serde(default = "default_max_planes")]
    pub max_planes: usize,
    /// Fewer planes than this is an error (for example 3 for the three-plane calibration).
    #[serde(default = "default_min_planes")]
    pub min_planes: usize,
    /// Inlier distance (metres): a point belongs to a plane when its distance is at most this.
    /// Typically 2-3 times the range noise. With `threshold_sigmas` it is only the search band
    /// and each plane's own band follows its measured noise.
    pub distance_threshold: f64,
    /// Each plane's inlier band is this many of its own robust noise sigmas, measured on the
    /// plane (see the module docs); unset: `distance_threshold` for every plane.
    #[serde(default)]
    pub threshold_sigmas: Option<f64>,
    /// Largest adaptive band, metres (default: 5 x `distance_threshold`).
    #[serde(default)]
    pub max_distance_threshold: Option<f64>,
    /// A plane needs at least this many inliers (after the refit); a smaller one ends the
    /// extraction.
    #[serde(default = "default_min_inliers")]
    pub min_inliers: usize,
    /// Most hypotheses per plane.
    #[serde(default = "default_max_iterations")]
    pub max_iterations: usize,
    /// Probability of having drawn an all-inlier triple at which the search stops early
    /// (0 < p <= 1; 1 runs every iteration). PCL's default is 0.99.
    #[serde(default = "default_confidence")]
    pub confidence: f64,
    /// `any`, `horizontal` (normal near z) or `vertical` (normal near the x-y plane), in the
    /// cloud's frame.
    #[serde(default)]
    pub normal: NormalConstraint,
    /// Tolerance of the normal constraint, degrees.
    #[serde(default = "default_normal_eps_deg")]
    pub normal_eps_deg: f64,
    /// Random seed: the same seed gives the same planes whatever the thread count.
    #[serde(default)]
    pub seed: u64,
}

fn default_max_planes() -> usize {
    1
}
fn default_min_planes() -> usize {
    1
}
fn default_min_inliers() -> usize {
    100
}
fn default_max_iterations() -> usize {
    1000
}
fn default_confidence() -> f64 {
    0.99
}
fn default_normal_eps_deg() -> f64 {
    10.0
}

/// Parameters of [`extract`].
#[derive(Clone, Debug, PartialEq)]
pub struct RansacParams {
    pub max_planes: usize,
    pub distance_threshold: f64,
    pub threshold_sigmas: Option<f64>,
    pub max_distance_threshold: Option<f64>,
    pub min_inliers: usize,
    pub max_iterations: usize,
    pub confidence: f64,
    pub normal: NormalConstraint,
    pub normal_eps_deg: f64,
    pub seed: u64,
}

impl RansacParams {
    /// One plane, the given threshold, PCL-like defaults for the rest.
    pub fn new(distance_threshold: f64) -> Self {
        RansacParams {
            max_planes: 1,
            distance_threshold,
            threshold_sigmas: None,
            max_distance_threshold: None,
            min_inliers: default_min_inliers(),
            max_iterations: default_max_iterations(),
            confidence: default_confidence(),
            normal: NormalConstraint::Any,
            normal_eps_deg: default_normal_eps_deg(),
            seed: 0,
        }
    }

    /// Checks every option; the error names the option.
    pub fn validate(&self) -> Result<(), StageError> {
        if !(self.distance_threshold.is_finite() && self.distance_threshold > 0.0) {
            return Err(StageError::param(
                "distance_threshold",
                "must be a positive number of metres",
            ));
        }
        if let Some(k) = self.threshold_sigmas {
            if !(k.is_finite() && (1.0..=10.0).contains(&k)) {
                return Err(StageError::param(
                    "threshold_sigmas",
                    "must be between 1 and 10 sigmas (3.5 keeps 99.95% of gaussian noise)",
                ));
            }
        }
        if let Some(max) = self.max_distance_threshold {
            if !(max.is_finite() && max >= self.distance_threshold) {
                return Err(StageError::param(
                    "max_distance_threshold",
                    "must be a number of metres at least distance_threshold",
                ));
            }
        }
        if self.max_iterations == 0 {
            return Err(StageError::param("max_iterations", "must be at least 1"));
        }
        if !(self.confidence > 0.0 && self.confidence <= 1.0) {
            return Err(StageError::param("confidence", "must be in (0, 1]"));
        }
        if !(self.normal_eps_deg.is_finite() && (0.0..=90.0).contains(&self.normal_eps_deg)) {
            return Err(StageError::param(
                "normal_eps_deg",
                "must be between 0 and 90 degrees",
            ));
        }
        if self.max_planes == 0 || self.max_planes > u16::MAX as usize {
            return Err(StageError::param(
                "max_planes",
                format!("must be between 1 and {}", u16::MAX),
            ));
        }
        Ok(())
    }
}

/// How one plane was found.
#[derive(Clone, Debug, Serialize)]
pub struct PlaneSearch {
    /// Hypotheses evaluated (up to the adaptive stop).
    pub iterations: usize,
    /// Inliers of the best hypothesis, before the refit.
    pub hypothesis_inliers: usize,
    /// Points the search ran on (not taken by earlier planes).
    pub candidates: usize,
    /// The band the inliers were selected with, metres.
    pub threshold_m: f64,
    /// The plane's robust noise sigma (adaptive band only), metres.
    pub noise_sigma_m: Option<f64>,
}

/// Result of [`extract`].
#[derive(Clone, Debug)]
pub struct PlaneExtraction {
    /// The planes in extraction order (point `plane_id` k is `planes.planes[k - 1]`).
    pub planes: PlaneSet,
    /// Per point: 0 for none, k for the k-th plane.
    pub plane_id: Vec<u16>,
    /// Search statistics, one per plane.
    pub searches: Vec<PlaneSearch>,
}

/// A hypothesis in centred f32 coordinates: `n . q <= thr` with `q = p - origin`.
#[derive(Clone, Copy, Debug)]
struct Hypothesis {
    normal: [f32; 3],
    offset: f32,
}

impl NormalConstraint {
    fn accepts(self, normal: &Vector3<f64>, eps_deg: f64) -> bool {
        let nz = normal.z.abs();
        match self {
            NormalConstraint::Any => true,
            NormalConstraint::Horizontal => nz >= eps_deg.to_radians().cos(),
            NormalConstraint::Vertical => nz <= eps_deg.to_radians().sin(),
        }
    }
}

/// Remaining points in centred f32 columns, with their indices in the cloud.
struct Remaining {
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    index: Vec<u32>,
}

impl Remaining {
    fn len(&self) -> usize {
        self.index.len()
    }

    #[inline]
    fn point(&self, i: usize) -> Vector3<f64> {
        Vector3::new(self.x[i] as f64, self.y[i] as f64, self.z[i] as f64)
    }

    /// Inlier counts of `hyps` (at most HYPOTHESES_PER_PASS), in parallel over point blocks.
    fn score(&self, hyps: &[Option<Hypothesis>], threshold: f32) -> Vec<u64> {
        let h = hyps.len();
        self.x
            .par_chunks(POINTS_PER_TASK)
            .zip(self.y.par_chunks(POINTS_PER_TASK))
            .zip(self.z.par_chunks(POINTS_PER_TASK))
            .map(|((xs, ys), zs)| {
                let mut counts = vec![0u64; h];
                for (count, hyp) in counts.iter_mut().zip(hyps) {
                    if let Some(hyp) = hyp {
                        *count = count_within(xs, ys, zs, hyp, threshold) as u64;
                    }
                }
                counts
            })
            .reduce(
                || vec![0u64; h],
                |mut a, b| {
                    a.iter_mut().zip(&b).for_each(|(x, y)| *x += y);
                    a
                },
            )
    }
}

/// Points of a block within `threshold` of the plane (vectorised by the compiler).
#[inline]
fn count_within(xs: &[f32], ys: &[f32], zs: &[f32], hyp: &Hypothesis, threshold: f32) -> u32 {
    let [a, b, c] = hyp.normal;
    let d = hyp.offset;
    xs.iter()
        .zip(ys)
        .zip(zs)
        .map(|((&x, &y), &z)| ((a * x + b * y + c * z - d).abs() <= threshold) as u32)
        .sum()
}

/// Draws hypothesis `index` of plane `plane` from its own random stream.
fn draw_hypothesis(
    rem: &Remaining,
    params: &RansacParams,
    plane: usize,
    index: usize,
) -> Option<Hypothesis> {
    let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
    rng.set_stream(((plane as u64) << 32) | index as u64);
    let n = rem.len();
    for _ in 0..DRAWS_PER_HYPOTHESIS {
        let i = rng.random_range(0..n);
        let j = rng.random_range(0..n);
        let k = rng.random_range(0..n);
        if i == j || j == k || i == k {
            continue;
        }
        let (a, b, c) = (rem.point(i), rem.point(j), rem.point(k));
        let (u, v) = (b - a, c - a);
        let cross = u.cross(&v);
        let norm = cross.norm();
        // Collinear or coincident triples have no plane.
        if norm <= 1e-9 * u.norm() * v.norm() || norm == 0.0 || !norm.is_finite() {
            continue;
        }
        let normal = cross / norm;
        if !params.normal.accepts(&normal, params.normal_eps_deg) {
            continue;
        }
        return Some(Hypothesis {
            normal: [normal.x as f32, normal.y as f32, normal.z as f32],
            offset: normal.dot(&a) as f32,
        });
    }
    None
}

/// Hypotheses needed for `confidence` given the best inlier fraction so far (3-point sample).
fn required_iterations(confidence: f64, inlier_fraction: f64, max_iterations: usize) -> usize {
    if confidence >= 1.0 {
        return max_iterations;
    }
    let all_inliers = inlier_fraction.clamp(0.0, 1.0).powi(3);
    if all_inliers >= 1.0 {
        return 1;
    }
    if all_inliers <= 0.0 {
        return max_iterations;
    }
    let k = (1.0 - confidence).ln() / (1.0 - all_inliers).ln();
    if k.is_finite() {
        (k.ceil().max(1.0) as usize).min(max_iterations)
    } else {
        max_iterations
    }
}

/// The best hypothesis for the next plane: (hypothesis, score, iterations used).
fn search(
    rem: &Remaining,
    params: &RansacParams,
    plane: usize,
) -> Option<(Hypothesis, u64, usize)> {
    let threshold = params.distance_threshold as f32;
    let mut best: Option<(Hypothesis, u64)> = None;
    let mut needed = params.max_iterations;
    let mut done = 0;
    while done < needed {
        // Only hypotheses below `needed` count, and it only falls: score no more than that.
        // The first pass is small because one good plane already cuts `needed` to a few.
        let cap = if done == 0 {
            FIRST_PASS_HYPOTHESES
        } else {
            HYPOTHESES_PER_PASS
        };
        let batch = cap.min(needed - done);
        let hyps: Vec<Option<Hypothesis>> = (done..done + batch)
            .into_par_iter()
            .map(|i| draw_hypothesis(rem, params, plane, i))
            .collect();
        let scores = rem.score(&hyps, threshold);
        for (hyp, score) in hyps.iter().zip(scores) {
            if done >= needed {
                break;
            }
            done += 1;
            if let Some(hyp) = hyp {
                if best.is_none_or(|(_, s)| score > s) {
                    best = Some((*hyp, score));
                    needed = required_iterations(
                        params.confidence,
                        score as f64 / rem.len() as f64,
                        params.max_iterations,
                    );
                }
            }
        }
    }
    best.map(|(h, s)| (h, s, done))
}

/// Extracts planes from `cloud` (see the module docs). Fewer planes than `max_planes` (even
/// none) is not an error here; the stage's `min_planes` makes it one.
pub fn extract(cloud: &PointCloud, params: &RansacParams) -> Result<PlaneExtraction, StageError> {
    params.validate()?;
    let n = cloud.len();
    if n > u32::MAX as usize {
        return Err(StageError::input(format!(
            "{n} points: more than 2^32 are not supported"
        )));
    }
    let mut plane_id = vec![0u16; n];
    let mut planes = vec![];
    let mut searches = vec![];
    let Some((lo, hi)) = cloud.bounds() else {
        return Ok(PlaneExtraction {
            planes: PlaneSet {
                frame: cloud.frame,
                planes,
            },
            plane_id,
            searches,
        });
    };
    if !(lo.iter().chain(hi.iter()).all(|v| v.is_finite())) {
        return Err(StageError::input("the cloud has non-finite coordinates"));
    }
    // Centred f32 columns keep the f32 scoring accurate far from the origin.
    let origin = (lo + hi) / 2.0;
    let centre = |c: &[f32], o: f64| {
        c.par_iter()
            .map(|&v| (v as f64 - o) as f32)
            .collect::<Vec<f32>>()
    };
    let mut rem = Remaining {
        x: centre(&cloud.x, origin.x),
        y: centre(&cloud.y, origin.y),
        z: centre(&cloud.z, origin.z),
        index: (0..n as u32).collect(),
    };
    let threshold = params.distance_threshold;
    for plane in 0..params.max_planes {
        if rem.len() < params.min_inliers.max(3) {
            break;
        }
        let Some((hyp, score, iterations)) = search(&rem, params, plane) else {
            break;
        };
        // Refit (centred f64 least squares) to the hypothesis' inliers.
        let first: Vec<u32> = (0..rem.len() as u32)
            .into_par_iter()
            .filter(|&i| {
                let i = i as usize;
                let [a, b, c] = hyp.normal;
                (a * rem.x[i] + b * rem.y[i] + c * rem.z[i] - hyp.offset).abs() <= threshold as f32
            })
            .collect();
        let Some(fit) = fit_plane(
            first
                .iter()
                .map(|&i| cloud.point(rem.index[i as usize] as usize)),
        ) else {
            break;
        };
        // Inliers again, with the refit plane, in f64 (PCL); with an adaptive band, measure
        // the plane's noise and refit until the band settles.
        let within = |fit: &bedscan_pipeline::geom::PlaneFit, band: f64| -> Vec<u32> {
            (0..rem.len() as u32)
                .into_par_iter()
                .filter(|&i| {
                    (fit.normal.dot(&cloud.point(rem.index[i as usize] as usize)) - fit.offset)
                        .abs()
                        <= band
                })
                .collect()
        };
        let (mut fit, mut band, mut noise_sigma) = (fit, threshold, None);
        let mut inliers = within(&fit, band);
        if let Some(k) = params.threshold_sigmas {
            let max_band = params
                .max_distance_threshold
                .unwrap_or(5.0 * params.distance_threshold);
            for _ in 0..ADAPTIVE_ROUNDS {
                let mut abs: Vec<f64> = inliers
                    .par_iter()
                    .map(|&i| {
                        (fit.normal.dot(&cloud.point(rem.index[i as usize] as usize)) - fit.offset)
                            .abs()
                    })
                    .collect();
                if abs.len() < 3 {
                    break;
                }
                let mid = abs.len() / 2;
                let (_, median, _) = abs.select_nth_unstable_by(mid, f64::total_cmp);
                let sigma = 1.4826 * *median;
                noise_sigma = Some(sigma);
                let next = (k * sigma).clamp(ADAPTIVE_FLOOR_M, max_band);
                let settled = (next - band).abs() <= 0.02 * band;
                band = next;
                inliers = within(&fit, band);
                let Some(refit) = fit_plane(
                    inliers
                        .iter()
                        .map(|&i| cloud.point(rem.index[i as usize] as usize)),
                ) else {
                    break;
                };
                fit = refit;
                inliers = within(&fit, band);
                if settled {
                    break;
                }
            }
        }
        if inliers.len() < params.min_inliers.max(3) {
            break;
        }
        // Normal toward the frame origin (the sensor in frames L and R): offset <= 0.
        let (normal, offset) = if fit.offset > 0.0 {
            (-fit.normal, -fit.offset)
        } else {
            (fit.normal, fit.offset)
        };
        let pts: Vec<Vector3<f64>> = inliers
            .iter()
            .map(|&i| cloud.point(rem.index[i as usize] as usize))
            .collect();
        let count = pts.len() as f64;
        let centroid = pts.iter().sum::<Vector3<f64>>() / count;
        let rms = (pts
            .iter()
            .map(|p| (normal.dot(p) - offset).powi(2))
            .sum::<f64>()
            / count)
            .sqrt();
        let axes = [fit.eigenvectors[2], fit.eigenvectors[1]];
        let spread = |axis: &Vector3<f64>| {
            let (mn, mx) = pts
                .iter()
                .map(|p| axis.dot(&(p - centroid)))
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
                    (a.min(v), b.max(v))
                });
            mx - mn
        };
        let extent_m = [spread(&axes[0]), spread(&axes[1])];
        let id = (plane + 1) as u16;
        let mut taken = vec![false; rem.len()];
        for &i in &inliers {
            taken[i as usize] = true;
            plane_id[rem.index[i as usize] as usize] = id;
        }
        planes.push(PlaneModel {
            normal,
            offset,
            inliers: inliers.len(),
            rms_m: rms,
            centroid,
            extent_m,
            axes,
        });
        searches.push(PlaneSearch {
            iterations,
            hypothesis_inliers: score as usize,
            candidates: rem.len(),
            threshold_m: band,
            noise_sigma_m: noise_sigma,
        });
        let keep = |c: &[f32]| {
            c.iter()
                .zip(&taken)
                .filter(|(_, &t)| !t)
                .map(|(&v, _)| v)
                .collect::<Vec<f32>>()
        };
        rem = Remaining {
            x: keep(&rem.x),
            y: keep(&rem.y),
            z: keep(&rem.z),
            index: rem
                .index
                .iter()
                .zip(&taken)
                .filter(|(_, &t)| !t)
                .map(|(&v, _)| v)
                .collect(),
        };
    }
    Ok(PlaneExtraction {
        planes: PlaneSet {
            frame: cloud.frame,
            planes,
        },
        plane_id,
        searches,
    })
}

/// The `ransac_planes` stage.
pub struct RansacPlanes {
    params: RansacParams,
    min_planes: usize,
}

impl Stage for RansacPlanes {
    type Config = RansacPlanesConfig;
    const TYPE: &'static str = "ransac_planes";
    const SUMMARY: &'static str =
        "RANSAC planes one after another: least-squares refit, per-point plane ids, optional horizontal/vertical constraint";

    fn new(c: RansacPlanesConfig, _ctx: &BuildContext) -> Result<Self, StageError> {
        let params = RansacParams {
            max_planes: c.max_planes,
            distance_threshold: c.distance_threshold,
            threshold_sigmas: c.threshold_sigmas,
            max_distance_threshold: c.max_distance_threshold,
            min_inliers: c.min_inliers,
            max_iterations: c.max_iterations,
            confidence: c.confidence,
            normal: c.normal,
            normal_eps_deg: c.normal_eps_deg,
            seed: c.seed,
        };
        params.validate()?;
        if c.min_planes > c.max_planes {
            return Err(StageError::param(
                "min_planes",
                format!(
                    "{} is more than max_planes ({})",
                    c.min_planes, c.max_planes
                ),
            ));
        }
        Ok(RansacPlanes {
            params,
            min_planes: c.min_planes,
        })
    }

    fn ports(&self) -> Ports {
        Ports::new(
            &[(PortType::Cloud, Need::One)],
            &[PortType::Cloud, PortType::Planes],
        )
    }

    fn run(&self, input: &Input, _ctx: &RunContext) -> Result<Output, StageError> {
        let cloud = input.cloud()?;
        let found = extract(cloud, &self.params)?;
        if found.planes.planes.len() < self.min_planes {
            return Err(StageError::failed(format!(
                "found {} plane(s) in {} points, min_planes is {}: no further plane has {} inliers within {} m \
                 (normal constraint {:?}); check distance_threshold, min_inliers and the input region",
                found.planes.planes.len(),
                cloud.len(),
                self.min_planes,
                self.params.min_inliers,
                self.params.distance_threshold,
                self.params.normal
            )));
        }
        let summary = json!({
            "points_in": cloud.len(),
            "planes": found.planes.planes.iter().zip(&found.searches).map(|(p, s)| json!({
                "normal": [p.normal.x, p.normal.y, p.normal.z],
                "offset_m": p.offset,
                "inliers": p.inliers,
                "rms_m": p.rms_m,
                "centroid": [p.centroid.x, p.centroid.y, p.centroid.z],
                "extent_m": p.extent_m,
                "iterations": s.iterations,
                "hypothesis_inliers": s.hypothesis_inliers,
                "threshold_m": s.threshold_m,
                "noise_sigma_m": s.noise_sigma_m,
            })).collect::<Vec<_>>(),
            "unassigned": found.plane_id.iter().filter(|&&id| id == 0).count(),
        });
        let out_cloud = cloud.with_plane_ids(found.plane_id);
        Ok(Output {
            cloud: Some(std::sync::Arc::new(out_cloud)),
            planes: Some(std::sync::Arc::new(found.planes)),
            summary,
            ..Default::default()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bedscan_pipeline::Frame;
    use rand_distr::{Distribution, Normal};

    /// Points on `normal . p = offset` around `centre` (in-plane square of side `size`),
    /// with isotropic gaussian noise `sigma` per axis.
    fn plane_points(
        rng: &mut ChaCha8Rng,
        normal: Vector3<f64>,
        centre: Vector3<f64>,
        size: f64,
        count: usize,
        sigma: f64,
        out: &mut Vec<Vector3<f64>>,
    ) {
        let normal = normal.normalize();
        let u = normal
            .cross(&if normal.x.abs() < 0.9 {
                Vector3::x()
            } else {
                Vector3::y()
            })
            .normalize();
        let v = normal.cross(&u);
        let noise = Normal::new(0.0, sigma).unwrap();
        for _ in 0..count {
            let (a, b) = (
                rng.random_range(-0.5..0.5) * size,
                rng.random_range(-0.5..0.5) * size,
            );
            let e = Vector3::new(noise.sample(rng), noise.sample(rng), noise.sample(rng));
            out.push(centre + u * a + v * b + e);
        }
    }

    fn angle_deg(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
        a.normalize()
            .dot(&b.normalize())
            .abs()
            .min(1.0)
            .acos()
            .to_degrees()
    }

    /// Sloped ground, a wall and a smaller board, 12 mm noise, 5 % uniform outliers.
    fn scene() -> (PointCloud, [Vector3<f64>; 3]) {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let ground = Vector3::new(-0.010, 0.005, 1.0);
        let wall = Vector3::new(1.0, 0.2, 0.0);
        let board = Vector3::new(0.1, 1.0, 0.05);
        let mut pts = vec![];
        let c0 = Vector3::new(30.0, -20.0, 0.0);
        plane_points(
            &mut rng,
            ground,
            c0 + Vector3::new(0.0, 0.0, 0.3 - 0.01 * 30.0 * 0.0),
            20.0,
            60_000,
            0.012,
            &mut pts,
        );
        plane_points(
            &mut rng,
            wall,
            c0 + Vector3::new(6.0, 0.0, 2.0),
            8.0,
            30_000,
            0.012,
            &mut pts,
        );
        plane_points(
            &mut rng,
            board,
            c0 + Vector3::new(-3.0, 5.0, 2.5),
            3.0,
            15_000,
            0.012,
            &mut pts,
        );
        for _ in 0..5_000 {
            pts.push(
                c0 + Vector3::new(
                    rng.random_range(-10.0..10.0),
                    rng.random_range(-10.0..10.0),
                    rng.random_range(0.0..6.0),
                ),
            );
        }
        (
            PointCloud::from_points(Frame::World, &pts),
            [ground, wall, board],
        )
    }

    #[test]
    fn recovers_known_planes_within_five_hundredths_of_a_degree() {
        let (cloud, truth) = scene();
        let params = RansacParams {
            max_planes: 3,
            seed: 11,
            ..RansacParams::new(0.03)
        };
        let found = extract(&cloud, &params).unwrap();
        assert_eq!(found.planes.planes.len(), 3);
        for (p, t) in found.planes.planes.iter().zip(&truth) {
            let err = angle_deg(&p.normal, t);
            assert!(err < 0.05, "normal off by {err} deg");
            assert!((p.normal.norm() - 1.0).abs() < 1e-12);
            assert!(p.offset <= 0.0, "normal toward the origin");
            // 12 mm noise per axis, +-30 mm threshold: ~98.8 % of the plane's points.
            assert!(p.rms_m > 0.008 && p.rms_m < 0.013, "rms {}", p.rms_m);
        }
        let counts: Vec<usize> = found.planes.planes.iter().map(|p| p.inliers).collect();
        assert!(counts[0] > 58_000 && counts[0] < 61_000, "{counts:?}");
        assert!(counts[1] > 29_000 && counts[1] < 31_000, "{counts:?}");
        // Per-point ids agree with the counts.
        for (k, &c) in counts.iter().enumerate() {
            assert_eq!(
                found
                    .plane_id
                    .iter()
                    .filter(|&&id| id as usize == k + 1)
                    .count(),
                c
            );
        }
        // Extents along the in-plane axes of a 20 m square: ~20 m and ~20 m (diagonal spread).
        assert!(found.planes.planes[0].extent_m[0] > 19.0);
    }

    #[test]
    fn deterministic_for_a_seed_whatever_the_thread_count() {
        let (cloud, _) = scene();
        let params = RansacParams {
            max_planes: 3,
            seed: 5,
            confidence: 0.999,
            ..RansacParams::new(0.03)
        };
        let run = |threads| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| extract(&cloud, &params).unwrap())
        };
        let (one, two) = (run(1), run(2));
        assert_eq!(one.plane_id, two.plane_id);
        assert_eq!(one.planes.planes, two.planes.planes);
        assert_eq!(
            one.searches
                .iter()
                .map(|s| s.iterations)
                .collect::<Vec<_>>(),
            two.searches
                .iter()
                .map(|s| s.iterations)
                .collect::<Vec<_>>()
        );
        // Another seed still finds the same planes (up to noise-level differences).
        let other = extract(
            &cloud,
            &RansacParams {
                seed: 6,
                ..params.clone()
            },
        )
        .unwrap();
        assert!(angle_deg(&other.planes.planes[0].normal, &one.planes.planes[0].normal) < 0.05);
    }

    #[test]
    fn normal_constraint_picks_the_right_plane() {
        let (cloud, truth) = scene();
        // The wall is not the largest plane; vertical-only skips the ground.
        let vertical = RansacParams {
            normal: NormalConstraint::Vertical,
            normal_eps_deg: 5.0,
            ..RansacParams::new(0.03)
        };
        let found = extract(&cloud, &vertical).unwrap();
        assert!(angle_deg(&found.planes.planes[0].normal, &truth[1]) < 0.05);
        // Slabs of the uniform outliers hold ~650 points: min_inliers keeps them out.
        let horizontal = RansacParams {
            normal: NormalConstraint::Horizontal,
            normal_eps_deg: 5.0,
            max_planes: 2,
            min_inliers: 2000,
            ..RansacParams::new(0.03)
        };
        let found = extract(&cloud, &horizontal).unwrap();
        assert_eq!(
            found.planes.planes.len(),
            1,
            "only the ground is horizontal"
        );
        assert!(angle_deg(&found.planes.planes[0].normal, &truth[0]) < 0.05);
    }

    #[test]
    fn adaptive_stop_and_forced_iterations() {
        let (cloud, _) = scene();
        let early = extract(&cloud, &RansacParams::new(0.03)).unwrap();
        assert!(early.searches[0].iterations < 100, "{:?}", early.searches);
        let forced = extract(
            &cloud,
            &RansacParams {
                confidence: 1.0,
                max_iterations: 200,
                ..RansacParams::new(0.03)
            },
        )
        .unwrap();
        assert_eq!(forced.searches[0].iterations, 200);
        assert_eq!(required_iterations(0.99, 0.5, 1000), 35);
        assert_eq!(required_iterations(1.0, 0.9, 1000), 1000);
        assert_eq!(required_iterations(0.99, 0.0, 1000), 1000);
    }

    #[test]
    fn stage_reports_planes_keeps_labels_and_refuses_bad_options() {
        let (cloud, _) = scene();
        let cloud = cloud.with_labels(vec![2; cloud.len()]);
        let build = |v: serde_json::Value| {
            RansacPlanes::new(
                serde_json::from_value(v).map_err(|e| StageError::param("?", e.to_string()))?,
                &BuildContext::default(),
            )
        };
        let stage =
            build(json!({"distance_threshold": 0.03, "max_planes": 2, "min_planes": 2})).unwrap();
        let out = stage
            .run(
                &Input::single(Output::cloud(cloud.clone())),
                &RunContext::default(),
            )
            .unwrap();
        assert_eq!(out.planes.as_ref().unwrap().planes.len(), 2);
        let c = out.cloud.unwrap();
        assert!(c.label.as_ref().unwrap().iter().all(|&l| l == 2));
        assert!(c.plane_id.as_ref().unwrap().contains(&2));
        assert_eq!(out.summary["planes"].as_array().unwrap().len(), 2);
        for bad in [
            json!({"distance_threshold": 0.0}),
            json!({"distance_threshold": 0.03, "confidence": 0.0}),
            json!({"distance_threshold": 0.03, "max_iterations": 0}),
            json!({"distance_threshold": 0.03, "min_planes": 3}),
            json!({"distance_threshold": 0.03, "normal": "diagonal"}),
            json!({"distance_threshold": 0.03, "treshold": 1}),
        ] {
            assert!(build(bad.clone()).is_err(), "{bad}");
        }
        let stage = build(
            json!({"distance_threshold": 0.03, "normal": "horizontal", "max_planes": 3, "min_planes": 2, "min_inliers": 2000}),
        );
        let Err(e) = stage
            .unwrap()
            .run(&Input::single(Output::cloud(cloud)), &RunContext::default())
        else {
            panic!("a second horizontal plane was found");
        };
        assert!(e.to_string().contains("min_planes is 2"), "{e}");
    }

    /// A ground with 25 mm noise and a board beside it. A fixed 40 mm band (1.6 sigma) leaves
    /// 11% of the ground behind, enough to form a second, parallel "plane"; the adaptive band
    /// measures the noise, keeps the ground's tails and finds the board second.
    #[test]
    fn adaptive_band_follows_the_noise_of_each_plane() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut pts = vec![];
        // 25 mm per axis, so 25 mm along the normal.
        let ground_normal_sigma = 0.025;
        plane_points(
            &mut rng,
            Vector3::z(),
            Vector3::new(0.0, 0.0, -6.0),
            20.0,
            100_000,
            ground_normal_sigma,
            &mut pts,
        );
        plane_points(
            &mut rng,
            Vector3::x(),
            Vector3::new(4.0, 0.0, -4.0),
            2.0,
            8_000,
            0.006,
            &mut pts,
        );
        let cloud = PointCloud::from_points(Frame::Rotation, &pts);
        let fixed = RansacParams {
            max_planes: 2,
            min_inliers: 2_000,
            seed: 1,
            ..RansacParams::new(0.04)
        };
        let found = extract(&cloud, &fixed).unwrap();
        assert!(
            angle_deg(&found.planes.planes[1].normal, &Vector3::z()) < 5.0,
            "a fixed band leaves the ground's tails as a second plane: {:?}",
            found.planes.planes[1].normal
        );
        let adaptive = RansacParams {
            threshold_sigmas: Some(3.5),
            ..fixed
        };
        let found = extract(&cloud, &adaptive).unwrap();
        let ground = &found.searches[0];
        let sigma = ground.noise_sigma_m.unwrap();
        assert!(
            (sigma - ground_normal_sigma).abs() < 0.002,
            "the ground's noise is measured: {sigma}"
        );
        assert!((ground.threshold_m - 3.5 * sigma).abs() < 1e-9);
        assert!(
            found.planes.planes[0].inliers > 99_800,
            "{}",
            found.planes.planes[0].inliers
        );
        assert!(
            angle_deg(&found.planes.planes[1].normal, &Vector3::x()) < 0.5,
            "the board is second"
        );
        let board = &found.searches[1];
        assert!(
            board.noise_sigma_m.unwrap() < 0.012,
            "the sharper board gets its own, narrower band: {board:?}"
        );
    }
}
