//! The scene turned into geometry: every object's solids in the scene frame, the mounting
//! (R in the scene frame) and the true W. W follows frames.md "Calibration" exactly: built
//! from the ground and the sensor-side faces of the target's two boards.

use bedscan_pipeline::geom::intersect_three_planes;
use bedscan_pipeline::labels;
use nalgebra::{Matrix3, Matrix4, Vector3};

use crate::error::SimError;
use crate::scene::{AxisDirection, Board, CalibrationTarget, Object, Scene};
use crate::shape::{rot_axis, rot_x, rot_y, rot_z, Shape};

/// A solid the scanner can hit, with what its echo looks like.
#[derive(Clone, Debug, PartialEq)]
pub struct Primitive {
    pub shape: Shape,
    /// LAS class of its points in the per-beam truth.
    pub label: u8,
    /// RSSI of its echoes.
    pub rssi: u16,
    /// Index of the scene object it belongs to.
    pub object: u16,
}

/// A plane `normal . p = offset` (unit normal).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Plane {
    pub normal: Vector3<f64>,
    pub offset: f64,
}

/// The geometry the ray caster needs.
#[derive(Clone, Debug)]
pub struct World {
    pub primitives: Vec<Primitive>,
    /// p_scene = scene_from_rotation * p_R (the mounting).
    pub scene_from_rotation: Matrix4<f64>,
    /// p_W = world_from_scene * p_scene (identity unless a calibration target moves W).
    pub world_from_scene: Matrix4<f64>,
    /// The three calibration planes in the scene frame (ground, x board, y board), normals
    /// toward the sensor, when the scene has a target.
    pub calibration_planes: Option<[Plane; 3]>,
}

impl World {
    pub fn build(scene: &Scene) -> Result<World, SimError> {
        let scene_from_rotation = mounting_matrix(scene);
        let sensor = scene_from_rotation.fixed_view::<3, 1>(0, 3).into_owned();
        let mut primitives = Vec::new();
        let mut calibration_planes = None;
        for (k, object) in scene.objects.iter().enumerate() {
            let id = k as u16;
            match object {
                Object::Ground(g) => primitives.push(Primitive {
                    shape: Shape::Plane {
                        normal: Vector3::z(),
                        offset: 0.0,
                    },
                    label: labels::GROUND,
                    rssi: g.rssi,
                    object: id,
                }),
                Object::CalibrationTarget(t) => {
                    let (planes, boards) = target_geometry(t, &sensor, k)?;
                    calibration_planes = Some(planes);
                    for shape in boards {
                        primitives.push(Primitive {
                            shape,
                            label: labels::OTHER,
                            rssi: t.rssi,
                            object: id,
                        });
                    }
                }
                Object::Truck(t) => primitives.extend(t.primitives(id)),
                Object::Box(b) => primitives.push(Primitive {
                    shape: Shape::oriented_box(
                        Vector3::from(b.centre_m),
                        rot_z(b.yaw_deg.to_radians()),
                        Vector3::from(b.size_m),
                    ),
                    label: b.label,
                    rssi: b.rssi,
                    object: id,
                }),
            }
        }
        if sensor.z <= 0.0 {
            return Err(SimError::invalid(
                "mounting",
                format!(
                    "the rotation centre is at z = {:.3} m, not above the ground",
                    sensor.z
                ),
            ));
        }
        for p in &primitives {
            if !matches!(p.shape, Shape::Plane { .. }) && p.shape.signed_distance(&sensor) < 0.05 {
                return Err(SimError::invalid(
                    format!("objects[{}]", p.object),
                    format!("the scanner (at {:.3}, {:.3}, {:.3}) is inside or within 5 cm of this object", sensor.x, sensor.y, sensor.z),
                ));
            }
        }
        let world_from_scene = match &calibration_planes {
            Some(planes) => world_from_planes(planes, &sensor)?,
            None => Matrix4::identity(),
        };
        Ok(World {
            primitives,
            scene_from_rotation,
            world_from_scene,
            calibration_planes,
        })
    }

    /// p_W = world_from_rotation * p_R.
    pub fn world_from_rotation(&self) -> Matrix4<f64> {
        self.world_from_scene * self.scene_from_rotation
    }

    /// Nearest hit of a ray (scene frame): distance and the primitive's index.
    #[inline]
    pub fn cast(&self, origin: &Vector3<f64>, dir: &Vector3<f64>) -> Option<(f64, usize)> {
        let mut best: Option<(f64, usize)> = None;
        for (k, p) in self.primitives.iter().enumerate() {
            if let Some(t) = p.shape.intersect(origin, dir) {
                if best.is_none_or(|(b, _)| t < b) {
                    best = Some((t, k));
                }
            }
        }
        best
    }
}

/// The mounting as scene_from_rotation.
pub fn mounting_matrix(scene: &Scene) -> Matrix4<f64> {
    let m = &scene.mounting;
    if let Some(rows) = &m.world_from_rotation {
        return bedscan_pipeline::calibration::from_rows(rows);
    }
    let base = match m.axis.unwrap_or_default() {
        AxisDirection::Up => Matrix3::identity(),
        AxisDirection::Down => rot_x(std::f64::consts::PI),
    };
    let rot = rot_z(m.yaw_deg.unwrap_or(0.0).to_radians())
        * rot_y(m.pitch_deg.unwrap_or(0.0).to_radians())
        * rot_x(m.roll_deg.unwrap_or(0.0).to_radians())
        * base;
    let mut out = Matrix4::identity();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(&rot);
    out.fixed_view_mut::<3, 1>(0, 3)
        .copy_from(&Vector3::from(m.position_m.unwrap_or_default()));
    out
}

/// The two boards' solids and the three calibration planes (ground, x board face, y board
/// face), all normals pointing to the sensor's side.
fn target_geometry(
    t: &CalibrationTarget,
    sensor: &Vector3<f64>,
    k: usize,
) -> Result<([Plane; 3], Vec<Shape>), SimError> {
    // Board frame before tilt/yaw: u along the axis, n the face normal toward the sensor's
    // side of the axis (into the positive octant), w up.
    let x_board = board(&t.x_board, Vector3::x(), Vector3::y());
    let y_board = board(&t.y_board, Vector3::y(), Vector3::x());
    let ground = Plane {
        normal: Vector3::z(),
        offset: 0.0,
    };
    let planes = [ground, x_board.0, y_board.0];
    for (name, plane) in [("x_board", &planes[1]), ("y_board", &planes[2])] {
        if plane.normal.dot(sensor) - plane.offset <= 0.0 {
            return Err(SimError::invalid(
                format!("objects[{k}] (calibration_target).{name}"),
                "the scanner is behind this board's face (frames.md: the sensor lies in the positive octant of W)",
            ));
        }
    }
    Ok((planes, vec![x_board.1, y_board.1]))
}

/// A board's face plane and its solid.
fn board(b: &Board, axis: Vector3<f64>, toward_sensor: Vector3<f64>) -> (Plane, Shape) {
    let yaw = rot_z(b.yaw_deg.to_radians());
    // Positive tilt leans the top away from the sensor: rotate about the axis so that w gains
    // a component along -n.
    let tilt_axis = axis.cross(&toward_sensor).normalize(); // = +z for (x,y) and -z for (y,x)
    let sign = if tilt_axis.z > 0.0 { 1.0 } else { -1.0 };
    let tilt = rot_axis(&axis, sign * b.tilt_deg.to_radians());
    let rot = yaw * tilt;
    let (u, n, w) = (rot * axis, rot * toward_sensor, rot * Vector3::z());
    // Keep the lowest point of the face `bottom_m` above the ground.
    let bottom_along_w = b.bottom_m / w.z;
    let centre = u * (b.start_m + b.width_m / 2.0) + w * (bottom_along_w + b.height_m / 2.0)
        - n * (b.thickness_m / 2.0);
    let axes = Matrix3::from_columns(&[u, w, n]);
    let shape = Shape::oriented_box(
        centre,
        axes,
        Vector3::new(b.width_m, b.height_m, b.thickness_m),
    );
    // The face contains the origin-side line through W's origin.
    (
        Plane {
            normal: n,
            offset: 0.0,
        },
        shape,
    )
}

/// W from the three calibration planes (frames.md): z = ground normal toward the sensor;
/// x = along ground ∩ x board, pointing to the sensor's side of the y board; origin = common
/// point; y = z × x, which must point to the sensor's side of the x board.
pub fn world_from_planes(
    planes: &[Plane; 3],
    sensor: &Vector3<f64>,
) -> Result<Matrix4<f64>, SimError> {
    let [g, p2, p3] = planes;
    let origin = intersect_three_planes(
        [g.normal, p2.normal, p3.normal],
        [g.offset, p2.offset, p3.offset],
        0.1,
    )
    .ok_or_else(|| {
        SimError::invalid(
            "calibration_target",
            "the three planes have no common point (boards parallel?)",
        )
    })?;
    let side = |p: &Plane| (p.normal.dot(sensor) - p.offset).signum();
    let z = g.normal * side(g);
    let mut x = g.normal.cross(&p2.normal).normalize();
    if x.dot(&(p3.normal * side(p3))) < 0.0 {
        x = -x;
    }
    let y = z.cross(&x);
    if y.dot(&(p2.normal * side(p2))) <= 0.0 {
        return Err(SimError::invalid(
            "calibration_target",
            "y = z × x points away from the sensor: the boards are the wrong way round",
        ));
    }
    // Make x exactly perpendicular to z (it is, up to rounding: it lies in the ground plane).
    let x = y.cross(&z);
    let rot = Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]);
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&rot);
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(&(-(rot * origin)));
    Ok(m)
}
