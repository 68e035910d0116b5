//! Image-space resizes as separable interpolation matrices.
//!
//! Both resizes VGGT needs are linear and separable, so each is a pair of small matrices
//! `A_h` [out_h, in_h] and `A_w` [out_w, in_w] with `Y = A_h X A_w^T` per channel. That form is
//! exact, has a backward pass for free (candle 0.11's `upsample_bilinear2d` has none) and is a
//! plain matmul, which is what the CPU does fastest.

use candle_core::{Device, Result, Tensor};

use crate::kernels::Backend;

/// Row-major [n_out, n_in] weights of PyTorch's antialiased bicubic resize
/// (`interpolate(mode="bicubic", antialias=True, align_corners=False)`): Keys cubic with
/// a = -0.5, support widened by the scale on downsampled axes, window clipped at the borders and
/// renormalised. With `n_in == n_out` it is the identity.
pub fn bicubic_antialias_weights(n_in: usize, n_out: usize) -> Vec<f64> {
    let a = -0.5f64;
    let cubic = |x: f64| {
        let t = x.abs();
        if t < 1.0 {
            ((a + 2.0) * t - (a + 3.0)) * t * t + 1.0
        } else if t < 2.0 {
            (((t - 5.0) * t + 8.0) * t - 4.0) * a
        } else {
            0.0
        }
    };
    let scale = n_in as f64 / n_out as f64;
    let support = if scale >= 1.0 { 2.0 * scale } else { 2.0 };
    let inv = if scale >= 1.0 { 1.0 / scale } else { 1.0 };
    let mut m = vec![0.0; n_out * n_in];
    for i in 0..n_out {
        let center = scale * (i as f64 + 0.5);
        let lo = ((center - support + 0.5).trunc() as i64).max(0) as usize;
        let hi = ((center + support + 0.5).trunc() as i64).min(n_in as i64) as usize;
        let ws: Vec<f64> = (lo..hi)
            .map(|j| cubic((j as f64 - center + 0.5) * inv))
            .collect();
        let total: f64 = ws.iter().sum();
        for (j, w) in (lo..hi).zip(ws) {
            m[i * n_in + j] = if total != 0.0 { w / total } else { 0.0 };
        }
    }
    m
}

/// Row-major [n_out, n_in] weights of bilinear interpolation with `align_corners=True`: output
/// sample i reads input position `i * (n_in - 1) / (n_out - 1)` (0 when `n_out == 1`).
pub fn bilinear_align_corners_weights(n_in: usize, n_out: usize) -> Vec<f64> {
    let mut m = vec![0.0; n_out * n_in];
    let scale = if n_out > 1 {
        (n_in as f64 - 1.0) / (n_out as f64 - 1.0)
    } else {
        0.0
    };
    for i in 0..n_out {
        let src = scale * i as f64;
        let i0 = (src.floor() as usize).min(n_in - 1);
        let i1 = (i0 + 1).min(n_in - 1);
        let l = src - i0 as f64;
        m[i * n_in + i0] += 1.0 - l;
        m[i * n_in + i1] += l;
    }
    m
}

/// A separable 2D resize from (in_h, in_w) to (out_h, out_w).
#[derive(Clone, Debug)]
pub struct Resize2d {
    /// [out_h, in_h]
    rows: Tensor,
    /// [in_w, out_w] (already transposed for a right multiplication)
    cols_t: Tensor,
    out_h: usize,
    out_w: usize,
}

impl Resize2d {
    pub fn from_weights(
        rows: Vec<f64>,
        cols: Vec<f64>,
        (in_h, in_w): (usize, usize),
        (out_h, out_w): (usize, usize),
        dev: &Device,
    ) -> Result<Self> {
        let rows = Tensor::from_vec(
            rows.into_iter().map(|v| v as f32).collect::<Vec<_>>(),
            (out_h, in_h),
            dev,
        )?;
        let cols_t = Tensor::from_vec(
            cols.into_iter().map(|v| v as f32).collect::<Vec<_>>(),
            (out_w, in_w),
            dev,
        )?
        .t()?
        .contiguous()?;
        Ok(Self {
            rows,
            cols_t,
            out_h,
            out_w,
        })
    }

    /// Bilinear, align_corners=True.
    pub fn bilinear(input: (usize, usize), output: (usize, usize), dev: &Device) -> Result<Self> {
        Self::from_weights(
            bilinear_align_corners_weights(input.0, output.0),
            bilinear_align_corners_weights(input.1, output.1),
            input,
            output,
            dev,
        )
    }

    /// Antialiased bicubic (a = -0.5), align_corners=False.
    pub fn bicubic_antialias(
        input: (usize, usize),
        output: (usize, usize),
        dev: &Device,
    ) -> Result<Self> {
        Self::from_weights(
            bicubic_antialias_weights(input.0, output.0),
            bicubic_antialias_weights(input.1, output.1),
            input,
            output,
            dev,
        )
    }

    /// Resizes the last two axes of `x` [..., in_h, in_w].
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let n = dims.len();
        if n < 2 {
            candle_core::bail!("resize needs at least 2 dims, got {:?}", dims);
        }
        let (in_h, in_w) = (dims[n - 2], dims[n - 1]);
        let lead: usize = dims[..n - 2].iter().product();
        // Columns: [lead*in_h, in_w] @ [in_w, out_w].
        let y = x
            .contiguous()?
            .reshape((lead * in_h, in_w))?
            .matmul(&self.cols_t)?
            .reshape((lead, in_h, self.out_w))?;
        // Rows: [out_h, in_h] @ [lead][in_h, out_w] as one matmul over the stacked columns.
        let y = y
            .transpose(0, 1)?
            .contiguous()?
            .reshape((in_h, lead * self.out_w))?;
        let y = self
            .rows
            .matmul(&y)?
            .reshape((self.out_h, lead, self.out_w))?
            .transpose(0, 1)?
            .contiguous()?;
        let mut out_dims = dims[..n - 2].to_vec();
        out_dims.push(self.out_h);
        out_dims.push(self.out_w);
        y.reshape(out_dims)
    }
}

/// Bilinear align_corners=True resize of [N, C, H, W]: the two-tap kernel on the CPU (the
/// dense matrices cost ~30 GFLOP per DPT head and frame at 518², the taps ~0.1), with its
/// backward pass when training; the differentiable matrix form on other devices.
pub fn resize_bilinear(x: &Tensor, out_h: usize, out_w: usize, backend: Backend) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    if (h, w) == (out_h, out_w) {
        return Ok(x.clone());
    }
    let f32_input = x.dtype() == candle_core::DType::F32;
    if backend.is_differentiable() && backend.cpu_kernels() && f32_input {
        return crate::kernels::resize_bilinear_taps_differentiable(x, out_h, out_w);
    }
    if backend.host().is_some() && f32_input {
        debug_assert!(
            !x.track_op(),
            "an inference backend got a resize that needs a gradient"
        );
        return crate::kernels::resize_bilinear_taps(x, out_h, out_w);
    }
    Resize2d::bilinear((h, w), (out_h, out_w), x.device())?.forward(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bicubic_identity_when_sizes_match() {
        let m = bicubic_antialias_weights(5, 5);
        for i in 0..5 {
            for j in 0..5 {
                let e = if i == j { 1.0 } else { 0.0 };
                assert!((m[i * 5 + j] - e).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn bicubic_5_to_4_by_hand() {
        // scale 1.25, support 2.5, inv 0.8. Row 0: center 0.625, window [0, 3).
        let m = bicubic_antialias_weights(5, 4);
        let k = |x: f64| {
            let a = -0.5;
            let t = f64::abs(x);
            if t < 1.0 {
                ((a + 2.0) * t - (a + 3.0)) * t * t + 1.0
            } else if t < 2.0 {
                (((t - 5.0) * t + 8.0) * t - 4.0) * a
            } else {
                0.0
            }
        };
        let w: Vec<f64> = (0..3).map(|j| k((j as f64 - 0.625 + 0.5) * 0.8)).collect();
        let s: f64 = w.iter().sum();
        for j in 0..3 {
            assert!((m[j] - w[j] / s).abs() < 1e-12);
        }
        assert_eq!(m[3], 0.0);
        // Every row sums to 1.
        for i in 0..4 {
            let r: f64 = m[i * 5..(i + 1) * 5].iter().sum();
            assert!((r - 1.0).abs() < 1e-12);
        }
    }

    /// align_corners=True keeps both end samples exactly; align_corners=False would not.
    #[test]
    fn bilinear_align_corners_keeps_corners() {
        let m = bilinear_align_corners_weights(3, 5);
        // out 0 = in 0, out 4 = in 2, out 1 = 0.5 in0 + 0.5 in1
        assert_eq!(&m[0..3], &[1.0, 0.0, 0.0]);
        assert_eq!(&m[12..15], &[0.0, 0.0, 1.0]);
        assert!((m[3] - 0.5).abs() < 1e-12 && (m[4] - 0.5).abs() < 1e-12);
        // The align_corners=False value at out 1 would be src = (1+0.5)*0.6-0.5 = 0.4.
        assert!((m[4] - 0.4).abs() > 0.05);
    }

    #[test]
    fn two_tap_kernel_equals_matrix_form() {
        let dev = Device::Cpu;
        for (h, w, oh, ow) in [(5, 7, 9, 12), (4, 4, 8, 8), (3, 5, 1, 1), (6, 6, 3, 4)] {
            let x = Tensor::randn(0f32, 1.0, (2, 3, h, w), &dev).unwrap();
            let fast = resize_bilinear(&x, oh, ow, Backend::select(&dev, false)).unwrap();
            let dense = Resize2d::bilinear((h, w), (oh, ow), &dev)
                .unwrap()
                .forward(&x)
                .unwrap();
            let d = crate::model::max_abs_diff(&fast, &dense);
            assert!(d < 1e-5, "{h}x{w} -> {oh}x{ow}: {d}");
        }
    }

    #[test]
    fn resize_matches_candle_upsample_bilinear() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (2, 3, 5, 7), &dev).unwrap();
        let ours = Resize2d::bilinear((5, 7), (9, 12), &dev)
            .unwrap()
            .forward(&x)
            .unwrap();
        let theirs = x.upsample_bilinear2d(9, 12, true).unwrap();
        let d = crate::model::max_abs_diff(&ours, &theirs);
        assert!(d < 1e-5, "{d}");
    }
}
