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
use crate::pipeline::WindowPrediction;
use nalgebra::{Matrix3, Rotation3, UnitQuaternion};
use std::mem::MaybeUninit;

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

/// Fields of one point of the organized cloud, in order (all f32).
pub const POINT_FIELDS: [&str; 5] = ["x", "y", "z", "rgb", "confidence"];
/// Fields of one point of the motion field, in order (all f32).
pub const MOTION_FIELDS: [&str; 7] = ["x", "y", "z", "dx", "dy", "dz", "confidence"];

/// One point of the organized cloud: `x y z rgb confidence`, NaN coordinates where the
/// confidence is under the threshold or the point is not finite. The single definition of the
/// layout, shared by the PointCloud2 path and the in-place writers of [`DenseSource`].
#[inline]
pub fn point_record(p: [f32; 3], rgb: [u8; 3], conf: f32, threshold: f32) -> [f32; 5] {
    let ok = conf >= threshold && p.iter().all(|v| v.is_finite());
    let xyz = if ok { p } else { [f32::NAN; 3] };
    [xyz[0], xyz[1], xyz[2], pack_rgb(rgb), conf]
}

/// One point of the motion field: `x y z dx dy dz confidence`, all NaN but the confidence where
/// the confidence is under the threshold or a value is not finite.
#[inline]
pub fn motion_record(p: [f32; 3], d: [f32; 3], conf: f32, threshold: f32) -> [f32; 7] {
    let ok = conf >= threshold && p.iter().chain(d.iter()).all(|v| v.is_finite());
    let (p, d) = if ok {
        (p, d)
    } else {
        ([f32::NAN; 3], [f32::NAN; 3])
    };
    [p[0], p[1], p[2], d[0], d[1], d[2], conf]
}

/// One depth pixel: the depth, NaN where the confidence is under the threshold.
#[inline]
pub fn depth_value(depth: f32, conf: f32, threshold: f32) -> f32 {
    if conf >= threshold {
        depth
    } else {
        f32::NAN
    }
}

/// A destination buffer of the wrong length for the layout being written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("{what}: destination holds {got} floats, the layout needs {want}")]
pub struct LengthMismatch {
    pub what: &'static str,
    pub got: usize,
    pub want: usize,
}

/// Writes `n` records of `N` floats into `out` (exactly `n * N` long) without reading it, so it
/// can be uninitialised foreign memory such as a loaned shared-memory sample.
fn write_records<const N: usize>(
    what: &'static str,
    out: &mut [MaybeUninit<f32>],
    n: usize,
    record: impl Fn(usize) -> [f32; N],
) -> Result<(), LengthMismatch> {
    if out.len() != n * N {
        return Err(LengthMismatch {
            what,
            got: out.len(),
            want: n * N,
        });
    }
    for (i, dst) in out.chunks_exact_mut(N).enumerate() {
        for (d, v) in dst.iter_mut().zip(record(i)) {
            d.write(v);
        }
    }
    Ok(())
}

/// What the dense outputs of one run are made from, kept beside the assembled messages so that
/// a transport with its own memory (iceoryx2 loans) can have the same layouts written straight
/// into it, with no intermediate buffer. The values written are bit-identical to the data of
/// the corresponding PointCloud2 / Image messages, which come from the same record functions.
#[derive(Debug, Clone)]
pub struct DenseSource {
    /// The model's prediction for the window.
    pub prediction: WindowPrediction,
    /// `[H, W, 3]` RGB8 of the query frame at the model input size.
    pub query_rgb: Vec<u8>,
    /// Window frame 0 ("world") to the query camera: published geometry is in the query camera.
    pub cam_from_world: Rigid,
    pub height: usize,
    pub width: usize,
    /// Query frame index in the window.
    pub query: usize,
    /// Source frame index of the motion field.
    pub motion_source: usize,
    pub conf_threshold: f32,
}

impl DenseSource {
    fn hw(&self) -> usize {
        self.height * self.width
    }

    fn world_point(&self, frame: usize, i: usize) -> [f32; 3] {
        let k = 3 * (frame * self.hw() + i);
        let w = &self.prediction.world_points;
        [w[k], w[k + 1], w[k + 2]]
    }

    /// Floats of the organized cloud (`H·W·5`).
    pub fn points_len(&self) -> usize {
        self.hw() * POINT_FIELDS.len()
    }

    /// Floats of the motion field (`H·W·7`), `None` without a motion head.
    pub fn motion_len(&self) -> Option<usize> {
        self.has_motion().then(|| self.hw() * MOTION_FIELDS.len())
    }

    /// Floats of the depth image (`H·W`).
    pub fn depth_len(&self) -> usize {
        self.hw()
    }

    pub fn has_motion(&self) -> bool {
        self.prediction.motion.is_some() && self.prediction.motion_conf.is_some()
    }

    /// Writes the query frame's organized cloud (the layout of [`organized_cloud`]) into `out`.
    pub fn write_points(&self, out: &mut [MaybeUninit<f32>]) -> Result<(), LengthMismatch> {
        let (q, hw, thr) = (self.query, self.hw(), self.conf_threshold);
        let conf = &self.prediction.world_points_conf[q * hw..(q + 1) * hw];
        let rgb = &self.query_rgb;
        write_records("points", out, hw, |i| {
            point_record(
                self.cam_from_world.apply(self.world_point(q, i)),
                [rgb[3 * i], rgb[3 * i + 1], rgb[3 * i + 2]],
                conf[i],
                thr,
            )
        })
    }

    /// Writes the motion field of the source frame (the layout of [`motion_cloud`]) into `out`.
    /// Returns `Ok(false)` and writes nothing when the model has no motion head.
    pub fn write_motion(&self, out: &mut [MaybeUninit<f32>]) -> Result<bool, LengthMismatch> {
        let (Some(m), Some(mc)) = (&self.prediction.motion, &self.prediction.motion_conf) else {
            return Ok(false);
        };
        let (src, hw, thr) = (self.motion_source, self.hw(), self.conf_threshold);
        let pc = &self.prediction.world_points_conf;
        write_records("motion", out, hw, |i| {
            let k = 3 * (src * hw + i);
            motion_record(
                self.cam_from_world.apply(self.world_point(src, i)),
                self.cam_from_world.rotate([m[k], m[k + 1], m[k + 2]]),
                mc[src * hw + i].min(pc[src * hw + i]),
                thr,
            )
        })?;
        Ok(true)
    }

    /// Writes the query frame's depth (the layout of [`depth_image`]) into `out`.
    pub fn write_depth(&self, out: &mut [MaybeUninit<f32>]) -> Result<(), LengthMismatch> {
        let (q, hw, thr) = (self.query, self.hw(), self.conf_threshold);
        let d = &self.prediction.depth[q * hw..(q + 1) * hw];
        let c = &self.prediction.depth_conf[q * hw..(q + 1) * hw];
        write_records("depth", out, hw, |i| [depth_value(d[i], c[i], thr)])
    }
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
        let rec = point_record(
            points[i],
            [rgb[3 * i], rgb[3 * i + 1], rgb[3 * i + 2]],
            conf[i],
            threshold,
        );
        for v in rec {
            data.extend_from_slice(&v.to_le_bytes());
        }
    }
    cloud(header, height, width, &POINT_FIELDS, data)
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
        for v in motion_record(points[i], motion[i], conf[i], threshold) {
            data.extend_from_slice(&v.to_le_bytes());
        }
    }
    cloud(header, height, width, &MOTION_FIELDS, data)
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
        data.extend_from_slice(&depth_value(depth[i], conf[i], threshold).to_le_bytes());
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

    fn dense_source() -> DenseSource {
        use crate::pipeline::test_model::PlaneModel;
        use crate::pipeline::{WindowInput, WindowModel};
        let (h, w) = (3, 4);
        let k = [[5.0, 0.0, 1.5], [0.0, 5.0, 1.0], [0.0, 0.0, 1.0]];
        let input = WindowInput {
            images: vec![0.5; 2 * 3 * h * w],
            frames: 2,
            height: h,
            width: w,
            intrinsics: vec![k; 2],
            query: 1,
        };
        let mut prediction = PlaneModel::new(14).predict(&input).unwrap();
        prediction.world_points[3 * 7] = f32::INFINITY; // a non-finite point of frame 0
        DenseSource {
            prediction,
            query_rgb: (0..(h * w * 3) as u8).collect(),
            // 90° about z plus a shift, so the in-place writers must transform like the cloud.
            cam_from_world: Rigid::from_3x4(&[
                [0.0, -1.0, 0.0, 0.5],
                [1.0, 0.0, 0.0, 0.0],
                [0.0, 0.0, 1.0, 0.25],
            ]),
            height: h,
            width: w,
            query: 1,
            motion_source: 0,
            conf_threshold: 1.5,
        }
    }

    fn written(len: usize, f: impl FnOnce(&mut [MaybeUninit<f32>])) -> Vec<u8> {
        let mut buf = vec![MaybeUninit::<f32>::uninit(); len];
        f(&mut buf);
        buf.iter()
            .flat_map(|v| unsafe { v.assume_init() }.to_le_bytes())
            .collect()
    }

    #[test]
    fn in_place_writers_match_the_message_data_bit_for_bit() {
        let d = dense_source();
        let (h, w, hw) = (d.height, d.width, d.height * d.width);
        let p = &d.prediction;
        let pts = |f: usize| -> Vec<[f32; 3]> {
            (0..hw)
                .map(|i| {
                    let k = 3 * (f * hw + i);
                    d.cam_from_world.apply([
                        p.world_points[k],
                        p.world_points[k + 1],
                        p.world_points[k + 2],
                    ])
                })
                .collect()
        };
        let cloud = organized_cloud(
            Header::default(),
            h,
            w,
            &pts(1),
            &d.query_rgb,
            &p.world_points_conf[hw..],
            1.5,
        );
        assert_eq!(
            written(d.points_len(), |b| d.write_points(b).unwrap()),
            cloud.data
        );
        let m = p.motion.as_ref().unwrap();
        let mc = p.motion_conf.as_ref().unwrap();
        let disp: Vec<[f32; 3]> = (0..hw)
            .map(|i| {
                d.cam_from_world
                    .rotate([m[3 * i], m[3 * i + 1], m[3 * i + 2]])
            })
            .collect();
        let conf: Vec<f32> = (0..hw).map(|i| mc[i].min(p.world_points_conf[i])).collect();
        let motion = motion_cloud(Header::default(), h, w, &pts(0), &disp, &conf, 1.5);
        let got = written(d.motion_len().unwrap(), |b| {
            assert!(d.write_motion(b).unwrap())
        });
        assert_eq!(got, motion.data);
        // The infinite point of frame 0 is masked in the motion field.
        assert!(f32_at(&motion, 7, 0).is_nan() && f32_at(&motion, 7, 6) == 3.0);
        let depth = depth_image(
            Header::default(),
            h,
            w,
            &p.depth[hw..],
            &p.depth_conf[hw..],
            1.5,
        );
        assert_eq!(
            written(d.depth_len(), |b| d.write_depth(b).unwrap()),
            depth.data
        );
        // Row 0 is low confidence: NaN holes in both paths.
        assert!(f32::from_le_bytes(depth.data[0..4].try_into().unwrap()).is_nan());
    }

    #[test]
    fn in_place_writers_reject_a_wrong_length() {
        let mut d = dense_source();
        let mut buf = vec![MaybeUninit::<f32>::uninit(); d.points_len() - 1];
        let e = d.write_points(&mut buf).unwrap_err();
        assert_eq!((e.got, e.want), (59, 60));
        assert!(e.to_string().contains("points"), "{e}");
        d.prediction.motion = None;
        assert_eq!(d.motion_len(), None);
        assert!(!d.write_motion(&mut buf).unwrap());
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
