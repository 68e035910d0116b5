//! VGGT's 2D rotary position embedding (`RotaryPositionEmbedding2D`, base 100).
//!
//! Each head's channels are split in two halves: the first is rotated by the token's row (y)
//! position, the second by its column (x). Within a half of `d` channels the rotation is the
//! "rotate-half" (NeoX) form, not interleaved pairs:
//! `out = x * cos + cat(-x[d/2:], x[:d/2]) * sin`, with `inv_freq[j] = base^(-2j/d)` and the
//! angle table duplicated over both quarters. Patch (r, c) sits at (r+1, c+1); the special
//! tokens sit at (0, 0), which is no rotation.

use std::sync::Arc;

use candle_core::{Device, Result, Tensor};

use crate::kernels::RopeHost;

/// Per-token cos/sin tables for one token sequence, ready to apply to q and k of shape
/// [B, heads, T, head_dim].
#[derive(Clone, Debug)]
pub struct RopeTables {
    /// [T, half/2] tables of the y and x halves (what candle's fused `rope` takes).
    cos_y: Tensor,
    sin_y: Tensor,
    cos_x: Tensor,
    sin_x: Tensor,
    /// [T, head_dim] duplicated tables for the differentiable path.
    cos_full: Tensor,
    sin_full: Tensor,
    half: usize,
    /// The quarter tables on the host, for the fused CPU attention.
    host: Arc<RopeHost>,
}

/// Token positions (y, x) of one frame: `special` tokens at (0, 0), then the patch grid
/// row-major at (r+1, c+1).
pub fn frame_positions(special: usize, hp: usize, wp: usize) -> Vec<(u32, u32)> {
    let mut pos = vec![(0u32, 0u32); special];
    for r in 0..hp {
        for c in 0..wp {
            pos.push((r as u32 + 1, c as u32 + 1));
        }
    }
    pos
}

impl RopeTables {
    /// Tables for the given positions. `head_dim` must be divisible by 4.
    pub fn new(positions: &[(u32, u32)], head_dim: usize, base: f64, dev: &Device) -> Result<Self> {
        if !head_dim.is_multiple_of(4) {
            candle_core::bail!("2D RoPE needs a head_dim divisible by 4, got {head_dim}");
        }
        let half = head_dim / 2;
        let quarter = half / 2;
        // Upstream: exponents = arange(0, d, 2).float() / d; inv_freq = 1 / base**exponents,
        // then angles = pos * inv_freq in float32.
        let inv_freq: Vec<f32> = (0..quarter)
            .map(|j| 1.0 / (base as f32).powf((2 * j) as f32 / half as f32))
            .collect();
        let t = positions.len();
        let mut tabs = [
            Vec::with_capacity(t * quarter),
            Vec::with_capacity(t * quarter),
            Vec::with_capacity(t * quarter),
            Vec::with_capacity(t * quarter),
        ];
        let mut cos_full = Vec::with_capacity(t * head_dim);
        let mut sin_full = Vec::with_capacity(t * head_dim);
        for &(y, x) in positions {
            let (mut cy, mut sy, mut cx, mut sx) = (vec![], vec![], vec![], vec![]);
            for f in &inv_freq {
                let ay = y as f32 * f;
                let ax = x as f32 * f;
                cy.push(ay.cos());
                sy.push(ay.sin());
                cx.push(ax.cos());
                sx.push(ax.sin());
            }
            tabs[0].extend_from_slice(&cy);
            tabs[1].extend_from_slice(&sy);
            tabs[2].extend_from_slice(&cx);
            tabs[3].extend_from_slice(&sx);
            for (c, s) in [(&cy, &sy), (&cy, &sy), (&cx, &sx), (&cx, &sx)] {
                cos_full.extend_from_slice(c);
                sin_full.extend_from_slice(s);
            }
        }
        let [cy, sy, cx, sx] = tabs;
        let host = Arc::new(RopeHost {
            tokens: t,
            quarter,
            cos_y: cy.clone(),
            sin_y: sy.clone(),
            cos_x: cx.clone(),
            sin_x: sx.clone(),
        });
        Ok(Self {
            cos_y: Tensor::from_vec(cy, (t, quarter), dev)?,
            sin_y: Tensor::from_vec(sy, (t, quarter), dev)?,
            cos_x: Tensor::from_vec(cx, (t, quarter), dev)?,
            sin_x: Tensor::from_vec(sx, (t, quarter), dev)?,
            cos_full: Tensor::from_vec(cos_full, (t, head_dim), dev)?,
            sin_full: Tensor::from_vec(sin_full, (t, head_dim), dev)?,
            half,
            host,
        })
    }

    /// The same per-frame tables repeated for `frames` frames (global attention has no time index).
    pub fn repeat_frames(&self, frames: usize) -> Result<Self> {
        let rep = |t: &Tensor| Tensor::cat(&vec![t.clone(); frames], 0);
        let h = &self.host;
        let rep_host = |v: &Vec<f32>| v.repeat(frames);
        let host = Arc::new(RopeHost {
            tokens: h.tokens * frames,
            quarter: h.quarter,
            cos_y: rep_host(&h.cos_y),
            sin_y: rep_host(&h.sin_y),
            cos_x: rep_host(&h.cos_x),
            sin_x: rep_host(&h.sin_x),
        });
        Ok(Self {
            cos_y: rep(&self.cos_y)?,
            sin_y: rep(&self.sin_y)?,
            cos_x: rep(&self.cos_x)?,
            sin_x: rep(&self.sin_x)?,
            cos_full: rep(&self.cos_full)?,
            sin_full: rep(&self.sin_full)?,
            half: self.half,
            host,
        })
    }

    /// The host tables of the fused CPU attention.
    pub fn host(&self) -> &RopeHost {
        &self.host
    }

    /// Rotates `x` [B, heads, T, head_dim].
    pub fn apply(&self, x: &Tensor, differentiable: bool) -> Result<Tensor> {
        let x = x.to_dtype(self.cos_y.dtype())?;
        if differentiable {
            return self.apply_composed(&x);
        }
        let y_half = x.narrow(3, 0, self.half)?.contiguous()?;
        let x_half = x.narrow(3, self.half, self.half)?.contiguous()?;
        let y_rot = candle_nn::rotary_emb::rope(&y_half, &self.cos_y, &self.sin_y)?;
        let x_rot = candle_nn::rotary_emb::rope(&x_half, &self.cos_x, &self.sin_x)?;
        Tensor::cat(&[y_rot, x_rot], 3)
    }

    /// `x * cos + rotate_half_per_axis(x) * sin` with basic ops (has a backward pass).
    pub fn apply_composed(&self, x: &Tensor) -> Result<Tensor> {
        let q = self.half / 2;
        let part = |i: usize| x.narrow(3, i * q, q);
        let rotated = Tensor::cat(&[part(1)?.neg()?, part(0)?, part(3)?.neg()?, part(2)?], 3)?;
        x.broadcast_mul(&self.cos_full)?
            .add(&rotated.broadcast_mul(&self.sin_full)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn positions_put_specials_at_origin_and_patches_one_based() {
        let p = frame_positions(5, 2, 3);
        assert_eq!(p.len(), 11);
        assert!(p[..5].iter().all(|&v| v == (0, 0)));
        assert_eq!(p[5], (1, 1));
        assert_eq!(p[7], (1, 3));
        assert_eq!(p[8], (2, 1));
    }

    #[test]
    fn fused_and_composed_agree() {
        let dev = Device::Cpu;
        let pos = frame_positions(2, 3, 4);
        let tabs = RopeTables::new(&pos, 16, 100.0, &dev).unwrap();
        let x = Tensor::randn(0f32, 1.0, (2, 3, pos.len(), 16), &dev).unwrap();
        let a = tabs.apply(&x, false).unwrap();
        let b = tabs.apply(&x, true).unwrap();
        let d: f32 = (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_keepdim(3)
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar()
            .unwrap();
        assert!(d < 1e-6, "{d}");
    }

    /// Rotate-half, not interleaved, on the y half first: one hand-computed element.
    #[test]
    fn rotate_half_layout_by_hand() {
        let dev = Device::Cpu;
        // One token at (y=2, x=0); head_dim 8 => half 4, quarter 2, inv_freq = [1, 100^-0.5].
        let tabs = RopeTables::new(&[(2, 0)], 8, 100.0, &dev).unwrap();
        let v: Vec<f32> = (1..=8).map(|i| i as f32).collect();
        let x = Tensor::from_vec(v, (1, 1, 1, 8), &dev).unwrap();
        let out: Vec<f32> = tabs
            .apply(&x, false)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let (c, s) = (2f32.cos(), 2f32.sin());
        // out[0] = x0 cos - x2 sin ; out[2] = x2 cos + x0 sin (pairs j, j+2 inside the y half)
        assert!((out[0] - (1.0 * c - 3.0 * s)).abs() < 1e-5);
        assert!((out[2] - (3.0 * c + 1.0 * s)).abs() < 1e-5);
        // Interleaved pairs would mix channels 0 and 1 instead.
        assert!((out[0] - (1.0 * c - 2.0 * s)).abs() > 1e-2);
        // x half at position 0: untouched.
        assert_eq!(&out[4..], &[5.0, 6.0, 7.0, 8.0]);
    }
}
