//! Camera input, from messages to paired frames: the one entry point of the node and the replay.
//!
//! An image arrives as a typed message (the node's DDS subscriptions) or as CDR bytes (a bag);
//! either way it is decoded to RGB here, timed, paired with a CameraInfo by
//! [`CameraInfoSync`], and undistorted by that CameraInfo ([`Rectifier`]). What comes out is an
//! [`Ingested`]: a frame ready for [`Engine::push`](super::Engine::push), or the reason the
//! image was dropped, whose [`cause`](Ingested::cause) is the same key on both paths.

use super::image::{decode_compressed, decode_image, DecodeError, RgbFrame};
use super::limits::ImageLimits;
use super::rectify::{Rectifier, RectifyMode};
use super::sync::{CameraInfoSync, Match, Paired, SyncConfig};
use crate::msgs::sensor::{CameraInfo, CompressedImage, Image};
use crate::msgs::{from_cdr, Header, RosMessage};
use std::time::{Duration, Instant};

/// Drop cause of an image that had to be resolved before any CameraInfo was received.
pub const NO_CAMERA_INFO: &str = "no camera_info received yet";
/// Drop cause of an image whose only CameraInfo candidate is further than `info_max_age`.
pub const STALE_CAMERA_INFO: &str = "camera_info too old";

/// Which image message type a topic carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageKind {
    /// `sensor_msgs/msg/Image`.
    Raw,
    /// `sensor_msgs/msg/CompressedImage`.
    Compressed,
}

impl ImageKind {
    /// The kind of a ROS 2 type name, `None` for anything else.
    pub fn from_type_name(name: &str) -> Option<Self> {
        if name == Image::type_name() {
            Some(ImageKind::Raw)
        } else if name == CompressedImage::type_name() {
            Some(ImageKind::Compressed)
        } else {
            None
        }
    }
}

/// One image message of either type.
#[derive(Debug, Clone, PartialEq)]
pub enum ImageMessage {
    Raw(Image),
    Compressed(CompressedImage),
}

impl ImageMessage {
    /// Deserializes CDR bytes of the given kind.
    pub fn from_cdr(kind: ImageKind, cdr: &[u8]) -> Result<Self, DecodeError> {
        let bad = |e: crate::msgs::CdrError| DecodeError::Message(e.to_string());
        Ok(match kind {
            ImageKind::Raw => ImageMessage::Raw(from_cdr(cdr).map_err(bad)?),
            ImageKind::Compressed => ImageMessage::Compressed(from_cdr(cdr).map_err(bad)?),
        })
    }

    pub fn header(&self) -> &Header {
        match self {
            ImageMessage::Raw(m) => &m.header,
            ImageMessage::Compressed(m) => &m.header,
        }
    }

    /// Decodes the pixels to packed RGB8, refusing an image outside `limits` before allocating.
    pub fn decode(&self, limits: &ImageLimits) -> Result<RgbFrame, DecodeError> {
        match self {
            ImageMessage::Raw(m) => decode_image(m, limits),
            ImageMessage::Compressed(m) => decode_compressed(m, limits),
        }
    }
}

/// A decoded (and, as the CameraInfo and the [`RectifyMode`] say, undistorted) image with the
/// CameraInfo of exactly its pixels: K the rectified intrinsics, D empty, R the identity, no
/// binning or ROI (see [`super::rectify`]).
#[derive(Debug)]
pub struct Frame<T> {
    pub header: Header,
    pub rgb: RgbFrame,
    /// Boxed: CameraInfo is large.
    pub info: Box<CameraInfo>,
    pub how: Match,
    /// Time spent deserializing, decoding and undistorting the image.
    pub decode_time: Duration,
    /// What the caller passed with the image (a log time, nothing).
    pub tag: T,
}

/// What became of an image.
#[derive(Debug)]
pub enum Ingested<T> {
    Frame(Frame<T>),
    /// The message could not be decoded; `header` is `None` when even it was unreadable.
    Undecodable {
        header: Option<Header>,
        error: DecodeError,
        tag: T,
    },
    /// No CameraInfo had been received when the image had to be resolved.
    Unpaired {
        header: Header,
        tag: T,
    },
    /// The latest CameraInfo is further than `info_max_age` from the image (stamp of that
    /// CameraInfo in `info_stamp_ns`).
    StaleInfo {
        header: Header,
        info_stamp_ns: i64,
        tag: T,
    },
}

impl<T> Ingested<T> {
    /// The drop key (a [`DecodeError::cause`] or [`NO_CAMERA_INFO`]); `None` for a frame.
    pub fn cause(&self) -> Option<&'static str> {
        match self {
            Ingested::Frame(_) => None,
            Ingested::Undecodable { error, .. } => Some(error.cause()),
            Ingested::Unpaired { .. } => Some(NO_CAMERA_INFO),
            Ingested::StaleInfo { .. } => Some(STALE_CAMERA_INFO),
        }
    }
}

struct Pending<T> {
    header: Header,
    rgb: RgbFrame,
    decode_time: Duration,
    tag: T,
}

/// The paired image undistorted by its CameraInfo; a CameraInfo that cannot describe the
/// image drops it with the [`CameraInfoError`](super::rectify::CameraInfoError)'s cause.
fn resolve<T>(p: Paired<Pending<T>>, rectifier: &mut Rectifier) -> Ingested<T> {
    match p {
        Paired::Matched {
            image, info, how, ..
        } => {
            let start = Instant::now();
            match rectifier.apply(image.rgb, &info) {
                Ok((rgb, info)) => Ingested::Frame(Frame {
                    header: image.header,
                    rgb,
                    info: Box::new(info),
                    how,
                    decode_time: image.decode_time + start.elapsed(),
                    tag: image.tag,
                }),
                Err(e) => Ingested::Undecodable {
                    header: Some(image.header),
                    error: DecodeError::Camera(e),
                    tag: image.tag,
                },
            }
        }
        Paired::Unpaired { image, .. } => Ingested::Unpaired {
            header: image.header,
            tag: image.tag,
        },
        Paired::Stale {
            image,
            info_stamp_ns,
            ..
        } => Ingested::StaleInfo {
            header: image.header,
            info_stamp_ns,
            tag: image.tag,
        },
    }
}

/// Decoding and CameraInfo pairing of one camera stream; `T` is carried with each image.
pub struct Ingest<T> {
    sync: CameraInfoSync<Pending<T>>,
    limits: ImageLimits,
    rectifier: Rectifier,
}

impl<T> Ingest<T> {
    /// Pairing with `cfg`, images limited to VGGT's input ([`ImageLimits::default`]); a caller
    /// that knows its model gives its limits with [`with_limits`](Self::with_limits).
    /// Undistortion is [`RectifyMode::Auto`] unless [`with_rectify`](Self::with_rectify) says
    /// otherwise.
    pub fn new(cfg: SyncConfig) -> Self {
        Ingest {
            sync: CameraInfoSync::new(cfg),
            limits: ImageLimits::default(),
            rectifier: Rectifier::new(RectifyMode::default()),
        }
    }

    /// Undistorts as `mode` says (the `rectify` parameter and flag).
    pub fn with_rectify(mut self, mode: RectifyMode) -> Self {
        self.rectifier = Rectifier::new(mode);
        self
    }

    /// Refuses images outside `limits` (an [`Ingested::Undecodable`] with the limit's cause).
    pub fn with_limits(mut self, limits: ImageLimits) -> Self {
        self.limits = limits;
        self
    }

    /// [`with_limits`](Self::with_limits) on a running ingest (a model loaded later).
    pub fn set_limits(&mut self, limits: ImageLimits) {
        self.limits = limits;
    }

    pub fn limits(&self) -> &ImageLimits {
        &self.limits
    }

    /// Adds a CameraInfo; returns the waiting image if this is its exact match.
    pub fn push_info(&mut self, info: CameraInfo) -> Option<Ingested<T>> {
        let paired = self.sync.push_info(info)?;
        Some(resolve(paired, &mut self.rectifier))
    }

    /// Decodes an image and pairs it: returns the earlier waiting image if this one resolved it,
    /// this image if it matched at once or could not be decoded (nothing if it waits).
    pub fn push_image(&mut self, msg: &ImageMessage, tag: T) -> Vec<Ingested<T>> {
        self.push_timed(Instant::now(), Ok(msg), tag)
    }

    /// [`push_image`](Self::push_image) for CDR bytes; a malformed message is an
    /// [`Ingested::Undecodable`] with [`DecodeError::Message`].
    pub fn push_cdr(&mut self, kind: ImageKind, cdr: &[u8], tag: T) -> Vec<Ingested<T>> {
        let start = Instant::now();
        match ImageMessage::from_cdr(kind, cdr) {
            Ok(msg) => self.push_timed(start, Ok(&msg), tag),
            Err(error) => self.push_timed(start, Err(error), tag),
        }
    }

    fn push_timed(
        &mut self,
        start: Instant,
        msg: Result<&ImageMessage, DecodeError>,
        tag: T,
    ) -> Vec<Ingested<T>> {
        let msg = match msg {
            Ok(m) => m,
            Err(error) => {
                return vec![Ingested::Undecodable {
                    header: None,
                    error,
                    tag,
                }]
            }
        };
        let header = msg.header().clone();
        let rgb = match msg.decode(&self.limits) {
            Ok(rgb) => rgb,
            Err(error) => {
                return vec![Ingested::Undecodable {
                    header: Some(header),
                    error,
                    tag,
                }]
            }
        };
        let stamp = header.stamp.to_nanos();
        let pending = Pending {
            header,
            rgb,
            decode_time: start.elapsed(),
            tag,
        };
        let rectifier = &mut self.rectifier;
        self.sync
            .push_image(stamp, pending)
            .into_iter()
            .map(|p| resolve(p, rectifier))
            .collect()
    }

    /// Resolves the waiting image with the fallbacks (end of stream).
    pub fn flush(&mut self) -> Option<Ingested<T>> {
        let paired = self.sync.flush()?;
        Some(resolve(paired, &mut self.rectifier))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgs::{to_cdr, Time};

    fn image(encoding: &str, sec: i32) -> Image {
        Image {
            header: Header {
                stamp: Time { sec, nanosec: 0 },
                frame_id: "cam".into(),
            },
            encoding: encoding.into(),
            width: 28,
            height: 14,
            step: 84,
            data: vec![0; 84 * 14],
            ..Default::default()
        }
    }

    fn info(sec: i32) -> CameraInfo {
        let mut i = CameraInfo::centred(Default::default(), 28, 14, 1.0);
        i.header.stamp = Time { sec, nanosec: 0 };
        i
    }

    #[test]
    fn typed_and_cdr_images_pair_alike() {
        let small = ImageLimits::for_model(28, 518);
        let mut a = Ingest::new(SyncConfig::default()).with_limits(small);
        let mut b = Ingest::new(SyncConfig::default()).with_limits(small);
        a.push_info(info(1));
        b.push_info(info(1));
        let msg = image("rgb8", 1);
        let ta = a.push_image(&ImageMessage::Raw(msg.clone()), 7u8);
        let tb = b.push_cdr(ImageKind::Raw, &to_cdr(&msg).unwrap(), 7u8);
        for out in [ta, tb] {
            match out.as_slice() {
                [Ingested::Frame(f)] => {
                    assert_eq!((f.how, f.tag, f.rgb.width), (Match::Exact, 7, 28));
                    assert_eq!(f.header, msg.header);
                }
                other => panic!("{other:?}"),
            }
        }
    }

    #[test]
    fn drop_causes() {
        let mut s = Ingest::new(SyncConfig::default()).with_limits(ImageLimits::for_model(28, 518));
        let out = s.push_cdr(ImageKind::Compressed, &[0, 1, 0, 0, 9], ());
        assert_eq!(out[0].cause(), Some("undecodable image message"));
        let Ingested::Undecodable { error, header, .. } = &out[0] else {
            panic!("{out:?}");
        };
        assert!(header.is_none());
        let text = error.to_string();
        assert_eq!(
            text.matches("undecodable image message").count(),
            1,
            "{text}"
        );
        assert!(s
            .push_image(&ImageMessage::Raw(image("rgb8", 3)), ())
            .is_empty());
        assert_eq!(s.flush().unwrap().cause(), Some(NO_CAMERA_INFO));
        assert!(s.flush().is_none());
    }

    #[test]
    fn images_outside_the_limits_are_dropped_before_their_pixels_are_read() {
        // 28 pixels wide is under VGGT's 65-pixel minimum (over 8x upscaling), fine for a
        // 28-wide model.
        let msg = ImageMessage::Raw(image("rgb8", 1));
        let mut vggt = Ingest::new(SyncConfig::default());
        assert_eq!(vggt.limits(), &ImageLimits::default());
        vggt.push_info(info(1));
        let out = vggt.push_image(&msg, ());
        assert_eq!(out[0].cause(), Some("image too small"), "{out:?}");
        // A header claiming 1 x 100000 with 6 bytes of data: refused by its header fields.
        let mut tall = image("mono8", 2);
        (tall.width, tall.height, tall.step, tall.data) = (1, 100_000, 1, vec![0; 6]);
        let mut small =
            Ingest::new(SyncConfig::default()).with_limits(ImageLimits::for_model(28, 518));
        small.push_info(info(2));
        let out = small.push_cdr(ImageKind::Raw, &to_cdr(&tall).unwrap(), ());
        assert_eq!(out[0].cause(), Some("image too large"), "{out:?}");
        let Ingested::Undecodable { error, header, .. } = &out[0] else {
            panic!("{out:?}");
        };
        assert_eq!(header.as_ref().unwrap().stamp.sec, 2);
        assert!(error.to_string().contains("height 100000"), "{error}");
    }

    #[test]
    fn frames_carry_the_rectified_camera_and_bad_distortion_is_a_drop() {
        let small = ImageLimits::for_model(28, 518);
        let mut s = Ingest::new(SyncConfig::default()).with_limits(small);
        let mut i = info(1);
        i.p[0] = 0.9; // the rectified camera differs from K
        s.push_info(i.clone());
        let out = s.push_image(&ImageMessage::Raw(image("rgb8", 1)), ());
        let [Ingested::Frame(f)] = out.as_slice() else {
            panic!("{out:?}");
        };
        assert_eq!(f.info.k[0], 0.9, "K is P's left 3x3");
        i.header.stamp.sec = 2;
        i.d = vec![0.1, 0.0, 0.0, 0.0, 0.0, 0.0];
        s.push_info(i.clone());
        let out = s.push_image(&ImageMessage::Raw(image("rgb8", 2)), ());
        assert_eq!(out[0].cause(), Some("wrong distortion coefficient count"));
        let Ingested::Undecodable { error, header, .. } = &out[0] else {
            panic!("{out:?}");
        };
        assert_eq!(header.as_ref().unwrap().stamp.sec, 2);
        assert!(error.to_string().contains("has 6"), "{error}");
        // With `off`, D is not read.
        let mut off = Ingest::new(SyncConfig::default())
            .with_limits(small)
            .with_rectify(RectifyMode::Off);
        off.push_info(i);
        let out = off.push_image(&ImageMessage::Raw(image("rgb8", 2)), ());
        assert!(matches!(out.as_slice(), [Ingested::Frame(_)]), "{out:?}");
    }

    #[test]
    fn image_kinds_by_type_name() {
        assert_eq!(
            ImageKind::from_type_name("sensor_msgs/msg/Image"),
            Some(ImageKind::Raw)
        );
        assert_eq!(
            ImageKind::from_type_name("sensor_msgs/msg/CompressedImage"),
            Some(ImageKind::Compressed)
        );
        assert_eq!(
            ImageKind::from_type_name("sensor_msgs/msg/CameraInfo"),
            None
        );
    }
}
