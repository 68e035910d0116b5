//! The training losses of the paper (Sec. 3.4), in the form of VGGT's released training code.
//!
//! - Camera: Huber on the 9-d pose encoding of every camera-head iteration, iteration `i` of
//!   `n` weighted `0.6^(n-1-i)` (later iterations count more), summed.
//! - Depth and point maps: with `err = ||pred - gt||_2` per supervised pixel,
//!   `L_reg = mean(err)`, `L_conf = mean(c * err - alpha * log c)` (alpha = 0.2, `c >= 1` the
//!   predicted confidence) and `L_grad`, the absolute x/y finite differences of the masked
//!   residual (`grad pred - grad gt`), weighted by the confidence when the confidence term is on,
//!   averaged over 4 scales (subsampling 1, 2, 4, 8).
//! - Motion: `L_reg` (+ `L_conf` when asked), no gradient term, supervised only where the
//!   point is visible in the query frame (the caller's mask). With `--motion-balanced` (not the
//!   paper's) the trainer averages it over the moving and the static pixels apart and takes the
//!   mean of the two ([`moving_and_static_masks`]).
//!
//! Every mean is over the supervised pixels (the mask's sum). The functions take any float
//! dtype, so the unit tests check the gradients in f64 against finite differences.
//!
//! Choices the paper leaves open, decided here: Huber's delta is 0.1 (pose-encoding units:
//! normalised translation, quaternion, radians), the gradient term's residual is not clamped and
//! VGGT's 98% quantile filter is not applied (the synthetic ground truth has no outliers).

use candle_core::{DType, Result, Tensor, D};

/// VGGT's alpha of the confidence term.
pub const CONF_ALPHA: f64 = 0.2;
/// Weight ratio between consecutive camera-head iterations.
pub const CAMERA_ITER_GAMMA: f64 = 0.6;
/// Huber transition (pose-encoding units).
pub const HUBER_DELTA: f64 = 0.1;
/// Subsampling factors of the multi-scale gradient term.
pub const GRAD_SCALES: [usize; 4] = [1, 2, 4, 8];

/// Element-wise Huber: `0.5 d^2` for `|d| <= delta`, else `delta (|d| - delta/2)`.
pub fn huber(d: &Tensor, delta: f64) -> Result<Tensor> {
    let a = d.abs()?;
    let q = a.clamp(0.0, delta)?;
    // 0.5 q^2 + delta (a - q)
    (q.sqr()? * 0.5)? + ((a - &q)? * delta)?
}

/// Camera loss over the camera-head iterations: `sum_i 0.6^(n-1-i) mean(huber(pred_i - gt))`.
/// `preds`: one `[B, S, 9]` per iteration; `gt`: `[B, S, 9]`.
pub fn camera_loss(preds: &[Tensor], gt: &Tensor) -> Result<Tensor> {
    let n = preds.len();
    let mut total: Option<Tensor> = None;
    for (i, p) in preds.iter().enumerate() {
        let w = CAMERA_ITER_GAMMA.powi((n - 1 - i) as i32);
        let l = (huber(&(p - gt)?, HUBER_DELTA)?.mean_all()? * w)?;
        total = Some(match total {
            Some(t) => (t + l)?,
            None => l,
        });
    }
    match total {
        Some(t) => Ok(t),
        None => candle_core::bail!("camera loss: no camera-head iteration"),
    }
}

/// Which terms of a dense loss are on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DenseTerms {
    pub conf: bool,
    pub grad: bool,
    pub alpha: f64,
}

/// The parts of one dense loss (each a scalar tensor); `total` is their sum.
#[derive(Debug, Clone)]
pub struct DenseLoss {
    pub reg: Tensor,
    pub conf: Option<Tensor>,
    pub grad: Option<Tensor>,
    pub total: Tensor,
}

/// Dense regression loss. `pred`, `gt`: `[B, S, H, W, C]`; `conf`: `[B, S, H, W]` (>= 1);
/// `mask`: `[B, S, H, W]` with 1 on supervised pixels, 0 elsewhere.
pub fn dense_loss(
    pred: &Tensor,
    conf: &Tensor,
    gt: &Tensor,
    mask: &Tensor,
    terms: DenseTerms,
) -> Result<DenseLoss> {
    let mask = mask.to_dtype(pred.dtype())?;
    let m5 = mask.unsqueeze(D::Minus1)?;
    let diff = (pred - gt)?.broadcast_mul(&m5)?;
    // sqrt(sum d^2 + tiny) keeps the gradient finite at err = 0 (masked pixels).
    let err = (diff.sqr()?.sum(D::Minus1)? + 1e-20)?.sqrt()?;
    let count = mask
        .sum_all()?
        .to_dtype(DType::F64)?
        .to_scalar::<f64>()?
        .max(1.0);
    let reg = ((&err * &mask)?.sum_all()? / count)?;
    let mut total = reg.clone();
    let conf_term = if terms.conf {
        let per = ((conf * &err)? - (conf.log()? * terms.alpha)?)?;
        let c = ((per * &mask)?.sum_all()? / count)?;
        total = (total + &c)?;
        Some(c)
    } else {
        None
    };
    let grad_term = if terms.grad {
        let weight = if terms.conf { Some(conf) } else { None };
        let g = gradient_loss(&diff, &mask, weight)?;
        total = (total + &g)?;
        Some(g)
    } else {
        None
    };
    Ok(DenseLoss {
        reg,
        conf: conf_term,
        grad: grad_term,
        total,
    })
}

/// The regression term a prediction of zero everywhere would score: `sum ||gt||` over the
/// supervised pixels over their count. For the motion loss this is the zero-motion baseline the
/// motion head has to beat (the trainer logs it beside the motion loss).
pub fn zero_prediction_loss(gt: &Tensor, mask: &Tensor) -> Result<f64> {
    let mask = mask.to_dtype(DType::F64)?;
    let norm = gt.to_dtype(DType::F64)?.sqr()?.sum(D::Minus1)?.sqrt()?;
    let count = mask.sum_all()?.to_scalar::<f64>()?.max(1.0);
    Ok((norm * mask)?.sum_all()?.to_scalar::<f64>()? / count)
}

/// Flow (scene units) from which a supervised motion pixel counts as moving in
/// [`moving_and_static_masks`]: the synthetic scenes' static points move by float rounding only.
pub const MOVING_FLOW: f64 = 1e-4;

/// The supervised pixels of `mask` split by their ground-truth flow into moving ones and static
/// ones (two 0/1 masks of `mask`'s shape), or `None` when either set is empty. A loss averaged
/// over each set and halved gives the moving and the static pixels half each: with one mean
/// over mostly static pixels, zero motion is the minimiser wherever the head is unsure a pixel
/// moves. `gt` `[B, S, H, W, 3]`, `mask` `[B, S, H, W]`.
pub fn moving_and_static_masks(gt: &Tensor, mask: &Tensor) -> Result<Option<(Tensor, Tensor)>> {
    let flow = gt.to_dtype(mask.dtype())?.sqr()?.sum(D::Minus1)?.sqrt()?;
    let supervised = mask.gt(0.0)?;
    let moving = flow.ge(MOVING_FLOW)?.mul(&supervised)?;
    let still = supervised.sub(&moving)?;
    let count =
        |m: &Tensor| -> Result<f64> { m.to_dtype(DType::F64)?.sum_all()?.to_scalar::<f64>() };
    if count(&moving)? == 0.0 || count(&still)? == 0.0 {
        return Ok(None);
    }
    Ok(Some((
        moving.to_dtype(mask.dtype())?,
        still.to_dtype(mask.dtype())?,
    )))
}

/// The total of [`dense_loss`] for training: on the CPU the fused op
/// ([`super::fused_loss::fused_dense_loss`], one node of the graph instead of some sixty over
/// the full-resolution maps), elsewhere the composed form.
pub fn dense_loss_total(
    pred: &Tensor,
    conf: &Tensor,
    gt: &Tensor,
    mask: &Tensor,
    terms: DenseTerms,
) -> Result<Tensor> {
    if pred.device().is_cpu() {
        super::fused_loss::fused_dense_loss(pred, conf, gt, mask, terms)
    } else {
        Ok(dense_loss(pred, conf, gt, mask, terms)?.total)
    }
}

/// Every `step`-th index of an axis (a strided view by gather).
fn subsample(t: &Tensor, dim: usize, step: usize) -> Result<Tensor> {
    if step == 1 {
        return Ok(t.clone());
    }
    let n = t.dim(dim)?;
    let idx: Vec<u32> = (0..n as u32).step_by(step).collect();
    let idx = Tensor::new(idx.as_slice(), t.device())?;
    t.index_select(&idx, dim)
}

/// Multi-scale gradient term on the masked residual `diff` `[B, S, H, W, C]`: at each scale,
/// `sum |dx diff| w + sum |dy diff| w` over pixel pairs that are both supervised, divided by the
/// supervised pixel count at that scale; `w` the confidence of the second pixel when given.
/// The mean over the scales that have at least two pixels per axis.
pub fn gradient_loss(diff: &Tensor, mask: &Tensor, conf: Option<&Tensor>) -> Result<Tensor> {
    let (_, _, h, w, _) = diff.dims5()?;
    let mut terms = Vec::new();
    for &s in GRAD_SCALES.iter() {
        if h.div_ceil(s) < 2 || w.div_ceil(s) < 2 {
            continue;
        }
        let d = subsample(&subsample(diff, 2, s)?, 3, s)?;
        let m = subsample(&subsample(mask, 2, s)?, 3, s)?;
        let c = match conf {
            Some(c) => Some(subsample(&subsample(c, 2, s)?, 3, s)?),
            None => None,
        };
        let (hs, ws) = (d.dim(2)?, d.dim(3)?);
        let mut parts = Vec::new();
        for (axis, len) in [(3usize, ws), (2usize, hs)] {
            let a = d.narrow(axis, 1, len - 1)?;
            let b = d.narrow(axis, 0, len - 1)?;
            let g = (a - b)?.abs()?.sum(D::Minus1)?;
            let pm = (m.narrow(axis, 1, len - 1)? * m.narrow(axis, 0, len - 1)?)?;
            let mut g = (g * pm)?;
            if let Some(c) = &c {
                g = (g * c.narrow(axis, 1, len - 1)?)?;
            }
            parts.push(g.sum_all()?);
        }
        let count = m
            .sum_all()?
            .to_dtype(DType::F64)?
            .to_scalar::<f64>()?
            .max(1.0);
        terms.push(((&parts[0] + &parts[1])? / count)?);
    }
    if terms.is_empty() {
        return Tensor::zeros((), diff.dtype(), diff.device());
    }
    let n = terms.len() as f64;
    Tensor::stack(&terms, 0)?.sum_all()? / n
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn t(v: &[f64], shape: &[usize]) -> Tensor {
        Tensor::from_vec(v.to_vec(), shape, &Device::Cpu).unwrap()
    }

    fn scalar(x: &Tensor) -> f64 {
        x.to_scalar::<f64>().unwrap()
    }

    #[test]
    fn huber_matches_hand_values() {
        let d = t(&[0.05, -0.05, 0.3, -2.0], &[4]);
        let h: Vec<f64> = huber(&d, 0.1).unwrap().to_vec1().unwrap();
        let want = [
            0.5 * 0.0025,
            0.5 * 0.0025,
            0.1 * (0.3 - 0.05),
            0.1 * (2.0 - 0.05),
        ];
        for (a, b) in h.iter().zip(want) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
    }

    #[test]
    fn camera_loss_weights_later_iterations_more() {
        // B = 1, S = 1, 9 components; iteration errors 1.0 (first) and 0.0 (last).
        let gt = t(&[0.0; 9], &[1, 1, 9]);
        let p0 = t(&[1.0; 9], &[1, 1, 9]);
        let p1 = t(&[0.02; 9], &[1, 1, 9]);
        let l = scalar(&camera_loss(&[p0, p1], &gt).unwrap());
        // 0.6 * huber(1.0) + 1.0 * huber(0.02) = 0.6 * 0.1 * 0.95 + 0.5 * 0.0004
        let want = 0.6 * 0.1 * 0.95 + 0.5 * 0.0004;
        assert!((l - want).abs() < 1e-12, "{l} vs {want}");
    }

    #[test]
    fn dense_loss_matches_hand_values() {
        // 1 x 1 x 1 x 2 pixels, C = 2; the second pixel masked out.
        let pred = t(&[3.0, 4.0, 100.0, 100.0], &[1, 1, 1, 2, 2]);
        let gt = t(&[0.0, 0.0, 0.0, 0.0], &[1, 1, 1, 2, 2]);
        let conf = t(&[2.0, 5.0], &[1, 1, 1, 2]);
        let mask = t(&[1.0, 0.0], &[1, 1, 1, 2]);
        let terms = DenseTerms {
            conf: true,
            grad: true,
            alpha: 0.2,
        };
        let l = dense_loss(&pred, &conf, &gt, &mask, terms).unwrap();
        assert!((scalar(&l.reg) - 5.0).abs() < 1e-9);
        let want_conf = 2.0 * 5.0 - 0.2 * 2f64.ln();
        assert!((scalar(l.conf.as_ref().unwrap()) - want_conf).abs() < 1e-9);
        // One pixel pair along x, but only one side is supervised: no gradient term.
        assert!(scalar(l.grad.as_ref().unwrap()).abs() < 1e-12);
        assert!((scalar(&l.total) - 5.0 - want_conf).abs() < 1e-9);
    }

    #[test]
    fn zero_prediction_loss_is_the_regression_term_of_a_zero_prediction() {
        let gt = t(&[3.0, 4.0, 1.0, 0.0, 100.0, 100.0], &[1, 1, 1, 3, 2]);
        let mask = t(&[1.0, 1.0, 0.0], &[1, 1, 1, 3]);
        let zero = zero_prediction_loss(&gt, &mask).unwrap();
        assert!((zero - 3.0).abs() < 1e-12, "(5 + 1) / 2, got {zero}");
        let terms = DenseTerms {
            conf: false,
            grad: false,
            alpha: 0.2,
        };
        let conf = t(&[1.0; 3], &[1, 1, 1, 3]);
        let l = dense_loss(&gt.zeros_like().unwrap(), &conf, &gt, &mask, terms).unwrap();
        assert!((scalar(&l.total) - zero).abs() < 1e-9);
        // Nothing supervised: zero, not NaN.
        let none = zero_prediction_loss(&gt, &mask.zeros_like().unwrap()).unwrap();
        assert_eq!(none, 0.0);
    }

    #[test]
    fn moving_and_static_masks_split_the_supervised_pixels_by_their_flow() {
        // Four supervised pixels, one moving, and one unsupervised moving pixel.
        let gt = t(
            &[
                0.0, 0.0, 0.0, 0.3, 0.4, 0.0, 0.0, 0.0, 1e-6, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0,
            ],
            &[1, 1, 1, 5, 3],
        );
        let mask = t(&[1.0, 1.0, 1.0, 1.0, 0.0], &[1, 1, 1, 5]);
        let (moving, still) = moving_and_static_masks(&gt, &mask).unwrap().unwrap();
        let v = |m: &Tensor| -> Vec<f64> { m.flatten_all().unwrap().to_vec1().unwrap() };
        assert_eq!(v(&moving), vec![0.0, 1.0, 0.0, 0.0, 0.0]);
        assert_eq!(v(&still), vec![1.0, 0.0, 1.0, 1.0, 0.0]);
        // Zero motion's halves: the moving pixel's flow, and nothing on the static ones.
        assert!((zero_prediction_loss(&gt, &moving).unwrap() - 0.5).abs() < 1e-12);
        assert!(zero_prediction_loss(&gt, &still).unwrap() < 1e-5);
        // A clip without moving pixels has no split.
        let none = moving_and_static_masks(&gt.zeros_like().unwrap(), &mask).unwrap();
        assert!(none.is_none());
    }

    #[test]
    fn gradient_term_matches_hand_values() {
        // 1 x 1 x 2 x 2, C = 1, all supervised, no confidence: residual [[1, 3], [0, 0]].
        let diff = t(&[1.0, 3.0, 0.0, 0.0], &[1, 1, 2, 2, 1]);
        let mask = t(&[1.0; 4], &[1, 1, 2, 2]);
        // scale 1 only (2x2 subsampled by 2 is 1x1): x pairs |3-1| + |0-0| = 2,
        // y pairs |0-1| + |0-3| = 4; 6 / 4 pixels.
        let g = scalar(&gradient_loss(&diff, &mask, None).unwrap());
        assert!((g - 1.5).abs() < 1e-12, "{g}");
    }

    /// Central finite differences of `f` at every entry of `x` against autograd.
    fn check_grad(x0: &[f64], shape: &[usize], f: &dyn Fn(&Tensor) -> Tensor) {
        let var = Var::from_tensor(&t(x0, shape)).unwrap();
        let loss = f(var.as_tensor());
        let grads = loss.backward().unwrap();
        let g: Vec<f64> = grads
            .get(var.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let eps = 1e-6;
        for i in 0..x0.len() {
            let mut a = x0.to_vec();
            let mut b = x0.to_vec();
            a[i] += eps;
            b[i] -= eps;
            let fd = (scalar(&f(&t(&a, shape))) - scalar(&f(&t(&b, shape)))) / (2.0 * eps);
            assert!(
                (fd - g[i]).abs() < 1e-5 * (1.0 + fd.abs()),
                "entry {i}: finite difference {fd} vs autograd {}",
                g[i]
            );
        }
    }

    fn values(n: usize, salt: u64) -> Vec<f64> {
        // Deterministic, away from the kinks of |x| and Huber.
        (0..n)
            .map(|i| {
                let x = ((i as u64 * 2654435761 + salt * 97) % 1000) as f64 / 1000.0;
                0.3 + 1.7 * x
            })
            .collect()
    }

    #[test]
    fn camera_loss_gradient_matches_finite_differences() {
        let gt = t(&values(18, 1), &[1, 2, 9]);
        let x0: Vec<f64> = values(18, 2).iter().map(|v| v * 0.2).collect();
        check_grad(&x0, &[1, 2, 9], &|x| {
            let x2 = (x * 0.5).unwrap();
            camera_loss(&[x.clone(), x2], &gt).unwrap()
        });
    }

    #[test]
    fn dense_loss_gradients_match_finite_differences() {
        let shape = [1, 2, 3, 4, 3];
        let n: usize = shape.iter().product();
        let gt = t(&values(n, 3), &shape);
        let mask_v: Vec<f64> = (0..24)
            .map(|i| if i % 5 == 3 { 0.0 } else { 1.0 })
            .collect();
        let mask = t(&mask_v, &[1, 2, 3, 4]);
        let conf0: Vec<f64> = values(24, 4).iter().map(|v| 1.0 + v).collect();
        let conf = t(&conf0, &[1, 2, 3, 4]);
        let pred0: Vec<f64> = values(n, 5)
            .iter()
            .zip(values(n, 6))
            .map(|(a, b)| a * 1.3 - b)
            .collect();
        let terms = DenseTerms {
            conf: true,
            grad: true,
            alpha: CONF_ALPHA,
        };
        // With respect to the prediction ...
        check_grad(&pred0, &shape, &|p| {
            dense_loss(p, &conf, &gt, &mask, terms).unwrap().total
        });
        // ... and to the confidence.
        let pred = t(&pred0, &shape);
        check_grad(&conf0, &[1, 2, 3, 4], &|c| {
            dense_loss(&pred, c, &gt, &mask, terms).unwrap().total
        });
        // Motion form: regression only.
        let reg_only = DenseTerms {
            conf: false,
            grad: false,
            alpha: CONF_ALPHA,
        };
        check_grad(&pred0, &shape, &|p| {
            dense_loss(p, &conf, &gt, &mask, reg_only).unwrap().total
        });
    }
}
