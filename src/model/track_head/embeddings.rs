//! The tracker's two sin-cos embeddings, computed on the host for the points that need them.

/// `get_2d_sincos_pos_embed(dim, (H, W))` sampled bilinearly (border padding,
/// `align_corners=True`) at `points` (x, y in feature-map pixels): `[N, dim]`.
///
/// Upstream builds the whole `[dim, H, W]` grid (in float64, then float32) and samples it;
/// only the four grid pixels around each point are needed. Channel layout: the first half
/// encodes x, the second y, each as `dim/4` sines then `dim/4` cosines of `pos * omega_k`,
/// `omega_k = 10000^(-k / (dim/4))`.
pub fn sampled_grid_embedding(
    dim: usize,
    (height, width): (usize, usize),
    points: &[[f32; 2]],
) -> Vec<f32> {
    let quarter = dim / 4;
    let omega: Vec<f64> = (0..quarter)
        .map(|k| 1.0 / 10000f64.powf(k as f64 / quarter as f64))
        .collect();
    let at_pixel = |gx: usize, gy: usize, out: &mut [f32], weight: f32| {
        for (half, pos) in [(0, gx as f64), (1, gy as f64)] {
            let base = half * 2 * quarter;
            for (k, om) in omega.iter().enumerate() {
                let a = pos * om;
                out[base + k] += weight * a.sin() as f32;
                out[base + quarter + k] += weight * a.cos() as f32;
            }
        }
    };
    let mut out = vec![0f32; points.len() * dim];
    for (p, dst) in points.iter().zip(out.chunks_mut(dim)) {
        let ix = border(p[0], width);
        let iy = border(p[1], height);
        let (x0, y0) = (ix.floor(), iy.floor());
        let (fx, fy) = (ix - x0, iy - y0);
        let (x0, y0) = (x0 as usize, y0 as usize);
        for (dx, dy, w) in [
            (0, 0, (1.0 - fx) * (1.0 - fy)),
            (1, 0, fx * (1.0 - fy)),
            (0, 1, (1.0 - fx) * fy),
            (1, 1, fx * fy),
        ] {
            let (x, y) = (x0 + dx, y0 + dy);
            if x < width && y < height {
                at_pixel(x, y, dst, w);
            }
        }
    }
    out
}

/// A coordinate clamped to the map after grid_sample's normalise/unnormalise round trip.
fn border(x: f32, size: usize) -> f32 {
    if size <= 1 {
        return 0.0;
    }
    let span = (size - 1) as f32;
    let n = x * (2.0 / span) - 1.0;
    ((n + 1.0) / 2.0 * span).clamp(0.0, span)
}

/// `get_2d_embedding(flows, c, cat_coords=False)` followed by the two copies of
/// `flows / max_scale` the tracker appends: `[N, 2c + 4]` for `flows` [N, 2].
///
/// For each axis, channel `2k` is `sin(v * d_k)` and `2k+1` is `cos(v * d_k)`, with
/// `d_k = 2k * (1000 / c)` (upstream's linear, not geometric, frequencies).
pub fn flow_embedding(flows: &[[f32; 2]], c: usize, max_scale: f32) -> Vec<f32> {
    let step = (1000.0f64 / c as f64) as f32;
    let div: Vec<f32> = (0..c / 2).map(|k| (2 * k) as f32 * step).collect();
    let width = 2 * c + 4;
    let mut out = vec![0f32; flows.len() * width];
    for (f, dst) in flows.iter().zip(out.chunks_mut(width)) {
        for axis in 0..2 {
            let v = f[axis];
            for (k, d) in div.iter().enumerate() {
                let a = v * d;
                dst[axis * c + 2 * k] = a.sin();
                dst[axis * c + 2 * k + 1] = a.cos();
            }
        }
        let scaled = [f[0] / max_scale, f[1] / max_scale];
        dst[2 * c..2 * c + 2].copy_from_slice(&scaled);
        dst[2 * c + 2..2 * c + 4].copy_from_slice(&scaled);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_embedding_at_a_pixel_is_the_formula() {
        let dim = 8; // quarter 2: omega 1 and 1/100
        let e = sampled_grid_embedding(dim, (4, 5), &[[3.0, 2.0]]);
        let x = 3f64;
        let y = 2f64;
        let want = [
            x.sin(),
            (x / 100.0).sin(),
            x.cos(),
            (x / 100.0).cos(),
            y.sin(),
            (y / 100.0).sin(),
            y.cos(),
            (y / 100.0).cos(),
        ];
        for (a, b) in e.iter().zip(want) {
            assert!((*a as f64 - b).abs() < 1e-6, "{e:?}");
        }
    }

    #[test]
    fn grid_embedding_interpolates_and_clamps() {
        let dim = 4;
        let mid = sampled_grid_embedding(dim, (3, 3), &[[0.5, 0.0]]);
        let a = sampled_grid_embedding(dim, (3, 3), &[[0.0, 0.0]]);
        let b = sampled_grid_embedding(dim, (3, 3), &[[1.0, 0.0]]);
        for k in 0..dim {
            assert!((mid[k] - (a[k] + b[k]) / 2.0).abs() < 1e-6);
        }
        let off = sampled_grid_embedding(dim, (3, 3), &[[-4.0, 9.0]]);
        let corner = sampled_grid_embedding(dim, (3, 3), &[[0.0, 2.0]]);
        assert_eq!(off, corner);
    }

    #[test]
    fn flow_embedding_layout() {
        let e = flow_embedding(&[[0.5, -1.0]], 4, 518.0);
        let step = 250f32;
        assert_eq!(e.len(), 12);
        assert_eq!(e[0], 0f32.sin());
        assert_eq!(e[1], 0f32.cos());
        assert_eq!(e[2], (0.5 * 2.0 * step).sin());
        assert_eq!(e[3], (0.5 * 2.0 * step).cos());
        assert_eq!(e[6], (-2.0 * step).sin());
        assert_eq!(e[8], 0.5 / 518.0);
        assert_eq!(e[11], -1.0 / 518.0);
    }
}
