//! Synthetic dynamic scenes with exact ground truth.
//!
//! A seeded, deterministic procedural scene (a textured room, 2 to 8 rigid and non-rigid moving
//! objects, a hand-held camera path) is rendered by analytic ray casting per pixel. Because every
//! pixel knows the exact surface point it sees, the ground truth for any other time is exact too:
//! depth, world points, object ids, motion maps `M_{t->q}`, 3D tracks and visibility in frame
//! `q`. Cameras are OpenCV camera-from-world, principal point at the image centre (VGGT's
//! assumption), units are metres.
//!
//! ```no_run
//! use dept3r::synth::{Sequence, SynthConfig};
//! let seq = Sequence::render(&SynthConfig { seed: 7, ..Default::default() }).unwrap();
//! let m = seq.motion_map(0, seq.len() - 1); // M_{0->S-1} and visibility in the last frame
//! ```

pub mod generate;
pub mod io;
pub mod render;
pub mod scene;
pub mod texture;

pub use generate::{build_scene, Preset, SynthConfig};
pub use io::{read_sequence, write_sequence, SequenceFiles, WriteOptions};
pub use render::{Frame, MotionMap, Sequence, Tracks};
pub use scene::{Object, Room, Scene, Shape, SurfaceRef};
