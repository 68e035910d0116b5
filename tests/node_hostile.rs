//! Issue 21 item 6: the node under hostile peers. `dept3r_node` (tiny network) runs as a
//! process; `tests/python/node_hostile.py` (PyPI cyclonedds) publishes, case by case, input a
//! broken or malicious peer could send (extreme image shapes, a PNG bomb, malformed CDR, NaN
//! CameraInfo) and then a valid stream. The node must count every case in `/diagnostics`, stay
//! under [`MEMORY_BOUND_MIB`] of peak resident memory, and still publish clouds for the valid
//! stream afterwards. Inside a private network namespace.
#![cfg(feature = "ros")]

#[path = "node_common/mod.rs"]
mod common;

use common::*;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

/// Peak resident memory (VmHWM) the node may reach over the whole run. The tiny model with
/// this run's input peaks near 40 MiB; a hostile frame resized as sent (1x100000 to 70 wide
/// is 70x7000000 RGB, 1.4 GiB: the node peaked at 4 GiB) or a PNG decoded as its header
/// claims would be far above it.
const MEMORY_BOUND_MIB: u64 = 400;

/// Skips with a printed reason outside CI; in CI (`CI=true`) a missing prerequisite fails.
fn skip(reason: &str) {
    if std::env::var("CI").as_deref() == Ok("true") {
        panic!("{reason} (required in CI)");
    }
    eprintln!("skipping node_hostile: {reason}");
}

#[test]
fn hostile_peer_in_a_private_namespace() {
    if !has_cyclonedds() {
        return skip("python3 with cyclonedds is required (pip install -r tests/requirements.txt)");
    }
    let netns = Command::new("unshare")
        .args(["-n", "true"])
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !netns {
        return skip(
            "`unshare -n` failed: needs util-linux and root (a private network namespace)",
        );
    }
    in_netns("inner_hostile_peer", Duration::from_secs(115));
}

/// Starts a node reading `transport` on `domain` and its hostile peer; `finish_peer` waits
/// for both.
fn start(domain: u16, transport: &str, dir: &Path) -> (Child, Child, std::path::PathBuf) {
    let log = dir.join(format!("node_{transport}.log"));
    let node = spawn_tiny_node(
        domain,
        &[
            "-p",
            "model.input_width:=70",
            "-p",
            "window_size:=2",
            "-p",
            &format!("image_transport:={transport}"),
        ],
        &log,
    );
    let peer = spawn_peer("node_hostile.py", &[&domain.to_string(), "90", transport]);
    (node, peer, log)
}

/// The node reads one image transport, so each is attacked by its own peer: a node reading
/// raw images (Image and CameraInfo cases) and one reading `<image>/compressed`
/// (CompressedImage cases), side by side on two domains.
#[test]
#[ignore = "run inside a private network namespace by hostile_peer_in_a_private_namespace"]
fn inner_hostile_peer() {
    assert_private_netns();
    let dir = tempfile::tempdir().unwrap();
    let (raw_node, raw_peer, raw_log) = start(43, "raw", dir.path());
    let (comp_node, comp_peer, comp_log) = start(45, "compressed", dir.path());
    let raw = finish_peer(raw_node, raw_peer, &raw_log);
    let comp = finish_peer(comp_node, comp_peer, &comp_log);
    judge(&raw, 8);
    judge(&comp, 3);
}

fn judge(run: &PeerRun, n_cases: usize) {
    let PeerRun {
        report,
        alive,
        hwm_kb,
        node_log,
        status,
    } = run;
    assert!(
        *alive,
        "the node died under hostile input\nnode log:\n{node_log}"
    );
    assert_eq!(report["errors"], serde_json::json!([]), "{report}");

    let cases = report["cases"].as_array().expect("cases");
    assert_eq!(cases.len(), n_cases, "{report}");
    let moved = |name: &str| -> Option<serde_json::Map<String, serde_json::Value>> {
        let c = cases.iter().find(|c| c["name"] == name)?;
        Some(c["moved"].as_object().cloned().unwrap_or_default())
    };
    // Every case is counted under some bad-input cause.
    for c in cases {
        let name = c["name"].as_str().unwrap_or("?");
        let m = moved(name).unwrap_or_default();
        assert!(
            m.iter()
                .any(|(k, v)| k.starts_with("bad input: ") && v.as_i64() > Some(0)),
            "{name}: no bad-input counter moved ({m:?})\nnode log:\n{node_log}"
        );
    }
    // Images outside the model's limits are refused from their header, under a limit cause
    // (which rule fires first depends on the model input size), never by the decoder.
    let limit_causes = [
        "bad input: image too large",
        "bad input: image too small",
        "bad input: image aspect ratio out of range",
    ];
    for name in [
        "mono8 1x100000 image",
        "PNG bomb 60000x60000",
        "PNG 1x200000",
        "Image rows x step lie",
    ] {
        let Some(m) = moved(name) else { continue };
        assert!(
            limit_causes
                .iter()
                .any(|k| m.get(*k).and_then(|v| v.as_i64()) > Some(0)),
            "{name}: no limit cause moved ({m:?})"
        );
    }
    // The causes of malformed messages and CameraInfo.
    let expect = [
        (
            "short Image payload",
            "bad input: undecodable image message",
        ),
        (
            "Image frame_id length 2^31-1",
            "bad input: undecodable image message",
        ),
        (
            "Image data length 2^31",
            "bad input: undecodable image message",
        ),
        (
            "CompressedImage data length 2^31",
            "bad input: undecodable image message",
        ),
        (
            "short CameraInfo payload",
            "bad input: undecodable camera_info",
        ),
        (
            "CameraInfo d length 2^31",
            "bad input: undecodable camera_info",
        ),
        ("NaN CameraInfo", "bad input: camera_info not finite"),
    ];
    for (name, key) in expect {
        let Some(m) = moved(name) else { continue };
        assert!(
            m.get(key).and_then(|v| v.as_i64()) > Some(0),
            "{name}: {key:?} did not move ({m:?})"
        );
    }
    let n = report["points"].as_u64().unwrap_or(0);
    assert!(
        n >= 2,
        "{n} clouds for the valid stream after the hostile input\nnode log:\n{node_log}"
    );
    let hwm = hwm_kb.expect("VmHWM of the node") / 1024;
    assert!(
        hwm < MEMORY_BOUND_MIB,
        "node peak RSS {hwm} MiB, bound {MEMORY_BOUND_MIB} MiB"
    );
    assert!(status.success(), "node exit {status}\n{node_log}");
}
