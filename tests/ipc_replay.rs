//! `replay` with `ipc` set publishes every output set over iceoryx2 while writing the bag: a
//! `dept3r listen` sibling receives clouds bit-identical to the PointCloud2 messages in the bag.
#![cfg(feature = "ipc")]

#[path = "python/pyrun.rs"]
mod pyrun;
#[path = "support/ipc.rs"]
mod support;

use dept3r::bag::replay::IpcTarget;
use dept3r::bag::{replay, BagReader, ReplayOptions, DEFAULT_RECORD_LENGTH_LIMIT};
use dept3r::ipc;
use dept3r::msgs::from_cdr;
use dept3r::msgs::sensor::PointCloud2;
use dept3r::pipeline::test_model::PlaneModel;
use dept3r::pipeline::EngineConfig;
use std::time::Duration;
use support::*;

#[test]
fn replay_publishes_the_bag_outputs_zero_copy() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.mcap");
    pyrun::run_python(
        "make_bag.py",
        &[
            "mcap".as_ref(),
            input.as_os_str(),
            "--frames".as_ref(),
            "5".as_ref(),
        ],
    );
    let prefix = unique_prefix("replay");
    let frames = 5;
    let windows = frames - 2; // window 3, stride 1
    let points = listen(&prefix, "bagnode", "points", windows as u64);
    let depth = listen(&prefix, "bagnode", "depth", windows as u64);
    points.wait_stderr("listening on", Duration::from_secs(20));
    depth.wait_stderr("listening on", Duration::from_secs(20));

    let out = dir.path().join("out.mcap");
    let opts = ReplayOptions {
        progress: false,
        engine: EngineConfig {
            window: 3,
            ..EngineConfig::default()
        },
        ipc: Some(IpcTarget {
            prefix: prefix.clone(),
            node: "bagnode".into(),
            // Under load a consumer may look only after the (fast) replay is over.
            linger: Duration::from_secs(3),
        }),
        ..ReplayOptions::default()
    };
    let s = replay(&input, &out, &mut PlaneModel::new(28), &opts).unwrap();
    assert_eq!(s.windows, windows as u64, "{s}");
    assert_eq!(s.ipc_published, s.windows, "{s}");
    assert!(
        s.to_string().contains("iceoryx2: 3 output sets published"),
        "{s}"
    );

    // The clouds in the output bag, in order.
    let mut r = BagReader::open(&out, DEFAULT_RECORD_LENGTH_LIMIT).unwrap();
    let mut clouds = Vec::new();
    while let Some(m) = r.next_message().unwrap() {
        if m.channel.topic == "/dept3r/points" {
            clouds.push(from_cdr::<PointCloud2>(&m.data).unwrap());
        }
    }
    assert_eq!(clouds.len(), windows);
    // Latest-wins QoS (buffer 2, safe overflow): a consumer slower than the replay's burst may
    // lose older samples, never the last one. Every sample it gets is the bag's cloud of the
    // same sequence number.
    for (l, what) in [(&points, "points"), (&depth, "depth")] {
        let mut seqs = Vec::new();
        while seqs.last() != Some(&(windows - 1)) {
            let line = l
                .line(Duration::from_secs(20))
                .unwrap_or_else(|| panic!("{what}: no last sample: {}", l.stderr_text()));
            let k: usize = field(&line, "seq").parse().unwrap();
            let c = &clouds[k];
            if what == "points" {
                assert_eq!(
                    field(&line, "digest"),
                    format!("{:016x}", ipc::bytes_digest(&c.data)),
                    "{line}"
                );
                assert_eq!(field(&line, "size"), format!("{}x{}x5", c.width, c.height));
                assert_eq!(field(&line, "frame_id"), c.header.frame_id);
            } else {
                assert_eq!(field(&line, "size"), format!("{}x{}x1", c.width, c.height));
            }
            seqs.push(k);
        }
        assert!(seqs.windows(2).all(|w| w[1] > w[0]), "{what}: {seqs:?}");
    }
}
