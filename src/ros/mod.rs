//! ROS 2 integration on ros2-client/RustDDS, with the parts those crates leave to the user:
//! the participant from the ROS environment ([`dds`]), `--ros-args` ([`args`]), name
//! resolution and remapping ([`names`]), typed and validated parameters ([`params`]), and the
//! node runtime ([`node`]) behind `dept3r_node`.

pub mod args;
pub mod dds;
pub mod interfaces;
pub mod names;
pub mod node;
pub mod params;
pub mod rosout;
