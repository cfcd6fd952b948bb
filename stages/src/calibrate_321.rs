//! `calibrate_321`: the paper's three-plane "321" calibration (sections 3.2-3.3), done with
//! every point. From a calibration sweep in frame R whose points carry `plane_id` (from
//! `ransac_planes`) it identifies plane 1 (the ground), plane 2 (the board over W's x axis) and
//! plane 3 (the board over W's y axis), refits the three planes jointly with the scanner's
//! constant range offset b from all their points, builds W by the rules of frames.md and
//! writes the calibration file with its uncertainty.
//!
//! **Identification rules** (documented in the options). A real bay shows many large planes
//! (a gantry's underside, pillars, building walls, a parked truck, spare boards), so the
//! target is recognised by its geometry, and every plane not used is named with the reason
//! (report.json's summary `rejected_planes`, the file's `diagnostics.rejected_planes`, the log):
//! 1. Plane ids with fewer than `min_points` points are ignored.
//! 2. Plane 1, the ground, is the largest plane whose normal lies within `hint_tolerance_deg`
//!    of `ground_hint` on the ground's side of the scanner: `ground_hint` points from the
//!    scanner to the ground, away from its mount (default: R's +z, the direction a hanging
//!    scanner looks along). Horizontal planes on the mount's side (a gantry's underside, a
//!    ceiling) and smaller ones above the ground (a truck bed, a platform) are rejected; one
//!    beyond the ground with more than 1/`dominance` of its points is ambiguous (an error).
//! 3. Board candidates are the other planes within `board_tilt_max_deg` of vertical.
//! 4. Two candidates form the target when they are at right angles (within
//!    `board_angle_tolerance_deg`), each lies in front of the other's face (a corner seen from
//!    inside: a box, a pillar or a truck seen from outside shows a convex corner, each face
//!    behind the other), each comes within `max_corner_gap_m` of the line they share, and they
//!    meet the ground inside the sweep (no farther than the ground's farthest point, and the
//!    ground inside the corner, within 1 m of its foot, is seen: a truck bed's inner corner
//!    stands on the truck's floor, over hidden ground). With `board_x_hint`/`board_y_hint` only pairs matching the hints (within
//!    `hint_tolerance_deg`, in that order) are tried.
//! 5. Several such pairs: the boards of the target hang (frames.md), walls stand on the ground,
//!    so the pair hanging highest wins when its lower plane's lowest points are at least
//!    `board_clearance_m` above the ground and 1.5 times as high as any other pair's. Otherwise the boards are ambiguous: the error lists the pairs
//!    and what picks one (hints, a crop, `max_planes`).
//! 6. Without hints, which board is plane 2 follows from the right-hand rule: exactly one
//!    order makes y = z x x point to the sensor's side of plane 2.
//!
//! The sensor's side of a plane is taken at the origin of R (the beam origins lie on a circle
//! of radius r ~ 17 mm around it, far closer than any calibration plane).
//!
//! The range offset follows `bedscan_pipeline::calibration`: measured = true + b, so the
//! deskew stage subtracts b. With `estimate_range_slope` the error is b + s (theta - 90 deg)
//! per SICK beam angle theta, s estimated in the same fit (the ground spans the fan).
//!
//! Precision: W's x axis is the line ground-board 2, so its yaw is only as good as board 2's
//! normal, sigma_perp / (sqrt(N) w / sqrt(12)) for N beams on a board of width w. The reported
//! sigma is that bound (the fit is maximum likelihood for range noise); a target far from the
//! scanner gets few beams and a yaw sigma of a few 0.01 deg, which no estimator can beat. So
//! the stage checks its own sigma against `max_axis_sigma_deg` and `max_origin_sigma_mm` and
//! says which plane is to blame and what narrows it (a wider board, a nearer one, a slower
//! sweep), as a warning or, with `weak_target: fail`, an error.
//!
//! The calibration sweep itself must be deskewed WITHOUT a range offset correction, or b is
//! estimated on top of the old one.
//!
//! Alternatively the options give the plane equations or the point pairs directly, which
//! reproduces the paper's section 4.1 (`pipelines/paper-table2.yaml`).

mod frame;
mod identify;
mod joint;

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;

use bedscan_pipeline::calibration::{to_rows, Calibration};
use bedscan_pipeline::{
    BuildContext, Frame, Input, Need, Output, PointCloud, PortType, Ports, RunContext, Stage,
    StageError,
};
use nalgebra::{DMatrix, Matrix3, Matrix4, Vector3};
use rayon::prelude::*;
use schemars::JsonSchema;
use serde::Deserialize;
use serde_json::{json, Value};

use frame::{
    affine_from_pairs, nearest_rotation, paper_angles, plane_angle_deg, pose, Frame321, FrameError,
    Plane, ROLE_NAMES,
};
use identify::{Candidate, Rules};
use joint::{Beams, Estimate, Moments, PlaneAt, RangeBias};

/// Plane equations `a x + b y + c z + d = 0` in R (metres; the normal need not be unit).
#[derive(Clone, Debug, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct GivenPlanes {
    /// Plane 1, the ground: [a, b, c, d].
    pub ground: [f64; 4],
    /// Plane 2, the board over W's x axis: [a, b, c, d].
    pub board_x: [f64; 4],
    /// Plane 3, the board over W's y axis: [a, b, c, d].
    pub board_y: [f64; 4],
}

/// One point known in both frames (the paper's Table 2 rows).
#[derive(Clone, Debug, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PointPair {
    /// Optional name shown in the diagnostics (o2, E, F, G).
    #[serde(default)]
    pub name: String,
    /// The point in W, metres.
    pub world_m: [f64; 3],
    /// The same point in R, metres.
    pub rotation_m: [f64; 3],
}

#[derive(Clone, Debug, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Calibrate321Config {
    /// Where to write the calibration file (YAML, written atomically). Empty: not written; the
    /// calibration still goes out on the calibration port.
    #[serde(default)]
    pub output: String,
    /// Approximate direction in R from the scanner to the ground (plane 1), away from the
    /// scanner's mount: horizontal planes on the other side (a gantry's underside, a ceiling)
    /// are not the ground. Default: R's +z, the direction the scanner looks along, right for a
    /// scanner hanging under a gantry (the paper's setup); a scanner on a post looking up needs
    /// [0, 0, -1].
    #[serde(default = "default_ground_hint")]
    pub ground_hint: [f64; 3],
    /// Approximate normal in R of plane 2, the board over W's x axis (sign free). Give both board
    /// hints or neither; without them the right-hand rule orders the two boards.
    #[serde(default)]
    pub board_x_hint: Option<[f64; 3]>,
    /// Approximate normal in R of plane 3, the board over W's y axis (sign free).
    #[serde(default)]
    pub board_y_hint: Option<[f64; 3]>,
    /// How far (deg) a plane's normal may be from a hint and still match it.
    #[serde(default = "default_hint_tolerance")]
    pub hint_tolerance_deg: f64,
    /// A plane is a board candidate when it hangs within this many degrees of vertical to the
    /// ground.
    #[serde(default = "default_board_tilt")]
    pub board_tilt_max_deg: f64,
    /// The two boards stand at right angles to each other within this many degrees.
    #[serde(default = "default_board_angle_tolerance")]
    pub board_angle_tolerance_deg: f64,
    /// Each board's nearest points lie within this distance (metres) of the line the two
    /// boards' planes share: the boards form a corner. Planes that happen to be at right angles
    /// far apart (a wall and a distant pillar) do not.
    #[serde(default = "default_max_corner_gap")]
    pub max_corner_gap_m: f64,
    /// When several pairs of planes form a corner, the pair that hangs highest (its lower
    /// plane's lowest points, metres above the ground) is the target if it hangs at least this
    /// high and 1.5 times as high as any other pair (the boards hang; a building's walls stand
    /// on the ground).
    #[serde(default = "default_board_clearance")]
    pub board_clearance_m: f64,
    /// A plane that is not horizontal is its largest connected patch, in cells of this size
    /// (metres) in its plane: RANSAC's planes are infinite, so a board's group also holds
    /// whatever else lies in its plane (a pillar's face, a truck's side metres away), which
    /// would bend its fit. 0 keeps the whole group.
    #[serde(default = "default_board_patch_cell")]
    pub board_patch_cell_m: f64,
    /// Two calibration planes closer to parallel than this (deg) are refused: their
    /// intersection would be wild.
    #[serde(default = "default_min_angle")]
    pub min_plane_angle_deg: f64,
    /// Planes with fewer points are ignored when identifying, and a calibration plane left
    /// with fewer after trimming is an error.
    #[serde(default = "default_min_points")]
    pub min_points: usize,
    /// A horizontal plane beyond the ground (farther from the scanner) with more than
    /// 1/`dominance` of the ground's points makes the ground ambiguous (an error).
    #[serde(default = "default_dominance")]
    pub dominance: f64,
    /// Estimate the scanner's constant range offset jointly with the planes.
    #[serde(default = "default_true")]
    pub estimate_range_offset: bool,
    /// Also estimate a range error linear in the SICK beam angle theta, jointly:
    /// measured = true + offset + slope (theta - 90 deg) (units differ by a few mm across
    /// the fan). The ground, seen over the whole fan, determines it; it goes into the
    /// calibration file (`range_offset_slope_m_per_deg`) and the deskew stage subtracts it
    /// too. Needs `estimate_range_offset`.
    #[serde(default)]
    pub estimate_range_slope: bool,
    /// The range offset is searched in [-this, +this] metres.
    #[serde(default = "default_max_offset")]
    pub max_range_offset_m: f64,
    /// A point is trimmed when its residual exceeds this many robust sigmas (1.4826 MAD) of its
    /// plane, or it lies that close to another calibration plane (where the planes meet, a
    /// point's plane is ambiguous).
    #[serde(default = "default_trim")]
    pub trim_sigma: f64,
    /// Points whose beam meets their plane more obliquely than this (deg from the normal) are
    /// left out of the fit: their footprint is long and their range leverages the plane.
    #[serde(default = "default_max_incidence")]
    pub max_incidence_deg: f64,
    /// Points of a board within this distance (metres, in the board's plane) of its outline are
    /// left out of the fit. A board's edge faces (its thickness) stand square to its face, so
    /// the beams that hit them project onto the outline but lie up to the thickness behind the
    /// face and pull the plane back: with 20 mm boards, about 0.5 mm on the origin. The
    /// outline is each row's (bins of 5 x this up the board) outermost points along the board
    /// and each column's outermost points up it. The margin follows the noise measured on the
    /// board: it is at least 2.5 of its robust sigmas (30 mm at the LMS1xx's 12 mm, 62 mm at
    /// 25 mm), since noisier points scatter the outline. 0 keeps every point.
    #[serde(default = "default_edge_margin")]
    pub edge_margin_m: f64,
    /// Most refit-and-trim rounds (stops early when the trimmed sets no longer change).
    #[serde(default = "default_iterations")]
    pub max_iterations: usize,
    /// Distances (metres) of the special points E, F, G from o2 along W's x, y, z, reported in
    /// both frames like the paper's Table 2.
    #[serde(default = "default_special")]
    pub special_points_m: [f64; 3],
    /// Largest acceptable 1-sigma of any of W's axes (deg). 0.01 deg moves a point 10 m away
    /// by 1.7 mm, the scale of a bed corner. A target too small, too far or swept too fast
    /// exceeds it: see `weak_target`.
    #[serde(default = "default_max_axis_sigma")]
    pub max_axis_sigma_deg: f64,
    /// Largest acceptable 1-sigma of the origin o2 (mm, total over the three axes).
    #[serde(default = "default_max_origin_sigma")]
    pub max_origin_sigma_mm: f64,
    /// When the calibration's own sigma exceeds `max_axis_sigma_deg` or
    /// `max_origin_sigma_mm`: `warn` (write the file; the warning, which names the plane
    /// responsible, goes to the log and to the file's `diagnostics.warnings`) or `fail`.
    #[serde(default)]
    pub weak_target: WeakTarget,
    /// Plane equations given directly instead of an input cloud (no range offset, no sigma).
    #[serde(default)]
    pub planes: Option<GivenPlanes>,
    /// Point pairs given directly (at least 4, W points not coplanar): the paper's linear solve
    /// of its equation (3), then the nearest rotation.
    #[serde(default)]
    pub point_pairs: Option<Vec<PointPair>>,
}

/// What a calibration does when its own uncertainty is above the limits.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum WeakTarget {
    /// Write the calibration and warn.
    #[default]
    Warn,
    /// Fail the stage (nothing is written).
    Fail,
}

fn default_max_axis_sigma() -> f64 {
    0.01
}
fn default_max_origin_sigma() -> f64 {
    1.0
}
fn default_ground_hint() -> [f64; 3] {
    [0.0, 0.0, 1.0]
}
fn default_hint_tolerance() -> f64 {
    25.0
}
fn default_board_tilt() -> f64 {
    30.0
}
fn default_board_angle_tolerance() -> f64 {
    15.0
}
fn default_max_corner_gap() -> f64 {
    // The boards of a 321 target meet near their corner (the bundled bay's and the paper's
    // start 0.3-0.4 m from it); spare boards a few metres apart do not.
    1.0
}
fn default_board_clearance() -> f64 {
    0.15
}
fn default_board_patch_cell() -> f64 {
    // Beams 0.5 deg apart are 13 cm apart 15 m away: 25 cm cells stay connected on a board.
    0.25
}
fn default_min_angle() -> f64 {
    30.0
}
fn default_min_points() -> usize {
    200
}
fn default_dominance() -> f64 {
    2.0
}
fn default_true() -> bool {
    true
}
fn default_max_offset() -> f64 {
    0.1
}
fn default_trim() -> f64 {
    3.5
}
fn default_max_incidence() -> f64 {
    80.0
}
fn default_edge_margin() -> f64 {
    // 3 sigma of where a 12 mm range error moves a point in the plane at 60 deg incidence.
    0.03
}
fn default_iterations() -> usize {
    8
}
fn default_special() -> [f64; 3] {
    [1.0, 1.0, 1.0]
}

/// The edge margin is at least this many of a board's measured noise sigmas.
const EDGE_MARGIN_SIGMAS: f64 = 2.5;

/// Residual floor (metres) for trimming, so noiseless data is not trimmed to nothing.
const TRIM_FLOOR_M: f64 = 1e-4;

pub struct Calibrate321 {
    config: Calibrate321Config,
    ground_hint: Vector3<f64>,
    board_hints: Option<[Vector3<f64>; 2]>,
    givens: Option<Source>,
}

/// Where the calibration comes from when no cloud is used.
enum Source {
    Planes([Plane; 3]),
    Pairs(Vec<PointPair>),
}

fn unit_hint(name: &str, v: [f64; 3]) -> Result<Vector3<f64>, StageError> {
    let v = Vector3::from(v);
    let len = v.norm();
    if len.is_nan() || len <= 1e-9 || !len.is_finite() {
        return Err(StageError::param(
            name,
            "must be a non-zero direction [x, y, z]",
        ));
    }
    Ok(v / len)
}

impl Stage for Calibrate321 {
    type Config = Calibrate321Config;
    const TYPE: &'static str = "calibrate_321";
    const SUMMARY: &'static str =
        "Three-plane 321 calibration: ground + two boards (+ range offset) -> world_from_rotation";

    fn new(config: Self::Config, _ctx: &BuildContext) -> Result<Self, StageError> {
        let ground_hint = unit_hint("ground_hint", config.ground_hint)?;
        let board_hints = match (config.board_x_hint, config.board_y_hint) {
            (Some(x), Some(y)) => {
                Some([unit_hint("board_x_hint", x)?, unit_hint("board_y_hint", y)?])
            }
            (None, None) => None,
            (Some(_), None) => {
                return Err(StageError::param(
                    "board_y_hint",
                    "give both board hints or neither (board_x_hint is set)",
                ))
            }
            (None, Some(_)) => {
                return Err(StageError::param(
                    "board_x_hint",
                    "give both board hints or neither (board_y_hint is set)",
                ))
            }
        };
        let checks = [
            ("hint_tolerance_deg", config.hint_tolerance_deg, 0.0, 90.0),
            ("board_tilt_max_deg", config.board_tilt_max_deg, 0.0, 90.0),
            (
                "board_angle_tolerance_deg",
                config.board_angle_tolerance_deg,
                0.0,
                60.0,
            ),
            ("max_corner_gap_m", config.max_corner_gap_m, 0.0, 100.0),
            (
                "board_patch_cell_m",
                config.board_patch_cell_m,
                -1e-12,
                10.0,
            ),
            ("min_plane_angle_deg", config.min_plane_angle_deg, 0.0, 90.0),
            ("max_range_offset_m", config.max_range_offset_m, 0.0, 1.0),
            ("trim_sigma", config.trim_sigma, 1.0, 100.0),
            ("dominance", config.dominance, 1.0, 1e9),
            ("max_incidence_deg", config.max_incidence_deg, 0.0, 89.0),
            ("max_axis_sigma_deg", config.max_axis_sigma_deg, 0.0, 90.0),
            ("max_origin_sigma_mm", config.max_origin_sigma_mm, 0.0, 1e6),
        ];
        for (name, v, lo, hi) in checks {
            if !(v > lo && v <= hi) {
                return Err(StageError::param(
                    name,
                    format!("{v} is outside ({lo}, {hi}]"),
                ));
            }
        }
        if !(config.board_clearance_m.is_finite()
            && (0.0..=10.0).contains(&config.board_clearance_m))
        {
            return Err(StageError::param(
                "board_clearance_m",
                format!("{} is outside [0, 10] metres", config.board_clearance_m),
            ));
        }
        if config.min_points < 10 {
            return Err(StageError::param(
                "min_points",
                "at least 10 points are needed to fit and trim a plane",
            ));
        }
        if config.estimate_range_slope && !config.estimate_range_offset {
            return Err(StageError::param(
                "estimate_range_slope",
                "needs estimate_range_offset (the slope is estimated with the offset)",
            ));
        }
        if !(0.0..=1.0).contains(&config.edge_margin_m) {
            return Err(StageError::param(
                "edge_margin_m",
                format!("{} is outside [0, 1] metres", config.edge_margin_m),
            ));
        }
        if config.max_iterations == 0 {
            return Err(StageError::param("max_iterations", "must be at least 1"));
        }
        if config
            .special_points_m
            .iter()
            .any(|d| !(d.is_finite() && *d > 0.0))
        {
            return Err(StageError::param(
                "special_points_m",
                "distances must be positive",
            ));
        }
        let givens = match (&config.planes, &config.point_pairs) {
            (Some(_), Some(_)) => {
                return Err(StageError::param(
                    "point_pairs",
                    "give either `planes` or `point_pairs`, not both",
                ))
            }
            (Some(p), None) => {
                let mut planes = [Plane {
                    normal: Vector3::z(),
                    offset: 0.0,
                }; 3];
                for (k, (name, eq)) in [
                    ("planes.ground", p.ground),
                    ("planes.board_x", p.board_x),
                    ("planes.board_y", p.board_y),
                ]
                .into_iter()
                .enumerate()
                {
                    planes[k] = Plane::from_equation(eq).ok_or_else(|| {
                        StageError::param(
                            name,
                            "not a plane equation [a, b, c, d] with a non-zero normal",
                        )
                    })?;
                }
                Some(Source::Planes(planes))
            }
            (None, Some(pairs)) => {
                if pairs.len() < 4 {
                    return Err(StageError::param(
                        "point_pairs",
                        format!(
                            "{} pairs given; the solve needs at least 4 (o2, E, F, G)",
                            pairs.len()
                        ),
                    ));
                }
                if pairs
                    .iter()
                    .flat_map(|p| p.world_m.iter().chain(&p.rotation_m))
                    .any(|v| !v.is_finite())
                {
                    return Err(StageError::param(
                        "point_pairs",
                        "coordinates must be finite",
                    ));
                }
                Some(Source::Pairs(pairs.clone()))
            }
            (None, None) => None,
        };
        Ok(Calibrate321 {
            config,
            ground_hint,
            board_hints,
            givens,
        })
    }

    fn ports(&self) -> Ports {
        match self.givens {
            Some(_) => Ports::source(&[PortType::Calibration]),
            None => Ports::new(&[(PortType::Cloud, Need::One)], &[PortType::Calibration]),
        }
    }

    fn output_files(&self) -> Vec<(PathBuf, String)> {
        match self.config.output.as_str() {
            "" => vec![],
            path => vec![(PathBuf::from(path), "the calibration file".into())],
        }
    }

    fn run(&self, input: &Input, ctx: &RunContext) -> Result<Output, StageError> {
        let cal = match &self.givens {
            Some(Source::Planes(planes)) => self.calibrate_planes(planes)?,
            Some(Source::Pairs(pairs)) => self.calibrate_pairs(pairs)?,
            None => self.calibrate_cloud(input.cloud()?)?,
        };
        cal.check().map_err(|m| {
            StageError::failed(format!("the calibration is not a rigid motion: {m}"))
        })?;
        if !self.config.output.is_empty() {
            // Committed with the run's other outputs, or not at all.
            cal.stage(&PathBuf::from(&self.config.output), &ctx.outputs)?;
        }
        let summary = summary_of(&cal, &self.config.output);
        let warnings =
            serde_json::from_value(cal.diagnostics["warnings"].clone()).unwrap_or_default();
        Ok(Output {
            calibration: Some(Arc::new(cal)),
            summary,
            warnings,
            ..Default::default()
        })
    }
}

impl Calibrate321 {
    fn rules(&self) -> Rules {
        let c = &self.config;
        Rules {
            ground_hint: self.ground_hint,
            board_hints: self.board_hints,
            hint_tolerance_deg: c.hint_tolerance_deg,
            board_tilt_max_deg: c.board_tilt_max_deg,
            board_angle_tolerance_deg: c.board_angle_tolerance_deg,
            max_corner_gap_m: c.max_corner_gap_m,
            board_clearance_m: c.board_clearance_m,
            board_patch_cell_m: c.board_patch_cell_m,
            dominance: c.dominance,
            min_points: c.min_points,
        }
    }

    fn calibrate_cloud(&self, cloud: &PointCloud) -> Result<Calibration, StageError> {
        let cfg = &self.config;
        if !matches!(cloud.frame, Frame::Rotation | Frame::Unknown) {
            return Err(StageError::input(format!(
                "the cloud is in frame {}; calibrate_321 needs frame R (the deskew output)",
                cloud.frame.letter()
            )));
        }
        let plane_id = cloud.plane_id.as_ref().ok_or_else(|| {
            StageError::input(
                "the cloud has no plane_id column: run ransac_planes before calibrate_321",
            )
        })?;
        // The fit works in range units along each beam, so it needs every beam's direction.
        let directions = match (&cloud.alpha_deg, &cloud.beam_angle_deg) {
            (Some(a), Some(t)) => Some((a.as_ref(), t.as_ref())),
            _ => {
                return Err(StageError::input(
                    "the cloud has no alpha_deg/beam_angle_deg columns, which the beam-wise fit and the range offset need (feed the deskew output)",
                ))
            }
        };
        let beams = Beams {
            x: &cloud.x,
            y: &cloud.y,
            z: &cloud.z,
            directions,
        };

        let max_id = plane_id.iter().copied().max().unwrap_or(0) as usize;
        let mut groups: Vec<Vec<u32>> = vec![vec![]; max_id];
        for (i, &id) in plane_id.iter().enumerate() {
            if id > 0 {
                groups[id as usize - 1].push(i as u32);
            }
        }
        let rules = self.rules();
        let cands: Vec<Candidate> = groups
            .into_iter()
            .enumerate()
            .filter(|(_, g)| g.len() >= cfg.min_points)
            .filter_map(|(k, indices)| Candidate::new(cloud, k as u16 + 1, indices, &rules))
            .filter(|c| c.indices.len() >= cfg.min_points)
            .collect();
        let identified = identify::identify(cloud, &cands, &rules).map_err(StageError::failed)?;
        for r in &identified.rejected {
            tracing::info!(
                "calibrate_321: plane {} not used: {}",
                r.description,
                r.reason
            );
        }
        let rejected_json: Vec<Value> = identified
            .rejected
            .iter()
            .map(|r| json!({ "plane_id": r.plane_id, "plane": r.description, "reason": r.reason }))
            .collect();
        let (mut roles, order_free) = (identified.roles, identified.order_free);

        let sensor = Vector3::zeros();
        // Order the boards (and catch near-parallel ones) on the plain fits first.
        let rough = |roles: &[&Candidate; 3]| {
            roles.map(|c| Plane {
                normal: c.normal,
                offset: c.offset,
            })
        };
        match Frame321::build(&rough(&roles), &sensor, cfg.min_plane_angle_deg) {
            Err(FrameError::WrongWayRound) if order_free => roles.swap(1, 2),
            Err(e) => return Err(StageError::failed(e.to_string())),
            Ok(_) => {}
        }
        let fit = self.joint_fit(&beams, &roles)?;
        let frame = Frame321::build(&fit.planes(), &sensor, cfg.min_plane_angle_deg)
            .map_err(|e| StageError::failed(e.to_string()))?;

        let cov = fit.covariance.as_ref();
        let sigma = cov.and_then(|c| frame_sigma(&fit.fitted, c));
        let warnings = match &sigma {
            Some(s) => s.weak_target_warnings(cfg, &fit.stats),
            None => vec![],
        };
        if cfg.weak_target == WeakTarget::Fail && !warnings.is_empty() {
            return Err(StageError::failed(format!(
                "weak_target is `fail`: {}",
                warnings.join("; ")
            )));
        }
        // The covariance holds the 9 plane parameters, then the offset, then the slope.
        let global_sigma = |index: usize, estimated: bool| match cov {
            Some(c) if estimated => c[(index, index)].max(0.0).sqrt(),
            _ => 0.0,
        };
        let offset_sigma = global_sigma(9, cfg.estimate_range_offset);
        let slope_sigma = global_sigma(10, cfg.estimate_range_slope);

        let planes_json: Vec<Value> = (0..3)
            .map(|k| {
                let (pa, (count, rms_range, rms_normal)) = (&fit.fitted[k], fit.stats[k]);
                json!({
                    "role": ROLE_NAMES[k],
                    "plane_id": roles[k].plane_id,
                    "normal": round_vec(&pa.plane.normal, 9),
                    "offset_mm": round(pa.plane.offset * 1e3, 3),
                    "inliers": count,
                    "trimmed": roles[k].indices.len() - count,
                    "rms_mm": round(rms_normal * 1e3, 3),
                    "edge_margin_mm": round(fit.edge_margins_m[k] * 1e3, 1),
                    "range_rms_mm": round(rms_range * 1e3, 3),
                })
            })
            .collect();
        let mut diagnostics = self.frame_diagnostics(&frame, &fit.planes());
        diagnostics["method"] = json!(if cfg.estimate_range_offset {
            "joint least squares of the three planes and the range offset over every inlier, in range residuals along each beam"
        } else {
            "least squares planes over every inlier, in range residuals along each beam (range offset not estimated)"
        });
        diagnostics["planes"] = json!(planes_json);
        diagnostics["rejected_planes"] = json!(rejected_json);
        diagnostics["trim_rounds"] = json!(fit.iterations);
        diagnostics["gauss_newton_iterations"] = json!(fit.gauss_newton_iterations);
        diagnostics["board_order"] = json!(if order_free {
            "right-hand rule (no board hints)"
        } else {
            "board hints"
        });
        diagnostics["range_offset"] = json!({
            "estimated": cfg.estimate_range_offset,
            "offset_mm": round(fit.bias.offset_m * 1e3, 4),
            "sigma_mm": round(offset_sigma * 1e3, 4),
            "slope_estimated": cfg.estimate_range_slope,
            "slope_mm_per_deg": round(fit.bias.slope_m_per_deg * 1e3, 6),
            "slope_sigma_mm_per_deg": round(slope_sigma * 1e3, 6),
            "convention": "measured range = true range + offset + slope (beam angle - 90 deg); deskew subtracts it",
        });
        diagnostics["sigma"] = match sigma {
            Some(s) => s.to_json(),
            None => json!({ "method": "unavailable: singular normal matrix" }),
        };
        diagnostics["warnings"] = json!(warnings);
        let mut cal = Calibration::from_world_from_rotation(frame.world_from_rotation());
        cal.rotation_from_world = to_rows(&frame.rotation_from_world());
        cal.range_offset_m = fit.bias.offset_m;
        cal.range_offset_sigma_m = offset_sigma;
        cal.range_offset_slope_m_per_deg = fit.bias.slope_m_per_deg;
        cal.diagnostics = diagnostics;
        Ok(cal)
    }

    /// The joint fit (module `joint`): plain TLS planes of the groups and the profile offset
    /// start it, then rounds of the range-space Gauss-Newton fit and trimming.
    fn joint_fit(&self, beams: &Beams, roles: &[&Candidate; 3]) -> Result<JointFit, StageError> {
        let cfg = &self.config;
        let estimate = Estimate {
            offset: cfg.estimate_range_offset,
            slope: cfg.estimate_range_slope,
        };
        let min_cos = cfg.max_incidence_deg.to_radians().cos();
        let edge_margins: [f64; 3] = std::array::from_fn(|k| match (k, cfg.edge_margin_m) {
            (0, _) => 0.0,
            (_, m) if m <= 0.0 => 0.0,
            (_, m) => m.max(EDGE_MARGIN_SIGMAS * robust_sigma(beams, roles[k])),
        });
        // The groups the fit draws from: the ground whole, each board without its outline.
        let groups: Vec<Vec<u32>> = (0..3)
            .map(|k| match k {
                0 => roles[0].indices.clone(),
                _ => away_from_outline(beams, roles[k], &roles[0].normal, edge_margins[k]),
            })
            .collect();
        let moments: Vec<Moments> = groups.iter().map(|g| Moments::gather(beams, g)).collect();
        let mut bias = RangeBias {
            offset_m: if estimate.offset {
                joint::best_offset(&moments, cfg.max_range_offset_m)
            } else {
                0.0
            },
            slope_m_per_deg: 0.0,
        };
        let mut planes: Vec<Plane> = moments
            .iter()
            .map(|m| m.plane(bias.offset_m).plane)
            .collect();
        let mut kept = groups.clone();
        let mut rounds = 0;
        loop {
            rounds += 1;
            for (k, set) in kept.iter().enumerate() {
                if set.len() < cfg.min_points {
                    return Err(StageError::failed(format!(
                        "{} (plane_id {}) keeps only {} of {} points after trimming (min_points {}): the plane is too rough or mostly not a plane",
                        ROLE_NAMES[k],
                        roles[k].plane_id,
                        set.len(),
                        groups[k].len(),
                        cfg.min_points
                    )));
                }
            }
            let fit = joint::fit_in_range(beams, &kept, &planes, bias, estimate, min_cos);
            if fit.bias.offset_m.abs() > cfg.max_range_offset_m {
                return Err(StageError::failed(format!(
                    "the range offset came out as {:.1} mm, beyond max_range_offset_m ({:.1} mm): the planes do not fit a constant offset",
                    fit.bias.offset_m * 1e3,
                    cfg.max_range_offset_m * 1e3
                )));
            }
            planes = fit.planes.iter().map(|p| p.plane).collect();
            bias = fit.bias;
            let done = |fit: joint::RangeFit| JointFit {
                edge_margins_m: edge_margins,
                fitted: fit.planes,
                bias: fit.bias,
                covariance: fit.covariance,
                stats: fit.stats,
                iterations: rounds,
                gauss_newton_iterations: fit.iterations,
            };
            if rounds >= cfg.max_iterations {
                return Ok(done(fit));
            }
            // Robust sigma of each plane in range units, over its whole group.
            let thresholds: Vec<f64> = (0..3)
                .map(|k| {
                    let mut abs: Vec<f64> = groups[k]
                        .par_iter()
                        .filter_map(|&i| {
                            let i = i as usize;
                            joint::range_residual(
                                &planes[k],
                                &beams.point(i),
                                &beams.direction(i),
                                bias.at(beams, i),
                            )
                        })
                        .map(f64::abs)
                        .collect();
                    if abs.is_empty() {
                        return TRIM_FLOOR_M;
                    }
                    let mid = abs.len() / 2;
                    let (_, median, _) = abs.select_nth_unstable_by(mid, f64::total_cmp);
                    (cfg.trim_sigma * 1.4826 * *median).max(TRIM_FLOOR_M)
                })
                .collect();
            let next: Vec<Vec<u32>> = (0..3)
                .map(|k| {
                    groups[k]
                        .par_iter()
                        .copied()
                        .filter(|&i| {
                            let i = i as usize;
                            let (p, d, b) = (beams.point(i), beams.direction(i), bias.at(beams, i));
                            let own = joint::range_residual(&planes[k], &p, &d, b)
                                .is_some_and(|e| e.abs() <= thresholds[k]);
                            // Near another calibration plane (where two planes meet) a point's plane is ambiguous.
                            let q = p - d * b;
                            own && (0..3)
                                .all(|j| j == k || planes[j].distance(&q).abs() > thresholds[j])
                        })
                        .collect()
                })
                .collect();
            if next == kept {
                return Ok(done(fit));
            }
            kept = next;
        }
    }

    /// Diagnostics every source shares: angles, special points, paper angles, the sensor.
    fn frame_diagnostics(&self, frame: &Frame321, planes: &[Plane; 3]) -> Value {
        let [dx, dy, dz] = self.config.special_points_m;
        let special = [
            ("o2", Vector3::zeros()),
            ("E", Vector3::new(dx, 0.0, 0.0)),
            ("F", Vector3::new(0.0, dy, 0.0)),
            ("G", Vector3::new(0.0, 0.0, dz)),
        ];
        let t_rw = frame.rotation_from_world();
        let t_wr = frame.world_from_rotation();
        let mut diagnostics = json!({
            "angles_between_planes_deg": {
                "ground_board_x": round(plane_angle_deg(&planes[0].normal, &planes[1].normal), 4),
                "ground_board_y": round(plane_angle_deg(&planes[0].normal, &planes[2].normal), 4),
                "board_x_board_y": round(plane_angle_deg(&planes[1].normal, &planes[2].normal), 4),
            },
            "sensor_in_world_mm": round_vec(&(t_wr.fixed_view::<3, 1>(0, 3) * 1e3).into_owned(), 3),
        });
        diagnostics["special_points"] = special_points_json(&t_rw, &special);
        diagnostics["paper_angles"] = paper_angles_json(&t_wr);
        diagnostics
    }

    fn calibrate_planes(&self, planes: &[Plane; 3]) -> Result<Calibration, StageError> {
        let frame = Frame321::build(planes, &Vector3::zeros(), self.config.min_plane_angle_deg)
            .map_err(|e| StageError::failed(format!("option `planes`: {e}")))?;
        let mut diagnostics = self.frame_diagnostics(&frame, planes);
        diagnostics["method"] = json!("plane equations given in the options");
        diagnostics["planes"] = json!((0..3)
            .map(|k| json!({ "role": ROLE_NAMES[k], "normal": round_vec(&planes[k].normal, 9), "offset_mm": round(planes[k].offset * 1e3, 3) }))
            .collect::<Vec<_>>());
        diagnostics["sigma"] = json!({ "method": "unavailable: planes given directly" });
        let mut cal = Calibration::from_world_from_rotation(frame.world_from_rotation());
        cal.rotation_from_world = to_rows(&frame.rotation_from_world());
        cal.diagnostics = diagnostics;
        Ok(cal)
    }

    fn calibrate_pairs(&self, pairs: &[PointPair]) -> Result<Calibration, StageError> {
        let world: Vec<Vector3<f64>> = pairs.iter().map(|p| Vector3::from(p.world_m)).collect();
        let rotation: Vec<Vector3<f64>> =
            pairs.iter().map(|p| Vector3::from(p.rotation_m)).collect();
        let affine = affine_from_pairs(&world, &rotation)
            .ok_or_else(|| StageError::param("point_pairs", "the world points are coplanar (or repeated): they cannot determine a 3-D transform"))?;
        let linear = affine.fixed_view::<3, 3>(0, 0).into_owned();
        let orthonormality = (linear.transpose() * linear - Matrix3::identity())
            .abs()
            .max();
        // The paper's rounded numbers are ~0.002 off orthonormal; 0.05 means pairs that do not
        // describe a rigid motion at all.
        if orthonormality > 0.05 || linear.determinant() <= 0.0 {
            return Err(StageError::param(
                "point_pairs",
                format!("the pairs are not a rigid motion (max |A^T A - I| = {orthonormality:.4}, det = {:.4})", linear.determinant()),
            ));
        }
        let rotation_part = nearest_rotation(&linear)
            .ok_or_else(|| StageError::param("point_pairs", "no rotation fits the pairs"))?;
        let t_rw = pose(
            &rotation_part,
            &affine.fixed_view::<3, 1>(0, 3).into_owned(),
        );
        let t_wr = t_rw
            .try_inverse()
            .ok_or_else(|| StageError::failed("singular pose"))?;
        let residuals: Vec<Value> = pairs
            .iter()
            .zip(world.iter().zip(&rotation))
            .map(|(p, (w, r))| {
                let moved = t_rw.fixed_view::<3, 3>(0, 0) * w + t_rw.fixed_view::<3, 1>(0, 3);
                json!({ "name": p.name, "residual_mm": round((moved - r).norm() * 1e3, 3) })
            })
            .collect();
        let diagnostics = json!({
            "method": "point pairs given in the options: linear solve of the paper's equation (3), then the nearest rotation",
            "linear_rotation_from_world": to_rows(&affine),
            "linear_orthonormality_error": round(orthonormality, 6),
            "pair_residuals_after_orthonormalising": residuals,
            "paper_angles": paper_angles_json(&t_wr),
            "sigma": { "method": "unavailable: point pairs given directly" },
        });
        let mut cal = Calibration::from_world_from_rotation(t_wr);
        cal.rotation_from_world = to_rows(&t_rw);
        cal.diagnostics = diagnostics;
        Ok(cal)
    }
}

/// The result of the joint fit, in role order [ground, board_x, board_y].
struct JointFit {
    /// The edge margin each plane's outline was cut with (metres; 0 for the ground).
    edge_margins_m: [f64; 3],
    fitted: Vec<PlaneAt>,
    bias: RangeBias,
    covariance: Option<DMatrix<f64>>,
    /// Per plane: points used, RMS in range, RMS orthogonal (metres).
    stats: Vec<(usize, f64, f64)>,
    /// Refit-and-trim rounds, and Gauss-Newton steps in the last round.
    iterations: usize,
    gauss_newton_iterations: usize,
}

impl JointFit {
    fn planes(&self) -> [Plane; 3] {
        [
            self.fitted[0].plane,
            self.fitted[1].plane,
            self.fitted[2].plane,
        ]
    }
}

/// 1.4826 x the median distance of a candidate's points from its plain fit, metres.
fn robust_sigma(beams: &Beams, c: &Candidate) -> f64 {
    let mut abs: Vec<f64> = c
        .indices
        .par_iter()
        .map(|&i| (c.normal.dot(&beams.point(i as usize)) - c.offset).abs())
        .collect();
    if abs.is_empty() {
        return 0.0;
    }
    let mid = abs.len() / 2;
    let (_, median, _) = abs.select_nth_unstable_by(mid, f64::total_cmp);
    1.4826 * *median
}

/// The points of a board farther than `margin` from its outline (see `edge_margin_m`), in the
/// board's plane: u along the line it shares with the ground, v up the board. Each point is
/// taken where its beam meets the plane, not projected square onto it: a range error moves a
/// point along its beam, so a square projection would shift it across the outline by an
/// amount of the error's sign, and the cut would keep the errors of one sign at each edge.
fn away_from_outline(
    beams: &Beams,
    board: &Candidate,
    ground_normal: &Vector3<f64>,
    margin: f64,
) -> Vec<u32> {
    if margin <= 0.0 {
        return board.indices.clone();
    }
    let u_axis = ground_normal.cross(&board.normal).normalize();
    let v_axis = board.normal.cross(&u_axis);
    let uv: Vec<(f64, f64)> = board
        .indices
        .iter()
        .map(|&i| {
            let (p, d) = (beams.point(i as usize), beams.direction(i as usize));
            let along = board.normal.dot(&d);
            // Without beam directions (or at grazing incidence) fall back to square projection.
            let q = if along.abs() > 0.05 {
                p - d * ((board.normal.dot(&p) - board.offset) / along)
            } else {
                p
            };
            (q.dot(&u_axis), q.dot(&v_axis))
        })
        .collect();
    let bin = |t: f64| (t / (5.0 * margin)).floor() as i64;
    // Outermost extent of each row (along u) and each column (along v).
    let mut rows: HashMap<i64, (f64, f64)> = HashMap::new();
    let mut columns: HashMap<i64, (f64, f64)> = HashMap::new();
    let widen = |range: &mut (f64, f64), t: f64| *range = (range.0.min(t), range.1.max(t));
    for &(u, v) in &uv {
        widen(rows.entry(bin(v)).or_insert((u, u)), u);
        widen(columns.entry(bin(u)).or_insert((v, v)), v);
    }
    let inside = |t: f64, (lo, hi): (f64, f64)| t - lo > margin && hi - t > margin;
    board
        .indices
        .iter()
        .zip(&uv)
        .filter(|(_, &(u, v))| inside(u, rows[&bin(v)]) && inside(v, columns[&bin(u)]))
        .map(|(&i, _)| i)
        .collect()
}

/// The calibration's own uncertainty: linear propagation of the plane parameters'
/// covariance through the frame construction (central differences).
struct FrameSigma {
    /// Covariance of the origin along W's axes, m².
    origin_w: Matrix3<f64>,
    /// 1-sigma of the direction of W's x, y and z axes, deg.
    axes_deg: [f64; 3],
    /// Each plane's share of the variance of [x axis, y axis, z axis, origin], from its own
    /// block of the covariance (cross terms left out, so a column sums to about 1).
    share: [[f64; 4]; 3],
}

fn frame_sigma(fitted: &[PlaneAt], cov: &DMatrix<f64>) -> Option<FrameSigma> {
    let base = Frame321::build(
        &[fitted[0].plane, fitted[1].plane, fitted[2].plane],
        &Vector3::zeros(),
        0.0,
    )
    .ok()?;
    let outputs =
        |frame: &Frame321| -> [Vector3<f64>; 4] { [frame.origin, frame.x, frame.y, frame.z] };
    const STEP: f64 = 1e-7;
    let mut jac = DMatrix::<f64>::zeros(12, 9);
    for param in 0..9 {
        let evaluate = |sign: f64| -> Option<[Vector3<f64>; 4]> {
            let planes: [Plane; 3] = std::array::from_fn(|k| {
                let mut delta = [0.0; 3];
                if param / 3 == k {
                    delta[param % 3] = sign * STEP;
                }
                joint::perturbed(&fitted[k], delta)
            });
            Frame321::build(&planes, &Vector3::zeros(), 0.0)
                .ok()
                .map(|f| outputs(&f))
        };
        let (plus, minus) = (evaluate(1.0)?, evaluate(-1.0)?);
        for block in 0..4 {
            let d = (plus[block] - minus[block]) / (2.0 * STEP);
            for c in 0..3 {
                jac[(3 * block + c, param)] = d[c];
            }
        }
    }
    let plane_cov = cov.view((0, 0), (9, 9)).into_owned();
    // Covariance of output block b (origin, x, y, z) from the parameters `cols` alone.
    let covariance = |b: usize, cols: std::ops::Range<usize>| -> Matrix3<f64> {
        let j = jac.view((3 * b, cols.start), (3, cols.len()));
        let c = plane_cov.view((cols.start, cols.start), (cols.len(), cols.len()));
        let out = j * c * j.transpose();
        Matrix3::from_fn(|r, col| out[(r, col)])
    };
    let variance = |b: usize, cols| covariance(b, cols).trace().max(0.0);
    // Blocks in the order of `share`'s columns: x, y, z axis, origin.
    let blocks = [1, 2, 3, 0];
    let total = blocks.map(|b| variance(b, 0..9));
    let share = std::array::from_fn(|k| {
        std::array::from_fn(|column| match total[column] {
            t if t > 0.0 => variance(blocks[column], 3 * k..3 * k + 3) / t,
            _ => 0.0,
        })
    });
    let rot_wr = base.rotation().transpose();
    Some(FrameSigma {
        origin_w: rot_wr * covariance(0, 0..9) * rot_wr.transpose(),
        axes_deg: [total[0], total[1], total[2]].map(|v| v.sqrt().to_degrees()),
        share,
    })
}

impl FrameSigma {
    fn origin_total_mm(&self) -> f64 {
        self.origin_w.trace().max(0.0).sqrt() * 1e3
    }

    fn to_json(&self) -> Value {
        let axis = |i: usize| self.origin_w[(i, i)].max(0.0).sqrt() * 1e3;
        let [x, y, z] = self.axes_deg;
        json!({
            "method": "sandwich covariance of the joint fit (every point's residual), propagated linearly through the frame construction",
            "origin_mm": [round(axis(0), 4), round(axis(1), 4), round(axis(2), 4)],
            "origin_total_mm": round(self.origin_total_mm(), 4),
            "axes_deg": { "x": round(x, 5), "y": round(y, 5), "z": round(z, 5) },
        })
    }

    /// One message per limit exceeded, naming the plane that contributes most and what helps.
    fn weak_target_warnings(
        &self,
        cfg: &Calibrate321Config,
        stats: &[(usize, f64, f64)],
    ) -> Vec<String> {
        let culprit = |column: usize| {
            let k = (0..3)
                .max_by(|&a, &b| self.share[a][column].total_cmp(&self.share[b][column]))
                .expect("three planes");
            format!(
                "{:.0}% of it comes from {}, {} points: a wider plane, one nearer the scanner or a slower calibration sweep (more points on it) narrows it, as 1 / (width sqrt(points))",
                100.0 * self.share[k][column],
                ROLE_NAMES[k],
                stats[k].0
            )
        };
        let mut warnings = vec![];
        let (worst, deg) = (0..3)
            .map(|i| (i, self.axes_deg[i]))
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .expect("three axes");
        if deg > cfg.max_axis_sigma_deg {
            warnings.push(format!(
                "W's {} axis has a 1-sigma of {deg:.4} deg ({:.1} mm at 10 m), above max_axis_sigma_deg {}; {}",
                ["x", "y", "z"][worst],
                deg.to_radians() * 1e4,
                cfg.max_axis_sigma_deg,
                culprit(worst)
            ));
        }
        let origin = self.origin_total_mm();
        if origin > cfg.max_origin_sigma_mm {
            warnings.push(format!(
                "the origin o2 has a 1-sigma of {origin:.2} mm, above max_origin_sigma_mm {}; {}",
                cfg.max_origin_sigma_mm,
                culprit(3)
            ));
        }
        warnings
    }
}

fn special_points_json(t_rw: &Matrix4<f64>, points: &[(&str, Vector3<f64>)]) -> Value {
    let mut out = serde_json::Map::new();
    for (name, w) in points {
        let r = t_rw.fixed_view::<3, 3>(0, 0) * w + t_rw.fixed_view::<3, 1>(0, 3);
        out.insert((*name).into(), json!({ "world_mm": round_vec(&(w * 1e3), 3), "rotation_mm": round_vec(&(r * 1e3), 3) }));
    }
    Value::Object(out)
}

fn paper_angles_json(t_wr: &Matrix4<f64>) -> Value {
    let ([tx, tz, ty], delta) = paper_angles(t_wr);
    json!({
        "convention": "world_from_rotation = Rx(theta_x) Rz(theta_z) Ry(theta_y) Trans(delta) (paper section 3.1); a reference only",
        "theta_x_deg": round(tx, 5),
        "theta_z_deg": round(tz, 5),
        "theta_y_deg": round(ty, 5),
        "delta_mm": round_vec(&(delta * 1e3), 3),
    })
}

fn summary_of(cal: &Calibration, output: &str) -> Value {
    let d = &cal.diagnostics;
    json!({
        "output": output,
        "origin_in_rotation_mm": round_vec(&(cal.origin_in_rotation() * 1e3), 3),
        "range_offset_mm": round(cal.range_offset_m * 1e3, 4),
        "range_offset_sigma_mm": round(cal.range_offset_sigma_m * 1e3, 4),
        "angles_between_planes_deg": d.get("angles_between_planes_deg").cloned().unwrap_or(Value::Null),
        "sigma": d.get("sigma").cloned().unwrap_or(Value::Null),
        "rejected_planes": d.get("rejected_planes").cloned().unwrap_or(json!([])),
    })
}

fn round(v: f64, decimals: i32) -> f64 {
    let s = 10f64.powi(decimals);
    (v * s).round() / s
}

fn round_vec(v: &Vector3<f64>, decimals: i32) -> [f64; 3] {
    [
        round(v.x, decimals),
        round(v.y, decimals),
        round(v.z, decimals),
    ]
}

#[cfg(test)]
mod synth;

#[cfg(test)]
mod tests;
