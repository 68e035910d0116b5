//! The output topics, defined once for both producers of them: `dept3r_node` publishes them
//! under its own name, and `dept3r replay` writes them into its output bag under the names
//! the node would resolve them to, so a bag and a live node read the same to a consumer.

use crate::msgs::dept3r::{TrackArray, WindowState};
use crate::msgs::diagnostic::DiagnosticArray;
use crate::msgs::nav::{Odometry, Path};
use crate::msgs::sensor::{Image, PointCloud2};
use crate::msgs::tf2::TFMessage;
use crate::msgs::visualization::MarkerArray;
use crate::msgs::RosMessage;

/// The node's default name; replay bags use it as the namespace of their output topics.
pub const DEFAULT_NODE_NAME: &str = "dept3r";

/// One output topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum OutputTopic {
    Points,
    Motion,
    Depth,
    Tracks,
    TrackMarkers,
    WindowState,
    Odom,
    Path,
    Map,
    Tf,
    Diagnostics,
}

impl OutputTopic {
    /// Every output topic, in the order the documentation lists them.
    pub const ALL: [OutputTopic; 11] = [
        OutputTopic::Points,
        OutputTopic::Motion,
        OutputTopic::Depth,
        OutputTopic::Tracks,
        OutputTopic::TrackMarkers,
        OutputTopic::WindowState,
        OutputTopic::Odom,
        OutputTopic::Path,
        OutputTopic::Map,
        OutputTopic::Tf,
        OutputTopic::Diagnostics,
    ];

    /// The name as the node declares it: `~/...` is private to the node, `/...` is global.
    pub fn name(self) -> &'static str {
        match self {
            OutputTopic::Points => "~/points",
            OutputTopic::Motion => "~/motion",
            OutputTopic::Depth => "~/depth",
            OutputTopic::Tracks => "~/tracks",
            OutputTopic::TrackMarkers => "~/track_markers",
            OutputTopic::WindowState => "~/window_state",
            OutputTopic::Odom => "~/odom",
            OutputTopic::Path => "~/path",
            OutputTopic::Map => "~/map",
            OutputTopic::Tf => "/tf",
            OutputTopic::Diagnostics => "/diagnostics",
        }
    }

    /// `pkg/msg/Type` of the messages.
    pub fn type_name(self) -> &'static str {
        match self {
            OutputTopic::Points | OutputTopic::Motion | OutputTopic::Map => {
                PointCloud2::type_name()
            }
            OutputTopic::Odom => Odometry::type_name(),
            OutputTopic::Path => Path::type_name(),
            OutputTopic::Depth => Image::type_name(),
            OutputTopic::Tracks => TrackArray::type_name(),
            OutputTopic::TrackMarkers => MarkerArray::type_name(),
            OutputTopic::WindowState => WindowState::type_name(),
            OutputTopic::Tf => TFMessage::type_name(),
            OutputTopic::Diagnostics => DiagnosticArray::type_name(),
        }
    }

    /// What is published on it, and when.
    pub fn description(self) -> &'static str {
        match self {
            OutputTopic::Points => {
                "dense point cloud of the query (newest) frame, x y z rgb confidence, once per \
                 model run"
            }
            OutputTopic::Motion => {
                "per-pixel 3D motion towards the query time (motion_source frame), once per \
                 run; only with a motion head"
            }
            OutputTopic::Depth => "depth of the query frame (32FC1), once per run",
            OutputTopic::Tracks => "3D point tracks of the window, once per run",
            OutputTopic::TrackMarkers => "the tracks as RViz line strips, once per run",
            OutputTopic::WindowState => {
                "window fill, frame stamps, camera poses and scale, once per run"
            }
            OutputTopic::Odom => {
                "pose of the newest camera (base_frame once its chain is known) in odom_frame, \
                 once per run"
            }
            OutputTopic::Path => {
                "the odometry poses so far (at most path.max_poses) in odom_frame, once per run"
            }
            OutputTopic::Map => {
                "static points gathered in a voxel grid (map.voxel_size, at most \
                 map.max_points) in odom_frame, at most map.rate Hz"
            }
            OutputTopic::Tf => {
                "<image frame> -> odom_frame (odom_frame -> base_frame with base_frame set), \
                 once per run"
            }
            OutputTopic::Diagnostics => "node health and latencies at 1 Hz (node only)",
        }
    }

    /// Whether replay bags hold it (`/diagnostics` is the node's health, not an output).
    pub fn in_replay_bag(self) -> bool {
        self != OutputTopic::Diagnostics
    }

    /// The name the node's parameter `publish_<name>` switches, for topics that have one.
    pub fn publish_parameter(self) -> Option<&'static str> {
        match self {
            OutputTopic::Points => Some("publish_points"),
            OutputTopic::Motion => Some("publish_motion"),
            OutputTopic::Depth => Some("publish_depth"),
            OutputTopic::Tracks => Some("publish_tracks"),
            OutputTopic::TrackMarkers => Some("publish_track_markers"),
            OutputTopic::WindowState => Some("publish_window_state"),
            OutputTopic::Odom => Some("publish_odom"),
            OutputTopic::Path => Some("publish_path"),
            OutputTopic::Map => Some("publish_map"),
            OutputTopic::Tf => Some("publish_tf"),
            OutputTopic::Diagnostics => None,
        }
    }

    /// The absolute name for a node whose fully qualified name is `node` (`/dept3r`,
    /// `/cam0/recon`), without remapping.
    pub fn resolve(self, node: &str) -> String {
        match self.name().strip_prefix("~/") {
            Some(rest) => format!("{}/{rest}", node.trim_end_matches('/')),
            None => self.name().to_string(),
        }
    }
}

/// The fully qualified name of the node under its default name and namespace (`/dept3r`),
/// which replay bags use for their output topics.
pub fn default_node_fqn() -> String {
    format!("/{DEFAULT_NODE_NAME}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_unique_and_resolve_under_the_node() {
        let names: std::collections::BTreeSet<_> =
            OutputTopic::ALL.iter().map(|t| t.name()).collect();
        assert_eq!(names.len(), OutputTopic::ALL.len());
        assert_eq!(OutputTopic::Points.resolve("/dept3r"), "/dept3r/points");
        assert_eq!(
            OutputTopic::TrackMarkers.resolve("/cam0/recon/"),
            "/cam0/recon/track_markers"
        );
        assert_eq!(OutputTopic::Tf.resolve("/cam0/recon"), "/tf");
        assert_eq!(default_node_fqn(), "/dept3r");
    }

    #[test]
    fn tracks_and_their_markers_have_distinct_types() {
        assert_eq!(
            OutputTopic::Tracks.type_name(),
            "dept3r_msgs/msg/TrackArray"
        );
        assert_eq!(
            OutputTopic::TrackMarkers.type_name(),
            "visualization_msgs/msg/MarkerArray"
        );
    }

    #[test]
    fn publish_parameters_follow_the_topic_names() {
        for t in OutputTopic::ALL {
            if let Some(p) = t.publish_parameter() {
                let leaf = t.name().rsplit('/').next().unwrap();
                assert_eq!(p, format!("publish_{leaf}"), "{t:?}");
            }
        }
    }
}
