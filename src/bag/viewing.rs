//! What `dept3r replay` prints after its summary: where its output is, how to open it in
//! Foxglove or RViz2 with the layouts the repository ships, the fixed frame to pick, and what
//! each written topic carries. The topic list is the writer's own record of what it wrote
//! (names, types, message counts), so it cannot drift from the bag; the descriptions are the
//! `OutputTopic` table's.

use crate::pipeline::topics::{default_node_fqn, OutputTopic};
use crate::pipeline::world::WorldConfig;
use std::fmt;
use std::path::Path;

/// The Foxglove layout, relative to the repository root (installed as
/// `share/dept3r/launch/dept3r.foxglove.json`).
pub const FOXGLOVE_LAYOUT: &str = "launch/dept3r.foxglove.json";
/// The RViz2 configuration, relative to the repository root (installed beside the layout).
pub const RVIZ_CONFIG: &str = "launch/dept3r.rviz";
/// The input topics the layouts' image panels show.
pub const LAYOUT_IMAGE_TOPIC: &str = "/camera/image_raw";

/// One topic of an output bag, as the writer recorded it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WrittenTopic {
    pub name: String,
    pub type_name: String,
    pub messages: u64,
}

/// The guide to one output bag; `Display` gives the printed text.
#[derive(Debug, Clone, Copy)]
pub struct ViewingGuide<'a> {
    pub output: &'a Path,
    pub topics: &'a [WrittenTopic],
    /// The namespace the output topics were resolved under (`/dept3r`).
    pub namespace: &'a str,
    /// The persistent odometry frame of `~/odom`, `~/path`, `~/map` and `/tf`.
    pub odom_frame: &'a str,
    /// The input image and camera_info topics (their copies are in the output with
    /// `--with-inputs`).
    pub image_topic: Option<&'a str>,
    pub info_topic: Option<&'a str>,
}

impl ViewingGuide<'_> {
    fn output_topic(&self, name: &str) -> Option<OutputTopic> {
        OutputTopic::ALL
            .into_iter()
            .find(|t| t.in_replay_bag() && t.resolve(self.namespace) == name)
    }

    /// What `topic` carries: the `OutputTopic` description, or the input copy's role.
    fn description(&self, topic: &str) -> &'static str {
        if let Some(t) = self.output_topic(topic) {
            return t.description();
        }
        if Some(topic) == self.image_topic {
            "the input images the model used (--with-inputs)"
        } else if Some(topic) == self.info_topic {
            "the camera_info each input image was paired with (--with-inputs)"
        } else {
            "not a dept3r output"
        }
    }

    /// The topics in the documentation's order (`OutputTopic::ALL`), then the others by name.
    fn ordered(&self) -> Vec<&WrittenTopic> {
        let mut v: Vec<&WrittenTopic> = self.topics.iter().collect();
        v.sort_by_key(|t| {
            let rank = self
                .output_topic(&t.name)
                .and_then(|o| OutputTopic::ALL.iter().position(|x| *x == o))
                .unwrap_or(OutputTopic::ALL.len());
            (rank, t.name.clone())
        });
        v
    }
}

impl fmt::Display for ViewingGuide<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let out = self.output.display();
        writeln!(f, "where to look at {out}:")?;
        writeln!(
            f,
            "  Foxglove: open {out}, then import the layout {FOXGLOVE_LAYOUT} (layouts menu, \
             \"Import from file\")"
        )?;
        writeln!(
            f,
            "  RViz2: ros2 bag play {out}, and beside it rviz2 -d {RVIZ_CONFIG}"
        )?;
        writeln!(
            f,
            "  (the layouts are in the repository, and installed in share/dept3r/launch/)"
        )?;
        writeln!(
            f,
            "  fixed frame: {} (the persistent odometry frame; /tf places each camera in it)",
            self.odom_frame
        )?;
        writeln!(f, "  topics written (type, messages):")?;
        for t in self.ordered() {
            let what = if t.messages == 0 {
                "no messages in this run"
            } else {
                self.description(&t.name)
            };
            writeln!(
                f,
                "    {} ({}, {}): {what}",
                t.name, t.type_name, t.messages
            )?;
        }
        let default_ns = default_node_fqn();
        if self.namespace.trim_end_matches('/') != default_ns {
            writeln!(
                f,
                "  the layouts show the topics of {default_ns}: change them to {} in the viewer",
                self.namespace
            )?;
        }
        let default_odom = WorldConfig::default().odom_frame;
        if self.odom_frame != default_odom {
            writeln!(
                f,
                "  the layouts use the fixed frame {default_odom}: set it to {}",
                self.odom_frame
            )?;
        }
        let image_copied = self
            .image_topic
            .is_some_and(|i| self.topics.iter().any(|t| t.name == i && t.messages > 0));
        if !image_copied {
            writeln!(
                f,
                "  the input images are not in the output: add --with-inputs for the layouts' \
                 image panel ({LAYOUT_IMAGE_TOPIC})"
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn topic(name: &str, ty: &str, messages: u64) -> WrittenTopic {
        WrittenTopic {
            name: name.into(),
            type_name: ty.into(),
            messages,
        }
    }

    #[test]
    fn the_guide_lists_the_written_topics_in_documentation_order_with_their_counts() {
        let topics = [
            topic("/tf", "tf2_msgs/msg/TFMessage", 3),
            topic("/dept3r/motion", "sensor_msgs/msg/PointCloud2", 0),
            topic("/dept3r/points", "sensor_msgs/msg/PointCloud2", 3),
        ];
        let g = ViewingGuide {
            output: Path::new("/tmp/o.mcap"),
            topics: &topics,
            namespace: "/dept3r",
            odom_frame: "dept3r_odom",
            image_topic: Some("/camera/image_raw"),
            info_topic: Some("/camera/camera_info"),
        };
        let text = g.to_string();
        let points = text
            .find("    /dept3r/points (sensor_msgs/msg/PointCloud2, 3): dense point cloud")
            .unwrap_or_else(|| panic!("{text}"));
        let motion = text
            .find("    /dept3r/motion (sensor_msgs/msg/PointCloud2, 0): no messages")
            .unwrap_or_else(|| panic!("{text}"));
        let tf = text.find("    /tf (tf2_msgs/msg/TFMessage, 3): ").unwrap();
        assert!(points < motion && motion < tf, "{text}");
        assert!(text.contains("fixed frame: dept3r_odom"), "{text}");
        assert!(text.contains("rviz2 -d launch/dept3r.rviz"), "{text}");
        assert!(text.contains("add --with-inputs"), "{text}");
        assert!(!text.contains("change them"), "{text}");
    }

    #[test]
    fn another_namespace_or_odom_frame_says_what_to_change_in_the_layouts() {
        let topics = [
            topic("/cam0/points", "sensor_msgs/msg/PointCloud2", 2),
            topic("/camera/image_raw", "sensor_msgs/msg/Image", 9),
        ];
        let g = ViewingGuide {
            output: Path::new("out"),
            topics: &topics,
            namespace: "/cam0",
            odom_frame: "map",
            image_topic: Some("/camera/image_raw"),
            info_topic: None,
        };
        let text = g.to_string();
        assert!(text.contains("change them to /cam0"), "{text}");
        assert!(text.contains("set it to map"), "{text}");
        assert!(text.contains("fixed frame: map"), "{text}");
        assert!(
            text.contains("/camera/image_raw (sensor_msgs/msg/Image, 9): the input images"),
            "{text}"
        );
        assert!(!text.contains("add --with-inputs"), "{text}");
    }
}
