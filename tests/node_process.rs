//! Issue 5 tests (b) and (d): `dept3r_node` as a separate process with the tiny network,
//! inside a private network namespace.
//!
//! (b) started with `--ros-args` remaps (`__node`, `__ns`, an input and an output) and a
//!     params file: the outputs appear on the remapped names, with the params-file world frame,
//!     and SIGTERM stops it cleanly (exit 0).
//! (d) bad input: wrong step, short data, unknown encoding, zero size, NaN in K, a resolution
//!     change mid-stream, images before any CameraInfo. The node keeps publishing, logs each
//!     cause once, and /diagnostics counts every cause.
#![cfg(feature = "ros")]

#[path = "node_common/mod.rs"]
mod common;

use common::*;
use dept3r::msgs::diagnostic::{DiagnosticArray, DiagnosticStatus};
use dept3r::msgs::sensor::{CameraInfo, Image, PointCloud2};
use dept3r::msgs::tf2::TFMessage;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/vggt_tiny_a/weights.safetensors")
}

/// Starts the node with stderr captured to a file (returned for reading later).
fn spawn_node(domain: u16, args: &[&str], dir: &Path) -> (Child, PathBuf) {
    let log = dir.join("node.log");
    let child = Command::new(env!("CARGO_BIN_EXE_dept3r_node"))
        .arg("--ros-args")
        .args(args)
        .env("ROS_DOMAIN_ID", domain.to_string())
        .env("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        .env_remove("RUST_LOG")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .expect("start dept3r_node");
    (child, log)
}

/// SIGTERM, then wait up to 15 s for a clean exit.
fn stop(mut child: Child, log: &Path) -> String {
    let pid = child.id() as i32;
    // SAFETY-free: kill(2) through the shell-less libc call is not available without libc, so
    // use the kill utility.
    let ok = Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .status()
        .unwrap();
    assert!(ok.success());
    let deadline = Instant::now() + Duration::from_secs(15);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("node did not stop within 15 s of SIGTERM");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut text = String::new();
    std::fs::File::open(log)
        .unwrap()
        .read_to_string(&mut text)
        .unwrap();
    assert!(status.success(), "node exited with {status}; log:\n{text}");
    text
}

fn fail_with_log(child: &mut Child, log: &Path, what: &str) -> ! {
    let _ = child.kill();
    let _ = child.wait();
    let text = std::fs::read_to_string(log).unwrap_or_default();
    panic!("{what}; node log:\n{text}");
}

#[test]
fn remaps_and_params_file_in_a_private_namespace() {
    in_netns("inner_remaps_and_params_file", Duration::from_secs(120));
}

#[test]
#[ignore = "run inside a private network namespace by remaps_and_params_file_in_a_private_namespace"]
fn inner_remaps_and_params_file() {
    assert_private_netns();
    let dir = tempfile::tempdir().unwrap();
    let params = dir.path().join("params.yaml");
    std::fs::write(
        &params,
        format!(
            "/cam0/recon:\n  ros__parameters:\n    model:\n      weights: {}\n      config: tiny\n      input_width: 70\n    world_frame: recon_world\n/**:\n  ros__parameters:\n    window_size: 2\n",
            fixture().display()
        ),
    )
    .unwrap();
    let domain = 21;
    let (mut child, log) = spawn_node(
        domain,
        &[
            "-r",
            "__node:=recon",
            "-r",
            "__ns:=/cam0",
            "-r",
            "image:=/camera/image_raw",
            "-r",
            "camera_info:=/camera/camera_info",
            "-r",
            "~/points:=/cloud",
            "--params-file",
            params.to_str().unwrap(),
            "-p",
            "stride:=1",
        ],
        dir.path(),
    );
    let mut peer = Peer::new(domain, "tester");
    let img_pub = peer.publisher::<Image>("/camera/image_raw");
    let info_pub = peer.publisher::<CameraInfo>("/camera/camera_info");
    let cloud = peer.subscription::<PointCloud2>("/cloud");
    let default_points = peer.subscription::<PointCloud2>("/cam0/recon/points");
    let depth = peer.subscription::<Image>("/cam0/recon/depth");
    let tf = peer.subscription::<TFMessage>("/tf");
    let diag = peer.subscription::<DiagnosticArray>("/diagnostics");
    let (mut c, mut dp, mut d, mut t, mut g) = (vec![], vec![], vec![], vec![], vec![]);
    let start = Instant::now();
    let mut sec = 2000;
    while start.elapsed() < Duration::from_secs(60) {
        info_pub
            .publish(camera_info(140, 112, 100.0, sec, "cam0_optical"))
            .unwrap();
        img_pub
            .publish(image(140, 112, sec, "cam0_optical"))
            .unwrap();
        sec += 1;
        std::thread::sleep(Duration::from_millis(100));
        drain(&cloud, &mut c);
        drain(&default_points, &mut dp);
        drain(&depth, &mut d);
        drain(&tf, &mut t);
        drain(&diag, &mut g);
        if c.len() >= 2 && d.len() >= 2 && t.len() >= 2 && !g.is_empty() {
            break;
        }
    }
    if c.len() < 2 || d.len() < 2 || t.len() < 2 || g.is_empty() {
        fail_with_log(
            &mut child,
            &log,
            &format!(
                "outputs missing: cloud {} depth {} tf {} diag {}",
                c.len(),
                d.len(),
                t.len(),
                g.len()
            ),
        );
    }
    assert!(
        dp.is_empty(),
        "points were published on the default name too"
    );
    // 140x112 at width 70 is 70x56 (56 = 4 x 14).
    assert_eq!((c[0].width, c[0].height), (70, 56));
    assert_eq!(c[0].header.frame_id, "cam0_optical");
    assert_eq!(d[0].header.frame_id, "cam0_optical");
    assert_eq!(t[0].transforms[0].header.frame_id, "cam0_optical");
    assert_eq!(t[0].transforms[0].child_frame_id, "dept3r_odom");
    assert_eq!(g.last().unwrap().status[0].hardware_id, "/cam0/recon");
    let text = stop(child, &log);
    assert!(text.contains("node /cam0/recon"), "{text}");
    assert!(
        text.contains("stopped:"),
        "no clean-shutdown summary:\n{text}"
    );
}

#[test]
fn bad_input_is_counted_in_a_private_namespace() {
    in_netns("inner_bad_input", Duration::from_secs(120));
}

#[test]
#[ignore = "run inside a private network namespace by bad_input_is_counted_in_a_private_namespace"]
fn inner_bad_input() {
    assert_private_netns();
    let dir = tempfile::tempdir().unwrap();
    let domain = 31;
    let weights = format!("model.weights:={}", fixture().display());
    let (mut child, log) = spawn_node(
        domain,
        &[
            "-p",
            &weights,
            "-p",
            "model.config:=tiny",
            "-p",
            "model.input_width:=70",
            "-p",
            "window_size:=2",
        ],
        dir.path(),
    );
    let mut peer = Peer::new(domain, "tester");
    let img_pub = peer.publisher::<Image>("/image");
    let info_pub = peer.publisher::<CameraInfo>("/camera_info");
    let cloud = peer.subscription::<PointCloud2>("/dept3r/points");
    let diag = peer.subscription::<DiagnosticArray>("/diagnostics");
    let (mut c, mut g) = (vec![], vec![]);
    let pace = || std::thread::sleep(Duration::from_millis(60));

    // Wait until the node is matched: diagnostics arrive.
    let start = Instant::now();
    while g.is_empty() && start.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(100));
        drain(&diag, &mut g);
    }
    if g.is_empty() {
        fail_with_log(&mut child, &log, "no diagnostics from the node");
    }
    let mut sec = 3000;
    // Images before any CameraInfo (the CameraInfo "never comes" for these).
    for _ in 0..4 {
        img_pub.publish(image(140, 112, sec, "cam")).unwrap();
        sec += 1;
        pace();
    }
    let good = |sec: i32, w: u32, h: u32| {
        info_pub
            .publish(camera_info(w, h, 100.0, sec, "cam"))
            .unwrap();
        img_pub.publish(image(w, h, sec, "cam")).unwrap();
    };
    for _ in 0..4 {
        good(sec, 140, 112);
        sec += 1;
        pace();
    }
    for _ in 0..2 {
        let mut i = image(140, 112, sec, "cam");
        i.step = 100; // shorter than a row
        info_pub
            .publish(camera_info(140, 112, 100.0, sec, "cam"))
            .unwrap();
        img_pub.publish(i).unwrap();
        sec += 1;
        pace();
        let mut i = image(140, 112, sec, "cam");
        i.data.truncate(1000);
        img_pub.publish(i).unwrap();
        sec += 1;
        pace();
        let mut i = image(140, 112, sec, "cam");
        i.encoding = "bgra16".into();
        img_pub.publish(i).unwrap();
        sec += 1;
        pace();
        let mut i = image(0, 0, sec, "cam");
        i.data.clear();
        img_pub.publish(i).unwrap();
        sec += 1;
        pace();
        let mut k = camera_info(140, 112, 100.0, sec, "cam");
        k.k[0] = f64::NAN;
        info_pub.publish(k).unwrap();
        img_pub.publish(image(140, 112, sec, "cam")).unwrap();
        sec += 1;
        pace();
    }
    // Resolution change mid-stream, then it must keep producing at the new size.
    let deadline = Instant::now() + Duration::from_secs(40);
    let mut new_size = false;
    let mut last_diag: Option<DiagnosticArray> = None;
    while Instant::now() < deadline {
        good(sec, 210, 140);
        sec += 1;
        pace();
        drain(&cloud, &mut c);
        drain(&diag, &mut g);
        new_size |= c.iter().any(|p| p.width == 70 && p.height == 42);
        if let Some(d) = g.last() {
            let resets = diag_value(d, "window resets").unwrap_or_default();
            if new_size && resets != "0" && diag_value(d, "bad input: empty image").is_some() {
                last_diag = Some(d.clone());
                break;
            }
        }
    }
    let Some(d) = last_diag else {
        fail_with_log(
            &mut child,
            &log,
            &format!(
                "no output at the new size or incomplete diagnostics: {:?}",
                g.last()
            ),
        );
    };
    let v = |k: &str| diag_value(&d, k).unwrap_or_else(|| panic!("diagnostics lack {k:?}: {d:?}"));
    assert_eq!(v("bad input: image step too short"), "2");
    assert_eq!(v("bad input: image data too short"), "2");
    assert_eq!(v("bad input: unsupported image encoding"), "2");
    assert_eq!(v("bad input: empty image"), "2");
    assert_eq!(v("bad input: camera_info not finite"), "2");
    let unpaired: u64 = v("images without camera_info").parse().unwrap();
    assert!(unpaired >= 3, "{unpaired}");
    assert!(v("window resets").parse::<u64>().unwrap() >= 1);
    assert_eq!(d.status[0].level, DiagnosticStatus::WARN, "{d:?}");
    let text = stop(child, &log);
    for cause in [
        "bad input: image step too short",
        "bad input: image data too short",
        "bad input: unsupported image encoding",
        "bad input: empty image",
        "bad input: camera_info not finite",
        "no camera_info received",
    ] {
        assert_eq!(
            text.matches(cause).count(),
            1,
            "{cause:?} not logged exactly once:\n{text}"
        );
    }
    assert!(
        text.contains("empty image x2"),
        "shutdown summary lacks the counts:\n{text}"
    );
}
