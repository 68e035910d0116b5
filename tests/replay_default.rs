//! The README's main command, `dept3r replay tests/bags/synth_busy_32.mcap --out OUT`, with
//! every default (the bundled model, the default window and stride, the default confidence
//! filter): it runs a window per frame once the window is full, the clouds and the depth it
//! publishes show most of the scene, not a cloud of NaN, and what it prints at the end about
//! where to look names the output, layouts that exist, the fixed frame the odometry is in and
//! exactly the topics (with their types and counts) that are in the output bag.

use dept3r::bag::{BagReader, DEFAULT_RECORD_LENGTH_LIMIT};
use dept3r::msgs::from_cdr;
use dept3r::msgs::nav::Odometry;
use dept3r::msgs::sensor::{Image, PointCloud2};
use dept3r::pipeline::EngineConfig;
use std::collections::BTreeMap;
use std::process::Command;

/// Frames in the sample bag.
const SAMPLE_FRAMES: usize = 32;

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
fn the_readme_replay_runs_every_window_with_finite_clouds_and_says_where_to_look() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.mcap");
    let bag = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/bags/synth_busy_32.mcap");
    let o = Command::new(env!("CARGO_BIN_EXE_dept3r"))
        .args(["replay", bag, "--out", out.to_str().unwrap()])
        .env("RUST_BACKTRACE", "0")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
    let mut reader = BagReader::open(&out, DEFAULT_RECORD_LENGTH_LIMIT).unwrap();
    let (mut clouds, mut depths) = (Vec::new(), Vec::new());
    // Topic -> (type, messages), as the bag holds them.
    let mut in_bag: BTreeMap<String, (String, u64)> = BTreeMap::new();
    let mut odom_frames = std::collections::BTreeSet::new();
    while let Some(m) = reader.next_message().unwrap() {
        let schema = m.channel.schema.as_ref().map(|s| s.name.clone());
        let e = in_bag
            .entry(m.channel.topic.clone())
            .or_insert((schema.unwrap_or_default(), 0));
        e.1 += 1;
        match m.channel.topic.as_str() {
            "/dept3r/odom" => {
                let od: Odometry = from_cdr(&m.data).unwrap();
                odom_frames.insert(od.header.frame_id);
            }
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
    let config = EngineConfig::default();
    let runs = (SAMPLE_FRAMES - config.window) / config.stride + 1;
    assert!(
        runs >= 4,
        "the defaults give only {runs} runs on the sample"
    );
    assert_eq!(clouds.len(), runs, "{stderr}");
    assert_eq!(depths.len(), runs, "{stderr}");
    for share in clouds.iter().chain(&depths) {
        assert!(*share >= 0.4, "clouds {clouds:?}, depth {depths:?}");
    }
    check_viewing_guide(&stderr, &out, &in_bag, &odom_frames);
    check_picture_command(&out, bag, runs, dir.path());
}

/// The README's picture command (docs/render_output.py) on this output: five panels of the
/// 224x168 frames side by side, with tracks drawn on the last.
fn check_picture_command(out: &std::path::Path, bag: &str, runs: usize, dir: &std::path::Path) {
    let png = dir.join("replay.png");
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/docs/render_output.py");
    let o = Command::new("python3")
        .arg(script)
        .args([out.as_os_str(), png.as_os_str()])
        .args(["--input", bag, "--run", "12"])
        .output()
        .unwrap_or_else(|e| {
            panic!("cannot run python3 ({e}): run `pip install -r tests/requirements.txt`")
        });
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}{}\n(needs `pip install -r tests/requirements.txt`)",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(stdout.contains(&format!("run 12 of {runs}")), "{stdout}");
    let tracks: usize = stdout
        .trim()
        .strip_suffix(" tracks")
        .and_then(|s| s.rsplit(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no track count in {stdout}"));
    assert!(tracks > 0, "{stdout}");
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    let be = |o: usize| u32::from_be_bytes(bytes[o..o + 4].try_into().unwrap());
    // Zoom 2 of five 224-pixel panels with four 4-pixel gaps, 168 high.
    assert_eq!((be(16), be(20)), (2 * (5 * 224 + 4 * 4), 2 * 168));
}

/// The printed guide names the output, shipped layouts, the odometry frame and exactly the
/// written topics with their types and message counts.
fn check_viewing_guide(
    stderr: &str,
    out: &std::path::Path,
    in_bag: &BTreeMap<String, (String, u64)>,
    odom_frames: &std::collections::BTreeSet<String>,
) {
    let guide = stderr
        .split_once("where to look at ")
        .unwrap_or_else(|| panic!("no viewing guide in:\n{stderr}"))
        .1;
    assert!(guide.starts_with(&format!("{}:", out.display())), "{guide}");
    for layout in [
        dept3r::bag::viewing::FOXGLOVE_LAYOUT,
        dept3r::bag::viewing::RVIZ_CONFIG,
    ] {
        assert!(guide.contains(layout), "{layout} not named:\n{guide}");
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(layout);
        assert!(
            path.is_file(),
            "the guide names {layout}, which is not in the repository"
        );
    }
    // The fixed frame to pick is the one the odometry is published in.
    assert_eq!(odom_frames.len(), 1, "{odom_frames:?}");
    let odom = odom_frames.iter().next().unwrap();
    assert!(
        guide.contains(&format!("fixed frame: {odom} ")),
        "fixed frame {odom} not named:\n{guide}"
    );
    // Topic lines: `    /name (type, count): what it carries`.
    let mut listed: BTreeMap<String, (String, u64)> = BTreeMap::new();
    for line in guide.lines().filter(|l| l.starts_with("    /")) {
        let (name, rest) = line.trim().split_once(" (").unwrap();
        let (inside, what) = rest.split_once("): ").unwrap();
        let (ty, count) = inside.split_once(", ").unwrap();
        assert!(!what.is_empty(), "{line}");
        listed.insert(name.into(), (ty.into(), count.parse().unwrap()));
    }
    // A topic without messages is listed with 0 and has no message in the bag to be seen by.
    listed.retain(|_, (_, n)| *n > 0);
    assert_eq!(&listed, in_bag, "guide:\n{guide}");
    for topic in ["/dept3r/points", "/dept3r/tracks", "/dept3r/odom", "/tf"] {
        assert!(listed.contains_key(topic), "{topic} missing:\n{guide}");
    }
}
