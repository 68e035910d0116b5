//! Ground-truth normalisation (dept3r_additions.md §2, VGGT's convention): move everything into
//! frame 0's camera coordinates and scale so that the mean distance of the valid points to the
//! origin is 1. One factor applies to depth, points, motion and camera translations, so the
//! normalised quantities stay mutually consistent (`P_t + M_{t->q}` is still a track, depth
//! still unprojects to the points with the normalised extrinsics).

use super::camera::cam_from_world;
use super::GeometryError;
use nalgebra::{Isometry3, Vector3};

/// The similarity that maps world ground truth to the normalised frame: `x' = s (R0 x + t0)`.
/// The scale stays a separate factor next to the rigid reference pose, since only the
/// translations of the normalised extrinsics are scaled and those remain isometries.
#[derive(Debug, Clone, PartialEq)]
pub struct GtNormalization {
    /// Frame 0's camera-from-world extrinsic.
    pub reference: Isometry3<f64>,
    /// The multiplier `s = 1 / mean ||R0 x + t0||` over the valid points.
    pub scale: f64,
}

impl GtNormalization {
    /// Fits the normalisation on the valid world points of all frames (`points.len() ==
    /// valid.len()`). Points that are not finite are ignored as if invalid.
    pub fn fit(
        reference: &Isometry3<f64>,
        points: &[[f32; 3]],
        valid: &[bool],
    ) -> Result<Self, GeometryError> {
        if points.len() != valid.len() {
            return Err(GeometryError::Length {
                what: "valid mask",
                got: valid.len(),
                expected: points.len(),
            });
        }
        let mut sum = 0.0f64;
        let mut n = 0usize;
        for (p, ok) in points.iter().zip(valid) {
            if !ok || !p.iter().all(|c| c.is_finite()) {
                continue;
            }
            let c = cam_from_world(reference, &v3(p));
            sum += c.norm();
            n += 1;
        }
        if n == 0 || sum <= 0.0 {
            return Err(GeometryError::Empty("ground-truth normalisation"));
        }
        Ok(Self {
            reference: *reference,
            scale: n as f64 / sum,
        })
    }

    /// A world point in the normalised frame.
    pub fn point(&self, p: &[f32; 3]) -> [f32; 3] {
        let c = cam_from_world(&self.reference, &v3(p)) * self.scale;
        [c.x as f32, c.y as f32, c.z as f32]
    }

    /// A world displacement (motion vector) in the normalised frame: rotated and scaled, not
    /// translated.
    pub fn vector(&self, m: &[f32; 3]) -> [f32; 3] {
        let c = self.reference.rotation * v3(m) * self.scale;
        [c.x as f32, c.y as f32, c.z as f32]
    }

    /// A depth in the normalised frame (depth is a camera z, so only the scale applies).
    pub fn depth(&self, d: f32) -> f32 {
        (d as f64 * self.scale) as f32
    }

    /// A camera-from-world extrinsic re-expressed against the normalised frame:
    /// `[R_i R0^T | s (t_i - R_i R0^T t0)]`; frame 0 becomes the identity.
    pub fn extrinsic(&self, ext: &Isometry3<f64>) -> Isometry3<f64> {
        let mut out = ext * self.reference.inverse();
        out.translation.vector *= self.scale;
        out
    }
}

fn v3(p: &[f32; 3]) -> Vector3<f64> {
    Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::camera::unproject_depth;
    use nalgebra::{Matrix3, Rotation3, Unit, UnitQuaternion};

    fn ext(angle: f64, t: [f64; 3]) -> Isometry3<f64> {
        let rot =
            Rotation3::from_axis_angle(&Unit::new_normalize(Vector3::new(1.0, 0.5, 0.2)), angle);
        Isometry3::from_parts(
            Vector3::from(t).into(),
            UnitQuaternion::from_rotation_matrix(&rot),
        )
    }

    #[test]
    fn mean_distance_is_one_and_invalid_points_are_ignored() {
        // Identity reference: distances 1 and 3 -> mean 2 -> scale 0.5. The far invalid point
        // must not count.
        let id = ext(0.0, [0.0; 3]);
        let pts = [[0.0, 0.0, 1.0], [0.0, 3.0, 0.0], [100.0, 0.0, 0.0]];
        let n = GtNormalization::fit(&id, &pts, &[true, true, false]).unwrap();
        assert!((n.scale - 0.5).abs() < 1e-12);
        assert_eq!(n.point(&[0.0, 3.0, 0.0]), [0.0, 1.5, 0.0]);
        assert!(GtNormalization::fit(&id, &pts, &[false; 3]).is_err());
        assert!(GtNormalization::fit(&id, &pts, &[true]).is_err());
    }

    #[test]
    fn normalised_depth_unprojects_to_normalised_points_and_motion_stays_a_track() {
        let e0 = ext(0.4, [0.5, -1.0, 2.0]);
        let e1 = ext(-0.2, [0.1, 0.3, 1.0]);
        let k = Matrix3::new(50.0, 0.0, 2.0, 0.0, 50.0, 1.5, 0.0, 0.0, 1.0);
        let depth = vec![3.0f32; 12];
        let world = unproject_depth(&depth, 3, 4, &e1, &k).unwrap();
        let n = GtNormalization::fit(&e0, &world.points, &world.valid).unwrap();
        let nd: Vec<f32> = depth.iter().map(|d| n.depth(*d)).collect();
        let again = unproject_depth(&nd, 3, 4, &n.extrinsic(&e1), &k).unwrap();
        let mut mean = 0.0;
        for (a, b) in again.points.iter().zip(&world.points) {
            let b = n.point(b);
            for i in 0..3 {
                assert!((a[i] - b[i]).abs() < 1e-5);
            }
            mean += (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt() / 12.0;
        }
        assert!((mean - 1.0).abs() < 1e-5);
        // Frame 0 becomes the identity.
        let e0n = n.extrinsic(&e0);
        let r0n = e0n.rotation.to_rotation_matrix().into_inner();
        assert!((r0n - Matrix3::identity()).norm() < 1e-12);
        assert!(e0n.translation.vector.norm() < 1e-12);
        // P + M stays the position at the other time.
        let (p, q) = ([1.0f32, 2.0, 3.0], [1.5f32, 1.0, 2.5]);
        let m = [q[0] - p[0], q[1] - p[1], q[2] - p[2]];
        let (np, nm, nq) = (n.point(&p), n.vector(&m), n.point(&q));
        for i in 0..3 {
            assert!((np[i] + nm[i] - nq[i]).abs() < 1e-5);
        }
    }
}
