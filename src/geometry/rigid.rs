//! Rigid transforms. Poses are nalgebra's `Isometry3<f64>` throughout the predictions, the
//! pipeline and the evaluation; a `[R | t]` matrix (a model tensor, a dataset's 4x4 or 3x4
//! array) is converted here, at the boundary where it is read.

use nalgebra::{Isometry3, Matrix3, Matrix3x4, Rotation3, Translation3, UnitQuaternion, Vector3};

/// The isometry of a `[R | t]` matrix. A predicted or stored R is only approximately
/// orthonormal, so it is projected onto the nearest rotation. Non-finite input gives a
/// non-finite translation, which [`is_finite`] reports, instead of a silently wrong pose.
pub fn isometry_from_matrix(m: &Matrix3x4<f64>) -> Isometry3<f64> {
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    let t: Vector3<f64> = m.column(3).into_owned();
    if !m.iter().all(|v| v.is_finite()) {
        return Isometry3::from_parts(
            Translation3::new(f64::NAN, f64::NAN, f64::NAN),
            UnitQuaternion::identity(),
        );
    }
    Isometry3::from_parts(
        t.into(),
        UnitQuaternion::from_rotation_matrix(&nearest_rotation(&r)),
    )
}

/// The rotation nearest to `r` in the Frobenius norm (the polar factor `U Vᵀ` of its SVD, with
/// the sign that keeps it proper); `r` itself, to rounding, when it is a rotation.
fn nearest_rotation(r: &Matrix3<f64>) -> Rotation3<f64> {
    let svd = r.svd(true, true);
    let (Some(mut u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Rotation3::identity();
    };
    if (u * v_t).determinant() < 0.0 {
        u.column_mut(2).neg_mut();
    }
    Rotation3::from_matrix_unchecked(u * v_t)
}

/// The isometry of 12 row-major values `[R | t]` (one frame of a model's extrinsics tensor).
pub fn isometry_from_rows(rows: &[f64; 12]) -> Isometry3<f64> {
    isometry_from_matrix(&Matrix3x4::from_row_slice(rows))
}

/// `[R | t]` of an isometry.
pub fn isometry_to_matrix(iso: &Isometry3<f64>) -> Matrix3x4<f64> {
    let mut m = Matrix3x4::zeros();
    m.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(iso.rotation.to_rotation_matrix().matrix());
    m.set_column(3, &iso.translation.vector);
    m
}

/// Whether every coordinate of the pose is finite.
pub fn is_finite(iso: &Isometry3<f64>) -> bool {
    iso.translation.vector.iter().all(|v| v.is_finite())
        && iso.rotation.coords.iter().all(|v| v.is_finite())
}

/// `iso · p` for an f32 point (the point buffers of the predictions are f32).
#[inline]
pub fn transform_point(iso: &Isometry3<f64>, p: [f32; 3]) -> [f32; 3] {
    let v = iso * nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
    [v.x as f32, v.y as f32, v.z as f32]
}

/// `R · d` for an f32 displacement.
#[inline]
pub fn rotate_vector(iso: &Isometry3<f64>, d: [f32; 3]) -> [f32; 3] {
    let v = iso.rotation * Vector3::new(d[0] as f64, d[1] as f64, d[2] as f64);
    [v.x as f32, v.y as f32, v.z as f32]
}

#[cfg(test)]
mod tests {
    use super::*;

    const QUARTER_TURN_Z: [f64; 12] = [0.0, -1.0, 0.0, 1.0, 1.0, 0.0, 0.0, 2.0, 0.0, 0.0, 1.0, 3.0];

    #[test]
    fn matrix_round_trip_and_point_maths() {
        let iso = isometry_from_rows(&QUARTER_TURN_Z);
        let m = isometry_to_matrix(&iso);
        let want = Matrix3x4::from_row_slice(&QUARTER_TURN_Z);
        assert!((m - want).abs().max() < 1e-12, "{m}");
        let close = |a: [f32; 3], b: [f32; 3]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6);
        let p = transform_point(&iso, [1.0, 0.0, 0.0]);
        assert!(close(p, [1.0, 3.0, 3.0]), "{p:?}");
        let d = rotate_vector(&iso, [1.0, 0.0, 0.0]);
        assert!(close(d, [0.0, 1.0, 0.0]), "{d:?}");
        let back = transform_point(&iso.inverse(), p);
        assert!(close(back, [1.0, 0.0, 0.0]), "{back:?}");
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let q = iso.rotation;
        assert!((q.k - s).abs() < 1e-9 && (q.w - s).abs() < 1e-9, "{q:?}");
    }

    #[test]
    fn a_nearly_orthonormal_rotation_is_projected() {
        let mut rows = QUARTER_TURN_Z;
        rows[0] = 1e-4; // the kind of error an f32 network output has
        let iso = isometry_from_rows(&rows);
        assert!((iso.rotation.norm() - 1.0).abs() < 1e-12);
        assert!(is_finite(&iso));
        // Still about the quarter turn, and a proper rotation.
        let m = isometry_to_matrix(&iso);
        let exact = Matrix3x4::from_row_slice(&QUARTER_TURN_Z);
        assert!((m - exact).abs().max() < 1e-3, "{m}");
        assert!((m.fixed_view::<3, 3>(0, 0).determinant() - 1.0).abs() < 1e-12);
        rows[5] = f64::NAN;
        assert!(!is_finite(&isometry_from_rows(&rows)));
    }
}
