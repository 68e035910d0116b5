//! Camera geometry shared by every module: pose encoding <-> extrinsics/intrinsics, depth
//! unprojection, lens distortion, the ground-truth normalisation, alignment and the paper's metrics.
//!
//! Conventions (the whole crate uses them): extrinsics are camera-from-world `[R | t]` in OpenCV
//! axes (x right, y down, z forward), `X_cam = R X_w + t`; intrinsics are 3x3 with zero skew;
//! pixel `(u, v)` is (column, row) with **no** +0.5 centre offset, as upstream VGGT.

pub mod align;
pub mod camera;
pub mod distortion;
pub mod lift;
pub mod metrics;
pub mod normalize;
pub mod pose_encoding;
pub mod rigid;
pub mod robust_fit;

pub use align::{median, median_scale, umeyama_sim3, Sim3};
pub use camera::{
    cam_from_world, invert_extrinsic, project, relative_to_first, unproject_depth, world_from_cam,
    Unprojected, DEPTH_EPS,
};
pub use lift::{lift_tracks, sample_point_map};
pub use metrics::{
    global_median_scores, per_trajectory_scores, scores_with_scale, Scores, APD_THRESHOLDS,
};
pub use normalize::GtNormalization;
pub use pose_encoding::{extri_intri_to_pose_encoding, pose_encoding_to_extri_intri, PoseEncoding};
pub use rigid::{isometry_from_matrix, isometry_from_rows, isometry_to_matrix};

/// Why a geometric computation was refused (shapes that disagree, an empty point set).
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum GeometryError {
    /// Two buffers that must describe the same pixels or points have different lengths.
    #[error("length mismatch: {what} has {got} elements, expected {expected}")]
    Length {
        what: &'static str,
        got: usize,
        expected: usize,
    },
    /// No valid point was left to compute a statistic on.
    #[error("no valid points for {0}")]
    Empty(&'static str),
    /// The intrinsics have a skew term (upstream asserts zero skew) or a zero focal length.
    #[error("unsupported intrinsics: {0}")]
    Intrinsics(&'static str),
}
