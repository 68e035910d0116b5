//! A deterministic stand-in for the network, for tests of the pipeline, the replay and the bag
//! round trip: every camera sees a fronto-parallel plane at depth 1 from the identity pose, and
//! every point moves by a constant vector per frame of distance to the query. Row 0 of each frame
//! gets a low confidence so the NaN masking of the outputs is exercised.

use super::{DensePrediction, WindowInput, WindowModel};
use nalgebra::{Isometry3, Matrix3};

/// Plane at depth 1, identity poses, constant motion.
#[derive(Debug, Clone)]
pub struct PlaneModel {
    /// Model input width (a multiple of 14).
    pub width: usize,
    /// Motion per frame of distance to the query, in world units; `None` = reconstruction only.
    pub motion: Option<[f32; 3]>,
    /// Confidence of the good pixels (row 0 gets `LOW_CONF`).
    pub conf: f32,
    /// Number of `predict` calls so far.
    pub calls: usize,
    /// The calls (counted from 1) whose prediction has a NaN depth at pixel (1, 1) of frame 0,
    /// as a diverging network would give.
    pub nan_calls: Vec<usize>,
    /// Stands in for a track head too: each query moves one pixel right per frame, with
    /// visibility 0.9 (0.2 in frame 1) and confidence 0.8.
    pub tracker: bool,
}

impl PlaneModel {
    /// Confidence given to row 0 of every frame.
    pub const LOW_CONF: f32 = 1.0;

    pub fn new(width: usize) -> Self {
        PlaneModel {
            width,
            motion: Some([0.01, 0.0, 0.0]),
            conf: 3.0,
            calls: 0,
            nan_calls: Vec::new(),
            tracker: false,
        }
    }

    /// Visibility of the stand-in tracker's points in frame 1 (under the visible threshold).
    pub const HIDDEN_VIS: f32 = 0.2;
}

impl WindowModel for PlaneModel {
    fn predict(&mut self, input: &WindowInput) -> anyhow::Result<DensePrediction> {
        self.calls += 1;
        let (s, h, w) = (input.frames, input.height, input.width);
        if input.images.len() != s * 3 * h * w {
            anyhow::bail!(
                "test model got {} image values for S={s} H={h} W={w}",
                input.images.len()
            );
        }
        let hw = h * w;
        let mut depth = vec![1.0f32; s * hw];
        let mut conf = vec![self.conf; s * hw];
        let mut points = vec![0f32; s * hw * 3];
        let mut motion = vec![0f32; s * hw * 3];
        for f in 0..s {
            let k = input.intrinsics[f];
            let (fx, fy) = (k[0][0].max(1e-9), k[1][1].max(1e-9));
            for y in 0..h {
                for x in 0..w {
                    let i = f * hw + y * w + x;
                    depth[i] = 1.0;
                    if y == 0 {
                        conf[i] = Self::LOW_CONF;
                    }
                    points[3 * i] = ((x as f64 - k[0][2]) / fx) as f32;
                    points[3 * i + 1] = ((y as f64 - k[1][2]) / fy) as f32;
                    points[3 * i + 2] = 1.0;
                    if let Some(m) = self.motion {
                        let steps = input.query as f32 - f as f32;
                        for c in 0..3 {
                            motion[3 * i + c] = m[c] * steps;
                        }
                    }
                }
            }
        }
        if self.nan_calls.contains(&self.calls) && h > 1 && w > 1 {
            depth[w + 1] = f32::NAN;
        }
        Ok(DensePrediction {
            frames: s,
            height: h,
            width: w,
            extrinsics: vec![Isometry3::identity(); s],
            intrinsics: input
                .intrinsics
                .iter()
                .map(|k| Matrix3::from_fn(|r, c| k[r][c]))
                .collect(),
            depth,
            depth_conf: conf.clone(),
            world_points: points,
            world_points_conf: conf.clone(),
            motion: self.motion.map(|_| motion),
            motion_conf: self.motion.map(|_| conf),
            tracks: match (&input.track_queries, self.tracker) {
                (Some(q), true) => Some(stand_in_tracks(q, s)),
                _ => None,
            },
        })
    }

    fn has_tracker(&self) -> bool {
        self.tracker
    }

    fn has_motion(&self) -> bool {
        self.motion.is_some()
    }

    fn input_width(&self) -> usize {
        self.width
    }
}

fn stand_in_tracks(queries: &[[f32; 2]], s: usize) -> crate::pipeline::TrackedPixels {
    let n = queries.len();
    let mut positions = Vec::with_capacity(s * n);
    let mut vis = Vec::with_capacity(s * n);
    for f in 0..s {
        for q in queries {
            positions.push([q[0] + f as f32, q[1]]);
            vis.push(if f == 1 { PlaneModel::HIDDEN_VIS } else { 0.9 });
        }
    }
    crate::pipeline::TrackedPixels {
        queries: queries.to_vec(),
        positions,
        vis,
        conf: vec![0.8; s * n],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plane_points_unproject_at_depth_one_and_validate() {
        let mut m = PlaneModel::new(28);
        let k = [[10.0, 0.0, 14.0], [0.0, 10.0, 7.0], [0.0, 0.0, 1.0]];
        let input = WindowInput {
            images: vec![0.5; 2 * 3 * 14 * 28],
            frames: 2,
            height: 14,
            width: 28,
            intrinsics: vec![k; 2],
            query: 1,
            track_queries: None,
        };
        let p = m.predict(&input).unwrap();
        let shape = (2, 14, 28);
        p.validate(shape).unwrap();
        // Pixel (x=24, y=7) of frame 0: ((24-14)/10, 0, 1), moving by one step to the query.
        let i = 7 * 28 + 24;
        assert_eq!(&p.world_points[3 * i..3 * i + 3], &[1.0, 0.0, 1.0]);
        assert_eq!(p.motion.as_ref().unwrap()[3 * i], 0.01);
        // The query frame does not move.
        let iq = 14 * 28 + i;
        assert_eq!(p.motion.as_ref().unwrap()[3 * iq], 0.0);
        assert_eq!(p.depth_conf[0], PlaneModel::LOW_CONF);
        let mut nan = p.clone();
        nan.extrinsics[1].translation.x = f64::NAN;
        let e = nan.validate(shape).unwrap_err();
        assert!(e.to_string().contains("frame 1"), "{e}");
        let mut short = p.clone();
        short.depth.pop();
        assert!(short.validate(shape).is_err());
        assert!(matches!(
            p.validate((2, 14, 14)),
            Err(crate::pipeline::InvalidPrediction::Shape { .. })
        ));
        let bad = WindowInput {
            images: vec![0.0; 3],
            ..input
        };
        assert!(m.predict(&bad).is_err());
    }
}
