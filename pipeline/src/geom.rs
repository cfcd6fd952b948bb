//! Shared f64 geometry: plane models and fits, plane intersections, rigid transforms.
//! Stages that fit planes (RANSAC, calibration, bed corners) use these so every plane in a
//! report means the same thing.

use nalgebra::{Matrix3, Matrix4, SymmetricEigen, Vector3};
use serde::{Deserialize, Serialize};

use crate::cloud::{Frame, PointCloud};

/// A plane `normal . p = offset` with `|normal| = 1`, and how well it fits its points.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlaneModel {
    /// Unit normal.
    pub normal: Vector3<f64>,
    /// Signed distance of the plane from the origin along `normal` (metres).
    pub offset: f64,
    /// Points within the inlier threshold.
    pub inliers: usize,
    /// Root mean square of the inliers' distances to the plane (metres).
    pub rms_m: f64,
    /// Mean of the inliers.
    pub centroid: Vector3<f64>,
    /// Extent of the inliers in the plane: (min, max) along two in-plane axes `axes`.
    pub extent_m: [f64; 2],
    /// The two in-plane axes the extent is measured along (largest spread first).
    pub axes: [Vector3<f64>; 2],
}

impl PlaneModel {
    /// Signed distance of `p` from the plane.
    #[inline]
    pub fn distance(&self, p: &Vector3<f64>) -> f64 {
        self.normal.dot(p) - self.offset
    }
}

/// Planes found in one cloud, in the order they were extracted. Point `plane_id` k refers to
/// `planes[k - 1]`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PlaneSet {
    pub frame: Frame,
    pub planes: Vec<PlaneModel>,
}

/// Least-squares (total least squares) plane of a set of points: centred, in f64, normal =
/// eigenvector of the smallest covariance eigenvalue.
#[derive(Clone, Debug)]
pub struct PlaneFit {
    pub normal: Vector3<f64>,
    pub offset: f64,
    pub centroid: Vector3<f64>,
    /// Covariance eigenvalues, ascending (variance along normal first).
    pub eigenvalues: [f64; 3],
    /// Eigenvectors matching `eigenvalues`.
    pub eigenvectors: [Vector3<f64>; 3],
    pub count: usize,
}

impl PlaneFit {
    /// RMS distance of the fitted points = sqrt(smallest eigenvalue).
    pub fn rms(&self) -> f64 {
        self.eigenvalues[0].max(0.0).sqrt()
    }
}

/// Fits a plane to `points`. Returns `None` for fewer than 3 points or a degenerate (linear)
/// set. Two passes (mean, then centred covariance) keep it exact far from the origin.
pub fn fit_plane<I>(points: I) -> Option<PlaneFit>
where
    I: IntoIterator<Item = Vector3<f64>> + Clone,
{
    let mut n = 0usize;
    let mut sum = Vector3::zeros();
    for p in points.clone() {
        sum += p;
        n += 1;
    }
    if n < 3 {
        return None;
    }
    let centroid = sum / n as f64;
    let mut cov = Matrix3::zeros();
    for p in points {
        let d = p - centroid;
        cov += d * d.transpose();
    }
    fit_from_moments(centroid, cov / n as f64, n)
}

/// Plane from a centroid and a (population) covariance matrix.
pub fn fit_from_moments(
    centroid: Vector3<f64>,
    cov: Matrix3<f64>,
    count: usize,
) -> Option<PlaneFit> {
    let eig = SymmetricEigen::new(cov);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let vals = order.map(|i| eig.eigenvalues[i]);
    let vecs = order.map(|i| eig.eigenvectors.column(i).into_owned());
    // A line or a point: the two smallest eigenvalues vanish and the normal is arbitrary.
    if vals[1].is_nan() || vals[1] <= 1e-18 {
        return None;
    }
    let normal = vecs[0].normalize();
    Some(PlaneFit {
        normal,
        offset: normal.dot(&centroid),
        centroid,
        eigenvalues: vals,
        eigenvectors: vecs,
        count,
    })
}

/// Fits a plane to the points of `cloud` at `indices`.
pub fn fit_plane_indices(cloud: &PointCloud, indices: &[u32]) -> Option<PlaneFit> {
    fit_plane(indices.iter().map(|&i| cloud.point(i as usize)))
}

/// The point common to three planes `n_i . p = d_i`, or `None` when the normals are close to
/// linearly dependent (|det| < `min_abs_det`). `det` of three unit normals is the volume of
/// their parallelepiped: 1 for perpendicular planes, 0 when two are parallel.
pub fn intersect_three_planes(
    normals: [Vector3<f64>; 3],
    offsets: [f64; 3],
    min_abs_det: f64,
) -> Option<Vector3<f64>> {
    let m = Matrix3::from_rows(&[
        normals[0].transpose(),
        normals[1].transpose(),
        normals[2].transpose(),
    ]);
    let det = m.determinant();
    if !det.is_finite() || det.abs() < min_abs_det {
        return None;
    }
    m.try_inverse()
        .map(|inv| inv * Vector3::new(offsets[0], offsets[1], offsets[2]))
}

/// Checks that `m` is a rigid motion: orthonormal rotation (max |R^T R - I| <= tol),
/// determinant +1 (within tol), last row (0, 0, 0, 1). Returns a description of the first
/// violation.
pub fn check_rigid(m: &Matrix4<f64>, tol: f64) -> Result<(), String> {
    if m.iter().any(|v| !v.is_finite()) {
        return Err("the matrix has a non-finite element".into());
    }
    let last = m.row(3);
    if (last[0].abs() > tol)
        || (last[1].abs() > tol)
        || (last[2].abs() > tol)
        || ((last[3] - 1.0).abs() > tol)
    {
        return Err(format!(
            "the last row is [{:.6}, {:.6}, {:.6}, {:.6}], not [0, 0, 0, 1]",
            last[0], last[1], last[2], last[3]
        ));
    }
    let r = m.fixed_view::<3, 3>(0, 0).into_owned();
    let err = (r.transpose() * r - Matrix3::identity()).abs().max();
    if err > tol {
        return Err(format!("the rotation part is not orthonormal (max |R^T R - I| = {err:.2e}, tolerance {tol:.0e})"));
    }
    let det = r.determinant();
    if (det - 1.0).abs() > tol {
        return Err(format!(
            "the rotation part has determinant {det:.6}, not +1 (a reflection?)"
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fit_recovers_a_tilted_plane_far_from_origin() {
        let n = Vector3::new(0.1, -0.2, 1.0).normalize();
        let (u, v) = (
            n.cross(&Vector3::x()).normalize(),
            n.cross(&n.cross(&Vector3::x())).normalize(),
        );
        let origin = Vector3::new(1000.0, -2000.0, 50.0);
        let pts: Vec<_> = (0..100)
            .map(|i| origin + u * (i % 10) as f64 + v * (i / 10) as f64)
            .collect();
        let fit = fit_plane(pts.iter().copied()).unwrap();
        assert!((fit.normal.dot(&n).abs() - 1.0).abs() < 1e-12);
        assert!((fit.offset.abs() - n.dot(&origin).abs()).abs() < 1e-9);
        assert!(fit.rms() < 1e-6);
    }

    #[test]
    fn degenerate_sets_have_no_plane() {
        let line: Vec<_> = (0..10).map(|i| Vector3::new(i as f64, 0.0, 0.0)).collect();
        assert!(fit_plane(line.iter().copied()).is_none());
        assert!(fit_plane([Vector3::zeros(); 2].iter().copied()).is_none());
    }

    #[test]
    fn three_plane_intersection_and_parallel_refusal() {
        let p = intersect_three_planes(
            [Vector3::x(), Vector3::y(), Vector3::z()],
            [1.0, 2.0, 3.0],
            0.1,
        )
        .unwrap();
        assert!((p - Vector3::new(1.0, 2.0, 3.0)).norm() < 1e-12);
        let nearly = Vector3::new(1.0, 1e-4, 0.0).normalize();
        assert!(
            intersect_three_planes([Vector3::x(), nearly, Vector3::z()], [0.0; 3], 0.01).is_none()
        );
    }

    #[test]
    fn rigid_check_refuses_reflections_and_scales() {
        assert!(check_rigid(&Matrix4::identity(), 1e-6).is_ok());
        let mut m = Matrix4::identity();
        m[(0, 0)] = -1.0;
        assert!(check_rigid(&m, 1e-6).unwrap_err().contains("determinant"));
        let mut s = Matrix4::identity();
        s[(1, 1)] = 1.1;
        assert!(check_rigid(&s, 1e-6).unwrap_err().contains("orthonormal"));
    }
}
