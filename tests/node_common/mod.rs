//! Shared by the node tests: run a test body inside a private network namespace, and small
//! DDS helpers. DDS traffic never leaves that namespace: the outer test re-executes this test
//! binary under `unshare -n` with only `lo` up, and the inner test refuses to run unless it
//! sees exactly that.
#![allow(dead_code)]

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Runs the `#[ignore]`d test `inner` of this test binary inside a fresh network namespace
/// (`unshare -n`, loopback only, multicast on lo routed locally), failing if it fails or
/// outlives `limit`.
pub fn in_netns(inner: &str, limit: Duration) {
    let exe = std::env::current_exe().expect("current test binary");
    let script = "ip link set lo up && ip link set lo multicast on && \
                  ip route add 224.0.0.0/4 dev lo && \
                  exec \"$0\" --exact \"$1\" --ignored --nocapture --test-threads=1";
    let mut child = Command::new("unshare")
        .args(["-n", "sh", "-c", script])
        .arg(&exe)
        .arg(inner)
        .env("DEPT3R_TEST_NETNS", "1")
        .stdin(Stdio::null())
        .spawn()
        .expect("unshare (util-linux) must be installed and the tests run as root");
    let deadline = Instant::now() + limit;
    loop {
        if let Some(status) = child.try_wait().expect("wait for the namespaced test") {
            assert!(
                status.success(),
                "{inner} failed inside the namespace: {status}"
            );
            return;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{inner} ran past {limit:?} inside the namespace");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Panics unless this process is in a namespace whose only interface is `lo`.
pub fn assert_private_netns() {
    assert_eq!(
        std::env::var("DEPT3R_TEST_NETNS").as_deref(),
        Ok("1"),
        "this test talks DDS and must be started through in_netns"
    );
    let dev = std::fs::read_to_string("/proc/self/net/dev").expect("/proc/self/net/dev");
    let ifaces: Vec<&str> = dev
        .lines()
        .skip(2)
        .filter_map(|l| l.split(':').next())
        .map(str::trim)
        .collect();
    assert_eq!(ifaces, ["lo"], "not a private loopback-only namespace");
}

/// A solid-colour rgb8 image with a gradient, `w`x`h`, stamped `sec`.
pub fn image(w: u32, h: u32, sec: i32, frame: &str) -> dept3r::msgs::sensor::Image {
    let mut data = Vec::with_capacity((w * h * 3) as usize);
    for y in 0..h {
        for x in 0..w {
            data.extend_from_slice(&[(x * 255 / w.max(1)) as u8, (y * 255 / h.max(1)) as u8, 90]);
        }
    }
    dept3r::msgs::sensor::Image {
        header: header(sec, frame),
        height: h,
        width: w,
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step: w * 3,
        data,
    }
}

pub fn header(sec: i32, frame: &str) -> dept3r::msgs::Header {
    dept3r::msgs::Header {
        stamp: dept3r::msgs::Time { sec, nanosec: 500 },
        frame_id: frame.into(),
    }
}

/// Pinhole CameraInfo for `w`x`h` with focal length `f`, stamped `sec`.
pub fn camera_info(
    w: u32,
    h: u32,
    f: f64,
    sec: i32,
    frame: &str,
) -> dept3r::msgs::sensor::CameraInfo {
    dept3r::msgs::sensor::CameraInfo::centred(header(sec, frame), w, h, f)
}

/// A peer participant with a node for publishing and subscribing in tests.
pub struct Peer {
    pub node: ros2_client::Node,
    _context: ros2_client::Context,
}

impl Peer {
    pub fn new(domain: u16, name: &str) -> Self {
        let context = dept3r::ros::dds::DdsEnv::localhost(domain)
            .context()
            .expect("test context");
        let node = context
            .new_node(
                ros2_client::NodeName::new("/", name).unwrap(),
                ros2_client::NodeOptions::new().enable_rosout(false),
            )
            .expect("test node");
        Peer {
            node,
            _context: context,
        }
    }

    pub fn publisher<M: dept3r::msgs::RosMessage>(
        &mut self,
        topic: &str,
    ) -> ros2_client::Publisher<M> {
        let qos = dept3r::ros::node::reliable_qos(10);
        let t = self
            .node
            .create_topic(
                &dept3r::ros::names::to_client_name(topic).unwrap(),
                dept3r::ros::node::type_name::<M>(),
                &qos,
            )
            .unwrap();
        self.node.create_publisher(&t, Some(qos)).unwrap()
    }

    /// A reliable subscription, as RViz's displays make by default: it matches only a reliable
    /// writer.
    pub fn reliable_subscription<M: dept3r::msgs::RosMessage + 'static>(
        &mut self,
        topic: &str,
    ) -> ros2_client::Subscription<M> {
        self.subscription_with(topic, dept3r::ros::node::reliable_qos(10))
    }

    /// A best-effort subscription (matches both kinds of writer).
    pub fn subscription<M: dept3r::msgs::RosMessage + 'static>(
        &mut self,
        topic: &str,
    ) -> ros2_client::Subscription<M> {
        self.subscription_with(topic, dept3r::ros::node::sensor_qos())
    }

    fn subscription_with<M: dept3r::msgs::RosMessage + 'static>(
        &mut self,
        topic: &str,
        qos: ros2_client::QosProfile,
    ) -> ros2_client::Subscription<M> {
        let t = self
            .node
            .create_topic(
                &dept3r::ros::names::to_client_name(topic).unwrap(),
                dept3r::ros::node::type_name::<M>(),
                &qos,
            )
            .unwrap();
        self.node.create_subscription(&t, Some(qos)).unwrap()
    }
}

/// Takes everything waiting on `sub` into `into`.
pub fn drain<M: 'static + serde::de::DeserializeOwned>(
    sub: &ros2_client::Subscription<M>,
    into: &mut Vec<M>,
) {
    while let Ok(Some((m, _))) = sub.take() {
        into.push(m);
    }
}

/// Diagnostics value by key.
pub fn diag_value(d: &dept3r::msgs::diagnostic::DiagnosticArray, key: &str) -> Option<String> {
    d.status
        .iter()
        .flat_map(|s| s.values.iter())
        .find(|v| v.key == key)
        .map(|v| v.value.clone())
}

/// Starts `dept3r_node` on the tiny fixture network (`model.config:=tiny`) on DDS `domain`,
/// discovering on localhost only, with `ros_args` after its own (`-p`, `name:=value`, ...);
/// stdin and stdout closed, stderr to `log`.
pub fn spawn_tiny_node(domain: u16, ros_args: &[&str], log: &Path) -> Child {
    let weights = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/vggt_tiny_a/weights.safetensors");
    Command::new(env!("CARGO_BIN_EXE_dept3r_node"))
        .args(["--ros-args", "-p"])
        .arg(format!("model.weights:={}", weights.display()))
        .args(["-p", "model.config:=tiny"])
        .args(ros_args)
        .env("ROS_DOMAIN_ID", domain.to_string())
        .env("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(log).unwrap())
        .spawn()
        .unwrap()
}

/// Whether `python3` can import cyclonedds (PyPI, `tests/requirements.txt`).
pub fn has_cyclonedds() -> bool {
    Command::new("python3")
        .args(["-c", "import cyclonedds"])
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// Fails unless `python3` can import cyclonedds.
pub fn require_cyclonedds() {
    assert!(
        has_cyclonedds(),
        "python3 with cyclonedds is required (pip install -r tests/requirements.txt)"
    );
}

/// Starts the Python DDS peer `tests/python/<script>` with `args`, its stdout and stderr piped
/// for [`finish_peer`].
pub fn spawn_peer(script: &str, args: &[&str]) -> Child {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    Command::new("python3")
        .arg(root.join("tests/python").join(script))
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// `key: value kB` of /proc/PID/status, in kB.
pub fn proc_status_kb(pid: u32, key: &str) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = s.lines().find(|l| l.starts_with(key))?;
    line[key.len()..]
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()
}

/// A node run against one Python peer, once both are done.
pub struct PeerRun {
    /// The JSON report the peer printed as its last stdout line.
    pub report: serde_json::Value,
    /// Whether the node was still running when the peer finished.
    pub alive: bool,
    /// The node's peak resident memory (VmHWM) at that moment.
    pub hwm_kb: Option<u64>,
    /// The node's stderr.
    pub node_log: String,
    /// The node's exit status after SIGTERM.
    pub status: std::process::ExitStatus,
}

/// Waits for `peer`, stops `node` with SIGTERM and collects both; panics (with the node's log)
/// if the peer failed or printed no JSON report.
pub fn finish_peer(mut node: Child, peer: Child, log: &Path) -> PeerRun {
    let pid = node.id();
    let out = peer.wait_with_output().unwrap();
    let alive = node.try_wait().unwrap().is_none();
    let hwm_kb = proc_status_kb(pid, "VmHWM:");
    let rss_kb = proc_status_kb(pid, "VmRSS:");
    let _ = Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .status();
    let status = node.wait().unwrap();
    let node_log = std::fs::read_to_string(log).unwrap_or_default();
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
    eprintln!(
        "node VmHWM {hwm_kb:?} kB, VmRSS {rss_kb:?} kB; peer report:\n{}",
        serde_json::to_string_pretty(&report).unwrap()
    );
    PeerRun {
        report,
        alive,
        hwm_kb,
        node_log,
        status,
    }
}
