//! The dense loss of [`super::losses::dense_loss`] as one node of the training graph, with its
//! backward pass written out.
//!
//! Composed from candle's ops, one dense loss is some sixty nodes over the full-resolution maps
//! (the masked residual, its norm, the confidence term, and the x and y differences of the
//! gradient term at four scales), and candle's backward pass zero-fills and adds a gradient
//! buffer for each of them. Here the value is one pass over the pixels and the gradients with
//! respect to the prediction and the confidence one more. The sums run in f64.
//!
//! The terms and their conventions are the composed form's: the residual `d = (pred - gt) m`,
//! `err = sqrt(|d|^2 + 1e-20)`, the means over the supervised pixels, the gradient term's pairs
//! of supervised neighbours weighted by the second pixel's confidence, and `sign(0) = 1` in the
//! derivative of `|x|` (candle's). Unit tests hold the two forms to each other, value and
//! gradients, and to finite differences.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Result, Shape, Tensor};

use super::losses::{DenseTerms, GRAD_SCALES};

/// The geometry of a dense loss: `pred` and `gt` [B, S, H, W, C], `conf` and `mask` [B, S, H, W].
#[derive(Clone, Copy, Debug)]
struct Maps {
    images: usize,
    h: usize,
    w: usize,
    c: usize,
}

/// The fused dense loss; `gt` and `mask` are constants of the op (no gradient flows to them).
struct FusedDenseLoss {
    gt: Arc<Vec<f64>>,
    mask: Arc<Vec<f64>>,
    maps: Maps,
    terms: DenseTerms,
}

/// A CPU storage as f64 values (f32 or f64, contiguous).
fn host_f64(s: &CpuStorage, l: &Layout, what: &str) -> Result<Vec<f64>> {
    let (a, b) = match l.contiguous_offsets() {
        Some(r) => r,
        None => candle_core::bail!("dense loss: {what} must be contiguous"),
    };
    Ok(match s {
        CpuStorage::F32(v) => v[a..b].iter().map(|&x| x as f64).collect(),
        CpuStorage::F64(v) => v[a..b].to_vec(),
        _ => candle_core::bail!("dense loss: {what} must be f32 or f64"),
    })
}

fn storage(v: Vec<f64>, dtype: DType) -> Result<CpuStorage> {
    Ok(match dtype {
        DType::F32 => CpuStorage::F32(v.into_iter().map(|x| x as f32).collect()),
        DType::F64 => CpuStorage::F64(v),
        other => candle_core::bail!("dense loss: dtype {other:?}"),
    })
}

/// The scales of the gradient term that have two samples along each axis.
fn grad_scales(h: usize, w: usize) -> Vec<usize> {
    GRAD_SCALES
        .iter()
        .copied()
        .filter(|&s| h.div_ceil(s) >= 2 && w.div_ceil(s) >= 2)
        .collect()
}

impl FusedDenseLoss {
    fn residual(&self, pred: &[f64]) -> Vec<f64> {
        let c = self.maps.c;
        pred.iter()
            .zip(self.gt.iter())
            .enumerate()
            .map(|(i, (p, g))| (p - g) * self.mask[i / c])
            .collect()
    }

    fn errors(&self, d: &[f64]) -> Vec<f64> {
        d.chunks(self.maps.c)
            .map(|v| (v.iter().map(|x| x * x).sum::<f64>() + 1e-20).sqrt())
            .collect()
    }

    /// Calls `f(p, q)` for every pair of neighbouring samples of the gradient term at scale
    /// `s`, along x then y (pixel indices into the [B*S, H, W] maps; q is the second pixel).
    fn pairs(&self, s: usize, mut f: impl FnMut(usize, usize)) {
        let Maps { images, h, w, .. } = self.maps;
        let (hs, ws) = (h.div_ceil(s), w.div_ceil(s));
        for img in 0..images {
            let at = |y: usize, x: usize| (img * h + y * s) * w + x * s;
            for y in 0..hs {
                for x in 0..ws - 1 {
                    f(at(y, x), at(y, x + 1));
                }
            }
            for y in 0..hs - 1 {
                for x in 0..ws {
                    f(at(y, x), at(y + 1, x));
                }
            }
        }
    }

    /// The supervised-pixel count at scale `s` (at least 1).
    fn count_at(&self, s: usize) -> f64 {
        let Maps { images, h, w, .. } = self.maps;
        let mut n = 0.0;
        for img in 0..images {
            for y in (0..h).step_by(s) {
                for x in (0..w).step_by(s) {
                    n += self.mask[(img * h + y) * w + x];
                }
            }
        }
        f64::max(n, 1.0)
    }

    fn pair_difference(&self, d: &[f64], p: usize, q: usize) -> f64 {
        let c = self.maps.c;
        (0..c).map(|k| (d[q * c + k] - d[p * c + k]).abs()).sum()
    }

    fn value(&self, pred: &[f64], conf: &[f64]) -> f64 {
        let d = self.residual(pred);
        let err = self.errors(&d);
        let count = f64::max(self.mask.iter().sum(), 1.0);
        let mut total: f64 = err
            .iter()
            .zip(self.mask.iter())
            .map(|(e, m)| e * m)
            .sum::<f64>()
            / count;
        if self.terms.conf {
            let alpha = self.terms.alpha;
            total += err
                .iter()
                .zip(conf)
                .zip(self.mask.iter())
                .map(|((e, c), m)| (c * e - alpha * c.ln()) * m)
                .sum::<f64>()
                / count;
        }
        if self.terms.grad {
            let scales = grad_scales(self.maps.h, self.maps.w);
            let mut sum = 0.0;
            for &s in &scales {
                let mut part = 0.0;
                self.pairs(s, |p, q| {
                    let weight =
                        self.mask[p] * self.mask[q] * if self.terms.conf { conf[q] } else { 1.0 };
                    if weight != 0.0 {
                        part += weight * self.pair_difference(&d, p, q);
                    }
                });
                sum += part / self.count_at(s);
            }
            if !scales.is_empty() {
                total += sum / scales.len() as f64;
            }
        }
        total
    }

    /// The gradients of the value with respect to `pred` and `conf`.
    fn gradients(&self, pred: &[f64], conf: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let c = self.maps.c;
        let d = self.residual(pred);
        let err = self.errors(&d);
        let count = f64::max(self.mask.iter().sum(), 1.0);
        // First with respect to the residual d, then through d = (pred - gt) m.
        let mut gd = vec![0.0; d.len()];
        let mut gconf = vec![0.0; conf.len()];
        for (px, (&e, &m)) in err.iter().zip(self.mask.iter()).enumerate() {
            // d err / d d_k = d_k / err, from the regression and the confidence term.
            let mut per_err = m / count;
            if self.terms.conf {
                per_err += conf[px] * m / count;
                gconf[px] += (e - self.terms.alpha / conf[px]) * m / count;
            }
            for k in 0..c {
                gd[px * c + k] += per_err * d[px * c + k] / e;
            }
        }
        if self.terms.grad {
            let scales = grad_scales(self.maps.h, self.maps.w);
            let n = scales.len() as f64;
            for &s in &scales {
                let norm = 1.0 / (self.count_at(s) * n);
                self.pairs(s, |p, q| {
                    let mm = self.mask[p] * self.mask[q];
                    if mm == 0.0 {
                        return;
                    }
                    let weight = mm * if self.terms.conf { conf[q] } else { 1.0 } * norm;
                    for k in 0..c {
                        let diff = d[q * c + k] - d[p * c + k];
                        let sign = if diff >= 0.0 { 1.0 } else { -1.0 };
                        gd[q * c + k] += weight * sign;
                        gd[p * c + k] -= weight * sign;
                    }
                    if self.terms.conf {
                        gconf[q] += mm * norm * self.pair_difference(&d, p, q);
                    }
                });
            }
        }
        let gpred = gd
            .iter()
            .enumerate()
            .map(|(i, g)| g * self.mask[i / c])
            .collect();
        (gpred, gconf)
    }
}

impl CustomOp2 for FusedDenseLoss {
    fn name(&self) -> &'static str {
        "fused-dense-loss"
    }

    fn cpu_fwd(
        &self,
        ps: &CpuStorage,
        pl: &Layout,
        cs: &CpuStorage,
        cl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let pred = host_f64(ps, pl, "prediction")?;
        let conf = host_f64(cs, cl, "confidence")?;
        let v = self.value(&pred, &conf);
        let dtype = match ps {
            CpuStorage::F64(_) => DType::F64,
            _ => DType::F32,
        };
        Ok((storage(vec![v], dtype)?, Shape::from(())))
    }

    fn bwd(
        &self,
        pred: &Tensor,
        conf: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = grad.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        let p = pred
            .detach()
            .to_dtype(DType::F64)?
            .flatten_all()?
            .to_vec1::<f64>()?;
        let c = conf
            .detach()
            .to_dtype(DType::F64)?
            .flatten_all()?
            .to_vec1::<f64>()?;
        let (gp, gc) = self.gradients(&p, &c);
        let scale = |v: Vec<f64>| v.into_iter().map(|x| x * g).collect::<Vec<_>>();
        let gp =
            Tensor::from_vec(scale(gp), pred.shape(), pred.device())?.to_dtype(pred.dtype())?;
        let gc =
            Tensor::from_vec(scale(gc), conf.shape(), conf.device())?.to_dtype(conf.dtype())?;
        Ok((Some(gp), Some(gc)))
    }
}

/// The total of [`super::losses::dense_loss`] as one differentiable op on the CPU: `pred`,
/// `gt` [B, S, H, W, C]; `conf`, `mask` [B, S, H, W]. Gradients flow to `pred` and `conf`.
pub fn fused_dense_loss(
    pred: &Tensor,
    conf: &Tensor,
    gt: &Tensor,
    mask: &Tensor,
    terms: DenseTerms,
) -> Result<Tensor> {
    let (b, s, h, w, c) = pred.dims5()?;
    if gt.dims() != pred.dims() || conf.dims() != [b, s, h, w] || mask.dims() != [b, s, h, w] {
        candle_core::bail!(
            "dense loss: prediction {:?}, ground truth {:?}, confidence {:?}, mask {:?}",
            pred.dims(),
            gt.dims(),
            conf.dims(),
            mask.dims()
        );
    }
    let host = |t: &Tensor| -> Result<Vec<f64>> {
        t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()
    };
    let op = FusedDenseLoss {
        gt: Arc::new(host(gt)?),
        mask: Arc::new(host(mask)?),
        maps: Maps {
            images: b * s,
            h,
            w,
            c,
        },
        terms,
    };
    pred.contiguous()?.apply_op2(&conf.contiguous()?, op)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::losses::{dense_loss, CONF_ALPHA};
    use candle_core::{Device, Var};

    fn values(n: usize, salt: u64, lo: f64, span: f64) -> Vec<f64> {
        (0..n)
            .map(|i| {
                let x = ((i as u64 * 2654435761 + salt * 97) % 1000) as f64 / 1000.0;
                lo + span * x
            })
            .collect()
    }

    struct Case {
        pred: Vec<f64>,
        conf: Vec<f64>,
        gt: Tensor,
        mask: Tensor,
        shape: [usize; 5],
    }

    fn case(shape: [usize; 5]) -> Case {
        let n: usize = shape.iter().product();
        let px = n / shape[4];
        let dev = Device::Cpu;
        let mask: Vec<f64> = (0..px)
            .map(|i| if i % 7 == 3 { 0.0 } else { 1.0 })
            .collect();
        Case {
            pred: values(n, 5, -1.0, 2.6),
            conf: values(px, 4, 1.0, 1.5),
            gt: Tensor::from_vec(values(n, 3, -0.5, 1.7), &shape, &dev).unwrap(),
            mask: Tensor::from_vec(mask, &shape[..4], &dev).unwrap(),
            shape,
        }
    }

    /// Value and both gradients of the loss at (pred, conf), composed or fused.
    fn run(k: &Case, terms: DenseTerms, fused: bool, dtype: DType) -> (f64, Vec<f64>, Vec<f64>) {
        let dev = Device::Cpu;
        let p = Var::from_tensor(
            &Tensor::from_vec(k.pred.clone(), &k.shape, &dev)
                .unwrap()
                .to_dtype(dtype)
                .unwrap(),
        )
        .unwrap();
        let c = Var::from_tensor(
            &Tensor::from_vec(k.conf.clone(), &k.shape[..4], &dev)
                .unwrap()
                .to_dtype(dtype)
                .unwrap(),
        )
        .unwrap();
        let gt = k.gt.to_dtype(dtype).unwrap();
        let mask = k.mask.to_dtype(dtype).unwrap();
        let loss = if fused {
            fused_dense_loss(p.as_tensor(), c.as_tensor(), &gt, &mask, terms).unwrap()
        } else {
            dense_loss(p.as_tensor(), c.as_tensor(), &gt, &mask, terms)
                .unwrap()
                .total
        };
        let g = loss.backward().unwrap();
        let get = |t: &Tensor| -> Vec<f64> {
            match g.get(t) {
                Some(v) => v
                    .to_dtype(DType::F64)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1()
                    .unwrap(),
                None => vec![0.0; t.elem_count()],
            }
        };
        let v = loss
            .to_dtype(DType::F64)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        (v, get(p.as_tensor()), get(c.as_tensor()))
    }

    fn all_terms() -> [DenseTerms; 3] {
        [
            DenseTerms {
                conf: true,
                grad: true,
                alpha: CONF_ALPHA,
            },
            DenseTerms {
                conf: false,
                grad: true,
                alpha: CONF_ALPHA,
            },
            DenseTerms {
                conf: false,
                grad: false,
                alpha: CONF_ALPHA,
            },
        ]
    }

    #[test]
    fn value_and_gradients_equal_the_composed_loss() {
        // Odd sizes, so every scale of the gradient term has a partial last row and column;
        // 2x3 has only the first scale, 1-pixel-wide maps none.
        for shape in [
            [1, 2, 9, 11, 3],
            [2, 1, 17, 6, 1],
            [1, 1, 2, 3, 3],
            [1, 2, 5, 1, 3],
        ] {
            let k = case(shape);
            for terms in all_terms() {
                let (va, pa, ca) = run(&k, terms, false, DType::F64);
                let (vb, pb, cb) = run(&k, terms, true, DType::F64);
                assert!(
                    (va - vb).abs() < 1e-10 * (1.0 + va.abs()),
                    "{shape:?} {terms:?}: {va} vs {vb}"
                );
                for (name, a, b) in [("prediction", &pa, &pb), ("confidence", &ca, &cb)] {
                    if !terms.conf && name == "confidence" {
                        assert!(
                            b.iter().all(|&x| x == 0.0),
                            "no confidence gradient without its terms"
                        );
                        continue;
                    }
                    for (i, (x, y)) in a.iter().zip(b.iter()).enumerate() {
                        assert!(
                            (x - y).abs() < 1e-9 * (1.0 + x.abs()),
                            "{shape:?} {terms:?} {name} {i}: {x} vs {y}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn gradients_match_finite_differences() {
        let k = case([1, 2, 5, 6, 3]);
        let terms = all_terms()[0];
        let (_, gp, gc) = run(&k, terms, true, DType::F64);
        let dev = Device::Cpu;
        let f = |pred: &[f64], conf: &[f64]| {
            let p = Tensor::from_vec(pred.to_vec(), &k.shape, &dev).unwrap();
            let c = Tensor::from_vec(conf.to_vec(), &k.shape[..4], &dev).unwrap();
            fused_dense_loss(&p, &c, &k.gt, &k.mask, terms)
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        let eps = 1e-6;
        for i in (0..k.pred.len()).step_by(3) {
            let (mut a, mut b) = (k.pred.clone(), k.pred.clone());
            a[i] += eps;
            b[i] -= eps;
            let fd = (f(&a, &k.conf) - f(&b, &k.conf)) / (2.0 * eps);
            assert!(
                (fd - gp[i]).abs() < 1e-5 * (1.0 + fd.abs()),
                "prediction {i}: {fd} vs {}",
                gp[i]
            );
        }
        for i in 0..k.conf.len() {
            let (mut a, mut b) = (k.conf.clone(), k.conf.clone());
            a[i] += eps;
            b[i] -= eps;
            let fd = (f(&k.pred, &a) - f(&k.pred, &b)) / (2.0 * eps);
            assert!(
                (fd - gc[i]).abs() < 1e-5 * (1.0 + fd.abs()),
                "confidence {i}: {fd} vs {}",
                gc[i]
            );
        }
    }

    #[test]
    fn f32_inputs_give_f32_outputs_close_to_the_composed_loss() {
        let k = case([1, 3, 12, 16, 3]);
        let terms = all_terms()[0];
        let (va, pa, _) = run(&k, terms, false, DType::F32);
        let (vb, pb, _) = run(&k, terms, true, DType::F32);
        assert!((va - vb).abs() < 1e-4 * (1.0 + va.abs()), "{va} vs {vb}");
        let worst = pa
            .iter()
            .zip(&pb)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-5, "largest gradient difference {worst}");
    }

    #[test]
    fn mismatched_shapes_are_an_error() {
        let dev = Device::Cpu;
        let p = Tensor::zeros((1, 1, 2, 2, 3), DType::F32, &dev).unwrap();
        let c = Tensor::ones((1, 1, 2, 3), DType::F32, &dev).unwrap();
        let m = Tensor::ones((1, 1, 2, 2), DType::F32, &dev).unwrap();
        let err = fused_dense_loss(&p, &c, &p, &m, all_terms()[0])
            .unwrap_err()
            .to_string();
        assert!(err.contains("[1, 1, 2, 3]"), "{err}");
    }
}
