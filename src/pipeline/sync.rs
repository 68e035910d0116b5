//! Pairing images with CameraInfo.
//!
//! Drivers publish `image_raw` and `camera_info` with identical stamps, usually image first, so an
//! image that has no exact CameraInfo yet waits (at most one image) for the next message. When
//! the next image arrives, or the stream ends, a waiting image takes the CameraInfo nearest in
//! stamp within the slop, else the latest received one if its stamp is within `info_max_age` of
//! the image (drivers that publish CameraInfo at a lower rate), else it is dropped: as unpaired
//! when no CameraInfo was received, as stale when the latest one is too far from the image.
//! A stale CameraInfo is never used silently: the caller counts the drop.

use crate::msgs::sensor::CameraInfo;
use std::collections::VecDeque;

/// Pairing settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SyncConfig {
    /// Largest stamp difference for a "nearest" match, in nanoseconds.
    pub slop_ns: i64,
    /// Largest stamp difference between an image and the latest CameraInfo for the "latest"
    /// fallback, in nanoseconds; further apart, the image is dropped as [`Paired::Stale`].
    pub info_max_age_ns: i64,
    /// How many CameraInfo messages are kept for matching.
    pub keep: usize,
}

impl Default for SyncConfig {
    fn default() -> Self {
        SyncConfig {
            slop_ns: 20_000_000,
            info_max_age_ns: 1_000_000_000,
            keep: 64,
        }
    }
}

/// How an image found its CameraInfo.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Match {
    Exact,
    Nearest,
    Latest,
}

/// The outcome for one image.
#[derive(Debug)]
pub enum Paired<I> {
    Matched {
        image: I,
        stamp_ns: i64,
        /// Boxed: CameraInfo is large and `Unpaired` is common at start-up.
        info: Box<CameraInfo>,
        how: Match,
    },
    /// No CameraInfo had been received.
    Unpaired { image: I, stamp_ns: i64 },
    /// The nearest CameraInfo is further than the slop and the latest one further than
    /// `info_max_age` from the image: using it would apply old intrinsics.
    Stale {
        image: I,
        stamp_ns: i64,
        /// Stamp of the latest CameraInfo.
        info_stamp_ns: i64,
    },
}

/// The pairing state machine; `I` is whatever the caller carries per image.
#[derive(Debug)]
pub struct CameraInfoSync<I> {
    cfg: SyncConfig,
    infos: VecDeque<CameraInfo>,
    pending: Option<(i64, I)>,
}

impl<I> CameraInfoSync<I> {
    pub fn new(cfg: SyncConfig) -> Self {
        CameraInfoSync {
            cfg,
            infos: VecDeque::new(),
            pending: None,
        }
    }

    /// Adds a CameraInfo; returns the waiting image if this is its exact match.
    pub fn push_info(&mut self, info: CameraInfo) -> Option<Paired<I>> {
        let stamp = info.header.stamp.to_nanos();
        self.infos.push_back(info);
        while self.infos.len() > self.cfg.keep.max(1) {
            self.infos.pop_front();
        }
        if matches!(self.pending, Some((s, _)) if s == stamp) {
            let (stamp_ns, image) = self.pending.take()?;
            let info = Box::new(self.infos.back()?.clone());
            return Some(Paired::Matched {
                image,
                stamp_ns,
                info,
                how: Match::Exact,
            });
        }
        None
    }

    /// Adds an image. Returns the earlier waiting image (resolved now) and this image if it
    /// matched exactly; otherwise this image waits.
    pub fn push_image(&mut self, stamp_ns: i64, image: I) -> Vec<Paired<I>> {
        let mut out: Vec<Paired<I>> = self.flush().into_iter().collect();
        if let Some(info) = self
            .infos
            .iter()
            .rev()
            .find(|i| i.header.stamp.to_nanos() == stamp_ns)
        {
            out.push(Paired::Matched {
                image,
                stamp_ns,
                info: Box::new(info.clone()),
                how: Match::Exact,
            });
        } else {
            self.pending = Some((stamp_ns, image));
        }
        out
    }

    /// Resolves the waiting image with the fallbacks (end of stream, or a newer image arrived).
    pub fn flush(&mut self) -> Option<Paired<I>> {
        let (stamp_ns, image) = self.pending.take()?;
        let nearest = self
            .infos
            .iter()
            .map(|i| ((i.header.stamp.to_nanos() - stamp_ns).abs(), i))
            .filter(|(d, _)| *d <= self.cfg.slop_ns)
            .min_by_key(|(d, _)| *d);
        Some(match (nearest, self.infos.back()) {
            (Some((d, info)), _) => Paired::Matched {
                image,
                stamp_ns,
                info: Box::new(info.clone()),
                how: if d == 0 { Match::Exact } else { Match::Nearest },
            },
            (None, Some(info))
                if info
                    .header
                    .stamp
                    .to_nanos()
                    .abs_diff(stamp_ns)
                    .try_into()
                    .is_ok_and(|d: i64| d <= self.cfg.info_max_age_ns) =>
            {
                Paired::Matched {
                    image,
                    stamp_ns,
                    info: Box::new(info.clone()),
                    how: Match::Latest,
                }
            }
            (None, Some(info)) => Paired::Stale {
                image,
                stamp_ns,
                info_stamp_ns: info.header.stamp.to_nanos(),
            },
            (None, None) => Paired::Unpaired { image, stamp_ns },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgs::Time;

    fn info(ns: i64, fx: f64) -> CameraInfo {
        let mut i = CameraInfo::default();
        i.header.stamp = Time::from_nanos(ns);
        i.k[0] = fx;
        i
    }

    fn how(p: &Paired<u32>) -> (u32, Option<Match>, f64) {
        match p {
            Paired::Matched {
                image, how, info, ..
            } => (*image, Some(*how), info.k[0]),
            Paired::Unpaired { image, .. } => (*image, None, 0.0),
            Paired::Stale { image, .. } => (*image, None, -1.0),
        }
    }

    #[test]
    fn exact_match_when_info_comes_first_or_after() {
        let mut s = CameraInfoSync::new(SyncConfig::default());
        assert!(s.push_info(info(100, 1.0)).is_none());
        let out = s.push_image(100, 1u32);
        assert_eq!(
            out.iter().map(how).collect::<Vec<_>>(),
            [(1, Some(Match::Exact), 1.0)]
        );
        assert!(s.push_image(200, 2).is_empty());
        let p = s.push_info(info(200, 2.0)).unwrap();
        assert_eq!(how(&p), (2, Some(Match::Exact), 2.0));
        assert!(s.flush().is_none());
    }

    #[test]
    fn nearest_within_slop_else_latest_else_unpaired() {
        let mut s = CameraInfoSync::new(SyncConfig {
            slop_ns: 10,
            info_max_age_ns: 5000,
            keep: 8,
        });
        assert!(s.push_image(0, 0u32).is_empty());
        assert_eq!(how(&s.flush().unwrap()), (0, None, 0.0));
        s.push_info(info(1000, 1.0));
        s.push_info(info(2000, 2.0));
        assert!(s.push_image(1005, 1).is_empty());
        let out = s.push_image(5000, 2);
        assert_eq!(how(&out[0]), (1, Some(Match::Nearest), 1.0));
        assert_eq!(how(&s.flush().unwrap()), (2, Some(Match::Latest), 2.0));
    }

    #[test]
    fn keeps_a_bounded_number_of_infos() {
        let mut s = CameraInfoSync::<u32>::new(SyncConfig {
            slop_ns: 0,
            info_max_age_ns: 100,
            keep: 2,
        });
        for t in 0..10 {
            s.push_info(info(t, t as f64));
        }
        assert_eq!(s.infos.len(), 2);
        s.push_image(0, 9);
        // stamp 0 was evicted: no exact match, falls back to the latest (stamp 9).
        assert_eq!(how(&s.flush().unwrap()), (9, Some(Match::Latest), 9.0));
    }

    #[test]
    fn latest_fallback_obeys_info_max_age() {
        let mut s = CameraInfoSync::new(SyncConfig {
            slop_ns: 10,
            info_max_age_ns: 1000,
            keep: 8,
        });
        s.push_info(info(10_000, 1.0));
        // 1000 ns after the only CameraInfo: still the latest fallback.
        assert!(s.push_image(11_000, 1u32).is_empty());
        assert_eq!(how(&s.flush().unwrap()), (1, Some(Match::Latest), 1.0));
        // 1001 ns after it: stale, never paired with the old intrinsics.
        assert!(s.push_image(11_001, 2).is_empty());
        match s.flush().unwrap() {
            Paired::Stale {
                image,
                stamp_ns,
                info_stamp_ns,
            } => assert_eq!((image, stamp_ns, info_stamp_ns), (2, 11_001, 10_000)),
            other => panic!("expected a stale drop, got {other:?}"),
        }
        // An image older than the CameraInfo by more than the age is stale too.
        assert!(s.push_image(8_000, 3).is_empty());
        assert!(matches!(s.flush(), Some(Paired::Stale { image: 3, .. })));
        // Within the slop the nearest match wins whatever the age limit.
        s.push_info(info(50_000, 5.0));
        assert!(s.push_image(50_005, 4).is_empty());
        assert_eq!(how(&s.flush().unwrap()), (4, Some(Match::Nearest), 5.0));
    }

    #[test]
    fn zero_info_max_age_allows_only_exact_and_nearest() {
        let mut s = CameraInfoSync::new(SyncConfig {
            slop_ns: 0,
            info_max_age_ns: 0,
            keep: 8,
        });
        s.push_info(info(100, 1.0));
        let out = s.push_image(100, 1u32);
        assert_eq!(how(&out[0]), (1, Some(Match::Exact), 1.0));
        assert!(s.push_image(101, 2).is_empty());
        assert!(matches!(s.flush(), Some(Paired::Stale { image: 2, .. })));
    }
}
