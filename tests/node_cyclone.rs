//! Issue 5 test (c): interop with an independent DDS. `dept3r_node` (tiny network) runs as a
//! process; `tests/python/node_cyclone.py` (PyPI cyclonedds, no ROS) publishes Image +
//! CameraInfo under the ROS type names and checks the node's outputs. Cyclone matches by type
//! name, which RustDDS-only tests cannot check. Inside a private network namespace.
#![cfg(feature = "ros")]

#[path = "node_common/mod.rs"]
mod common;

use common::*;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

#[test]
fn cyclone_dds_peer_in_a_private_namespace() {
    let ok = Command::new("python3")
        .args(["-c", "import cyclonedds"])
        .status()
        .is_ok_and(|s| s.success());
    assert!(
        ok,
        "python3 with cyclonedds is required (pip install -r tests/requirements.txt)"
    );
    in_netns("inner_cyclone_dds_peer", Duration::from_secs(150));
}

#[test]
#[ignore = "run inside a private network namespace by cyclone_dds_peer_in_a_private_namespace"]
fn inner_cyclone_dds_peer() {
    assert_private_netns();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("node.log");
    let domain = 41;
    let mut node = spawn_tiny_node(
        domain,
        &["-p", "model.input_width:=70", "-p", "window_size:=2"],
        &log,
    );
    let out = Command::new("python3")
        .arg(root.join("tests/python/node_cyclone.py"))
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
            .unwrap_or_else(|e| panic!("bad report {stdout:?}: {e}"));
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
