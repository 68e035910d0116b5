//! The model's outputs as plain host arrays, for the consumers that do not work with tensors
//! (the ROS pipeline, the evaluation, the IPC publishers). One conversion, shared by all.

use anyhow::Context;
use candle_core::{DType, Tensor};
use nalgebra::{Isometry3, Matrix3};

use super::Dept3r;
use crate::geometry::rigid::{is_finite, isometry_from_rows};

/// One window's prediction for batch item 0, as row-major host buffers: the single prediction
/// type of the crate. The network produces it ([`Dept3r::predict_dense`]); the pipeline's
/// `WindowModel` trait returns it (so a test model produces the same thing), and the engine, the
/// in-place IPC writers and the evaluation read it. It lives with the model because its layout
/// is the network's output layout; it holds no tensor, so its readers need no device.
///
/// Coordinates are in window frame 0's camera frame ("world"), OpenCV axes (x right, y down,
/// z forward), at the model's scale (up to an unknown factor).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DensePrediction {
    /// S, H, W of the buffers below.
    pub frames: usize,
    pub height: usize,
    pub width: usize,
    /// Camera-from-world per frame, so frame 0 is (about) the identity.
    pub extrinsics: Vec<Isometry3<f64>>,
    /// Predicted intrinsics per frame, model-input pixels.
    pub intrinsics: Vec<Matrix3<f64>>,
    /// `[S, H, W]` depth along the camera z axis.
    pub depth: Vec<f32>,
    /// `[S, H, W]` depth confidence (>= 1 for VGGT's `expp1` activation; larger is better).
    pub depth_conf: Vec<f32>,
    /// `[S, H, W, 3]` point map in world coordinates.
    pub world_points: Vec<f32>,
    /// `[S, H, W]` point-map confidence.
    pub world_points_conf: Vec<f32>,
    /// `[S, H, W, 3]` motion M_{t->q}: where the point seen at a pixel of frame t is at the
    /// query time, minus where it is at time t, in world coordinates. `None` without a motion
    /// head.
    pub motion: Option<Vec<f32>>,
    /// `[S, H, W]` motion confidence.
    pub motion_conf: Option<Vec<f32>>,
    /// The track head's tracks of the window's query pixels, when it was asked for them.
    pub tracks: Option<TrackedPixels>,
}

/// 2D tracks from the track head: N query pixels of window frame 0 followed through the S
/// frames, in model-input pixels.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TrackedPixels {
    /// The N queries (x, y).
    pub queries: Vec<[f32; 2]>,
    /// `[S, N]` positions (x, y); frame 0 is the query.
    pub positions: Vec<[f32; 2]>,
    /// `[S, N]` visibility in (0, 1).
    pub vis: Vec<f32>,
    /// `[S, N]` confidence in (0, 1).
    pub conf: Vec<f32>,
}

/// How [`Dept3r::predict_dense_with`] tracks.
#[derive(Clone, Copy, Debug, Default)]
pub struct TrackRequest<'a> {
    /// Query pixels (x, y) of frame 0.
    pub queries: &'a [[f32; 2]],
    /// Queries per tracker run (the model's memory-budget default when `None`).
    pub chunk: Option<usize>,
}

/// A prediction whose buffers do not fit its shape, or whose poses are not finite.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InvalidPrediction {
    #[error("model output is {got:?} (S, H, W), the input was {want:?}")]
    Shape {
        got: (usize, usize, usize),
        want: (usize, usize, usize),
    },
    #[error("model output {name} has {len} values, expected {want} (S, H, W = {shape:?})")]
    Length {
        name: &'static str,
        len: usize,
        want: usize,
        shape: (usize, usize, usize),
    },
    #[error("model output extrinsics of frame {frame} are not finite: {pose}")]
    NonFinitePose { frame: usize, pose: String },
    #[error("model output has motion but no motion_conf")]
    MotionWithoutConfidence,
}

impl DensePrediction {
    /// Checks the shape against the input's `(S, H, W)` and every buffer against the shape, so
    /// output assembly can index freely and a wrong model fails with the offending length
    /// instead of a panic.
    pub fn validate(&self, shape: (usize, usize, usize)) -> Result<(), InvalidPrediction> {
        let got = (self.frames, self.height, self.width);
        if got != shape {
            return Err(InvalidPrediction::Shape { got, want: shape });
        }
        let (s, hw) = (shape.0, shape.1 * shape.2);
        let check = |name: &'static str, len: usize, want: usize| {
            if len == want {
                Ok(())
            } else {
                Err(InvalidPrediction::Length {
                    name,
                    len,
                    want,
                    shape,
                })
            }
        };
        check("extrinsics", self.extrinsics.len(), s)?;
        check("intrinsics", self.intrinsics.len(), s)?;
        check("depth", self.depth.len(), s * hw)?;
        check("depth_conf", self.depth_conf.len(), s * hw)?;
        check("world_points", self.world_points.len(), s * hw * 3)?;
        check("world_points_conf", self.world_points_conf.len(), s * hw)?;
        // Non-finite poses would become NaN quaternions on /tf, which TF rejects.
        if let Some((frame, e)) = self
            .extrinsics
            .iter()
            .enumerate()
            .find(|(_, e)| !is_finite(e))
        {
            return Err(InvalidPrediction::NonFinitePose {
                frame,
                pose: format!("{e:?}"),
            });
        }
        if let Some(t) = &self.tracks {
            let n = t.queries.len();
            check("track positions", t.positions.len(), s * n)?;
            check("track vis", t.vis.len(), s * n)?;
            check("track conf", t.conf.len(), s * n)?;
        }
        if let Some(m) = &self.motion {
            check("motion", m.len(), s * hw * 3)?;
            match &self.motion_conf {
                Some(c) => check("motion_conf", c.len(), s * hw)?,
                None => return Err(InvalidPrediction::MotionWithoutConfidence),
            }
        }
        Ok(())
    }
}

fn host(t: &Tensor) -> anyhow::Result<Vec<f32>> {
    Ok(t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?)
}

impl Dept3r {
    /// One forward pass on host data: `images` [S, 3, H, W] in [0, 1], optional model-input
    /// intrinsics per frame, query frame index.
    pub fn predict_dense(
        &self,
        images: &[f32],
        shape: (usize, usize, usize),
        intrinsics: Option<&[Matrix3<f64>]>,
        query: usize,
    ) -> anyhow::Result<DensePrediction> {
        self.predict_dense_with(images, shape, intrinsics, query, None)
    }

    /// [`Dept3r::predict_dense`], also tracking `track`'s queries with the track head.
    pub fn predict_dense_with(
        &self,
        images: &[f32],
        (frames, height, width): (usize, usize, usize),
        intrinsics: Option<&[Matrix3<f64>]>,
        query: usize,
        track: Option<TrackRequest>,
    ) -> anyhow::Result<DensePrediction> {
        let expected = frames * 3 * height * width;
        anyhow::ensure!(
            images.len() == expected,
            "image buffer holds {} values, expected {frames}x3x{height}x{width} = {expected}",
            images.len()
        );
        let dev = self.device().clone();
        let t = Tensor::from_slice(images, (frames, 3, height, width), &dev)?;
        let k = match intrinsics {
            Some(ks) => {
                anyhow::ensure!(
                    ks.len() == frames,
                    "{} intrinsics for {frames} frame(s)",
                    ks.len()
                );
                let flat: Vec<f32> = ks
                    .iter()
                    .flat_map(|k| (0..9).map(move |i| k[(i / 3, i % 3)] as f32))
                    .collect();
                Some(Tensor::from_vec(flat, (frames, 3, 3), &dev)?)
            }
            None => None,
        };
        let query_points = match track {
            Some(r) => {
                let flat: Vec<f32> = r.queries.iter().flatten().copied().collect();
                Some(Tensor::from_vec(flat, (r.queries.len(), 2), &dev)?)
            }
            None => None,
        };
        let out = self.forward_with(
            &t,
            k.as_ref(),
            &super::ForwardOptions {
                query,
                query_points,
                track: super::TrackOptions {
                    chunk: track.and_then(|r| r.chunk),
                    ..Default::default()
                },
                ..Default::default()
            },
        )?;
        let tracks = match (&out.tracks, track) {
            (Some(p), Some(r)) => {
                let pairs = |v: Vec<f32>| v.chunks_exact(2).map(|c| [c[0], c[1]]).collect();
                Some(TrackedPixels {
                    queries: r.queries.to_vec(),
                    positions: pairs(host(&p.track)?),
                    vis: host(&p.vis)?,
                    conf: host(&p.conf)?,
                })
            }
            _ => None,
        };
        let ext = host(&out.extrinsics)?;
        let intr = host(&out.intrinsics)?;
        Ok(DensePrediction {
            frames,
            height,
            width,
            extrinsics: ext
                .chunks_exact(12)
                .map(|c| isometry_from_rows(&std::array::from_fn(|i| c[i] as f64)))
                .collect(),
            intrinsics: intr
                .chunks(9)
                .map(|c| Matrix3::from_row_slice(&c.iter().map(|v| *v as f64).collect::<Vec<_>>()))
                .collect(),
            depth: host(&out.depth)?,
            depth_conf: host(&out.depth_conf)?,
            world_points: host(&out.world_points)?,
            world_points_conf: host(&out.world_points_conf)?,
            motion: out
                .motion
                .as_ref()
                .map(host)
                .transpose()
                .context("motion")?,
            motion_conf: out
                .motion_conf
                .as_ref()
                .map(host)
                .transpose()
                .context("motion conf")?,
            tracks,
        })
    }
}
