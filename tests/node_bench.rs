//! Issue 5 benchmark (ignored by default; it runs for minutes): the node's own cost at 640x480
//! and 30 Hz with the tiny network. `dept3r_node` runs as a process in a private network
//! namespace; a publisher streams rgb8 Image + CameraInfo at 30 Hz; the figures come from the
//! node's /diagnostics (per-window overhead = everything but the model forward: CDR decode,
//! image decode, pairing, preprocessing, output assembly, serialisation and publishing;
//! end-to-end = publish time minus image stamp) and from /proc/<pid>/status (resident memory).
//!
//! cargo test --test node_bench -- --ignored --nocapture --exact node_overhead_benchmark
//! (DEPT3R_BENCH_SECONDS=120 by default; DEPT3R_BENCH_WINDOW / _STRIDE / _WIDTH to vary.)
#![cfg(feature = "ros")]

#[path = "node_common/mod.rs"]
mod common;

use common::*;
use dept3r::msgs::diagnostic::DiagnosticArray;
use dept3r::msgs::sensor::{CameraInfo, Image};
use std::process::Command;
use std::time::{Duration, Instant};

fn env_or(k: &str, d: u64) -> u64 {
    std::env::var(k)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(d)
}

fn rss_kib(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
}

#[test]
#[ignore = "benchmark: minutes long; run explicitly with --ignored"]
fn node_overhead_benchmark() {
    let secs = env_or("DEPT3R_BENCH_SECONDS", 120);
    in_netns(
        "inner_node_overhead_benchmark",
        Duration::from_secs(secs + 120),
    );
}

#[test]
#[ignore = "run inside a private network namespace by node_overhead_benchmark"]
fn inner_node_overhead_benchmark() {
    assert_private_netns();
    let secs = env_or("DEPT3R_BENCH_SECONDS", 120);
    let window = env_or("DEPT3R_BENCH_WINDOW", 8);
    let stride = env_or("DEPT3R_BENCH_STRIDE", 1);
    let width = env_or("DEPT3R_BENCH_WIDTH", 70);
    let domain = 51;
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("node.log");
    let (width_param, window_param, stride_param) = (
        format!("model.input_width:={width}"),
        format!("window_size:={window}"),
        format!("stride:={stride}"),
    );
    let mut node = spawn_tiny_node(
        domain,
        &[
            "-p",
            &width_param,
            "-p",
            &window_param,
            "-p",
            &stride_param,
            "--log-level",
            "warn",
        ],
        &log,
    );
    let pid = node.id();
    let mut peer = Peer::new(domain, "bench");
    let img_pub = peer.publisher::<Image>("/image");
    let info_pub = peer.publisher::<CameraInfo>("/camera_info");
    let diag = peer.subscription::<DiagnosticArray>("/diagnostics");
    let mut diags = Vec::new();
    let base = image(640, 480, 0, "cam");
    let period = Duration::from_nanos(1_000_000_000 / 30);
    let start = Instant::now();
    let mut next = start;
    let mut rss = Vec::new();
    let mut next_rss = start;
    let mut sent = 0u64;
    let epoch = || {
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_nanos() as i64
    };
    while start.elapsed() < Duration::from_secs(secs) {
        let stamp = dept3r::msgs::Time::from_nanos(epoch());
        let mut info = camera_info(640, 480, 500.0, 0, "cam");
        info.header.stamp = stamp;
        let mut img = base.clone();
        img.header.stamp = stamp;
        info_pub.publish(info).unwrap();
        img_pub.publish(img).unwrap();
        sent += 1;
        drain(&diag, &mut diags);
        if Instant::now() >= next_rss {
            if let Some(r) = rss_kib(pid) {
                rss.push((start.elapsed().as_secs_f64(), r));
            }
            next_rss += Duration::from_secs(5);
        }
        next += period;
        if let Some(d) = next.checked_duration_since(Instant::now()) {
            std::thread::sleep(d);
        }
    }
    // Rates from the last report while streaming; totals from the last one after it.
    let streaming = diags.last().cloned();
    std::thread::sleep(Duration::from_millis(1500));
    drain(&diag, &mut diags);
    let _ = Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .status();
    let status = node.wait().unwrap();
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(status.success(), "node exit {status}\n{text}");
    let d = diags.last().expect("no diagnostics received");
    let v = |k: &str| diag_value(d, k).unwrap_or_default();
    // Memory: compare the mean of the second half against the first sample after warm-up (20 s).
    let warm: Vec<u64> = rss
        .iter()
        .filter(|(t, _)| *t >= 20.0)
        .map(|(_, r)| *r)
        .collect();
    let (first, last, max) = (
        warm.first().copied().unwrap_or(0),
        warm.last().copied().unwrap_or(0),
        warm.iter().copied().max().unwrap_or(0),
    );
    println!(
        "BENCH dept3r_node 640x480 rgb8 @30 Hz, tiny model input width {width}, window {window} \
         stride {stride}, {secs} s: sent {sent} frames; node saw {} images, {} windows; queue \
         drops {}; input {} Hz, output {} Hz",
        v("images received"),
        v("windows published"),
        v("queue drops"),
        streaming
            .as_ref()
            .and_then(|d| diag_value(d, "input rate (Hz)"))
            .unwrap_or_default(),
        streaming
            .as_ref()
            .and_then(|d| diag_value(d, "output rate (Hz)"))
            .unwrap_or_default()
    );
    println!(
        "BENCH overhead per window p50 {} ms p95 {} ms; inference p50 {} ms p95 {} ms; \
         end-to-end p50 {} ms p95 {} ms",
        v("node overhead per window p50 (ms)"),
        v("node overhead per window p95 (ms)"),
        v("inference latency p50 (ms)"),
        v("inference latency p95 (ms)"),
        v("end-to-end latency p50 (ms)"),
        v("end-to-end latency p95 (ms)")
    );
    println!(
        "BENCH per image: CDR take + decode p50 {} ms; preprocessing p50 {} ms",
        v("image decode p50 (ms)"),
        v("frame preprocessing p50 (ms)")
    );
    println!(
        "BENCH RSS after 20 s: first {first} KiB, last {last} KiB, max {max} KiB; samples {rss:?}"
    );
    let windows: u64 = v("windows published").parse().unwrap_or(0);
    assert!(windows > 0, "no windows: {d:?}\n{text}");
    // The goal (under 10 ms per window) is reported, not asserted: the figure depends on the
    // machine and its load, and this run is for measuring.
    let p50: f64 = v("node overhead per window p50 (ms)")
        .parse()
        .unwrap_or(f64::MAX);
    println!(
        "BENCH goal overhead < 10 ms per window: {}",
        if p50 < 10.0 { "met" } else { "NOT met" }
    );
    // Growth allowance: 5% or 8 MiB, whichever is larger.
    assert!(
        last <= first + (first / 20).max(8 * 1024),
        "resident memory grew from {first} to {last} KiB"
    );
}
