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
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

#[test]
fn base_frame_chain_from_a_cyclone_tf_static_in_a_private_namespace() {
    let ok = Command::new("python3")
        .args(["-c", "import cyclonedds"])
        .status()
        .is_ok_and(|s| s.success());
    assert!(
        ok,
        "python3 with cyclonedds is required (pip install -r tests/requirements.txt)"
    );
    in_netns("inner_base_frame_chain", Duration::from_secs(150));
}

#[test]
#[ignore = "run inside a private network namespace by base_frame_chain_from_a_cyclone_tf_static_in_a_private_namespace"]
fn inner_base_frame_chain() {
    assert_private_netns();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("node.log");
    let domain = 43;
    let mut node = spawn_tiny_node(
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
    let out = Command::new("python3")
        .arg(root.join("tests/python/node_tf_static.py"))
        .args([&domain.to_string(), "60"])
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let _ = Command::new("kill")
        .args(["-TERM", &node.id().to_string()])
        .status();
    let status = node.wait().unwrap();
    let node_log = std::fs::read_to_string(&log).unwrap_or_default();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "python peer failed: {}\n{}\nnode log:\n{node_log}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value =
        serde_json::from_str(stdout.trim().lines().last().unwrap_or(""))
            .unwrap_or_else(|e| panic!("bad report {stdout:?}: {e}\nnode log:\n{node_log}"));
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
