//! The track head's correlation lookup without the correlation volume.
//!
//! VGGT's tracker (after CoTracker) builds, per pyramid level, the volume of dot products
//! between every track feature and every feature-map pixel, `[N, S, H, W]`, and samples it
//! bilinearly (zero padding, `align_corners=True`) in a `(2r+1)^2` window around each track.
//! Bilinear sampling is linear, so a sampled correlation is the dot product of the track
//! feature with the bilinearly sampled feature map. The taps of one window sit on an integer
//! grid around the centre and share its fractional part, so they need the dot products at only
//! `(2r+2)^2` integer pixels, blended with the same four weights. Memory is the output,
//! `N x S x levels x (2r+1)^2`, with nothing of size `H x W` per track.
//!
//! Feature maps here are channels-last, `[S, H, W, C]`, so one pixel's features are one
//! contiguous row.

use super::threading::chunks_for_each;

/// A pyramid of channels-last feature maps: level 0 as given, each next level a 2x2 average
/// pool (floor) of the one before, as `F.avg_pool2d(kernel_size=2, stride=2)`.
#[derive(Clone, Debug)]
pub struct FeaturePyramid {
    frames: usize,
    channels: usize,
    /// (height, width, data [S, H, W, C]) per level.
    levels: Vec<(usize, usize, Vec<f32>)>,
}

impl FeaturePyramid {
    /// `maps` is `[S, H, W, C]`. Panics never: a level that would be empty is an error.
    pub fn new(
        maps: Vec<f32>,
        (frames, height, width, channels): (usize, usize, usize, usize),
        levels: usize,
    ) -> Result<Self, String> {
        if maps.len() != frames * height * width * channels {
            return Err(format!(
                "feature maps hold {} values, not {frames}x{height}x{width}x{channels}",
                maps.len()
            ));
        }
        let mut out = vec![(height, width, maps)];
        for level in 1..levels.max(1) {
            let (h, w, prev) = out.last().expect("level 0 is there");
            let (nh, nw) = (h / 2, w / 2);
            if nh == 0 || nw == 0 {
                return Err(format!(
                    "a {height}x{width} feature map has no pyramid level {level} (it needs sides of at least {})",
                    1usize << level
                ));
            }
            out.push((nh, nw, avg_pool2(prev, (frames, *h, *w, channels))));
        }
        Ok(Self {
            frames,
            channels,
            levels: out,
        })
    }

    pub fn frames(&self) -> usize {
        self.frames
    }

    pub fn channels(&self) -> usize {
        self.channels
    }

    pub fn num_levels(&self) -> usize {
        self.levels.len()
    }

    /// (height, width) of `level`.
    pub fn level_size(&self, level: usize) -> (usize, usize) {
        let (h, w, _) = &self.levels[level];
        (*h, *w)
    }

    /// The channels-last data of `level`.
    pub fn level(&self, level: usize) -> &[f32] {
        &self.levels[level].2
    }

    /// Bilinear samples of level 0 of `frame` at `points` (x, y in level-0 pixels), border
    /// padding and `align_corners=True` (the tracker's `sample_features4d`): `[N, C]`.
    pub fn sample_border(&self, frame: usize, points: &[[f32; 2]]) -> Vec<f32> {
        let (h, w, data) = &self.levels[0];
        let c = self.channels;
        let plane = &data[frame * h * w * c..(frame + 1) * h * w * c];
        let mut out = vec![0f32; points.len() * c];
        for (p, dst) in points.iter().zip(out.chunks_mut(c)) {
            let ix = unnormalize(p[0], *w).clamp(0.0, (*w - 1) as f32);
            let iy = unnormalize(p[1], *h).clamp(0.0, (*h - 1) as f32);
            for (x, y, wgt) in corners(ix, iy, *w, *h) {
                let row = &plane[(y * w + x) * c..(y * w + x + 1) * c];
                for (d, v) in dst.iter_mut().zip(row) {
                    *d += wgt * v;
                }
            }
        }
        out
    }

    /// The correlation features of `n` tracks: for track `i` at frame `s`, its feature
    /// `targets[(i * S + s) * C..]` against every level around `coords[i * S + s]` (x, y in
    /// level-0 pixels), `(2r+1)^2` taps per level, divided by sqrt(C). Output
    /// `[n, S, levels * (2r+1)^2]`, taps ordered as upstream's (x offset outer, y inner).
    pub fn correlate(&self, targets: &[f32], coords: &[[f32; 2]], radius: usize) -> Vec<f32> {
        let s = self.frames;
        let c = self.channels;
        let side = 2 * radius + 1;
        let taps = side * side;
        let per_point = self.levels.len() * taps;
        let points = coords.len();
        debug_assert_eq!(targets.len(), points * c);
        let mut out = vec![0f32; points * per_point];
        let scale = 1.0 / (c as f32).sqrt();
        let work = points * per_point * c;
        chunks_for_each(&mut out, per_point, work, |p, dst| {
            let frame = p % s;
            let target = &targets[p * c..(p + 1) * c];
            let mut grid = vec![0f32; (side + 1) * (side + 1)];
            for (level, (h, w, data)) in self.levels.iter().enumerate() {
                let plane = &data[frame * h * w * c..(frame + 1) * h * w * c];
                let div = (1u32 << level) as f32;
                let cx = coords[p][0] / div;
                let cy = coords[p][1] / div;
                let ax = Axis::new(cx, radius, *w);
                let ay = Axis::new(cy, radius, *h);
                // Dot products on the integer grid the window's corners touch (0 off the map).
                for gx in 0..ax.count {
                    for gy in 0..ay.count {
                        let (Some(x), Some(y)) = (ax.pixel(gx), ay.pixel(gy)) else {
                            grid[gx * (side + 1) + gy] = 0.0;
                            continue;
                        };
                        let row = &plane[(y * w + x) * c..(y * w + x + 1) * c];
                        grid[gx * (side + 1) + gy] = dot(target, row);
                    }
                }
                let level_out = &mut dst[level * taps..(level + 1) * taps];
                for a in 0..side {
                    for b in 0..side {
                        let (x0, x1, wx) = ax.taps(a);
                        let (y0, y1, wy) = ay.taps(b);
                        let g = |gx: usize, gy: usize| grid[gx * (side + 1) + gy];
                        let v = (1.0 - wx) * (1.0 - wy) * g(x0, y0)
                            + wx * (1.0 - wy) * g(x1, y0)
                            + (1.0 - wx) * wy * g(x0, y1)
                            + wx * wy * g(x1, y1);
                        level_out[a * side + b] = v * scale;
                    }
                }
            }
        });
        out
    }
}

/// One axis of a correlation window: the integer pixels its taps touch and their weight.
struct Axis {
    /// Pixel of grid index 0 (may be off the map).
    first: i64,
    /// Fractional part shared by every tap.
    frac: f32,
    /// Grid points the window touches: 2r+2, or 1 on a one-pixel axis.
    count: usize,
    size: usize,
    /// A one-pixel axis: grid_sample's align_corners mapping sends every coordinate to 0.
    degenerate: bool,
}

impl Axis {
    fn new(centre: f32, radius: usize, size: usize) -> Self {
        if size == 1 {
            return Self {
                first: 0,
                frac: 0.0,
                count: 1,
                size,
                degenerate: true,
            };
        }
        let centre = unnormalize(centre, size);
        let base = centre.floor();
        Self {
            first: base as i64 - radius as i64,
            frac: centre - base,
            count: 2 * radius + 2,
            size,
            degenerate: false,
        }
    }

    /// The map pixel of grid index `g`, if on the map.
    fn pixel(&self, g: usize) -> Option<usize> {
        let p = self.first + g as i64;
        (p >= 0 && (p as usize) < self.size).then_some(p as usize)
    }

    /// Grid indices of tap `t`'s two corners and the weight of the second.
    fn taps(&self, t: usize) -> (usize, usize, f32) {
        if self.degenerate {
            (0, 0, 0.0)
        } else {
            (t, t + 1, self.frac)
        }
    }
}

/// grid_sample's round trip through normalised coordinates (`align_corners=True`): the
/// identity up to rounding, except that a one-pixel axis maps everything to 0.
fn unnormalize(x: f32, size: usize) -> f32 {
    if size <= 1 {
        return 0.0;
    }
    let span = (size - 1) as f32;
    let n = x * (2.0 / span) - 1.0;
    (n + 1.0) / 2.0 * span
}

/// The four bilinear corners of (ix, iy) that lie on a w x h map, with their weights.
fn corners(ix: f32, iy: f32, w: usize, h: usize) -> impl Iterator<Item = (usize, usize, f32)> {
    let x0 = ix.floor();
    let y0 = iy.floor();
    let (fx, fy) = (ix - x0, iy - y0);
    let (x0, y0) = (x0 as i64, y0 as i64);
    [
        (x0, y0, (1.0 - fx) * (1.0 - fy)),
        (x0 + 1, y0, fx * (1.0 - fy)),
        (x0, y0 + 1, (1.0 - fx) * fy),
        (x0 + 1, y0 + 1, fx * fy),
    ]
    .into_iter()
    .filter(move |&(x, y, _)| x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h)
    .map(|(x, y, wgt)| (x as usize, y as usize, wgt))
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    // Eight independent partial sums, so the loop vectorises without reassociation.
    let mut acc = [0f32; 8];
    let mut ca = a.chunks_exact(8);
    let mut cb = b.chunks_exact(8);
    for (x, y) in (&mut ca).zip(&mut cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    acc.iter().sum::<f32>() + tail
}

fn avg_pool2(src: &[f32], (s, h, w, c): (usize, usize, usize, usize)) -> Vec<f32> {
    let (nh, nw) = (h / 2, w / 2);
    let mut out = vec![0f32; s * nh * nw * c];
    for f in 0..s {
        for y in 0..nh {
            for x in 0..nw {
                let at = |yy: usize, xx: usize| &src[((f * h + yy) * w + xx) * c..][..c];
                let (a, b) = (at(2 * y, 2 * x), at(2 * y, 2 * x + 1));
                let (d, e) = (at(2 * y + 1, 2 * x), at(2 * y + 1, 2 * x + 1));
                let dst = &mut out[((f * nh + y) * nw + x) * c..][..c];
                for k in 0..c {
                    dst[k] = (a[k] + b[k] + d[k] + e[k]) / 4.0;
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(seed: u64, n: usize) -> Vec<f32> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    /// grid_sample on one [H, W] plane, bilinear, zero padding, align_corners=True.
    fn grid_sample_zeros(plane: &[f32], h: usize, w: usize, x: f32, y: f32) -> f32 {
        let ix = unnormalize(x, w);
        let iy = unnormalize(y, h);
        corners(ix, iy, w, h)
            .map(|(px, py, wgt)| wgt * plane[py * w + px])
            .sum()
    }

    /// The volume form, as upstream computes it: the full [H, W] correlation of each track's
    /// feature per level, sampled at every tap.
    fn correlate_by_volume(
        pyr: &FeaturePyramid,
        targets: &[f32],
        coords: &[[f32; 2]],
        r: usize,
    ) -> Vec<f32> {
        let (s, c) = (pyr.frames(), pyr.channels());
        let side = 2 * r + 1;
        let mut out = Vec::new();
        for (p, xy) in coords.iter().enumerate() {
            let f = p % s;
            let t = &targets[p * c..(p + 1) * c];
            for level in 0..pyr.num_levels() {
                let (h, w) = pyr.level_size(level);
                let data = &pyr.level(level)[f * h * w * c..(f + 1) * h * w * c];
                let volume: Vec<f32> = (0..h * w)
                    .map(|i| {
                        t.iter()
                            .zip(&data[i * c..(i + 1) * c])
                            .map(|(a, b)| a * b)
                            .sum::<f32>()
                            / (c as f32).sqrt()
                    })
                    .collect();
                let div = (1u32 << level) as f32;
                for a in 0..side {
                    for b in 0..side {
                        let x = xy[0] / div + (a as f32 - r as f32);
                        let y = xy[1] / div + (b as f32 - r as f32);
                        out.push(grid_sample_zeros(&volume, h, w, x, y));
                    }
                }
            }
        }
        out
    }

    #[test]
    fn sampled_features_equal_the_sampled_volume_including_zero_padding() {
        let (s, h, w, c) = (2, 16, 12, 10);
        let levels = 4; // the last level is 2x1: a one-pixel axis
        let pyr = FeaturePyramid::new(lcg(1, s * h * w * c), (s, h, w, c), levels).unwrap();
        assert_eq!(pyr.level_size(3), (2, 1));
        // Tracks inside, on the border, off the map on each side, far off, and on integers.
        let coords = vec![
            [3.3, 4.7],
            [0.0, 0.0],
            [11.0, 15.0],
            [-2.6, 7.1],
            [13.9, -1.2],
            [40.0, 40.0],
            [5.0, 6.0],
            [6.5, 14.25],
        ];
        let points = coords.len();
        let targets = lcg(2, points * c);
        let ours = pyr.correlate(&targets, &coords, 3);
        let theirs = correlate_by_volume(&pyr, &targets, &coords, 3);
        assert_eq!(ours.len(), points * levels * 49);
        let max = ours
            .iter()
            .zip(&theirs)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(max < 1e-5, "max difference {max}");
        // Off the map the correlation is zero (the far track's level-0 window).
        assert!(ours[5 * levels * 49..5 * levels * 49 + 49]
            .iter()
            .all(|&v| v == 0.0));
        // And it is not trivially zero elsewhere.
        assert!(ours[..49].iter().any(|&v| v.abs() > 1e-3));
    }

    #[test]
    fn avg_pool_halves_with_floor() {
        let (s, h, w, c) = (1, 5, 3, 2);
        let maps: Vec<f32> = (0..s * h * w * c).map(|i| i as f32).collect();
        let pyr = FeaturePyramid::new(maps, (s, h, w, c), 2).unwrap();
        assert_eq!(pyr.level_size(1), (2, 1));
        // Level 1 pixel (0, 0): mean of pixels (0,0), (0,1), (1,0), (1,1), channel 0.
        let mean = (0.0 + 2.0 + 6.0 + 8.0) / 4.0;
        assert_eq!(pyr.level(1)[0], mean);
    }

    #[test]
    fn too_small_a_map_for_the_levels_is_an_error_naming_it() {
        let err = FeaturePyramid::new(vec![0.0; 4 * 4], (1, 4, 4, 1), 4).unwrap_err();
        assert!(err.contains("4x4") && err.contains("level 3"), "{err}");
    }

    #[test]
    fn border_sampling_clamps_and_interpolates() {
        let (h, w) = (2, 3);
        let maps: Vec<f32> = (0..h * w).map(|i| i as f32).collect();
        let pyr = FeaturePyramid::new(maps, (1, h, w, 1), 1).unwrap();
        let v = pyr.sample_border(0, &[[0.5, 0.5], [-5.0, 0.0], [9.0, 9.0]]);
        assert!((v[0] - 2.0).abs() < 1e-6, "{v:?}"); // mean of 0, 1, 3, 4
        assert_eq!(v[1], 0.0);
        assert_eq!(v[2], 5.0);
    }
}
