//! Building the output messages from predicted arrays: organized point clouds, the motion field,
//! depth, TF and track markers. Pure functions of plain data, so each layout is tested here.
//!
//! Point clouds are organized (one point per model-input pixel, `height × width`) so a consumer can
//! look a pixel up directly; low-confidence pixels are NaN and `is_dense` is false, the ROS
//! convention for organized clouds with holes.

use crate::msgs::geometry::{Point, Pose, Quaternion, Transform, TransformStamped, Vector3};
use crate::msgs::sensor::{Image, PointCloud2, PointField};
use crate::msgs::tf2::TFMessage;
use crate::msgs::visualization::{Marker, MarkerArray};
use crate::msgs::{ColorRGBA, Header};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion};

/// A rigid transform `x' = R x + t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rigid {
    pub r: Matrix3<f64>,
    pub t: nalgebra::Vector3<f64>,
}

impl Rigid {
    /// From a `[R | t]` 3×4 matrix.
    pub fn from_3x4(e: &[[f64; 4]; 3]) -> Self {
        Rigid {
            r: Matrix3::new(
                e[0][0], e[0][1], e[0][2], e[1][0], e[1][1], e[1][2], e[2][0], e[2][1], e[2][2],
            ),
            t: nalgebra::Vector3::new(e[0][3], e[1][3], e[2][3]),
        }
    }

    /// The inverse transform, treating R as a rotation (R⁻¹ = Rᵀ).
    pub fn inverse(&self) -> Self {
        let rt = self.r.transpose();
        Rigid {
            r: rt,
            t: -(rt * self.t),
        }
    }

    pub fn apply(&self, p: [f32; 3]) -> [f32; 3] {
        let v = self.r * nalgebra::Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) + self.t;
        [v.x as f32, v.y as f32, v.z as f32]
    }

    pub fn rotate(&self, d: [f32; 3]) -> [f32; 3] {
        let v = self.r * nalgebra::Vector3::new(d[0] as f64, d[1] as f64, d[2] as f64);
        [v.x as f32, v.y as f32, v.z as f32]
    }

    /// The rotation as a unit quaternion. A predicted R is only approximately orthonormal, so it
    /// is projected onto the nearest rotation first; TF rejects unnormalised quaternions.
    pub fn quaternion(&self) -> Quaternion {
        let rot = Rotation3::from_matrix_eps(&self.r, 1e-12, 100, Rotation3::identity());
        let q = UnitQuaternion::from_rotation_matrix(&rot);
        Quaternion {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        }
    }

    pub fn pose(&self) -> Pose {
        Pose {
            position: Point {
                x: self.t.x,
                y: self.t.y,
                z: self.t.z,
            },
            orientation: self.quaternion(),
        }
    }
}

/// The packed-float `rgb` field of PCL/RViz: the bits of `0x00RRGGBB` reinterpreted as f32.
pub fn pack_rgb(rgb: [u8; 3]) -> f32 {
    f32::from_bits(((rgb[0] as u32) << 16) | ((rgb[1] as u32) << 8) | rgb[2] as u32)
}

fn cloud(
    header: Header,
    height: usize,
    width: usize,
    names: &[&str],
    data: Vec<u8>,
) -> PointCloud2 {
    let fields: Vec<PointField> = names
        .iter()
        .enumerate()
        .map(|(i, n)| PointField::f32(n, 4 * i as u32))
        .collect();
    let point_step = 4 * names.len() as u32;
    PointCloud2 {
        header,
        height: height as u32,
        width: width as u32,
        fields,
        is_bigendian: false,
        point_step,
        row_step: point_step * width as u32,
        data,
        is_dense: false,
    }
}

/// Organized `x y z rgb confidence` cloud (point_step 20). `points` are `[H·W·3]` already in the
/// output frame; pixels with `conf < threshold` (or non-finite points) get NaN coordinates.
pub fn organized_cloud(
    header: Header,
    height: usize,
    width: usize,
    points: &[[f32; 3]],
    rgb: &[u8],
    conf: &[f32],
    threshold: f32,
) -> PointCloud2 {
    let n = height * width;
    let mut data = Vec::with_capacity(n * 20);
    for i in 0..n {
        let p = points[i];
        let ok = conf[i] >= threshold && p.iter().all(|v| v.is_finite());
        let xyz = if ok { p } else { [f32::NAN; 3] };
        let color = pack_rgb([rgb[3 * i], rgb[3 * i + 1], rgb[3 * i + 2]]);
        for v in [xyz[0], xyz[1], xyz[2], color, conf[i]] {
            data.extend_from_slice(&v.to_le_bytes());
        }
    }
    cloud(
        header,
        height,
        width,
        &["x", "y", "z", "rgb", "confidence"],
        data,
    )
}

/// Organized motion field `x y z dx dy dz confidence` (point_step 28): each source-frame point
/// and its displacement to the query time, both in the output frame.
pub fn motion_cloud(
    header: Header,
    height: usize,
    width: usize,
    points: &[[f32; 3]],
    motion: &[[f32; 3]],
    conf: &[f32],
    threshold: f32,
) -> PointCloud2 {
    let n = height * width;
    let mut data = Vec::with_capacity(n * 28);
    for i in 0..n {
        let (p, d) = (points[i], motion[i]);
        let ok = conf[i] >= threshold && p.iter().chain(d.iter()).all(|v| v.is_finite());
        let (p, d) = if ok {
            (p, d)
        } else {
            ([f32::NAN; 3], [f32::NAN; 3])
        };
        for v in [p[0], p[1], p[2], d[0], d[1], d[2], conf[i]] {
            data.extend_from_slice(&v.to_le_bytes());
        }
    }
    cloud(
        header,
        height,
        width,
        &["x", "y", "z", "dx", "dy", "dz", "confidence"],
        data,
    )
}

/// Depth as a `32FC1` image (little endian), NaN where the confidence is under the threshold.
pub fn depth_image(
    header: Header,
    height: usize,
    width: usize,
    depth: &[f32],
    conf: &[f32],
    threshold: f32,
) -> Image {
    let mut data = Vec::with_capacity(height * width * 4);
    for i in 0..height * width {
        let d = if conf[i] >= threshold {
            depth[i]
        } else {
            f32::NAN
        };
        data.extend_from_slice(&d.to_le_bytes());
    }
    Image {
        header,
        height: height as u32,
        width: width as u32,
        encoding: "32FC1".into(),
        is_bigendian: 0,
        step: 4 * width as u32,
        data,
    }
}

/// One TF: the pose of `child` (the camera) in `header.frame_id` (the world).
pub fn transform(header: Header, child: &str, world_from_camera: &Rigid) -> TFMessage {
    let p = world_from_camera.pose();
    TFMessage {
        transforms: vec![TransformStamped {
            header,
            child_frame_id: child.into(),
            transform: Transform {
                translation: Vector3 {
                    x: p.position.x,
                    y: p.position.y,
                    z: p.position.z,
                },
                rotation: p.orientation,
            },
        }],
    }
}

/// A distinct, stable colour for a marker id (golden-ratio hue steps).
pub fn track_color(id: i32) -> ColorRGBA {
    let h = (id as f32 * 0.618_034).fract() * 6.0;
    let x = 1.0 - (h % 2.0 - 1.0).abs();
    let (r, g, b) = match h as u32 {
        0 => (1.0, x, 0.0),
        1 => (x, 1.0, 0.0),
        2 => (0.0, 1.0, x),
        3 => (0.0, x, 1.0),
        4 => (x, 0.0, 1.0),
        _ => (1.0, 0.0, x),
    };
    ColorRGBA { r, g, b, a: 1.0 }
}

/// Marker namespace of the track lines.
pub const TRACK_NS: &str = "dept3r_tracks";

/// Track markers: one LINE_STRIP per grid slot (`id` = slot, so a slot's marker is replaced on
/// every run), DELETE for slots without a valid track this run (so no stale line stays), and a
/// leading DELETEALL after a reset (the grid may have changed size).
pub fn track_markers(
    header: &Header,
    slots: &[Option<Vec<Point>>],
    delete_all: bool,
    line_width: f64,
) -> MarkerArray {
    let mut markers = Vec::with_capacity(slots.len() + 1);
    if delete_all {
        markers.push(Marker {
            header: header.clone(),
            ns: TRACK_NS.into(),
            action: Marker::DELETEALL,
            ..Default::default()
        });
    }
    for (slot, pts) in slots.iter().enumerate() {
        let id = slot as i32;
        let base = Marker {
            header: header.clone(),
            ns: TRACK_NS.into(),
            id,
            type_: Marker::LINE_STRIP,
            ..Default::default()
        };
        markers.push(match pts {
            Some(points) if points.len() >= 2 => Marker {
                action: Marker::ADD,
                scale: Vector3 {
                    x: line_width,
                    y: 0.0,
                    z: 0.0,
                },
                color: track_color(id),
                points: points.clone(),
                ..base
            },
            _ => Marker {
                action: Marker::DELETE,
                ..base
            },
        });
    }
    MarkerArray { markers }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn f32_at(c: &PointCloud2, point: usize, field: usize) -> f32 {
        let o = point * c.point_step as usize + c.fields[field].offset as usize;
        f32::from_le_bytes(c.data[o..o + 4].try_into().unwrap())
    }

    #[test]
    fn organized_cloud_layout_and_masking() {
        let pts = [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]];
        let c = organized_cloud(
            Header::default(),
            1,
            2,
            &pts,
            &[255, 0, 0, 0, 0, 255],
            &[2.0, 0.5],
            1.0,
        );
        assert_eq!((c.point_step, c.row_step, c.data.len()), (20, 40, 40));
        assert_eq!(
            c.fields.iter().map(|f| f.name.as_str()).collect::<Vec<_>>(),
            ["x", "y", "z", "rgb", "confidence"]
        );
        assert!(!c.is_dense);
        assert_eq!(f32_at(&c, 0, 2), 3.0);
        assert_eq!(f32_at(&c, 0, 3).to_bits(), 0x00ff0000);
        assert!(f32_at(&c, 1, 0).is_nan());
        assert_eq!(f32_at(&c, 1, 3).to_bits(), 0x000000ff);
        assert_eq!(f32_at(&c, 1, 4), 0.5);
    }

    #[test]
    fn motion_cloud_has_seven_fields() {
        let c = motion_cloud(
            Header::default(),
            1,
            1,
            &[[0.0, 0.0, 1.0]],
            &[[0.1, 0.0, 0.0]],
            &[3.0],
            1.0,
        );
        assert_eq!(c.point_step, 28);
        assert_eq!(c.fields[3].name, "dx");
        assert_eq!(f32_at(&c, 0, 3), 0.1);
        assert_eq!(f32_at(&c, 0, 6), 3.0);
    }

    #[test]
    fn depth_is_32fc1_with_nan_holes() {
        let d = depth_image(Header::default(), 1, 2, &[1.5, 2.0], &[2.0, 0.0], 1.0);
        assert_eq!((d.encoding.as_str(), d.step), ("32FC1", 8));
        assert_eq!(f32::from_le_bytes(d.data[0..4].try_into().unwrap()), 1.5);
        assert!(f32::from_le_bytes(d.data[4..8].try_into().unwrap()).is_nan());
    }

    #[test]
    fn rigid_inverse_and_quaternion() {
        // 90° about z, then a translation.
        let e = [
            [0.0, -1.0, 0.0, 1.0],
            [1.0, 0.0, 0.0, 2.0],
            [0.0, 0.0, 1.0, 3.0],
        ];
        let t = Rigid::from_3x4(&e);
        let p = t.apply([1.0, 0.0, 0.0]);
        assert_eq!(p, [1.0, 3.0, 3.0]);
        let back = t.inverse().apply(p);
        assert!((back[0] - 1.0).abs() < 1e-6 && back[1].abs() < 1e-6 && back[2].abs() < 1e-6);
        let q = t.quaternion();
        let s = std::f64::consts::FRAC_1_SQRT_2;
        assert!((q.z - s).abs() < 1e-9 && (q.w - s).abs() < 1e-9, "{q:?}");
        let n = (q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w).sqrt();
        assert!((n - 1.0).abs() < 1e-12);
    }

    #[test]
    fn markers_delete_all_then_add_or_delete_per_slot() {
        let p = Point::default();
        let m = track_markers(&Header::default(), &[Some(vec![p, p]), None], true, 0.01);
        let actions: Vec<(i32, i32)> = m.markers.iter().map(|m| (m.id, m.action)).collect();
        assert_eq!(
            actions,
            [
                (0, Marker::DELETEALL),
                (0, Marker::ADD),
                (1, Marker::DELETE)
            ]
        );
        assert_eq!(m.markers[1].type_, Marker::LINE_STRIP);
        assert_eq!(m.markers[1].pose.orientation.w, 1.0);
        assert_eq!(track_color(5), track_color(5));
        assert_ne!(track_color(5), track_color(6));
    }
}
