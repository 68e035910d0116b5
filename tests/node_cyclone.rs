//! Issue 5 test (c): interop with an independent DDS. `dept3r_node` (tiny network) runs as a
//! process; `tests/python/node_cyclone.py` (PyPI cyclonedds, no ROS) publishes Image +
//! CameraInfo under the ROS type names and checks the node's outputs. Cyclone matches by type
//! name, which RustDDS-only tests cannot check. Inside a private network namespace.
#![cfg(feature = "ros")]

#[path = "node_common/mod.rs"]
mod common;

use common::*;
use std::time::Duration;

#[test]
fn cyclone_dds_peer_in_a_private_namespace() {
    require_cyclonedds();
    in_netns("inner_cyclone_dds_peer", Duration::from_secs(150));
}

#[test]
#[ignore = "run inside a private network namespace by cyclone_dds_peer_in_a_private_namespace"]
fn inner_cyclone_dds_peer() {
    assert_private_netns();
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("node.log");
    let domain = 41;
    let node = spawn_tiny_node(
        domain,
        &["-p", "model.input_width:=70", "-p", "window_size:=2"],
        &log,
    );
    let peer = spawn_peer("node_cyclone.py", &[&domain.to_string(), "60"]);
    let PeerRun {
        report,
        node_log,
        status,
        ..
    } = finish_peer(node, peer, &log);
    for k in ["points", "depth", "tracks", "tf", "diagnostics"] {
        let n = report["counts"][k].as_u64().unwrap_or(0);
        assert!(
            n >= 2,
            "{k}: {n} messages via Cyclone; report {report}\nnode log:\n{node_log}"
        );
    }
    assert_eq!(report["errors"], serde_json::json!([]), "{report}");
    assert!(status.success(), "node exit {status}\n{node_log}");
}
