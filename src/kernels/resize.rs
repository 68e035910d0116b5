//! The two-tap bilinear resize (align_corners=True) of the DPT heads' upsampling, for CPU
//! inference.

use candle_core::{Result, Tensor};

use super::f32_contiguous;
use super::threading::chunks_for_each;

/// Source taps of bilinear align_corners=True along one axis: (i0, i1, weight of i1).
fn bilinear_taps(n_in: usize, n_out: usize) -> Vec<(usize, usize, f32)> {
    let scale = if n_out > 1 {
        (n_in as f64 - 1.0) / (n_out as f64 - 1.0)
    } else {
        0.0
    };
    (0..n_out)
        .map(|i| {
            let src = scale * i as f64;
            let i0 = (src.floor() as usize).min(n_in - 1);
            let i1 = (i0 + 1).min(n_in - 1);
            (i0, i1, (src - i0 as f64) as f32)
        })
        .collect()
}

/// Bilinear (align_corners=True) resize of [N, C, H, W] with two taps per axis: the inference
/// fast path of the model's matrix-form bilinear resize (the dense matrices cost ~30 GFLOP per DPT head and
/// frame at 518², the taps ~0.1).
struct BilinearTaps {
    out_h: usize,
    out_w: usize,
}

impl candle_core::CustomOp1 for BilinearTaps {
    fn name(&self) -> &'static str {
        "bilinear-align-corners-taps"
    }

    fn cpu_fwd(
        &self,
        s: &candle_core::CpuStorage,
        l: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let x = f32_contiguous(s, l, "bilinear taps: input")?;
        let (n, c, h, w) = l.shape().dims4()?;
        let (oh, ow) = (self.out_h, self.out_w);
        let rows = bilinear_taps(h, oh);
        let cols = bilinear_taps(w, ow);
        // Not zeroed first (a calloc of reused heap memory is a memset on one thread, 137 MB
        // for the heads' last upsampling): every element is written below.
        let len = n * c * oh * ow;
        let mut out: Vec<f32> = Vec::with_capacity(len);
        let spare = &mut out.spare_capacity_mut()[..len];
        chunks_for_each(spare, oh * ow, len, |i, dst| {
            let src = &x[i * h * w..(i + 1) * h * w];
            let mut tmp = vec![0f32; w];
            for (y, &(y0, y1, ly)) in rows.iter().enumerate() {
                let (r0, r1) = (&src[y0 * w..(y0 + 1) * w], &src[y1 * w..(y1 + 1) * w]);
                for ((t, a), b) in tmp.iter_mut().zip(r0).zip(r1) {
                    *t = a + (b - a) * ly;
                }
                let drow = &mut dst[y * ow..(y + 1) * ow];
                for (d, &(x0, x1, lx)) in drow.iter_mut().zip(&cols) {
                    d.write(tmp[x0] + (tmp[x1] - tmp[x0]) * lx);
                }
            }
        });
        // SAFETY: each chunk is one output plane, and its oh rows of ow columns were written.
        unsafe { out.set_len(len) };
        Ok((
            candle_core::CpuStorage::F32(out),
            candle_core::Shape::from((n, c, oh, ow)),
        ))
    }
}

/// Bilinear (align_corners=True) resize of an f32 CPU tensor [N, C, H, W] to
/// [N, C, out_h, out_w], two taps per axis. Inference only.
pub fn resize_bilinear_taps(x: &Tensor, out_h: usize, out_w: usize) -> Result<Tensor> {
    x.contiguous()?
        .apply_op1_no_bwd(&BilinearTaps { out_h, out_w })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::test_util::{all_finite, max_abs_diff, poison_heap};
    use candle_core::Device;

    /// The output starts uninitialised; every element must be written.
    #[test]
    fn bilinear_writes_every_output_element() {
        let x = Tensor::randn(0f32, 1.0, (2, 3, 5, 7), &Device::Cpu).unwrap();
        for (oh, ow) in [(10, 14), (9, 13), (3, 4)] {
            poison_heap(2 * 3 * oh * ow);
            let y = resize_bilinear_taps(&x, oh, ow).unwrap();
            assert!(all_finite(&y), "{oh}x{ow}");
        }
    }

    #[test]
    fn two_taps_match_candle_upsample_bilinear() {
        let dev = Device::Cpu;
        for (h, w, oh, ow) in [(5, 7, 9, 12), (4, 4, 8, 8), (6, 6, 3, 4), (5, 7, 5, 7)] {
            let x = Tensor::randn(0f32, 1.0, (2, 3, h, w), &dev).unwrap();
            let ours = resize_bilinear_taps(&x, oh, ow).unwrap();
            let theirs = x.upsample_bilinear2d(oh, ow, true).unwrap();
            let d = max_abs_diff(&ours, &theirs);
            assert!(d < 1e-5, "{h}x{w} -> {oh}x{ow}: {d}");
        }
    }
}
