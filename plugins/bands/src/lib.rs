//! `bands`: a bedscan segmenter plugin built on height histograms and wall bands in W, with the
//! truck's heading refined from the fitted side-board planes.
//!
//! 1. Ground: the densest 1 cm height layer within `ground_search_m` of z = 0, refined to the median
//!    height of its points.
//! 2. Bed floor: among the dense height layers within `floor_height_m` of the ground, the one
//!    covering the largest plan-view area (a cab roof can be denser, never larger). A floor
//!    layer at the ground's height means the bed stands on the ground.
//! 3. Heading: the principal axis of the floor's area in plan view (of the board-height points
//!    for a bed on the ground; occupied 5 cm cells, so the sampling density does not pull it), when it is clearly elongated and within `max_yaw_deg` of
//!    `cab_toward`; else `cab_toward` itself.
//! 4. Walls, three passes: in the truck's frame (u forward, v left), for each side a 1 cm
//!    histogram of the board-height points across that side; walking outward from inside the
//!    floor's edge (from the centre for a bed on the ground), the first layer reaching
//!    `wall_peak_share` of the side's densest layer is the board's inner face (outer faces,
//!    wheels and the cab lie further out). A plane is fitted to the band around it; the
//!    heading is then re-estimated from the four wall normals and the pass repeated.
//! 5. Labels from the fitted planes: wall = within `wall_tolerance_m` of an inner face, inside the
//!    bed and between the floor and `board_height_max_m` (for a wall whose inner face the
//!    sensor sees, with the sensor found from the points' ranges, the band is symmetric about
//!    the face and its top surface is left out: it would tilt the face); floor = near the
//!    floor plane and inside the walls; cab = ahead of the front board above the floor;
//!    ground near the ground layer; points labelled noise upstream stay noise. The five planes are returned.

#![deny(unsafe_code)]

use std::collections::HashSet;

use bedscan_pipeline::geom::{fit_plane, PlaneFit};
use bedscan_plugin::{label, CloudView, Error, Frame, Output, Plane, Segmenter};
use nalgebra::{Matrix2, SymmetricEigen, Vector2, Vector3};
use rayon::prelude::*;
use serde::Deserialize;

/// Which way trucks face in W (toward the cab).
#[derive(Clone, Copy, Debug, Deserialize, PartialEq, Eq)]
pub enum CabToward {
    #[serde(rename = "-y")]
    MinusY,
    #[serde(rename = "+y")]
    PlusY,
    #[serde(rename = "-x")]
    MinusX,
    #[serde(rename = "+x")]
    PlusX,
}

impl CabToward {
    fn vector(self) -> Vector2<f64> {
        match self {
            CabToward::MinusY => Vector2::new(0.0, -1.0),
            CabToward::PlusY => Vector2::new(0.0, 1.0),
            CabToward::MinusX => Vector2::new(-1.0, 0.0),
            CabToward::PlusX => Vector2::new(1.0, 0.0),
        }
    }
}

/// The plugin's options (the stage's options besides `type`, `path`/`name`, `inputs`).
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Parking region in W, smallest corner [x, y, z] (metres).
    pub region_min: [f64; 3],
    /// Parking region in W, largest corner [x, y, z] (metres).
    pub region_max: [f64; 3],
    /// Which way trucks face in W: "-y", "+y", "-x" or "+x".
    pub cab_toward: CabToward,
    /// Largest |yaw| of a parked truck from `cab_toward` (degrees).
    #[serde(default = "d_max_yaw")]
    pub max_yaw_deg: f64,
    /// The ground layer is searched within this distance of z = 0 in W (metres).
    #[serde(default = "d_ground_search")]
    pub ground_search_m: f64,
    /// The bed floor's height above the ground, [min, max] (metres); include 0 (e.g.
    /// [-0.05, 0.05]) for a bed standing on the ground.
    #[serde(default = "d_floor_height")]
    pub floor_height_m: [f64; 2],
    /// Highest board top above the floor (metres).
    #[serde(default = "d_board_max")]
    pub board_height_max_m: f64,
    /// Half thickness of the ground layer (metres; about 3x the range noise).
    #[serde(default = "d_layer")]
    pub ground_tolerance_m: f64,
    /// Half thickness of the floor layer (metres; about 3x the range noise).
    #[serde(default = "d_layer")]
    pub floor_tolerance_m: f64,
    /// Half thickness of a wall band around its inner face (metres; keep it below the board
    /// thickness so the outer face stays out). Outside the face only half of it is used,
    /// except for a face the sensor sees (then the outer face is turned away from it).
    #[serde(default = "d_wall_band")]
    pub wall_tolerance_m: f64,
    /// How far beyond the floor's edge a wall is searched (metres).
    #[serde(default = "d_wall_search")]
    pub wall_search_m: f64,
    /// A layer is the inner face once it holds this share of the side's densest layer.
    #[serde(default = "d_peak_share")]
    pub wall_peak_share: f64,
    /// Thickest front board (metres): points further ahead of its inner face are the cab.
    #[serde(default = "d_board_thickness")]
    pub board_thickness_max_m: f64,
    /// Height of a board's top zone below its top edge (metres). The top surface, as wide as
    /// the board is thick, is spread vertically by the range noise (about 4 sigma here); for a
    /// wall whose inner face the sensor sees (the sensor found from the points' ranges),
    /// points in this zone outside the face are the top surface and are not labelled wall.
    #[serde(default = "d_top_margin")]
    pub top_margin_m: f64,
    /// Fewest points a wall's label keeps when its top surface is dropped (see
    /// `top_margin_m`): the downstream `bed_corners`' `min_points`.
    #[serde(default = "d_wall_label_min")]
    pub wall_label_min: usize,
    /// Fewest points a surface (ground, floor, each wall) may have.
    #[serde(default = "d_min_points")]
    pub min_points: usize,
}

fn d_max_yaw() -> f64 {
    8.0
}
fn d_ground_search() -> f64 {
    0.3
}
fn d_board_thickness() -> f64 {
    0.15
}
fn d_floor_height() -> [f64; 2] {
    [0.3, 2.5]
}
fn d_board_max() -> f64 {
    1.5
}
fn d_layer() -> f64 {
    0.04
}
fn d_wall_band() -> f64 {
    0.03
}
fn d_wall_search() -> f64 {
    1.5
}
fn d_peak_share() -> f64 {
    0.1
}
fn d_top_margin() -> f64 {
    0.05
}
fn d_wall_label_min() -> usize {
    200
}
fn d_min_points() -> usize {
    30
}

pub struct Bands {
    config: Config,
}

impl Segmenter for Bands {
    type Config = Config;
    const RETURNS_PLANES: bool = true;

    fn new(config: Config) -> Result<Self, Error> {
        let c = &config;
        for k in 0..3 {
            // JSON has no NaN, so plain comparisons are complete here.
            if c.region_min[k] >= c.region_max[k] {
                return Err(format!(
                    "options `region_min`/`region_max`: axis {k} is empty or reversed"
                )
                .into());
            }
        }
        let positive = [
            ("ground_search_m", c.ground_search_m),
            ("ground_tolerance_m", c.ground_tolerance_m),
            ("floor_tolerance_m", c.floor_tolerance_m),
            ("wall_tolerance_m", c.wall_tolerance_m),
            ("board_thickness_max_m", c.board_thickness_max_m),
            ("wall_search_m", c.wall_search_m),
            ("board_height_max_m", c.board_height_max_m),
            ("top_margin_m", c.top_margin_m),
        ];
        for (name, v) in positive {
            if !(v > 0.0 && v.is_finite()) {
                return Err(format!(
                    "option `{name}`: must be a positive number of metres, got {v}"
                )
                .into());
            }
        }
        if !(c.max_yaw_deg >= 0.0 && c.max_yaw_deg < 45.0) {
            return Err("option `max_yaw_deg`: must be in [0, 45)".into());
        }
        if !(c.wall_peak_share > 0.0 && c.wall_peak_share <= 1.0) {
            return Err("option `wall_peak_share`: must be in (0, 1]".into());
        }
        if c.floor_height_m[0] > c.floor_height_m[1] {
            return Err("option `floor_height_m`: [min, max] with min <= max".into());
        }
        Ok(Bands { config })
    }

    fn segment(&mut self, cloud: &CloudView<'_>) -> Result<Output, Error> {
        if cloud.frame != Frame::World {
            return Err(format!(
                "bands segments clouds in frame W, this one is in {:?}",
                cloud.frame
            )
            .into());
        }
        Ok(segment(&self.config, cloud)?)
    }
}

bedscan_plugin::export_segmenter!(
    Bands,
    name = "bands",
    description = "height histograms and wall bands in W, heading from the fitted boards"
);

const BIN: f64 = 0.01;

/// Counts of `values` in bins of `BIN` from `lo` (values outside are dropped).
fn histogram(values: impl Iterator<Item = f64>, lo: f64, hi: f64) -> Vec<f64> {
    let n = (((hi - lo) / BIN).ceil() as usize).max(1);
    let mut h = vec![0.0; n];
    for v in values {
        let k = ((v - lo) / BIN).floor();
        if k >= 0.0 && (k as usize) < n {
            h[k as usize] += 1.0;
        }
    }
    // A 3-bin box filter: a layer's points straddle bin edges.
    (0..n)
        .map(|i| h[i.saturating_sub(1)..(i + 2).min(n)].iter().sum::<f64>())
        .collect()
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mid = v.len() / 2;
    v.select_nth_unstable_by(mid, f64::total_cmp);
    Some(v[mid])
}

fn percentile(v: &mut [f64], q: f64) -> f64 {
    let k = ((v.len() - 1) as f64 * q).round() as usize;
    v.select_nth_unstable_by(k, f64::total_cmp);
    v[k]
}

/// The sensor's position in W from the points and their ranges (trilateration): every point
/// p_i lies at range r_i from the sensor o, so `2 p_i . o - |o|^2 = |p_i|^2 - r_i^2` is linear
/// in (o, |o|^2). The optical centre circles the rotation axis at r ~ 17 mm, so this is the
/// rotation centre to about that, enough to tell which side of a wall the sensor is on.
/// `None` without ranges or when the points do not determine it.
fn sensor_position(cloud: &CloudView<'_>, indices: &[u32]) -> Option<Vector3<f64>> {
    let range = cloud.range_m?;
    // A few thousand points spread over the region determine four unknowns plenty.
    let step = (indices.len() / 4000).max(1);
    let mut ata = nalgebra::Matrix4::<f64>::zeros();
    let mut atb = nalgebra::Vector4::<f64>::zeros();
    // Centred on the first point: keeps the normal equations well conditioned far from W's
    // origin.
    let first = *indices.first()? as usize;
    let base = Vector3::new(
        cloud.x[first] as f64,
        cloud.y[first] as f64,
        cloud.z[first] as f64,
    );
    let mut count = 0;
    for &i in indices.iter().step_by(step) {
        let i = i as usize;
        let r = range[i] as f64;
        if r.is_nan() || r <= 0.0 {
            continue;
        }
        let p = Vector3::new(cloud.x[i] as f64, cloud.y[i] as f64, cloud.z[i] as f64) - base;
        let a = nalgebra::Vector4::new(2.0 * p.x, 2.0 * p.y, 2.0 * p.z, -1.0);
        ata += a * a.transpose();
        atb += a * (p.norm_squared() - r * r);
        count += 1;
    }
    if count < 10 {
        return None;
    }
    let x = ata.cholesky()?.solve(&atb);
    let o = Vector3::new(x[0], x[1], x[2]);
    // The fourth unknown must agree with |o|^2 (relative to `base`), else the ranges do not
    // belong to these points (e.g. a cloud whose ranges were not carried through).
    ((x[3] - o.norm_squared()).abs() < 0.05 * o.norm_squared().max(1.0)).then_some(o + base)
}

/// An inner wall: its label, its fitted plane with the normal pointing into the bed.
#[derive(Clone, Debug)]
struct Wall {
    label: u8,
    normal: Vector3<f64>,
    offset: f64,
    fit: PlaneFit,
    /// Robust top of the band's points (z, metres): the board's top edge.
    top_z: f64,
    /// Too few inner-face points for a fit: the plane follows the heading.
    from_heading: bool,
}

impl Wall {
    /// Signed distance, positive inside the bed.
    fn inside(&self, p: &Vector3<f64>) -> f64 {
        self.normal.dot(p) - self.offset
    }
}

/// What a wall's label holds of the board's top surface (the points within `top_margin_m` of
/// its top edge, outside the inner face).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Top {
    /// None (only a few mm beyond the face): the sensor sees the inner face, and the top
    /// beside it would tilt the face.
    Drop,
    /// Its part next to the face (half the wall tolerance): the sensor position is unknown.
    Edge,
    /// All of it (up to `board_thickness_max_m`): the sensor sees only the top, and the wall
    /// is measured at the top's inner edge.
    Whole,
}

/// The four sides in the truck frame: label, which coordinate (0 = u, 1 = v), outward sign.
const SIDES: [(u8, usize, f64); 4] = [
    (label::WALL_FRONT, 0, 1.0),
    (label::WALL_REAR, 0, -1.0),
    (label::WALL_LEFT, 1, 1.0),
    (label::WALL_RIGHT, 1, -1.0),
];

fn segment(c: &Config, cloud: &CloudView<'_>) -> Result<Output, String> {
    let n = cloud.len();
    let noise = |i: usize| cloud.label.is_some_and(|l| l[i] == label::NOISE);
    let in_region =
        |p: &Vector3<f64>| (0..3).all(|k| p[k] >= c.region_min[k] && p[k] <= c.region_max[k]);
    let point = |i: usize| Vector3::new(cloud.x[i] as f64, cloud.y[i] as f64, cloud.z[i] as f64);
    let region: Vec<u32> = (0..n)
        .into_par_iter()
        .filter(|&i| !noise(i) && in_region(&point(i)))
        .map(|i| i as u32)
        .collect();
    if region.len() < c.min_points {
        return Err(format!(
            "only {} points inside the parking region (options `region_min`, `region_max`)",
            region.len()
        ));
    }
    let z_of = |i: &u32| cloud.z[*i as usize] as f64;

    // 1. Ground.
    let (g_lo, g_hi) = (-c.ground_search_m, c.ground_search_m);
    let h = histogram(region.iter().map(z_of), g_lo, g_hi);
    let peak = h
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map(|(k, _)| k)
        .unwrap_or(0);
    let peak_z = g_lo + (peak as f64 + 0.5) * BIN;
    let ground_z = median(region.iter().map(z_of).filter(|z| (z - peak_z).abs() < c.ground_tolerance_m).collect())
        .filter(|_| h[peak] >= c.min_points as f64)
        .ok_or_else(|| {
            format!("no ground layer between z = {g_lo} and {g_hi} m in the parking region (option `ground_search_m`)")
        })?;

    // 2. Bed floor: the dense layer with the largest plan-view area.
    let (f_lo, f_hi) = (
        ground_z + c.floor_height_m[0] - c.floor_tolerance_m,
        ground_z + c.floor_height_m[1] + c.floor_tolerance_m,
    );
    let h = histogram(region.iter().map(z_of), f_lo, f_hi);
    let h_max = h.iter().cloned().fold(0.0, f64::max);
    let mut best: Option<(usize, f64)> = None;
    for k in 0..h.len() {
        let is_peak = h[k] >= 0.2 * h_max
            && h[k] >= c.min_points as f64
            && (k == 0 || h[k] >= h[k - 1])
            && (k + 1 == h.len() || h[k] > h[k + 1]);
        if !is_peak {
            continue;
        }
        let z = f_lo + (k as f64 + 0.5) * BIN;
        let cells: HashSet<(i64, i64)> = region
            .iter()
            .filter(|i| (z_of(i) - z).abs() < c.floor_tolerance_m)
            .map(|&i| {
                (
                    (cloud.x[i as usize] as f64 / 0.1).floor() as i64,
                    (cloud.y[i as usize] as f64 / 0.1).floor() as i64,
                )
            })
            .collect();
        if best.is_none_or(|(_, area)| cells.len() as f64 > area) {
            best = Some((k, cells.len() as f64));
        }
    }
    let floor_peak = f_lo + (best.ok_or_else(|| {
        format!(
            "bed floor: no dense layer between {} and {} m above the ground (option `floor_height_m`)",
            c.floor_height_m[0], c.floor_height_m[1]
        )
    })?
    .0 as f64
        + 0.5)
        * BIN;
    let floor_pts: Vec<u32> = region
        .iter()
        .copied()
        .filter(|i| (z_of(i) - floor_peak).abs() < c.floor_tolerance_m)
        .collect();
    let floor_z = median(floor_pts.iter().map(z_of).collect()).expect("a peak has points");
    let on_ground = (floor_z - ground_z).abs() < c.floor_tolerance_m;

    // Board-height points: where the walls are.
    let board: Vec<u32> = region
        .iter()
        .copied()
        .filter(|i| {
            let hgt = z_of(i) - floor_z;
            hgt > 2.0 * c.floor_tolerance_m && hgt < c.board_height_max_m
        })
        .collect();
    let xy = |i: u32| Vector2::new(cloud.x[i as usize] as f64, cloud.y[i as usize] as f64);

    // 3. Initial heading.
    let axis = c.cab_toward.vector();
    let mut forward = axis;
    let shape: &[u32] = if on_ground { &board } else { &floor_pts };
    if shape.len() >= c.min_points {
        // The shape's area, not its points: the sampling density varies a lot over a floor
        // (dense near the sensor, shadowed behind boards), which would pull the axis of the
        // points. Each occupied 5 cm cell counts once.
        const CELL: f64 = 0.05;
        let cells: HashSet<(i64, i64)> = shape
            .iter()
            .map(|&i| {
                let p = xy(i) / CELL;
                (p.x.floor() as i64, p.y.floor() as i64)
            })
            .collect();
        let centres: Vec<Vector2<f64>> = cells
            .iter()
            .map(|&(a, b)| Vector2::new(a as f64 + 0.5, b as f64 + 0.5) * CELL)
            .collect();
        let mean = centres.iter().sum::<Vector2<f64>>() / centres.len() as f64;
        let cov = centres
            .iter()
            .map(|q| (q - mean) * (q - mean).transpose())
            .sum::<Matrix2<f64>>();
        let eig = SymmetricEigen::new(cov);
        let (major, minor) = if eig.eigenvalues[0] > eig.eigenvalues[1] {
            (0, 1)
        } else {
            (1, 0)
        };
        let mut e: Vector2<f64> = eig.eigenvectors.column(major).into_owned();
        if e.dot(&axis) < 0.0 {
            e = -e;
        }
        let elongated = eig.eigenvalues[major] > 2.0 * eig.eigenvalues[minor].max(1e-12);
        if elongated && e.dot(&axis).clamp(-1.0, 1.0).acos().to_degrees() <= c.max_yaw_deg {
            forward = e;
        }
    }

    // 4. Walls, refined with the heading.
    let mut walls: Vec<Wall> = vec![];
    for _pass in 0..3 {
        let left = Vector2::new(-forward.y, forward.x);
        let uv = |i: u32| {
            let p = xy(i);
            [p.dot(&forward), p.dot(&left)]
        };
        // Interior extent along u and v from the floor (or the boards for a bed on the ground).
        let mut us: Vec<f64> = shape.iter().map(|&i| uv(i)[0]).collect();
        let mut vs: Vec<f64> = shape.iter().map(|&i| uv(i)[1]).collect();
        if us.len() < c.min_points {
            return Err("bed floor: too few points to find the bed's extent".into());
        }
        let ext = [
            [percentile(&mut us, 0.005), percentile(&mut us, 0.995)],
            [percentile(&mut vs, 0.005), percentile(&mut vs, 0.995)],
        ];
        let centre = [(ext[0][0] + ext[0][1]) / 2.0, (ext[1][0] + ext[1][1]) / 2.0];
        let mut found = vec![];
        for (wall_label, coord, sign) in SIDES {
            let other = 1 - coord;
            // Start well inside the floor's edge (at the centre for a bed on the ground), in
            // the side's outward coordinate s = sign * coordinate. An empty bed holds only
            // dust at board height, so that is safe, and needed: the far end of a long floor
            // is sparse and its percentile edge falls short of the wall.
            let edge = if sign > 0.0 {
                ext[coord][1]
            } else {
                -ext[coord][0]
            };
            // Never past the bed's centre, though: beyond it lies the opposite wall (a
            // `wall_search_m` longer than half the bed's width would find that one).
            let start = if on_ground {
                sign * centre[coord]
            } else {
                (edge - c.wall_search_m).max(sign * centre[coord])
            };
            let end = edge + c.wall_search_m;
            // Clear of the perpendicular boards, whose points would add a baseline.
            let span = [ext[other][0] + 0.25, ext[other][1] - 0.25];
            let s_of: Vec<f64> = board
                .iter()
                .filter_map(|&i| {
                    let q = uv(i);
                    (q[other] > span[0] && q[other] < span[1]).then_some(sign * q[coord])
                })
                .collect();
            let h = histogram(s_of.iter().copied(), start, end);
            let h_max = h.iter().cloned().fold(0.0, f64::max);
            let name = bedscan_pipeline::labels::name(wall_label).unwrap_or("wall");
            if h_max < c.min_points as f64 / 3.0 {
                return Err(format!(
                    "{name}: no board-height layer within {} m beyond the floor's edge (densest {h_max} points in {} candidates; options `wall_search_m`, `board_height_max_m`, `min_points`)",
                    c.wall_search_m, s_of.len()
                ));
            }
            // Inside an empty bed there is only dust at board height, so a low share finds
            // the board before a taller surface behind it (the cab) can win.
            let mut k = h
                .iter()
                .position(|&v| v >= c.wall_peak_share * h_max)
                .expect("h_max is in h");
            while k + 1 < h.len() && h[k + 1] >= h[k] {
                k += 1;
            }
            let s_face = start + (k as f64 + 0.5) * BIN;
            let band = (2.0 * c.wall_tolerance_m).max(0.05);
            let pts: Vec<Vector3<f64>> = board
                .iter()
                .filter(|&&i| {
                    let q = uv(i);
                    // Asymmetric: the outer face lies beyond the inner one.
                    let ds = sign * q[coord] - s_face;
                    q[other] > span[0]
                        && q[other] < span[1]
                        && ds > -band
                        && ds < c.wall_tolerance_m
                })
                .map(|&i| point(i as usize))
                .collect();
            // The board's top surface sticks out of the face by its thickness: leave the top
            // few centimetres out of the fit so they cannot tilt it.
            let top = percentile(&mut pts.iter().map(|p| p.z).collect::<Vec<_>>(), 0.98);
            let face: Vec<Vector3<f64>> =
                pts.iter().copied().filter(|p| p.z < top - 0.03).collect();
            // A board the sensor sees only from above (from outside the bed) has hardly any
            // inner-face points: its band is its top. Its plane is then the vertical one at
            // the face found in the histogram, across the heading (boards stand
            // perpendicular to the floor), and it does not vote on the heading.
            let (fit, from_heading) = match fit_plane(face.iter().copied())
                .filter(|f| f.count >= c.min_points)
            {
                Some(fit) => (fit, false),
                None if pts.len() >= c.min_points => {
                    let outward = match coord {
                        0 => forward * sign,
                        _ => left * sign,
                    };
                    let normal = Vector3::new(outward.x, outward.y, 0.0);
                    let centroid = pts.iter().sum::<Vector3<f64>>() / pts.len() as f64;
                    let along = Vector3::z().cross(&normal);
                    let fit = PlaneFit {
                        normal,
                        offset: s_face,
                        centroid,
                        eigenvalues: [0.0; 3],
                        eigenvectors: [normal, along, Vector3::z()],
                        count: pts.len(),
                    };
                    (fit, true)
                }
                None => {
                    return Err(format!(
                        "{name}: only {} points in its band, too few to fit a plane (option `min_points`)",
                        pts.len()
                    ))
                }
            };
            // Inward normal: toward the bed's centre.
            let centre_w = forward * centre[0] + left * centre[1];
            let centre3 = Vector3::new(centre_w.x, centre_w.y, floor_z);
            let flip = if fit.normal.dot(&centre3) - fit.offset < 0.0 {
                -1.0
            } else {
                1.0
            };
            found.push(Wall {
                label: wall_label,
                normal: fit.normal * flip,
                offset: fit.offset * flip,
                fit,
                top_z: top,
                from_heading,
            });
        }
        // Heading from the wall normals: the front wall's inward normal points backward, the
        // left one to the right, and so on.
        let mut dir = Vector2::zeros();
        for w in found.iter().filter(|w| !w.from_heading) {
            let nh = Vector2::new(w.normal.x, w.normal.y);
            let f = match w.label {
                label::WALL_FRONT => -nh,
                label::WALL_REAR => nh,
                label::WALL_LEFT => Vector2::new(-nh.y, nh.x),
                _ => Vector2::new(nh.y, -nh.x),
            };
            dir += f * w.fit.count as f64;
        }
        walls = found;
        if dir.norm() > 0.0 {
            forward = dir.normalize();
        }
    }

    // 5. Floor plane from the floor layer inside the walls.
    let inside = |p: &Vector3<f64>, margin: f64| walls.iter().all(|w| w.inside(p) > margin);
    let floor_in: Vec<Vector3<f64>> = floor_pts
        .iter()
        .map(|&i| point(i as usize))
        .filter(|p| inside(p, c.wall_tolerance_m))
        .collect();
    let floor = fit_plane(floor_in.iter().copied())
        .filter(|f| f.count >= c.min_points)
        .ok_or("bed floor: too few points inside the walls to fit a plane")?;
    let (floor_n, floor_o) = if floor.normal.z < 0.0 {
        (-floor.normal, -floor.offset)
    } else {
        (floor.normal, floor.offset)
    };
    let front = walls
        .iter()
        .find(|w| w.label == label::WALL_FRONT)
        .expect("four walls")
        .clone();

    // `tops[k]`: what of wall k's top surface its label holds (see below).
    let label_all = |tops: &[Top]| -> Vec<u8> {
        (0..n)
            .into_par_iter()
            .map(|i| {
                if noise(i) {
                    return label::NOISE;
                }
                let p = point(i);
                let height = floor_n.dot(&p) - floor_o;
                let near_ground = (p.z - ground_z).abs() < c.ground_tolerance_m;
                if !in_region(&p) {
                    return if near_ground {
                        label::GROUND
                    } else {
                        label::OTHER
                    };
                }
                let d: Vec<f64> = walls.iter().map(|w| w.inside(&p)).collect();
                let in_bed = d.iter().all(|&v| v > -c.wall_tolerance_m);
                if in_bed && height > c.floor_tolerance_m && height < c.board_height_max_m {
                    let (k, dk) = d
                        .iter()
                        .enumerate()
                        .min_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
                        .expect("four walls");
                    // Outside the face, the outer face lies beyond it, but only a sensor outside
                    // the wall sees that one: for a face the sensor sees, the band is symmetric,
                    // since cutting the face's own range scatter on one side pulls a face fitted
                    // to the labels inward (by mm on a far board, whose beams run nearly along
                    // its normal). Elsewhere it is narrower outside. The board's top surface also
                    // starts beyond the face; where it is dropped, near the top edge only the
                    // inner side of the face counts.
                    let top_zone = p.z > walls[k].top_z - c.top_margin_m;
                    let outward = match tops[k] {
                        // The face's own scatter about its fitted plane, not the top beyond.
                        Top::Drop if top_zone => c.wall_tolerance_m / 6.0,
                        Top::Drop => c.wall_tolerance_m,
                        Top::Whole if top_zone => c.board_thickness_max_m,
                        _ => 0.5 * c.wall_tolerance_m,
                    };
                    if *dk > -outward && *dk < c.wall_tolerance_m {
                        return walls[k].label;
                    }
                }
                if in_bed
                    && d.iter().all(|&v| v > c.wall_tolerance_m)
                    && height.abs() < c.floor_tolerance_m
                {
                    return label::BED_FLOOR;
                }
                if near_ground && !(on_ground && in_bed) {
                    return label::GROUND;
                }
                // Ahead of the front board, between the side boards, above the floor: the cab.
                let sides_ok = walls
                    .iter()
                    .filter(|w| w.label == label::WALL_LEFT || w.label == label::WALL_RIGHT)
                    .all(|w| w.inside(&p) > -0.3);
                if front.inside(&p) < -c.board_thickness_max_m
                    && sides_ok
                    && height > c.floor_tolerance_m
                {
                    return label::CAB;
                }
                label::OTHER
            })
            .collect()
    };
    // A wall whose inner face the sensor sees (the sensor is on the bed's side of it): its top
    // surface beside the face would tilt a face fitted to the labels, so it is dropped, as
    // long as the wall keeps `wall_label_min` points (a face seen at grazing incidence can be
    // mostly top). A wall seen only from above is measured at its top and keeps it. Without
    // ranges the sensor is unknown and every top is kept.
    let sensor = sensor_position(cloud, &region);
    let mut tops: Vec<Top> = walls
        .iter()
        .map(|w| match sensor.map(|o| w.inside(&o)) {
            Some(d) if d > c.wall_tolerance_m => Top::Drop,
            Some(d) if d < -c.wall_tolerance_m => Top::Whole,
            _ => Top::Edge,
        })
        .collect();
    let mut labels = label_all(&tops);
    let mut short = false;
    for (k, w) in walls.iter().enumerate() {
        if tops[k] == Top::Drop
            && labels.iter().filter(|&&l| l == w.label).count() < c.wall_label_min
        {
            tops[k] = Top::Edge;
            short = true;
        }
    }
    if short {
        labels = label_all(&tops);
    }

    let plane = |fit: &PlaneFit, normal: Vector3<f64>, offset: f64, l: u8| {
        Plane::new(
            normal.into(),
            offset,
            fit.centroid.into(),
            fit.rms(),
            fit.count as u64,
            l,
        )
    };
    let mut planes = vec![plane(&floor, floor_n, floor_o, label::BED_FLOOR)];
    planes.extend(
        walls
            .iter()
            .map(|w| plane(&w.fit, w.normal, w.offset, w.label)),
    );
    Ok(Output { labels, planes })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points on a few planes around a known sensor, with noisy ranges.
    #[test]
    fn the_sensor_is_found_from_the_ranges() {
        use rand::{RngExt, SeedableRng};
        let sensor = Vector3::new(3.2, 6.5, 6.0);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let (mut x, mut y, mut z, mut r) = (vec![], vec![], vec![], vec![]);
        for _ in 0..20000 {
            // The ground and a wall, seen from the sensor.
            let p = if rng.random_bool(0.8) {
                Vector3::new(
                    rng.random_range(-2.0..8.0),
                    rng.random_range(0.0..14.0),
                    0.0,
                )
            } else {
                Vector3::new(1.0, rng.random_range(2.0..8.0), rng.random_range(0.5..1.5))
            };
            let noise: f64 = rng.random_range(-0.02..0.02);
            x.push(p.x as f32);
            y.push(p.y as f32);
            z.push(p.z as f32);
            r.push(((p - sensor).norm() + noise) as f32);
        }
        let indices: Vec<u32> = (0..x.len() as u32).collect();
        let mut cloud = CloudView::from_xyz(Frame::World, &x, &y, &z);
        assert!(sensor_position(&cloud, &indices).is_none(), "no ranges");
        cloud.range_m = Some(&r);
        let found = sensor_position(&cloud, &indices).unwrap();
        assert!((found - sensor).norm() < 0.01, "{found:?}");
        // Ranges that do not belong to the points are refused, not trusted.
        let wrong: Vec<f32> = r.iter().map(|v| v * 0.5).collect();
        cloud.range_m = Some(&wrong);
        assert!(sensor_position(&cloud, &indices).is_none());
    }
}
