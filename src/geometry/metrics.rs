//! The paper's metrics (Sec. 4.1, St4RTrack's protocol; dept3r_additions.md §3).
//!
//! `dist = ||s P^ - P||` with `s` the median scale factor (ground truth over prediction),
//! `APD = 100 * mean_{d in {0.1, 0.3, 0.5, 1.0}} fraction(dist < d)` (strict, as the paper's
//! equation writes it) and `EPE = mean dist`. Distances are in the ground truth's unit (metres),
//! which is why ground truth is never normalised before scoring.

use super::align::{median, median_scale};

/// APD thresholds in metres.
pub const APD_THRESHOLDS: [f64; 4] = [0.1, 0.3, 0.5, 1.0];

/// One APD/EPE evaluation.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Scores {
    /// Average percent of points within the thresholds, 0..=100.
    pub apd: f64,
    /// Mean end-point error, ground-truth units.
    pub epe: f64,
    /// Number of points scored.
    pub count: usize,
    /// The scale factor applied to the prediction (the global one, or the median of the
    /// per-trajectory ones).
    pub scale: f64,
}

fn dist(a: &[f32; 3], s: f64, b: &[f32; 3]) -> f64 {
    let d = |i: usize| s * a[i] as f64 - b[i] as f64;
    (d(0) * d(0) + d(1) * d(1) + d(2) * d(2)).sqrt()
}

fn from_dists(dists: &[f64], scale: f64) -> Option<Scores> {
    if dists.is_empty() {
        return None;
    }
    let n = dists.len() as f64;
    let mut frac = 0.0;
    for th in APD_THRESHOLDS {
        frac += dists.iter().filter(|d| **d < th).count() as f64 / n;
    }
    Some(Scores {
        apd: 100.0 * frac / APD_THRESHOLDS.len() as f64,
        epe: dists.iter().sum::<f64>() / n,
        count: dists.len(),
        scale,
    })
}

/// APD/EPE of `scale * pred` against `gt` (equal lengths; extra elements are ignored).
pub fn scores_with_scale(pred: &[[f32; 3]], gt: &[[f32; 3]], scale: f64) -> Option<Scores> {
    let d: Vec<f64> = pred
        .iter()
        .zip(gt)
        .map(|(p, g)| dist(p, scale, g))
        .collect();
    from_dists(&d, scale)
}

/// The paper's number: one median scale factor over all evaluated points of a sequence.
/// `None` without points or when the prediction collapsed to the origin.
pub fn global_median_scores(pred: &[[f32; 3]], gt: &[[f32; 3]]) -> Option<Scores> {
    let n = pred.len().min(gt.len());
    let s = median_scale(&pred[..n], &gt[..n])?;
    scores_with_scale(&pred[..n], &gt[..n], s)
}

/// St4RTrack's per-trajectory variant: each track `i` gets its own
/// `s_i = median_t ||P_i(t)|| / median_t ||P^_i(t)||` over its evaluated times. The layout is
/// time-major, element `t * n_tracks + i`; `mask` selects the evaluated elements. Tracks whose
/// prediction collapsed are scored unscaled (s = 1) rather than dropped, so a degenerate
/// prediction cannot improve its score. `Scores::scale` reports the median of the `s_i`.
pub fn per_trajectory_scores(
    pred: &[[f32; 3]],
    gt: &[[f32; 3]],
    mask: &[bool],
    n_tracks: usize,
) -> Option<Scores> {
    if n_tracks == 0 || pred.len() != gt.len() || mask.len() != gt.len() {
        return None;
    }
    let frames = gt.len() / n_tracks;
    let mut dists = Vec::new();
    let mut scales = Vec::new();
    for i in 0..n_tracks {
        let idx: Vec<usize> = (0..frames)
            .map(|t| t * n_tracks + i)
            .filter(|&k| mask[k])
            .collect();
        if idx.is_empty() {
            continue;
        }
        let p: Vec<[f32; 3]> = idx.iter().map(|&k| pred[k]).collect();
        let g: Vec<[f32; 3]> = idx.iter().map(|&k| gt[k]).collect();
        let s = median_scale(&p, &g).unwrap_or(1.0);
        scales.push(s);
        dists.extend(p.iter().zip(&g).map(|(a, b)| dist(a, s, b)));
    }
    let s = median(&mut scales)?;
    from_dists(&dists, s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn apd_counts_each_threshold_strictly() {
        // Errors 0.05, 0.1 (exactly on the first threshold: not counted), 0.4, 2.0 with s = 1.
        let gt = [[0.0f32; 3]; 4];
        let pred = [
            [0.05f32, 0.0, 0.0],
            [0.0, 0.1, 0.0],
            [0.0, 0.0, 0.4],
            [2.0, 0.0, 0.0],
        ];
        let s = scores_with_scale(&pred, &gt, 1.0).unwrap();
        // Below 0.1: 1/4; below 0.3: 2/4; below 0.5: 3/4; below 1.0: 3/4 -> mean 0.5625.
        assert!((s.apd - 56.25).abs() < 1e-9, "{}", s.apd);
        assert!((s.epe - (0.05 + 0.1 + 0.4 + 2.0) / 4.0).abs() < 1e-7);
        assert_eq!(s.count, 4);
    }

    #[test]
    fn threshold_edges_one_ulp_apart() {
        let gt = [[0.0f32; 3]];
        let just_below = [[0.299_999f32, 0.0, 0.0]];
        let at = [[0.3f32, 0.0, 0.0]];
        // 0.299999 < 0.3, 0.5, 1.0 (3 of 4); f32 0.3 is 0.30000001 > 0.3 -> 2 of 4.
        assert!((scores_with_scale(&just_below, &gt, 1.0).unwrap().apd - 75.0).abs() < 1e-9);
        assert!((scores_with_scale(&at, &gt, 1.0).unwrap().apd - 50.0).abs() < 1e-9);
    }

    #[test]
    fn global_median_scaling_by_hand() {
        // GT norms 1, 2, 3 (median 2); prediction = GT / 4 except the last, which is off.
        let gt = [[1.0f32, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 3.0]];
        let pred = [[0.25f32, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 1.0]];
        let s = global_median_scores(&pred, &gt).unwrap();
        // Pred norms 0.25, 0.5, 1.0 -> median 0.5 -> s = 4; errors 0, 0, |4 - 3| = 1.
        assert!((s.scale - 4.0).abs() < 1e-9);
        assert!((s.epe - 1.0 / 3.0).abs() < 1e-7);
        // Two points below every threshold; the third is exactly 1.0: not below 1.0.
        assert!((s.apd - 100.0 * 2.0 / 3.0).abs() < 1e-6);
        assert!(global_median_scores(&[[0.0; 3]], &[[1.0, 0.0, 0.0]]).is_none());
    }

    #[test]
    fn perfect_prediction_at_any_scale_scores_100() {
        let gt: Vec<[f32; 3]> = (0..50)
            .map(|i| [i as f32 * 0.1, 1.0, 2.0 - i as f32 * 0.03])
            .collect();
        let pred: Vec<[f32; 3]> = gt.iter().map(|p| p.map(|c| c * 0.37)).collect();
        let s = global_median_scores(&pred, &gt).unwrap();
        assert!((s.apd - 100.0).abs() < 1e-9);
        assert!(s.epe < 1e-5);
    }

    #[test]
    fn per_trajectory_scaling_fixes_per_track_scale_errors_that_global_does_not() {
        // Two tracks over two frames; track 1 is predicted at twice the scale of track 0.
        let gt = [
            [1.0f32, 0.0, 0.0],
            [0.0, 0.0, 2.0],
            [1.2, 0.0, 0.0],
            [0.0, 0.0, 2.2],
        ];
        let pred = [
            [1.0f32, 0.0, 0.0],
            [0.0, 0.0, 4.0],
            [1.2, 0.0, 0.0],
            [0.0, 0.0, 4.4],
        ];
        let per = per_trajectory_scores(&pred, &gt, &[true; 4], 2).unwrap();
        assert!((per.apd - 100.0).abs() < 1e-9 && per.epe < 1e-6);
        let global = global_median_scores(&pred, &gt).unwrap();
        assert!(global.apd < 100.0);
        // Masking out everything of track 1 leaves track 0 only.
        let masked = per_trajectory_scores(&pred, &gt, &[true, false, true, false], 2).unwrap();
        assert_eq!(masked.count, 2);
        assert!(per_trajectory_scores(&pred, &gt, &[true; 3], 2).is_none());
    }
}
