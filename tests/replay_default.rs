//! The README's main command, `dept3r replay tests/bags/synth_default_8.mcap --out OUT`, with
//! every default (the bundled model, the default confidence filter): the clouds and the depth
//! it publishes must show most of the scene, not a cloud of NaN.

use dept3r::bag::{BagReader, DEFAULT_RECORD_LENGTH_LIMIT};
use dept3r::msgs::from_cdr;
use dept3r::msgs::sensor::{Image, PointCloud2};
use std::process::Command;

/// The share of finite values among `n` little-endian f32 at `offset + k * step`.
fn finite_share(data: &[u8], n: usize, step: usize, offset: usize) -> f64 {
    let finite = (0..n)
        .filter(|k| {
            let o = k * step + offset;
            f32::from_le_bytes(data[o..o + 4].try_into().unwrap()).is_finite()
        })
        .count();
    finite as f64 / n.max(1) as f64
}

#[test]
fn the_readme_replay_publishes_mostly_finite_clouds_with_the_defaults() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.mcap");
    let bag = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/bags/synth_default_8.mcap"
    );
    let o = Command::new(env!("CARGO_BIN_EXE_dept3r"))
        .args(["replay", bag, "--out", out.to_str().unwrap()])
        .env("RUST_BACKTRACE", "0")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut reader = BagReader::open(&out, DEFAULT_RECORD_LENGTH_LIMIT).unwrap();
    let (mut clouds, mut depths) = (Vec::new(), Vec::new());
    while let Some(m) = reader.next_message().unwrap() {
        match m.channel.topic.as_str() {
            "/dept3r/points" => {
                let c: PointCloud2 = from_cdr(&m.data).unwrap();
                let n = (c.width * c.height) as usize;
                let x = c.fields.iter().find(|f| f.name == "x").unwrap().offset as usize;
                clouds.push(finite_share(&c.data, n, c.point_step as usize, x));
            }
            "/dept3r/depth" => {
                let d: Image = from_cdr(&m.data).unwrap();
                let n = (d.width * d.height) as usize;
                depths.push(finite_share(&d.data, n, 4, 0));
            }
            _ => {}
        }
    }
    assert!(!clouds.is_empty() && !depths.is_empty(), "no outputs");
    for share in clouds.iter().chain(&depths) {
        assert!(*share >= 0.4, "clouds {clouds:?}, depth {depths:?}");
    }
}
