//! Crash safety of `dept3r replay`: a SIGKILLed replay leaves a partial file that `dept3r bag
//! recover` turns into a complete bag; SIGINT and SIGTERM complete the output and say so; stale
//! partial files of dead replays are removed, live ones kept; non-regular outputs are refused.

#[path = "python/pyrun.rs"]
mod pyrun;

use dept3r::bag::{replay, BagError, BagReader, BagWriter, Qos, ReplayOptions};
use dept3r::msgs::sensor::{CameraInfo, Image};
use dept3r::msgs::{Header, Time};
use dept3r::pipeline::test_model::PlaneModel;
use dept3r::pipeline::{DensePrediction, EngineConfig, WindowInput, WindowModel};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

fn header(i: i64) -> Header {
    Header {
        stamp: Time::from_nanos(1_000_000_000 + i * 50_000_000),
        frame_id: "cam".into(),
    }
}

/// A bag of `frames` 56x42 frames with CameraInfo.
fn long_bag(p: &Path, frames: i64) {
    let mut w = BagWriter::create(p).unwrap();
    let ci = w
        .add_topic::<Image>("/cam/image_raw", &Qos::default())
        .unwrap();
    let cc = w
        .add_topic::<CameraInfo>("/cam/camera_info", &Qos::default())
        .unwrap();
    for i in 0..frames {
        let t = header(i).stamp.to_nanos() as u64;
        let info = CameraInfo {
            header: header(i),
            width: 56,
            height: 42,
            k: [40.0, 0.0, 28.0, 0.0, 40.0, 21.0, 0.0, 0.0, 1.0],
            ..Default::default()
        };
        w.write(cc, &info, t).unwrap();
        let img = Image {
            header: header(i),
            width: 56,
            height: 42,
            encoding: "rgb8".into(),
            step: 3 * 56,
            data: (0..3 * 56 * 42)
                .map(|k| (k + i as usize * 7) as u8)
                .collect(),
            ..Default::default()
        };
        w.write(ci, &img, t + 1).unwrap();
    }
    w.finish().unwrap();
}

/// Kills the child if a test fails before it is reaped.
struct Guard(Child);

impl Drop for Guard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts `dept3r replay input --out out` with the tiny network, stderr to `log`.
fn spawn_replay(input: &Path, out: &Path, log: &Path) -> Guard {
    let weights = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/vggt_tiny_a/weights.safetensors");
    let child = Command::new(env!("CARGO_BIN_EXE_dept3r"))
        .args(["replay".as_ref(), input.as_os_str()])
        .args(["--out".as_ref(), out.as_os_str()])
        .args(["--weights".as_ref(), weights.as_os_str()])
        .args([
            "--config",
            "tiny",
            "--input-width",
            "70",
            "--window-size",
            "2",
        ])
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(log).unwrap())
        .spawn()
        .unwrap();
    Guard(child)
}

fn partial_of(out: &Path, pid: u32) -> PathBuf {
    dept3r::output_file::partial_path(out, pid).unwrap()
}

/// Waits until the child's partial file holds more than the header (at least one window was
/// flushed as a chunk).
/// Messages the reader finds in a partial file now (0 while it holds only the header and the
/// schema and channel records, which for every output type pass 16 KiB before the first chunk).
fn messages_in(partial: &Path) -> usize {
    let Ok(mut r) = BagReader::open(partial, 1 << 28) else {
        return 0;
    };
    let mut n = 0;
    while let Ok(Some(_)) = r.next_message() {
        n += 1;
    }
    n
}

fn wait_for_flushed_window(g: &mut Guard, partial: &Path, log: &Path) {
    let t = Instant::now();
    loop {
        let len = std::fs::metadata(partial).map(|m| m.len()).unwrap_or(0);
        if len > 16 << 10 && messages_in(partial) > 0 {
            return;
        }
        if let Some(st) = g.0.try_wait().unwrap() {
            panic!(
                "replay ended ({st}) before a window was flushed:\n{}",
                std::fs::read_to_string(log).unwrap_or_default()
            );
        }
        assert!(
            t.elapsed() < Duration::from_secs(120),
            "no window flushed in 120 s:\n{}",
            std::fs::read_to_string(log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn wait_with_timeout(g: &mut Guard, limit: Duration) -> std::process::ExitStatus {
    let t = Instant::now();
    loop {
        if let Some(st) = g.0.try_wait().unwrap() {
            return st;
        }
        assert!(t.elapsed() < limit, "child still running after {limit:?}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn signal(g: &Guard, sig: i32) {
    // SAFETY: kill only sends a signal to our own child process.
    let r = unsafe { libc::kill(g.0.id() as libc::pid_t, sig) };
    assert_eq!(r, 0);
}

fn topic_counts(p: &Path) -> std::collections::BTreeMap<String, u64> {
    let mut r = BagReader::open(p, 1 << 28).unwrap();
    let mut n = std::collections::BTreeMap::new();
    while let Some(m) = r.next_message().unwrap() {
        *n.entry(m.channel.topic.clone()).or_insert(0) += 1;
    }
    assert!(r.truncated().is_none(), "{:?}", r.truncated());
    assert!(
        r.integrity_problem().is_none(),
        "{:?}",
        r.integrity_problem()
    );
    n
}

#[test]
fn a_killed_replay_is_recovered_from_its_partial_file() {
    let d = tempfile::tempdir().unwrap();
    let input = d.path().join("in.mcap");
    long_bag(&input, 1500);
    let out = d.path().join("out.mcap");
    let log = d.path().join("log");
    let mut g = spawn_replay(&input, &out, &log);
    let partial = partial_of(&out, g.0.id());
    wait_for_flushed_window(&mut g, &partial, &log);
    g.0.kill().unwrap(); // SIGKILL
    let st = wait_with_timeout(&mut g, Duration::from_secs(30));
    assert!(!st.success());
    assert!(!out.exists(), "a killed replay left its final output");
    let size = std::fs::metadata(&partial).unwrap().len();
    // The reader takes the partial file as a truncated bag.
    let mut r = BagReader::open(&partial, 1 << 28).unwrap();
    let mut read = 0;
    while r.next_message().unwrap().is_some() {
        read += 1;
    }
    assert!(
        read > 0 && r.truncated().is_some(),
        "{read} {:?}",
        r.truncated()
    );
    let rec = d.path().join("recovered.mcap");
    let o = Command::new(env!("CARGO_BIN_EXE_dept3r"))
        .args(["bag".as_ref(), "recover".as_ref(), partial.as_os_str()])
        .args(["--out".as_ref(), rec.as_os_str()])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{text}");
    assert!(text.contains("recovered"), "{text}");
    let bytes = std::fs::read(&rec).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().expect("no summary");
    let n = topic_counts(&rec);
    assert_eq!(
        summary.stats.unwrap().message_count,
        n.values().sum::<u64>()
    );
    assert_eq!(n.values().sum::<u64>(), read as u64);
    // At least one whole window: its state and its cloud.
    assert!(
        n.get("/dept3r/window_state").is_some_and(|&k| k >= 1),
        "{n:?}"
    );
    assert!(n.get("/dept3r/points").is_some_and(|&k| k >= 1), "{n:?}");
    // Both reference readers take the recovered bag, with the same counts.
    let js = pyrun::run_python("count_messages.py", &[rec.as_os_str()]);
    let v: serde_json::Value = serde_json::from_str(js.trim()).unwrap();
    assert_eq!(v["mcap_summary"], n.values().sum::<u64>(), "{v}");
    for (topic, k) in &n {
        assert_eq!(v["mcap"][topic], *k, "{topic}: {v}");
        assert_eq!(v["rosbags"][topic], *k, "{topic}: {v}");
    }
    // The partial file is left as it was.
    assert_eq!(std::fs::metadata(&partial).unwrap().len(), size);
}

#[test]
fn sigint_and_sigterm_complete_the_output_and_say_interrupted() {
    let d = tempfile::tempdir().unwrap();
    let input = d.path().join("in.mcap");
    long_bag(&input, 1500);
    for (sig, code) in [(libc::SIGINT, 130), (libc::SIGTERM, 143)] {
        let out = d.path().join(format!("out{sig}.mcap"));
        let log = d.path().join(format!("log{sig}"));
        let mut g = spawn_replay(&input, &out, &log);
        let partial = partial_of(&out, g.0.id());
        wait_for_flushed_window(&mut g, &partial, &log);
        signal(&g, sig);
        let st = wait_with_timeout(&mut g, Duration::from_secs(60));
        let text = std::fs::read_to_string(&log).unwrap();
        assert_eq!(st.code(), Some(code), "{text}");
        assert!(text.contains("interrupted"), "{text}");
        assert!(!partial.exists(), "partial file left after {sig}");
        let bytes = std::fs::read(&out).unwrap();
        let summary = mcap::Summary::read(&bytes).unwrap().expect("no summary");
        let n = topic_counts(&out);
        assert_eq!(
            summary.stats.unwrap().message_count,
            n.values().sum::<u64>()
        );
        assert!(
            n.get("/dept3r/window_state").is_some_and(|&k| k >= 1),
            "{n:?}"
        );
        // Stopped early: far fewer windows than frames.
        assert!(n["/dept3r/window_state"] < 1400, "{n:?}");
    }
}

fn opts() -> ReplayOptions {
    ReplayOptions {
        progress: false,
        engine: EngineConfig {
            window: 2,
            ..EngineConfig::default()
        },
        ..ReplayOptions::default()
    }
}

/// Sets the interrupt flag on its `after`-th window, as a signal arriving mid-replay would.
struct Interrupting {
    inner: PlaneModel,
    runs: usize,
    after: usize,
    flag: Arc<AtomicBool>,
}

impl WindowModel for Interrupting {
    fn predict(&mut self, input: &WindowInput) -> anyhow::Result<DensePrediction> {
        self.runs += 1;
        if self.runs == self.after {
            self.flag.store(true, Ordering::Relaxed);
        }
        self.inner.predict(input)
    }
    fn has_motion(&self) -> bool {
        self.inner.has_motion()
    }
    fn input_width(&self) -> usize {
        self.inner.input_width()
    }
}

#[test]
fn the_interrupt_flag_stops_the_library_replay_with_a_complete_output() {
    let d = tempfile::tempdir().unwrap();
    let input = d.path().join("in.mcap");
    long_bag(&input, 20);
    let flag = Arc::new(AtomicBool::new(false));
    let out = d.path().join("o.mcap");
    let o = ReplayOptions {
        interrupt: Some(flag.clone()),
        ..opts()
    };
    let mut model = Interrupting {
        inner: PlaneModel::new(28),
        runs: 0,
        after: 3,
        flag,
    };
    let s = replay(&input, &out, &mut model, &o).unwrap();
    assert!(s.interrupted, "{s}");
    assert_eq!(s.windows, 3, "{s}");
    assert!(s.frames_read < 20, "{s}");
    assert!(s.to_string().contains("interrupted"), "{s}");
    let n = topic_counts(&out);
    assert_eq!(n.get("/dept3r/window_state"), Some(&3), "{n:?}");
    // Set before the first message: nothing is read, which is an error, and no output.
    let o = ReplayOptions {
        interrupt: Some(Arc::new(AtomicBool::new(true))),
        ..opts()
    };
    let out2 = d.path().join("o2.mcap");
    assert!(replay(&input, &out2, &mut PlaneModel::new(28), &o).is_err());
    assert!(!out2.exists());
    assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 2);
}

#[test]
fn stale_partials_of_dead_replays_are_removed_live_ones_kept() {
    let d = tempfile::tempdir().unwrap();
    let input = d.path().join("in.mcap");
    long_bag(&input, 4);
    let out = d.path().join("o.mcap");
    let mut child = Command::new("true").spawn().unwrap();
    let dead = child.id();
    child.wait().unwrap();
    let dead_file = partial_of(&out, dead);
    let own = partial_of(&out, std::process::id());
    // The replay itself writes `own`; a live PID of another process is what must be kept.
    let mut sleeper = Guard(Command::new("sleep").arg("30").spawn().unwrap());
    let live_file = partial_of(&out, sleeper.0.id());
    std::fs::write(&dead_file, b"stale").unwrap();
    std::fs::write(&live_file, b"live").unwrap();
    let s = replay(&input, &out, &mut PlaneModel::new(28), &opts()).unwrap();
    assert_eq!(s.windows, 3, "{s}");
    if !dept3r::output_file::pid_alive(dead) {
        assert!(!dead_file.exists(), "stale partial kept");
    }
    assert!(
        live_file.exists(),
        "a live writer's partial file was removed"
    );
    assert!(!own.exists());
    assert!(out.exists());
    let _ = sleeper.0.kill();
}

#[test]
fn non_regular_outputs_are_refused_before_anything_is_written() {
    let d = tempfile::tempdir().unwrap();
    let input = d.path().join("in.mcap");
    long_bag(&input, 4);
    let fifo = d.path().join("fifo.mcap");
    assert!(Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    let dir = d.path().join("dir.mcap");
    std::fs::create_dir(&dir).unwrap();
    let link = d.path().join("link.mcap");
    std::os::unix::fs::symlink(&fifo, &link).unwrap();
    for (p, kind) in [(&fifo, "a FIFO"), (&dir, "a directory"), (&link, "a FIFO")] {
        let e = replay(&input, p, &mut PlaneModel::new(28), &opts()).unwrap_err();
        assert!(matches!(e, BagError::Write(_)), "{e:?}");
        let msg = format!("{e:#}");
        assert!(msg.contains(kind) && msg.contains("refusing"), "{msg}");
    }
    // No partial file was created, and the FIFO and directory are untouched.
    let names: Vec<String> = std::fs::read_dir(d.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names.len(), 4, "{names:?}");
    assert!(!names.iter().any(|n| n.contains("partial")), "{names:?}");
    // The CLI refuses the same for `infer --output` and `bag recover --out`, before loading
    // anything.
    for args in [
        vec![
            "infer",
            "--weights",
            "/nonexistent",
            "--input",
            "/nonexistent",
        ],
        vec!["bag", "recover", input.to_str().unwrap()],
    ] {
        let flag = if args[0] == "infer" {
            "--output"
        } else {
            "--out"
        };
        let o = Command::new(env!("CARGO_BIN_EXE_dept3r"))
            .args(&args)
            .args([flag.as_ref(), fifo.as_os_str()])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{args:?}");
        assert!(
            err.contains("refusing") && err.contains("a FIFO"),
            "{args:?}: {err}"
        );
    }
}
