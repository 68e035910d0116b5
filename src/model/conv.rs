//! 3x3 "same" convolutions for the DPT heads, without im2col.
//!
//! candle 0.11's CPU conv2d builds im2col tiles with scalar loops and scattered stores, which
//! made the DPT heads ~6x slower than PyTorch. Here the input is zero-padded once; on a
//! "wide" output grid of H x (W+2) (two throw-away columns per row), the window of every
//! kernel tap is then one contiguous run of each padded channel plane, so each of the 9 taps is
//! a single GEMM `[Cout, Cin] x [Cin, H*(W+2)]` accumulated in place. Same maths, full GEMM
//! speed, and only the padded copy as extra memory.
//!
//! The backward pass uses the same trick: the input gradient is this convolution of the output
//! gradient with the flipped, transposed kernel, and the kernel gradient is, per tap, one GEMM
//! `[Cout, H*(W+2)] x [H*(W+2), Cin]` of the output gradient (zero in the spare columns) with
//! the shifted padded input. candle's own conv2d backward (conv_transpose2d and a
//! whole-image-kernel conv) ran on scalar dot products and took about half of a training step.
//! Non-CPU devices and other dtypes use candle's conv2d.

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Module, Result, Shape, Tensor};

/// The padded planes of one image: `cin` planes of `(h+2) x (w+2)` plus two spare elements, so
/// that every tap's run of `h * (w+2)` elements stays in bounds.
fn pad_planes(img: &[f32], cin: usize, h: usize, wd: usize, padded: &mut [f32]) {
    let pw = wd + 2;
    let plane = (h + 2) * pw + 2;
    for ci in 0..cin {
        let dst = &mut padded[ci * plane..(ci + 1) * plane];
        for y in 0..h {
            let row = &img[(ci * h + y) * wd..(ci * h + y + 1) * wd];
            dst[(y + 1) * pw + 1..(y + 1) * pw + 1 + wd].copy_from_slice(row);
        }
    }
}

/// `[Cout][Cin][3x3]` kernel -> `[9][Cout][Cin]` per-tap matrices (`to_taps`), or back.
fn reorder_taps(src: &[f32], cout: usize, cin: usize, to_taps: bool) -> Vec<f32> {
    let mut dst = vec![0f32; 9 * cout * cin];
    for co in 0..cout {
        for ci in 0..cin {
            for t in 0..9 {
                let (kernel, tap) = ((co * cin + ci) * 9 + t, (t * cout + co) * cin + ci);
                if to_taps {
                    dst[tap] = src[kernel];
                } else {
                    dst[kernel] = src[tap];
                }
            }
        }
    }
    dst
}

/// Row by row, the ranges of `c` dense `h x w` planes and of the same rows on the wide grid
/// (row stride `w + 2`, whose two spare columns per row these ranges leave out).
fn wide_rows(
    c: usize,
    h: usize,
    w: usize,
) -> impl Iterator<Item = (std::ops::Range<usize>, std::ops::Range<usize>)> {
    let (pw, plane) = (w + 2, h * (w + 2));
    (0..c).flat_map(move |ch| {
        (0..h).map(move |y| {
            let (d, wd) = ((ch * h + y) * w, ch * plane + y * pw);
            (d..d + w, wd..wd + w)
        })
    })
}

fn f32_contiguous<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let v = match s {
        CpuStorage::F32(v) => v,
        _ => candle_core::bail!("conv3x3: {what} must be f32"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("conv3x3: {what} must be contiguous"),
    }
}

/// `[Cout, Cin, 3, 3]` -> `[Cin, Cout, 3, 3]` with the taps reversed: the kernel whose "same"
/// convolution of the output gradient is the input gradient.
fn flipped_transposed(w: &Tensor) -> Result<Tensor> {
    let (cout, cin, _, _) = w.dims4()?;
    let rev: Vec<u32> = (0..9u32).rev().collect();
    let rev = Tensor::new(rev.as_slice(), w.device())?;
    w.detach()
        .transpose(0, 1)?
        .contiguous()?
        .reshape((cin, cout, 9))?
        .index_select(&rev, 2)?
        .reshape((cin, cout, 3, 3))
}

/// The kernel gradient: inputs x `[N, Cin, H, W]` and the output gradient `[N, Cout, H, W]`.
struct Conv3x3KernelGrad;

impl CustomOp2 for Conv3x3KernelGrad {
    fn name(&self) -> &'static str {
        "conv3x3-same-kernel-grad"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_contiguous(xs, xl, "input")?;
        let g = f32_contiguous(gs, gl, "output gradient")?;
        let (n, cin, h, wd) = xl.shape().dims4()?;
        let (gn, cout, gh, gw) = gl.shape().dims4()?;
        if (gn, gh, gw) != (n, h, wd) {
            candle_core::bail!(
                "conv3x3 backward: gradient {:?} does not fit input {:?}",
                gl.shape(),
                xl.shape()
            );
        }
        let pw = wd + 2;
        let plane = (h + 2) * pw + 2;
        let wide = h * pw;
        let mut padded = vec![0f32; cin * plane];
        // The output gradient on the wide grid; the spare columns stay zero so the
        // throw-away outputs of the forward pass contribute nothing.
        let mut gwide = vec![0f32; cout * wide];
        let mut taps = vec![0f32; 9 * cout * cin]; // [9][Cout][Cin]
        let par = gemm::Parallelism::Rayon(candle_core::utils::get_num_threads());
        for b in 0..n {
            pad_planes(
                &x[b * cin * h * wd..(b + 1) * cin * h * wd],
                cin,
                h,
                wd,
                &mut padded,
            );
            let gb = &g[b * cout * h * wd..(b + 1) * cout * h * wd];
            for (dense, wide_row) in wide_rows(cout, h, wd) {
                gwide[wide_row].copy_from_slice(&gb[dense]);
            }
            for t in 0..9 {
                let offset = (t / 3) * pw + t % 3;
                // SAFETY: dst is the [Cout, Cin] block of tap t inside `taps`; lhs is gwide,
                // cout x wide row-major; rhs element (j, ci) is padded[ci * plane + offset + j]
                // with offset + j < (h+2) * pw + 2 = plane. All are live Vecs of these sizes.
                unsafe {
                    gemm::gemm(
                        cout,
                        cin,
                        wide,
                        taps.as_mut_ptr().add(t * cout * cin),
                        1,
                        cin as isize,
                        b > 0,
                        gwide.as_ptr(),
                        1,
                        wide as isize,
                        padded.as_ptr().add(offset),
                        plane as isize,
                        1,
                        1.0,
                        1.0,
                        false,
                        false,
                        false,
                        par,
                    );
                }
            }
        }
        let out = reorder_taps(&taps, cout, cin, false);
        Ok((CpuStorage::F32(out), Shape::from((cout, cin, 3, 3))))
    }
}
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
        let x = f32_contiguous(xs, xl, "input")?;
        let w = f32_contiguous(ws, wl, "kernel")?;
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
        let taps = reorder_taps(w, cout, cin, true);
        let mut out = vec![0f32; n * cout * h * wd];
        let mut padded = vec![0f32; cin * plane];
        let mut acc = vec![0f32; cout * wide];
        let par = gemm::Parallelism::Rayon(candle_core::utils::get_num_threads());
        for b in 0..n {
            pad_planes(
                &x[b * cin * h * wd..(b + 1) * cin * h * wd],
                cin,
                h,
                wd,
                &mut padded,
            );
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
            for (dense, wide_row) in wide_rows(cout, h, wd) {
                dst[dense].copy_from_slice(&acc[wide_row]);
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((n, cout, h, wd))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let grad_x = grad.apply_op2_no_bwd(&flipped_transposed(w)?, &Conv3x3Same)?;
        let grad_w = x
            .detach()
            .contiguous()?
            .apply_op2_no_bwd(&grad, &Conv3x3KernelGrad)?;
        Ok((Some(grad_x), Some(grad_w)))
    }
}

/// `x + b` for `x` [N, C, H, W] and a per-channel bias `b` [C].
struct ChannelBias;

impl CustomOp2 for ChannelBias {
    fn name(&self) -> &'static str {
        "channel-bias-add"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_contiguous(xs, xl, "input")?;
        let b = f32_contiguous(bs, bl, "bias")?;
        let (_, c, h, w) = xl.shape().dims4()?;
        if b.len() != c {
            candle_core::bail!(
                "channel bias of {} values for input {:?}",
                b.len(),
                xl.shape()
            );
        }
        let mut out = x.to_vec();
        for (i, plane) in out.chunks_mut((h * w).max(1)).enumerate() {
            let v = b[i % c];
            plane.iter_mut().for_each(|p| *p += v);
        }
        Ok((CpuStorage::F32(out), xl.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let grad_b = grad.apply_op1_no_bwd(&ChannelSum)?;
        Ok((Some(grad), Some(grad_b)))
    }
}

/// Per-channel sums of [N, C, H, W] -> [C] (the bias gradient), one contiguous pass.
struct ChannelSum;

impl candle_core::CustomOp1 for ChannelSum {
    fn name(&self) -> &'static str {
        "channel-sum"
    }

    fn cpu_fwd(&self, gs: &CpuStorage, gl: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = f32_contiguous(gs, gl, "gradient")?;
        let (_, c, h, w) = gl.shape().dims4()?;
        let mut sums = vec![0f64; c];
        for (i, plane) in g.chunks((h * w).max(1)).enumerate() {
            sums[i % c] += plane.iter().map(|&v| v as f64).sum::<f64>();
        }
        let sums = sums.into_iter().map(|v| v as f32).collect();
        Ok((CpuStorage::F32(sums), Shape::from(c)))
    }
}

/// `x + b` with a per-channel bias `b` [C] over `x` [N, C, H, W]. On the CPU in f32 its
/// backward sums the gradient per channel plane in one pass: candle's `broadcast_add`
/// backward reduces over N, H and W with a strided loop, about a fifth of a training step in
/// the DPT heads. Elsewhere it is `broadcast_add`.
pub fn add_channel_bias(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    let c = b.dim(0)?;
    if !(x.device().is_cpu() && x.dtype() == DType::F32 && b.dtype() == DType::F32) || x.rank() != 4
    {
        return x.broadcast_add(&b.reshape((1, c, 1, 1))?);
    }
    let x = x.contiguous()?;
    let b = b.contiguous()?;
    if x.track_op() || b.track_op() {
        x.apply_op2(&b, ChannelBias)
    } else {
        x.apply_op2_no_bwd(&b, &ChannelBias)
    }
}

/// Conv2d(k=3, stride 1, padding 1) with the shifted-GEMM fast path on the CPU (inference and
/// training).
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
        x.device().is_cpu() && x.dtype() == DType::F32 && self.weight.dtype() == DType::F32
    }
}

impl Module for Conv3x3 {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if !self.use_fast_path(x) {
            return self.fallback.forward(x);
        }
        let x = x.contiguous()?;
        let w = self.weight.contiguous()?;
        let y = if x.track_op() || w.track_op() {
            x.apply_op2(&w, Conv3x3Same)?
        } else {
            x.apply_op2_no_bwd(&w, &Conv3x3Same)?
        };
        match &self.bias {
            Some(b) => add_channel_bias(&y, b),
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

    #[test]
    fn gradients_match_candle_conv2d() {
        use candle_core::Var;
        let dev = Device::Cpu;
        for (n, cin, cout, h, w) in [(2, 3, 5, 7, 9), (1, 4, 6, 5, 1), (3, 8, 4, 6, 11)] {
            let x = Var::randn(0f32, 1.0, (n, cin, h, w), &dev).unwrap();
            let k = Var::randn(0f32, 1.0, (cout, cin, 3, 3), &dev).unwrap();
            let b = Var::randn(0f32, 1.0, cout, &dev).unwrap();
            // A fixed random weighting of the outputs, so every output element matters.
            let r = Tensor::randn(0f32, 1.0, (n, cout, h, w), &dev).unwrap();
            let conv = Conv3x3::from_tensors(k.as_tensor().clone(), Some(b.as_tensor().clone()));
            assert!(conv.use_fast_path(&x));
            let grads = |y: Tensor| {
                let g = (y * &r).unwrap().sum_all().unwrap().backward().unwrap();
                [x.as_tensor(), k.as_tensor(), b.as_tensor()]
                    .map(|t| g.get(t).expect("gradient").clone())
            };
            let ours = grads(conv.forward(x.as_tensor()).unwrap());
            let theirs = grads(conv.fallback.forward(x.as_tensor()).unwrap());
            for (name, (a, b)) in ["input", "kernel", "bias"]
                .iter()
                .zip(ours.iter().zip(&theirs))
            {
                assert_eq!(a.dims(), b.dims(), "{name}");
                let d = crate::model::max_abs_diff(a, b);
                assert!(d < 1e-3, "{name} {n} {cin} {cout} {h} {w}: {d}");
            }
        }
    }

    #[test]
    fn channel_bias_matches_broadcast_add_with_gradients() {
        use candle_core::Var;
        let dev = Device::Cpu;
        let x = Var::randn(0f32, 1.0, (2, 5, 3, 4), &dev).unwrap();
        let b = Var::randn(0f32, 1.0, 5, &dev).unwrap();
        let r = Tensor::randn(0f32, 1.0, (2, 5, 3, 4), &dev).unwrap();
        let run = |y: Tensor| {
            let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let gx = g.get(x.as_tensor()).unwrap().clone();
            let gb = g.get(b.as_tensor()).unwrap().clone();
            (y, gx, gb)
        };
        let ours = run(add_channel_bias(x.as_tensor(), b.as_tensor()).unwrap());
        let theirs = run(x
            .as_tensor()
            .broadcast_add(&b.as_tensor().reshape((1, 5, 1, 1)).unwrap())
            .unwrap());
        assert!(crate::model::max_abs_diff(&ours.0, &theirs.0) < 1e-6);
        assert!(crate::model::max_abs_diff(&ours.1, &theirs.1) < 1e-6);
        assert_eq!(ours.2.dims(), &[5]);
        assert!(crate::model::max_abs_diff(&ours.2, &theirs.2) < 1e-4);
        // A bias of the wrong length is an error, not a panic.
        let bad = Tensor::zeros(4, DType::F32, &dev).unwrap();
        assert!(add_channel_bias(x.as_tensor(), &bad).is_err());
    }
}
