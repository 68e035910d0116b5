//! Which pixels count as confident: the one rule the clouds, the motion field, the depth
//! image, the tracks' starting pixels, the iceoryx2 outputs and the evaluation's confident row
//! apply.
//!
//! A rule is either an absolute confidence (`1.5`: pixels under it are dropped) or a per-frame
//! quantile (`q0.5`: each frame drops its least-confident half, as VGGT's demo filters by
//! percentile). An absolute value suits one checkpoint; a quantile suits every one, since
//! checkpoints differ in the range of their confidences (the bundled tiny model's lie between
//! about 1.00 and 1.13, VGGT-1B's reach the hundreds), so the default is a quantile.

use crate::ranges;
use std::fmt;
use std::str::FromStr;

/// The confidence filter; see the module docs. Parse it with [`FromStr`] (`1.5`, `q0.5`) or
/// build it checked with [`ConfidenceFilter::absolute`] and [`ConfidenceFilter::quantile`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ConfidenceFilter {
    /// Pixels whose confidence is under this value are dropped ([`ranges::CONFIDENCE`]).
    Absolute(f32),
    /// Each frame drops the `⌊q·n⌋` least confident of its `n` pixels, keeping every pixel at
    /// least as confident as the one at that rank (so ties at the cut all stay); `q` in
    /// [`ranges::CONFIDENCE_QUANTILE`].
    Quantile(f32),
}

impl ConfidenceFilter {
    /// What the node, the replay and the evaluation use unless told otherwise: each frame's
    /// more confident half.
    pub const DEFAULT: ConfidenceFilter = ConfidenceFilter::Quantile(0.5);

    /// An absolute threshold, checked against [`ranges::CONFIDENCE`].
    pub fn absolute(v: f64) -> Result<Self, String> {
        ranges::CONFIDENCE
            .check(v)
            .map(|v| ConfidenceFilter::Absolute(v as f32))
            .map_err(|e| e.0)
    }

    /// A per-frame quantile, checked against [`ranges::CONFIDENCE_QUANTILE`].
    pub fn quantile(q: f64) -> Result<Self, String> {
        ranges::CONFIDENCE_QUANTILE
            .check(q)
            .map(|q| ConfidenceFilter::Quantile(q as f32))
            .map_err(|e| e.0)
    }

    /// The same filter, or the range error of its value (for filters built without the
    /// checked constructors).
    pub fn check(self) -> Result<Self, String> {
        match self {
            ConfidenceFilter::Absolute(t) => Self::absolute(t as f64),
            ConfidenceFilter::Quantile(q) => Self::quantile(q as f64),
        }
    }

    /// Both spellings and their ranges, for `--help` and the parameter's description.
    pub fn describe() -> String {
        format!(
            "an absolute confidence ({}) or qQ, a per-frame quantile Q in {}..={} (q0.5 drops each frame's least confident half)",
            ranges::CONFIDENCE.describe(),
            ranges::CONFIDENCE_QUANTILE.min,
            ranges::CONFIDENCE_QUANTILE.max,
        )
    }

    /// The absolute cut for one frame whose per-pixel confidences are `conf`: a pixel is kept
    /// when its confidence is `>=` the cut ([`ConfidenceFilter::keeps`]). NaN confidences are
    /// never kept and do not count towards a quantile's rank.
    pub fn cut(&self, conf: &[f32]) -> f32 {
        match *self {
            ConfidenceFilter::Absolute(t) => t,
            ConfidenceFilter::Quantile(q) => {
                let mut v: Vec<f32> = conf.iter().copied().filter(|c| !c.is_nan()).collect();
                // In f32, the quantile's own precision: 0.9f32 * 100 is 90, while the f64
                // product of the widened 0.9f32 is 89.99999...
                let rank = (q * v.len() as f32).floor() as usize;
                if rank >= v.len() {
                    return f32::INFINITY;
                }
                let (_, c, _) = v.select_nth_unstable_by(rank, f32::total_cmp);
                *c
            }
        }
    }

    /// Whether a pixel of confidence `conf` passes the frame's `cut`.
    #[inline]
    pub fn keeps(conf: f32, cut: f32) -> bool {
        conf >= cut
    }

    /// The keep-mask of one frame.
    pub fn mask(&self, conf: &[f32]) -> Vec<bool> {
        let cut = self.cut(conf);
        conf.iter().map(|&c| Self::keeps(c, cut)).collect()
    }
}

impl Default for ConfidenceFilter {
    fn default() -> Self {
        Self::DEFAULT
    }
}

impl fmt::Display for ConfidenceFilter {
    /// The spelling [`FromStr`] reads back: `1.5` or `q0.5`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ConfidenceFilter::Absolute(t) => write!(f, "{t}"),
            ConfidenceFilter::Quantile(q) => write!(f, "q{q}"),
        }
    }
}

impl FromStr for ConfidenceFilter {
    type Err = String;

    /// `1.5` (absolute) or `q0.5` (quantile); anything else, NaN, the infinities and values
    /// outside the ranges are errors that quote the value as given.
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = |why: String| format!("confidence threshold {s:?}: {why}");
        let t = s.trim();
        if t.is_empty() {
            return Err(bad(format!("empty; give {}", Self::describe())));
        }
        let (body, quantile) = match t.strip_prefix(['q', 'Q']) {
            Some(rest) => (rest, true),
            None => (t, false),
        };
        let v: f64 = body
            .parse()
            .map_err(|_| bad(format!("not {}", Self::describe())))?;
        if quantile {
            Self::quantile(v).map_err(bad)
        } else {
            Self::absolute(v).map_err(bad)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_both_forms_and_prints_them_back() {
        for (s, want) in [
            ("1.5", ConfidenceFilter::Absolute(1.5)),
            ("0", ConfidenceFilter::Absolute(0.0)),
            ("q0.5", ConfidenceFilter::Quantile(0.5)),
            (" Q0.25 ", ConfidenceFilter::Quantile(0.25)),
            ("q1", ConfidenceFilter::Quantile(1.0)),
            ("q0", ConfidenceFilter::Quantile(0.0)),
        ] {
            let got: ConfidenceFilter = s.parse().unwrap();
            assert_eq!(got, want, "{s}");
            assert_eq!(got.to_string().parse::<ConfidenceFilter>(), Ok(got));
        }
        assert_eq!(ConfidenceFilter::DEFAULT.to_string(), "q0.5");
    }

    #[test]
    fn bad_values_are_errors_that_quote_the_value() {
        for (s, why) in [
            ("q1.5", "0..=1"),
            ("q-0.1", "0..=1"),
            ("abc", "per-frame quantile"),
            ("NaN", "finite"),
            ("nan", "finite"),
            ("qnan", "finite"),
            ("inf", "finite"),
            ("-1", "0..=1000000"),
            ("", "empty"),
            ("q", "per-frame quantile"),
            ("1.5q", "per-frame quantile"),
        ] {
            let e = s.parse::<ConfidenceFilter>().unwrap_err();
            assert!(e.contains(&format!("{s:?}")) && e.contains(why), "{s}: {e}");
        }
    }

    #[test]
    fn a_quantile_drops_that_share_of_each_frame() {
        let conf: Vec<f32> = (0..100).map(|i| 1.0 + i as f32 / 1000.0).rev().collect();
        let q = ConfidenceFilter::Quantile(0.5);
        assert_eq!(q.mask(&conf).iter().filter(|k| **k).count(), 50);
        assert_eq!(q.cut(&conf), 1.0 + 50.0 / 1000.0);
        let kept = |f: ConfidenceFilter| f.mask(&conf).iter().filter(|k| **k).count();
        assert_eq!(kept(ConfidenceFilter::Quantile(0.0)), 100);
        assert_eq!(kept(ConfidenceFilter::Quantile(0.9)), 10);
        assert_eq!(kept(ConfidenceFilter::Quantile(1.0)), 0);
        assert_eq!(kept(ConfidenceFilter::Absolute(1.5)), 0);
        assert_eq!(kept(ConfidenceFilter::Absolute(1.0)), 100);
        // Ties at the cut all stay; NaN is never kept and does not count.
        assert_eq!(kept_of(&[2.0; 8], 0.5), 8);
        assert_eq!(kept_of(&[f32::NAN, 1.0, 2.0, 3.0, 4.0], 0.5), 2);
        assert_eq!(ConfidenceFilter::Quantile(0.5).cut(&[]), f32::INFINITY);
    }

    fn kept_of(conf: &[f32], q: f32) -> usize {
        ConfidenceFilter::Quantile(q)
            .mask(conf)
            .iter()
            .filter(|k| **k)
            .count()
    }
}
