//! 3x3 "same" convolutions for the DPT heads, without im2col.
//!
//! candle 0.11's CPU conv2d builds im2col tiles with scalar loops and scattered stores, which
//! made the DPT heads ~6x slower than PyTorch. Here the input is zero-padded once; on a
//! "wide" output grid of H x (W+2) (two throw-away columns per row), the window of every
//! kernel tap is then one contiguous run of each padded channel plane, so each of the 9 taps is
//! a single GEMM `[Cout, Cin] x [Cin, H*(W+2)]` accumulated in place. Same maths, full GEMM
//! speed, and only the padded copy as extra memory.
//!
//! The fast path has no backward pass; training (variable weights) and non-CPU devices use
//! candle's conv2d.

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Module, Result, Shape, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, VarBuilder};

struct Conv3x3Same;

impl CustomOp2 for Conv3x3Same {
    fn name(&self) -> &'static str {
        "conv3x3-same-shifted-gemm"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, w) = match (xs, ws) {
            (CpuStorage::F32(x), CpuStorage::F32(w)) => (x, w),
            _ => candle_core::bail!("conv3x3: f32 only"),
        };
        let (x, w) = match (xl.contiguous_offsets(), wl.contiguous_offsets()) {
            (Some((a, b)), Some((c, d))) => (&x[a..b], &w[c..d]),
            _ => candle_core::bail!("conv3x3: inputs must be contiguous"),
        };
        let (n, cin, h, wd) = xl.shape().dims4()?;
        let (cout, cin_w, kh, kw) = wl.shape().dims4()?;
        if cin_w != cin || kh != 3 || kw != 3 {
            candle_core::bail!(
                "conv3x3: weight {:?} does not fit input {:?}",
                wl.shape(),
                xl.shape()
            );
        }
        let pw = wd + 2;
        // Two spare elements so the last tap's run stays in bounds.
        let plane = (h + 2) * pw + 2;
        let wide = h * pw;
        // Weights per tap: [9][Cout][Cin].
        let mut taps = vec![0f32; 9 * cout * cin];
        for co in 0..cout {
            for ci in 0..cin {
                for t in 0..9 {
                    taps[(t * cout + co) * cin + ci] = w[(co * cin + ci) * 9 + t];
                }
            }
        }
        let mut out = vec![0f32; n * cout * h * wd];
        let mut padded = vec![0f32; cin * plane];
        let mut acc = vec![0f32; cout * wide];
        let par = gemm::Parallelism::Rayon(candle_core::utils::get_num_threads());
        for b in 0..n {
            let img = &x[b * cin * h * wd..(b + 1) * cin * h * wd];
            for ci in 0..cin {
                let dst = &mut padded[ci * plane..(ci + 1) * plane];
                for y in 0..h {
                    let row = &img[(ci * h + y) * wd..(ci * h + y + 1) * wd];
                    dst[(y + 1) * pw + 1..(y + 1) * pw + 1 + wd].copy_from_slice(row);
                }
            }
            for t in 0..9 {
                let (ky, kx) = (t / 3, t % 3);
                let offset = ky * pw + kx;
                // SAFETY: dst is cout x wide (row stride wide); lhs is cout x cin contiguous;
                // rhs reads, for channel ci, plane[ci][offset .. offset + wide), which ends at
                // most at (h+2)*pw + 1 < plane. All pointers come from live Vecs of these sizes.
                unsafe {
                    gemm::gemm(
                        cout,
                        wide,
                        cin,
                        acc.as_mut_ptr(),
                        1,
                        wide as isize,
                        t > 0,
                        taps.as_ptr().add(t * cout * cin),
                        1,
                        cin as isize,
                        padded.as_ptr().add(offset),
                        1,
                        plane as isize,
                        1.0,
                        1.0,
                        false,
                        false,
                        false,
                        par,
                    );
                }
            }
            let dst = &mut out[b * cout * h * wd..(b + 1) * cout * h * wd];
            for co in 0..cout {
                for y in 0..h {
                    let src = &acc[co * wide + y * pw..co * wide + y * pw + wd];
                    dst[(co * h + y) * wd..(co * h + y + 1) * wd].copy_from_slice(src);
                }
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((n, cout, h, wd))))
    }
}

/// Conv2d(k=3, stride 1, padding 1) with the shifted-GEMM fast path for CPU inference.
#[derive(Clone, Debug)]
pub struct Conv3x3 {
    weight: Tensor,
    bias: Option<Tensor>,
    fallback: Conv2d,
}

impl Conv3x3 {
    pub fn new(vb: VarBuilder, cin: usize, cout: usize, bias: bool) -> Result<Self> {
        let weight = vb.get((cout, cin, 3, 3), "weight")?;
        let bias = if bias {
            Some(vb.get(cout, "bias")?)
        } else {
            None
        };
        Ok(Self::from_tensors(weight, bias))
    }

    pub fn from_tensors(weight: Tensor, bias: Option<Tensor>) -> Self {
        let fallback = Conv2d::new(
            weight.clone(),
            bias.clone(),
            Conv2dConfig {
                padding: 1,
                ..Default::default()
            },
        );
        Self {
            weight,
            bias,
            fallback,
        }
    }

    fn use_fast_path(&self, x: &Tensor) -> bool {
        x.device().is_cpu()
            && x.dtype() == DType::F32
            && self.weight.dtype() == DType::F32
            && !self.weight.is_variable()
            && !x.track_op()
    }
}

impl Module for Conv3x3 {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if !self.use_fast_path(x) {
            return self.fallback.forward(x);
        }
        let y = x
            .contiguous()?
            .apply_op2_no_bwd(&self.weight.contiguous()?, &Conv3x3Same)?;
        match &self.bias {
            Some(b) => y.broadcast_add(&b.reshape((1, b.dim(0)?, 1, 1))?),
            None => Ok(y),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn matches_candle_conv2d() {
        let dev = Device::Cpu;
        for (n, cin, cout, h, w) in [
            (2, 3, 5, 7, 9),
            (1, 8, 4, 1, 1),
            (1, 4, 6, 5, 1),
            (3, 16, 16, 12, 10),
        ] {
            let x = Tensor::randn(0f32, 1.0, (n, cin, h, w), &dev).unwrap();
            let k = Tensor::randn(0f32, 1.0, (cout, cin, 3, 3), &dev).unwrap();
            let b = Tensor::randn(0f32, 1.0, cout, &dev).unwrap();
            let conv = Conv3x3::from_tensors(k.clone(), Some(b.clone()));
            assert!(conv.use_fast_path(&x));
            let ours = conv.forward(&x).unwrap();
            let theirs = conv.fallback.forward(&x).unwrap();
            let d = crate::model::max_abs_diff(&ours, &theirs);
            assert!(d < 1e-4, "{n} {cin} {cout} {h} {w}: {d}");
        }
    }
}
