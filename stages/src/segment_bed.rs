//! `segment_bed`: labels a truck sweep in W as ground, bed floor, the four inner walls, cab and
//! other (LAS codes of `bedscan_pipeline::labels`), for `bed_corners` to measure.
//!
//! Method (every bay/truck number is an option):
//! 1. Points inside the parking region (`region_min`..`region_max`) that are not noise.
//! 2. Ground: the densest 1 cm height layer within `ground_search_m` of z = 0, refined by a
//!    plane fit; heights are measured from that plane.
//! 3. Truck heading: the yaw (within `max_yaw_deg` of the cab axis) that makes the truck's
//!    points the sharpest in histograms along and across the truck (boards, cab faces and
//!    chassis are straight lines in plan view only when the axes are aligned).
//! 4. Bed floor: the densest height layer within `floor_height_m`; its largest connected
//!    patch gives the bed's approximate interior. When the range includes the ground
//!    (a bed standing on the floor), the interior comes from the largest connected patch of
//!    wall-height points instead.
//! 5. Each inner wall: beyond each edge of the interior, the first dense vertical layer at
//!    board height seen from inside (so the cab behind the front board, wheels and the
//!    boards' outer faces are never taken for it), refined by plane fits.
//! 6. Labels: wall bands, the floor inside the walls, the cab ahead of the front board,
//!    ground, other; points already labelled noise keep their label.
//! 7. Dust: a return that is not on the bed and lies `dust_jump_m` nearer than the
//!    neighbouring beams of its scan on both sides is labelled noise. A dust echo is a lone
//!    short range among beams that hit a surface; no surface, however steep or far, puts one
//!    beam in front of both of its neighbours. Only points labelled other or cab are
//!    relabelled, so the bed's labels (and the measurement) do not depend on it.

use bedscan_pipeline::geom::fit_plane;
use bedscan_pipeline::labels;
use bedscan_pipeline::{
    BuildContext, Input, Need, Output, PortType, Ports, RunContext, Stage, StageError,
};
use nalgebra::{Vector2, Vector3};
use rayon::prelude::*;
use schemars::JsonSchema;
use serde::Deserialize;
use serde_json::json;

/// Which way trucks face in W (toward the cab).
#[derive(Clone, Copy, Debug, Deserialize, JsonSchema, PartialEq, Eq, Default)]
pub enum CabToward {
    #[serde(rename = "-y")]
    MinusY,
    #[serde(rename = "+y")]
    PlusY,
    #[serde(rename = "-x")]
    MinusX,
    #[serde(rename = "+x")]
    PlusX,
    /// The truck's long axis from its plan-view spread; the cab is its taller end.
    #[default]
    #[serde(rename = "detect")]
    Detect,
}

#[derive(Clone, Debug, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SegmentBedConfig {
    /// Parking region of the bay in W, corner with the smallest x, y, z (metres). The truck
    /// must stand inside it; points outside are labelled ground or other.
    pub region_min: [f64; 3],
    /// Parking region of the bay in W, corner with the largest x, y, z (metres).
    pub region_max: [f64; 3],
    /// Which way trucks face in W: `-y`, `+y`, `-x`, `+x`, or `detect`.
    #[serde(default)]
    pub cab_toward: CabToward,
    /// Largest |yaw| of a parked truck about the cab axis that is searched (degrees).
    #[serde(default = "d_max_yaw")]
    pub max_yaw_deg: f64,
    /// Range [min, max] of the bed floor's height above the ground (metres). Include 0
    /// (e.g. [-0.05, 0.05]) for a bed standing on the ground.
    #[serde(default = "d_floor_height")]
    pub floor_height_m: [f64; 2],
    /// Highest board top above the bed floor (metres): the top of the wall search.
    #[serde(default = "d_board_max")]
    pub board_height_max_m: f64,
    /// The ground is searched within this distance of z = 0 (metres).
    #[serde(default = "d_ground_search")]
    pub ground_search_m: f64,
    /// Points this close to the ground plane are ground (metres).
    #[serde(default = "d_tol")]
    pub ground_tolerance_m: f64,
    /// Points this close to the floor plane are floor (metres).
    #[serde(default = "d_tol")]
    pub floor_tolerance_m: f64,
    /// Points this close to a wall plane are that wall (metres; about 4x the range noise).
    #[serde(default = "d_tol")]
    pub wall_tolerance_m: f64,
    /// How far beyond the floor patch's edge each wall is searched (metres): covers the part
    /// of the floor a near board shadows.
    #[serde(default = "d_wall_search")]
    pub wall_search_m: f64,
    /// A wall layer counts once it holds this share of the densest layer in its search window.
    #[serde(default = "d_peak_share")]
    pub wall_peak_share: f64,
    /// Fewest points in the densest layer of a wall's search window (three 1 cm layers
    /// together) for the wall to be found: below it the board is taken as missing or hidden
    /// and the stage fails naming it. Lower it for a sparse sweep (a fast platform, a far
    /// truck), raise it when dust on a missing board's place is taken for a wall.
    #[serde(default = "d_wall_min_points")]
    pub wall_min_points: f64,
    /// Bin width of the plan-view histograms along and across the truck whose sharpness
    /// picks its heading (metres). About the range noise: wider blurs the boards' lines
    /// together, narrower splits each board's points over several bins. The histograms span
    /// the parking region's plan-view diagonal either side of the truck's centre.
    #[serde(default = "d_heading_bin")]
    pub heading_bin_m: f64,
    /// Thickest front board (metres): points further ahead of its inner face are the cab.
    #[serde(default = "d_board_thickness")]
    pub board_thickness_max_m: f64,
    /// A return at least this much nearer (metres) than the neighbouring beams of its scan
    /// on both sides is dust, labelled noise (7) unless it is on the bed. Needs the
    /// `range_m`, `scan_index` and `beam_index` columns (the deskew output has them). 0: off.
    #[serde(default = "d_dust_jump")]
    pub dust_jump_m: f64,
}

fn d_max_yaw() -> f64 {
    8.0
}
fn d_floor_height() -> [f64; 2] {
    [0.3, 2.5]
}
fn d_board_max() -> f64 {
    1.5
}
fn d_ground_search() -> f64 {
    0.3
}
fn d_tol() -> f64 {
    0.05
}
fn d_wall_search() -> f64 {
    1.0
}
fn d_peak_share() -> f64 {
    0.3
}
fn d_wall_min_points() -> f64 {
    30.0
}
fn d_heading_bin() -> f64 {
    0.02
}
fn d_board_thickness() -> f64 {
    0.15
}
fn d_dust_jump() -> f64 {
    0.3
}

pub struct SegmentBed {
    config: SegmentBedConfig,
}

/// The bed found in one sweep, in the truck's plan-view frame.
#[derive(Clone, Debug)]
struct BedFrame {
    /// Plan-view origin (W x, y), forward unit vector (toward the cab), left = z x forward.
    origin: Vector2<f64>,
    forward: Vector2<f64>,
    left: Vector2<f64>,
}

impl BedFrame {
    fn uv(&self, x: f64, y: f64) -> (f64, f64) {
        let d = Vector2::new(x, y) - self.origin;
        (d.dot(&self.forward), d.dot(&self.left))
    }
}

/// One side of the bed: which coordinate (0 = u, 1 = v) and which way is outward.
#[derive(Clone, Copy)]
struct Side {
    label: u8,
    name: &'static str,
    axis: usize,
    outward: f64,
}

const SIDES: [Side; 4] = [
    Side {
        label: labels::WALL_FRONT,
        name: "front wall",
        axis: 0,
        outward: 1.0,
    },
    Side {
        label: labels::WALL_REAR,
        name: "rear wall",
        axis: 0,
        outward: -1.0,
    },
    Side {
        label: labels::WALL_LEFT,
        name: "left wall",
        axis: 1,
        outward: 1.0,
    },
    Side {
        label: labels::WALL_RIGHT,
        name: "right wall",
        axis: 1,
        outward: -1.0,
    },
];

impl Stage for SegmentBed {
    type Config = SegmentBedConfig;
    const TYPE: &'static str = "segment_bed";
    const SUMMARY: &'static str =
        "Label ground, bed floor, the four inner walls, cab and other in a truck sweep (frame W)";

    fn new(config: SegmentBedConfig, _ctx: &BuildContext) -> Result<Self, StageError> {
        for k in 0..3 {
            if config.region_min[k].partial_cmp(&config.region_max[k])
                != Some(std::cmp::Ordering::Less)
            {
                return Err(StageError::param(
                    "region_max",
                    format!(
                        "must exceed region_min on every axis (axis {k}: {} vs {})",
                        config.region_max[k], config.region_min[k]
                    ),
                ));
            }
        }
        if config.floor_height_m[0].partial_cmp(&config.floor_height_m[1])
            != Some(std::cmp::Ordering::Less)
        {
            return Err(StageError::param(
                "floor_height_m",
                "must be [min, max] with min < max",
            ));
        }
        let positive = [
            ("max_yaw_deg", config.max_yaw_deg),
            ("board_height_max_m", config.board_height_max_m),
            ("ground_search_m", config.ground_search_m),
            ("ground_tolerance_m", config.ground_tolerance_m),
            ("floor_tolerance_m", config.floor_tolerance_m),
            ("wall_tolerance_m", config.wall_tolerance_m),
            ("wall_search_m", config.wall_search_m),
            ("board_thickness_max_m", config.board_thickness_max_m),
            ("wall_min_points", config.wall_min_points),
            ("heading_bin_m", config.heading_bin_m),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(StageError::param(
                    name,
                    format!("must be a positive number, got {v}"),
                ));
            }
        }
        if !(config.dust_jump_m.is_finite() && config.dust_jump_m >= 0.0) {
            return Err(StageError::param(
                "dust_jump_m",
                format!(
                    "must be 0 (off) or a positive number of metres, got {}",
                    config.dust_jump_m
                ),
            ));
        }
        if config.max_yaw_deg >= 45.0 {
            return Err(StageError::param("max_yaw_deg", "must be under 45 degrees"));
        }
        if !(config.wall_peak_share.is_finite()
            && config.wall_peak_share > 0.0
            && config.wall_peak_share <= 1.0)
        {
            return Err(StageError::param("wall_peak_share", "must be in (0, 1]"));
        }
        Ok(SegmentBed { config })
    }

    fn ports(&self) -> Ports {
        Ports::new(
            &[
                (PortType::Cloud, Need::One),
                (PortType::Planes, Need::Optional),
            ],
            &[PortType::Cloud],
        )
    }

    fn run(&self, input: &Input, _ctx: &RunContext) -> Result<Output, StageError> {
        let cloud = input.cloud()?;
        let (labels, summary) = self.segment(cloud)?;
        Ok(Output::cloud(cloud.with_labels(labels)).with_summary(summary))
    }
}

/// Per point: a return at least `jump` nearer than both neighbouring beams of its scan (the
/// points before and after it in the cloud, when they are the same scan's adjacent beams).
/// Both are needed: beside one neighbour only (a scan's end, a beam without echo), a steep
/// grazing surface also steps by more than `jump`. `None` without the beam columns or with
/// `jump` 0.
fn lone_near_returns(cloud: &bedscan_pipeline::PointCloud, jump: f64) -> Option<Vec<bool>> {
    let (range, scan, beam) = (
        cloud.range_m.as_ref()?,
        cloud.scan_index.as_ref()?,
        cloud.beam_index.as_ref()?,
    );
    if jump == 0.0 {
        return None;
    }
    let n = cloud.len();
    let jump = jump as f32;
    let adjacent = |i: usize, j: usize| scan[i] == scan[j] && beam[i].abs_diff(beam[j]) == 1;
    Some(
        (0..n)
            .into_par_iter()
            .map(|i| {
                let farther = |j: Option<usize>| {
                    j.is_some_and(|j| adjacent(i, j) && range[j] - range[i] >= jump)
                };
                farther(i.checked_sub(1)) && farther((i + 1 < n).then_some(i + 1))
            })
            .collect(),
    )
}

/// Index of the largest value (first on ties).
fn argmax(v: &[f64]) -> usize {
    v.iter()
        .enumerate()
        .fold(0, |best, (i, &x)| if x > v[best] { i } else { best })
}

fn histogram(values: impl Iterator<Item = f64>, lo: f64, bin: f64, n: usize) -> Vec<f64> {
    let mut h = vec![0.0; n];
    for v in values {
        if let Some(b) = bin_of(v, lo, bin, n) {
            h[b] += 1.0;
        }
    }
    h
}

/// The bin of `v` among `n` bins of width `bin` from `lo`, if inside. `floor(t) >= 0` exactly
/// when `t >= 0`, and for those a cast truncates to the floor: the same bin as
/// `floor((v - lo) / bin)` without a libm call per value (the heading search bins millions).
#[inline]
fn bin_of(v: f64, lo: f64, bin: f64, n: usize) -> Option<usize> {
    let t = (v - lo) / bin;
    (t >= 0.0 && (t as usize) < n).then_some(t as usize)
}

fn smooth3(h: &[f64]) -> Vec<f64> {
    (0..h.len())
        .map(|i| {
            h[i] + if i > 0 { h[i - 1] } else { 0.0 } + if i + 1 < h.len() { h[i + 1] } else { 0.0 }
        })
        .collect()
}

fn percentile(values: &mut [f64], q: f64) -> f64 {
    let k = (((values.len() - 1) as f64) * q).round() as usize;
    *values.select_nth_unstable_by(k, f64::total_cmp).1
}

impl SegmentBed {
    fn segment(
        &self,
        cloud: &bedscan_pipeline::PointCloud,
    ) -> Result<(Vec<u8>, serde_json::Value), StageError> {
        let c = &self.config;
        let n = cloud.len();
        if n == 0 {
            return Err(StageError::input(
                "the cloud is empty (did the crop keep nothing?)",
            ));
        }
        let old = cloud.label.clone();
        let is_noise = |i: usize| old.as_ref().is_some_and(|l| l[i] == labels::NOISE);
        let inside = |i: usize| {
            let p = [cloud.x[i] as f64, cloud.y[i] as f64, cloud.z[i] as f64];
            (0..3).all(|k| p[k] >= c.region_min[k] && p[k] <= c.region_max[k])
        };
        let region: Vec<u32> = (0..n)
            .into_par_iter()
            .filter(|&i| !is_noise(i) && inside(i))
            .map(|i| i as u32)
            .collect();
        if region.len() < 100 {
            return Err(StageError::failed(format!(
                "segment_bed: only {} points inside the parking region {:?}..{:?} (options region_min/region_max): is the truck in the bay?",
                region.len(),
                c.region_min,
                c.region_max
            )));
        }

        // 2. Ground.
        let bin = 0.01;
        let nb = (2.0 * c.ground_search_m / bin).ceil() as usize;
        let hz = smooth3(&histogram(
            region.iter().map(|&i| cloud.z[i as usize] as f64),
            -c.ground_search_m,
            bin,
            nb,
        ));
        let z0 = -c.ground_search_m + (argmax(&hz) as f64 + 0.5) * bin;
        let ground_pts: Vec<Vector3<f64>> = region
            .iter()
            .map(|&i| cloud.point(i as usize))
            .filter(|p| (p.z - z0).abs() < c.ground_tolerance_m)
            .collect();
        let ground = fit_plane(ground_pts.iter().copied())
            .filter(|f| ground_pts.len() >= 100 && f.normal.z.abs() > 0.95)
            .ok_or_else(|| {
                StageError::failed(format!(
                    "segment_bed: no ground found within {} m of z = 0 in the parking region (option ground_search_m)",
                    c.ground_search_m
                ))
            })?;
        let g_n = ground.normal * ground.normal.z.signum();
        let g_c = ground.offset * ground.normal.z.signum();
        let height = |p: &Vector3<f64>| g_n.dot(p) - g_c;

        let floor_on_ground = c.floor_height_m[0] <= c.ground_tolerance_m;
        // Truck points: above the ground.
        let truck: Vec<(Vector3<f64>, f64)> = region
            .par_iter()
            .map(|&i| {
                let p = cloud.point(i as usize);
                (p, height(&p))
            })
            .filter(|(_, h)| *h > c.ground_tolerance_m)
            .collect();
        if truck.len() < 100 {
            return Err(StageError::failed(
                "segment_bed: nothing stands on the ground inside the parking region: no truck (options region_min/region_max)",
            ));
        }

        // 3. Heading.
        let frame = self.heading(&truck)?;

        // 4. Interior seed.
        let local: Vec<(f64, f64, f64)> = truck
            .par_iter()
            .map(|(p, h)| {
                let (u, v) = frame.uv(p.x, p.y);
                (u, v, *h)
            })
            .collect();
        let (floor_h, seed) = if floor_on_ground {
            let slab: Vec<(f64, f64)> = local
                .iter()
                .filter(|(_, _, h)| *h > c.floor_tolerance_m + 0.02 && *h < c.board_height_max_m)
                .map(|&(u, v, _)| (u, v))
                .collect();
            // The boards' ring is the largest connected patch at board height (dust and
            // anything else standing on the ground in the region are apart from it).
            (0.0, largest_patch_box(&slab, 0.1)?)
        } else {
            let lo = c.floor_height_m[0];
            let nb = ((c.floor_height_m[1] - lo) / bin).ceil() as usize;
            let hh = smooth3(&histogram(local.iter().map(|l| l.2), lo, bin, nb));
            if hh.iter().all(|&v| v == 0.0) {
                return Err(StageError::failed(format!(
                    "bed floor: no points between {} and {} m above the ground (option floor_height_m)",
                    c.floor_height_m[0], c.floor_height_m[1]
                )));
            }
            let fh = lo + (argmax(&hh) as f64 + 0.5) * bin;
            let patch: Vec<(f64, f64)> = local
                .iter()
                .filter(|l| (l.2 - fh).abs() < c.floor_tolerance_m)
                .map(|&(u, v, _)| (u, v))
                .collect();
            (fh, largest_patch_box(&patch, 0.1)?)
        };

        // 5. Walls.
        let mut walls: Vec<Option<(f64, usize)>> = vec![None; 4];
        for (k, side) in SIDES.iter().enumerate() {
            walls[k] = self.find_wall(&local, floor_h, &seed, side);
        }
        // Interior from the walls found (a missing wall keeps the seed edge there).
        let mut inner = seed;
        for (k, side) in SIDES.iter().enumerate() {
            if let Some((pos, _)) = walls[k] {
                let idx = side.axis * 2 + usize::from(side.outward > 0.0);
                inner[idx] = pos;
            }
        }

        // 6. Labels.
        let tol = c.wall_tolerance_m;
        let mut out: Vec<u8> = (0..n)
            .into_par_iter()
            .map(|i| {
                if is_noise(i) {
                    return labels::NOISE;
                }
                let p = cloud.point(i);
                let h = height(&p);
                if !inside(i) {
                    return if h.abs() < c.ground_tolerance_m {
                        labels::GROUND
                    } else {
                        labels::OTHER
                    };
                }
                let (u, v) = frame.uv(p.x, p.y);
                let uv = [u, v];
                let dh = h - floor_h;
                let in_slab = dh > -tol && dh < c.board_height_max_m;
                for (k, side) in SIDES.iter().enumerate() {
                    if let Some((pos, _)) = walls[k] {
                        let other = 1 - side.axis;
                        let along = uv[other];
                        let d = (uv[side.axis] - pos) * side.outward;
                        if in_slab
                            && d.abs() < tol
                            && along > inner[other * 2] - tol
                            && along < inner[other * 2 + 1] + tol
                        {
                            return side.label;
                        }
                    }
                }
                let within = u > inner[0] + tol
                    && u < inner[1] - tol
                    && v > inner[2] + tol
                    && v < inner[3] - tol;
                if within && dh.abs() < c.floor_tolerance_m {
                    return labels::BED_FLOOR;
                }
                if h.abs() < c.ground_tolerance_m {
                    return labels::GROUND;
                }
                let beyond_front = u - inner[1] > c.board_thickness_max_m;
                let lateral = v > inner[2] - 0.5 && v < inner[3] + 0.5;
                if beyond_front && lateral && h > c.ground_tolerance_m {
                    return labels::CAB;
                }
                labels::OTHER
            })
            .collect();

        let dust = lone_near_returns(cloud, c.dust_jump_m);
        if let Some(dust) = &dust {
            out.par_iter_mut().zip(dust).for_each(|(l, &d)| {
                if d && (*l == labels::OTHER || *l == labels::CAB) {
                    *l = labels::NOISE;
                }
            });
        }

        let mut counts = serde_json::Map::new();
        for (code, name) in labels::BED_LABELS {
            let k = out.par_iter().filter(|&&l| l == *code).count();
            if k > 0 {
                counts.insert(name.to_string(), json!(k));
            }
        }
        let heading_deg = frame.forward.y.atan2(frame.forward.x).to_degrees();
        let summary = json!({
            "points": n,
            "in_region": region.len(),
            "ground_z_m": g_c / g_n.z,
            "forward_heading_deg": heading_deg,
            "floor_height_m": floor_h,
            "floor_on_ground": floor_on_ground,
            "interior_uv_m": { "rear": inner[0], "front": inner[1], "right": inner[2], "left": inner[3] },
            "walls_found": SIDES.iter().zip(&walls).map(|(s, w)| (s.name.to_string(), json!(w.is_some()))).collect::<serde_json::Map<_, _>>(),
            "labels": counts,
            "dust_check": if c.dust_jump_m == 0.0 { "off" } else if dust.is_some() { "done" } else { "skipped: the cloud has no range_m/scan_index/beam_index columns" },
        });
        Ok((out, summary))
    }

    /// Yaw search: the heading that makes the truck sharpest in plan view.
    fn heading(&self, truck: &[(Vector3<f64>, f64)]) -> Result<BedFrame, StageError> {
        let c = &self.config;
        let stride = (truck.len() / 60_000).max(1);
        let pts: Vec<Vector2<f64>> = truck
            .iter()
            .step_by(stride)
            .map(|(p, _)| Vector2::new(p.x, p.y))
            .collect();
        let centre = pts.iter().sum::<Vector2<f64>>() / pts.len() as f64;
        let base = match c.cab_toward {
            CabToward::MinusY => Vector2::new(0.0, -1.0),
            CabToward::PlusY => Vector2::new(0.0, 1.0),
            CabToward::MinusX => Vector2::new(-1.0, 0.0),
            CabToward::PlusX => Vector2::new(1.0, 0.0),
            CabToward::Detect => {
                let (sxx, syy) = pts.iter().fold((0.0, 0.0), |(a, b), p| {
                    let d = p - centre;
                    (a + d.x * d.x, b + d.y * d.y)
                });
                if sxx > syy {
                    Vector2::new(1.0, 0.0)
                } else {
                    Vector2::new(0.0, 1.0)
                }
            }
        };
        // Every point is in the region, so within its plan-view diagonal of the centre; a
        // whole number of bins keeps the bins' edges on multiples of the bin.
        let bin = c.heading_bin_m;
        let diagonal = (c.region_max[0] - c.region_min[0]).hypot(c.region_max[1] - c.region_min[1]);
        let n_half = (diagonal / bin).ceil();
        let reach = n_half * bin;
        let n = 2 * n_half as usize;
        // Offsets from the centre, once (the same bits as at every yaw).
        let rel: Vec<Vector2<f64>> = pts.iter().map(|p| p - centre).collect();
        let sharpness = |rel: &[Vector2<f64>], yaw: f64| -> f64 {
            let (s, co) = yaw.sin_cos();
            let f = Vector2::new(co * base.x - s * base.y, s * base.x + co * base.y);
            let l = Vector2::new(-f.y, f.x);
            // Both histograms in one pass; whole counts, so u32 sums as the f64 ones did.
            let (mut hu, mut hv) = (vec![0u32; n], vec![0u32; n]);
            for d in rel {
                if let Some(b) = bin_of(d.dot(&f), -reach, bin, n) {
                    hu[b] += 1;
                }
                if let Some(b) = bin_of(d.dot(&l), -reach, bin, n) {
                    hv[b] += 1;
                }
            }
            hu.iter()
                .chain(&hv)
                .map(|&x| {
                    let x = f64::from(x);
                    x * x
                })
                .sum()
        };
        let best = |pts: &[Vector2<f64>], lo: f64, hi: f64, step: f64| -> f64 {
            let steps = ((hi - lo) / step).round() as usize;
            (0..=steps)
                .into_par_iter()
                .map(|i| lo + i as f64 * step)
                .map(|y| (sharpness(pts, y), y))
                .reduce(
                    || (f64::NEG_INFINITY, 0.0),
                    |a, b| if b.0 > a.0 { b } else { a },
                )
                .1
        };
        let max = c.max_yaw_deg.to_radians();
        // The coarse steps on a fifth of the points (the boards stand out in plan view
        // with far fewer), the fine ones on all.
        let sparse: Vec<Vector2<f64>> = rel.iter().step_by(5).copied().collect();
        let coarse = best(&sparse, -max, max, 0.25f64.to_radians());
        let yaw = best(
            &rel,
            coarse - 0.3f64.to_radians(),
            coarse + 0.3f64.to_radians(),
            0.02f64.to_radians(),
        );
        let (s, co) = yaw.sin_cos();
        let mut forward = Vector2::new(co * base.x - s * base.y, s * base.x + co * base.y);
        if c.cab_toward == CabToward::Detect {
            // The cab is the truck's taller end.
            let mut ends = [Vec::new(), Vec::new()];
            let us: Vec<f64> = truck
                .iter()
                .map(|(p, _)| (Vector2::new(p.x, p.y) - centre).dot(&forward))
                .collect();
            let (umin, umax) = us.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, &u| {
                (a.0.min(u), a.1.max(u))
            });
            let cut = 0.2 * (umax - umin);
            for ((_, h), u) in truck.iter().zip(&us) {
                if *u < umin + cut {
                    ends[0].push(*h);
                } else if *u > umax - cut {
                    ends[1].push(*h);
                }
            }
            if ends[0].is_empty() || ends[1].is_empty() {
                return Err(StageError::failed(
                    "segment_bed: cannot tell the cab's end (cab_toward: detect); set cab_toward",
                ));
            }
            let tall = |v: &mut Vec<f64>| percentile(v, 0.98);
            if tall(&mut ends[0]) > tall(&mut ends[1]) {
                forward = -forward;
            }
        }
        Ok(BedFrame {
            origin: centre,
            forward,
            left: Vector2::new(-forward.y, forward.x),
        })
    }

    /// The inner face of one wall: the first dense vertical layer outward from the seed edge.
    /// Returns its position on the side's axis and the number of points in the layer.
    fn find_wall(
        &self,
        local: &[(f64, f64, f64)],
        floor_h: f64,
        seed: &[f64; 4],
        side: &Side,
    ) -> Option<(f64, usize)> {
        let c = &self.config;
        let edge = seed[side.axis * 2 + usize::from(side.outward > 0.0)];
        let other = 1 - side.axis;
        let (o0, o1) = (seed[other * 2], seed[other * 2 + 1]);
        let margin = (0.15 * (o1 - o0)).max(0.05);
        let inward = 0.3;
        let slab =
            |h: f64| h - floor_h > c.floor_tolerance_m + 0.02 && h - floor_h < c.board_height_max_m;
        let coord = |l: &(f64, f64, f64)| {
            if side.axis == 0 {
                (l.0, l.1)
            } else {
                (l.1, l.0)
            }
        };
        let bin = 0.01;
        let nb = ((inward + c.wall_search_m) / bin).ceil() as usize;
        let d_of = |a: f64| (a - edge) * side.outward;
        let hist = smooth3(&histogram(
            local
                .iter()
                .filter(|l| slab(l.2))
                .map(coord)
                .filter(|(_, o)| *o > o0 + margin && *o < o1 - margin)
                .map(|(a, _)| d_of(a)),
            -inward,
            bin,
            nb,
        ));
        let peak = hist[argmax(&hist)];
        if peak < c.wall_min_points {
            return None;
        }
        let first = hist.iter().position(|&v| v >= c.wall_peak_share * peak)?;
        // Climb to the layer's own maximum.
        let mut k = first;
        while k + 1 < hist.len() && hist[k + 1] >= hist[k] {
            k += 1;
        }
        let mut pos = edge + side.outward * (-inward + (k as f64 + 0.5) * bin);
        // Refine: mean of the layer's points within shrinking bands (a vertical plane in
        // plan view is a position on the axis; the exact plane is bed_corners' job).
        let mut count = 0;
        for band in [0.04, 0.025] {
            let (sum, m) = local
                .iter()
                .filter(|l| slab(l.2))
                .map(coord)
                .filter(|(a, o)| (a - pos).abs() < band && *o > o0 - 0.2 && *o < o1 + 0.2)
                .fold((0.0, 0usize), |(s, m), (a, _)| (s + a, m + 1));
            if m == 0 {
                return None;
            }
            pos = sum / m as f64;
            count = m;
        }
        Some((pos, count))
    }
}

/// [u0, u1, v0, v1] of the 2..98 percentiles of a set of plan-view points.
fn bounds_box(pts: &[(f64, f64)], q: f64) -> Result<[f64; 4], StageError> {
    if pts.len() < 50 {
        return Err(StageError::failed(
            "bed floor: too few points at board height to locate the bed",
        ));
    }
    let mut us: Vec<f64> = pts.iter().map(|p| p.0).collect();
    let mut vs: Vec<f64> = pts.iter().map(|p| p.1).collect();
    Ok([
        percentile(&mut us, q),
        percentile(&mut us, 1.0 - q),
        percentile(&mut vs, q),
        percentile(&mut vs, 1.0 - q),
    ])
}

/// Box of the largest 4-connected patch of occupied grid cells (cell size `cell`).
fn largest_patch_box(pts: &[(f64, f64)], cell: f64) -> Result<[f64; 4], StageError> {
    use std::collections::HashMap;
    if pts.len() < 50 {
        return Err(StageError::failed(format!(
            "bed floor: only {} points at the floor's height",
            pts.len()
        )));
    }
    let key = |p: &(f64, f64)| ((p.0 / cell).floor() as i64, (p.1 / cell).floor() as i64);
    let mut cells: HashMap<(i64, i64), usize> = HashMap::new();
    for p in pts {
        *cells.entry(key(p)).or_default() += 1;
    }
    let mut component: HashMap<(i64, i64), usize> = HashMap::new();
    let mut sizes = vec![];
    for &start in cells.keys() {
        if component.contains_key(&start) || cells[&start] < 2 {
            continue;
        }
        let id = sizes.len();
        let mut stack = vec![start];
        component.insert(start, id);
        let mut size = 0;
        while let Some((a, b)) = stack.pop() {
            size += cells[&(a, b)];
            for nb in [(a + 1, b), (a - 1, b), (a, b + 1), (a, b - 1)] {
                if cells.get(&nb).is_some_and(|&k| k >= 2) && !component.contains_key(&nb) {
                    component.insert(nb, id);
                    stack.push(nb);
                }
            }
        }
        sizes.push(size);
    }
    let best = (0..sizes.len())
        .max_by_key(|&i| sizes[i])
        .ok_or_else(|| StageError::failed("bed floor: no patch found"))?;
    let members: Vec<(f64, f64)> = pts
        .iter()
        .filter(|p| component.get(&key(p)) == Some(&best))
        .copied()
        .collect();
    bounds_box(&members, 0.01)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bed_scene_test::{heavy, scan, scan_spec, ScanSpec, TruckSpec};
    use bedscan_pipeline::PointCloud;

    pub(crate) fn config_heavy() -> SegmentBedConfig {
        serde_json::from_value(json!({
            "region_min": [-1.0, -3.0, -0.5], "region_max": [7.5, 15.0, 5.0], "cab_toward": "-y",
        }))
        .unwrap()
    }

    fn run(config: SegmentBedConfig, cloud: PointCloud) -> Result<PointCloud, StageError> {
        let stage = SegmentBed::new(config, &BuildContext::default())?;
        let out = stage.run(&Input::single(Output::cloud(cloud)), &RunContext::default())?;
        Ok((*out.cloud.unwrap()).clone())
    }

    /// Share of the points labelled `label` that lie on the true surface.
    fn purity(
        cloud: &PointCloud,
        label: u8,
        on_surface: impl Fn(&Vector3<f64>) -> bool,
    ) -> (usize, f64) {
        let l = cloud.label.as_ref().unwrap();
        let idx: Vec<usize> = (0..cloud.len()).filter(|&i| l[i] == label).collect();
        let good = idx.iter().filter(|&&i| on_surface(&cloud.point(i))).count();
        (idx.len(), good as f64 / idx.len().max(1) as f64)
    }

    fn local(t: &TruckSpec, p: &Vector3<f64>) -> (f64, f64, f64) {
        // Inverse of the scene's local_to_world: u = -y rotated by yaw, v = +x rotated by yaw.
        let d = Vector2::new(p.x - t.centre[0], p.y - t.centre[1]);
        let (s, c) = t.yaw.sin_cos();
        let f = Vector2::new(s, -c);
        let l = Vector2::new(c, s);
        (d.dot(&f), d.dot(&l), p.z)
    }

    fn check_walls(t: &TruckSpec, cloud: &PointCloud) {
        let (hl, hw) = (t.length / 2.0, t.width / 2.0);
        let tol = 0.06;
        type OnSurface = Box<dyn Fn(f64, f64) -> bool>;
        let cases: [(u8, OnSurface); 5] = [
            (
                labels::WALL_FRONT,
                Box::new(move |u, _| (u - hl).abs() < tol),
            ),
            (
                labels::WALL_REAR,
                Box::new(move |u, _| (u + hl).abs() < tol),
            ),
            (
                labels::WALL_LEFT,
                Box::new(move |_, v| (v - hw).abs() < tol),
            ),
            (
                labels::WALL_RIGHT,
                Box::new(move |_, v| (v + hw).abs() < tol),
            ),
            (
                labels::BED_FLOOR,
                Box::new(move |u, v| u.abs() < hl && v.abs() < hw),
            ),
        ];
        for (label, on) in cases {
            let (count, share) = purity(cloud, label, |p| {
                let (u, v, _) = local(t, p);
                on(u, v)
            });
            assert!(
                count > 300,
                "{}: {count} points",
                labels::name(label).unwrap()
            );
            assert!(
                share > 0.97,
                "{}: only {:.3} on the true surface",
                labels::name(label).unwrap(),
                share
            );
        }
    }

    #[test]
    fn heavy_truck_yawed_and_offset_is_labelled() {
        let t = heavy(4.5, [0.8, -0.9]);
        let cloud = scan(&t, &scan_spec([3.6, 6.0, 5.5], 1));
        let labelled = run(config_heavy(), cloud).unwrap();
        check_walls(&t, &labelled);
        let (cab, share) = purity(&labelled, labels::CAB, |p| local(&t, p).0 > t.length / 2.0);
        assert!(cab > 100 && share > 0.99, "cab {cab} {share}");
    }

    #[test]
    fn detects_the_cab_end_and_survives_an_occluded_wall() {
        let t = heavy(-3.0, [0.0, 0.0]);
        let mut spec: ScanSpec = scan_spec([3.6, 6.0, 5.5], 2);
        // A box hiding the middle third of the left board.
        spec.occluder = Some(([-1.5, 0.4, 1.4], [1.5, 0.9, 3.0]));
        let cloud = scan(&t, &spec);
        let mut config = config_heavy();
        config.cab_toward = CabToward::Detect;
        check_walls(&t, &run(config, cloud).unwrap());
    }

    #[test]
    fn empty_region_is_a_clear_error() {
        let t = heavy(0.0, [0.0, 0.0]);
        let cloud = scan(&t, &scan_spec([3.6, 6.0, 5.5], 3));
        let mut config = config_heavy();
        config.region_min = [50.0, 50.0, -1.0];
        config.region_max = [60.0, 60.0, 5.0];
        let err = run(config, cloud).unwrap_err().to_string();
        assert!(err.contains("parking region"), "{err}");
        let err = run(
            config_heavy(),
            PointCloud::from_xyz(bedscan_pipeline::Frame::World, vec![], vec![], vec![]),
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("empty"), "{err}");
    }

    #[test]
    fn a_lone_near_return_among_its_beams_is_dust() {
        // Two scans of 6 beams on a surface whose range rises steeply (a grazing floor): a dust
        // echo at 1.2 m between two beams (dust), a near echo at a scan's end (one neighbour:
        // not judged), an edge (nearer than one neighbour only). Beam 3 of scan 1 has no echo.
        let ranges = [
            5.0, 5.4, 1.2, 6.2, 6.6, 7.0, // scan 0: beam 2 is dust
            1.0, 5.0, 5.1, 3.0, 3.1,
            3.2, // scan 1: beam 0 is dust (one neighbour); an edge at 3
        ];
        let beams: Vec<u16> = vec![0, 1, 2, 3, 4, 5, 0, 1, 2, 4, 5, 6];
        let scans: Vec<u32> = [0u32; 6].into_iter().chain([1u32; 6]).collect();
        let mut cloud = PointCloud::from_xyz(
            bedscan_pipeline::Frame::World,
            vec![0.0; 12],
            vec![0.0; 12],
            vec![0.0; 12],
        );
        cloud.range_m = Some(ranges.to_vec().into());
        cloud.beam_index = Some(beams.into());
        cloud.scan_index = Some(scans.into());
        let dust = lone_near_returns(&cloud, 0.3).unwrap();
        let found: Vec<usize> = (0..12).filter(|&i| dust[i]).collect();
        assert_eq!(found, vec![2]);
        assert!(lone_near_returns(&cloud, 0.0).is_none(), "0 turns it off");
        cloud.beam_index = None;
        assert!(
            lone_near_returns(&cloud, 0.3).is_none(),
            "needs the beam columns"
        );
    }

    #[test]
    fn bad_options_name_the_option() {
        let mut c = config_heavy();
        c.region_max[1] = -10.0;
        let err = SegmentBed::new(c, &BuildContext::default())
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("region_max"), "{err}");
        let mut c = config_heavy();
        c.wall_tolerance_m = 0.0;
        let err = SegmentBed::new(c, &BuildContext::default())
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("wall_tolerance_m"), "{err}");
        let bad: Result<SegmentBedConfig, _> = serde_json::from_value(
            json!({"region_min": [0,0,0], "region_max": [1,1,1], "cab": "-y"}),
        );
        assert!(bad.is_err());
    }
}
