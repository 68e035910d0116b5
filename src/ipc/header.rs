//! The `#[repr(C)]` user headers of the output services, one type per output so that a consumer
//! that opens the wrong service fails at open with both type names in the error.
//!
//! All four share one 192-byte layout ([`OutputMeta`]); only the type name differs. Other
//! languages declare the same fields in the same order and give the same type name (see
//! `tests/python/ipc_consumer.py`).

use iceoryx2::prelude::ZeroCopySend;

/// Version of the header and payload layouts; bumped on any incompatible change.
pub const LAYOUT_VERSION: u32 = 1;

/// [`OutputMeta::flags`]: the window was reset before this run (camera change or first run).
pub const FLAG_RESET: u32 = 1;

/// [`OutputMeta::scale_convention`]: geometry is at the model's scale, up to an unknown factor
/// (the value of `WindowState::SCALE_UP_TO_FACTOR`).
pub const SCALE_UP_TO_FACTOR: u32 = 0;
/// [`OutputMeta::scale_convention`]: metric geometry.
pub const SCALE_METRIC: u32 = 1;

/// Longest `fields` / `frame_id` text, in bytes (NUL padded, always NUL terminated).
pub const TEXT_LEN: usize = 64;

/// The metadata of one output sample. Byte offsets (little endian on the supported targets):
///
/// | offset | field | type |
/// |---|---|---|
/// | 0 | stamp_sec | i32 |
/// | 4 | stamp_nanosec | u32 |
/// | 8 | sequence | u64 |
/// | 16 | window_index | u64 |
/// | 24 | publish_time_ns | u64 |
/// | 32 | width | u32 |
/// | 36 | height | u32 |
/// | 40 | floats_per_point | u32 |
/// | 44 | scale_convention | u32 |
/// | 48 | flags | u32 |
/// | 52 | layout_version | u32 |
/// | 56 | ref_stamp_sec | i32 |
/// | 60 | ref_stamp_nanosec | u32 |
/// | 64 | fields | [u8; 64] |
/// | 128 | frame_id | [u8; 64] |
///
/// The payload is `width * height * floats_per_point` f32 values, row-major, the fields of a point
/// contiguous.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
pub struct OutputMeta {
    /// Stamp of the query image this output was computed for.
    pub stamp_sec: i32,
    pub stamp_nanosec: u32,
    /// Per-service sample counter of the publisher, from 0.
    pub sequence: u64,
    /// The model run (window) this output belongs to; equal across the services of one run.
    pub window_index: u64,
    /// Wall clock (`CLOCK_REALTIME`, ns since the Unix epoch) just before `send`, for transport
    /// latency; the stamp is the sensor time.
    pub publish_time_ns: u64,
    /// Points per row (tracks: number of tracks).
    pub width: u32,
    /// Rows (tracks: 1).
    pub height: u32,
    /// f32 values per point.
    pub floats_per_point: u32,
    /// [`SCALE_UP_TO_FACTOR`] or [`SCALE_METRIC`].
    pub scale_convention: u32,
    /// Bit set of `FLAG_*`.
    pub flags: u32,
    /// [`LAYOUT_VERSION`].
    pub layout_version: u32,
    /// A second stamp: the source frame of the motion field, the anchor frame of the tracks;
    /// equal to the stamp for points and depth.
    pub ref_stamp_sec: i32,
    pub ref_stamp_nanosec: u32,
    /// Comma-separated field names of one point, NUL padded (tracks: a pattern, see
    /// [`crate::ipc::TRACK_FIELDS`]).
    pub fields: [u8; TEXT_LEN],
    /// Coordinate frame of the geometry (the query camera's optical frame), NUL padded.
    pub frame_id: [u8; TEXT_LEN],
}

impl Default for OutputMeta {
    fn default() -> Self {
        OutputMeta {
            stamp_sec: 0,
            stamp_nanosec: 0,
            sequence: 0,
            window_index: 0,
            publish_time_ns: 0,
            width: 0,
            height: 0,
            floats_per_point: 0,
            scale_convention: SCALE_UP_TO_FACTOR,
            flags: 0,
            layout_version: LAYOUT_VERSION,
            ref_stamp_sec: 0,
            ref_stamp_nanosec: 0,
            fields: [0; TEXT_LEN],
            frame_id: [0; TEXT_LEN],
        }
    }
}

/// Copies `s` into a NUL-padded fixed array, cut at a character boundary so that at least one
/// NUL terminates it.
pub fn text_field(s: &str) -> [u8; TEXT_LEN] {
    let mut out = [0u8; TEXT_LEN];
    let mut n = s.len().min(TEXT_LEN - 1);
    while !s.is_char_boundary(n) {
        n -= 1;
    }
    out[..n].copy_from_slice(&s.as_bytes()[..n]);
    out
}

/// The text of a NUL-padded fixed array (lossy for invalid UTF-8 from a foreign writer).
pub fn text_of(b: &[u8; TEXT_LEN]) -> String {
    let n = b.iter().position(|&c| c == 0).unwrap_or(TEXT_LEN);
    String::from_utf8_lossy(&b[..n]).into_owned()
}

impl OutputMeta {
    /// Number of f32 values the payload must hold.
    pub fn expected_len(&self) -> u64 {
        self.width as u64 * self.height as u64 * self.floats_per_point as u64
    }

    pub fn fields_text(&self) -> String {
        text_of(&self.fields)
    }

    pub fn frame_id_text(&self) -> String {
        text_of(&self.frame_id)
    }

    pub fn reset(&self) -> bool {
        self.flags & FLAG_RESET != 0
    }
}

/// A user header of one output service: a named wrapper around [`OutputMeta`].
///
/// Implement it (with `#[repr(C)]`, `ZeroCopySend` and a unique `#[type_name]`) only to add an
/// output; the iceoryx2 type name is what other processes must match.
pub trait OutputHeader:
    ZeroCopySend + Default + Copy + core::fmt::Debug + Send + Sync + 'static
{
    /// The output's short name, the last component of its service name.
    const OUTPUT: &'static str;
    fn meta(&self) -> &OutputMeta;
    fn meta_mut(&mut self) -> &mut OutputMeta;
    /// The cross-process type name (`#[type_name]`).
    fn header_type_name() -> &'static str {
        // SAFETY: the derive's `type_name` only returns a string constant.
        unsafe { <Self as ZeroCopySend>::type_name() }
    }
}

macro_rules! output_header {
    ($(#[$doc:meta])* $name:ident, $type_name:literal, $output:literal) => {
        $(#[$doc])*
        #[repr(C)]
        #[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
        #[type_name($type_name)]
        pub struct $name {
            pub meta: OutputMeta,
        }

        impl OutputHeader for $name {
            const OUTPUT: &'static str = $output;
            fn meta(&self) -> &OutputMeta {
                &self.meta
            }
            fn meta_mut(&mut self) -> &mut OutputMeta {
                &mut self.meta
            }
        }
    };
}

output_header!(
    /// Header of `<prefix>/<node>/points`: the query frame's organized cloud, 5 floats per point
    /// (`x y z rgb confidence`, rgb as the PCL packed float), NaN xyz for masked pixels.
    PointsHeader,
    "Dept3rPointsHeader",
    "points"
);
output_header!(
    /// Header of `<prefix>/<node>/motion`: the motion field of the source frame, 7 floats per
    /// point (`x y z dx dy dz confidence`).
    MotionHeader,
    "Dept3rMotionHeader",
    "motion"
);
output_header!(
    /// Header of `<prefix>/<node>/depth`: the query frame's depth along z, 1 float per pixel, NaN
    /// where masked.
    DepthHeader,
    "Dept3rDepthHeader",
    "depth"
);
output_header!(
    /// Header of `<prefix>/<node>/tracks`: one "point" per track, `3 + 4·T` floats
    /// (`slot u v` then `x y z confidence` for each of T times from the anchor to the query).
    TracksHeader,
    "Dept3rTracksHeader",
    "tracks"
);

#[cfg(test)]
mod tests {
    use super::*;
    use std::mem::{align_of, offset_of, size_of};

    #[test]
    fn layout_is_the_documented_one() {
        assert_eq!(size_of::<OutputMeta>(), 192);
        assert_eq!(align_of::<OutputMeta>(), 8);
        assert_eq!(size_of::<PointsHeader>(), 192);
        assert_eq!(offset_of!(OutputMeta, publish_time_ns), 24);
        assert_eq!(offset_of!(OutputMeta, layout_version), 52);
        assert_eq!(offset_of!(OutputMeta, ref_stamp_nanosec), 60);
        assert_eq!(offset_of!(OutputMeta, fields), 64);
        assert_eq!(offset_of!(OutputMeta, frame_id), 128);
        assert_eq!(PointsHeader::header_type_name(), "Dept3rPointsHeader");
        assert_eq!(TracksHeader::header_type_name(), "Dept3rTracksHeader");
        assert_eq!(DepthHeader::OUTPUT, "depth");
    }

    #[test]
    fn text_fields_are_terminated_and_cut_at_char_boundaries() {
        let t = text_field("camera_optical");
        assert_eq!(text_of(&t), "camera_optical");
        let long = "é".repeat(40); // 80 bytes
        let t = text_field(&long);
        assert_eq!(t[TEXT_LEN - 1], 0);
        assert_eq!(text_of(&t), "é".repeat(31));
        let mut raw = [b'a'; TEXT_LEN];
        raw[3] = 0xff;
        assert_eq!(text_of(&raw).chars().count(), TEXT_LEN);
    }
}
