//! The shipped viewer configurations, launch/dept3r.rviz (RViz2) and launch/dept3r.foxglove.json
//! (Foxglove), name only topics the node publishes under its default name (the table is
//! `OutputTopic`) or the launch files' default inputs, with the message types and QoS the node
//! uses, so that they cannot drift from the node.
#![cfg(feature = "ros")]

use dept3r::pipeline::output::{MOTION_FIELDS, POINT_FIELDS};
use dept3r::pipeline::topics::{default_node_fqn, OutputTopic};
use dept3r::pipeline::world::map::MAP_FIELDS;
use dept3r::ros::params::Settings;
use ros2_client::qos::Reliability;
use std::collections::BTreeSet;
use std::path::Path;

fn read(rel: &str) -> String {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(rel);
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Topics a layout may show that the node does not publish (yet), with their type. Once
/// `OutputTopic` has one, its entry must go (checked below), so the layouts are then checked
/// against the node's own name and type.
const ANNOUNCED: [(&str, &str); 0] = [];

/// The default of a launch argument of launch/dept3r.launch.xml (`<arg name="N" default="V"`).
fn launch_default(name: &str) -> String {
    let xml = read("launch/dept3r.launch.xml");
    let key = format!("<arg name=\"{name}\" default=\"");
    let start = xml
        .find(&key)
        .unwrap_or_else(|| panic!("launch/dept3r.launch.xml has no argument {name}"))
        + key.len();
    xml[start..].split('"').next().unwrap().to_string()
}

/// The inputs the launch files subscribe the node to by default.
fn inputs() -> [(String, &'static str); 2] {
    [
        (launch_default("image"), "sensor_msgs/msg/Image"),
        (launch_default("camera_info"), "sensor_msgs/msg/CameraInfo"),
    ]
}

/// The type of `topic` as the node (or its default inputs) carries it, or why it is not one.
fn known_type(topic: &str) -> Result<String, String> {
    let node = default_node_fqn();
    if let Some(t) = OutputTopic::ALL.iter().find(|t| t.resolve(&node) == topic) {
        return Ok(t.type_name().to_string());
    }
    if let Some((_, ty)) = inputs().iter().find(|(name, _)| name == topic) {
        return Ok(ty.to_string());
    }
    if let Some((_, ty)) = ANNOUNCED.iter().find(|(name, _)| *name == topic) {
        return Ok(ty.to_string());
    }
    Err(format!(
        "{topic} is neither an output of {node} ({:?}) nor a default input",
        OutputTopic::ALL.map(|t| t.resolve(&node))
    ))
}

fn output(topic: &str) -> Option<OutputTopic> {
    let node = default_node_fqn();
    OutputTopic::ALL
        .into_iter()
        .find(|t| t.resolve(&node) == topic)
}

#[test]
fn announced_topics_are_not_yet_outputs() {
    for (name, _) in ANNOUNCED {
        assert!(
            output(name).is_none(),
            "{name} is an OutputTopic now: remove it from ANNOUNCED"
        );
    }
}

/// What an RViz display subscribes to: (display name, class, topic, reliability policy).
fn rviz_displays(doc: &serde_yaml::Value) -> Vec<(String, String, Option<String>, Option<String>)> {
    let displays = doc["Visualization Manager"]["Displays"]
        .as_sequence()
        .expect("Visualization Manager/Displays is a list");
    displays
        .iter()
        .map(|d| {
            let s = |v: &serde_yaml::Value| v.as_str().map(str::to_string);
            (
                s(&d["Name"]).expect("every display has a Name"),
                s(&d["Class"]).expect("every display has a Class"),
                s(&d["Topic"]["Value"]),
                s(&d["Topic"]["Reliability Policy"]),
            )
        })
        .collect()
}

/// The message type an rviz_default_plugins display class subscribes to.
fn rviz_class_type(class: &str) -> Option<&'static str> {
    Some(match class {
        "rviz_default_plugins/PointCloud2" => "sensor_msgs/msg/PointCloud2",
        "rviz_default_plugins/MarkerArray" => "visualization_msgs/msg/MarkerArray",
        "rviz_default_plugins/Path" => "nav_msgs/msg/Path",
        "rviz_default_plugins/Image" => "sensor_msgs/msg/Image",
        "rviz_default_plugins/Odometry" => "nav_msgs/msg/Odometry",
        _ => return None,
    })
}

#[test]
fn rviz_config_shows_the_node_outputs() {
    let doc: serde_yaml::Value =
        serde_yaml::from_str(&read("launch/dept3r.rviz")).expect("launch/dept3r.rviz is YAML");
    let manager = &doc["Visualization Manager"];
    assert_eq!(
        manager["Global Options"]["Fixed Frame"].as_str(),
        Some(Settings::default().world.odom_frame.as_str()),
        "the fixed frame is the node's default odom_frame"
    );
    let defaults = Settings::default();
    let mut shown = BTreeSet::new();
    let mut classes = BTreeSet::new();
    for (name, class, topic, reliability) in rviz_displays(&doc) {
        classes.insert(class.clone());
        let Some(topic) = topic else {
            continue;
        };
        let want = known_type(&topic).unwrap_or_else(|e| panic!("display {name}: {e}"));
        let ty = rviz_class_type(&class)
            .unwrap_or_else(|| panic!("display {name}: unexpected class {class} with a topic"));
        assert_eq!(ty, want, "display {name} ({class}) on {topic}");
        // A reliable reader does not match a best-effort writer: a display may ask for
        // reliable delivery only where the node's default QoS is reliable.
        let reliable = match reliability.as_deref() {
            Some("Reliable") => true,
            Some("Best Effort") => false,
            other => panic!("display {name}: reliability policy {other:?}"),
        };
        if let Some(t) = output(&topic) {
            let node_reliable = matches!(
                dept3r::ros::node::output_qos(t, &defaults).reliability,
                Reliability::Reliable { .. }
            );
            assert!(
                !reliable || node_reliable,
                "display {name} subscribes {topic} reliable, the node publishes it best effort"
            );
        }
        shown.insert(topic);
    }
    for t in [
        OutputTopic::Points,
        OutputTopic::Motion,
        OutputTopic::TrackMarkers,
        OutputTopic::Path,
        OutputTopic::Map,
    ] {
        let topic = t.resolve(&default_node_fqn());
        assert!(shown.contains(&topic), "no display shows {topic}");
    }
    assert!(shown.contains("/dept3r/path"), "no display shows the path");
    assert!(
        shown.contains(&launch_default("image")),
        "no display shows the input image"
    );
    assert!(classes.contains("rviz_default_plugins/TF"), "no TF display");

    // The colour channels exist in the clouds.
    for (name, class, _, _) in rviz_displays(&doc) {
        if class != "rviz_default_plugins/PointCloud2" {
            continue;
        }
        let d = manager["Displays"]
            .as_sequence()
            .unwrap()
            .iter()
            .find(|d| d["Name"].as_str() == Some(name.as_str()))
            .unwrap();
        let fields: &[&str] = if d["Topic"]["Value"].as_str() == Some("/dept3r/motion") {
            &MOTION_FIELDS
        } else {
            &POINT_FIELDS
        };
        match d["Color Transformer"].as_str() {
            Some("RGB8") => assert!(fields.contains(&"rgb"), "{name}: no rgb field"),
            Some("Intensity") => {
                let ch = d["Channel Name"].as_str().unwrap_or("intensity");
                assert!(fields.contains(&ch), "{name}: no field {ch} in {fields:?}");
            }
            other => panic!("{name}: colour transformer {other:?}"),
        }
    }
}

/// Every topic a Foxglove layout names: the keys of each panel's `topics` and every string
/// under a key ending in `Topic` (imageTopic, calibrationTopic, ...), with the panel's id.
fn foxglove_topics(v: &serde_json::Value, panel: &str, out: &mut Vec<(String, String)>) {
    match v {
        serde_json::Value::Object(m) => {
            for (k, v) in m {
                if k == "topics" {
                    for t in v.as_object().expect("topics is an object").keys() {
                        out.push((panel.to_string(), t.clone()));
                    }
                } else if k.ends_with("Topic") {
                    let t = v.as_str().expect("a *Topic value is a string");
                    out.push((panel.to_string(), t.to_string()));
                } else {
                    foxglove_topics(v, panel, out);
                }
            }
        }
        serde_json::Value::Array(a) => a.iter().for_each(|v| foxglove_topics(v, panel, out)),
        _ => {}
    }
}

/// The panel ids a layout tree places (`first`/`second` of splits, or one id).
fn placed_panels(v: &serde_json::Value, out: &mut BTreeSet<String>) {
    match v {
        serde_json::Value::String(id) => {
            out.insert(id.clone());
        }
        serde_json::Value::Object(m) => {
            placed_panels(&m["first"], out);
            placed_panels(&m["second"], out);
        }
        other => panic!("unexpected layout node {other}"),
    }
}

#[test]
fn foxglove_layout_shows_the_node_outputs() {
    let doc: serde_json::Value = serde_json::from_str(&read("launch/dept3r.foxglove.json"))
        .expect("launch/dept3r.foxglove.json is JSON");
    let panels = doc["configById"]
        .as_object()
        .expect("configById is an object");
    let mut placed = BTreeSet::new();
    placed_panels(&doc["layout"], &mut placed);
    let configured: BTreeSet<String> = panels.keys().cloned().collect();
    assert_eq!(
        placed, configured,
        "every configured panel is placed, and only those"
    );

    let mut named = vec![];
    for (id, config) in panels {
        foxglove_topics(config, id, &mut named);
    }
    for (panel, topic) in &named {
        known_type(topic).unwrap_or_else(|e| panic!("panel {panel}: {e}"));
    }
    let three_d = panels
        .iter()
        .find(|(id, _)| id.starts_with("3D!"))
        .map(|(_, c)| c)
        .expect("a 3D panel");
    assert_eq!(
        three_d["followTf"].as_str(),
        Some(Settings::default().world.odom_frame.as_str())
    );
    let node = default_node_fqn();
    for topic in [
        OutputTopic::Points.resolve(&node),
        OutputTopic::Motion.resolve(&node),
        OutputTopic::TrackMarkers.resolve(&node),
        OutputTopic::Path.resolve(&node),
        OutputTopic::Map.resolve(&node),
    ] {
        assert_eq!(
            three_d["topics"][&topic]["visible"].as_bool(),
            Some(true),
            "the 3D panel does not show {topic}"
        );
    }
    for (topic, fields) in [
        (OutputTopic::Points.resolve(&node), &POINT_FIELDS[..]),
        (OutputTopic::Map.resolve(&node), &MAP_FIELDS[..]),
        (OutputTopic::Motion.resolve(&node), &MOTION_FIELDS[..]),
    ] {
        let field = three_d["topics"][&topic]["colorField"].as_str().unwrap();
        assert!(
            fields.contains(&field),
            "{topic}: no field {field} in {fields:?}"
        );
    }
    let image = panels
        .iter()
        .find(|(id, _)| id.starts_with("Image!"))
        .map(|(_, c)| c)
        .expect("an Image panel");
    assert_eq!(
        image["imageMode"]["imageTopic"].as_str(),
        Some(launch_default("image").as_str())
    );
}
