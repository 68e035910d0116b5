//! The DDS half of the transport benchmark: the same payloads as a `sensor_msgs/PointCloud2`
//! (what the node publishes on `~/points`) from a ros2-client publisher to a subscriber in a
//! sibling process, with the node's large-output QoS (best effort by default).
//!
//! DDS traffic must never leave the machine's loopback, so this part only runs inside a
//! private network namespace: [`run_in_netns`] re-executes the bench binary under
//! `unshare -n` with only `lo` up, and [`inner`] refuses to run unless it sees exactly that.
//! Participants are restricted to 127.0.0.1 (`DdsEnv::localhost`).
//!
//! Latency: the publisher stamps the header with CLOCK_REALTIME just before `publish`; the
//! subscriber (waiting on the subscription with mio) takes the sample, deserialises it and
//! records `now - stamp`. CPU per sample is CLOCK_PROCESS_CPUTIME_ID of the whole process over
//! the measured part, divided by the samples (rustdds does its work in its own threads, so
//! timing the `publish` call alone would miss it); the publisher's includes building the
//! message. Best effort may lose samples; the table gives how many arrived.

use super::{cpu_ns, fmt_bytes, read_report, report, us, SIZES, WARMUP};
use dept3r::msgs::sensor::{PointCloud2, PointField};
use dept3r::msgs::{Header, Time};
use ros2_client::dds::rustdds::mio1;
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const DOMAIN: u16 = 57;
const TOPIC: &str = "/dept3r_bench/points";
/// Publishing rate: 10 Hz, the rate the spec measured multi-MB clouds at.
const PERIOD: Duration = Duration::from_millis(100);
/// Bound per payload size (publisher and subscriber).
const SIZE_LIMIT: Duration = Duration::from_secs(40);

fn context(name: &str) -> anyhow::Result<(ros2_client::Context, ros2_client::Node)> {
    let context = dept3r::ros::dds::DdsEnv::localhost(DOMAIN).context()?;
    let node = context.new_node(
        ros2_client::NodeName::new("/", name)?,
        ros2_client::NodeOptions::new().enable_rosout(false),
    )?;
    Ok((context, node))
}

fn topic(
    node: &mut ros2_client::Node,
) -> anyhow::Result<(ros2_client::dds::rustdds::Topic, ros2_client::QosProfile)> {
    let settings = dept3r::ros::params::Settings::from_values(&BTreeMap::new());
    let qos = dept3r::ros::node::large_qos(&settings);
    let t = node.create_topic(
        &dept3r::ros::names::to_client_name(TOPIC)?,
        dept3r::ros::node::type_name::<PointCloud2>(),
        &qos,
    )?;
    Ok((t, qos))
}

/// Payload bytes and the median latency in ns (`None`: nothing arrived).
pub type MedianLatency = (usize, Option<u64>);

/// Re-executes this binary inside a fresh loopback-only network namespace to run [`inner`].
/// Passes its table through and returns the median latency (ns) per payload size, `None` for
/// a size where nothing arrived; `Ok(None)` (having said why) where namespaces are unavailable.
pub fn run_in_netns(count: usize) -> anyhow::Result<Option<Vec<MedianLatency>>> {
    let script = "ip link set lo up && ip link set lo multicast on && \
                  ip route add 224.0.0.0/4 dev lo && exec \"$0\" --dds-inner \"$1\"";
    let child = Command::new("unshare")
        .args(["-n", "sh", "-c", script])
        .arg(std::env::current_exe()?)
        .arg(count.to_string())
        .env("DEPT3R_BENCH_NETNS", "1")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .spawn();
    let mut child = match child {
        Ok(c) => c,
        Err(e) => {
            println!(
                "DDS part skipped: cannot run `unshare -n` ({e}); it needs util-linux and root"
            );
            return Ok(None);
        }
    };
    let mut p50 = Vec::new();
    for line in BufReader::new(child.stdout.take().expect("piped")).lines() {
        let line = line?;
        // `P50 <bytes> <ns or ->` lines are for us; the rest is the table.
        match line.strip_prefix("P50 ") {
            Some(rest) => {
                let mut it = rest.split_whitespace();
                let bytes = it.next().and_then(|b| b.parse().ok()).unwrap_or(0);
                p50.push((bytes, it.next().and_then(|n| n.parse().ok())));
            }
            None => println!("{line}"),
        }
    }
    let status = child.wait()?;
    anyhow::ensure!(
        status.success(),
        "the DDS benchmark failed inside its network namespace: {status}"
    );
    Ok(Some(p50))
}

fn assert_private_netns() -> anyhow::Result<()> {
    anyhow::ensure!(
        std::env::var("DEPT3R_BENCH_NETNS").as_deref() == Ok("1"),
        "the DDS benchmark must be started through run_in_netns"
    );
    let dev = std::fs::read_to_string("/proc/self/net/dev")?;
    let ifaces: Vec<&str> = dev
        .lines()
        .skip(2)
        .filter_map(|l| l.split(':').next())
        .map(str::trim)
        .collect();
    anyhow::ensure!(
        ifaces == ["lo"],
        "not a private loopback-only namespace: {ifaces:?}"
    );
    Ok(())
}

fn cloud(bytes: usize, seq: usize) -> PointCloud2 {
    // 20-byte points (x y z rgb confidence) as the node's ~/points; the payload rounded to them.
    let width = (bytes / 20).max(1);
    let mut data = vec![0u8; width * 20];
    for (i, c) in data.chunks_exact_mut(4).enumerate() {
        c.copy_from_slice(&((seq + i) as f32).to_le_bytes());
    }
    let fields = ["x", "y", "z", "rgb", "confidence"]
        .iter()
        .enumerate()
        .map(|(i, n)| PointField::f32(n, 4 * i as u32))
        .collect();
    PointCloud2 {
        header: Header::default(),
        height: 1,
        width: width as u32,
        fields,
        is_bigendian: false,
        point_step: 20,
        row_step: 20 * width as u32,
        data,
        is_dense: false,
    }
}

fn now_stamp() -> Time {
    let ns = dept3r::ipc::now_ns();
    Time {
        sec: (ns / 1_000_000_000) as i32,
        nanosec: (ns % 1_000_000_000) as u32,
    }
}

/// Inside the namespace: one table row per payload size.
pub fn inner(count: usize) -> anyhow::Result<()> {
    assert_private_netns()?;
    let (_context, mut node) = context("dept3r_bench_dds_pub")?;
    let (t, qos) = topic(&mut node)?;
    let publisher = node.create_publisher::<PointCloud2>(&t, Some(qos))?;
    println!(
        "DDS (ros2-client + rustdds) one-way latency, PointCloud2, best effort, {count} samples \
         per size at 10 Hz, sibling process, loopback in a private network namespace"
    );
    println!("| payload | received | p50 latency | p99 latency | max | publisher CPU/sample | subscriber CPU/sample |");
    println!("|---|---|---|---|---|---|---|");
    for &bytes in SIZES.iter() {
        let mut child = Command::new(std::env::current_exe()?)
            .args(["--dds-sub", &count.to_string()])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()?;
        let mut err = BufReader::new(child.stderr.take().expect("piped"));
        let mut line = String::new();
        err.read_line(&mut line)?;
        anyhow::ensure!(line.starts_with("ready"), "DDS subscriber failed: {line}");
        // Discovery: give the participants a moment before the first sample.
        std::thread::sleep(Duration::from_secs(2));
        let start = Instant::now();
        let cpu0 = cpu_ns();
        let mut sent = 0usize;
        // Sends until the subscriber has what it needs (it exits), bounded in time and count.
        while child.try_wait()?.is_none()
            && start.elapsed() < SIZE_LIMIT
            && sent < 4 * (count + WARMUP)
        {
            let t = Instant::now();
            let mut msg = cloud(bytes, sent);
            msg.header.frame_id = sent.to_string();
            msg.header.stamp = now_stamp();
            if let Err(e) = publisher.publish(msg) {
                eprintln!("publish {sent}: {e:?}");
            }
            sent += 1;
            std::thread::sleep(PERIOD.saturating_sub(t.elapsed()));
        }
        let pub_cpu = (cpu_ns() - cpu0) / sent.max(1) as u64;
        if child.try_wait()?.is_none() {
            let _ = child.kill();
        }
        let (v, _) = read_report(&mut child)?;
        if v.len() < 5 || v[0] == 0 {
            println!(
                "| {} | 0 of {sent} | - | - | - | {} | - |",
                fmt_bytes(bytes),
                us(pub_cpu)
            );
            println!("P50 {bytes} -");
            continue;
        }
        println!(
            "| {} | {} of {} measured | {} | {} | {} | {} | {} |",
            fmt_bytes(bytes),
            v[0],
            count,
            us(v[1]),
            us(v[2]),
            us(v[3]),
            us(pub_cpu),
            us(v[4])
        );
        println!("P50 {bytes} {}", v[1]);
    }
    Ok(())
}

/// Child: receive up to `count` samples after the warm-up (or until the time bound) and print
/// `received p50 p99 max cpu_per_sample` in ns.
pub fn subscriber(count: usize) -> anyhow::Result<()> {
    assert_private_netns()?;
    let (_context, mut node) = context("dept3r_bench_dds_sub")?;
    let (t, qos) = topic(&mut node)?;
    let mut sub = node.create_subscription::<PointCloud2>(&t, Some(qos))?;
    let mut poll = mio1::Poll::new()?;
    let mut events = mio1::Events::with_capacity(4);
    poll.registry()
        .register(&mut sub, mio1::Token(0), mio1::Interest::READABLE)?;
    eprintln!("ready");
    let deadline = Instant::now() + SIZE_LIMIT;
    let mut lat = Vec::with_capacity(count);
    let mut seen = 0usize;
    let mut cpu0 = 0;
    let mut sink = 0u64;
    while lat.len() < count && Instant::now() < deadline {
        poll.poll(&mut events, Some(Duration::from_millis(100)))?;
        while let Ok(Some((msg, _))) = sub.take() {
            let now = dept3r::ipc::now_ns();
            let stamp =
                msg.header.stamp.sec as u64 * 1_000_000_000 + msg.header.stamp.nanosec as u64;
            sink += msg.data.len() as u64 + msg.data[msg.data.len() - 1] as u64;
            if seen == WARMUP {
                cpu0 = cpu_ns();
            }
            if seen >= WARMUP && lat.len() < count {
                lat.push(now.saturating_sub(stamp));
            }
            seen += 1;
        }
    }
    let cpu = cpu_ns().saturating_sub(cpu0);
    report(&mut lat, cpu, sink);
    Ok(())
}
