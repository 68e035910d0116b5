//! Issue 19 (node bring-up): `dept3r_node` (tiny network) started with `lifecycle:=true` and
//! `use_sim_time:=true`, driven by `tests/python/node_bringup.py` (PyPI cyclonedds, no ROS)
//! through its lifecycle services and `~/reset`, checking the outputs follow the lifecycle
//! state, `/rosout`, `~/transition_event`, `/clock`-stamped diagnostics, and that one
//! transport is read and repeated stamps are dropped. Inside a private network namespace.
#![cfg(feature = "ros")]

#[path = "node_common/mod.rs"]
mod common;

use common::*;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

#[test]
fn lifecycle_reset_rosout_and_sim_time_in_a_private_namespace() {
    let ok = Command::new("python3")
        .args(["-c", "import cyclonedds"])
        .status()
        .is_ok_and(|s| s.success());
    assert!(
        ok,
        "python3 with cyclonedds is required (pip install -r tests/requirements.txt)"
    );
    in_netns("inner_bringup", Duration::from_secs(150));
}

#[test]
#[ignore = "run inside a private network namespace by lifecycle_reset_rosout_and_sim_time_in_a_private_namespace"]
fn inner_bringup() {
    assert_private_netns();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("node.log");
    let domain = 44;
    let mut node = spawn_tiny_node(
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
    let out = Command::new("python3")
        .arg(root.join("tests/python/node_bringup.py"))
        .args([&domain.to_string(), "100"])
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
    eprintln!("{}", serde_json::to_string_pretty(&report).unwrap());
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
