//! `bands`: a bedscan segmenter plugin built on height histograms and wall bands in W, with the
//! truck's heading refined from the fitted side-board planes.
//!
//! 1. Ground: the densest 1 cm height layer within `ground_search_m` of z = 0, refined to the median
//!    height of its points.
//! 2. Bed floor: among the dense height layers within `floor_height_m` of the ground, the one
//!    covering the largest plan-view area (a cab roof can be denser, never larger). A floor
//!    layer at the ground's height means the bed stands on the ground.
//! 3. Heading: the principal axis of the floor points in plan view (of the board-height points
//!    for a bed on the ground), when it is clearly elongated and within `max_yaw_deg` of
//!    `cab_toward`; else `cab_toward` itself.
//! 4. Walls, three passes: in the truck's frame (u forward, v left), for each side a 1 cm
//!    histogram of the board-height points across that side; walking outward from inside the
//!    floor's edge (from the centre for a bed on the ground), the first layer reaching
//!    `wall_peak_share` of the side's densest layer is the board's inner face (outer faces,
//!    wheels and the cab lie further out). A plane is fitted to the band around it; the
//!    heading is then re-estimated from the four wall normals and the pass repeated.
//! 5. Labels from the fitted planes: wall = within `wall_tolerance_m` of an inner face, inside the
//!    bed and between the floor and `board_height_max_m`; floor = near the floor plane and
//!    inside the walls; cab = ahead of the front board above the floor; ground near the
//!    ground layer; points labelled noise upstream stay noise. The five planes are returned.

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
    /// thickness so the outer face stays out). Outside the face only half of it is used.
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

/// An inner wall: its label, its fitted plane with the normal pointing into the bed.
#[derive(Clone, Debug)]
struct Wall {
    label: u8,
    normal: Vector3<f64>,
    offset: f64,
    fit: PlaneFit,
}

impl Wall {
    /// Signed distance, positive inside the bed.
    fn inside(&self, p: &Vector3<f64>) -> f64 {
        self.normal.dot(p) - self.offset
    }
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
        let mean = shape.iter().map(|&i| xy(i)).sum::<Vector2<f64>>() / shape.len() as f64;
        let cov = shape
            .iter()
            .map(|&i| (xy(i) - mean) * (xy(i) - mean).transpose())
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
            let start = if on_ground {
                sign * centre[coord]
            } else {
                edge - c.wall_search_m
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
            let pts: Vec<Vector3<f64>> = pts.into_iter().filter(|p| p.z < top - 0.03).collect();
            let fit = fit_plane(pts.iter().copied()).filter(|f| f.count >= c.min_points).ok_or_else(|| {
                format!("{name}: only {} points in its band, too few to fit a plane (option `min_points`)", pts.len())
            })?;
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
            });
        }
        // Heading from the wall normals: the front wall's inward normal points backward, the
        // left one to the right, and so on.
        let mut dir = Vector2::zeros();
        for w in &found {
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

    let labels: Vec<u8> = (0..n)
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
                // Narrower outside the face: the board's top surface starts there and would
                // tilt a plane fitted to the labels.
                if *dk > -0.5 * c.wall_tolerance_m && *dk < c.wall_tolerance_m {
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
        .collect();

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
