//! What the node decides from the command line before any DDS traffic: its name, parameters
//! and resolved topic names.

use super::super::args::RosArgs;
use super::super::names::NodeId;
use super::super::params::{self, Settings};
use crate::pipeline::topics::{OutputTopic, DEFAULT_NODE_NAME};
use ros2_client::ParameterValue;
use std::collections::BTreeMap;

/// Default node name and namespace.
pub const DEFAULT_NAME: &str = DEFAULT_NODE_NAME;
pub const DEFAULT_NAMESPACE: &str = "/";

/// Resolved topic names (all absolute).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Topics {
    pub image: String,
    pub image_compressed: String,
    pub camera_info: String,
    pub points: String,
    pub motion: String,
    pub tracks: String,
    pub track_markers: String,
    pub depth: String,
    pub window_state: String,
    pub tf: String,
    pub odom: String,
    pub path: String,
    pub map: String,
    /// Read with a `base_frame`.
    pub tf_static: String,
    pub diagnostics: String,
    /// The `~/reset` service.
    pub reset: String,
    /// The depth input (`depth_topic`), `None` when it is empty.
    pub depth_input: Option<String>,
}

/// Everything decided from the command line before any DDS traffic.
#[derive(Debug, Clone)]
pub struct Launch {
    pub id: NodeId,
    pub ros: RosArgs,
    pub values: BTreeMap<String, ParameterValue>,
    pub settings: Settings,
    pub topics: Topics,
}

impl Launch {
    /// Resolves the node name, namespace, parameters and topic names.
    pub fn new(ros: RosArgs) -> anyhow::Result<Self> {
        let name = ros.node_name(DEFAULT_NAME);
        let ns = ros.namespace(DEFAULT_NAME, DEFAULT_NAMESPACE);
        let id = NodeId::new(&ns, &name)?;
        let values = params::initial_values(&ros, &id.fully_qualified())?;
        let settings = Settings::from_values(&values);
        settings.validate().map_err(anyhow::Error::msg)?;
        if values.get("subscribe_compressed") == Some(&ParameterValue::Boolean(true)) {
            tracing::warn!(
                "parameter subscribe_compressed is deprecated: use image_transport:=compressed \
                 (the node subscribes <image>/compressed only)"
            );
        }
        let r = |n: &str| id.resolve(n, &ros.remaps);
        let image = r("image")?;
        // image_transport convention: the compressed stream is <image>/compressed, unless
        // `image/compressed` itself is remapped.
        let image_compressed = {
            let direct = id.expand("image/compressed")?;
            let remapped = r("image/compressed")?;
            if remapped != direct {
                remapped
            } else {
                format!("{image}/compressed")
            }
        };
        // image_transport convention: camera_info sits beside the image topic (a camera driver
        // publishes <ns>/image_raw and <ns>/camera_info), unless `camera_info` is remapped.
        let camera_info = {
            let direct = id.expand("camera_info")?;
            let remapped = r("camera_info")?;
            if remapped != direct {
                remapped
            } else {
                beside(&image, "camera_info")
            }
        };
        let topics = Topics {
            camera_info,
            points: r(OutputTopic::Points.name())?,
            motion: r(OutputTopic::Motion.name())?,
            tracks: r(OutputTopic::Tracks.name())?,
            track_markers: r(OutputTopic::TrackMarkers.name())?,
            depth: r(OutputTopic::Depth.name())?,
            window_state: r(OutputTopic::WindowState.name())?,
            tf: r(OutputTopic::Tf.name())?,
            odom: r(OutputTopic::Odom.name())?,
            path: r(OutputTopic::Path.name())?,
            map: r(OutputTopic::Map.name())?,
            tf_static: r("/tf_static")?,
            diagnostics: r(OutputTopic::Diagnostics.name())?,
            reset: r("~/reset")?,
            depth_input: match settings.depth_topic.as_str() {
                "" => None,
                t => Some(r(t)?),
            },
            image,
            image_compressed,
        };
        Ok(Launch {
            id,
            ros,
            values,
            settings,
            topics,
        })
    }
}

/// `name` in the namespace of the absolute topic `topic` (`/cam/image_raw` -> `/cam/name`).
fn beside(topic: &str, name: &str) -> String {
    match topic.rsplit_once('/') {
        Some((ns, _)) if !ns.is_empty() => format!("{ns}/{name}"),
        _ => format!("/{name}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn launch(args: &[&str]) -> anyhow::Result<Launch> {
        let argv: Vec<String> = args.iter().map(|s| s.to_string()).collect();
        let (_, ros) = super::super::super::args::split(&argv)?;
        Launch::new(ros)
    }

    #[test]
    fn default_topics_are_absolute_and_private() {
        let l = launch(&[]).unwrap();
        assert_eq!(l.id.fully_qualified(), "/dept3r");
        assert_eq!(l.topics.image, "/image");
        assert_eq!(l.topics.image_compressed, "/image/compressed");
        assert_eq!(l.topics.camera_info, "/camera_info");
        assert_eq!(l.topics.points, "/dept3r/points");
        assert_eq!(l.topics.tracks, "/dept3r/tracks");
        assert_eq!(l.topics.track_markers, "/dept3r/track_markers");
        assert_eq!(l.topics.window_state, "/dept3r/window_state");
        for t in OutputTopic::ALL {
            assert!(
                [
                    &l.topics.points,
                    &l.topics.motion,
                    &l.topics.tracks,
                    &l.topics.track_markers,
                    &l.topics.depth,
                    &l.topics.window_state,
                    &l.topics.odom,
                    &l.topics.path,
                    &l.topics.map,
                    &l.topics.tf,
                    &l.topics.diagnostics
                ]
                .contains(&&t.resolve(&crate::pipeline::topics::default_node_fqn())),
                "{t:?}"
            );
        }
        assert_eq!(l.topics.tf, "/tf");
        assert_eq!(l.topics.diagnostics, "/diagnostics");
    }

    #[test]
    fn remaps_name_and_namespace() {
        let l = launch(&[
            "--ros-args",
            "-r",
            "__node:=recon",
            "-r",
            "__ns:=/cam0",
            "-r",
            "image:=/camera/image_raw",
            "-r",
            "~/points:=cloud",
            "-p",
            "window_size:=4",
        ])
        .unwrap();
        assert_eq!(l.id.fully_qualified(), "/cam0/recon");
        assert_eq!(l.topics.image, "/camera/image_raw");
        assert_eq!(l.topics.image_compressed, "/camera/image_raw/compressed");
        // Beside the remapped image, as image_transport's CameraSubscriber resolves it.
        assert_eq!(l.topics.camera_info, "/camera/camera_info");
        assert_eq!(l.topics.points, "/cam0/cloud");
        assert_eq!(l.topics.depth, "/cam0/recon/depth");
        assert_eq!(l.settings.window_size, 4);
        assert!(launch(&["--ros-args", "-p", "window_size:=0"]).is_err());
    }

    #[test]
    fn camera_info_sits_beside_the_image_unless_remapped() {
        let l = launch(&["--ros-args", "-r", "__ns:=/robot"]).unwrap();
        assert_eq!(
            (l.topics.image.as_str(), l.topics.camera_info.as_str()),
            ("/robot/image", "/robot/camera_info")
        );
        let l = launch(&["--ros-args", "-r", "image:=/front/rgb/image_raw"]).unwrap();
        assert_eq!(l.topics.camera_info, "/front/rgb/camera_info");
        let l = launch(&["--ros-args", "-r", "image:=/top_level"]).unwrap();
        assert_eq!(l.topics.camera_info, "/camera_info");
        let l = launch(&[
            "--ros-args",
            "-r",
            "image:=/front/image_raw",
            "-r",
            "camera_info:=/calib/info",
        ])
        .unwrap();
        assert_eq!(l.topics.camera_info, "/calib/info");
    }

    #[test]
    fn image_transport_picks_one_subscription() {
        use crate::ros::params::ImageTransport;
        let l = launch(&[]).unwrap();
        assert_eq!(l.settings.image_transport, ImageTransport::Raw);
        let l = launch(&["--ros-args", "-p", "image_transport:=compressed"]).unwrap();
        assert_eq!(l.settings.image_transport, ImageTransport::Compressed);
        // The deprecated alias still selects the compressed transport.
        let l = launch(&["--ros-args", "-p", "subscribe_compressed:=true"]).unwrap();
        assert_eq!(l.settings.image_transport, ImageTransport::Compressed);
        let e = launch(&["--ros-args", "-p", "image_transport:=theora"]).unwrap_err();
        assert!(format!("{e:#}").contains("theora"), "{e:#}");
    }
}
