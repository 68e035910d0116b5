//! dept3r: joint dense 3D point tracking and 3D reconstruction of dynamic scenes
//! (DePT3R, built on VGGT) as a library, a CLI, a ROS 2 node and an iceoryx2 publisher.
//!
//! Modules (docs/architecture.md#modules has who owns what):
//! - [`model`]: the network (VGGT + the DePT3R additions), its config and checkpoint loading;
//! - [`kernels`]: the CPU compute kernels the network runs, and the backend chosen per model;
//! - [`geometry`]: camera maths, poses, alignment and metrics;
//! - [`synth`]: synthetic dynamic scenes with exact ground truth;
//! - [`eval`]: datasets and the evaluation protocol;
//! - [`pipeline`]: decode, pair, preprocess, window, run and build outputs; shared by the
//!   node and the replay;
//! - [`msgs`]: ROS message types (serde, CDR);
//! - [`bag`]: MCAP reading, writing and replay;
//! - [`output_file`]: output files that refuse non-regular targets and appear only complete;
//! - [`ranges`]: the allowed range of every user-set count, size, time and threshold;
//! - `ros` (feature `ros`): the ROS 2 node;
//! - `ipc` (feature `ipc`): zero-copy outputs over iceoryx2;
//! - `train` (feature `train`): losses and the trainer.
//!
//! The features `ros`, `ipc` and `train` are on by default; a user of the model, the pipeline
//! or the bags alone can turn them off and compiles neither ros2-client, iceoryx2 nor plotters.

pub mod bag;
pub mod eval;
pub mod geometry;
#[cfg(feature = "ipc")]
pub mod ipc;
pub mod kernels;
pub mod model;
pub mod msgs;
pub mod output_file;
pub mod pipeline;
pub mod ranges;
#[cfg(feature = "ros")]
pub mod ros;
pub mod synth;
#[cfg(feature = "train")]
pub mod train;
