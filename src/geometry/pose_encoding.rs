//! VGGT's 9-d camera pose encoding `absT_quaR_FoV` and its conversions.
//!
//! Layout: `[tx, ty, tz, qx, qy, qz, qw, fov_h, fov_w]`, the quaternion scalar-last. The pose is
//! camera-from-world in OpenCV axes (x right, y down, z forward): `X_cam = R * X_world + t`.
//! Intrinsics use the principal point at the image centre and no skew, for the **model input**
//! image size. The formulas follow upstream `vggt/utils/pose_enc.py` and `rotation.py` exactly
//! (quaternion -> matrix with `s = 2/|q|^2`, matrix -> quaternion by the best-conditioned
//! candidate, standardised to `w >= 0`). This is the one implementation the whole crate uses.

use nalgebra::{Isometry3, Matrix3, Rotation3, UnitQuaternion, Vector3, Vector4};

/// A 9-d pose encoding `[t(3), q_xyzw(4), fov_h, fov_w]`.
pub type PoseEncoding = [f64; 9];

/// Rotation matrix of a (not necessarily unit) quaternion in XYZW order.
pub fn quat_to_rotation(q: &Vector4<f64>) -> Matrix3<f64> {
    let (i, j, k, r) = (q[0], q[1], q[2], q[3]);
    let two_s = 2.0 / q.norm_squared();
    Matrix3::new(
        1.0 - two_s * (j * j + k * k),
        two_s * (i * j - k * r),
        two_s * (i * k + j * r),
        two_s * (i * j + k * r),
        1.0 - two_s * (i * i + k * k),
        two_s * (j * k - i * r),
        two_s * (i * k - j * r),
        two_s * (j * k + i * r),
        1.0 - two_s * (i * i + j * j),
    )
}

/// Unit quaternion (XYZW, `w >= 0`) of a rotation matrix, by PyTorch3D's best-conditioned
/// candidate method (numerically stable for every rotation, including 180-degree ones).
pub fn rotation_to_quat(m: &Matrix3<f64>) -> Vector4<f64> {
    let (m00, m01, m02) = (m[(0, 0)], m[(0, 1)], m[(0, 2)]);
    let (m10, m11, m12) = (m[(1, 0)], m[(1, 1)], m[(1, 2)]);
    let (m20, m21, m22) = (m[(2, 0)], m[(2, 1)], m[(2, 2)]);
    let sqrt_pos = |x: f64| if x > 0.0 { x.sqrt() } else { 0.0 };
    let q_abs = [
        sqrt_pos(1.0 + m00 + m11 + m22),
        sqrt_pos(1.0 + m00 - m11 - m22),
        sqrt_pos(1.0 - m00 + m11 - m22),
        sqrt_pos(1.0 - m00 - m11 + m22),
    ];
    // Candidates in (r, i, j, k) order, one per row.
    let candidates = [
        [q_abs[0] * q_abs[0], m21 - m12, m02 - m20, m10 - m01],
        [m21 - m12, q_abs[1] * q_abs[1], m10 + m01, m02 + m20],
        [m02 - m20, m10 + m01, q_abs[2] * q_abs[2], m12 + m21],
        [m10 - m01, m20 + m02, m21 + m12, q_abs[3] * q_abs[3]],
    ];
    // First index of the maximum, like torch.argmax.
    let mut best = 0;
    for (idx, v) in q_abs.iter().enumerate() {
        if *v > q_abs[best] {
            best = idx;
        }
    }
    let denom = 2.0 * q_abs[best].max(0.1);
    let rijk = candidates[best].map(|c| c / denom);
    let q = Vector4::new(rijk[1], rijk[2], rijk[3], rijk[0]);
    if q[3] < 0.0 {
        -q
    } else {
        q
    }
}

/// Extrinsic (camera-from-world) and intrinsics of an encoding, for an image of
/// `height` x `width` pixels: `fy = (H/2)/tan(fov_h/2)`, `fx = (W/2)/tan(fov_w/2)`,
/// principal point `(W/2, H/2)`.
pub fn pose_encoding_to_extri_intri(
    enc: &PoseEncoding,
    height: usize,
    width: usize,
) -> (Isometry3<f64>, Matrix3<f64>) {
    // Upstream's matrix formula (`s = 2/|q|^2`) is an exact rotation for any non-zero q, so
    // storing it as a unit quaternion loses nothing beyond rounding.
    let rot = quat_to_rotation(&Vector4::new(enc[3], enc[4], enc[5], enc[6]));
    let t = Vector3::new(enc[0], enc[1], enc[2]);
    let ext = Isometry3::from_parts(
        t.into(),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rot)),
    );
    let (h, w) = (height as f64, width as f64);
    let fy = (h / 2.0) / (enc[7] / 2.0).tan();
    let fx = (w / 2.0) / (enc[8] / 2.0).tan();
    let intr = Matrix3::new(fx, 0.0, w / 2.0, 0.0, fy, h / 2.0, 0.0, 0.0, 1.0);
    (ext, intr)
}

/// The encoding of a camera: `fov_h = 2 atan((H/2)/fy)`, `fov_w = 2 atan((W/2)/fx)`.
/// The principal point and skew are not encoded (VGGT assumes the image centre).
pub fn extri_intri_to_pose_encoding(
    ext: &Isometry3<f64>,
    intr: &Matrix3<f64>,
    height: usize,
    width: usize,
) -> PoseEncoding {
    // Through the matrix so the quaternion is upstream's candidate choice and sign.
    let q = rotation_to_quat(ext.rotation.to_rotation_matrix().matrix());
    let t = ext.translation.vector;
    let (h, w) = (height as f64, width as f64);
    let fov_h = 2.0 * ((h / 2.0) / intr[(1, 1)]).atan();
    let fov_w = 2.0 * ((w / 2.0) / intr[(0, 0)]).atan();
    [t.x, t.y, t.z, q[0], q[1], q[2], q[3], fov_h, fov_w]
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Unit};

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn identity_quaternion_gives_identity_rotation() {
        let r = quat_to_rotation(&Vector4::new(0.0, 0.0, 0.0, 1.0));
        assert!((r - Matrix3::identity()).norm() < 1e-12);
        // Not unit: s = 2/|q|^2 makes the scale irrelevant.
        let r2 = quat_to_rotation(&Vector4::new(0.0, 0.0, 0.0, 3.0));
        assert!((r2 - Matrix3::identity()).norm() < 1e-12);
    }

    #[test]
    fn quaternion_matches_nalgebra_rotation() {
        let axis = Unit::new_normalize(Vector3::new(0.3, -1.0, 0.5));
        let rot = Rotation3::from_axis_angle(&axis, 0.7);
        let q = rotation_to_quat(rot.matrix());
        let nq = nalgebra::UnitQuaternion::from_rotation_matrix(&rot);
        // nalgebra stores (i, j, k, w)
        let sign = if nq.w < 0.0 { -1.0 } else { 1.0 };
        assert!(close(q[0], sign * nq.i, 1e-12));
        assert!(close(q[1], sign * nq.j, 1e-12));
        assert!(close(q[2], sign * nq.k, 1e-12));
        assert!(close(q[3], sign * nq.w, 1e-12));
        assert!(q[3] >= 0.0);
    }

    #[test]
    fn round_trip_many_rotations_including_half_turns() {
        let axes = [
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(0.0, 1.0, 0.0),
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(1.0, 2.0, -3.0),
        ];
        for axis in axes {
            for angle in [0.0, 0.1, 1.0, 2.5, std::f64::consts::PI, -2.0] {
                let rot = Rotation3::from_axis_angle(&Unit::new_normalize(axis), angle);
                let ext = Isometry3::from_parts(
                    Vector3::new(0.5, -1.5, 2.0).into(),
                    nalgebra::UnitQuaternion::from_rotation_matrix(&rot),
                );
                let intr = Matrix3::new(300.0, 0.0, 259.0, 0.0, 280.0, 182.0, 0.0, 0.0, 1.0);
                let enc = extri_intri_to_pose_encoding(&ext, &intr, 364, 518);
                let (ext2, intr2) = pose_encoding_to_extri_intri(&enc, 364, 518);
                let diff = ext.to_homogeneous() - ext2.to_homogeneous();
                assert!(diff.norm() < 1e-9, "angle {angle} axis {axis:?}");
                assert!(close(intr2[(0, 0)], 300.0, 1e-9));
                assert!(close(intr2[(1, 1)], 280.0, 1e-9));
                assert!(close(intr2[(0, 2)], 259.0, 1e-12));
                assert!(close(intr2[(1, 2)], 182.0, 1e-12));
            }
        }
    }

    #[test]
    fn fov_formula_is_upstreams() {
        // A 90-degree horizontal FoV on a 100-pixel-wide image means fx = 50.
        let enc = [
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            1.0,
            1.0,
            std::f64::consts::FRAC_PI_2,
        ];
        let (_, k) = pose_encoding_to_extri_intri(&enc, 80, 100);
        assert!(close(k[(0, 0)], 50.0, 1e-9));
        assert!(close(k[(1, 1)], 40.0 / 0.5f64.tan(), 1e-9));
    }
}
