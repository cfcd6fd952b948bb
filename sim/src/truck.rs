//! Trucks: an open bed (floor and four boards of real thickness), cab, chassis and wheels,
//! placed by position and heading. A truck type is a preset of [`TruckDims`]; a scene may
//! override any dimension (so evaluation can randomise them).
//!
//! Truck frame: x = forward (toward the cab), y = left, z = up; origin on the ground under
//! the centre of the bed's inner floor. The inner floor spans x in ±length/2, y in ±width/2
//! at z = floor_height; the inner corners are A = (+L/2, +W/2), B = (-L/2, +W/2),
//! C = (-L/2, -W/2), D = (+L/2, -W/2) (frames.md: A front-left ... D front-right).

use bedscan_pipeline::labels;
use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::SimError;
use crate::scene::finite_in;
use crate::shape::{rot_x, rot_z, Shape};
use crate::world::Primitive;

/// Truck presets.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TruckKind {
    /// Light truck, bed about 4.2 x 2.1 m, boards 0.5 m.
    Light,
    /// Heavy truck, bed about 9.6 x 2.4 m, boards 0.8 m.
    Heavy,
    /// The paper's foam bed model (inner 2009.5 x 1812.4 x 502.3 mm) standing on the floor.
    FoamBed,
}

/// Every dimension of a truck, metres (a length 0 leaves that part out).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TruckDims {
    /// Inner length of the bed (front board to tailgate, inner faces).
    pub inner_length_m: f64,
    /// Inner width of the bed (left to right board, inner faces).
    pub inner_width_m: f64,
    /// Height of the boards' top above the floor's top face.
    pub board_height_m: f64,
    /// Thickness of the four boards.
    pub board_thickness_m: f64,
    /// Height of the floor's top face above the ground (0: the ground is the floor).
    pub floor_height_m: f64,
    /// Thickness of the floor slab (0: no slab, only with floor_height_m = 0).
    pub floor_thickness_m: f64,
    /// Gap between the front board's outer face and the cab.
    pub cab_gap_m: f64,
    /// Length of the cab (0: no cab).
    pub cab_length_m: f64,
    /// Width of the cab.
    pub cab_width_m: f64,
    /// Height of the cab's roof above the ground.
    pub cab_height_m: f64,
    /// Height of the cab's underside above the ground.
    pub cab_bottom_m: f64,
    /// Width of the chassis beam block under the floor (0: no chassis).
    pub chassis_width_m: f64,
    /// Depth of the chassis below the floor slab.
    pub chassis_depth_m: f64,
    /// Wheel radius (wheels touch the ground).
    pub wheel_radius_m: f64,
    /// Wheel width.
    pub wheel_width_m: f64,
    /// Distance between the left and right wheels' mid-planes.
    pub wheel_track_m: f64,
    /// Axle positions along forward from the bed centre (empty: no wheels).
    pub axles_m: Vec<f64>,
    /// RSSI of the bed floor.
    pub rssi_floor: u16,
    /// RSSI of the boards.
    pub rssi_boards: u16,
    /// RSSI of cab, chassis and wheels.
    pub rssi_body: u16,
}

impl TruckDims {
    /// The dimensions of a truck type.
    pub fn preset(kind: TruckKind) -> TruckDims {
        match kind {
            TruckKind::Light => TruckDims {
                inner_length_m: 4.2,
                inner_width_m: 2.1,
                board_height_m: 0.5,
                board_thickness_m: 0.04,
                floor_height_m: 1.0,
                floor_thickness_m: 0.06,
                cab_gap_m: 0.15,
                cab_length_m: 1.6,
                cab_width_m: 2.0,
                cab_height_m: 2.4,
                cab_bottom_m: 0.55,
                chassis_width_m: 0.9,
                chassis_depth_m: 0.25,
                wheel_radius_m: 0.4,
                wheel_width_m: 0.25,
                wheel_track_m: 1.7,
                axles_m: vec![3.2, -0.7],
                rssi_floor: 90,
                rssi_boards: 120,
                rssi_body: 100,
            },
            TruckKind::Heavy => TruckDims {
                inner_length_m: 9.6,
                inner_width_m: 2.4,
                board_height_m: 0.8,
                board_thickness_m: 0.05,
                floor_height_m: 1.3,
                floor_thickness_m: 0.1,
                cab_gap_m: 0.3,
                cab_length_m: 2.3,
                cab_width_m: 2.5,
                cab_height_m: 3.2,
                cab_bottom_m: 0.7,
                chassis_width_m: 1.0,
                chassis_depth_m: 0.3,
                wheel_radius_m: 0.52,
                wheel_width_m: 0.3,
                wheel_track_m: 2.0,
                axles_m: vec![6.3, -2.0, -3.35],
                rssi_floor: 90,
                rssi_boards: 110,
                rssi_body: 100,
            },
            TruckKind::FoamBed => TruckDims {
                inner_length_m: 2.0095,
                inner_width_m: 1.8124,
                board_height_m: 0.5023,
                board_thickness_m: 0.05,
                floor_height_m: 0.0,
                floor_thickness_m: 0.0,
                cab_gap_m: 0.0,
                cab_length_m: 0.0,
                cab_width_m: 0.0,
                cab_height_m: 0.0,
                cab_bottom_m: 0.0,
                chassis_width_m: 0.0,
                chassis_depth_m: 0.0,
                wheel_radius_m: 0.0,
                wheel_width_m: 0.0,
                wheel_track_m: 0.0,
                axles_m: vec![],
                rssi_floor: 80,
                rssi_boards: 200,
                rssi_body: 100,
            },
        }
    }
}

/// A truck in the scene. `dims` in a scene file overrides single fields of the preset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "TruckFile")]
pub struct Truck {
    /// `light`, `heavy` or `foam_bed`: the preset the dimensions start from.
    pub kind: TruckKind,
    /// Ground point under the centre of the inner floor, metres (or give `corner_a_m`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub centre_m: Option<[f64; 2]>,
    /// x, y of the inner front-left corner A, metres (or give `centre_m`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub corner_a_m: Option<[f64; 2]>,
    /// Direction of forward (toward the cab), degrees counter-clockwise from +x.
    pub heading_deg: f64,
    /// The resolved dimensions (preset plus overrides).
    pub dims: TruckDims,
}

/// The scene-file form of a truck: `dims` holds only the overridden fields.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TruckFile {
    kind: TruckKind,
    #[serde(default)]
    centre_m: Option<[f64; 2]>,
    #[serde(default)]
    corner_a_m: Option<[f64; 2]>,
    heading_deg: f64,
    #[serde(default)]
    dims: Option<serde_yaml_ng::Mapping>,
}

impl TryFrom<TruckFile> for Truck {
    type Error = String;
    fn try_from(f: TruckFile) -> Result<Self, String> {
        let mut dims = TruckDims::preset(f.kind);
        if let Some(overrides) = f.dims {
            let mut merged = match serde_yaml_ng::to_value(&dims).map_err(|e| e.to_string())? {
                serde_yaml_ng::Value::Mapping(m) => m,
                _ => unreachable!("TruckDims serialises to a mapping"),
            };
            for (k, v) in overrides {
                merged.insert(k, v);
            }
            dims = serde_yaml_ng::from_value(serde_yaml_ng::Value::Mapping(merged))
                .map_err(|e| format!("dims: {e}"))?;
        }
        Ok(Truck {
            kind: f.kind,
            centre_m: f.centre_m,
            corner_a_m: f.corner_a_m,
            heading_deg: f.heading_deg,
            dims,
        })
    }
}

/// The bed's true geometry in the scene frame.
#[derive(Clone, Debug)]
pub struct BedGeometry {
    /// Inner bottom corners A, B, C, D.
    pub corners: [Vector3<f64>; 4],
    /// Unit forward (toward the cab) and up.
    pub forward: Vector3<f64>,
    pub up: Vector3<f64>,
    /// Board height above the floor for the front, rear, left and right boards.
    pub wall_heights_m: [f64; 4],
}

impl Truck {
    /// A truck of a preset type at a ground position, facing `heading_deg`.
    pub fn preset(kind: TruckKind, centre_m: [f64; 2], heading_deg: f64) -> Truck {
        Truck {
            kind,
            centre_m: Some(centre_m),
            corner_a_m: None,
            heading_deg,
            dims: TruckDims::preset(kind),
        }
    }

    /// Truck frame to scene frame: rotation and the origin.
    pub fn pose(&self) -> (Matrix3<f64>, Vector3<f64>) {
        let rot = rot_z(self.heading_deg.to_radians());
        let origin = match (self.centre_m, self.corner_a_m) {
            (Some(c), _) => Vector3::new(c[0], c[1], 0.0),
            (None, Some(a)) => {
                let d = &self.dims;
                let local_a = Vector3::new(d.inner_length_m / 2.0, d.inner_width_m / 2.0, 0.0);
                Vector3::new(a[0], a[1], 0.0) - rot * local_a
            }
            (None, None) => Vector3::zeros(),
        };
        (rot, origin)
    }

    pub(crate) fn validate(&self, at: &str) -> Result<(), SimError> {
        let f = |field: &str| format!("{at}.{field}");
        match (self.centre_m, self.corner_a_m) {
            (Some(p), None) | (None, Some(p)) => {
                let name = if self.centre_m.is_some() {
                    "centre_m"
                } else {
                    "corner_a_m"
                };
                finite_in(&f(&format!("{name}[0]")), p[0], -1e3, 1e3)?;
                finite_in(&f(&format!("{name}[1]")), p[1], -1e3, 1e3)?;
            }
            _ => {
                return Err(SimError::invalid(
                    at,
                    "give exactly one of `centre_m` or `corner_a_m`",
                ))
            }
        }
        finite_in(&f("heading_deg"), self.heading_deg, -720.0, 720.0)?;
        let d = &self.dims;
        finite_in(&f("dims.inner_length_m"), d.inner_length_m, 0.2, 30.0)?;
        finite_in(&f("dims.inner_width_m"), d.inner_width_m, 0.2, 5.0)?;
        finite_in(&f("dims.board_height_m"), d.board_height_m, 0.02, 5.0)?;
        finite_in(&f("dims.board_thickness_m"), d.board_thickness_m, 1e-3, 0.5)?;
        finite_in(&f("dims.floor_height_m"), d.floor_height_m, 0.0, 5.0)?;
        finite_in(
            &f("dims.floor_thickness_m"),
            d.floor_thickness_m,
            0.0,
            d.floor_height_m,
        )?;
        if d.floor_height_m > 0.0 && d.floor_thickness_m <= 0.0 {
            return Err(SimError::invalid(
                f("dims.floor_thickness_m"),
                "a raised floor needs a thickness > 0",
            ));
        }
        finite_in(&f("dims.cab_gap_m"), d.cab_gap_m, 0.0, 5.0)?;
        finite_in(&f("dims.cab_length_m"), d.cab_length_m, 0.0, 10.0)?;
        if d.cab_length_m > 0.0 {
            finite_in(&f("dims.cab_width_m"), d.cab_width_m, 0.1, 5.0)?;
            finite_in(&f("dims.cab_bottom_m"), d.cab_bottom_m, 0.0, 5.0)?;
            finite_in(
                &f("dims.cab_height_m"),
                d.cab_height_m,
                d.cab_bottom_m + 0.1,
                6.0,
            )?;
        }
        finite_in(&f("dims.chassis_width_m"), d.chassis_width_m, 0.0, 5.0)?;
        if d.chassis_width_m > 0.0 {
            finite_in(
                &f("dims.chassis_depth_m"),
                d.chassis_depth_m,
                0.01,
                d.floor_height_m - d.floor_thickness_m,
            )?;
        }
        if !d.axles_m.is_empty() {
            finite_in(&f("dims.wheel_radius_m"), d.wheel_radius_m, 0.05, 2.0)?;
            finite_in(&f("dims.wheel_width_m"), d.wheel_width_m, 0.02, 2.0)?;
            finite_in(
                &f("dims.wheel_track_m"),
                d.wheel_track_m,
                d.wheel_width_m,
                5.0,
            )?;
            for (k, a) in d.axles_m.iter().enumerate() {
                finite_in(&f(&format!("dims.axles_m[{k}]")), *a, -30.0, 30.0)?;
            }
        }
        Ok(())
    }

    /// The solids of the truck in the scene frame, with labels and RSSI.
    pub(crate) fn primitives(&self, object: u16) -> Vec<Primitive> {
        let d = &self.dims;
        let (rot, origin) = self.pose();
        let (l2, w2, t) = (
            d.inner_length_m / 2.0,
            d.inner_width_m / 2.0,
            d.board_thickness_m,
        );
        let (floor, top) = (d.floor_height_m, d.floor_height_m + d.board_height_m);
        let mut out = Vec::new();
        // A box given by its min/max corners in the truck frame.
        let mut add_box = |min: [f64; 3], max: [f64; 3], label: u8, rssi: u16| {
            let (min, max) = (Vector3::from(min), Vector3::from(max));
            let centre = origin + rot * ((min + max) * 0.5);
            out.push(Primitive {
                shape: Shape::oriented_box(centre, rot, max - min),
                label,
                rssi,
                object,
            });
        };
        // Front and rear boards span the full outer width; the side boards fit between them.
        add_box(
            [l2, -w2 - t, floor],
            [l2 + t, w2 + t, top],
            labels::WALL_FRONT,
            d.rssi_boards,
        );
        add_box(
            [-l2 - t, -w2 - t, floor],
            [-l2, w2 + t, top],
            labels::WALL_REAR,
            d.rssi_boards,
        );
        add_box(
            [-l2, w2, floor],
            [l2, w2 + t, top],
            labels::WALL_LEFT,
            d.rssi_boards,
        );
        add_box(
            [-l2, -w2 - t, floor],
            [l2, -w2, top],
            labels::WALL_RIGHT,
            d.rssi_boards,
        );
        if d.floor_thickness_m > 0.0 {
            add_box(
                [-l2 - t, -w2 - t, floor - d.floor_thickness_m],
                [l2 + t, w2 + t, floor],
                labels::BED_FLOOR,
                d.rssi_floor,
            );
        }
        let cab_front = l2 + t + d.cab_gap_m + d.cab_length_m;
        if d.cab_length_m > 0.0 {
            let cw = d.cab_width_m / 2.0;
            add_box(
                [l2 + t + d.cab_gap_m, -cw, d.cab_bottom_m],
                [cab_front, cw, d.cab_height_m],
                labels::CAB,
                d.rssi_body,
            );
        }
        if d.chassis_width_m > 0.0 {
            let (cw, under) = (d.chassis_width_m / 2.0, floor - d.floor_thickness_m);
            let front = if d.cab_length_m > 0.0 {
                cab_front
            } else {
                l2 + t
            };
            add_box(
                [-l2 - t, -cw, under - d.chassis_depth_m],
                [front, cw, under],
                labels::OTHER,
                d.rssi_body,
            );
        }
        // Wheels: cylinders with their axis along the truck's y.
        let wheel_rows = (rot * rot_x(std::f64::consts::FRAC_PI_2)).transpose();
        for &axle in &d.axles_m {
            for side in [1.0, -1.0] {
                let centre = origin
                    + rot * Vector3::new(axle, side * d.wheel_track_m / 2.0, d.wheel_radius_m);
                out.push(Primitive {
                    shape: Shape::Cylinder {
                        centre,
                        rows: wheel_rows,
                        radius: d.wheel_radius_m,
                        half_length: d.wheel_width_m / 2.0,
                    },
                    label: labels::OTHER,
                    rssi: d.rssi_body,
                    object,
                });
            }
        }
        out
    }

    /// The bed's corners and board heights in the scene frame (frames.md definitions).
    pub fn bed_geometry(&self) -> BedGeometry {
        let d = &self.dims;
        let (rot, origin) = self.pose();
        let (l2, w2, z) = (
            d.inner_length_m / 2.0,
            d.inner_width_m / 2.0,
            d.floor_height_m,
        );
        let corner = |x: f64, y: f64| origin + rot * Vector3::new(x, y, z);
        BedGeometry {
            corners: [
                corner(l2, w2),
                corner(-l2, w2),
                corner(-l2, -w2),
                corner(l2, -w2),
            ],
            forward: rot * Vector3::x(),
            up: rot * Vector3::z(),
            // Every board's top is the same height above the floor's top face.
            wall_heights_m: [d.board_height_m; 4],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn corner_a_placement_puts_a_where_asked() {
        let mut t = Truck::preset(TruckKind::FoamBed, [0.0, 0.0], -89.98);
        t.centre_m = None;
        t.corner_a_m = Some([2.3712, 1.2143]);
        let bed = t.bed_geometry();
        assert!((bed.corners[0] - Vector3::new(2.3712, 1.2143, 0.0)).norm() < 1e-12);
        // Left of forward is toward A from D.
        let left = bed.up.cross(&bed.forward);
        assert!((bed.corners[0] - bed.corners[3]).normalize().dot(&left) > 0.999_999);
    }

    #[test]
    fn inner_faces_of_the_boards_are_the_corner_planes() {
        let t = Truck::preset(TruckKind::Light, [5.0, 3.0], 30.0);
        let prims = t.primitives(0);
        let bed = t.bed_geometry();
        // Every inner corner lies on the floor (or ground) and on two board surfaces.
        for c in bed.corners {
            let on: Vec<u8> = prims
                .iter()
                .filter(|p| p.shape.signed_distance(&c).abs() < 1e-12)
                .map(|p| p.label)
                .collect();
            assert!(on.contains(&labels::BED_FLOOR), "{on:?}");
            assert_eq!(
                on.iter()
                    .filter(|l| (labels::WALL_FRONT..=labels::WALL_RIGHT).contains(l))
                    .count(),
                2,
                "{on:?}"
            );
        }
    }
}
