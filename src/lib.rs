//! dept3r: joint dense 3D point tracking and 3D reconstruction of dynamic scenes
//! (DePT3R, built on VGGT) as a library, a CLI, a ROS 2 node and an iceoryx2 publisher.
//!
//! Module map (see README.md): `model` is the network, `geometry` the shared camera maths and
//! metrics, `synth` synthetic scenes with exact ground truth, `eval` datasets and evaluation,
//! `pipeline` the perception pipeline shared by the node and the replay, `msgs` ROS message types,
//! `bag` MCAP reading and writing, `ros` the ROS 2 node.

pub mod bag;
pub mod eval;
pub mod geometry;
#[cfg(feature = "ipc")]
pub mod ipc;
pub mod kernels;
pub mod model;
pub mod msgs;
pub mod pipeline;
#[cfg(feature = "ros")]
pub mod ros;
pub mod synth;
#[cfg(feature = "train")]
pub mod train;
