//! Tracks that last across runs.
//!
//! A track is one scene point followed over time. Each run follows its tracks through the
//! window (the motion head or the track head), and hands each one that is still followed on to
//! the next run at its pixel in the frame that will be the next window's oldest: that pixel is
//! its anchor there, and the track keeps its id. A track ends when its handoff pixel leaves the
//! image, falls under the confidence threshold, or is not visible there (the track head's
//! visibility, or for the motion head the point's projected depth against the predicted depth
//! at that pixel). Grid cells without a live track start new tracks.
//!
//! Ids come from one counter for the whole process, so an engine rebuilt on a parameter change
//! (or a second engine) never gives an id to another track.

use super::preprocess::Preprocessed;
use super::{ConfidenceFilter, DensePrediction};
use crate::geometry::lift::sample_point_map;
use crate::geometry::rigid::transform_point;
use crate::msgs::dept3r::Track;
use crate::msgs::geometry::Point;
use crate::msgs::Time;
use std::sync::atomic::{AtomicU64, Ordering};

/// The next unused track id of this process.
static NEXT_ID: AtomicU64 = AtomicU64::new(1);

fn new_id() -> u64 {
    NEXT_ID.fetch_add(1, Ordering::Relaxed)
}

/// A motion-head track is visible at its handoff pixel when its projected depth is within this
/// fraction of the depth predicted there (further, something else is in front of it).
pub const DEPTH_TOLERANCE: f32 = 0.2;

/// At most this many live tracks are kept per grid cell (the oldest), so tracks that crowd
/// together (the camera moving away) do not grow without bound.
pub const MAX_PER_CELL: usize = 2;

/// The track grid over a `h` x `w` model input: every `step` pixels from `step / 2`, rows
/// outer, as (x, y). Point (x, y) is the centre of grid cell (x / step, y / step).
pub fn track_grid(h: usize, w: usize, step: usize) -> Vec<[f32; 2]> {
    let step = step.max(1);
    (step / 2..h)
        .step_by(step)
        .flat_map(|y| {
            (step / 2..w)
                .step_by(step)
                .map(move |x| [x as f32, y as f32])
        })
        .collect()
}

/// A marker id for a track id (marker ids are `int32`; the counter would need 2^31 tracks to
/// wrap).
pub fn marker_id(track: u64) -> i32 {
    (track & 0x7fff_ffff) as i32
}

/// Where one run's tracks start, in model-input pixels of the window's oldest frame: the live
/// tracks carried over (with their ids), then the centres of the grid cells none of them is in.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Seeds {
    ids: Vec<Option<u64>>,
    pixels: Vec<[f32; 2]>,
}

impl Seeds {
    /// The pixels, in order (the track head's queries).
    pub fn pixels(&self) -> &[[f32; 2]] {
        &self.pixels
    }

    /// How many seeds carry a live track.
    pub fn carried(&self) -> usize {
        self.ids.iter().filter(|i| i.is_some()).count()
    }
}

/// What [`TrackBook::follow`] needs of the window.
pub struct WindowView<'a> {
    /// Stamps of the window's frames, oldest first.
    pub stamps: &'a [Time],
    /// The oldest frame's preprocessing (model-input pixel to image pixel).
    pub anchor: &'a Preprocessed,
    /// Which point-map pixels are confident enough to start or carry a track (per frame).
    pub conf_threshold: ConfidenceFilter,
    /// Index of the frame that will be the next window's oldest (the stride), `None` when it
    /// is not in this window.
    pub handoff: Option<usize>,
}

/// One run's tracks.
#[derive(Debug, Clone, Default)]
pub struct RunTracks {
    pub tracks: Vec<Track>,
    /// Tracks shown by an earlier run that ended before this one: their markers are deleted.
    pub ended: Vec<u64>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Live {
    id: u64,
    pixel: [f32; 2],
}

/// The live tracks between runs.
#[derive(Debug, Default)]
pub struct TrackBook {
    live: Vec<Live>,
    /// Stamp of the frame the live pixels are in.
    at: Option<Time>,
    /// Ids of the tracks of the last run (their markers are up).
    shown: Vec<u64>,
}

impl TrackBook {
    /// Ends every live track (a reset: the next run starts fresh ones).
    pub fn end_all(&mut self) {
        self.live.clear();
        self.at = None;
    }

    /// Live tracks waiting for the next run.
    pub fn live(&self) -> usize {
        self.live.len()
    }

    /// The seeds of a run whose oldest frame is stamped `anchor`: the live tracks when they
    /// were handed on to that frame (all end otherwise), at most [`MAX_PER_CELL`] per cell,
    /// oldest first, then one fresh seed per empty grid cell.
    pub fn seeds(&mut self, anchor: Time, (h, w): (usize, usize), step: usize) -> Seeds {
        let step = step.max(1);
        let mut carried = std::mem::take(&mut self.live);
        if self.at.take() != Some(anchor) {
            carried.clear();
        }
        carried.sort_by_key(|l| l.id);
        let cols = (step / 2..w).step_by(step).count();
        let rows = (step / 2..h).step_by(step).count();
        let mut count = vec![0usize; cols * rows];
        let cell = |p: [f32; 2]| {
            let (cx, cy) = ((p[0] / step as f32) as usize, (p[1] / step as f32) as usize);
            (cx < cols && cy < rows).then_some(cy * cols + cx)
        };
        let mut seeds = Seeds::default();
        for l in carried {
            if let Some(c) = cell(l.pixel) {
                if count[c] >= MAX_PER_CELL {
                    continue;
                }
                count[c] += 1;
            }
            seeds.ids.push(Some(l.id));
            seeds.pixels.push(l.pixel);
        }
        for p in track_grid(h, w, step) {
            if cell(p).is_some_and(|c| count[c] == 0) {
                seeds.ids.push(None);
                seeds.pixels.push(p);
            }
        }
        seeds
    }

    /// Follows `seeds` through the run's prediction: the run's tracks (positions in the query
    /// camera), and the survivors handed on to the next run's oldest frame. A seed whose anchor
    /// pixel is under the confidence threshold ends (or does not start). With the track head's
    /// output in `pred.tracks` the positions are its pixels lifted through each frame's point
    /// map; otherwise the motion head moves each anchor point (`per_query`: the over-window
    /// passes, one per earlier query time).
    pub fn follow(
        &mut self,
        view: &WindowView,
        pred: &DensePrediction,
        per_query: &[DensePrediction],
        seeds: Seeds,
    ) -> RunTracks {
        let s = view.stamps.len();
        let q = s - 1;
        let (h, w) = (pred.height, pred.width);
        let cam_from_world = pred.extrinsics[q];
        // The confidence cut of each frame's point map.
        let cut = |f: usize| {
            let conf = pred.world_points_conf.get(f * h * w..(f + 1) * h * w);
            view.conf_threshold.cut(conf.unwrap_or(&[]))
        };
        let thr = cut(0);
        // Only read at the handoff frame, which exists when `view.handoff` does.
        let handoff_thr = view.handoff.map_or(f32::INFINITY, cut);
        let tracker = pred.tracks.as_ref();
        // A track head that answered other queries than asked starts fresh tracks from them.
        let (ids, pixels): (Vec<Option<u64>>, Vec<[f32; 2]>) = match tracker {
            Some(t) if t.queries != seeds.pixels => {
                (vec![None; t.queries.len()], t.queries.clone())
            }
            _ => (seeds.ids, seeds.pixels),
        };
        let lifted = tracker
            .map(|t| crate::geometry::lift_tracks(&pred.world_points, (s, h, w), &t.positions));
        let mut tracks = Vec::new();
        let mut live = Vec::new();
        // Tracks ending at the handoff: hidden (or projected out of view), outside, low confidence.
        let mut ends = [0usize; 3];
        for (slot, (id, px)) in ids.into_iter().zip(pixels).enumerate() {
            let p0 = sample_point_map(frame(&pred.world_points, 0, h, w, 3), (h, w), px);
            if conf_at(pred, 0, px) < thr || !p0.iter().all(|v| v.is_finite()) {
                continue;
            }
            let id = id.unwrap_or_else(new_id);
            let (u, v) = view.anchor.to_input_pixel(px[0] as f64, px[1] as f64);
            let mut track = Track {
                id,
                u: u as f32,
                v: v as f32,
                ..Default::default()
            };
            let next = match (tracker, &lifted) {
                (Some(t), Some(lifted)) => {
                    let n = t.queries.len();
                    for f in 0..s {
                        let k = f * n + slot;
                        track.stamps.push(view.stamps[f]);
                        track.positions.push(point(&cam_from_world, lifted[k]));
                        track.confidences.push(t.vis[k] * t.conf[k]);
                        track
                            .visible
                            .push(t.vis[k] >= super::engine::VISIBLE_THRESHOLD);
                    }
                    view.handoff.and_then(|k| {
                        let i = k * n + slot;
                        (t.vis[i] >= super::engine::VISIBLE_THRESHOLD).then_some(t.positions[i])
                    })
                }
                _ => {
                    track.stamps.push(view.stamps[0]);
                    track.positions.push(point(&cam_from_world, p0));
                    track.confidences.push(conf_at(pred, 0, px));
                    let moved = |p: &DensePrediction| motion_at(p, px).map(|d| add(p0, d));
                    for (t, p) in per_query.iter().enumerate().skip(1) {
                        if let (Some(pt), Some(c)) = (moved(p), motion_conf_at(p, px)) {
                            track.stamps.push(view.stamps[t]);
                            track.positions.push(point(&cam_from_world, pt));
                            track.confidences.push(c);
                        }
                    }
                    if let (true, Some(pt), Some(c)) =
                        (q > 0, moved(pred), motion_conf_at(pred, px))
                    {
                        track.stamps.push(view.stamps[q]);
                        track.positions.push(point(&cam_from_world, pt));
                        track.confidences.push(c);
                    }
                    track.visible = vec![true; track.positions.len()];
                    view.handoff
                        .and_then(|k| motion_handoff(view, pred, per_query, px, p0, k))
                }
            };
            match view.handoff.map(|k| (k, next)) {
                Some((k, Some(p))) => {
                    let inside = p.iter().all(|v| v.is_finite())
                        && (0.0..=(w - 1) as f32).contains(&p[0])
                        && (0.0..=(h - 1) as f32).contains(&p[1]);
                    if !inside {
                        ends[1] += 1;
                    } else if conf_at(pred, k, p) < handoff_thr {
                        ends[2] += 1;
                    } else {
                        live.push(Live { id, pixel: p });
                    }
                }
                Some((_, None)) => ends[0] += 1,
                None => {}
            }
            tracks.push(track);
        }
        tracing::debug!(
            "{} tracks, {} handed on; ended: {} hidden or projected out of view, {} outside the \
             image, {} under the confidence threshold",
            tracks.len(),
            live.len(),
            ends[0],
            ends[1],
            ends[2]
        );
        self.live = live;
        self.at = view.handoff.map(|k| view.stamps[k]);
        let ids: Vec<u64> = tracks.iter().map(|t| t.id).collect();
        let ended = self
            .shown
            .iter()
            .copied()
            .filter(|id| !ids.contains(id))
            .collect();
        self.shown = ids;
        RunTracks { tracks, ended }
    }
}

/// The motion-head track's pixel in window frame `k`, if it is visible there: the anchor point
/// moved to frame k's time (the over-window pass of that time, else a share of the motion to
/// the query in proportion to the stamps), projected by frame k's predicted camera, at the
/// depth predicted at that pixel within [`DEPTH_TOLERANCE`].
fn motion_handoff(
    view: &WindowView,
    pred: &DensePrediction,
    per_query: &[DensePrediction],
    px: [f32; 2],
    p0: [f32; 3],
    k: usize,
) -> Option<[f32; 2]> {
    let q = view.stamps.len() - 1;
    let at_k = if k == 0 {
        p0
    } else if let Some(p) = per_query.get(k).filter(|_| k < q) {
        add(p0, motion_at(p, px)?)
    } else {
        let ns = |i: usize| view.stamps[i].to_nanos() as f64;
        let span = ns(q) - ns(0);
        let a = if span > 0.0 {
            ((ns(k) - ns(0)) / span) as f32
        } else {
            k as f32 / q.max(1) as f32
        };
        let d = motion_at(pred, px)?;
        add(p0, [a * d[0], a * d[1], a * d[2]])
    };
    let c = transform_point(&pred.extrinsics[k], at_k);
    if c[2].is_nan() || c[2] <= 0.0 {
        return None;
    }
    let kk = pred.intrinsics.get(k)?;
    let x = (kk[(0, 0)] * c[0] as f64 / c[2] as f64 + kk[(0, 2)]) as f32;
    let y = (kk[(1, 1)] * c[1] as f64 / c[2] as f64 + kk[(1, 2)]) as f32;
    let (h, w) = (pred.height, pred.width);
    if !(x.is_finite() && y.is_finite()) || x < 0.0 || y < 0.0 {
        return None;
    }
    let (xi, yi) = (x.round() as usize, y.round() as usize);
    if xi >= w || yi >= h {
        return None;
    }
    let d = pred.depth[k * h * w + yi * w + xi];
    ((c[2] - d).abs() <= DEPTH_TOLERANCE * d.abs()).then_some([x, y])
}

fn frame(buf: &[f32], f: usize, h: usize, w: usize, channels: usize) -> &[f32] {
    let n = h * w * channels;
    &buf[f * n..(f + 1) * n]
}

/// The nearest pixel's index in a frame, clamped to the image.
fn nearest(px: [f32; 2], h: usize, w: usize) -> usize {
    let x = (px[0].round().max(0.0) as usize).min(w - 1);
    let y = (px[1].round().max(0.0) as usize).min(h - 1);
    y * w + x
}

fn conf_at(p: &DensePrediction, f: usize, px: [f32; 2]) -> f32 {
    let (h, w) = (p.height, p.width);
    if !(px[0].is_finite() && px[1].is_finite()) {
        return f32::NAN;
    }
    p.world_points_conf
        .get(f * h * w + nearest(px, h, w))
        .copied()
        .unwrap_or(f32::NAN)
}

/// The motion of frame 0's point at `px` (bilinear).
fn motion_at(p: &DensePrediction, px: [f32; 2]) -> Option<[f32; 3]> {
    let (h, w) = (p.height, p.width);
    let m = p.motion.as_ref()?;
    Some(sample_point_map(frame(m, 0, h, w, 3), (h, w), px))
}

fn motion_conf_at(p: &DensePrediction, px: [f32; 2]) -> Option<f32> {
    let (h, w) = (p.height, p.width);
    Some(p.motion_conf.as_ref()?[nearest(px, h, w)])
}

fn add(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

fn point(cam_from_world: &nalgebra::Isometry3<f64>, p: [f32; 3]) -> Point {
    let c = transform_point(cam_from_world, p);
    Point {
        x: c[0] as f64,
        y: c[1] as f64,
        z: c[2] as f64,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::test_model::PlaneModel;
    use crate::pipeline::{WindowInput, WindowModel};

    fn pre() -> Preprocessed {
        Preprocessed {
            chw: Vec::new(),
            rgb: Vec::new().into(),
            width: 28,
            height: 14,
            k: [[25.0, 0.0, 14.0], [0.0, 25.0, 7.0], [0.0, 0.0, 1.0]],
            scale: (1.0, 1.0),
            crop_top: 0,
        }
    }

    fn predict(m: &mut PlaneModel, queries: Option<Vec<[f32; 2]>>) -> DensePrediction {
        let k = pre().k;
        m.predict(&WindowInput {
            images: vec![0.5; 4 * 3 * 14 * 28],
            frames: 4,
            height: 14,
            width: 28,
            intrinsics: vec![k; 4],
            query: 3,
            track_queries: queries,
        })
        .unwrap()
    }

    fn stamps(first: i32) -> Vec<Time> {
        (first..first + 4)
            .map(|sec| Time { sec, nanosec: 0 })
            .collect()
    }

    /// Motion-head tracks carry their ids to the next window's oldest frame, moved by the
    /// motion to that time; empty cells get new ids; an occluded point ends.
    #[test]
    fn motion_tracks_keep_their_ids_across_runs() {
        let mut m = PlaneModel::new(28);
        m.motion = Some([0.04, 0.0, 0.0]); // one pixel per frame at fx = 25
        let mut book = TrackBook::default();
        let p = pre();
        let st = stamps(0);
        let view = WindowView {
            stamps: &st,
            anchor: &p,
            conf_threshold: ConfidenceFilter::Absolute(1.5),
            handoff: Some(2),
        };
        let seeds = book.seeds(st[0], (14, 28), 7);
        assert_eq!((seeds.pixels().len(), seeds.carried()), (8, 0));
        let pred = predict(&mut m, None);
        let first = book.follow(&view, &pred, &[], seeds);
        assert_eq!(first.tracks.len(), 8);
        // Two frames of three towards the query: 2/3 of 3 px. x = 24 + 2 = 26 stays inside.
        assert_eq!(book.live(), 8);
        let live: Vec<[f32; 2]> = book.live.iter().map(|l| l.pixel).collect();
        assert!(
            (live[0][0] - 5.0).abs() < 1e-4 && live[0][1] == 3.0,
            "{live:?}"
        );
        // The next run's oldest frame is the handoff frame: the same ids, at the new pixels.
        let st2 = stamps(2);
        let seeds = book.seeds(st2[0], (14, 28), 7);
        assert_eq!(seeds.carried(), 8);
        assert_eq!(seeds.pixels()[0], live[0]);
        let view2 = WindowView {
            stamps: &st2,
            ..view
        };
        let second = book.follow(&view2, &predict(&mut m, None), &[], seeds);
        let ids = |r: &RunTracks| r.tracks.iter().map(|t| t.id).collect::<Vec<_>>();
        assert_eq!(ids(&first), ids(&second));
        assert!(second.ended.is_empty());
        // The second run's handoff pixels moved on again; the rightmost column (x 26 -> 28)
        // leaves the 28-wide image and ends, and its cell gets a new track.
        assert_eq!(book.live(), 6);
        let seeds = book.seeds(stamps(4)[0], (14, 28), 7);
        assert_eq!((seeds.carried(), seeds.pixels().len()), (6, 8));
        // A window whose oldest frame is not the handoff frame ends every track.
        book.follow(&view2, &predict(&mut m, None), &[], seeds);
        let seeds = book.seeds(
            Time {
                sec: 99,
                nanosec: 0,
            },
            (14, 28),
            7,
        );
        assert_eq!(seeds.carried(), 0);
        let third = book.follow(&view2, &predict(&mut m, None), &[], seeds);
        assert!(ids(&third).iter().all(|id| !ids(&second).contains(id)));
        assert_eq!(third.ended.len(), 8);
        // A point behind the predicted surface (depth 2 projected onto depth 1) is hidden.
        let mut pred = predict(&mut m, None);
        for z in pred.world_points.iter_mut().skip(2).step_by(3) {
            *z = 2.0;
        }
        let seeds = book.seeds(
            Time {
                sec: 100,
                nanosec: 0,
            },
            (14, 28),
            7,
        );
        book.follow(&view2, &pred, &[], seeds);
        assert_eq!(book.live(), 0);
    }

    /// Track-head tracks: the handoff pixel is the tracker's, and a hidden one ends the track.
    #[test]
    fn tracker_tracks_hand_over_visible_pixels_only() {
        let mut m = PlaneModel::new(28);
        m.tracker = true;
        let p = pre();
        let st = stamps(0);
        let mut book = TrackBook::default();
        let run = |book: &mut TrackBook, m: &mut PlaneModel, handoff| {
            let seeds = book.seeds(st[0], (14, 28), 7);
            let pred = predict(m, Some(seeds.pixels().to_vec()));
            let view = WindowView {
                stamps: &st,
                anchor: &p,
                conf_threshold: ConfidenceFilter::Absolute(1.5),
                handoff: Some(handoff),
            };
            book.follow(&view, &pred, &[], seeds)
        };
        let r = run(&mut book, &mut m, 2);
        assert_eq!(r.tracks[0].positions.len(), 4);
        // The stand-in tracker moves one pixel per frame: 2 pixels at frame 2; x = 24 + 2 is
        // still inside.
        assert_eq!(book.live(), 8);
        assert_eq!(book.live[0].pixel, [5.0, 3.0]);
        // Frame 1 is hidden (visibility 0.2): handing over there ends every track.
        book.end_all();
        run(&mut book, &mut m, 1);
        assert_eq!(book.live(), 0);
    }

    #[test]
    fn crowded_cells_keep_the_oldest_and_ids_never_repeat() {
        let mut book = TrackBook::default();
        let at = Time { sec: 1, nanosec: 0 };
        book.at = Some(at);
        book.live = (0..4)
            .map(|i| Live {
                id: 100 - i,
                pixel: [3.0, 3.0],
            })
            .collect();
        let seeds = book.seeds(at, (14, 28), 7);
        assert_eq!(seeds.ids[..2], [Some(97), Some(98)]);
        assert_eq!(seeds.carried(), MAX_PER_CELL);
        // The occupied cell gets no fresh seed.
        assert_eq!(seeds.pixels().len(), MAX_PER_CELL + 7);
        let a = new_id();
        let b = new_id();
        assert!(b > a);
        assert_eq!(marker_id(1 << 31 | 5), 5);
        assert_eq!(track_grid(14, 28, 7).len(), 8);
    }
}
