//! A similarity (or rigid) fit between two point sets that tolerates a large share of wrong
//! correspondences, such as the points of a moving object: least median of squares over
//! small random samples finds a fit that the majority agrees with, a robust spread of its
//! residuals separates inliers from outliers, and Umeyama on the inliers refines it.
//!
//! Least median of squares breaks down only past half of the points, so one moving object
//! covering 30% of an image cannot drag the fit, which a plain least-squares fit would.

use super::align::{median, umeyama, Sim3};
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Settings of [`robust_fit`].
#[derive(Debug, Clone, PartialEq)]
pub struct RobustFitOptions {
    /// Fit a rigid transform (scale 1) instead of a similarity.
    pub fix_scale: bool,
    /// Fewer inliers than this is a failed fit.
    pub min_inliers: usize,
    /// A smaller share of inliers among the correspondences is a failed fit.
    pub min_inlier_fraction: f64,
    /// Random minimal samples tried by least median of squares.
    pub samples: usize,
    /// Residuals under this many robust standard deviations are inliers.
    pub inlier_sigmas: f64,
    /// A fitted scale outside `1/max_scale_change..=max_scale_change` is a failed fit: two
    /// runs of the same scene at the model's normalised scale do not differ that much.
    pub max_scale_change: f64,
    /// The inlier threshold is at most this fraction of the point set's size (the median
    /// distance of `dst` from its centroid): the robust spread alone would call half of any
    /// point set inliers, unrelated ones included.
    pub max_threshold_fraction: f64,
}

impl Default for RobustFitOptions {
    fn default() -> Self {
        RobustFitOptions {
            fix_scale: false,
            min_inliers: MIN_INLIERS,
            min_inlier_fraction: 0.25,
            samples: 64,
            inlier_sigmas: 3.0,
            max_scale_change: 4.0,
            max_threshold_fraction: 0.05,
        }
    }
}

/// Inliers a fit needs by default: well over the 3 points a similarity is determined by, so
/// that a handful of accidental agreements does not pass as a fit.
pub const MIN_INLIERS: usize = 50;

/// A successful fit.
#[derive(Debug, Clone, PartialEq)]
pub struct RobustFit {
    /// `dst ~ s R src + t`.
    pub sim3: Sim3,
    pub inliers: usize,
    pub correspondences: usize,
    /// Root mean square residual of the inliers, in `dst` units.
    pub rms: f64,
    /// The inlier threshold the residuals were held to, in `dst` units.
    pub threshold: f64,
}

/// Why a fit was refused; each names the counts it was refused on.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FitError {
    #[error("{got} correspondences, at least {need} needed")]
    TooFewCorrespondences { got: usize, need: usize },
    #[error("too few inliers: {inliers} of {correspondences} (at least {need} and {fraction:.0}% needed)", fraction = 100.0 * .min_fraction)]
    TooFewInliers {
        inliers: usize,
        correspondences: usize,
        need: usize,
        min_fraction: f64,
    },
    #[error("the fitted scale {scale} changes by more than {max}x")]
    ScaleJump { scale: f64, max: f64 },
    #[error("the points are degenerate (all on one point or line)")]
    Degenerate,
}

/// The upper median (selection, not a sort: it runs once per sample).
fn upper_median(v: &mut [f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let k = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
    Some(*m)
}

fn residuals(fit: &Sim3, src: &[Vector3<f64>], dst: &[Vector3<f64>]) -> Vec<f64> {
    src.iter()
        .zip(dst)
        .map(|(s, d)| (fit.apply(s) - d).norm())
        .collect()
}

/// Fits `dst ~ s R src + t` robustly (see the module documentation). Deterministic: the random
/// samples are drawn from a fixed seed.
pub fn robust_fit(
    src: &[Vector3<f64>],
    dst: &[Vector3<f64>],
    opts: &RobustFitOptions,
) -> Result<RobustFit, FitError> {
    let n = src.len().min(dst.len());
    let need = opts.min_inliers.max(4);
    if n < need {
        return Err(FitError::TooFewCorrespondences { got: n, need });
    }
    let (src, dst) = (&src[..n], &dst[..n]);
    // Least median of squares over minimal samples (4 points: 3 determine a similarity, the
    // fourth rejects many degenerate draws).
    let mut rng = ChaCha8Rng::seed_from_u64(0x005e_ed0f_c4a1 ^ n as u64);
    let mut best: Option<(f64, Sim3)> = None;
    for _ in 0..opts.samples {
        let idx: [usize; 4] = std::array::from_fn(|_| rng.gen_range(0..n));
        let s: Vec<_> = idx.iter().map(|&i| src[i]).collect();
        let d: Vec<_> = idx.iter().map(|&i| dst[i]).collect();
        let Some(fit) = umeyama(&s, &d, opts.fix_scale) else {
            continue;
        };
        if !fit.scale.is_finite() || fit.scale <= 0.0 {
            continue;
        }
        let mut r2: Vec<f64> = residuals(&fit, src, dst).iter().map(|r| r * r).collect();
        let Some(med) = upper_median(&mut r2) else {
            continue;
        };
        if best.as_ref().is_none_or(|(m, _)| med < *m) {
            best = Some((med, fit));
        }
    }
    // The least-squares fit of everything competes too: with clean data it is the best.
    if let Some(all) = umeyama(src, dst, opts.fix_scale) {
        let mut r2: Vec<f64> = residuals(&all, src, dst).iter().map(|r| r * r).collect();
        if let Some(med) = upper_median(&mut r2) {
            if best.as_ref().is_none_or(|(m, _)| med < *m) {
                best = Some((med, all));
            }
        }
    }
    let Some((med2, mut fit)) = best else {
        return Err(FitError::Degenerate);
    };
    // Rousseeuw's robust standard deviation of the residuals, with a floor relative to the
    // size of the point set so that exact data keeps rounding-level residuals as inliers.
    let centre = dst.iter().sum::<Vector3<f64>>() / n as f64;
    let mut spread: Vec<f64> = dst.iter().map(|d| (d - centre).norm()).collect();
    let size = median(&mut spread).unwrap_or(0.0).max(f64::MIN_POSITIVE);
    let sigma = 1.4826 * (1.0 + 5.0 / (n as f64 - 4.0).max(1.0)) * med2.sqrt();
    let threshold = (opts.inlier_sigmas * sigma)
        .min(opts.max_threshold_fraction * size)
        .max(1e-6 * size);
    let mut inliers: Vec<usize> = Vec::new();
    // Refine on the inliers; the inlier set is re-taken from each refined fit.
    for _ in 0..3 {
        let r = residuals(&fit, src, dst);
        inliers = (0..n).filter(|&i| r[i] <= threshold).collect();
        if inliers.len() < 4 {
            break;
        }
        let s: Vec<_> = inliers.iter().map(|&i| src[i]).collect();
        let d: Vec<_> = inliers.iter().map(|&i| dst[i]).collect();
        match umeyama(&s, &d, opts.fix_scale) {
            Some(f) => fit = f,
            None => return Err(FitError::Degenerate),
        }
    }
    let r = residuals(&fit, src, dst);
    inliers.retain(|&i| r[i] <= threshold);
    if inliers.len() < need || (inliers.len() as f64) < opts.min_inlier_fraction * n as f64 {
        return Err(FitError::TooFewInliers {
            inliers: inliers.len(),
            correspondences: n,
            need,
            min_fraction: opts.min_inlier_fraction,
        });
    }
    let max = opts.max_scale_change;
    if !(fit.scale.is_finite() && fit.scale >= 1.0 / max && fit.scale <= max) {
        return Err(FitError::ScaleJump {
            scale: fit.scale,
            max,
        });
    }
    let rms = (inliers.iter().map(|&i| r[i] * r[i]).sum::<f64>() / inliers.len() as f64).sqrt();
    Ok(RobustFit {
        sim3: fit,
        inliers: inliers.len(),
        correspondences: n,
        rms,
        threshold,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Unit};

    /// A scene of points in front of a camera (a 20x20 pixel grid at depths 2..4), in one
    /// run's world, and the similarity to the other run's world.
    fn scene() -> (Vec<Vector3<f64>>, Sim3) {
        let pts = (0..400)
            .map(|i| {
                let (x, y) = ((i % 20) as f64 / 19.0 - 0.5, (i / 20) as f64 / 19.0 - 0.5);
                let z = 2.0 + ((i * 7919) % 100) as f64 / 50.0;
                Vector3::new(x * z, y * z, z)
            })
            .collect();
        let rot =
            Rotation3::from_axis_angle(&Unit::new_normalize(Vector3::new(0.2, 1.0, -0.1)), 0.3);
        let truth = Sim3 {
            scale: 1.3,
            rotation: *rot.matrix(),
            translation: Vector3::new(0.4, -0.1, 0.25),
        };
        (pts, truth)
    }

    fn error(fit: &Sim3, truth: &Sim3) -> (f64, f64, f64) {
        (
            (fit.scale - truth.scale).abs(),
            (fit.rotation - truth.rotation).norm(),
            (fit.translation - truth.translation).norm(),
        )
    }

    /// One moving object covering 30% of the image (a block of 12x10 of the 20x20 pixels)
    /// seen 0.5 further right in one run than in the other, plus small noise everywhere: the
    /// least-squares fit is dragged, the robust fit is not and marks the object's points as
    /// outliers.
    #[test]
    fn a_moving_object_over_30_percent_of_the_image_does_not_drag_the_fit() {
        let (src, truth) = scene();
        let moving = |i: usize| (i % 20) < 12 && (i / 20) < 10;
        assert_eq!((0..400).filter(|&i| moving(i)).count(), 120);
        let dst: Vec<_> = src
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let noise = 1e-3 * Vector3::new((i as f64).sin(), (i as f64).cos(), 0.0);
                let shift = if moving(i) {
                    Vector3::new(0.5, 0.0, 0.0)
                } else {
                    Vector3::zeros()
                };
                truth.apply(&(p + shift)) + noise
            })
            .collect();
        let plain = umeyama(&src, &dst, false).unwrap();
        let (_, _, plain_t) = error(&plain, &truth);
        assert!(plain_t > 0.1, "least squares is dragged by {plain_t}");
        let fit = robust_fit(&src, &dst, &RobustFitOptions::default()).unwrap();
        let (ds, dr, dt) = error(&fit.sim3, &truth);
        assert!(ds < 2e-3 && dr < 2e-3 && dt < 5e-3, "{ds} {dr} {dt}");
        assert_eq!(fit.correspondences, 400);
        assert!((275..=280).contains(&fit.inliers), "{}", fit.inliers);
        assert!(fit.rms < 3e-3, "{}", fit.rms);
    }

    #[test]
    fn the_scale_can_be_fixed() {
        let (src, truth) = scene();
        let rigid = Sim3 {
            scale: 1.0,
            ..truth
        };
        let dst: Vec<_> = src.iter().map(|p| rigid.apply(p)).collect();
        let fit = robust_fit(
            &src,
            &dst,
            &RobustFitOptions {
                fix_scale: true,
                ..Default::default()
            },
        )
        .unwrap();
        assert_eq!(fit.sim3.scale, 1.0);
        assert_eq!(fit.inliers, 400);
        let (_, dr, dt) = error(&fit.sim3, &rigid);
        assert!(dr < 1e-9 && dt < 1e-9, "{dr} {dt}");
    }

    #[test]
    fn too_few_points_or_inliers_are_refused_with_the_counts() {
        let (src, truth) = scene();
        let dst: Vec<_> = src.iter().map(|p| truth.apply(p)).collect();
        let e = robust_fit(&src[..20], &dst[..20], &RobustFitOptions::default()).unwrap_err();
        assert_eq!(e, FitError::TooFewCorrespondences { got: 20, need: 50 });
        // Unrelated point sets: nothing agrees.
        let noise: Vec<_> = (0..400)
            .map(|i| {
                let f = i as f64;
                Vector3::new((f * 1.7).sin(), (f * 2.3).cos(), (f * 0.37).sin() * 3.0)
            })
            .collect();
        let e = robust_fit(&src, &noise, &RobustFitOptions::default()).unwrap_err();
        assert!(
            matches!(
                e,
                FitError::TooFewInliers {
                    correspondences: 400,
                    ..
                } | FitError::ScaleJump { .. }
            ),
            "{e}"
        );
        assert!(
            e.to_string().contains("400") || e.to_string().contains("scale"),
            "{e}"
        );
    }
}
