//! The two-tap bilinear resize (align_corners=True) of the DPT heads' upsampling, for CPU
//! inference and, with its backward pass, for training.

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

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (_, _, in_h, in_w) = arg.dims4()?;
        let g = grad
            .contiguous()?
            .apply_op1_no_bwd(&BilinearTapsAdjoint { in_h, in_w })?;
        Ok(Some(g))
    }
}

/// The adjoint of [`BilinearTaps`]: each output gradient goes back to the (up to) four input
/// pixels it was read from, with the same weights. [N, C, out_h, out_w] -> [N, C, H, W].
struct BilinearTapsAdjoint {
    in_h: usize,
    in_w: usize,
}

impl candle_core::CustomOp1 for BilinearTapsAdjoint {
    fn name(&self) -> &'static str {
        "bilinear-align-corners-taps-backward"
    }

    fn cpu_fwd(
        &self,
        s: &candle_core::CpuStorage,
        l: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let g = f32_contiguous(s, l, "bilinear taps backward: gradient")?;
        let (n, c, oh, ow) = l.shape().dims4()?;
        let (h, w) = (self.in_h, self.in_w);
        let rows = bilinear_taps(h, oh);
        let cols = bilinear_taps(w, ow);
        let len = n * c * h * w;
        let mut out = vec![0f32; len];
        chunks_for_each(&mut out, (h * w).max(1), n * c * oh * ow, |i, dst| {
            let src = &g[i * oh * ow..(i + 1) * oh * ow];
            let mut tmp = vec![0f32; w];
            for (y, &(y0, y1, ly)) in rows.iter().enumerate() {
                // Columns: the gradient of this output row on the intermediate row.
                tmp.iter_mut().for_each(|t| *t = 0.0);
                for (&gv, &(x0, x1, lx)) in src[y * ow..(y + 1) * ow].iter().zip(&cols) {
                    tmp[x0] += gv * (1.0 - lx);
                    tmp[x1] += gv * lx;
                }
                // Rows: the intermediate row was read from input rows y0 and y1.
                for (d, &t) in dst[y0 * w..(y0 + 1) * w].iter_mut().zip(&tmp) {
                    *d += t * (1.0 - ly);
                }
                for (d, &t) in dst[y1 * w..(y1 + 1) * w].iter_mut().zip(&tmp) {
                    *d += t * ly;
                }
            }
        });
        Ok((
            candle_core::CpuStorage::F32(out),
            candle_core::Shape::from((n, c, h, w)),
        ))
    }
}

/// Bilinear (align_corners=True) resize of an f32 CPU tensor [N, C, H, W] to
/// [N, C, out_h, out_w], two taps per axis. Inference only.
pub fn resize_bilinear_taps(x: &Tensor, out_h: usize, out_w: usize) -> Result<Tensor> {
    x.contiguous()?
        .apply_op1_no_bwd(&BilinearTaps { out_h, out_w })
}

/// [`resize_bilinear_taps`] with a backward pass (training): the matrix form's dense
/// interpolation matrices cost ~100x the multiply-adds of the taps at the heads' last
/// upsampling, forward and backward.
pub fn resize_bilinear_taps_differentiable(
    x: &Tensor,
    out_h: usize,
    out_w: usize,
) -> Result<Tensor> {
    x.contiguous()?.apply_op1(BilinearTaps { out_h, out_w })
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

    /// The backward pass against the gradient of candle's composed form (the dense
    /// interpolation matrices) and against finite differences, up and down in size.
    #[test]
    fn the_backward_pass_matches_the_matrix_form_and_finite_differences() {
        use candle_core::Var;
        let dev = Device::Cpu;
        for (h, w, oh, ow) in [
            (5, 7, 9, 12),
            (4, 4, 8, 8),
            (6, 6, 3, 4),
            (5, 7, 5, 7),
            (3, 5, 1, 1),
        ] {
            let x = Var::randn(0f32, 1.0, (2, 3, h, w), &dev).unwrap();
            let r = Tensor::randn(0f32, 1.0, (2, 3, oh, ow), &dev).unwrap();
            let grad = |y: Tensor| {
                let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
                g.get(x.as_tensor()).expect("gradient").clone()
            };
            let ours = grad(resize_bilinear_taps_differentiable(x.as_tensor(), oh, ow).unwrap());
            let dense = crate::model::resize::Resize2d::bilinear((h, w), (oh, ow), &dev)
                .unwrap()
                .forward(x.as_tensor())
                .unwrap();
            let theirs = grad(dense);
            let d = max_abs_diff(&ours, &theirs);
            assert!(d < 1e-5, "{h}x{w} -> {oh}x{ow}: {d}");
            // The op is linear, so a finite difference is exact up to rounding.
            let base: Vec<f32> = x.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            let g: Vec<f32> = ours.flatten_all().unwrap().to_vec1().unwrap();
            let f = |v: Vec<f32>| {
                let t = Tensor::from_vec(v, (2, 3, h, w), &dev).unwrap();
                let y = resize_bilinear_taps(&t, oh, ow).unwrap();
                (y * &r)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap() as f64
            };
            for i in (0..base.len()).step_by(5) {
                let (mut p, mut m) = (base.clone(), base.clone());
                p[i] += 0.5;
                m[i] -= 0.5;
                let numeric = f(p) - f(m);
                assert!(
                    (numeric - g[i] as f64).abs() < 1e-3 * (1.0 + numeric.abs()),
                    "{h}x{w} -> {oh}x{ow} entry {i}: {numeric} vs {}",
                    g[i]
                );
            }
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
