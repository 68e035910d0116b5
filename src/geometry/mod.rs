//! Camera geometry shared by every module: pose encoding <-> extrinsics/intrinsics, depth
//! unprojection, alignment and the paper's metrics.

pub mod pose_encoding;

pub use pose_encoding::{extri_intri_to_pose_encoding, pose_encoding_to_extri_intri, PoseEncoding};
