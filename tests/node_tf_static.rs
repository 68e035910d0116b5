//! `base_frame`: the static chain from it to the image frame is read off `/tf_static`, which a
//! Cyclone DDS peer (tests/python/node_tf_static.py, no ROS) publishes as tf2's static
//! broadcaster does (transient local, so it reaches the node whenever they match), and the
//! node then publishes `dept3r_odom -> base_link` (REP-105), never a transform whose child is
//! the image frame. A loop and a second parent on `/tf_static` are ignored, counted and the
//! node goes on. Inside a private network namespace.
#![cfg(feature = "ros")]

#[path = "node_common/mod.rs"]
mod common;

use common::*;
use std::time::Duration;

#[test]
fn base_frame_chain_from_a_cyclone_tf_static_in_a_private_namespace() {
    require_cyclonedds();
    in_netns("inner_base_frame_chain", Duration::from_secs(150));
}

#[test]
#[ignore = "run inside a private network namespace by base_frame_chain_from_a_cyclone_tf_static_in_a_private_namespace"]
fn inner_base_frame_chain() {
    assert_private_netns();
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("node.log");
    let domain = 43;
    let node = spawn_tiny_node(
        domain,
        &[
            "-p",
            "model.input_width:=70",
            "-p",
            "window_size:=2",
            "-p",
            "base_frame:=base_link",
        ],
        &log,
    );
    let peer = spawn_peer("node_tf_static.py", &[&domain.to_string(), "60"]);
    let PeerRun {
        report,
        node_log,
        status,
        ..
    } = finish_peer(node, peer, &log);
    let tf = report["tf"].as_array().unwrap();
    let odom_base = tf
        .iter()
        .filter(|t| t[0] == "dept3r_odom" && t[1] == "base_link")
        .count();
    assert!(
        odom_base >= 2,
        "{odom_base} odom -> base_link transforms; report {report}\nnode log:\n{node_log}"
    );
    for t in tf {
        assert_ne!(t[1], "cyclone_optical", "the image frame got a parent: {t}");
        assert!((t[2].as_f64().unwrap() - 1.0).abs() < 1e-6, "{t}");
    }
    let d = &report["diagnostics"];
    assert_eq!(d["base_frame chain"], "base_link -> cyclone_optical", "{d}");
    assert_eq!(d["bad input: tf_static loop"], "1", "{d}");
    assert_eq!(d["bad input: tf_static frame with two parents"], "1", "{d}");
    assert!(
        node_log.contains("would close a loop") && node_log.contains("already has parent"),
        "{node_log}"
    );
    assert!(status.success(), "node exit {status}\n{node_log}");
}
