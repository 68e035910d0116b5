//! Row softmax and LayerNorm over the last axis of f32 CPU tensors as single differentiable
//! ops (training). Composed from candle's ops, a softmax is five nodes (max, subtraction,
//! exponential, sum, division) and a LayerNorm eight, each over the attention scores or the
//! token rows, and candle's backward pass zero-fills and adds a gradient buffer for each, plus
//! strided reductions for the broadcasts. Here each is one pass forward and one backward, with
//! the backward formulas written out:
//! - softmax `y`: `dx = y (g - sum(g y))` per row;
//! - LayerNorm with `xh = (x - mean) rstd`: `dx = rstd (gw - mean(gw) - xh mean(gw xh))` with
//!   `gw = g w`, `dw = sum over rows of g xh`, `db = sum over rows of g`.

use candle_core::{CpuStorage, CustomOp1, CustomOp3, Layout, Result, Shape, Tensor};

use super::f32_contiguous;
use super::threading::{chunks_for_each, map_collect};

/// Rows per parallel piece (rows of the last axis are independent).
fn rows_per_piece(row: usize) -> usize {
    (16384 / row.max(1)).max(1)
}

struct Softmax;

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "softmax-last-dim"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_contiguous(s, l, "softmax: input")?;
        let n = l.shape().dims().last().copied().unwrap_or(1).max(1);
        let mut y = x.to_vec();
        let piece = rows_per_piece(n) * n;
        let len = y.len();
        chunks_for_each(&mut y, piece, len, |_, rows| {
            for row in rows.chunks_mut(n) {
                let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let mut sum = 0f32;
                for v in row.iter_mut() {
                    *v = (*v - max).exp();
                    sum += *v;
                }
                let inv = 1.0 / sum;
                row.iter_mut().for_each(|v| *v *= inv);
            }
        });
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let y = res.detach().contiguous()?;
        Ok(Some(
            grad.contiguous()?.apply_op2_no_bwd(&y, &SoftmaxBackward)?,
        ))
    }
}

/// `y (g - sum(g y))` per row, from the gradient `g` and the softmax output `y`.
struct SoftmaxBackward;

impl candle_core::CustomOp2 for SoftmaxBackward {
    fn name(&self) -> &'static str {
        "softmax-last-dim-backward"
    }

    fn cpu_fwd(
        &self,
        gs: &CpuStorage,
        gl: &Layout,
        ys: &CpuStorage,
        yl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = f32_contiguous(gs, gl, "softmax backward: gradient")?;
        let y = f32_contiguous(ys, yl, "softmax backward: output")?;
        if g.len() != y.len() {
            candle_core::bail!(
                "softmax backward: gradient {:?} for output {:?}",
                gl.shape(),
                yl.shape()
            );
        }
        let n = yl.shape().dims().last().copied().unwrap_or(1).max(1);
        let mut dx = g.to_vec();
        let piece = rows_per_piece(n) * n;
        let len = dx.len();
        chunks_for_each(&mut dx, piece, len, |i, rows| {
            let yrows = &y[i * piece..i * piece + rows.len()];
            for (row, yr) in rows.chunks_mut(n).zip(yrows.chunks(n)) {
                let dot: f32 = row.iter().zip(yr).map(|(g, y)| g * y).sum();
                for (v, &yv) in row.iter_mut().zip(yr) {
                    *v = yv * (*v - dot);
                }
            }
        });
        Ok((CpuStorage::F32(dx), gl.shape().clone()))
    }
}

/// Softmax over the last axis of an f32 CPU tensor, with a backward pass.
pub fn softmax_last_dim_differentiable(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Softmax)
}

struct LayerNorm {
    eps: f32,
}

/// Mean and reciprocal standard deviation of a row (biased variance, as the composed form).
fn moments(row: &[f32], eps: f32) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = row.iter().sum::<f32>() / n;
    let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

impl CustomOp3 for LayerNorm {
    fn name(&self) -> &'static str {
        "layer-norm-last-dim"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_contiguous(xs, xl, "layer norm: input")?;
        let w = f32_contiguous(ws, wl, "layer norm: weight")?;
        let b = f32_contiguous(bs, bl, "layer norm: bias")?;
        let c = xl.shape().dims().last().copied().unwrap_or(1).max(1);
        if w.len() != c || b.len() != c {
            candle_core::bail!(
                "layer norm: weight {:?} and bias {:?} for input {:?}",
                wl.shape(),
                bl.shape(),
                xl.shape()
            );
        }
        let mut y = x.to_vec();
        let piece = rows_per_piece(c) * c;
        let len = y.len();
        chunks_for_each(&mut y, piece, len, |_, rows| {
            for row in rows.chunks_mut(c) {
                let (mean, rstd) = moments(row, self.eps);
                for ((v, &wv), &bv) in row.iter_mut().zip(w).zip(b) {
                    *v = (*v - mean) * rstd * wv + bv;
                }
            }
        });
        Ok((CpuStorage::F32(y), xl.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let c = w.dim(0)?;
        let xv = x.detach().contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let wv = w.detach().contiguous()?.to_vec1::<f32>()?;
        let gv = grad.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let rows = xv.len() / c;
        let per = rows_per_piece(c);
        let pieces = rows.div_ceil(per);
        // Each piece of rows: its input gradient rows and its partial weight and bias sums.
        let parts = map_collect(pieces, xv.len(), |p| {
            let (r0, r1) = (p * per, ((p + 1) * per).min(rows));
            let mut dx = vec![0f32; (r1 - r0) * c];
            let mut dw = vec![0f64; c];
            let mut db = vec![0f64; c];
            let mut xh = vec![0f32; c];
            let mut gw = vec![0f32; c];
            for (k, r) in (r0..r1).enumerate() {
                let xr = &xv[r * c..(r + 1) * c];
                let gr = &gv[r * c..(r + 1) * c];
                let (mean, rstd) = moments(xr, self.eps);
                for i in 0..c {
                    xh[i] = (xr[i] - mean) * rstd;
                    gw[i] = gr[i] * wv[i];
                    dw[i] += (gr[i] * xh[i]) as f64;
                    db[i] += gr[i] as f64;
                }
                let mean_gw = gw.iter().sum::<f32>() / c as f32;
                let mean_gwxh = gw.iter().zip(&xh).map(|(a, b)| a * b).sum::<f32>() / c as f32;
                for (i, d) in dx[k * c..(k + 1) * c].iter_mut().enumerate() {
                    *d = rstd * (gw[i] - mean_gw - xh[i] * mean_gwxh);
                }
            }
            (dx, dw, db)
        });
        let mut dx = Vec::with_capacity(xv.len());
        let mut dw = vec![0f64; c];
        let mut db = vec![0f64; c];
        for (px, pw, pb) in parts {
            dx.extend_from_slice(&px);
            dw.iter_mut().zip(pw).for_each(|(a, b)| *a += b);
            db.iter_mut().zip(pb).for_each(|(a, b)| *a += b);
        }
        let to_f32 = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect::<Vec<_>>();
        let dx = Tensor::from_vec(dx, x.shape(), x.device())?;
        let dw = Tensor::from_vec(to_f32(dw), c, x.device())?;
        let db = Tensor::from_vec(to_f32(db), c, x.device())?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// LayerNorm over the last axis of an f32 CPU tensor with weight and bias [C], with a
/// backward pass to all three.
pub fn layer_norm_differentiable(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    x.contiguous()?.apply_op3(
        &w.contiguous()?,
        &b.contiguous()?,
        LayerNorm { eps: eps as f32 },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::test_util::max_abs_diff;
    use candle_core::{Device, Var, D};

    fn composed_softmax(x: &Tensor) -> Tensor {
        let max = x.max_keepdim(D::Minus1).unwrap();
        let e = x.broadcast_sub(&max).unwrap().exp().unwrap();
        let s = e.sum_keepdim(D::Minus1).unwrap();
        e.broadcast_div(&s).unwrap()
    }

    fn composed_layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Tensor {
        let mean = x.mean_keepdim(D::Minus1).unwrap();
        let centred = x.broadcast_sub(&mean).unwrap();
        let var = centred.sqr().unwrap().mean_keepdim(D::Minus1).unwrap();
        let y = centred
            .broadcast_div(&(var + eps).unwrap().sqrt().unwrap())
            .unwrap();
        y.broadcast_mul(w).unwrap().broadcast_add(b).unwrap()
    }

    /// Gradients of `sum(f(args) * r)` with respect to each argument.
    fn grads(vars: &[&Var], y: &Tensor, r: &Tensor) -> Vec<Tensor> {
        let g = (y * r).unwrap().sum_all().unwrap().backward().unwrap();
        vars.iter()
            .map(|v| g.get(v.as_tensor()).expect("gradient").clone())
            .collect()
    }

    #[test]
    fn softmax_and_its_gradient_equal_the_composed_form() {
        let dev = Device::Cpu;
        // The last shape has enough rows to split over threads.
        for shape in [(2, 3, 7), (1, 4, 1), (4, 64, 300)] {
            let x = Var::randn(0f32, 2.0, shape, &dev).unwrap();
            let r = Tensor::randn(0f32, 1.0, shape, &dev).unwrap();
            let ya = softmax_last_dim_differentiable(x.as_tensor()).unwrap();
            let yb = composed_softmax(x.as_tensor());
            assert!(max_abs_diff(&ya, &yb) < 1e-6, "{shape:?}");
            let (ga, gb) = (grads(&[&x], &ya, &r), grads(&[&x], &yb, &r));
            let d = max_abs_diff(&ga[0], &gb[0]);
            assert!(d < 1e-5, "{shape:?}: {d}");
        }
    }

    #[test]
    fn layer_norm_and_its_gradients_equal_the_composed_form() {
        let dev = Device::Cpu;
        for shape in [(2, 5, 8), (3, 1, 3), (2, 400, 128)] {
            let c = shape.2;
            let x = Var::randn(0.5f32, 2.0, shape, &dev).unwrap();
            let w = Var::randn(1f32, 0.3, c, &dev).unwrap();
            let b = Var::randn(0f32, 0.3, c, &dev).unwrap();
            let r = Tensor::randn(0f32, 1.0, shape, &dev).unwrap();
            let ya = layer_norm_differentiable(x.as_tensor(), w.as_tensor(), b.as_tensor(), 1e-6)
                .unwrap();
            let yb = composed_layer_norm(x.as_tensor(), w.as_tensor(), b.as_tensor(), 1e-6);
            assert!(max_abs_diff(&ya, &yb) < 1e-5, "{shape:?}");
            let ga = grads(&[&x, &w, &b], &ya, &r);
            let gb = grads(&[&x, &w, &b], &yb, &r);
            for (name, (a, b)) in ["input", "weight", "bias"].iter().zip(ga.iter().zip(&gb)) {
                let scale = 1.0
                    + b.abs()
                        .unwrap()
                        .max_keepdim(0)
                        .unwrap()
                        .flatten_all()
                        .unwrap()
                        .max(0)
                        .unwrap()
                        .to_scalar::<f32>()
                        .unwrap();
                let d = max_abs_diff(a, b);
                assert!(d < 1e-4 * scale, "{name} {shape:?}: {d}");
            }
        }
    }

    /// Central differences (f32, so a loose tolerance) of `sum(op(x) * r)` at a few entries.
    #[test]
    fn both_gradients_match_finite_differences() {
        let dev = Device::Cpu;
        let (rows, c) = (3, 6);
        let x0 = Tensor::randn(0f32, 1.0, (rows, c), &dev).unwrap();
        let w = Tensor::randn(1f32, 0.3, c, &dev).unwrap();
        let b = Tensor::randn(0f32, 0.3, c, &dev).unwrap();
        let r = Tensor::randn(0f32, 1.0, (rows, c), &dev).unwrap();
        type Op<'a> = Box<dyn Fn(&Tensor) -> Tensor + 'a>;
        let ops: [(&str, Op); 2] = [
            (
                "softmax",
                Box::new(|x: &Tensor| softmax_last_dim_differentiable(x).unwrap()),
            ),
            (
                "layer norm",
                Box::new(|x: &Tensor| layer_norm_differentiable(x, &w, &b, 1e-5).unwrap()),
            ),
        ];
        for (name, op) in ops {
            let x = Var::from_tensor(&x0).unwrap();
            let g = grads(&[&x], &op(x.as_tensor()), &r)[0]
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let base = x0.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let f = |v: Vec<f32>| {
                let t = Tensor::from_vec(v, (rows, c), &dev).unwrap();
                (op(&t) * &r)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap() as f64
            };
            let eps = 1e-2f32;
            for i in 0..base.len() {
                let (mut p, mut m) = (base.clone(), base.clone());
                p[i] += eps;
                m[i] -= eps;
                let fd = (f(p) - f(m)) / (2.0 * eps as f64);
                assert!(
                    (fd - g[i] as f64).abs() < 1e-2 * (1.0 + fd.abs()),
                    "{name} entry {i}: {fd} vs {}",
                    g[i]
                );
            }
        }
    }

    #[test]
    fn a_layer_norm_weight_of_the_wrong_length_is_an_error() {
        let dev = Device::Cpu;
        let x = Tensor::zeros((2, 4), candle_core::DType::F32, &dev).unwrap();
        let w = Tensor::ones(3, candle_core::DType::F32, &dev).unwrap();
        assert!(layer_norm_differentiable(&x, &w, &w, 1e-5).is_err());
    }
}
