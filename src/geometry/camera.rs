//! Pinhole camera maths: projection, depth unprojection and changes of reference frame.

use super::GeometryError;
use nalgebra::{Isometry3, Matrix3, Point3, Vector3};

/// Depths at or below this are invalid (upstream `unproject_depth_map_to_point_map`: `d > 1e-8`).
pub const DEPTH_EPS: f32 = 1e-8;

/// `X_cam = R X_w + t` of a camera-from-world pose.
pub fn cam_from_world(ext: &Isometry3<f64>, p: &Vector3<f64>) -> Vector3<f64> {
    (ext * Point3::from(*p)).coords
}

/// `X_w = R^T (X_cam - t)` of a camera-from-world pose.
pub fn world_from_cam(ext: &Isometry3<f64>, p: &Vector3<f64>) -> Vector3<f64> {
    ext.inverse_transform_point(&Point3::from(*p)).coords
}

/// `[R^T | -R^T t]`: world-from-camera of a camera-from-world extrinsic (and vice versa).
pub fn invert_extrinsic(ext: &Isometry3<f64>) -> Isometry3<f64> {
    ext.inverse()
}

/// Extrinsics re-expressed with frame 0's camera as the world: `E_i E_0^{-1}`, so the first
/// becomes the identity. This is the frame every model output lives in.
pub fn relative_to_first(exts: &[Isometry3<f64>]) -> Vec<Isometry3<f64>> {
    let Some(first) = exts.first() else {
        return Vec::new();
    };
    let first_inv = first.inverse();
    exts.iter().map(|e| e * first_inv).collect()
}

/// Pixel `(u, v)` and camera depth `z` of a world point; `None` behind the camera (`z <= 0`).
/// No image-bounds check: callers decide what "in view" means.
pub fn project(
    intr: &Matrix3<f64>,
    ext: &Isometry3<f64>,
    p: &Vector3<f64>,
) -> Option<(f64, f64, f64)> {
    let c = cam_from_world(ext, p);
    if c.z <= 0.0 {
        return None;
    }
    let u = intr[(0, 0)] * c.x / c.z + intr[(0, 1)] * c.y / c.z + intr[(0, 2)];
    let v = intr[(1, 1)] * c.y / c.z + intr[(1, 2)];
    Some((u, v, c.z))
}

/// World points of a depth map, row-major `[H*W]`, and which of them are valid (`d > 1e-8`).
#[derive(Debug, Clone)]
pub struct Unprojected {
    pub points: Vec<[f32; 3]>,
    pub valid: Vec<bool>,
}

/// Upstream's `depth_to_world_coords_points`: `u` = column, `v` = row (no +0.5),
/// `x = (u - cx) d / fx`, `y = (v - cy) d / fy`, `z = d`, then `X_w = R^T (X_cam - t)`.
/// Invalid pixels still get a point (as upstream) but are marked invalid.
pub fn unproject_depth(
    depth: &[f32],
    height: usize,
    width: usize,
    ext: &Isometry3<f64>,
    intr: &Matrix3<f64>,
) -> Result<Unprojected, GeometryError> {
    if depth.len() != height * width {
        return Err(GeometryError::Length {
            what: "depth",
            got: depth.len(),
            expected: height * width,
        });
    }
    if intr[(0, 1)] != 0.0 {
        return Err(GeometryError::Intrinsics("skew must be 0"));
    }
    let (fx, fy, cx, cy) = (intr[(0, 0)], intr[(1, 1)], intr[(0, 2)], intr[(1, 2)]);
    if fx == 0.0 || fy == 0.0 {
        return Err(GeometryError::Intrinsics("zero focal length"));
    }
    let mut points = Vec::with_capacity(depth.len());
    let mut valid = Vec::with_capacity(depth.len());
    for v in 0..height {
        for u in 0..width {
            let d = depth[v * width + u];
            let dd = d as f64;
            let cam = Vector3::new((u as f64 - cx) * dd / fx, (v as f64 - cy) * dd / fy, dd);
            let w = world_from_cam(ext, &cam);
            points.push([w.x as f32, w.y as f32, w.z as f32]);
            valid.push(d > DEPTH_EPS);
        }
    }
    Ok(Unprojected { points, valid })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Unit, UnitQuaternion};

    fn pose(angle: f64, t: [f64; 3]) -> Isometry3<f64> {
        let rot =
            Rotation3::from_axis_angle(&Unit::new_normalize(Vector3::new(0.2, 1.0, -0.4)), angle);
        Isometry3::from_parts(
            Vector3::from(t).into(),
            UnitQuaternion::from_rotation_matrix(&rot),
        )
    }

    #[test]
    fn unprojection_uses_column_row_without_half_pixel() {
        // Identity pose, fx = fy = 10, c = (2, 1): pixel (u=3, v=1) at depth 2 -> x = 0.2, y = 0.
        let k = Matrix3::new(10.0, 0.0, 2.0, 0.0, 10.0, 1.0, 0.0, 0.0, 1.0);
        let mut depth = vec![0.0f32; 3 * 4];
        depth[4 + 3] = 2.0;
        let out = unproject_depth(&depth, 3, 4, &pose(0.0, [0.0; 3]), &k).unwrap();
        let p = out.points[4 + 3];
        assert!((p[0] - 0.2).abs() < 1e-6 && p[1].abs() < 1e-6 && (p[2] - 2.0).abs() < 1e-6);
        assert!(out.valid[4 + 3]);
        assert_eq!(out.valid.iter().filter(|v| **v).count(), 1);
    }

    #[test]
    fn depth_validity_threshold_is_strict() {
        let k = Matrix3::new(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0);
        let depth = [1e-8f32, 1.1e-8, 0.0, -1.0];
        let out = unproject_depth(&depth, 1, 4, &pose(0.0, [0.0; 3]), &k).unwrap();
        assert_eq!(out.valid, vec![false, true, false, false]);
    }

    #[test]
    fn unprojection_inverts_projection_under_a_pose() {
        let e = pose(0.8, [0.3, -0.2, 1.5]);
        let k = Matrix3::new(100.0, 0.0, 32.0, 0.0, 90.0, 64.0, 0.0, 0.0, 1.0);
        let p = Vector3::new(0.4, -0.3, 2.0);
        let (u, v, z) = project(&k, &e, &p).unwrap();
        assert!(u > 0.0 && v > 0.0, "{u} {v}");
        // Place that depth at the exact pixel by shifting the principal point.
        let (ui, vi) = (u.floor(), v.floor());
        let mut k2 = k;
        k2[(0, 2)] -= u - ui;
        k2[(1, 2)] -= v - vi;
        let (w, h) = (ui as usize + 1, vi as usize + 1);
        let mut depth = vec![0.0f32; w * h];
        depth[vi as usize * w + ui as usize] = z as f32;
        let out = unproject_depth(&depth, h, w, &e, &k2).unwrap();
        let q = out.points[vi as usize * w + ui as usize];
        assert!((Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64) - p).norm() < 1e-5);
    }

    #[test]
    fn bad_shapes_and_skew_are_errors() {
        let k = Matrix3::identity();
        assert!(matches!(
            unproject_depth(&[1.0; 5], 2, 3, &pose(0.0, [0.0; 3]), &k),
            Err(GeometryError::Length { .. })
        ));
        let mut skew = k;
        skew[(0, 1)] = 0.5;
        assert!(unproject_depth(&[1.0; 6], 2, 3, &pose(0.0, [0.0; 3]), &skew).is_err());
    }

    #[test]
    fn relative_to_first_makes_frame0_identity_and_keeps_relative_motion() {
        let e0 = pose(0.5, [1.0, 2.0, 3.0]);
        let e1 = pose(-0.3, [0.0, 1.0, -1.0]);
        let rel = relative_to_first(&[e0, e1]);
        let id = nalgebra::Matrix4::identity();
        assert!((rel[0].to_homogeneous() - id).norm() < 1e-12);
        // A world point seen by camera 1 must land at the same camera-1 coordinates when first
        // moved into camera-0 coordinates and then through the relative pose.
        let p = Vector3::new(0.3, 0.1, 4.0);
        let direct = cam_from_world(&e1, &p);
        let via = cam_from_world(&rel[1], &cam_from_world(&e0, &p));
        assert!((direct - via).norm() < 1e-12);
        let back = world_from_cam(&invert_extrinsic(&e1), &p);
        assert!((back - cam_from_world(&e1, &p)).norm() < 1e-12);
    }
}
