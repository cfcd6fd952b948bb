//! `bed_corners`: measures a labelled bed (frames.md "Truck bed measurement"): refits the
//! floor and the four inner walls along the beams (`bed_fit`), intersects them into the
//! corners A (front-left), B (rear-left), C (rear-right), D (front-right), takes length,
//! width, the boards' height (robust top edge per wall, median over the walls) and omega, and
//! propagates every fit's covariance to a 1-sigma per figure; the calibration's own
//! uncertainty (W's yaw and origin, its range offset) is added to the figures it moves. The
//! truck type's expected size
//! ranges catch a wrong pipeline; a missing or too thin surface is an error naming it.

use std::path::PathBuf;
use std::sync::Arc;

use bedscan_pipeline::calibration::Calibration;
use bedscan_pipeline::geom::intersect_three_planes;
use bedscan_pipeline::labels;
use bedscan_pipeline::measurement::{BedFigures, Measurement};
use bedscan_pipeline::{
    BuildContext, Input, Need, Output, PointCloud, PortType, Ports, RunContext, Stage, StageError,
};
use nalgebra::{DMatrix, DVector, Vector3};
use rayon::prelude::*;
use schemars::JsonSchema;
use serde::Deserialize;
use serde_json::json;

use crate::bed_fit::{
    fit_plane_model, inner_edge, jackknife_sigma, median, top_edge, top_edge_height, BoardGeometry,
    EdgeSigma, FitModel, RayPlane, StripGeometry, TopEdge, JACKKNIFE_BLOCKS,
};
use bedscan_pipeline::geom::fit_plane;

/// How planes are fitted.
#[derive(Clone, Copy, Debug, Deserialize, JsonSchema, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum PlaneFitMethod {
    /// Residuals along the beams from the sensor (needs the sensor position).
    #[default]
    Rays,
    /// Plain orthogonal total least squares (tilts obliquely seen walls; for comparison).
    /// The boards' top edges still come from the beams when the sensor position is known;
    /// without it, from the boards' top strips alone.
    Tls,
}

#[derive(Clone, Debug, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct BedCornersConfig {
    /// Expected inner length of this truck type, [min, max] millimetres.
    pub length_mm: [f64; 2],
    /// Expected inner width of this truck type, [min, max] millimetres.
    pub width_mm: [f64; 2],
    /// Expected board height of this truck type, [min, max] millimetres.
    pub height_mm: [f64; 2],
    /// |omega| above which the truck must be re-parked (degrees).
    pub repark_omega_deg: f64,
    /// Calibration file (the calibration pipeline's output): gives the sensor position in W
    /// for the beam-model fit, and the calibration's 1-sigma that the corners' and omega's
    /// include. An upstream calibration input is used before it.
    #[serde(default)]
    pub calibration: String,
    /// Sensor (rotation centre) position in W, metres; overrides the calibration's.
    #[serde(default)]
    pub sensor_position: Option<[f64; 3]>,
    /// Plane fit: `rays` (beam noise model, default) or `tls`.
    #[serde(default)]
    pub fit: PlaneFitMethod,
    /// Fewest points a surface (floor, each wall) needs.
    #[serde(default = "d_min_points")]
    pub min_points: usize,
    /// Smallest spread (standard deviation, metres) of a surface's points along each of its
    /// two in-plane axes; a thinner surface cannot define a plane.
    #[serde(default = "d_min_spread")]
    pub min_spread_m: f64,
    /// Points further than this many robust sigmas from a fitted plane are dropped.
    #[serde(default = "d_trim")]
    pub trim_sigma: f64,
    /// Thickest board top considered by the top-edge estimate (metres).
    #[serde(default = "d_thickness")]
    pub board_thickness_max_m: f64,
    /// A wall whose inner face the sensor sees from less than this far inside it (or not at
    /// all) is measured at the inner edge of its top instead (metres, horizontal).
    #[serde(default = "d_top_only")]
    pub top_only_within_m: f64,
    /// Measure walls whose inner face the sensor cannot see, or sees too sparsely (fewer
    /// than `min_points` between floor and top), at the inner edge of their top (assumes
    /// boards perpendicular to the floor). Off: such a wall is an error.
    #[serde(default)]
    pub top_only_walls: bool,
    /// Fewest points a board's top strip needs to be measured from.
    #[serde(default = "d_min_strip_points")]
    pub min_strip_points: usize,
}

fn d_min_strip_points() -> usize {
    60
}

fn d_top_only() -> f64 {
    0.02
}

fn positive(v: f64) -> bool {
    v.is_finite() && v > 0.0
}

fn d_min_points() -> usize {
    200
}
fn d_min_spread() -> f64 {
    0.05
}
fn d_trim() -> f64 {
    3.5
}
fn d_thickness() -> f64 {
    0.15
}

pub struct BedCorners {
    config: BedCornersConfig,
    /// Sensor position from the options (sensor_position or the calibration file).
    sensor: Option<[f64; 3]>,
    /// The calibration file of the `calibration` option, for its uncertainty.
    calibration: Option<Arc<Calibration>>,
}

const SURFACES: [(u8, &str); 5] = [
    (labels::BED_FLOOR, "bed floor"),
    (labels::WALL_FRONT, "front wall"),
    (labels::WALL_REAR, "rear wall"),
    (labels::WALL_LEFT, "left wall"),
    (labels::WALL_RIGHT, "right wall"),
];
/// Fit / clean rounds at most (they usually settle in three or four).
const MAX_PASSES: usize = 5;
const FLOOR: usize = 0;
const FRONT: usize = 1;
const REAR: usize = 2;
const LEFT: usize = 3;
const RIGHT: usize = 4;

fn sensor_from_calibration(cal: &Calibration) -> [f64; 3] {
    let m = cal.world_from_rotation();
    [m[(0, 3)], m[(1, 3)], m[(2, 3)]]
}

impl Stage for BedCorners {
    type Config = BedCornersConfig;
    const TYPE: &'static str = "bed_corners";
    const SUMMARY: &'static str =
        "Measure a labelled bed: corners A-D, length, width, height, omega, repark, 1-sigma (mm, deg)";

    fn new(config: BedCornersConfig, ctx: &BuildContext) -> Result<Self, StageError> {
        for (name, r) in [
            ("length_mm", config.length_mm),
            ("width_mm", config.width_mm),
            ("height_mm", config.height_mm),
        ] {
            if r[0].is_nan()
                || r[0] < 0.0
                || r[0].partial_cmp(&r[1]) != Some(std::cmp::Ordering::Less)
            {
                return Err(StageError::param(
                    name,
                    format!("must be [min, max] with 0 <= min < max, got {r:?}"),
                ));
            }
        }
        if config.repark_omega_deg.is_nan() || config.repark_omega_deg < 0.0 {
            return Err(StageError::param("repark_omega_deg", "must be >= 0"));
        }
        if config.min_points < 10 {
            return Err(StageError::param("min_points", "must be at least 10"));
        }
        if config.min_strip_points < 10 {
            return Err(StageError::param("min_strip_points", "must be at least 10"));
        }
        if config.trim_sigma.is_nan() || config.trim_sigma < 2.0 {
            return Err(StageError::param("trim_sigma", "must be at least 2"));
        }
        if !positive(config.min_spread_m) || !positive(config.board_thickness_max_m) {
            return Err(StageError::param(
                "min_spread_m",
                "min_spread_m and board_thickness_max_m must be positive",
            ));
        }
        let calibration = if config.calibration.is_empty() {
            None
        } else {
            Calibration::load_for_build(&PathBuf::from(&config.calibration), ctx.validate_only)?
                .map(Arc::new)
        };
        let sensor = config
            .sensor_position
            .or_else(|| calibration.as_deref().map(sensor_from_calibration));
        Ok(BedCorners {
            config,
            sensor,
            calibration,
        })
    }

    fn ports(&self) -> Ports {
        Ports::new(
            &[
                (PortType::Cloud, Need::One),
                (PortType::Calibration, Need::Optional),
            ],
            &[PortType::Measurement],
        )
    }

    fn run(&self, input: &Input, _ctx: &RunContext) -> Result<Output, StageError> {
        let cloud = input.cloud()?;
        let sensor = self
            .sensor
            .or_else(|| input.calibration_opt().map(|c| sensor_from_calibration(c)));
        let model = match (self.config.fit, sensor) {
            (PlaneFitMethod::Rays, Some(s)) => FitModel::Rays { sensor: s },
            (PlaneFitMethod::Rays, None) => {
                return Err(StageError::param(
                    "calibration",
                    "the beam-model fit needs the sensor position: give `calibration`, `sensor_position`, a calibration input, or `fit: tls`",
                ))
            }
            (PlaneFitMethod::Tls, _) => FitModel::Tls,
        };
        // An upstream calibration input wins over the file of the `calibration` option.
        let calibration = input.calibration_opt().or(self.calibration.as_ref());
        let range_offset_sigma = calibration.map_or(0.0, |c| c.range_offset_sigma_m);
        let mut m = self.measure(cloud, model, sensor, range_offset_sigma)?;
        if let Some(frame) = calibration.and_then(|c| FrameSigma::of(c)) {
            frame.add_to(&mut m);
        }
        let summary = serde_json::to_value(&m).unwrap_or_default();
        Ok(Output {
            measurement: Some(Arc::new(m)),
            summary,
            ..Default::default()
        })
    }
}

/// The five fitted surfaces. A wall whose inner face the sensor cannot see (the sensor is
/// outside it, so only the board's top strip is labelled) has its plane through the strip's
/// inner edge, perpendicular to the floor, and keeps the strip's plane and centroid for its
/// height.
struct Fitted {
    planes: Vec<RayPlane>,
    strips: Vec<Option<(RayPlane, Vector3<f64>)>>,
}

/// A surface's plane, and for a wall seen from above only its top strip and centroid.
type WallFit = (RayPlane, Option<(RayPlane, Vector3<f64>)>);

impl Fitted {
    fn hidden(&self) -> [bool; 5] {
        std::array::from_fn(|k| self.strips[k].is_some())
    }
}

fn orient_hint(k: usize, centre: &Vector3<f64>, pts: &[Vector3<f64>]) -> Vector3<f64> {
    if k == FLOOR {
        return Vector3::z();
    }
    // Walls: normal pointing out of the bed (from the bed's centre to the wall).
    let mean = pts.iter().sum::<Vector3<f64>>() / pts.len() as f64;
    let mut d = mean - centre;
    d.z = 0.0;
    d
}

/// Corners, length, width, omega from five planes given as (normal, offset).
fn figures_from(planes: &[(Vector3<f64>, f64); 5]) -> Option<[f64; 15]> {
    let corner = |a: usize, b: usize| {
        intersect_three_planes(
            [planes[FLOOR].0, planes[a].0, planes[b].0],
            [planes[FLOOR].1, planes[a].1, planes[b].1],
            0.3,
        )
    };
    let a = corner(FRONT, LEFT)?;
    let b = corner(REAR, LEFT)?;
    let c = corner(REAR, RIGHT)?;
    let d = corner(FRONT, RIGHT)?;
    let length = ((a - b).norm() + (d - c).norm()) / 2.0;
    let width = ((a - d).norm() + (b - c).norm()) / 2.0;
    let omega = omega_deg(&a, &b);
    Some([
        a.x, a.y, a.z, b.x, b.y, b.z, c.x, c.y, c.z, d.x, d.y, d.z, length, width, omega,
    ])
}

/// frames.md: the signed angle, counter-clockwise about +z, from +y to the line AB in the x-y
/// plane, as a line (in (-90, 90]).
pub fn omega_deg(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    let v = b - a;
    // Rz(w) * (0, 1) = (-sin w, cos w).
    let mut w = (-v.x).atan2(v.y).to_degrees();
    while w > 90.0 {
        w -= 180.0;
    }
    while w <= -90.0 {
        w += 180.0;
    }
    w
}

fn corners(fig: &[f64; 15]) -> [Vector3<f64>; 4] {
    std::array::from_fn(|i| Vector3::new(fig[3 * i], fig[3 * i + 1], fig[3 * i + 2]))
}

/// Each surface's points without its neighbours' parts (see `measure`), cut from its
/// labelled points `labelled` (a cut is never made on a cut: see below). A surface that
/// would keep too few points keeps its points of the previous pass, `previous`.
///
/// The cuts are made on where each point's *beam* crosses the surface's plane, not on the
/// point: the beam's direction is exact, the point is displaced along it by the range noise,
/// and cutting on the noisy point (say, heights under the top edge) keeps the points whose
/// error happens to move them inside the cut, which biases the fit (a ~1 mm tilt of a board).
#[allow(clippy::too_many_arguments)]
fn clean_groups(
    labelled: &[Vec<Vector3<f64>>],
    previous: &[Vec<Vector3<f64>>],
    planes: &[RayPlane],
    fig: &[f64; 15],
    tops: &[f64; 5],
    min_points: usize,
    sensor: Option<Vector3<f64>>,
    hidden: [bool; 5],
) -> Vec<Vec<Vector3<f64>>> {
    let on_plane = |p: &Vector3<f64>, plane: &RayPlane| -> Vector3<f64> {
        match sensor {
            Some(s) => {
                let d = (p - s).normalize();
                let cos = plane.normal.dot(&d);
                if cos.abs() < 1e-3 {
                    *p
                } else {
                    s + d * ((plane.offset - plane.normal.dot(&s)) / cos)
                }
            }
            None => *p,
        }
    };
    let [a, b, c, d] = corners(fig);
    let floor = &planes[FLOOR];
    // Clearance from neighbouring surfaces: well beyond the noise, far below a board's size.
    let clear = |p: &RayPlane| (4.0 * p.sigma_range_m).clamp(0.03, 0.08);
    let ends = [(FRONT, a, d), (REAR, b, c), (LEFT, a, b), (RIGHT, d, c)];
    labelled
        .par_iter()
        .enumerate()
        .map(|(k, g)| {
            if hidden[k] {
                // A top strip only: nothing of a neighbour is in it.
                return g.clone();
            }
            let kept: Vec<Vector3<f64>> = if k == FLOOR {
                g.iter()
                    .filter(|p| {
                        let q = on_plane(p, floor);
                        [FRONT, REAR, LEFT, RIGHT]
                            .iter()
                            .all(|&w| -planes[w].distance(&q) > clear(&planes[w]))
                    })
                    .copied()
                    .collect()
            } else {
                let (_, p0, p1) = ends[[FRONT, REAR, LEFT, RIGHT]
                    .iter()
                    .position(|&w| w == k)
                    .unwrap()];
                let along = (p1 - p0).normalize();
                let (s0, s1) = (along.dot(&p0), along.dot(&p1));
                let margin = clear(&planes[k]) + 0.02;
                g.iter()
                    .filter(|p| {
                        let q = on_plane(p, &planes[k]);
                        let s = along.dot(&q);
                        let h = floor.distance(&q);
                        s > s0 + margin
                            && s < s1 - margin
                            && h < tops[k] - margin
                            && h > clear(floor)
                    })
                    .copied()
                    .collect()
            };
            if kept.len() >= min_points {
                kept
            } else {
                previous[k].clone()
            }
        })
        .collect()
}

/// The board's top strip in a wall's labelled points: the top-most dense 1 cm layer of
/// heights above the floor (the strip, not the outer face below it, which seen from outside
/// can hold more points per centimetre of height; dust above it is sparse). Returns the
/// layer's height and its points (within 3 cm of it), or `None` when nothing is dense.
fn top_layer(g: &[Vector3<f64>], floor: &RayPlane) -> Option<(f64, Vec<Vector3<f64>>)> {
    let heights: Vec<f64> = g.iter().map(|p| floor.distance(p)).collect();
    let hmax = heights.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let bin = 0.01;
    let bins = ((hmax.max(0.0) / bin) as usize + 1).min(1000);
    let mut hist = vec![0usize; bins];
    for &h in &heights {
        let b = ((hmax - h) / bin) as usize;
        if b < bins {
            hist[b] += 1;
        }
    }
    let peak = *hist.iter().max()?;
    let top = (0..bins).find(|&b| hist[b] * 10 >= peak * 3)?;
    // Centre the window on the layer (its top bin lies above the middle by the noise), so
    // that it cuts the strip's noise symmetrically.
    let mut h_strip = hmax - (top as f64 + 0.5) * bin;
    for _ in 0..3 {
        let mut inside: Vec<f64> = heights
            .iter()
            .copied()
            .filter(|h| (h - h_strip).abs() < 0.03)
            .collect();
        h_strip = median(&mut inside);
    }
    let strip = g
        .iter()
        .zip(&heights)
        .filter(|(_, h)| (*h - h_strip).abs() < 0.03)
        .map(|(p, _)| *p)
        .collect();
    Some((h_strip, strip))
}

/// How one wall is measured, decided once from its labelled points.
struct WallView {
    /// Its inner face cannot be used (the sensor is outside it, or sees it at so grazing an
    /// incidence that too few beams reach it): measured at the inner edge of its top strip.
    top_only: bool,
    /// The points its plane is fitted to: the face between the floor and the top strip (a
    /// first cut on the points' heights; the passes in `measure` refine it on the beams), or
    /// for a top-only wall the strip.
    points: Vec<Vector3<f64>>,
    /// The top strip's points, when one is seen (the height falls back to it).
    strip: Option<Vec<Vector3<f64>>>,
    /// Height of the strip above the floor (metres): where the top edge is searched.
    top_guess_m: f64,
    /// For a wall whose inner face is hidden, the horizontal normal of its outer face when
    /// that is seen well (its label's points below the strip fit a vertical plane): the yaw
    /// of the inner edge, for a board of constant thickness.
    outer_normal: Option<Vector3<f64>>,
}

impl BedCorners {
    /// Splits a wall's labelled points into its face band and its top strip, and decides
    /// whether the face can be used. The label holds the face, the board's top strip and the
    /// floor's rim; fitting all of them at once (a grazing face has few points next to a
    /// dense strip) tilts the plane by degrees, and the later passes cannot recover.
    fn wall_view(
        &self,
        g: &[Vector3<f64>],
        floor: &RayPlane,
        centre: &Vector3<f64>,
        model: FitModel,
    ) -> WallView {
        let c = &self.config;
        let layer = top_layer(g, floor);
        let top_guess_m = layer.as_ref().map_or_else(
            || {
                let mut h: Vec<f64> = g.iter().map(|p| floor.distance(p)).collect();
                h.sort_by(f64::total_cmp);
                h.get(((h.len() as f64) * 0.98) as usize)
                    .copied()
                    .unwrap_or(0.0)
            },
            |l| l.0,
        );
        let strip = layer.map(|l| l.1).filter(|s| s.len() >= c.min_strip_points);
        let clear = (4.0 * floor.sigma_range_m).clamp(0.03, 0.08);
        let band: Vec<Vector3<f64>> = g
            .iter()
            .filter(|p| {
                let h = floor.distance(p);
                h > clear && h < top_guess_m - clear
            })
            .copied()
            .collect();
        let mean = g.iter().sum::<Vector3<f64>>() / g.len().max(1) as f64;
        let outward = Vector3::new(mean.x - centre.x, mean.y - centre.y, 0.0).try_normalize(1e-9);
        let sensor = match model {
            FitModel::Rays { sensor } => Some(Vector3::from(sensor)),
            FitModel::Tls => None,
        };
        let face_hidden = match (sensor, outward) {
            (Some(s), Some(out)) => {
                let mut across: Vec<f64> = g.iter().map(|p| out.dot(p)).collect();
                out.dot(&s) >= median(&mut across) - c.top_only_within_m
            }
            _ => false,
        };
        // Too few points on the face to fit it (after trimming: a grazing face's band also
        // holds a neighbour's points), or too thin a band.
        let band_fit = (band.len() >= c.min_points)
            .then(|| fit_plane_model(&band, model, Vector3::zeros(), c.trim_sigma))
            .flatten()
            .filter(|p| p.used >= c.min_points && p.spread_m[1] >= c.min_spread_m);
        let face_too_sparse = band_fit.is_none();
        let top_only = c.top_only_walls
            && sensor.is_some()
            && strip.is_some()
            && (face_hidden || face_too_sparse);
        // Seen from outside, the band is the board's outer face; it gives only the yaw, so
        // as many points as a strip needs will do (seen at grazing incidence they are few,
        // but precise across the face).
        let outer_normal = (top_only && face_hidden && band.len() >= c.min_strip_points)
            .then(|| fit_plane_model(&band, model, Vector3::zeros(), c.trim_sigma))
            .flatten()
            .filter(|p| p.used >= c.min_strip_points && p.spread_m[1] >= c.min_spread_m)
            .filter(|p| p.normal.dot(&floor.normal).abs() < 0.05)
            .map(|p| (p.normal - floor.normal * p.normal.dot(&floor.normal)).normalize());
        WallView {
            top_only,
            points: if top_only {
                strip.clone().unwrap_or_default()
            } else if face_too_sparse {
                // Too few points in the band: the fit then fails, naming the wall.
                g.to_vec()
            } else {
                band
            },
            strip,
            top_guess_m,
            outer_normal,
        }
    }

    /// `sensor`: the sensor position in W when known (always with the beam model; with
    /// `fit: tls` only when given), which the top edges are measured from.
    fn measure(
        &self,
        cloud: &PointCloud,
        model: FitModel,
        sensor: Option<[f64; 3]>,
        range_offset_sigma: f64,
    ) -> Result<Measurement, StageError> {
        let c = &self.config;
        let lab = cloud.label.as_ref().ok_or_else(|| {
            StageError::input("the cloud has no labels: run a segmenter (segment_bed) first")
        })?;
        let groups: Vec<Vec<Vector3<f64>>> = SURFACES
            .par_iter()
            .map(|(code, _)| {
                (0..cloud.len())
                    .filter(|&i| lab[i] == *code)
                    .map(|i| cloud.point(i))
                    .collect()
            })
            .collect();
        for (g, (_, name)) in groups.iter().zip(SURFACES) {
            if g.len() < c.min_points {
                return Err(StageError::failed(format!(
                    "{name}: {} points labelled, at least {} needed (option min_points): the surface is missing or hidden",
                    g.len(),
                    c.min_points
                )));
            }
        }
        let all: Vec<Vector3<f64>> = groups.iter().flatten().copied().collect();
        let centre = all.iter().sum::<Vector3<f64>>() / all.len() as f64;
        let sensor = sensor.map(Vector3::from);
        let every: Vec<Vector3<f64>> = (0..cloud.len())
            .into_par_iter()
            .map(|i| cloud.point(i))
            .collect();
        // Each wall's face band and top strip, from heights over a first floor plane.
        let floor0 = fit_plane_model(&groups[FLOOR], model, Vector3::z(), c.trim_sigma)
            .ok_or_else(|| StageError::failed("bed floor: its points do not define a plane"))?;
        let beam_origin = match model {
            FitModel::Rays { sensor } => Some(Vector3::from(sensor)),
            FitModel::Tls => None,
        };
        let views: Vec<Option<WallView>> = groups
            .par_iter()
            .enumerate()
            .map(|(k, g)| (k != FLOOR).then(|| self.wall_view(g, &floor0, &centre, model)))
            .collect();
        // What every pass cuts from: the labels, a top-only wall's strip.
        let labelled: Vec<Vec<Vector3<f64>>> = groups
            .into_iter()
            .zip(&views)
            .map(|(g, v)| match v {
                Some(v) if v.top_only => v.points.clone(),
                _ => g,
            })
            .collect();
        let mut groups: Vec<Vec<Vector3<f64>>> = labelled
            .iter()
            .zip(&views)
            .map(|(g, v)| v.as_ref().map_or_else(|| g.clone(), |v| v.points.clone()))
            .collect();
        // First pass on the face bands; the next ones refit each surface without the parts
        // that belong to its neighbours, cut on the beams: the rest of a wall's top strip
        // (horizontal, it would tilt the wall outward), the columns next to the perpendicular
        // walls, and the floor's rim against the walls.
        let mut pass = 0;
        let mut last: Option<[f64; 15]> = None;
        // Each wall's top for the cuts: its strip's height (the cut keeps a margin of several
        // centimetres, so the top edge proper is measured only once, at the end).
        let tops: [f64; 5] =
            std::array::from_fn(|k| views[k].as_ref().map_or(0.0, |v| v.top_guess_m));
        let (fitted, fig) = loop {
            // The first pass fits the floor's labelled points, as `floor0` did: reuse it.
            let floor_fit = (pass == 0).then_some(&floor0);
            let fitted = self.fit_all(&groups, &views, model, &centre, &every, floor_fit)?;
            let params: [(Vector3<f64>, f64); 5] =
                std::array::from_fn(|k| (fitted.planes[k].normal, fitted.planes[k].offset));
            let fig = figures_from(&params).ok_or_else(|| {
                StageError::failed("bed corners: the floor and wall planes do not intersect in four corners (walls near parallel?)")
            })?;
            pass += 1;
            // The cleaning is repeated until the figures settle to 0.1 mm (and 1e-4 deg), far
            // under their sigma; the cut moves a few of the floor's many points on every
            // pass, so they may not settle any closer.
            let settled = last
                .as_ref()
                .is_some_and(|l: &[f64; 15]| l.iter().zip(&fig).all(|(a, b)| (a - b).abs() < 1e-4));
            if pass == MAX_PASSES || settled {
                break (fitted, fig);
            }
            last = Some(fig);
            groups = clean_groups(
                &labelled,
                &groups,
                &fitted.planes,
                &fig,
                &tops,
                self.config.min_points,
                beam_origin,
                fitted.hidden(),
            );
        };
        let edges = self.edges(&fitted, &views, &fig, &every, sensor, model)?;
        let planes = &fitted.planes;
        let floor = &planes[FLOOR];
        let mut wall_heights = serde_json::Map::new();
        let mut heights = vec![];
        let mut height_sigmas = vec![];
        for (k, edge) in [FRONT, REAR, LEFT, RIGHT].into_iter().zip(&edges) {
            wall_heights.insert(
                SURFACES[k].1.to_string(),
                json!({"height_mm": edge.height_m * 1000.0, "sigma_mm": edge.sigma_m * 1000.0, "beams": edge.beams,
                    "sigma_parts_mm": {"fit": edge.sigma.fit_m * 1000.0, "jackknife": edge.sigma.jackknife_m * 1000.0,
                        "face": edge.sigma.face_m * 1000.0, "floor": edge.sigma.floor_m * 1000.0}}),
            );
            heights.push(edge.height_m);
            // The floor's share is common to the four walls: added once below.
            height_sigmas.push(
                (edge.sigma_m.powi(2) - edge.sigma.floor_m.powi(2))
                    .max(0.0)
                    .sqrt(),
            );
        }
        let height = median(&mut heights.clone());
        // Median of four ~ mean of the middle two: sqrt(pi/2)/2 of one wall's sigma, plus the
        // floor offset's own uncertainty (shared by all four heights).
        let mean_sigma2 = height_sigmas.iter().map(|s| s * s).sum::<f64>() / 4.0;
        let height_sigma = ((std::f64::consts::FRAC_PI_2 * mean_sigma2 / 4.0)
            + distance_variance(floor, &centre))
        .sqrt();

        let sig = self.propagate(
            planes,
            &views,
            model,
            &groups,
            &centre,
            &every,
            range_offset_sigma,
        )?;
        let figures = figures_in_mm(&fig, height);
        let sigma = figures_in_mm(&sig, height_sigma);
        for (name, value, range) in [
            ("length", figures.length_mm, c.length_mm),
            ("width", figures.width_mm, c.width_mm),
            ("height", figures.height_mm, c.height_mm),
        ] {
            if value < range[0] || value > range[1] {
                return Err(StageError::failed(format!(
                    "bed {name} {value:.1} mm is outside this truck type's expected range [{}, {}] mm (option {name}_mm): wrong truck type for this pipeline, or a bad segmentation",
                    range[0], range[1]
                )));
            }
        }
        let surfaces: serde_json::Map<String, serde_json::Value> = SURFACES
            .iter()
            .zip(planes)
            .zip(&groups)
            .map(|(((_, name), p), g)| {
                (
                    name.to_string(),
                    json!({
                        "points": g.len(), "used": p.used, "rms_mm": p.rms_m * 1000.0,
                        "range_sigma_mm": p.sigma_range_m * 1000.0,
                        "normal": [p.normal.x, p.normal.y, p.normal.z], "offset_m": p.offset,
                        "spread_m": p.spread_m,
                    }),
                )
            })
            .collect();
        Ok(Measurement {
            repark: figures.omega_deg.abs() > c.repark_omega_deg,
            figures,
            sigma,
            source: "bed_corners".into(),
            quality: json!({
                "fit": match model { FitModel::Rays { .. } => "rays", FitModel::Tls => "tls" },
                "surfaces": surfaces,
                "wall_heights": wall_heights,
                "range_offset_sigma_mm": range_offset_sigma * 1000.0,
                // Walls whose inner face the sensor cannot see: measured at the inner edge of
                // the board's top, assuming the board stands perpendicular to the floor.
                "seen_from_above_only": SURFACES.iter().zip(fitted.hidden()).filter(|(_, h)| *h).map(|((_, n), _)| *n).collect::<Vec<_>>(),
            }),
        })
    }

    /// The top edge of each wall (front, rear, left, right) from every beam near it; for a
    /// wall seen from above only, or whose face too few beams reach near its top (a grazing
    /// face), the height of its top strip.
    fn edges(
        &self,
        fitted: &Fitted,
        views: &[Option<WallView>],
        fig: &[f64; 15],
        every: &[Vector3<f64>],
        sensor: Option<Vector3<f64>>,
        model: FitModel,
    ) -> Result<Vec<TopEdge>, StageError> {
        let planes = &fitted.planes;
        let floor = &planes[FLOOR];
        // A board's height from its top strip alone: the strip plane above the floor at the
        // strip's centroid; the jackknife refits the strip without each stretch along it.
        let strip_height = |pts: &[Vector3<f64>], along: &Vector3<f64>| -> Option<TopEdge> {
            let fit = |pts: &[Vector3<f64>]| {
                fit_plane_model(pts, model, Vector3::z(), self.config.trim_sigma)
            };
            let strip = fit(pts)?;
            let centroid = pts.iter().sum::<Vector3<f64>>() / pts.len() as f64;
            let on_strip = centroid - strip.normal * strip.distance(&centroid);
            let height = |plane: &RayPlane| {
                // Where the plane lies over the same point of the floor.
                let moved = on_strip
                    - floor.normal * plane.distance(&on_strip) / plane.normal.dot(&floor.normal);
                floor.distance(&moved)
            };
            let (lo, hi) = pts
                .iter()
                .map(|p| along.dot(p))
                .fold((f64::INFINITY, f64::NEG_INFINITY), |a, x| {
                    (a.0.min(x), a.1.max(x))
                });
            let block = |p: &Vector3<f64>| {
                (((along.dot(p) - lo) / (hi - lo).max(1e-9) * JACKKNIFE_BLOCKS as f64) as usize)
                    .min(JACKKNIFE_BLOCKS - 1)
            };
            let leave_out: Vec<f64> = (0..JACKKNIFE_BLOCKS)
                .filter_map(|i| {
                    let rest: Vec<Vector3<f64>> =
                        pts.iter().filter(|p| block(p) != i).copied().collect();
                    fit(&rest).map(|p| height(&p))
                })
                .collect();
            let sigma = EdgeSigma {
                // Both planes' uncertainty where the strip is (their offsets alone are at
                // W's origin, metres away: a tilt's lever arm would count there).
                fit_m: distance_variance(&strip, &on_strip).sqrt(),
                jackknife_m: jackknife_sigma(&leave_out),
                face_m: 0.0,
                floor_m: distance_variance(floor, &on_strip).sqrt(),
            };
            Some(TopEdge {
                height_m: height(&strip),
                sigma_m: sigma.total(),
                sigma,
                beams: strip.used,
                face_lever: 0.0,
                edge_point: Vector3::zeros(),
            })
        };
        let [a, b, c, d] = corners(fig);
        [(FRONT, a, d), (REAR, b, c), (LEFT, a, b), (RIGHT, d, c)]
            .par_iter()
            .map(|&(k, p0, p1)| {
                let view = views[k].as_ref().expect("every wall has a view");
                let along = (p1 - p0).normalize();
                let from_strip = || strip_height(view.strip.as_ref()?, &along);
                if fitted.strips[k].is_some() {
                    return from_strip().ok_or_else(|| {
                        StageError::failed(format!("{}: its top strip does not define a plane", SURFACES[k].1))
                    });
                }
                // Which beams cross the top edge depends on where they come from: without
                // the sensor's position only the top strip can give the height.
                let Some(sensor) = sensor else {
                    return from_strip().ok_or_else(|| {
                        StageError::failed(format!(
                            "{}: no top strip is seen, and measuring the top edge from the beams needs the sensor position (give `sensor_position` or `calibration`)",
                            SURFACES[k].1
                        ))
                    });
                };
                let (s0, s1) = (along.dot(&p0), along.dot(&p1));
                // The board's interior part: beams near a corner see two boards.
                let inset = 0.1 * (s1 - s0);
                let geometry = |face: (Vector3<f64>, f64), floor: (Vector3<f64>, f64)| BoardGeometry {
                    sensor,
                    face_normal: face.0,
                    face_offset: face.1,
                    floor_normal: floor.0,
                    floor_offset: floor.1,
                    along,
                    span: [s0 + inset, s1 - inset],
                    max_thickness_m: self.config.board_thickness_max_m,
                    sigma_range_m: planes[k].sigma_range_m.max(0.002),
                    top_guess_m: view.top_guess_m,
                };
                let (face0, floor0) = ((planes[k].normal, planes[k].offset), (floor.normal, floor.offset));
                let Some(mut edge) = top_edge(every, &geometry(face0, floor0)) else {
                    return from_strip().ok_or_else(|| {
                        StageError::failed(format!(
                            "{}: too few beams reach its top edge to measure the height, and no top strip is seen",
                            SURFACES[k].1
                        ))
                    });
                };
                // The edge is found from where each beam crosses the face plane, and its height
                // is taken above the floor plane: both planes' uncertainty moves it (a face
                // seen from above at grazing incidence moves the crossings by several times
                // its own offset). Their covariances through a numerical Jacobian, one
                // sigma's step per parameter (the misfit steps where a beam changes side).
                let height_at = |face, floor| top_edge_height(every, &geometry(face, floor));
                let through = |plane: &RayPlane, moved: &dyn Fn((Vector3<f64>, f64)) -> Option<f64>| -> f64 {
                    let jac: Vector3<f64> = Vector3::from_fn(|j, _| {
                        let step = plane.covariance[(j, j)].max(0.0).sqrt();
                        if step == 0.0 {
                            return 0.0;
                        }
                        let mut delta = Vector3::zeros();
                        delta[j] = step;
                        let plus = moved(plane.perturbed(&delta));
                        let minus = moved(plane.perturbed(&-delta));
                        match (plus, minus) {
                            (Some(p), Some(m)) => (p - m) / (2.0 * step),
                            _ => 0.0,
                        }
                    });
                    (jac.transpose() * plane.covariance * jac)[(0, 0)].max(0.0)
                };
                let face_var = through(&planes[k], &|face| height_at(face, floor0));
                let floor_var = through(floor, &|floor| height_at(face0, floor));
                // The re-run edge moves in steps of whole beams (a one-sigma move of the face
                // can leave it where it was): not less than the face's uncertainty where the
                // beams pinning the edge cross it, through their lever.
                let face_lever = edge.face_lever.abs() * distance_variance(&planes[k], &edge.edge_point).sqrt();
                edge.sigma.face_m = face_var.sqrt().max(face_lever);
                edge.sigma.floor_m = floor_var.sqrt();
                edge.sigma_m = edge.sigma.total();
                Ok(edge)
            })
            .collect()
    }

    fn fit_all(
        &self,
        groups: &[Vec<Vector3<f64>>],
        views: &[Option<WallView>],
        model: FitModel,
        centre: &Vector3<f64>,
        every: &[Vector3<f64>],
        floor_fit: Option<&RayPlane>,
    ) -> Result<Fitted, StageError> {
        let c = &self.config;
        let fits: Vec<Result<WallFit, StageError>> = groups
            .par_iter()
            .enumerate()
            .map(|(k, g)| {
                let name = SURFACES[k].1;
                if let Some(view) = views[k].as_ref().filter(|v| v.top_only) {
                    return self.fit_hidden_wall(k, g, view.outer_normal, model, centre, every);
                }
                let known = floor_fit.filter(|_| k == FLOOR).cloned();
                let p = known
                    .or_else(|| fit_plane_model(g, model, orient_hint(k, centre, g), c.trim_sigma))
                    .ok_or_else(|| StageError::failed(format!("{name}: its points do not define a plane")))?;
                if p.spread_m[1] < c.min_spread_m {
                    return Err(StageError::failed(format!(
                        "{name}: too thin to define a plane: its points spread {:.3} m across (option min_spread_m = {})",
                        p.spread_m[1], c.min_spread_m
                    )));
                }
                if p.used < c.min_points {
                    return Err(StageError::failed(format!("{name}: only {} points fit a plane (option min_points)", p.used)));
                }
                Ok((p, None))
            })
            .collect();
        let (planes, strips) = fits
            .into_iter()
            .collect::<Result<Vec<_>, _>>()?
            .into_iter()
            .unzip();
        Ok(Fitted { planes, strips })
    }

    /// A wall seen only from above (its label is a horizontal strip): the strip's plane, its
    /// inner edge from the beams ([`inner_edge`]), and the wall plane through that edge,
    /// perpendicular to the floor (an assumption this mode documents in the quality block).
    fn fit_hidden_wall(
        &self,
        k: usize,
        g: &[Vector3<f64>],
        outer_normal: Option<Vector3<f64>>,
        model: FitModel,
        centre: &Vector3<f64>,
        every: &[Vector3<f64>],
    ) -> Result<WallFit, StageError> {
        let c = &self.config;
        let name = SURFACES[k].1;
        let FitModel::Rays { sensor } = model else {
            return Err(StageError::failed(format!(
                "{name}: only the board's top is seen (the sensor is outside its inner face); measuring it needs the beam model (fit: rays and the sensor position)"
            )));
        };
        let strip = fit_plane_model(g, model, Vector3::z(), c.trim_sigma).ok_or_else(|| {
            StageError::failed(format!("{name}: its top strip does not define a plane"))
        })?;
        if g.len() < c.min_strip_points {
            return Err(StageError::failed(format!(
                "{name}: only {} points on its top (option min_strip_points)",
                g.len()
            )));
        }
        let long_axis = fit_plane(g.iter().copied())
            .ok_or_else(|| {
                StageError::failed(format!("{name}: its top strip does not define a plane"))
            })?
            .eigenvectors[2];
        let along = Vector3::new(long_axis.x, long_axis.y, 0.0).normalize();
        let mean = g.iter().sum::<Vector3<f64>>() / g.len() as f64;
        let mut outward = along.cross(&Vector3::z()).normalize();
        if outward.dot(&(mean - centre)) < 0.0 {
            outward = -outward;
        }
        let mut across: Vec<f64> = g.iter().map(|p| outward.dot(p)).collect();
        across.sort_by(f64::total_cmp);
        let guess = across[across.len() / 50];
        let mut s_along: Vec<f64> = g.iter().map(|p| along.dot(p)).collect();
        s_along.sort_by(f64::total_cmp);
        let (s0, s1) = (
            s_along[s_along.len() / 20],
            s_along[s_along.len() * 19 / 20],
        );
        let geometry = StripGeometry {
            sensor: Vector3::from(sensor),
            strip_normal: strip.normal,
            strip_offset: strip.offset,
            outward,
            along,
            span: [s0, s1],
            guess,
            max_thickness_m: c.board_thickness_max_m,
            sigma_range_m: strip.sigma_range_m.max(0.002),
        };
        let edge = inner_edge(every, &geometry, outer_normal).ok_or_else(|| {
            StageError::failed(format!(
                "{name}: too few beams reach its top strip to find its inner edge"
            ))
        })?;
        // Orientation about the vertical from the edge's ends: its sigma over the strip's
        // half length.
        let yaw_sigma = edge.sigma_m / ((s1 - s0).max(0.1) / 2.0);
        let wall = RayPlane {
            normal: edge.outward,
            offset: edge.offset,
            tangent: [edge.along, strip.normal],
            covariance: nalgebra::Matrix3::from_diagonal(&Vector3::new(
                yaw_sigma * yaw_sigma,
                0.0,
                edge.sigma_m * edge.sigma_m,
            )),
            used: g.len(),
            sigma_range_m: strip.sigma_range_m,
            rms_m: strip.rms_m,
            spread_m: strip.spread_m,
        };
        Ok((wall, Some((strip, mean))))
    }

    /// 1-sigma of corners, length, width, omega: the five planes' covariances (independent
    /// fits) through a numerical Jacobian; plus, when the calibration's range offset is
    /// uncertain, the effect of shifting every range by its sigma (refit, difference).
    #[allow(clippy::too_many_arguments)]
    fn propagate(
        &self,
        planes: &[RayPlane],
        views: &[Option<WallView>],
        model: FitModel,
        groups: &[Vec<Vector3<f64>>],
        centre: &Vector3<f64>,
        every: &[Vector3<f64>],
        range_offset_sigma: f64,
    ) -> Result<[f64; 15], StageError> {
        let base: [(Vector3<f64>, f64); 5] =
            std::array::from_fn(|k| (planes[k].normal, planes[k].offset));
        let f0 = figures_from(&base)
            .ok_or_else(|| StageError::failed("bed corners: degenerate planes"))?;
        let mut jac = DMatrix::zeros(15, 15);
        let h = 1e-6;
        for k in 0..5 {
            for j in 0..3 {
                let mut delta = Vector3::zeros();
                let mut eval = |s: f64| {
                    delta[j] = s * h;
                    let mut p = base;
                    p[k] = planes[k].perturbed(&delta);
                    figures_from(&p)
                };
                let (plus, minus) = (eval(1.0), eval(-1.0));
                if let (Some(a), Some(b)) = (plus, minus) {
                    for r in 0..15 {
                        jac[(r, k * 3 + j)] = (a[r] - b[r]) / (2.0 * h);
                    }
                }
            }
        }
        let mut cov = DMatrix::zeros(15, 15);
        for (k, plane) in planes.iter().enumerate() {
            cov.view_mut((k * 3, k * 3), (3, 3))
                .copy_from(&plane.covariance);
        }
        let out = &jac * cov * jac.transpose();
        let mut extra = DVector::zeros(15);
        if range_offset_sigma > 0.0 {
            if let FitModel::Rays { sensor } = model {
                let s = Vector3::from(sensor);
                let shifted: Vec<Vec<Vector3<f64>>> = groups
                    .iter()
                    .map(|g| {
                        g.iter()
                            .map(|p| p + (p - s).normalize() * range_offset_sigma)
                            .collect()
                    })
                    .collect();
                let shifted_every: Vec<Vector3<f64>> = every
                    .par_iter()
                    .map(|p| p + (p - s).normalize() * range_offset_sigma)
                    .collect();
                let refit = self.fit_all(&shifted, views, model, centre, &shifted_every, None)?;
                let p: [(Vector3<f64>, f64); 5] =
                    std::array::from_fn(|k| (refit.planes[k].normal, refit.planes[k].offset));
                if let Some(f1) = figures_from(&p) {
                    for r in 0..15 {
                        extra[r] = f1[r] - f0[r];
                    }
                }
            }
        }
        Ok(std::array::from_fn(|r| {
            (out[(r, r)] + extra[r] * extra[r]).max(0.0).sqrt()
        }))
    }
}

/// Variance of a plane's signed distance at point `p`, from its covariance (tangent
/// rotations and offset, see [`RayPlane::perturbed`]).
fn distance_variance(plane: &RayPlane, p: &Vector3<f64>) -> f64 {
    let j = Vector3::new(plane.tangent[0].dot(p), plane.tangent[1].dot(p), -1.0);
    (j.transpose() * plane.covariance * j)[(0, 0)].max(0.0)
}

/// The calibration's own 1-sigma, as `calibrate_321` writes it in the file's diagnostics
/// (`sigma.axes_deg.x`, `sigma.origin_mm`): W itself is only known that well, so a corner in W
/// and omega are uncertain by that much more than the bed fit alone says.
struct FrameSigma {
    /// Direction of W's x axis, radians. x lies in the ground plane, whose normal is known far
    /// better (`axes_deg.z`), so this is a rotation about z: a yaw of the whole frame.
    yaw_rad: f64,
    /// W's origin, metres, along W's axes.
    origin_m: [f64; 3],
}

impl FrameSigma {
    fn of(cal: &Calibration) -> Option<FrameSigma> {
        let sigma = cal.diagnostics.get("sigma")?;
        let yaw_deg = sigma.get("axes_deg")?.get("x")?.as_f64()?;
        let origin = sigma.get("origin_mm")?.as_array()?;
        let origin_mm: Vec<f64> = origin.iter().filter_map(|v| v.as_f64()).collect();
        let finite = yaw_deg.is_finite() && origin_mm.iter().all(|v| v.is_finite());
        (origin_mm.len() == 3 && finite).then(|| FrameSigma {
            yaw_rad: yaw_deg.to_radians(),
            origin_m: [origin_mm[0] / 1e3, origin_mm[1] / 1e3, origin_mm[2] / 1e3],
        })
    }

    /// Adds the frame's uncertainty to the corners' and omega's 1-sigma, treating the origin
    /// and the yaw as independent (a yaw δ about W's origin moves a corner p by δ (-p_y, p_x)).
    /// Length, width and height do not depend on the frame. The parts are kept in `quality`.
    fn add_to(&self, m: &mut Measurement) {
        let figures = m.figures.clone();
        let corners = [
            (&figures.a_mm, &mut m.sigma.a_mm),
            (&figures.b_mm, &mut m.sigma.b_mm),
            (&figures.c_mm, &mut m.sigma.c_mm),
            (&figures.d_mm, &mut m.sigma.d_mm),
        ];
        let origin_mm = self.origin_m.map(|v| v * 1e3);
        for (p, sigma) in corners {
            let from_yaw = [p[1] * self.yaw_rad, p[0] * self.yaw_rad, 0.0];
            for axis in 0..3 {
                sigma[axis] = sigma[axis].hypot(origin_mm[axis]).hypot(from_yaw[axis]);
            }
        }
        m.sigma.omega_deg = m.sigma.omega_deg.hypot(self.yaw_rad.to_degrees());
        if let Some(quality) = m.quality.as_object_mut() {
            quality.insert(
                "calibration_sigma_included".into(),
                json!({"yaw_deg": self.yaw_rad.to_degrees(), "origin_mm": origin_mm}),
            );
        }
    }
}

/// Figures from the corner/length/width/omega vector `v` (A, B, C, D in metres, length and
/// width in metres, omega in degrees) and a height in metres, as the report's millimetres.
/// The same layout serves the values and their 1-sigma.
fn figures_in_mm(v: &[f64], height_m: f64) -> BedFigures {
    let mm = |i: usize| [v[i] * 1000.0, v[i + 1] * 1000.0, v[i + 2] * 1000.0];
    BedFigures {
        a_mm: mm(0),
        b_mm: mm(3),
        c_mm: mm(6),
        d_mm: mm(9),
        length_mm: v[12] * 1000.0,
        width_mm: v[13] * 1000.0,
        height_mm: height_m * 1000.0,
        omega_deg: v[14],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bed_scene_test::{foam, heavy, light, scan, scan_spec, truth, TruckSpec};
    use crate::segment_bed::{SegmentBed, SegmentBedConfig};

    fn corners_config(kind: &str, sensor: [f64; 3]) -> BedCornersConfig {
        let (l, w, h) = match kind {
            "heavy" => ([8000.0, 11000.0], [2200.0, 2600.0], [500.0, 1200.0]),
            "light" => ([3500.0, 5000.0], [1800.0, 2300.0], [300.0, 800.0]),
            _ => ([1800.0, 2200.0], [1600.0, 2000.0], [400.0, 600.0]),
        };
        BedCornersConfig {
            length_mm: l,
            width_mm: w,
            height_mm: h,
            repark_omega_deg: 1.0,
            calibration: String::new(),
            sensor_position: Some(sensor),
            fit: PlaneFitMethod::Rays,
            min_points: d_min_points(),
            min_spread_m: d_min_spread(),
            trim_sigma: d_trim(),
            board_thickness_max_m: d_thickness(),
            top_only_within_m: d_top_only(),
            top_only_walls: true,
            min_strip_points: d_min_strip_points(),
        }
    }

    fn segment(t: &TruckSpec, cloud: PointCloud) -> PointCloud {
        let on_ground = t.floor == 0.0;
        let config: SegmentBedConfig = serde_json::from_value(json!({
            "region_min": [-1.0, -3.0, -0.5], "region_max": [7.5, 15.0, 5.0], "cab_toward": "-y",
            "floor_height_m": if on_ground { [-0.05, 0.05] } else { [0.3, 2.5] },
        }))
        .unwrap();
        let stage = SegmentBed::new(config, &BuildContext::default()).unwrap();
        let out = stage
            .run(&Input::single(Output::cloud(cloud)), &RunContext::default())
            .unwrap();
        (*out.cloud.unwrap()).clone()
    }

    fn measure(config: BedCornersConfig, cloud: PointCloud) -> Result<Measurement, StageError> {
        let stage = BedCorners::new(config, &BuildContext::default())?;
        let out = stage.run(&Input::single(Output::cloud(cloud)), &RunContext::default())?;
        Ok((*out.measurement.unwrap()).clone())
    }

    /// Twice the README's worst errors ("Accuracy", `evaluate --count 20`, calibration
    /// through the pipeline, seeds 1-3): length 2.2, width 1.1, height 1.7 and corner A 2.2 mm,
    /// omega 0.033 deg. A corner's bound holds for its distance from the truth.
    const BOUND_MM: [(&str, f64); 4] = [
        ("length", 4.4),
        ("width", 2.2),
        ("height", 3.4),
        ("corner", 4.4),
    ];
    const BOUND_OMEGA_DEG: f64 = 0.066;

    fn bound(name: &str) -> f64 {
        BOUND_MM.iter().find(|b| b.0 == name).unwrap().1
    }

    /// Every figure within twice the accuracy the README states for it and within 4 of its
    /// reported sigma of the truth, and the sigma itself smaller than that accuracy.
    fn check(m: &Measurement, t: &bedscan_pipeline::measurement::BedFigures, label: &str) {
        let f = &m.figures;
        let s = &m.sigma;
        let mut rows = vec![
            (
                "length",
                f.length_mm,
                t.length_mm,
                s.length_mm,
                bound("length"),
            ),
            ("width", f.width_mm, t.width_mm, s.width_mm, bound("width")),
            (
                "height",
                f.height_mm,
                t.height_mm,
                s.height_mm,
                bound("height"),
            ),
            (
                "omega",
                f.omega_deg,
                t.omega_deg,
                s.omega_deg,
                BOUND_OMEGA_DEG,
            ),
        ];
        for (name, fm, tm, sm) in [("A", f.a_mm, t.a_mm, s.a_mm), ("C", f.c_mm, t.c_mm, s.c_mm)] {
            let distance = (Vector3::from(fm) - Vector3::from(tm)).norm();
            assert!(
                distance <= bound("corner"),
                "{label} {name}: {distance:.2} mm from the truth (bound {} mm)",
                bound("corner")
            );
            for k in 0..3 {
                rows.push((name, fm[k], tm[k], sm[k], bound("corner")));
            }
        }
        for (name, measured, truth, sigma, bound) in rows {
            assert!(
                sigma > 0.0 && sigma < bound,
                "{label} {name}: sigma {sigma} (bound {bound})"
            );
            let error = (measured - truth).abs();
            assert!(
                error <= bound && error <= 4.0 * sigma,
                "{label} {name}: measured {measured:.3} truth {truth:.3} sigma {sigma:.3} bound {bound}"
            );
        }
    }

    #[test]
    fn heavy_light_and_foam_beds_match_the_truth_within_sigma() {
        let cases = [
            ("heavy", heavy(3.5, [0.6, -0.8]), [3.6, 6.0, 5.5]),
            ("light", light(-4.0, [-0.5, 0.7]), [2.8, 5.3, 4.5]),
            ("foam", foam(1.2), [1.3, 2.0, 3.5]),
        ];
        for (seed, (kind, t, sensor)) in cases.into_iter().enumerate() {
            let cloud = segment(&t, scan(&t, &scan_spec(sensor, 10 + seed as u64)));
            let m = measure(corners_config(kind, sensor), cloud).unwrap();
            check(&m, &truth(&t), kind);
            assert_eq!(m.repark, t.yaw.to_degrees().abs() > 1.0, "{kind}");
        }
    }

    /// Each wall's own height and 1-sigma (`quality.wall_heights`) are honest: over scenes
    /// of both truck types, error / sigma has an RMS near 1 (not above 1.5, not so small that
    /// the sigma says nothing), and the errors themselves stay within a few millimetres.
    #[test]
    fn each_walls_height_sigma_is_honest() {
        let mut z = vec![];
        for seed in 0..4u64 {
            let yaw = [-3.0, 1.5, 4.0, -0.5][seed as usize];
            let offset = [[0.3, -0.4], [-0.2, 0.6], [0.0, 0.2], [0.4, 0.0]][seed as usize];
            for (kind, t, sensor) in [
                ("heavy", heavy(yaw, offset), [3.6, 6.0, 5.5]),
                ("light", light(yaw, offset), [2.8, 5.3, 4.5]),
            ] {
                let cloud = segment(&t, scan(&t, &scan_spec(sensor, 40 + seed)));
                let m = measure(corners_config(kind, sensor), cloud).unwrap();
                for wall in ["front wall", "rear wall", "left wall", "right wall"] {
                    let w = &m.quality["wall_heights"][wall];
                    let (h, s) = (
                        w["height_mm"].as_f64().unwrap(),
                        w["sigma_mm"].as_f64().unwrap(),
                    );
                    let error = h - t.board * 1000.0;
                    assert!(
                        error.abs() < 5.0,
                        "{kind} seed {seed} {wall}: {h:.2} mm, sigma {s:.2}"
                    );
                    z.push(error / s);
                }
            }
        }
        let rms = (z.iter().map(|z| z * z).sum::<f64>() / z.len() as f64).sqrt();
        assert!(
            rms > 0.3 && rms <= 1.5,
            "error / sigma RMS {rms:.2} over {} walls: {z:.2?}",
            z.len()
        );
    }

    /// A board right under the sensor (its face seen at grazing incidence, mixed in its
    /// label with its top strip and the floor) and boards seen only from outside (the rear of
    /// a light truck, the left board of the foam bed, whose outer face gives the yaw):
    /// within the reported sigma like the rest, the hidden ones measured at their top strip.
    #[test]
    fn boards_under_or_beyond_the_sensor_are_measured() {
        let cases = [
            ("light", light(1.5, [0.0, 0.0]), [2.95, 6.95, 4.5], None),
            (
                "light",
                light(1.5, [0.0, 0.0]),
                [2.95, 7.18, 4.5],
                Some("rear wall"),
            ),
            ("foam", foam(-0.8), [2.87, 2.2, 6.0], Some("left wall")),
        ];
        for (seed, (kind, t, sensor, hidden)) in cases.into_iter().enumerate() {
            let cloud = segment(&t, scan(&t, &scan_spec(sensor, 30 + seed as u64)));
            let m = measure(corners_config(kind, sensor), cloud)
                .unwrap_or_else(|e| panic!("{kind} {sensor:?}: {e}"));
            let above_only = &m.quality["seen_from_above_only"];
            if let Some(wall) = hidden {
                assert!(
                    above_only.as_array().unwrap().iter().any(|w| w == wall),
                    "{kind} {sensor:?}: {above_only}"
                );
            }
            check(&m, &truth(&t), kind);
        }
    }

    #[test]
    fn omega_is_a_line_angle_from_plus_y() {
        let o = Vector3::zeros();
        assert!((omega_deg(&o, &Vector3::new(0.0, 1.0, 0.0))).abs() < 1e-12);
        // Same line either way round.
        assert!((omega_deg(&o, &Vector3::new(0.0, -1.0, 0.0))).abs() < 1e-12);
        // Counter-clockwise from +y is toward -x.
        assert!((omega_deg(&o, &Vector3::new(-1.0, 10.0, 0.0)) - 5.710593).abs() < 1e-5);
        assert!((omega_deg(&o, &Vector3::new(1.0, -10.0, 0.0)) - 5.710593).abs() < 1e-5);
        assert_eq!(omega_deg(&o, &Vector3::new(1.0, 0.0, 0.0)), 90.0);
    }

    #[test]
    fn missing_wall_wrong_truck_and_unlabelled_clouds_fail_clearly() {
        let t = light(2.0, [0.0, 0.0]);
        let sensor = [2.8, 5.3, 4.5];
        let cloud = segment(&t, scan(&t, &scan_spec(sensor, 21)));
        // Wrong truck type: a light bed through the heavy pipeline's ranges.
        let err = measure(corners_config("heavy", sensor), cloud.clone())
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("length") && err.contains("wrong truck type"),
            "{err}"
        );
        // A missing wall: drop the rear wall's labels.
        let l: Vec<u8> = cloud
            .label
            .as_ref()
            .unwrap()
            .iter()
            .map(|&l| {
                if l == labels::WALL_REAR {
                    labels::OTHER
                } else {
                    l
                }
            })
            .collect();
        let err = measure(corners_config("light", sensor), cloud.with_labels(l))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("rear wall") && err.contains("missing"),
            "{err}"
        );
        // No labels at all.
        let bare = PointCloud::from_xyz(
            bedscan_pipeline::Frame::World,
            vec![0.0; 3],
            vec![0.0; 3],
            vec![0.0; 3],
        );
        let err = measure(corners_config("light", sensor), bare)
            .unwrap_err()
            .to_string();
        assert!(err.contains("no labels"), "{err}");
        // No sensor position for the beam model.
        let mut c = corners_config("light", sensor);
        c.sensor_position = None;
        let err = measure(c, cloud).unwrap_err().to_string();
        assert!(err.contains("calibration"), "{err}");
    }

    /// `fit: tls` invents no sensor: with the sensor's position it measures the boards' top
    /// edges from the beams, as the beam model does (within the README's bound); without it
    /// from their top strips.
    #[test]
    fn total_least_squares_uses_the_sensor_only_when_it_is_known() {
        let t = light(2.0, [0.3, -0.2]);
        let sensor = [2.8, 5.3, 4.5];
        let cloud = segment(&t, scan(&t, &scan_spec(sensor, 23)));
        let mut c = corners_config("light", sensor);
        c.fit = PlaneFitMethod::Tls;
        let with = measure(c.clone(), cloud.clone()).unwrap();
        let truth = truth(&t);
        assert!(
            (with.figures.height_mm - truth.height_mm).abs() <= bound("height"),
            "{:?}",
            with.figures
        );
        // Without it the heights come from the top strips' planes: coarser (the strips are a
        // few beams wide; 4.3 mm low here), and not what an invented sensor would give.
        c.sensor_position = None;
        let without = measure(c, cloud).unwrap();
        let error = without.figures.height_mm - truth.height_mm;
        assert!(error.abs() <= 10.0, "{:?}", without.figures);
        assert_ne!(without.figures.height_mm, with.figures.height_mm);
    }

    #[test]
    fn a_wall_reduced_to_a_line_is_too_thin() {
        let t = light(0.0, [0.0, 0.0]);
        let sensor = [2.8, 5.3, 4.5];
        let cloud = segment(&t, scan(&t, &scan_spec(sensor, 22)));
        let lab = cloud.label.as_ref().unwrap();
        // Keep only the left wall's points within 1 cm of one height: a line, not a plane.
        let z_line = t.floor + 0.25;
        let keep: Vec<bool> = (0..cloud.len())
            .map(|i| lab[i] != labels::WALL_LEFT || (cloud.z[i] as f64 - z_line).abs() < 0.01)
            .collect();
        let err = measure(corners_config("light", sensor), cloud.filter(&keep))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("left wall") && (err.contains("too thin") || err.contains("points")),
            "{err}"
        );
    }

    #[test]
    fn the_calibrations_sigma_widens_the_corners_and_omega_only() {
        let mut cal = Calibration::from_world_from_rotation(nalgebra::Matrix4::identity());
        assert!(
            FrameSigma::of(&cal).is_none(),
            "no diagnostics, nothing to add"
        );
        cal.diagnostics = json!({"sigma": {"axes_deg": {"x": 0.02, "y": 0.02, "z": 0.0003},
                                           "origin_mm": [1.0, 2.0, 0.5]}});
        let frame = FrameSigma::of(&cal).expect("sigma read from the diagnostics");
        let one = |v: f64| BedFigures {
            a_mm: [v; 3],
            b_mm: [v; 3],
            c_mm: [v; 3],
            d_mm: [v; 3],
            length_mm: v,
            width_mm: v,
            height_mm: v,
            omega_deg: v * 1e-3,
        };
        let mut figures = one(0.0);
        figures.a_mm = [3000.0, 4000.0, 1000.0];
        let mut m = Measurement {
            figures,
            repark: false,
            sigma: one(0.1),
            source: "test".into(),
            quality: json!({}),
        };
        frame.add_to(&mut m);
        let yaw = 0.02f64.to_radians();
        // A yaw about W's origin moves A by yaw * (-4000, 3000) mm; the origin adds its own.
        let expect = [
            (0.01 + 1.0 + (4000.0 * yaw).powi(2)).sqrt(),
            (0.01 + 4.0 + (3000.0 * yaw).powi(2)).sqrt(),
            (0.01f64 + 0.25).sqrt(),
        ];
        for (got, want) in m.sigma.a_mm.iter().zip(expect) {
            assert!((got - want).abs() < 1e-9, "{:?}", m.sigma.a_mm);
        }
        assert!((m.sigma.omega_deg - (1e-8f64 + 4e-4).sqrt()).abs() < 1e-12);
        // The frame does not change sizes.
        assert_eq!(
            [m.sigma.length_mm, m.sigma.width_mm, m.sigma.height_mm],
            [0.1; 3]
        );
        assert!(m.quality["calibration_sigma_included"]["yaw_deg"].is_number());
    }
}
