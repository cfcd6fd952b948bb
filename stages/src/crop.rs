//! `crop`: keeps the points inside a box (or, with `invert`, outside it).
//!
//! Two forms, in metres in the cloud's frame:
//! - axis-aligned: `min: [x, y, z]`, `max: [x, y, z]`;
//! - oriented: `centre: [x, y, z]`, `size: [sx, sy, sz]` (full edge lengths) and
//!   `rotation_deg: [roll, pitch, yaw]`, the box's axes being the columns of
//!   `R = Rz(yaw) * Ry(pitch) * Rx(roll)` (rotations about the frame's fixed x, y, z axes,
//!   applied roll first). A point `p` is inside when `|R^T (p - centre)|_i <= size_i / 2`.
//!
//! Bounds are inclusive (a point exactly on a face is inside), as PDAL's `filters.crop` and
//! PCL's `CropBox`. Comparisons are made in f64 on the stored f32 coordinates.
//!
//! A crop that keeps nothing is an error unless `allow_empty: true`: it nearly always means
//! the box does not fit this truck type or bay (wrong frame, wrong sign, stale values).
//! Every option accepts a pipeline parameter, for example `min: ${region_min}` with
//! `region_min: [0.5, -2.0, 0.0]` in `params:`.

use bedscan_pipeline::data::{Need, PortType};
use bedscan_pipeline::{
    BuildContext, Input, Output, PointCloud, Ports, RunContext, Stage, StageError,
};
use nalgebra::{Rotation3, Vector3};
use rayon::prelude::*;
use schemars::JsonSchema;
use serde::Deserialize;
use serde_json::json;

/// Options of the `crop` stage: either `min` + `max`, or `centre` + `size` (+ `rotation_deg`).
#[derive(Clone, Debug, Default, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CropConfig {
    /// Axis-aligned box: smallest corner [x, y, z], metres.
    #[serde(default)]
    pub min: Option<[f64; 3]>,
    /// Axis-aligned box: largest corner [x, y, z], metres.
    #[serde(default)]
    pub max: Option<[f64; 3]>,
    /// Oriented box: centre [x, y, z], metres.
    #[serde(default)]
    pub centre: Option<[f64; 3]>,
    /// Oriented box: full edge lengths along its own axes [sx, sy, sz], metres.
    #[serde(default)]
    pub size: Option<[f64; 3]>,
    /// Oriented box: [roll, pitch, yaw] degrees, R = Rz(yaw) Ry(pitch) Rx(roll). Default none.
    #[serde(default)]
    pub rotation_deg: Option<[f64; 3]>,
    /// Keep the points outside the box instead.
    #[serde(default)]
    pub invert: bool,
    /// Accept a crop that keeps no point (otherwise it is an error).
    #[serde(default)]
    pub allow_empty: bool,
}

/// A crop region.
#[derive(Clone, Debug, PartialEq)]
pub enum CropBox {
    Aligned {
        min: Vector3<f64>,
        max: Vector3<f64>,
    },
    Oriented {
        centre: Vector3<f64>,
        half_size: Vector3<f64>,
        world_from_box: Rotation3<f64>,
    },
}

impl CropBox {
    /// Builds the box from the options; errors name the option.
    pub fn from_config(c: &CropConfig) -> Result<Self, StageError> {
        let finite = |name: &str, v: [f64; 3]| {
            if v.iter().all(|x| x.is_finite()) {
                Ok(Vector3::from(v))
            } else {
                Err(StageError::param(
                    name,
                    format!("{v:?} has a non-finite value"),
                ))
            }
        };
        match (c.min, c.max, c.centre, c.size) {
            (Some(min), Some(max), None, None) => {
                if c.rotation_deg.is_some() {
                    return Err(StageError::param(
                        "rotation_deg",
                        "applies to the centre/size form only",
                    ));
                }
                let (min, max) = (finite("min", min)?, finite("max", max)?);
                for (axis, name) in ["x", "y", "z"].iter().enumerate() {
                    if min[axis] > max[axis] {
                        return Err(StageError::param(
                            "max",
                            format!("{name}: max {} is below min {}", max[axis], min[axis]),
                        ));
                    }
                }
                Ok(CropBox::Aligned { min, max })
            }
            (None, None, Some(centre), Some(size)) => {
                let (centre, size) = (finite("centre", centre)?, finite("size", size)?);
                if size.iter().any(|&s| s < 0.0) {
                    return Err(StageError::param(
                        "size",
                        format!("{:?} has a negative edge", size.as_slice()),
                    ));
                }
                let [roll, pitch, yaw] =
                    finite("rotation_deg", c.rotation_deg.unwrap_or([0.0; 3]))?
                        .map(f64::to_radians)
                        .into();
                Ok(CropBox::Oriented {
                    centre,
                    half_size: size / 2.0,
                    world_from_box: Rotation3::from_euler_angles(roll, pitch, yaw),
                })
            }
            (None, None, None, None) => Err(StageError::param(
                "min",
                "give a box: min and max, or centre and size (and rotation_deg)",
            )),
            _ => Err(StageError::param(
                "min",
                "give either min and max (axis-aligned) or centre and size (oriented), not a mix",
            )),
        }
    }

    /// True when `p` is inside (faces included).
    #[inline]
    pub fn contains(&self, p: &Vector3<f64>) -> bool {
        match self {
            CropBox::Aligned { min, max } => (0..3).all(|a| p[a] >= min[a] && p[a] <= max[a]),
            CropBox::Oriented {
                centre,
                half_size,
                world_from_box,
            } => {
                let local = world_from_box.inverse_transform_vector(&(p - centre));
                (0..3).all(|a| local[a].abs() <= half_size[a])
            }
        }
    }

    /// For messages.
    pub fn describe(&self) -> String {
        match self {
            CropBox::Aligned { min, max } => {
                format!("box min {:?} max {:?}", min.as_slice(), max.as_slice())
            }
            CropBox::Oriented {
                centre,
                half_size,
                world_from_box,
            } => {
                let (r, p, y) = world_from_box.euler_angles();
                format!(
                    "box centre {:?} size {:?} rotation_deg [{:.3}, {:.3}, {:.3}]",
                    centre.as_slice(),
                    (half_size * 2.0).as_slice(),
                    r.to_degrees(),
                    p.to_degrees(),
                    y.to_degrees()
                )
            }
        }
    }
}

/// Which points a crop keeps.
pub fn crop_mask(cloud: &PointCloud, region: &CropBox, invert: bool) -> Vec<bool> {
    (0..cloud.len())
        .into_par_iter()
        .with_min_len(4096)
        .map(|i| region.contains(&cloud.point(i)) != invert)
        .collect()
}

/// The `crop` stage.
pub struct Crop {
    region: CropBox,
    invert: bool,
    allow_empty: bool,
}

impl Stage for Crop {
    type Config = CropConfig;
    const TYPE: &'static str = "crop";
    const SUMMARY: &'static str =
        "Keeps the points inside (or outside) an axis-aligned or oriented box";

    fn new(config: CropConfig, _ctx: &BuildContext) -> Result<Self, StageError> {
        Ok(Crop {
            region: CropBox::from_config(&config)?,
            invert: config.invert,
            allow_empty: config.allow_empty,
        })
    }

    fn ports(&self) -> Ports {
        Ports::new(&[(PortType::Cloud, Need::One)], &[PortType::Cloud])
    }

    fn run(&self, input: &Input, _ctx: &RunContext) -> Result<Output, StageError> {
        let cloud = input.cloud()?;
        let keep = crop_mask(cloud, &self.region, self.invert);
        let out = cloud.filter(&keep);
        if out.is_empty() && !self.allow_empty {
            let bounds = match cloud.bounds() {
                Some((lo, hi)) => {
                    format!("the cloud spans {:?} .. {:?}", lo.as_slice(), hi.as_slice())
                }
                None => "the input cloud is empty".into(),
            };
            return Err(StageError::failed(format!(
                "crop {}{} kept none of {} points in frame {} ({bounds}): the box is likely wrong for \
                 this truck type or bay; set allow_empty: true if an empty result is expected",
                if self.invert { "(inverted) " } else { "" },
                self.region.describe(),
                cloud.len(),
                cloud.frame.letter()
            )));
        }
        Ok(Output::cloud(out.clone()).with_summary(json!({
            "points_in": cloud.len(),
            "points_out": out.len(),
            "box": self.region.describe(),
            "invert": self.invert,
        })))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bedscan_pipeline::Frame;

    fn grid() -> PointCloud {
        // Integer grid -2..=2 in each axis: faces fall exactly on points.
        let mut pts = vec![];
        for x in -2..=2 {
            for y in -2..=2 {
                for z in -2..=2 {
                    pts.push(Vector3::new(x as f64, y as f64, z as f64));
                }
            }
        }
        PointCloud::from_points(Frame::World, &pts)
    }

    fn config(v: serde_json::Value) -> CropConfig {
        serde_json::from_value(v).unwrap()
    }

    fn run(v: serde_json::Value, cloud: &PointCloud) -> Result<PointCloud, StageError> {
        let stage = Crop::new(config(v), &BuildContext::default())?;
        let out = stage.run(
            &Input::single(Output::cloud(cloud.clone())),
            &RunContext::default(),
        )?;
        Ok((*out.cloud.unwrap()).clone())
    }

    #[test]
    fn aligned_box_is_inclusive_and_invert_is_the_complement() {
        let cloud = grid().with_labels((0..125).map(|i| i as u8).collect());
        let inside = run(json!({"min": [-1, -1, 0], "max": [1, 1, 2]}), &cloud).unwrap();
        assert_eq!(inside.len(), 3 * 3 * 3, "faces included");
        assert!(inside.z.iter().all(|&z| z >= 0.0));
        let outside = run(
            json!({"min": [-1, -1, 0], "max": [1, 1, 2], "invert": true}),
            &cloud,
        )
        .unwrap();
        assert_eq!(outside.len(), 125 - 27);
        // Attributes travel with their points.
        let mut l: Vec<u8> = inside
            .label
            .unwrap()
            .iter()
            .chain(outside.label.unwrap().iter())
            .copied()
            .collect();
        l.sort();
        assert_eq!(l, (0..125).map(|i| i as u8).collect::<Vec<_>>());
    }

    #[test]
    fn oriented_box_rotates_about_z() {
        let cloud = grid();
        // A 2.9 x 0.1 x 0.1 box along the x = y diagonal holds (-1,-1,0), (0,0,0), (1,1,0).
        let c = json!({"centre": [0, 0, 0], "size": [2.9, 0.1, 0.1], "rotation_deg": [0, 0, 45]});
        let out = run(c, &cloud).unwrap();
        assert_eq!(out.len(), 3);
        assert!(out.x.iter().zip(out.y.iter()).all(|(x, y)| x == y));
        // Unrotated, the same box holds the x axis points (-1..1, 0, 0).
        let out = run(
            json!({"centre": [0, 0, 0], "size": [2.9, 0.1, 0.1]}),
            &cloud,
        )
        .unwrap();
        assert_eq!(out.len(), 3);
        assert!(out.y.iter().all(|&y| y == 0.0));
        // Pitch 90 deg turns the box's x axis onto -z.
        let out = run(
            json!({"centre": [0, 0, 0], "size": [2.9, 0.1, 0.1], "rotation_deg": [0, 90, 0]}),
            &cloud,
        )
        .unwrap();
        assert!(out.x.iter().all(|&x| x == 0.0) && out.z.iter().any(|&z| z != 0.0));
    }

    #[test]
    fn empty_result_is_an_error_naming_the_box_unless_allowed() {
        let cloud = grid();
        let far = json!({"min": [10, 10, 10], "max": [11, 11, 11]});
        let e = run(far.clone(), &cloud).unwrap_err().to_string();
        assert!(
            e.contains("box min [10.0, 10.0, 10.0] max [11.0, 11.0, 11.0]"),
            "{e}"
        );
        assert!(
            e.contains("truck type or bay") && e.contains("allow_empty"),
            "{e}"
        );
        let mut allowed = far;
        allowed["allow_empty"] = json!(true);
        assert_eq!(run(allowed, &cloud).unwrap().len(), 0);
    }

    #[test]
    fn bad_boxes_are_refused_with_the_option_named() {
        let bad = [
            (
                json!({"min": [0, 0, 0], "max": [1, -1, 1]}),
                "option `max`: y: max -1 is below min 0",
            ),
            (json!({"min": [0, 0, 0]}), "not a mix"),
            (
                json!({"min": [0, 0, 0], "max": [1, 1, 1], "size": [1, 1, 1]}),
                "not a mix",
            ),
            (
                json!({"centre": [0, 0, 0], "size": [1, -1, 1]}),
                "option `size`",
            ),
            (
                json!({"min": [0, 0, 0], "max": [1, 1, 1], "rotation_deg": [0, 0, 1]}),
                "option `rotation_deg`",
            ),
            (json!({}), "give a box"),
        ];
        for (c, want) in bad {
            let e = Crop::new(config(c.clone()), &BuildContext::default())
                .err()
                .unwrap()
                .to_string();
            assert!(e.contains(want), "{c}: {e}");
        }
        assert!(
            serde_json::from_value::<CropConfig>(json!({"min": [0, 0]})).is_err(),
            "three values"
        );
        assert!(
            serde_json::from_value::<CropConfig>(json!({"minimum": [0, 0, 0]})).is_err(),
            "unknown option"
        );
    }
}
