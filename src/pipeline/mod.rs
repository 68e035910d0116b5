//! The perception pipeline shared by the ROS 2 node and the MCAP replay: decode images, pair them
//! with CameraInfo, undistort them, preprocess to the model input, keep a sliding window, run the model and turn
//! its prediction into ROS messages.
//!
//! The model is reached only through [`WindowModel`], a plain-data trait returning the model's
//! host-array [`DensePrediction`], so that the pipeline, the replay and their tests do not depend
//! on the network's implementation (and can run with the deterministic
//! [`test_model::PlaneModel`]).
//!
//! Conventions (see `dept3r_additions.md` §4): all model outputs are in the camera coordinates of
//! window frame 0 (OpenCV axes: x right, y down, z forward) at the model's normalised scale, which
//! is up to an unknown factor. Every output is stamped with the query (newest) frame's stamp.

pub mod confidence;
pub mod depth_scale;
pub mod encoding;
pub mod engine;
pub mod error;
pub mod image;
pub mod ingest;
pub mod limits;
pub mod model;
pub mod output;
pub mod preprocess;
pub mod rectify;
pub mod sync;
pub mod test_model;
pub mod topics;
pub mod tracks;
pub mod window;
pub mod world;

pub use confidence::ConfidenceFilter;
pub use engine::{Engine, EngineConfig, MotionSource, OutputSet, Outputs, TrackMode, TrackSource};
pub use error::PipelineError;
pub use image::{decode_compressed, decode_image, DecodeError, RgbFrame};
pub use ingest::{Frame, ImageKind, ImageMessage, Ingest, Ingested};
pub use limits::ImageLimits;
pub use preprocess::{preprocess, Preprocessed};
pub use rectify::{Rectifier, RectifyMode};
pub use sync::{CameraInfoSync, SyncConfig};
pub use window::SlidingWindow;

/// The model's prediction for a window, the one type the network and the test model return.
pub use crate::model::dense::{DensePrediction, InvalidPrediction, TrackedPixels};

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
    /// Pixels (x, y) of window frame 0 for the track head to follow; `None` for no tracker
    /// tracks.
    pub track_queries: Option<Vec<[f32; 2]>>,
}

/// A model that predicts geometry (and optionally motion) for a window of frames.
///
/// Implemented by the DePT3R/VGGT network in `crate::model` and by the deterministic
/// [`test_model::PlaneModel`]. `Send` so a node can run inference on its own thread.
pub trait WindowModel: Send {
    /// One forward pass over the window with `input.query` as the query frame.
    fn predict(&mut self, input: &WindowInput) -> anyhow::Result<DensePrediction>;
    /// Whether predictions carry motion (false for a plain VGGT checkpoint).
    fn has_motion(&self) -> bool;
    /// Model input width in pixels (a multiple of 14; 518 for VGGT).
    fn input_width(&self) -> usize;
    /// Whether the model can follow [`WindowInput::track_queries`] (VGGT's track head).
    fn has_tracker(&self) -> bool {
        false
    }
}
