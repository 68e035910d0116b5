//! 2D tracks lifted to 3D through the point maps of the same forward pass.

/// Bilinear sample (border clamped) of a `[H, W, 3]` point map at pixel (x, y): the 3D point
/// the map assigns there. Upstream's pixel convention: (0, 0) is the centre of the top-left
/// pixel. A non-finite pixel position gives NaN.
pub fn sample_point_map(map: &[f32], (height, width): (usize, usize), xy: [f32; 2]) -> [f32; 3] {
    if !(xy[0].is_finite() && xy[1].is_finite()) || height == 0 || width == 0 {
        return [f32::NAN; 3];
    }
    let x = xy[0].clamp(0.0, (width - 1) as f32);
    let y = xy[1].clamp(0.0, (height - 1) as f32);
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(width - 1), (y0 + 1).min(height - 1));
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    let at = |xx: usize, yy: usize| &map[(yy * width + xx) * 3..(yy * width + xx) * 3 + 3];
    std::array::from_fn(|k| {
        (1.0 - fx) * (1.0 - fy) * at(x0, y0)[k]
            + fx * (1.0 - fy) * at(x1, y0)[k]
            + (1.0 - fx) * fy * at(x0, y1)[k]
            + fx * fy * at(x1, y1)[k]
    })
}

/// Lifts `tracks` `[S, N, 2]` (pixels) through `world_points` `[S, H, W, 3]`: each track's
/// point in each frame is that frame's point map at the track's pixel, `[S, N, 3]`.
pub fn lift_tracks(
    world_points: &[f32],
    (frames, height, width): (usize, usize, usize),
    tracks: &[[f32; 2]],
) -> Vec<[f32; 3]> {
    let n = tracks.len() / frames.max(1);
    let plane = height * width * 3;
    (0..frames * n)
        .map(|i| {
            let f = i / n;
            sample_point_map(
                &world_points[f * plane..(f + 1) * plane],
                (height, width),
                tracks[i],
            )
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_interpolate_clamp_and_follow_the_frame() {
        // 2 frames of 2x3 maps: point = (x, y, frame).
        let (s, h, w) = (2, 2, 3);
        let mut map = Vec::new();
        for f in 0..s {
            for y in 0..h {
                for x in 0..w {
                    map.extend([x as f32, y as f32, f as f32]);
                }
            }
        }
        let tracks = [[0.5, 0.25], [9.0, -3.0], [1.0, 1.0], [f32::NAN, 0.0]];
        let lifted = lift_tracks(&map, (s, h, w), &tracks);
        assert_eq!(lifted[0], [0.5, 0.25, 0.0]);
        assert_eq!(lifted[1], [2.0, 0.0, 0.0]);
        assert_eq!(lifted[2], [1.0, 1.0, 1.0]);
        assert!(lifted[3].iter().all(|v| v.is_nan()));
    }
}
