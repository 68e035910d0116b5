//! The raw `sensor_msgs/Image` encodings dept3r reads, and their conversion to packed RGB8.
//!
//! Each conversion is the one cv_bridge makes to `rgb8` (its encoding → `cv::cvtColor` code
//! table), so an image looks here as it looks in `cv_bridge::toCvCopy(msg, "rgb8")`:
//!
//! - `rgb8`, `bgr8`, `rgba8`, `bgra8`, `mono8` (and `8UC1`): channel reordering, alpha dropped,
//!   grey copied to the three channels.
//! - `mono16`, `rgb16`, `bgr16`: `is_bigendian` picks the byte order; each value is scaled to
//!   8 bits as cv_bridge's 16 → 8 bit conversion does (`convertTo(CV_8U, 255/65535)`, rounded
//!   to nearest), which is also what `cvtColorForDisplay` shows without dynamic scaling:
//!   `v8 = round(v16 / 257)`. A fixed scale keeps the colours of consecutive frames comparable,
//!   which a per-frame min/max stretch would not.
//! - `yuv422` / `uyvy` (U Y0 V Y1), `yuv422_yuy2` / `yuyv` (Y0 U Y1 V), `nv21` (a Y plane, then
//!   a half-resolution plane of interleaved V U): OpenCV's `COLOR_YUV2RGB_UYVY`, `_YUY2` and
//!   `_NV21`, i.e. BT.601 with limited range (Y 16..235) in OpenCV's fixed-point arithmetic.
//! - `nv24`: a Y plane, then a full-resolution plane of interleaved U V whose rows are twice
//!   the Y plane's `step` (V4L2's NV24, which sensor_msgs cites). OpenCV has no NV24 code; the
//!   same BT.601 conversion as `nv21` is used, so the two agree on the same samples.
//! - `bayer_rggb8`, `bayer_bggr8`, `bayer_gbrg8`, `bayer_grbg8`: bilinear demosaic, OpenCV's
//!   `COLOR_Bayer{BG,RG,GR,GB}2RGB` (cv_bridge's mapping: OpenCV names a pattern by its second
//!   row). The one-pixel border repeats its inner neighbour, as OpenCV does.
//!
//! Odd sizes: a 4:2:2 row of odd width must hold its last, half-used macropixel (the step is
//! at least `4·ceil(w/2)`); `nv21` of odd width or height has `ceil(w/2) × ceil(h/2)` chroma
//! samples (the last column or row shares the one before). Rows may be padded (`step` larger
//! than the pixels), and the last row needs only its pixels.

/// The encodings [`Encoding::from_name`] knows, as listed in errors and docs.
pub const SUPPORTED: &str = "rgb8, bgr8, rgba8, bgra8, mono8, mono16, rgb16, bgr16, \
    yuv422 (uyvy), yuv422_yuy2 (yuyv), nv21, nv24, bayer_rggb8, bayer_bggr8, bayer_gbrg8, \
    bayer_grbg8";

/// A raw pixel layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    /// 8 bits a channel, `channels` a pixel; `order` picks R, G and B among them.
    Packed8 { channels: usize, order: [usize; 3] },
    /// 16 bits a channel.
    Packed16 { channels: usize, order: [usize; 3] },
    /// 4:2:2, U Y0 V Y1 (`yuv422`, `uyvy`).
    Uyvy,
    /// 4:2:2, Y0 U Y1 V (`yuv422_yuy2`, `yuyv`).
    Yuyv,
    /// 4:2:0 semi-planar, V U.
    Nv21,
    /// 4:4:4 semi-planar, U V.
    Nv24,
    /// An 8-bit colour filter array.
    Bayer(Cfa),
}

/// A Bayer pattern, named by its first two rows' colours (ROS's naming).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cfa {
    Rggb,
    Bggr,
    Gbrg,
    Grbg,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Colour {
    R,
    G,
    B,
}

impl Cfa {
    /// The (row, column) parity of the red sample in each 2x2 cell; blue is opposite.
    fn red_at(self) -> (usize, usize) {
        match self {
            Cfa::Rggb => (0, 0),
            Cfa::Bggr => (1, 1),
            Cfa::Gbrg => (1, 0),
            Cfa::Grbg => (0, 1),
        }
    }

    fn colour(self, x: usize, y: usize) -> Colour {
        let (ry, rx) = self.red_at();
        match ((y & 1) == ry, (x & 1) == rx) {
            (true, true) => Colour::R,
            (false, false) => Colour::B,
            _ => Colour::G,
        }
    }
}

impl Encoding {
    /// The encoding an `encoding` field names; `None` for anything unsupported.
    pub fn from_name(name: &str) -> Option<Self> {
        let p8 = |channels, order| Some(Encoding::Packed8 { channels, order });
        let p16 = |channels, order| Some(Encoding::Packed16 { channels, order });
        match name {
            "rgb8" => p8(3, [0, 1, 2]),
            "bgr8" => p8(3, [2, 1, 0]),
            "rgba8" => p8(4, [0, 1, 2]),
            "bgra8" => p8(4, [2, 1, 0]),
            "mono8" | "8UC1" => p8(1, [0, 0, 0]),
            "mono16" => p16(1, [0, 0, 0]),
            "rgb16" => p16(3, [0, 1, 2]),
            "bgr16" => p16(3, [2, 1, 0]),
            "yuv422" | "uyvy" => Some(Encoding::Uyvy),
            "yuv422_yuy2" | "yuyv" => Some(Encoding::Yuyv),
            "nv21" => Some(Encoding::Nv21),
            "nv24" => Some(Encoding::Nv24),
            "bayer_rggb8" => Some(Encoding::Bayer(Cfa::Rggb)),
            "bayer_bggr8" => Some(Encoding::Bayer(Cfa::Bggr)),
            "bayer_gbrg8" => Some(Encoding::Bayer(Cfa::Gbrg)),
            "bayer_grbg8" => Some(Encoding::Bayer(Cfa::Grbg)),
            _ => None,
        }
    }

    /// The bytes of one row's pixels: the least `step`.
    pub fn row_bytes(&self, width: u32) -> u64 {
        let w = width as u64;
        match *self {
            Encoding::Packed8 { channels, .. } => w * channels as u64,
            Encoding::Packed16 { channels, .. } => 2 * w * channels as u64,
            Encoding::Uyvy | Encoding::Yuyv => 4 * w.div_ceil(2),
            // The chroma rows (V U pairs) use the same step and need an even byte count.
            Encoding::Nv21 => 2 * w.div_ceil(2),
            Encoding::Nv24 | Encoding::Bayer(_) => w,
        }
    }

    /// The bytes `data` must hold for `height` rows of `step`: every plane, the last row of
    /// the last plane only up to its pixels. In u64, so no header can overflow it.
    pub fn data_bytes(&self, width: u32, height: u32, step: u32) -> u64 {
        let (w, h, s) = (width as u64, height as u64, step as u64);
        match *self {
            Encoding::Nv21 => s * (h + h.div_ceil(2) - 1) + 2 * w.div_ceil(2),
            Encoding::Nv24 => s * h + 2 * s * (h - 1) + 2 * w,
            _ => s * (h - 1) + self.row_bytes(width),
        }
    }

    /// Converts to packed RGB8. The caller has checked `width, height > 0`,
    /// `step ≥ row_bytes(width)` and `data.len() ≥ data_bytes(..)`.
    pub fn to_rgb(
        &self,
        data: &[u8],
        width: u32,
        height: u32,
        step: u32,
        big_endian: bool,
    ) -> Vec<u8> {
        let (w, h, step) = (width as usize, height as usize, step as usize);
        let mut out = Vec::with_capacity(w * h * 3);
        match *self {
            Encoding::Packed8 { channels, order } => {
                for row in data.chunks(step).take(h) {
                    for px in row[..w * channels].chunks_exact(channels) {
                        out.extend_from_slice(&[px[order[0]], px[order[1]], px[order[2]]]);
                    }
                }
            }
            Encoding::Packed16 { channels, order } => {
                let value = |b: &[u8]| {
                    let v = if big_endian {
                        u16::from_be_bytes([b[0], b[1]])
                    } else {
                        u16::from_le_bytes([b[0], b[1]])
                    };
                    to_8_bit(v)
                };
                for row in data.chunks(step).take(h) {
                    for px in row[..w * channels * 2].chunks_exact(channels * 2) {
                        for c in order {
                            out.push(value(&px[2 * c..]));
                        }
                    }
                }
            }
            Encoding::Uyvy | Encoding::Yuyv => {
                // Byte offsets of U, Y0, V, Y1 in a macropixel.
                let [u, y0, v, y1] = if *self == Encoding::Uyvy {
                    [0, 1, 2, 3]
                } else {
                    [1, 0, 3, 2]
                };
                for row in data.chunks(step).take(h) {
                    for (i, m) in row[..4 * w.div_ceil(2)].chunks_exact(4).enumerate() {
                        out.extend_from_slice(&yuv_to_rgb(m[y0], m[u], m[v]));
                        if 2 * i + 1 < w {
                            out.extend_from_slice(&yuv_to_rgb(m[y1], m[u], m[v]));
                        }
                    }
                }
            }
            Encoding::Nv21 => {
                let chroma = &data[step * h..];
                for y in 0..h {
                    let luma = &data[y * step..];
                    let vu = &chroma[(y / 2) * step..];
                    for (x, &l) in luma[..w].iter().enumerate() {
                        let c = 2 * (x / 2);
                        out.extend_from_slice(&yuv_to_rgb(l, vu[c + 1], vu[c]));
                    }
                }
            }
            Encoding::Nv24 => {
                let chroma = &data[step * h..];
                for y in 0..h {
                    let luma = &data[y * step..];
                    let uv = &chroma[y * 2 * step..];
                    for (&l, c) in luma[..w].iter().zip(uv.chunks_exact(2)) {
                        out.extend_from_slice(&yuv_to_rgb(l, c[0], c[1]));
                    }
                }
            }
            Encoding::Bayer(cfa) => return demosaic(data, w, h, step, cfa),
        }
        out
    }
}

/// A 16-bit value scaled to 8 bits, rounded to nearest: `round(v · 255 / 65535)`. No value
/// is a tie (`v / 257` is never an integer plus one half), so the rounding mode is moot.
pub fn to_8_bit(v: u16) -> u8 {
    ((v as u32 + 128) / 257) as u8
}

/// OpenCV's BT.601 limited-range YUV → RGB in its fixed-point form (20 fractional bits), as
/// its 4:2:2 and 4:2:0 conversions compute it.
pub fn yuv_to_rgb(y: u8, u: u8, v: u8) -> [u8; 3] {
    const SHIFT: i32 = 20;
    const HALF: i32 = 1 << (SHIFT - 1);
    const CY: i32 = 1_220_542; // 1.164
    const CUB: i32 = 2_116_026; // 2.018
    const CUG: i32 = -409_993; // -0.391
    const CVG: i32 = -852_492; // -0.813
    const CVR: i32 = 1_673_527; // 1.596
    let (u, v) = (u as i32 - 128, v as i32 - 128);
    let luma = (y as i32 - 16).max(0) * CY;
    let sat = |x: i32| (x >> SHIFT).clamp(0, 255) as u8;
    [
        sat(luma + HALF + CVR * v),
        sat(luma + HALF + CVG * v + CUG * u),
        sat(luma + HALF + CUB * u),
    ]
}

/// Bilinear demosaic: at a red or blue sample, green is the mean of the four direct
/// neighbours and the opposite colour the mean of the four diagonal ones; at a green sample,
/// red and blue are the means of the two neighbours of that colour. Means round half up, as
/// OpenCV's. The border repeats the nearest inner pixel; an image under 3 pixels in either
/// direction has no inner pixels and is taken as grey.
fn demosaic(data: &[u8], w: usize, h: usize, step: usize, cfa: Cfa) -> Vec<u8> {
    let mut out = vec![0u8; w * h * 3];
    let at = |x: usize, y: usize| data[y * step + x] as u32;
    if w < 3 || h < 3 {
        for y in 0..h {
            for x in 0..w {
                out[(y * w + x) * 3..][..3].fill(at(x, y) as u8);
            }
        }
        return out;
    }
    let (red_row, _) = cfa.red_at();
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let c = at(x, y);
            let cross = (at(x - 1, y) + at(x + 1, y) + at(x, y - 1) + at(x, y + 1) + 2) >> 2;
            let diag =
                (at(x - 1, y - 1) + at(x + 1, y - 1) + at(x - 1, y + 1) + at(x + 1, y + 1) + 2)
                    >> 2;
            let horizontal = (at(x - 1, y) + at(x + 1, y) + 1) >> 1;
            let vertical = (at(x, y - 1) + at(x, y + 1) + 1) >> 1;
            let rgb = match cfa.colour(x, y) {
                Colour::R => [c, cross, diag],
                Colour::B => [diag, cross, c],
                Colour::G if (y & 1) == red_row => [horizontal, c, vertical],
                Colour::G => [vertical, c, horizontal],
            };
            let o = (y * w + x) * 3;
            for (d, s) in out[o..o + 3].iter_mut().zip(rgb) {
                *d = s as u8;
            }
        }
        let row = y * w * 3;
        out.copy_within(row + 3..row + 6, row);
        out.copy_within(row + (w - 2) * 3..row + (w - 1) * 3, row + (w - 1) * 3);
    }
    let row = w * 3;
    out.copy_within(row..2 * row, 0);
    out.copy_within((h - 2) * row..(h - 1) * row, (h - 1) * row);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rgb(name: &str, w: u32, h: u32, step: u32, data: &[u8], be: bool) -> Vec<u8> {
        let e = Encoding::from_name(name).unwrap();
        assert!(step as u64 >= e.row_bytes(w), "{name}");
        assert!(data.len() as u64 >= e.data_bytes(w, h, step), "{name}");
        e.to_rgb(data, w, h, step, be)
    }

    #[test]
    fn sixteen_bit_values_scale_by_257_in_either_byte_order() {
        assert_eq!(to_8_bit(0), 0);
        assert_eq!(to_8_bit(128), 0);
        assert_eq!(to_8_bit(129), 1);
        assert_eq!(to_8_bit(257 * 200), 200);
        assert_eq!(to_8_bit(65535), 255);
        for v in (0..=65535u32).step_by(97) {
            let exact = v as f64 * 255.0 / 65535.0;
            assert_eq!(to_8_bit(v as u16), exact.round() as u8, "{v}");
        }
        // 2x1 rgb16: (0x1234, 0x5678, 0xffff), (0, 0x8080, 0x0101).
        let le = [
            0x34, 0x12, 0x78, 0x56, 0xff, 0xff, 0, 0, 0x80, 0x80, 0x01, 0x01,
        ];
        let be: Vec<u8> = le.chunks(2).flat_map(|c| [c[1], c[0]]).collect();
        let want = vec![0x12, 0x56, 0xff, 0, 0x80, 0x01];
        assert_eq!(rgb("rgb16", 2, 1, 12, &le, false), want);
        assert_eq!(rgb("rgb16", 2, 1, 12, &be, true), want);
        let bgr = rgb("bgr16", 2, 1, 12, &le, false);
        assert_eq!(bgr, vec![0xff, 0x56, 0x12, 0x01, 0x80, 0]);
        assert_eq!(rgb("mono16", 1, 1, 2, &[0xff, 0x00], true), vec![0xfe; 3]);
    }

    #[test]
    fn yuv_grey_and_primaries() {
        // Limited range: Y 16 is black, 235 white, U = V = 128 no colour.
        assert_eq!(yuv_to_rgb(16, 128, 128), [0, 0, 0]);
        assert_eq!(yuv_to_rgb(0, 128, 128), [0, 0, 0]);
        assert_eq!(yuv_to_rgb(235, 128, 128), [255, 255, 255]);
        assert_eq!(yuv_to_rgb(126, 128, 128), [128, 128, 128]);
        let red = yuv_to_rgb(81, 90, 240);
        assert!(red[0] > 250 && red[1] < 5 && red[2] < 5, "{red:?}");
    }

    #[test]
    fn packed_yuv_orders_and_odd_widths() {
        // Two macropixels; the second's chroma is red.
        let uyvy = [128, 50, 128, 60, 90, 81, 240, 81];
        let yuyv = [50, 128, 60, 128, 81, 90, 81, 240];
        let a = rgb("yuv422", 4, 1, 8, &uyvy, false);
        assert_eq!(a, rgb("uyvy", 4, 1, 8, &uyvy, false));
        assert_eq!(a, rgb("yuv422_yuy2", 4, 1, 8, &yuyv, false));
        assert_eq!(a, rgb("yuyv", 4, 1, 8, &yuyv, false));
        assert_eq!(&a[..3], &yuv_to_rgb(50, 128, 128));
        assert_eq!(&a[9..], &yuv_to_rgb(81, 90, 240));
        // Width 3: the last macropixel is half used; its row still holds all of it.
        let e = Encoding::Uyvy;
        assert_eq!(e.row_bytes(3), 8);
        assert_eq!(rgb("yuv422", 3, 1, 8, &uyvy, false), a[..9].to_vec());
        // Padded rows: two rows of step 12.
        let mut two = uyvy.to_vec();
        two.extend_from_slice(&[9; 4]);
        two.extend_from_slice(&uyvy);
        let b = rgb("yuv422", 4, 2, 12, &two, false);
        assert_eq!(&b[..12], &a[..]);
        assert_eq!(&b[12..], &a[..]);
    }

    #[test]
    fn semi_planar_layouts() {
        // nv21 3x3 (odd both ways), step 4: a Y plane of 3 rows, then 2 chroma rows of V U.
        let mut d = vec![0u8; 4 * 3 + 4 * 2];
        for y in 0..3 {
            for x in 0..3 {
                d[y * 4 + x] = (20 + 10 * (y * 3 + x)) as u8;
            }
        }
        let chroma = [[(200, 60), (100, 120)], [(128, 128), (30, 220)]]; // (V, U)
        for (cy, row) in chroma.iter().enumerate() {
            for (cx, (v, u)) in row.iter().enumerate() {
                d[12 + cy * 4 + 2 * cx] = *v;
                d[12 + cy * 4 + 2 * cx + 1] = *u;
            }
        }
        let e = Encoding::Nv21;
        assert_eq!(e.data_bytes(3, 3, 4), 4 * 4 + 4);
        let out = rgb("nv21", 3, 3, 4, &d, false);
        for y in 0..3 {
            for x in 0..3 {
                let (v, u) = chroma[y / 2][x / 2];
                let want = yuv_to_rgb(d[y * 4 + x], u, v);
                assert_eq!(&out[(y * 3 + x) * 3..][..3], &want, "{x},{y}");
            }
        }
        // nv24 2x2, step 3: a chroma row is 6 bytes (twice the step) of U V.
        let d = [
            50, 60, 0, 70, 80, 0, // Y
            10, 20, 30, 40, 0, 0, 50, 60, 70, 80, // U V, the last row without padding
        ];
        assert_eq!(Encoding::Nv24.data_bytes(2, 2, 3), 6 + 6 + 4);
        let out = rgb("nv24", 2, 2, 3, &d, false);
        assert_eq!(&out[..3], &yuv_to_rgb(50, 10, 20));
        assert_eq!(&out[3..6], &yuv_to_rgb(60, 30, 40));
        assert_eq!(&out[6..9], &yuv_to_rgb(70, 50, 60));
        assert_eq!(&out[9..], &yuv_to_rgb(80, 70, 80));
    }

    #[test]
    fn bayer_patterns_recover_a_flat_colour() {
        // A uniform scene (R, G, B) = (200, 100, 50) sampled by each pattern demosaics back to it
        // everywhere, border included.
        let (w, h) = (6usize, 5usize);
        for (name, cfa) in [
            ("bayer_rggb8", Cfa::Rggb),
            ("bayer_bggr8", Cfa::Bggr),
            ("bayer_gbrg8", Cfa::Gbrg),
            ("bayer_grbg8", Cfa::Grbg),
        ] {
            let mut d = vec![0u8; w * h];
            for y in 0..h {
                for x in 0..w {
                    d[y * w + x] = match cfa.colour(x, y) {
                        Colour::R => 200,
                        Colour::G => 100,
                        Colour::B => 50,
                    };
                }
            }
            let out = rgb(name, w as u32, h as u32, w as u32, &d, false);
            for px in out.chunks_exact(3) {
                assert_eq!(px, [200, 100, 50], "{name}");
            }
        }
        // Under 3 pixels high: grey from the raw samples, no panic.
        assert_eq!(
            rgb("bayer_rggb8", 2, 1, 2, &[7, 9], false),
            vec![7, 7, 7, 9, 9, 9]
        );
    }

    #[test]
    fn unknown_names_are_none() {
        for name in [
            "16UC1",
            "32FC1",
            "bgra16",
            "nv12",
            "bayer_rggb16",
            "RGB8",
            "",
        ] {
            assert!(Encoding::from_name(name).is_none(), "{name}");
        }
    }
}
