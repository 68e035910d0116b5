//! The perception pipeline shared by the ROS 2 node and the MCAP replay: decode images, pair them
//! with CameraInfo, preprocess to the model input, keep a sliding window, run the model and turn
//! its prediction into ROS messages.
//!
//! The model is reached only through [`WindowModel`], a plain-data trait, so that the pipeline,
//! the replay and their tests do not depend on the network's implementation (and can run with the
//! deterministic [`test_model::PlaneModel`]).
//!
//! Conventions (see `dept3r_additions.md` §4): all model outputs are in the camera coordinates of
//! window frame 0 (OpenCV axes: x right, y down, z forward) at the model's normalised scale, which
//! is up to an unknown factor. Every output is stamped with the query (newest) frame's stamp.

pub mod engine;
pub mod image;
pub mod model;
pub mod output;
pub mod preprocess;
pub mod sync;
pub mod test_model;
pub mod topics;
pub mod window;

pub use engine::{Engine, EngineConfig, MotionSource, Outputs, TrackMode};
pub use image::{decode_compressed, decode_image, DecodeError, RgbFrame};
pub use preprocess::{preprocess, Preprocessed};
pub use sync::{CameraInfoSync, SyncConfig};
pub use window::SlidingWindow;

/// The input of one forward pass over a window.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowInput {
    /// `[S, 3, H, W]` RGB in [0, 1], at the model input size (after resize and centre crop).
    pub images: Vec<f32>,
    /// S, the number of frames in the window.
    pub frames: usize,
    /// H, a multiple of 14.
    pub height: usize,
    /// W, the model's input width ([`WindowModel::input_width`]).
    pub width: usize,
    /// Pinhole intrinsics of each frame in model-input pixels (adjusted for resize and crop).
    pub intrinsics: Vec<[[f64; 3]; 3]>,
    /// Index of the query frame q: motion is predicted towards this frame's time.
    pub query: usize,
}

/// The prediction for one window. Coordinates are in window frame 0's camera frame ("world"),
/// OpenCV axes, model scale.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowPrediction {
    /// Camera-from-world `[R | t]` of each frame (so frame 0 is the identity).
    pub extrinsics: Vec<[[f64; 4]; 3]>,
    /// Predicted intrinsics of each frame in model-input pixels.
    pub intrinsics: Vec<[[f64; 3]; 3]>,
    /// `[S, H, W]` depth along the camera z axis.
    pub depth: Vec<f32>,
    /// `[S, H, W]` depth confidence (>= 1 for VGGT's `expp1` activation; larger is better).
    pub depth_conf: Vec<f32>,
    /// `[S, H, W, 3]` point map in world coordinates.
    pub world_points: Vec<f32>,
    /// `[S, H, W]` point-map confidence.
    pub world_points_conf: Vec<f32>,
    /// `[S, H, W, 3]` motion M_{t->q}: where the point seen at a pixel of frame t is at the query
    /// time, minus where it is at time t, in world coordinates. `None` in reconstruction-only mode.
    pub motion: Option<Vec<f32>>,
    /// `[S, H, W]` motion confidence.
    pub motion_conf: Option<Vec<f32>>,
}

impl WindowPrediction {
    /// Checks every buffer against the input's shape, so output assembly can index freely and a
    /// wrong model fails with the offending length instead of a panic.
    pub fn validate(&self, input: &WindowInput) -> anyhow::Result<()> {
        let (s, hw) = (input.frames, input.height * input.width);
        let check = |name: &str, len: usize, want: usize| {
            if len == want {
                Ok(())
            } else {
                Err(anyhow::anyhow!(
                    "model output {name} has {len} values, expected {want} (S={s}, H={}, W={})",
                    input.height,
                    input.width
                ))
            }
        };
        check("extrinsics", self.extrinsics.len(), s)?;
        check("intrinsics", self.intrinsics.len(), s)?;
        check("depth", self.depth.len(), s * hw)?;
        check("depth_conf", self.depth_conf.len(), s * hw)?;
        check("world_points", self.world_points.len(), s * hw * 3)?;
        check("world_points_conf", self.world_points_conf.len(), s * hw)?;
        // Non-finite poses would become NaN quaternions on /tf, which TF rejects.
        if let Some((i, e)) = self
            .extrinsics
            .iter()
            .enumerate()
            .find(|(_, e)| e.iter().flatten().any(|v| !v.is_finite()))
        {
            anyhow::bail!("model output extrinsics of frame {i} are not finite: {e:?}");
        }
        if let Some(m) = &self.motion {
            check("motion", m.len(), s * hw * 3)?;
            match &self.motion_conf {
                Some(c) => check("motion_conf", c.len(), s * hw)?,
                None => anyhow::bail!("model output has motion but no motion_conf"),
            }
        }
        Ok(())
    }
}

/// A model that predicts geometry (and optionally motion) for a window of frames.
///
/// Implemented by the DePT3R/VGGT network in `crate::model` and by the deterministic
/// [`test_model::PlaneModel`]. `Send` so a node can run inference on its own thread.
pub trait WindowModel: Send {
    /// One forward pass over the window with `input.query` as the query frame.
    fn predict(&mut self, input: &WindowInput) -> anyhow::Result<WindowPrediction>;
    /// Whether predictions carry motion (false for a plain VGGT checkpoint).
    fn has_motion(&self) -> bool;
    /// Model input width in pixels (a multiple of 14; 518 for VGGT).
    fn input_width(&self) -> usize;
}
