//! Scale and similarity alignment of predictions to ground truth.

use nalgebra::{Isometry3, Matrix3, Rotation3, UnitQuaternion, Vector3};

/// The median with numpy's convention (mean of the two middle values for an even count).
/// `None` for an empty input. NaNs must be filtered by the caller.
pub fn median(values: &mut [f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(|a, b| a.total_cmp(b));
    let n = values.len();
    Some(if n % 2 == 1 {
        values[n / 2]
    } else {
        0.5 * (values[n / 2 - 1] + values[n / 2])
    })
}

/// The paper's median scale factor `s = median ||P|| / median ||P^||` (ground truth over
/// prediction), to multiply the prediction by. `None` when there are no points, or the
/// prediction's median norm is zero (a collapsed prediction cannot be scaled).
pub fn median_scale(pred: &[[f32; 3]], gt: &[[f32; 3]]) -> Option<f64> {
    let norm = |p: &[f32; 3]| {
        (p[0] as f64 * p[0] as f64 + p[1] as f64 * p[1] as f64 + p[2] as f64 * p[2] as f64).sqrt()
    };
    let mut a: Vec<f64> = gt.iter().map(norm).collect();
    let mut b: Vec<f64> = pred.iter().map(norm).collect();
    let (mg, mp) = (median(&mut a)?, median(&mut b)?);
    if mp > 0.0 && mp.is_finite() && mg.is_finite() {
        Some(mg / mp)
    } else {
        None
    }
}

/// A similarity transform `x -> s R x + t`.
#[derive(Debug, Clone, PartialEq)]
pub struct Sim3 {
    pub scale: f64,
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
}

impl Sim3 {
    pub fn identity() -> Self {
        Sim3 {
            scale: 1.0,
            rotation: Matrix3::identity(),
            translation: Vector3::zeros(),
        }
    }

    pub fn apply(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * p * self.scale + self.translation
    }

    /// `self ∘ other`: apply `other`, then `self`.
    pub fn compose(&self, other: &Sim3) -> Sim3 {
        Sim3 {
            scale: self.scale * other.scale,
            rotation: self.rotation * other.rotation,
            translation: self.apply(&other.translation),
        }
    }

    /// The pose of a frame in this similarity's target frame, given its pose `parent_from_frame`
    /// in the source frame: the rotations compose and the position is mapped (so scaled), which
    /// keeps the pose rigid.
    pub fn map_pose(&self, parent_from_frame: &Isometry3<f64>) -> Isometry3<f64> {
        let r = self.rotation * parent_from_frame.rotation.to_rotation_matrix().matrix();
        let t = self.apply(&parent_from_frame.translation.vector);
        Isometry3::from_parts(
            t.into(),
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)),
        )
    }

    /// The rotation and translation as an isometry (the scale left out).
    pub fn rigid_part(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            self.translation.into(),
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(self.rotation)),
        )
    }
}

/// Umeyama's closed-form least-squares similarity (1991) with `dst ~ s R src + t`, a proper
/// rotation (the reflection case is corrected with the sign matrix). Used to align predicted
/// camera centres or point clouds when a metric needs more than median scaling. `None` for
/// fewer than 3 points or a degenerate (all-equal) source.
pub fn umeyama_sim3(src: &[Vector3<f64>], dst: &[Vector3<f64>]) -> Option<Sim3> {
    umeyama(src, dst, false)
}

/// [`umeyama_sim3`], or with `fix_scale` the rigid (SE(3)) least-squares fit, scale 1.
pub fn umeyama(src: &[Vector3<f64>], dst: &[Vector3<f64>], fix_scale: bool) -> Option<Sim3> {
    let n = src.len();
    if n < 3 || dst.len() != n {
        return None;
    }
    let nf = n as f64;
    let mu_s = src.iter().sum::<Vector3<f64>>() / nf;
    let mu_d = dst.iter().sum::<Vector3<f64>>() / nf;
    let mut cov = Matrix3::zeros();
    let mut var_s = 0.0;
    for (s, d) in src.iter().zip(dst) {
        let (a, b) = (s - mu_s, d - mu_d);
        cov += b * a.transpose();
        var_s += a.norm_squared();
    }
    cov /= nf;
    var_s /= nf;
    if var_s <= f64::EPSILON {
        return None;
    }
    let svd = cov.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut sign = Matrix3::identity();
    if (u.determinant() * vt.determinant()) < 0.0 {
        sign[(2, 2)] = -1.0;
    }
    let rotation = u * sign * vt;
    let d = svd.singular_values;
    let trace = d[0] * sign[(0, 0)] + d[1] * sign[(1, 1)] + d[2] * sign[(2, 2)];
    let scale = if fix_scale { 1.0 } else { trace / var_s };
    let translation = mu_d - rotation * mu_s * scale;
    Some(Sim3 {
        scale,
        rotation,
        translation,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Unit};

    #[test]
    fn median_odd_even_and_empty() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&mut [4.0, 1.0, 3.0, 2.0]), Some(2.5));
        assert_eq!(median(&mut []), None);
    }

    #[test]
    fn median_scale_by_hand() {
        // GT norms 1, 2, 4 -> median 2; prediction norms 0.5, 1, 10 -> median 1; s = 2.
        let gt = [[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 4.0]];
        let pred = [[0.0, 0.5, 0.0], [0.6, 0.0, 0.8], [0.0, 0.0, 10.0]];
        assert!((median_scale(&pred, &gt).unwrap() - 2.0).abs() < 1e-6);
        assert_eq!(median_scale(&[[0.0; 3]], &gt[..1]), None);
        assert_eq!(median_scale(&[], &[]), None);
    }

    #[test]
    fn umeyama_recovers_a_known_similarity() {
        let rot =
            Rotation3::from_axis_angle(&Unit::new_normalize(Vector3::new(1.0, -2.0, 0.5)), 1.2);
        let truth = Sim3 {
            scale: 2.5,
            rotation: *rot.matrix(),
            translation: Vector3::new(0.3, -1.0, 4.0),
        };
        let src: Vec<_> = (0..10)
            .map(|i| {
                let f = i as f64;
                Vector3::new(f.sin(), (2.0 * f).cos(), 0.1 * f * f)
            })
            .collect();
        let dst: Vec<_> = src.iter().map(|p| truth.apply(p)).collect();
        let fit = umeyama_sim3(&src, &dst).unwrap();
        assert!((fit.scale - 2.5).abs() < 1e-9);
        assert!((fit.rotation - truth.rotation).norm() < 1e-9);
        assert!((fit.translation - truth.translation).norm() < 1e-9);
        assert!(fit.rotation.determinant() > 0.0);
        assert!(umeyama_sim3(&src[..2], &dst[..2]).is_none());
        assert!(umeyama_sim3(&[src[0]; 5], &dst[..5]).is_none());
        // With the scale fixed the rotation is still found and the scale stays 1.
        let rigid = Sim3 {
            scale: 1.0,
            ..truth.clone()
        };
        let dst1: Vec<_> = src.iter().map(|p| rigid.apply(p)).collect();
        let fit = umeyama(&src, &dst1, true).unwrap();
        assert_eq!(fit.scale, 1.0);
        assert!((fit.rotation - truth.rotation).norm() < 1e-9);
        assert!((fit.translation - truth.translation).norm() < 1e-9);
    }

    #[test]
    fn composition_and_poses() {
        let rot = Rotation3::from_axis_angle(&Vector3::z_axis(), 0.5);
        let a = Sim3 {
            scale: 2.0,
            rotation: *rot.matrix(),
            translation: Vector3::new(1.0, 0.0, 0.0),
        };
        let b = Sim3 {
            scale: 0.5,
            rotation: *rot.inverse().matrix(),
            translation: Vector3::new(0.0, 3.0, 0.0),
        };
        let p = Vector3::new(0.2, -0.4, 1.5);
        assert!((a.compose(&b).apply(&p) - a.apply(&b.apply(&p))).norm() < 1e-12);
        let pose = Isometry3::from_parts(Vector3::new(1.0, 2.0, 3.0).into(), rot.into());
        let mapped = a.map_pose(&pose);
        assert!((mapped.translation.vector - a.apply(&pose.translation.vector)).norm() < 1e-12);
        let r = mapped.rotation.to_rotation_matrix();
        assert!((r.matrix() - a.rotation * rot.matrix()).norm() < 1e-12);
        assert_eq!(Sim3::identity().apply(&p), p);
    }
}
