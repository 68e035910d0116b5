//! Zero-copy outputs over iceoryx2: sibling processes (the `dept3r listen` binary, Python with
//! numpy, a re-executed helper publisher) get exactly what the pipeline produced, and the fault
//! cases (killed consumer, killed publisher, stale resources, mismatched types) behave.
//!
//! Every test uses its own service prefix; every child process is bounded in time.
#![cfg(feature = "ipc")]

#[path = "support/ipc.rs"]
mod support;

use dept3r::ipc::publisher::{tracks_layout, write_tracks, ChannelPublisher};
use dept3r::ipc::{
    self, DepthHeader, Event, OutputHeader, OutputMeta, OutputPublisher, OutputSubscriber,
    PointsHeader,
};
use dept3r::pipeline::Outputs;
use iceoryx2::prelude::ZeroCopySend;
use std::process::Command;
use std::time::{Duration, Instant};
use support::*;

const T: Duration = Duration::from_secs(20);

/// Digests the sibling must print for each output of a run.
fn expected(o: &Outputs) -> [(&'static str, u64, usize); 4] {
    let tracks = o
        .tracks
        .as_ref()
        .expect("the engine builds every output by default");
    let (len, per) = tracks_layout(tracks);
    let mut tr = vec![std::mem::MaybeUninit::<f32>::uninit(); len];
    write_tracks(tracks, per, &mut tr).unwrap();
    let tr: Vec<f32> = tr
        .into_iter()
        // SAFETY: write_tracks returned Ok, which means it wrote every one of the `len` floats.
        .map(|v| unsafe { v.assume_init() })
        .collect();
    let nan = |d: &[u8]| floats(d).iter().filter(|v| v.is_nan()).count();
    let m = o.motion.as_ref().expect("the plane model has motion");
    let (cloud, depth) = (o.cloud.as_ref().unwrap(), o.depth.as_ref().unwrap());
    [
        ("points", ipc::bytes_digest(&cloud.data), nan(&cloud.data)),
        ("motion", ipc::bytes_digest(&m.data), nan(&m.data)),
        ("depth", ipc::bytes_digest(&depth.data), nan(&depth.data)),
        (
            "tracks",
            ipc::payload_digest(&tr),
            tr.iter().filter(|v| v.is_nan()).count(),
        ),
    ]
}

#[test]
fn rust_sibling_gets_exactly_what_the_pipeline_produced() {
    let prefix = unique_prefix("sib");
    let outs = pipeline_outputs(3);
    let mut publisher = OutputPublisher::new(&prefix, "/cam_node").unwrap();
    let listeners: Vec<(&str, Proc)> = ipc::OUTPUTS
        .iter()
        .map(|o| (*o, listen(&prefix, "cam_node", o, 3)))
        .collect();
    for (_, l) in &listeners {
        l.wait_stderr("listening on", T);
    }
    // In lockstep (publish, then every sibling prints), so a slow sibling loses nothing to the
    // latest-wins QoS.
    let mut lines: Vec<Vec<String>> = vec![Vec::new(); listeners.len()];
    for o in &outs {
        let r = publisher.publish(o).unwrap();
        assert_eq!((r.points, r.motion, r.depth, r.tracks), (1, Some(1), 1, 1));
        for ((output, l), got) in listeners.iter().zip(&mut lines) {
            got.push(
                l.line(T)
                    .unwrap_or_else(|| panic!("{output}: no line\n{}", l.stderr_text())),
            );
        }
    }
    for ((output, mut l), lines) in listeners.into_iter().zip(lines) {
        assert!(l.wait_exit(T).success(), "{output}: {}", l.stderr_text());
        for (k, (line, o)) in lines.iter().zip(&outs).enumerate() {
            let (name, digest, nan) = expected(o).into_iter().find(|e| e.0 == output).unwrap();
            assert_eq!(name, output);
            assert_eq!(field(line, "seq"), k.to_string(), "{line}");
            assert_eq!(field(line, "window"), o.window_index.to_string());
            assert_eq!(
                field(line, "digest"),
                format!("{digest:016x}"),
                "{output}: {line}"
            );
            assert_eq!(field(line, "nan"), nan.to_string(), "{output}: {line}");
            assert_eq!(field(line, "frame_id"), "cam_optical");
            let size = field(line, "size");
            match output {
                "points" => assert_eq!(size, "28x14x5"),
                "motion" => assert_eq!(size, "28x14x7"),
                "depth" => assert_eq!(size, "28x14x1"),
                _ => assert_eq!(
                    size,
                    format!(
                        "{}x1x{}",
                        o.tracks.as_ref().unwrap().tracks.len(),
                        3 + 4 * 2
                    )
                ),
            }
        }
    }
}

#[test]
fn python_sibling_reads_points_as_numpy() {
    let prefix = unique_prefix("py");
    let outs = pipeline_outputs(3);
    let mut publisher = OutputPublisher::new(&prefix, "pynode").unwrap();
    let svc = publisher.service("points");
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python/ipc_consumer.py");
    let mut py = Proc::spawn(Command::new("python3").args([
        script,
        "--service",
        &svc,
        "--count",
        "3",
        "--timeout",
        "20",
    ]));
    // Exit status 3 = iceoryx2/numpy missing: fail with the install hint, never skip.
    let end = Instant::now() + T;
    loop {
        if let Ok(l) = py.stderr.recv_timeout(Duration::from_millis(100)) {
            if l.starts_with("ready") {
                break;
            }
        }
        if let Ok(Some(s)) = py.child.try_wait() {
            panic!(
                "python consumer exited ({s}) before subscribing: {}\nrun `pip install -r tests/requirements.txt`",
                py.stderr_text()
            );
        }
        assert!(Instant::now() < end, "python consumer not ready");
    }
    for (k, o) in outs.iter().enumerate() {
        publisher.publish(o).unwrap();
        let line = py
            .line(T)
            .unwrap_or_else(|| panic!("no sample from python: {}", py.stderr_text()));
        let v: serde_json::Value = serde_json::from_str(&line).unwrap();
        let (_, digest, nan) = expected(o)[0];
        assert_eq!(v["sequence"], k as u64, "{line}");
        assert_eq!(v["shape"], serde_json::json!([14, 28, 5]), "{line}");
        assert_eq!(v["fields"], "x,y,z,rgb,confidence");
        assert_eq!(v["frame_id"], "cam_optical");
        assert_eq!(v["layout_version"], ipc::LAYOUT_VERSION);
        assert_eq!(
            v["stamp"],
            serde_json::json!([o.stamp.sec, o.stamp.nanosec])
        );
        assert_eq!(v["digest"], format!("{digest:016x}"), "{line}");
        assert_eq!(v["nan"], nan as u64);
        // The first valid point: row 0 is masked by the plane model, so pixel (1, 0).
        let cloud = floats(&o.cloud.as_ref().unwrap().data);
        let first = &cloud[28 * 5..28 * 5 + 5];
        let got: Vec<f32> = v["first_valid"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect();
        assert_eq!(got.len(), 5);
        for (a, b) in got.iter().zip(first) {
            assert_eq!(a.to_bits(), b.to_bits(), "{got:?} vs {first:?}");
        }
    }
    assert!(py.wait_exit(T).success(), "{}", py.stderr_text());
}

#[test]
fn killed_consumer_does_not_disturb_the_publisher() {
    let prefix = unique_prefix("kc");
    let outs = pipeline_outputs(4);
    let mut publisher = OutputPublisher::new(&prefix, "n").unwrap();
    let mut victim = listen(&prefix, "n", "depth", 1000);
    victim.wait_stderr("listening on", T);
    publisher.publish(&outs[0]).unwrap();
    assert!(victim.line(T).is_some(), "{}", victim.stderr_text());
    let victim_pid = victim.child.id();
    victim.sigkill();
    // The dead subscriber's queue fills up; safe overflow means sends never block or fail.
    let start = Instant::now();
    for k in 0..40 {
        publisher.publish(&outs[k % outs.len()]).unwrap();
    }
    assert!(start.elapsed() < Duration::from_secs(10));
    // A new consumer gets fresh samples with the right content.
    let mut fresh = listen(&prefix, "n", "depth", 2);
    fresh.wait_stderr("listening on", T);
    let mut got = Vec::new();
    let end = Instant::now() + T;
    while got.len() < 2 && Instant::now() < end {
        publisher.publish(&outs[1]).unwrap();
        if let Some(l) = fresh.line(Duration::from_millis(200)) {
            got.push(l);
        }
    }
    assert_eq!(got.len(), 2, "{}", fresh.stderr_text());
    let want = format!("{:016x}", expected(&outs[1])[2].1);
    // History 1: the first line may be the latest sample sent before it subscribed.
    assert_eq!(field(&got[1], "digest"), want, "{got:?}");
    assert!(fresh.wait_exit(T).success());
    // The killed consumer's node is dead and its resources can be removed.
    drop(publisher);
    ipc::cleanup_stale_resources().unwrap();
    let nodes = ipc::list_nodes().unwrap();
    let name = format!("dept3r_sub_{victim_pid}");
    assert!(
        !nodes.iter().any(|(n, _)| *n == name),
        "{name} still listed: {nodes:?}"
    );
}

/// Helper, run as a child process by the tests below (re-executing this test binary): publishes
/// pipeline outputs every 50 ms for at most 30 s.
#[test]
#[ignore = "child process of the fault tests"]
fn helper_publisher() {
    let (Ok(prefix), Ok(node)) = (
        std::env::var("DEPT3R_IPC_PREFIX"),
        std::env::var("DEPT3R_IPC_NODE"),
    ) else {
        return;
    };
    let outs = pipeline_outputs(2);
    let mut p = OutputPublisher::new(&prefix, &node).unwrap();
    eprintln!("ready");
    let end = Instant::now() + Duration::from_secs(30);
    let mut k = 0;
    while Instant::now() < end {
        p.publish(&outs[k % 2]).unwrap();
        k += 1;
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn spawn_publisher(prefix: &str, node: &str) -> Proc {
    let p = Proc::spawn(
        Command::new(std::env::current_exe().unwrap())
            .args([
                "helper_publisher",
                "--exact",
                "--ignored",
                "--nocapture",
                "--test-threads=1",
            ])
            .env("DEPT3R_IPC_PREFIX", prefix)
            .env("DEPT3R_IPC_NODE", node),
    );
    p.wait_stderr("ready", T);
    p
}

#[test]
fn killed_publisher_is_noticed_and_a_new_one_is_picked_up() {
    let prefix = unique_prefix("kp");
    let mut sub =
        OutputSubscriber::<PointsHeader>::new(&prefix, "n", Duration::from_millis(400)).unwrap();
    let mut first = spawn_publisher(&prefix, "n");
    let mut samples = 0;
    let end = Instant::now() + T;
    while samples < 3 {
        assert!(Instant::now() < end, "no samples from the first publisher");
        if let Event::Sample(s) = sub.wait().unwrap() {
            assert_eq!(s.meta().frame_id_text(), "cam_optical");
            samples += 1;
        }
    }
    first.sigkill();
    // Silence first (deadline), then the sweep that removes the dead node reports it dead.
    let (mut silent, mut dead) = (false, false);
    let end = Instant::now() + Duration::from_secs(10);
    while !(silent && dead) && Instant::now() < end {
        match sub.wait().unwrap() {
            Event::Silent(_) => silent = true,
            Event::PublisherDead => dead = true,
            _ => {}
        }
    }
    assert!(silent, "a killed publisher was not noticed as silent");
    assert!(dead, "a killed publisher was not reported dead");
    // A new publisher on the same services is picked up by the same subscriber.
    let mut second = spawn_publisher(&prefix, "n");
    let mut seqs = Vec::new();
    let end = Instant::now() + T;
    while seqs.len() < 3 && Instant::now() < end {
        if let Event::Sample(s) = sub.wait().unwrap() {
            seqs.push(s.meta().sequence);
        }
    }
    assert_eq!(seqs.len(), 3, "the new publisher was not picked up");
    assert!(seqs.windows(2).all(|w| w[1] > w[0]), "{seqs:?}");
    second.sigkill();
    ipc::cleanup_stale_resources().unwrap();
}

#[test]
fn stale_resources_of_a_killed_publisher_are_removed() {
    let prefix = unique_prefix("st");
    let mut p = spawn_publisher(&prefix, "lonely");
    let svc = ipc::service_name(&prefix, "lonely", "points");
    assert!(ipc::service_exists(&svc).unwrap());
    p.sigkill();
    // Nothing else uses these services: once the dead node is swept they are gone.
    let end = Instant::now() + T;
    loop {
        ipc::cleanup_stale_resources().unwrap();
        if !ipc::service_exists(&svc).unwrap() {
            break;
        }
        assert!(Instant::now() < end, "stale service {svc} was not removed");
        std::thread::sleep(Duration::from_millis(50));
    }
    let nodes = ipc::list_nodes().unwrap();
    assert!(
        !nodes.iter().any(|(n, _)| n == "lonely_pub"),
        "dead node still listed: {nodes:?}"
    );
    // The same services can be created afresh.
    let outs = pipeline_outputs(1);
    OutputPublisher::new(&prefix, "lonely")
        .unwrap()
        .publish(&outs[0])
        .unwrap();
}

/// Same type name as the points header, another size.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("Dept3rPointsHeader")]
struct ShortHeader {
    meta: u64,
}

impl OutputHeader for ShortHeader {
    const OUTPUT: &'static str = "points";
    fn meta(&self) -> &OutputMeta {
        unreachable!("never opened successfully")
    }
    fn meta_mut(&mut self) -> &mut OutputMeta {
        unreachable!("never opened successfully")
    }
}

#[test]
fn type_and_size_mismatches_are_errors_naming_both_sides() {
    let prefix = unique_prefix("mm");
    let publisher = OutputPublisher::new(&prefix, "n").unwrap();
    let svc = publisher.service("points");
    // Wrong header type.
    let e = OutputSubscriber::<DepthHeader>::open(&svc, Duration::from_secs(1))
        .err()
        .expect("opening points as depth must fail");
    let msg = format!("{e:#}");
    assert!(msg.contains("IncompatibleTypes"), "{msg}");
    assert!(
        msg.contains("Dept3rPointsHeader (192 bytes")
            && msg.contains("Dept3rDepthHeader (192 bytes"),
        "{msg}"
    );
    // Same name, wrong size.
    let e = OutputSubscriber::<ShortHeader>::open(&svc, Duration::from_secs(1))
        .err()
        .expect("a header of another size must fail");
    let msg = format!("{e:#}");
    assert!(
        msg.contains("existing service: header Dept3rPointsHeader (192 bytes")
            && msg.contains("this side: header Dept3rPointsHeader (8 bytes"),
        "{msg}"
    );
    drop(publisher);

    // A payload that disagrees with its header is reported with both numbers, then skipped.
    let svc = ipc::service_name(&prefix, "raw", "points");
    let node = ipc::create_node("raw_pub").unwrap();
    let mut raw = ChannelPublisher::<PointsHeader>::new(&node, &svc).unwrap();
    let mut sub = OutputSubscriber::<PointsHeader>::open(&svc, Duration::from_secs(2)).unwrap();
    let meta = OutputMeta {
        width: 10,
        height: 1,
        floats_per_point: 5,
        ..OutputMeta::default()
    };
    raw.send_from_fn(7, meta, |k| k as f32).unwrap();
    raw.send_from_fn(50, meta, |k| k as f32).unwrap();
    match sub.wait().unwrap() {
        Event::Invalid(why) => assert!(
            why.contains("10x1x5 = 50 floats") && why.contains("payload holds 7"),
            "{why}"
        ),
        e => panic!("expected Invalid, got {e:?}"),
    }
    match sub.wait().unwrap() {
        Event::Sample(s) => {
            assert_eq!(s.payload().len(), 50);
            assert_eq!(s.point(9).unwrap(), &[45.0, 46.0, 47.0, 48.0, 49.0]);
        }
        e => panic!("expected a sample, got {e:?}"),
    }
}
