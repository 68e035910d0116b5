//! Zero-copy transport benchmark: one-way latency from `send` to the moment a sibling process
//! holds the sample, and CPU time per sample on each side, for payloads of 64 KiB to 16 MiB, over
//! iceoryx2 with the crate's own publisher and WaitSet subscriber (`dept3r::ipc`).
//!
//! Run: `cargo bench --bench ipc` (add `-- --count N` / `--dds-count N` to change the samples
//! per size, `--no-dds` to skip the DDS half).
//!
//! Method: the publisher (this process) writes every float of the payload into the loaned sample
//! (as the pipeline does), stamps `publish_time_ns` (CLOCK_REALTIME) just before `send`, and
//! sends at 50 Hz. The subscriber is a child process (this binary re-executed) blocked in a
//! WaitSet; on wake-up it reads the header and the first and last float, and records
//! `now - publish_time_ns`. CPU time is CLOCK_PROCESS_CPUTIME_ID over the measured samples (the
//! publisher's includes writing the payload). The first samples of each size (segment growth,
//! page faults) are not measured.
//!
//! Then the same payloads over DDS (`ipc_dds`), inside a private network namespace, and the
//! ratio of the median latencies.

use dept3r::ipc::publisher::ChannelPublisher;
use dept3r::ipc::{self, DepthHeader, Event, OutputMeta, OutputSubscriber};
use std::io::{BufRead, BufReader};
use std::ops::ControlFlow;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[path = "ipc_dds/mod.rs"]
mod dds;

const WARMUP: usize = 10;
const SIZES: [usize; 6] = [
    64 << 10,
    256 << 10,
    1 << 20,
    4 << 20,
    5_685_568, // the motion field of a 518x392 VGGT input: 518*392*7 floats of 4 bytes
    16 << 20,
];

fn cpu_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: a valid clock id and a valid out pointer.
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

fn us(ns: u64) -> String {
    format!("{:.1} µs", ns as f64 / 1e3)
}

fn fmt_bytes(bytes: usize) -> String {
    if bytes >= 1 << 20 {
        format!("{:.1} MiB", bytes as f64 / (1 << 20) as f64)
    } else {
        format!("{} KiB", bytes >> 10)
    }
}

fn arg_value(args: &[String], name: &str, default: usize) -> usize {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|c| c.parse().ok())
        .unwrap_or(default)
}

/// A subscriber child's one-line report: `received p50 p99 max cpu_per_sample` in ns, then the
/// checksum that keeps the reads from being optimised away.
fn report(lat: &mut [u64], cpu_ns_total: u64, sink: impl std::fmt::Display) {
    let n = lat.len().max(1) as u64;
    println!(
        "{} {} {} {} {} {sink}",
        lat.len(),
        percentile(lat, 0.5),
        percentile(lat, 0.99),
        lat.iter().max().copied().unwrap_or(0),
        cpu_ns_total / n
    );
}

/// Reads a child's [`report`] (after it exits): the five numbers, and the raw line.
fn read_report(child: &mut std::process::Child) -> anyhow::Result<(Vec<u64>, String)> {
    let mut out = String::new();
    BufReader::new(child.stdout.take().expect("piped")).read_line(&mut out)?;
    let _ = child.wait();
    let v = out
        .split_whitespace()
        .take(5)
        .map(|x| x.parse().unwrap_or(0))
        .collect();
    Ok((v, out))
}

fn percentile(v: &mut [u64], p: f64) -> u64 {
    v.sort_unstable();
    if v.is_empty() {
        return 0;
    }
    v[((v.len() as f64 * p).ceil() as usize).clamp(1, v.len()) - 1]
}

/// Child: receive `count` samples on `service`, print `p50 p99 max cpu_per_sample` in ns.
fn subscriber(service: &str, count: usize) -> anyhow::Result<()> {
    let mut sub = OutputSubscriber::<DepthHeader>::open(service, Duration::from_secs(3))?;
    eprintln!("ready");
    let mut lat = Vec::with_capacity(count);
    let mut seen = 0usize;
    let mut cpu0 = 0;
    let mut sink = 0f32;
    sub.run(|e| match e {
        Event::Sample(s) => {
            let now = ipc::now_ns();
            let p = s.payload();
            sink += p[0] + p[p.len() - 1];
            if seen == WARMUP {
                cpu0 = cpu_ns();
            }
            if seen >= WARMUP {
                lat.push(now.saturating_sub(s.meta().publish_time_ns));
            }
            seen += 1;
            if seen >= count + WARMUP {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        }
        Event::Silent(_) => ControlFlow::Break(()),
        _ => ControlFlow::Continue(()),
    })?;
    let cpu = cpu_ns() - cpu0;
    report(&mut lat, cpu, sink);
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    match args.get(1).map(String::as_str) {
        Some("--sub") => return subscriber(&args[2], args[3].parse()?),
        Some("--dds-inner") => return dds::inner(args[2].parse()?),
        Some("--dds-sub") => return dds::subscriber(args[2].parse()?),
        _ => {}
    }
    let count = arg_value(&args, "--count", 100);
    let dds_count = arg_value(&args, "--dds-count", 30);
    let node = ipc::create_node("dept3r_bench_pub")?;
    let mut iox_p50 = Vec::new();
    println!("iceoryx2 one-way latency, {count} samples per size at 50 Hz, sibling process");
    println!("| payload | p50 latency | p99 latency | max | publisher CPU/sample (incl. writing) | subscriber CPU/sample |");
    println!("|---|---|---|---|---|---|");
    for (k, &bytes) in SIZES.iter().enumerate() {
        let floats = bytes / 4;
        let service = format!("bench{}_{k}/bench/depth", std::process::id());
        let mut publisher = ChannelPublisher::<DepthHeader>::new(&node, &service)?;
        let mut child = Command::new(std::env::current_exe()?)
            .args(["--sub", &service, &count.to_string()])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()?;
        let mut err = BufReader::new(child.stderr.take().expect("piped"));
        let mut line = String::new();
        err.read_line(&mut line)?;
        anyhow::ensure!(line.starts_with("ready"), "subscriber failed: {line}");
        let meta = OutputMeta {
            width: floats as u32,
            height: 1,
            floats_per_point: 1,
            ..OutputMeta::default()
        };
        let period = Duration::from_millis(20);
        let mut pub_cpu = 0u64;
        let deadline = Instant::now() + Duration::from_secs(60);
        for i in 0..count + WARMUP {
            let t = Instant::now();
            let c0 = cpu_ns();
            publisher.send_from_fn(floats, meta, |j| (i + j) as f32)?;
            if i >= WARMUP {
                pub_cpu += cpu_ns() - c0;
            }
            anyhow::ensure!(
                Instant::now() < deadline,
                "benchmark ran over its time bound"
            );
            std::thread::sleep(period.saturating_sub(t.elapsed()));
        }
        let (v, out) = read_report(&mut child)?;
        anyhow::ensure!(v.len() == 5 && v[0] > 0, "subscriber reported {out:?}");
        println!(
            "| {} | {} | {} | {} | {} | {} |",
            fmt_bytes(bytes),
            us(v[1]),
            us(v[2]),
            us(v[3]),
            us(pub_cpu / count as u64),
            us(v[4])
        );
        iox_p50.push((bytes, v[1]));
    }
    if args.iter().any(|a| a == "--no-dds") {
        return Ok(());
    }
    println!();
    let Some(dds_p50) = dds::run_in_netns(dds_count)? else {
        return Ok(());
    };
    println!();
    for ((bytes, iox), (_, dds)) in iox_p50.iter().zip(&dds_p50) {
        match dds {
            Some(d) => println!(
                "{}: DDS p50 / iceoryx2 p50 = {:.0}x",
                fmt_bytes(*bytes),
                *d as f64 / (*iox).max(1) as f64
            ),
            None => println!("{}: nothing arrived over DDS", fmt_bytes(*bytes)),
        }
    }
    Ok(())
}
