//! Building the output messages from the prediction: organized point clouds, the motion field,
//! depth ([`DenseSource`]), TF and track markers. Plain data in, messages out, so each layout is
//! tested here.
//!
//! Point clouds are organized (one point per model-input pixel, `height × width`) so a consumer can
//! look a pixel up directly; low-confidence pixels are NaN and `is_dense` is false, the ROS
//! convention for organized clouds with holes.

use crate::geometry::rigid::{rotate_vector, transform_point};
use crate::msgs::geometry::Vector3;
use crate::msgs::sensor::{Image, PointCloud2, PointField};
use crate::msgs::visualization::{Marker, MarkerArray};
use crate::msgs::{ColorRGBA, Header};
use crate::pipeline::{ConfidenceFilter, DensePrediction};
use nalgebra::Isometry3;
use std::mem::MaybeUninit;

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

/// What the dense outputs of one run are made from. Each layout is computed per pixel by one
/// record function of this type, and either written straight into a transport's own memory
/// (iceoryx2 loans, the `write_*` methods) or collected into a ROS message (the `*_message`
/// methods), so both carry bit-identical values and neither goes through an intermediate
/// point buffer.
#[derive(Debug, Clone)]
pub struct DenseSource {
    /// The model's prediction for the window.
    pub prediction: DensePrediction,
    /// `[H, W, 3]` RGB8 of the query frame at the model input size.
    pub query_rgb: std::sync::Arc<[u8]>,
    /// Window frame 0 ("world") to the query camera: published geometry is in the query camera.
    pub cam_from_world: Isometry3<f64>,
    pub height: usize,
    pub width: usize,
    /// Query frame index in the window.
    pub query: usize,
    /// Source frame index of the motion field.
    pub motion_source: usize,
    /// Which pixels are confident; resolved per frame and per output once per message.
    pub conf_threshold: ConfidenceFilter,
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

    /// The query frame's cut of the point confidence (the cloud's filter).
    pub fn points_cut(&self) -> f32 {
        let hw = self.hw();
        let q = self.query * hw;
        self.conf_threshold
            .cut(&self.prediction.world_points_conf[q..q + hw])
    }

    /// The cut of the motion field's confidence (per pixel the lower of the motion and point
    /// confidences of the source frame).
    fn motion_cut(&self, mc: &[f32]) -> f32 {
        let (src, hw) = (self.motion_source * self.hw(), self.hw());
        let pc = &self.prediction.world_points_conf;
        let c: Vec<f32> = (src..src + hw).map(|k| mc[k].min(pc[k])).collect();
        self.conf_threshold.cut(&c)
    }

    /// The query frame's cut of the depth confidence.
    fn depth_cut(&self) -> f32 {
        let hw = self.hw();
        let q = self.query * hw;
        self.conf_threshold
            .cut(&self.prediction.depth_conf[q..q + hw])
    }

    /// Pixel `i` of the query frame's organized cloud, in the query camera.
    fn point_at(&self, i: usize, cut: f32) -> [f32; 5] {
        let (q, hw) = (self.query, self.hw());
        let rgb = &self.query_rgb;
        point_record(
            transform_point(&self.cam_from_world, self.world_point(q, i)),
            [rgb[3 * i], rgb[3 * i + 1], rgb[3 * i + 2]],
            self.prediction.world_points_conf[q * hw + i],
            cut,
        )
    }

    /// Pixel `i` of the source frame's motion field, in the query camera: the point and its
    /// displacement, with the lower of the motion and point confidences.
    fn motion_at(&self, m: &[f32], mc: &[f32], i: usize, cut: f32) -> [f32; 7] {
        let (src, hw) = (self.motion_source, self.hw());
        let k = 3 * (src * hw + i);
        let pc = &self.prediction.world_points_conf;
        motion_record(
            transform_point(&self.cam_from_world, self.world_point(src, i)),
            rotate_vector(&self.cam_from_world, [m[k], m[k + 1], m[k + 2]]),
            mc[src * hw + i].min(pc[src * hw + i]),
            cut,
        )
    }

    /// Pixel `i` of the query frame's depth.
    fn depth_at(&self, i: usize, cut: f32) -> [f32; 1] {
        let k = self.query * self.hw() + i;
        let p = &self.prediction;
        [depth_value(p.depth[k], p.depth_conf[k], cut)]
    }

    /// Writes the query frame's organized cloud (the layout of [`points_message`]) into `out`.
    ///
    /// [`points_message`]: Self::points_message
    pub fn write_points(&self, out: &mut [MaybeUninit<f32>]) -> Result<(), LengthMismatch> {
        let cut = self.points_cut();
        write_records("points", out, self.hw(), |i| self.point_at(i, cut))
    }

    /// Writes the motion field of the source frame (the layout of [`motion_message`]) into
    /// `out`. Returns `Ok(false)` and writes nothing when the model has no motion head.
    ///
    /// [`motion_message`]: Self::motion_message
    pub fn write_motion(&self, out: &mut [MaybeUninit<f32>]) -> Result<bool, LengthMismatch> {
        let (Some(m), Some(mc)) = (&self.prediction.motion, &self.prediction.motion_conf) else {
            return Ok(false);
        };
        let cut = self.motion_cut(mc);
        write_records("motion", out, self.hw(), |i| self.motion_at(m, mc, i, cut))?;
        Ok(true)
    }

    /// Writes the query frame's depth (the layout of [`depth_message`]) into `out`.
    ///
    /// [`depth_message`]: Self::depth_message
    pub fn write_depth(&self, out: &mut [MaybeUninit<f32>]) -> Result<(), LengthMismatch> {
        let cut = self.depth_cut();
        write_records("depth", out, self.hw(), |i| self.depth_at(i, cut))
    }

    /// The organized `x y z rgb confidence` cloud of the query frame (point_step 20);
    /// low-confidence or non-finite pixels have NaN coordinates.
    pub fn points_message(&self, header: Header) -> PointCloud2 {
        let cut = self.points_cut();
        let data = le_bytes(self.hw(), |i| self.point_at(i, cut));
        cloud(header, self.height, self.width, &POINT_FIELDS, data)
    }

    /// The organized motion field `x y z dx dy dz confidence` (point_step 28) of the source
    /// frame; `None` without a motion head.
    pub fn motion_message(&self, header: Header) -> Option<PointCloud2> {
        let (Some(m), Some(mc)) = (&self.prediction.motion, &self.prediction.motion_conf) else {
            return None;
        };
        let cut = self.motion_cut(mc);
        let data = le_bytes(self.hw(), |i| self.motion_at(m, mc, i, cut));
        Some(cloud(header, self.height, self.width, &MOTION_FIELDS, data))
    }

    /// The query frame's depth as a `32FC1` image (little endian), NaN where the confidence is
    /// under the threshold.
    pub fn depth_message(&self, header: Header) -> Image {
        let cut = self.depth_cut();
        Image {
            header,
            height: self.height as u32,
            width: self.width as u32,
            encoding: "32FC1".into(),
            is_bigendian: 0,
            step: 4 * self.width as u32,
            data: le_bytes(self.hw(), |i| self.depth_at(i, cut)),
        }
    }
}

/// `n` records of `N` floats as little-endian bytes.
fn le_bytes<const N: usize>(n: usize, record: impl Fn(usize) -> [f32; N]) -> Vec<u8> {
    let mut data = Vec::with_capacity(n * N * 4);
    for i in 0..n {
        for v in record(i) {
            data.extend_from_slice(&v.to_le_bytes());
        }
    }
    data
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

/// Track markers: one LINE_STRIP per track of the run (`id` = the track's
/// [`marker_id`](super::tracks::marker_id), so a track's line is replaced while it lasts), a
/// DELETE for each track that ended since the last run, and a leading DELETEALL after a reset.
pub fn track_markers(
    header: &Header,
    run: &super::tracks::RunTracks,
    delete_all: bool,
    line_width: f64,
) -> MarkerArray {
    use super::tracks::marker_id;
    let mut markers = Vec::with_capacity(run.tracks.len() + run.ended.len() + 1);
    let base = |id: i32| Marker {
        header: header.clone(),
        ns: TRACK_NS.into(),
        id,
        type_: Marker::LINE_STRIP,
        ..Default::default()
    };
    if delete_all {
        markers.push(Marker {
            action: Marker::DELETEALL,
            type_: 0,
            ..base(0)
        });
    }
    for &ended in &run.ended {
        markers.push(Marker {
            action: Marker::DELETE,
            ..base(marker_id(ended))
        });
    }
    for t in &run.tracks {
        let id = marker_id(t.id);
        markers.push(if t.positions.len() >= 2 {
            Marker {
                action: Marker::ADD,
                scale: Vector3 {
                    x: line_width,
                    y: 0.0,
                    z: 0.0,
                },
                color: track_color(id),
                points: t.positions.clone(),
                ..base(id)
            }
        } else {
            Marker {
                action: Marker::DELETE,
                ..base(id)
            }
        });
    }
    MarkerArray { markers }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgs::geometry::Point;

    fn f32_at(c: &PointCloud2, point: usize, field: usize) -> f32 {
        let o = point * c.point_step as usize + c.fields[field].offset as usize;
        f32::from_le_bytes(c.data[o..o + 4].try_into().unwrap())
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
            track_queries: None,
        };
        let mut prediction = PlaneModel::new(14).predict(&input).unwrap();
        prediction.world_points[3 * 7] = f32::INFINITY; // a non-finite point of frame 0
        DenseSource {
            prediction,
            query_rgb: (0..(h * w * 3) as u8).collect::<Vec<_>>().into(),
            // 90° about z plus a shift, so the in-place writers must transform like the cloud.
            cam_from_world: crate::geometry::isometry_from_rows(&[
                0.0, -1.0, 0.0, 0.5, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.25,
            ]),
            height: h,
            width: w,
            query: 1,
            motion_source: 0,
            conf_threshold: ConfidenceFilter::Absolute(1.5),
        }
    }

    fn written(len: usize, f: impl FnOnce(&mut [MaybeUninit<f32>])) -> Vec<u8> {
        let mut buf = vec![MaybeUninit::<f32>::uninit(); len];
        f(&mut buf);
        buf.iter()
            // SAFETY: each writer under test documents that it fills its whole buffer, which
            // is the contract the iceoryx2 loans rely on.
            .flat_map(|v| unsafe { v.assume_init() }.to_le_bytes())
            .collect()
    }

    #[test]
    fn in_place_writers_match_the_message_data_bit_for_bit() {
        let d = dense_source();
        let cloud = d.points_message(Header::default());
        assert_eq!(
            written(d.points_len(), |b| d.write_points(b).unwrap()),
            cloud.data
        );
        let motion = d.motion_message(Header::default()).unwrap();
        let got = written(d.motion_len().unwrap(), |b| {
            assert!(d.write_motion(b).unwrap())
        });
        assert_eq!(got, motion.data);
        let depth = d.depth_message(Header::default());
        assert_eq!(
            written(d.depth_len(), |b| d.write_depth(b).unwrap()),
            depth.data
        );
    }

    #[test]
    fn messages_are_in_the_query_camera_and_masked() {
        let d = dense_source();
        let (w, hw) = (d.width, d.height * d.width);
        let p = &d.prediction;
        let c = d.points_message(Header::default());
        assert_eq!((c.point_step, c.row_step), (20, 80));
        assert_eq!((c.width, c.height, c.data.len()), (4, 3, 20 * hw));
        assert_eq!(
            c.fields.iter().map(|f| f.name.as_str()).collect::<Vec<_>>(),
            ["x", "y", "z", "rgb", "confidence"]
        );
        assert!(!c.is_dense);
        // Pixel (x=1, y=1) of the query frame: world (x, y, 1) becomes (0.5 - y, x, 1.25).
        let i = w + 1;
        let k = 3 * (hw + i);
        let (x, y) = (p.world_points[k], p.world_points[k + 1]);
        assert!((f32_at(&c, i, 0) - (0.5 - y)).abs() < 1e-6);
        assert!((f32_at(&c, i, 1) - x).abs() < 1e-6);
        assert!((f32_at(&c, i, 2) - 1.25).abs() < 1e-6);
        let rgb = &d.query_rgb[3 * i..3 * i + 3];
        let packed = ((rgb[0] as u32) << 16) | ((rgb[1] as u32) << 8) | rgb[2] as u32;
        assert_eq!(f32_at(&c, i, 3).to_bits(), packed);
        // Row 0 is low confidence: NaN coordinates, the confidence kept.
        assert!(f32_at(&c, 1, 0).is_nan());
        assert_eq!(f32_at(&c, 1, 4), 1.0);

        let m = d.motion_message(Header::default()).unwrap();
        assert_eq!(m.point_step, 28);
        assert_eq!(m.fields[3].name, "dx");
        // The plane model's motion is +0.01 x per step; rotated 90° about z it is +0.01 y.
        assert!(f32_at(&m, i, 3).abs() < 1e-7 && (f32_at(&m, i, 4) - 0.01).abs() < 1e-7);
        // The infinite point of frame 0 is masked in the motion field.
        assert!(f32_at(&m, 7, 0).is_nan() && f32_at(&m, 7, 6) == 3.0);

        let depth = d.depth_message(Header::default());
        assert_eq!((depth.encoding.as_str(), depth.step), ("32FC1", 16));
        let px = |j: usize| f32::from_le_bytes(depth.data[4 * j..4 * j + 4].try_into().unwrap());
        assert!(px(0).is_nan());
        assert_eq!(px(i), 1.0);
    }

    #[test]
    fn a_quantile_keeps_that_share_of_the_query_frame_in_every_output() {
        let mut d = dense_source();
        let hw = d.height * d.width;
        // Graded confidences on the query frame (frame 1) and on the motion source (frame 0).
        for i in 0..hw {
            d.prediction.world_points_conf[hw + i] = 1.0 + i as f32 / 100.0;
            d.prediction.depth_conf[hw + i] = 2.0 - i as f32 / 100.0;
            d.prediction.world_points_conf[i] = 1.0 + i as f32 / 100.0;
            d.prediction.motion_conf.as_mut().unwrap()[i] = 5.0;
        }
        d.conf_threshold = ConfidenceFilter::Quantile(0.25);
        let finite = |data: &[u8], step: usize| {
            (0..hw)
                .filter(|k| {
                    f32::from_le_bytes(data[k * step..k * step + 4].try_into().unwrap()).is_finite()
                })
                .collect::<Vec<_>>()
        };
        let c = d.points_message(Header::default());
        // 12 pixels, the 3 least confident (0, 1, 2) dropped.
        assert_eq!(finite(&c.data, 20), (3..12).collect::<Vec<_>>());
        let depth = d.depth_message(Header::default());
        // Depth confidence falls with the index: the last 3 go.
        assert_eq!(finite(&depth.data, 4), (0..9).collect::<Vec<_>>());
        let m = d.motion_message(Header::default()).unwrap();
        // Frame 0 pixel 7 is infinite (always NaN); 0, 1, 2 are the least confident.
        assert_eq!(finite(&m.data, 28), [3, 4, 5, 6, 8, 9, 10, 11].to_vec());
        assert!((d.points_cut() - 1.03).abs() < 1e-6);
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
        assert!(d.motion_message(Header::default()).is_none());
    }

    #[test]
    fn markers_follow_the_track_ids() {
        use crate::msgs::dept3r::Track;
        let p = Point::default();
        let track = |id: u64, n: usize| Track {
            id,
            positions: vec![p; n],
            ..Default::default()
        };
        let run = crate::pipeline::tracks::RunTracks {
            tracks: vec![track(7, 2), track(9, 1)],
            ended: vec![3],
        };
        let m = track_markers(&Header::default(), &run, true, 0.01);
        let actions: Vec<(i32, i32)> = m.markers.iter().map(|m| (m.id, m.action)).collect();
        assert_eq!(
            actions,
            [
                (0, Marker::DELETEALL),
                (3, Marker::DELETE),
                (7, Marker::ADD),
                (9, Marker::DELETE)
            ]
        );
        assert_eq!(m.markers[2].type_, Marker::LINE_STRIP);
        assert_eq!(m.markers[2].pose.orientation.w, 1.0);
        assert_eq!(m.markers[2].color, track_color(7));
        assert_eq!(track_color(5), track_color(5));
        assert_ne!(track_color(5), track_color(6));
    }
}
