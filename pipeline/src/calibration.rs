//! The calibration file: what the calibration pipeline writes and every truck pipeline reads.
//! Matrices are named by direction (frames.md): `world_from_rotation` maps R to W
//! (`p_W = world_from_rotation * p_R`), `rotation_from_world` is its inverse. Metres.

use std::path::Path;

use nalgebra::{Matrix4, Vector3};
use serde::{Deserialize, Serialize};

use crate::atomic::write_bytes_atomic;
use crate::error::StageError;

/// A 4x4 matrix as four rows, the way it reads in YAML.
pub type Rows4 = [[f64; 4]; 4];

pub fn to_rows(m: &Matrix4<f64>) -> Rows4 {
    let mut r = [[0.0; 4]; 4];
    for (i, row) in r.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = m[(i, j)];
        }
    }
    r
}

pub fn from_rows(r: &Rows4) -> Matrix4<f64> {
    Matrix4::from_fn(|i, j| r[i][j])
}

/// Calibration result. `diagnostics` holds the calibration stage's report (planes, special
/// points, uncertainties); consumers only need the matrices and the range offset.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    /// Format version of this file.
    #[serde(default = "one")]
    pub version: u32,
    /// p_W = world_from_rotation * p_R (metres).
    pub world_from_rotation: Rows4,
    /// p_R = rotation_from_world * p_W (metres); the paper's printed T is this matrix.
    pub rotation_from_world: Rows4,
    /// Systematic range error of the scanner, metres: measured range = true range + offset.
    /// The deskew stage subtracts it from every range.
    #[serde(default)]
    pub range_offset_m: f64,
    /// 1-sigma of `range_offset_m`, metres (0 when it was not estimated).
    #[serde(default)]
    pub range_offset_sigma_m: f64,
    /// The part of the range error linear in the SICK beam angle theta, metres per degree:
    /// measured = true + range_offset_m + this * (theta - 90 deg). 0 unless the calibration
    /// estimated it; the deskew stage subtracts it with the offset.
    #[serde(default)]
    pub range_offset_slope_m_per_deg: f64,
    /// Free-form report of the calibration (see the calibrate_321 stage docs).
    #[serde(default)]
    pub diagnostics: serde_json::Value,
}

fn one() -> u32 {
    1
}

impl Calibration {
    /// A calibration from `world_from_rotation` alone (inverse computed, no range offset).
    ///
    /// `m` is meant to be a rigid motion; its inverse is the rigid one (R^T, -R^T t), so a
    /// matrix that is not rigid gives a calibration that fails [`Calibration::check`]:
    /// `save` refuses to write it and `load` to read it, rather than a silent stand-in.
    pub fn from_world_from_rotation(m: Matrix4<f64>) -> Self {
        let rotation_t = m.fixed_view::<3, 3>(0, 0).transpose();
        let translation = m.fixed_view::<3, 1>(0, 3).into_owned();
        let mut inv = Matrix4::identity();
        inv.fixed_view_mut::<3, 3>(0, 0).copy_from(&rotation_t);
        inv.fixed_view_mut::<3, 1>(0, 3)
            .copy_from(&(-(rotation_t * translation)));
        Calibration {
            version: 1,
            world_from_rotation: to_rows(&m),
            rotation_from_world: to_rows(&inv),
            range_offset_m: 0.0,
            range_offset_sigma_m: 0.0,
            range_offset_slope_m_per_deg: 0.0,
            diagnostics: serde_json::Value::Null,
        }
    }

    pub fn world_from_rotation(&self) -> Matrix4<f64> {
        from_rows(&self.world_from_rotation)
    }

    pub fn rotation_from_world(&self) -> Matrix4<f64> {
        from_rows(&self.rotation_from_world)
    }

    /// The origin o2 of W written in R.
    pub fn origin_in_rotation(&self) -> Vector3<f64> {
        self.rotation_from_world()
            .fixed_view::<3, 1>(0, 3)
            .into_owned()
    }

    /// Reads a calibration file (YAML or JSON), checks that both matrices are rigid motions
    /// and inverse to each other.
    pub fn load(path: &Path) -> Result<Self, StageError> {
        let bytes =
            crate::input::read_limited(path, "calibration file", crate::yaml::MAX_DOCUMENT_BYTES)?;
        let text = String::from_utf8(bytes)
            .map_err(|_| StageError::file(path, "not a calibration file: not UTF-8 text"))?;
        let cal: Calibration = serde_yaml_ng::from_str(&text)
            .map_err(|e| StageError::file(path, format!("not a calibration file: {e}")))?;
        cal.check().map_err(|m| StageError::file(path, m))?;
        Ok(cal)
    }

    /// Loads a calibration file a stage names in its options, at build time. Under
    /// `bedscan validate` (and `graph`; a stage passes its `BuildContext::validate_only`) a
    /// file that does not exist yet is accepted (`None`): the calibration pipeline writes it
    /// later. A file that exists is always checked.
    pub fn load_for_build(path: &Path, validate_only: bool) -> Result<Option<Self>, StageError> {
        if validate_only && !path.exists() {
            return Ok(None);
        }
        Self::load(path).map(Some)
    }

    /// Checks the matrices (rigid, mutually inverse) and the offset (finite).
    pub fn check(&self) -> Result<(), String> {
        let w = self.world_from_rotation();
        crate::geom::check_rigid(&w, 1e-6).map_err(|e| format!("world_from_rotation: {e}"))?;
        let r = self.rotation_from_world();
        crate::geom::check_rigid(&r, 1e-6).map_err(|e| format!("rotation_from_world: {e}"))?;
        let err = (w * r - Matrix4::identity()).abs().max();
        if err > 1e-6 {
            return Err(format!(
                "world_from_rotation and rotation_from_world are not inverse (max error {err:.2e})"
            ));
        }
        if !self.range_offset_m.is_finite() || self.range_offset_m.abs() > 1.0 {
            return Err(format!(
                "range_offset_m = {} is not a plausible range offset (|b| <= 1 m)",
                self.range_offset_m
            ));
        }
        // 10 mm per degree would be metres across the fan: not a range error model.
        let slope = self.range_offset_slope_m_per_deg;
        if !slope.is_finite() || slope.abs() > 0.01 {
            return Err(format!(
                "range_offset_slope_m_per_deg = {slope} is not a plausible range error slope (|s| <= 0.01 m/deg)"
            ));
        }
        Ok(())
    }

    /// Writes the calibration as YAML, atomically. A calibration that fails
    /// [`Calibration::check`] is refused, so no file is written that `load` would reject.
    pub fn save(&self, path: &Path) -> Result<(), StageError> {
        write_bytes_atomic(path, self.to_yaml(path)?.as_bytes())
    }

    /// Stages the calibration file into a run's outputs (committed with the run's other
    /// files); refused like [`Calibration::save`] when it fails [`Calibration::check`].
    pub fn stage(
        &self,
        path: &Path,
        outputs: &crate::atomic::StagedOutputs,
    ) -> Result<(), StageError> {
        outputs.write_bytes(path, self.to_yaml(path)?.as_bytes())
    }

    /// The file's text: a comment line, then the YAML; an error for a calibration that
    /// fails [`Calibration::check`], so no file is written that `load` would reject.
    fn to_yaml(&self, path: &Path) -> Result<String, StageError> {
        self.check().map_err(|m| {
            StageError::file(
                path,
                format!("refusing to write an invalid calibration: {m}"),
            )
        })?;
        let text = serde_yaml_ng::to_string(self).map_err(|e| StageError::file(path, e))?;
        Ok(format!(
            "# bedscan calibration: p_W = world_from_rotation * p_R, metres\n{text}"
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_file_is_accepted_only_under_validate() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("later.yaml");
        assert!(Calibration::load_for_build(&missing, true)
            .unwrap()
            .is_none());
        let e = Calibration::load_for_build(&missing, false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("later.yaml"), "{e}");
        // An existing but broken file is refused even under validate.
        std::fs::write(&missing, "world_from_rotation: 3\n").unwrap();
        assert!(Calibration::load_for_build(&missing, true).is_err());
    }

    #[test]
    fn round_trip_and_refuses_non_rigid() {
        let m = Matrix4::new_rotation(Vector3::new(0.0, 0.0, 0.3))
            * Matrix4::new_translation(&Vector3::new(1.0, 2.0, 3.0));
        let cal = Calibration::from_world_from_rotation(m);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("cal.yaml");
        cal.save(&p).unwrap();
        let back = Calibration::load(&p).unwrap();
        assert!((back.world_from_rotation() - m).abs().max() < 1e-12);
        let mut bad = cal.clone();
        bad.world_from_rotation[0][0] = 2.0;
        let e = bad.save(&p).unwrap_err().to_string();
        assert!(
            e.contains("refusing") && e.contains("world_from_rotation"),
            "{e}"
        );
        // The good file is still there: a refused save does not touch it.
        assert!(
            (Calibration::load(&p).unwrap().world_from_rotation() - m)
                .abs()
                .max()
                < 1e-12
        );
        // A hand-edited file that is not rigid is refused on load, naming the matrix and file.
        let text = std::fs::read_to_string(&p)
            .unwrap()
            .replacen("- 1.0", "- 2.0", 1);
        std::fs::write(&p, text).unwrap();
        let e = Calibration::load(&p).unwrap_err().to_string();
        assert!(
            e.contains("cal.yaml") && e.contains("world_from_rotation: the rotation part"),
            "{e}"
        );
    }

    #[test]
    fn a_singular_matrix_is_not_replaced_by_the_identity() {
        let mut m = Matrix4::identity();
        m[(2, 2)] = 0.0; // singular: flattens z
        let cal = Calibration::from_world_from_rotation(m);
        let e = cal.check().unwrap_err();
        assert!(e.contains("world_from_rotation"), "{e}");
        assert!(cal.rotation_from_world() != Matrix4::identity());
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("cal.yaml");
        assert!(cal.save(&p).is_err());
        assert!(!p.exists(), "a refused calibration left a file");
    }
}
