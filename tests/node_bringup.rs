//! Issue 19 (node bring-up): `dept3r_node` (tiny network) started with `lifecycle:=true` and
//! `use_sim_time:=true`, driven by `tests/python/node_bringup.py` (PyPI cyclonedds, no ROS)
//! through its lifecycle services and `~/reset`, checking the outputs follow the lifecycle
//! state, `/rosout`, `~/transition_event`, `/clock`-stamped diagnostics, and that one
//! transport is read and repeated stamps are dropped. Inside a private network namespace.
#![cfg(feature = "ros")]

#[path = "node_common/mod.rs"]
mod common;

use common::*;
use std::time::Duration;

#[test]
fn lifecycle_reset_rosout_and_sim_time_in_a_private_namespace() {
    require_cyclonedds();
    in_netns("inner_bringup", Duration::from_secs(150));
}

#[test]
#[ignore = "run inside a private network namespace by lifecycle_reset_rosout_and_sim_time_in_a_private_namespace"]
fn inner_bringup() {
    assert_private_netns();
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("node.log");
    let domain = 44;
    let node = spawn_tiny_node(
        domain,
        &[
            "-p",
            "model.input_width:=70",
            "-p",
            "window_size:=2",
            "-p",
            "lifecycle:=true",
            "-p",
            "use_sim_time:=true",
        ],
        &log,
    );
    let peer = spawn_peer("node_bringup.py", &[&domain.to_string(), "100"]);
    let PeerRun {
        report,
        node_log,
        status,
        ..
    } = finish_peer(node, peer, &log);
    assert_eq!(
        report["errors"],
        serde_json::json!([]),
        "{report}\nnode log:\n{node_log}"
    );
    assert!(
        report["steps"]["points_while_active"].as_u64() >= Some(2),
        "{report}"
    );
    assert!(report["rosout"].as_u64() > Some(0), "{report}");
    assert!(status.success(), "node exit {status}\n{node_log}");
}
