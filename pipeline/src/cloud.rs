//! The columnar point cloud that flows between stages.
//!
//! **Storage precision.** Coordinates and per-beam angles are stored as `f32`: at 50 m from
//! the origin an `f32` step is 3.8 µm, far below the scanner's 12 mm noise and the LAS scale of
//! 0.1 mm, and it halves the memory traffic of the kd-tree and RANSAC inner loops, which are
//! bandwidth bound. Beam time is `f64` seconds (microsecond stamps over hours need more than
//! 24 bits). Everything derived from many points (plane fits, corners, transforms) is computed
//! in `f64` by the code that consumes the columns.
//!
//! **Sharing.** Every column is an `Arc<[T]>`. A stage that changes one attribute (labels,
//! coordinates) clones the other `Arc`s, which costs nothing; a filter gathers only the
//! columns the cloud actually has.

use std::sync::Arc;

use nalgebra::Vector3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// One attribute for every point.
pub type Column<T> = Arc<[T]>;

/// A column of `n` copies of `value`, allocated once. Fill it in place through
/// `Arc::get_mut` (it is unique until shared); unlike `Vec::into`, nothing is copied.
///
/// The copies are written in parallel: a fresh allocation's pages are mapped on first write,
/// and for the columns of a large cloud that page-fault work is most of the cost of the
/// allocation (a third of decode + deskew + transform when written by one thread).
pub fn new_column<T: Clone + Send + Sync>(n: usize, value: T) -> Column<T> {
    let mut column = Arc::<[T]>::new_uninit_slice(n);
    Arc::get_mut(&mut column)
        .expect("a new allocation is unique")
        .par_iter_mut()
        .with_min_len(1 << 14)
        .for_each(|slot| {
            slot.write(value.clone());
        });
    // SAFETY: every element was written just above.
    unsafe { column.assume_init() }
}

/// The values of `column` at `indices` (in that order), gathered in parallel straight into
/// the new column: no Vec -> Arc copy.
pub fn gather<T: Copy + Default + Send + Sync>(column: &Column<T>, indices: &[u32]) -> Column<T> {
    let mut out = new_column(indices.len(), T::default());
    let dst = Arc::get_mut(&mut out).expect("a new column is unique");
    dst.par_iter_mut()
        .zip(indices.par_iter())
        .for_each(|(d, &i)| *d = column[i as usize]);
    out
}

/// One column of the pieces one after the other: each piece is (its length, its values, or
/// `None` for that many defaults). Copied in parallel straight into the new column.
pub fn concat_columns<T: Copy + Default + Send + Sync>(
    pieces: &[(usize, Option<&[T]>)],
) -> Column<T> {
    let n = pieces.iter().map(|(len, _)| len).sum();
    let mut out = new_column(n, T::default());
    let mut rest = Arc::get_mut(&mut out).expect("a new column is unique");
    let mut targets = Vec::with_capacity(pieces.len());
    for &(len, values) in pieces {
        let (head, tail) = rest.split_at_mut(len);
        targets.push((head, values));
        rest = tail;
    }
    targets.into_par_iter().for_each(|(dst, src)| {
        if let Some(src) = src {
            dst.copy_from_slice(src);
        }
    });
    out
}

/// The coordinate frame the points are in (see `docs/frames.md`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
pub enum Frame {
    /// L: the LiDAR's own frame (scan plane y0-z0).
    Lidar,
    /// R: the rotation centre frame (z along the platform axis).
    Rotation,
    /// W: the loading (world) frame built by the calibration.
    World,
    /// Anything else (a LAS file read back without a frame tag, a test cloud).
    Unknown,
}

impl Frame {
    /// The one-letter name used in frames.md and in reports.
    pub fn letter(self) -> &'static str {
        match self {
            Frame::Lidar => "L",
            Frame::Rotation => "R",
            Frame::World => "W",
            Frame::Unknown => "?",
        }
    }
}

/// Axis-aligned bounds of a cloud: (min, max), metres.
pub type Bounds = (Vector3<f64>, Vector3<f64>);

/// A structure-of-arrays point cloud. `x`, `y`, `z` always exist; every other attribute is
/// optional because not every source has it (a LAS file from elsewhere has no alpha).
/// Equality compares every column's values (not whether columns are shared).
#[derive(Clone, Debug, PartialEq)]
pub struct PointCloud {
    pub frame: Frame,
    /// Metres, in `frame`.
    pub x: Column<f32>,
    pub y: Column<f32>,
    pub z: Column<f32>,
    /// Remission (RSSI) as the scanner reports it, 0 when the telegram has no RSSI channel.
    pub intensity: Option<Column<u16>>,
    /// Beam time, seconds on the unwrapped device time line (frames.md "Beam time").
    pub time_s: Option<Column<f64>>,
    /// Platform angle alpha of this beam, degrees.
    pub alpha_deg: Option<Column<f32>>,
    /// SICK beam angle theta (degrees; 90 = straight ahead).
    pub beam_angle_deg: Option<Column<f32>>,
    /// Measured range, metres (after scale factor and offset, before any range-offset
    /// correction unless the deskew stage says otherwise in its summary).
    pub range_m: Option<Column<f32>>,
    /// Index of the scan telegram the beam came from (0-based, after duplicate removal).
    pub scan_index: Option<Column<u32>>,
    /// Index of the beam inside its telegram's channel.
    pub beam_index: Option<Column<u16>>,
    /// Scan layer of a multi-layer scanner (MRS1000: 0..3, ascending elevation; the decode
    /// summary lists each layer's elevation). `None` for a single-plane scanner.
    pub layer: Option<Column<u8>>,
    /// Echo (1..5: `DIST1`..`DIST5`) the point's range comes from, when the scanner sends
    /// more than one echo or all echoes were asked for.
    pub echo: Option<Column<u8>>,
    /// Classification (see [`crate::labels`]).
    pub label: Option<Column<u8>>,
    /// Plane a point was assigned to by `ransac_planes`: 0 none, k the k-th plane (1-based).
    pub plane_id: Option<Column<u16>>,
}

impl PointCloud {
    /// A cloud with coordinates only.
    pub fn from_xyz(frame: Frame, x: Vec<f32>, y: Vec<f32>, z: Vec<f32>) -> Self {
        assert!(
            x.len() == y.len() && y.len() == z.len(),
            "x, y, z lengths differ"
        );
        PointCloud {
            frame,
            x: x.into(),
            y: y.into(),
            z: z.into(),
            intensity: None,
            time_s: None,
            alpha_deg: None,
            beam_angle_deg: None,
            range_m: None,
            scan_index: None,
            beam_index: None,
            layer: None,
            echo: None,
            label: None,
            plane_id: None,
        }
    }

    /// A cloud from f64 points (tests, simulators).
    pub fn from_points(frame: Frame, points: &[Vector3<f64>]) -> Self {
        Self::from_xyz(
            frame,
            points.iter().map(|p| p.x as f32).collect(),
            points.iter().map(|p| p.y as f32).collect(),
            points.iter().map(|p| p.z as f32).collect(),
        )
    }

    pub fn len(&self) -> usize {
        self.x.len()
    }

    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }

    /// Point `i` in f64.
    #[inline]
    pub fn point(&self, i: usize) -> Vector3<f64> {
        Vector3::new(self.x[i] as f64, self.y[i] as f64, self.z[i] as f64)
    }

    /// Checks that every present column has one value per point.
    pub fn check_lengths(&self) -> Result<(), String> {
        let n = self.len();
        let lens = [
            ("y", Some(self.y.len())),
            ("z", Some(self.z.len())),
            ("intensity", self.intensity.as_ref().map(|c| c.len())),
            ("time_s", self.time_s.as_ref().map(|c| c.len())),
            ("alpha_deg", self.alpha_deg.as_ref().map(|c| c.len())),
            (
                "beam_angle_deg",
                self.beam_angle_deg.as_ref().map(|c| c.len()),
            ),
            ("range_m", self.range_m.as_ref().map(|c| c.len())),
            ("scan_index", self.scan_index.as_ref().map(|c| c.len())),
            ("beam_index", self.beam_index.as_ref().map(|c| c.len())),
            ("layer", self.layer.as_ref().map(|c| c.len())),
            ("echo", self.echo.as_ref().map(|c| c.len())),
            ("label", self.label.as_ref().map(|c| c.len())),
            ("plane_id", self.plane_id.as_ref().map(|c| c.len())),
        ];
        for (name, len) in lens {
            if let Some(len) = len {
                if len != n {
                    return Err(format!("column {name} has {len} values for {n} points"));
                }
            }
        }
        Ok(())
    }

    /// The labels, or a column of [`crate::labels::NEVER_CLASSIFIED`] when there are none.
    pub fn labels_or_default(&self) -> Column<u8> {
        match &self.label {
            Some(l) => l.clone(),
            None => vec![crate::labels::NEVER_CLASSIFIED; self.len()].into(),
        }
    }

    /// The same cloud with new labels; every other column is shared.
    pub fn with_labels(&self, label: Vec<u8>) -> Self {
        assert_eq!(label.len(), self.len(), "one label per point");
        PointCloud {
            label: Some(label.into()),
            ..self.clone()
        }
    }

    /// The same cloud with new plane ids; every other column is shared.
    pub fn with_plane_ids(&self, plane_id: Vec<u16>) -> Self {
        assert_eq!(plane_id.len(), self.len(), "one plane id per point");
        PointCloud {
            plane_id: Some(plane_id.into()),
            ..self.clone()
        }
    }

    /// The same attributes with new coordinates in another frame.
    pub fn with_xyz(&self, frame: Frame, x: Vec<f32>, y: Vec<f32>, z: Vec<f32>) -> Self {
        assert!(x.len() == self.len() && y.len() == self.len() && z.len() == self.len());
        PointCloud {
            frame,
            x: x.into(),
            y: y.into(),
            z: z.into(),
            ..self.clone()
        }
    }

    /// The points whose `keep` flag is set, in order. Only present columns are gathered.
    pub fn filter(&self, keep: &[bool]) -> Self {
        assert_eq!(keep.len(), self.len(), "one flag per point");
        let idx: Vec<u32> = keep
            .iter()
            .enumerate()
            .filter(|(_, k)| **k)
            .map(|(i, _)| i as u32)
            .collect();
        self.select(&idx)
    }

    /// The points at `indices` (in that order). Columns are gathered in parallel.
    pub fn select(&self, indices: &[u32]) -> Self {
        let (x, y, z) = (
            gather(&self.x, indices),
            gather(&self.y, indices),
            gather(&self.z, indices),
        );
        self.select_with_xyz(indices, x, y, z)
    }

    /// The points at `indices` with new coordinates `x`, `y`, `z` (one per index): every other
    /// column the cloud has is gathered, the old coordinates are not read.
    pub fn select_with_xyz(
        &self,
        indices: &[u32],
        x: Column<f32>,
        y: Column<f32>,
        z: Column<f32>,
    ) -> Self {
        assert!(x.len() == indices.len() && y.len() == indices.len() && z.len() == indices.len());
        fn gather_opt<T: Copy + Default + Send + Sync>(
            c: &Option<Column<T>>,
            idx: &[u32],
        ) -> Option<Column<T>> {
            c.as_ref().map(|c| gather(c, idx))
        }
        PointCloud {
            frame: self.frame,
            x,
            y,
            z,
            intensity: gather_opt(&self.intensity, indices),
            time_s: gather_opt(&self.time_s, indices),
            alpha_deg: gather_opt(&self.alpha_deg, indices),
            beam_angle_deg: gather_opt(&self.beam_angle_deg, indices),
            range_m: gather_opt(&self.range_m, indices),
            scan_index: gather_opt(&self.scan_index, indices),
            beam_index: gather_opt(&self.beam_index, indices),
            layer: gather_opt(&self.layer, indices),
            echo: gather_opt(&self.echo, indices),
            label: gather_opt(&self.label, indices),
            plane_id: gather_opt(&self.plane_id, indices),
        }
    }

    /// The rows of `parts` one after the other, in `frame` (a cloud built piece by piece, as a
    /// streaming run does). A column that only some parts have is filled with its default
    /// (0) in the others, as a decoder fills it for telegrams without it. One part is shared,
    /// not copied.
    pub fn concat(frame: Frame, parts: &[&PointCloud]) -> PointCloud {
        fn column<T: Copy + Default + Send + Sync>(
            parts: &[&PointCloud],
            get: impl Fn(&PointCloud) -> Option<&Column<T>>,
        ) -> Option<Column<T>> {
            if let [one] = parts {
                return get(one).cloned();
            }
            let pieces: Vec<(usize, Option<&[T]>)> = parts
                .iter()
                .map(|p| (p.len(), get(p).map(|c| &c[..])))
                .collect();
            pieces
                .iter()
                .any(|(_, c)| c.is_some())
                .then(|| concat_columns(&pieces))
        }
        // Every column by name, so that a new column cannot be forgotten here.
        let PointCloud {
            frame: _,
            x: _,
            y: _,
            z: _,
            intensity: _,
            time_s: _,
            alpha_deg: _,
            beam_angle_deg: _,
            range_m: _,
            scan_index: _,
            beam_index: _,
            label: _,
            plane_id: _,
            layer: _,
            echo: _,
        } = PointCloud::from_xyz(frame, vec![], vec![], vec![]);
        let xyz = |get: fn(&PointCloud) -> &Column<f32>| {
            column(parts, |p| Some(get(p))).unwrap_or_else(|| Vec::new().into())
        };
        PointCloud {
            frame,
            x: xyz(|p| &p.x),
            y: xyz(|p| &p.y),
            z: xyz(|p| &p.z),
            intensity: column(parts, |p| p.intensity.as_ref()),
            time_s: column(parts, |p| p.time_s.as_ref()),
            alpha_deg: column(parts, |p| p.alpha_deg.as_ref()),
            beam_angle_deg: column(parts, |p| p.beam_angle_deg.as_ref()),
            range_m: column(parts, |p| p.range_m.as_ref()),
            scan_index: column(parts, |p| p.scan_index.as_ref()),
            beam_index: column(parts, |p| p.beam_index.as_ref()),
            label: column(parts, |p| p.label.as_ref()),
            plane_id: column(parts, |p| p.plane_id.as_ref()),
            layer: column(parts, |p| p.layer.as_ref()),
            echo: column(parts, |p| p.echo.as_ref()),
        }
    }

    /// Axis-aligned bounds (min, max) in f64, `None` for an empty cloud.
    pub fn bounds(&self) -> Option<Bounds> {
        self.bounds_and_finite().map(|(bounds, _)| bounds)
    }

    /// [`bounds`](Self::bounds) over the finite coordinates, and whether every coordinate is
    /// finite, in the same single pass per axis.
    pub fn bounds_and_finite(&self) -> Option<(Bounds, bool)> {
        if self.is_empty() {
            return None;
        }
        let mm = |c: &[f32]| {
            c.par_iter()
                .fold(
                    || (f32::INFINITY, f32::NEG_INFINITY, true),
                    |(lo, hi, finite), &v| (lo.min(v), hi.max(v), finite & v.is_finite()),
                )
                .reduce(
                    || (f32::INFINITY, f32::NEG_INFINITY, true),
                    |a, b| (a.0.min(b.0), a.1.max(b.1), a.2 & b.2),
                )
        };
        let (x, y, z) = (mm(&self.x), mm(&self.y), mm(&self.z));
        Some((
            (
                Vector3::new(x.0 as f64, y.0 as f64, z.0 as f64),
                Vector3::new(x.1 as f64, y.1 as f64, z.1 as f64),
            ),
            x.2 && y.2 && z.2,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounds_say_whether_every_coordinate_is_finite() {
        let cloud = |z: f32| {
            PointCloud::from_xyz(
                Frame::Unknown,
                vec![1.0, -2.0],
                vec![0.5, 3.0],
                vec![z, 4.0],
            )
        };
        let ((lo, hi), finite) = cloud(-1.0).bounds_and_finite().unwrap();
        assert_eq!(
            (lo, hi),
            (Vector3::new(-2.0, 0.5, -1.0), Vector3::new(1.0, 3.0, 4.0))
        );
        assert!(finite);
        for bad in [f32::NAN, f32::INFINITY] {
            assert!(!cloud(bad).bounds_and_finite().unwrap().1, "{bad}");
        }
        // `bounds` skips a NaN.
        assert_eq!(cloud(f32::NAN).bounds().unwrap().0.z, 4.0);
        assert!(PointCloud::from_xyz(Frame::Unknown, vec![], vec![], vec![])
            .bounds_and_finite()
            .is_none());
    }

    #[test]
    fn filter_keeps_order_and_shares_nothing_it_does_not_have() {
        let mut c = PointCloud::from_xyz(
            Frame::World,
            vec![0.0, 1.0, 2.0, 3.0],
            vec![0.0; 4],
            vec![0.0; 4],
        );
        c.intensity = Some(vec![10, 11, 12, 13].into());
        let f = c.filter(&[false, true, false, true]);
        assert_eq!(&*f.x, &[1.0, 3.0]);
        assert_eq!(f.intensity.as_deref(), Some(&[11u16, 13][..]));
        assert!(f.time_s.is_none());
        assert!(f.check_lengths().is_ok());
    }

    #[test]
    fn with_labels_shares_coordinates() {
        let c = PointCloud::from_xyz(Frame::World, vec![1.0; 3], vec![2.0; 3], vec![3.0; 3]);
        let l = c.with_labels(vec![2, 2, 7]);
        assert!(Arc::ptr_eq(&c.x, &l.x));
        assert_eq!(l.label.as_deref(), Some(&[2u8, 2, 7][..]));
    }
}
