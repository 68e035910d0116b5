//! Shared by the iceoryx2 integration tests (included with `#[path]`): a deterministic pipeline
//! run, unique service prefixes, and bounded child processes.

#![allow(dead_code)]

use dept3r::msgs::sensor::CameraInfo;
use dept3r::msgs::{Header, Time};
use dept3r::pipeline::engine::Step;
use dept3r::pipeline::test_model::PlaneModel;
use dept3r::pipeline::{Engine, EngineConfig, Outputs, RgbFrame};
use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{channel, Receiver};
use std::time::{Duration, Instant};

/// A service prefix no other test (thread or process) uses.
pub fn unique_prefix(tag: &str) -> String {
    static N: AtomicUsize = AtomicUsize::new(0);
    format!(
        "t{}_{}_{tag}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

fn frame(w: u32, h: u32, t: u32) -> RgbFrame {
    let mut data = Vec::with_capacity((w * h * 3) as usize);
    for y in 0..h {
        for x in 0..w {
            data.extend_from_slice(&[(x * 7 + t) as u8, (y * 5 + 2 * t) as u8, (x + y + t) as u8]);
        }
    }
    RgbFrame {
        width: w,
        height: h,
        data,
    }
}

fn info(w: u32, h: u32, f: f64) -> CameraInfo {
    CameraInfo::centred(Default::default(), w, h, f)
}

/// `n` runs of the pipeline (PlaneModel, window 2, 56x28 input -> 28x14 model input), with
/// stamps 100 s + k.
pub fn pipeline_outputs(n: usize) -> Vec<Outputs> {
    let mut m = PlaneModel::new(28);
    let cfg = EngineConfig {
        window: 2,
        track_step: 7,
        ..Default::default()
    };
    let mut e = Engine::new(&mut m, cfg).unwrap();
    let mut out = Vec::new();
    let mut t = 0u32;
    while out.len() < n {
        let header = Header {
            stamp: Time {
                sec: 100 + t as i32,
                nanosec: 250_000,
            },
            frame_id: "cam_optical".into(),
        };
        if let Step::Ran(o) = e
            .push(header, &frame(56, 28, t), &info(56, 28, 40.0))
            .unwrap()
        {
            out.push(*o);
        }
        t += 1;
    }
    out
}

/// A child process whose stdout and stderr lines arrive on channels; killed when dropped.
pub struct Proc {
    pub child: Child,
    pub stdout: Receiver<String>,
    pub stderr: Receiver<String>,
    pub err_log: std::sync::Arc<std::sync::Mutex<Vec<String>>>,
}

impl Proc {
    pub fn spawn(cmd: &mut Command) -> Proc {
        let mut child = cmd
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot spawn {cmd:?}: {e}"));
        let (tx, stdout) = channel();
        let out = child.stdout.take().unwrap();
        std::thread::spawn(move || {
            for l in BufReader::new(out).lines().map_while(Result::ok) {
                let _ = tx.send(l);
            }
        });
        let (etx, stderr) = channel();
        let err = child.stderr.take().unwrap();
        let err_log = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let log = err_log.clone();
        std::thread::spawn(move || {
            for l in BufReader::new(err).lines().map_while(Result::ok) {
                log.lock().unwrap().push(l.clone());
                let _ = etx.send(l);
            }
        });
        Proc {
            child,
            stdout,
            stderr,
            err_log,
        }
    }

    pub fn stderr_text(&self) -> String {
        self.err_log.lock().unwrap().join("\n")
    }

    /// Waits (bounded) for a stderr line containing `needle`.
    pub fn wait_stderr(&self, needle: &str, timeout: Duration) {
        let end = Instant::now() + timeout;
        loop {
            let left = end.saturating_duration_since(Instant::now());
            match self.stderr.recv_timeout(left) {
                Ok(l) if l.contains(needle) => return,
                Ok(_) => {}
                Err(_) => panic!(
                    "no {needle:?} on the child's stderr within {timeout:?}:\n{}",
                    self.stderr_text()
                ),
            }
        }
    }

    /// The next stdout line, waiting at most `timeout`.
    pub fn line(&self, timeout: Duration) -> Option<String> {
        self.stdout.recv_timeout(timeout).ok()
    }

    /// Waits (bounded) for the exit; kills the child on timeout and panics.
    pub fn wait_exit(&mut self, timeout: Duration) -> std::process::ExitStatus {
        let end = Instant::now() + timeout;
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                return s;
            }
            if Instant::now() > end {
                let _ = self.child.kill();
                let _ = self.child.wait();
                panic!(
                    "child did not exit within {timeout:?}:\n{}",
                    self.stderr_text()
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    pub fn sigkill(&mut self) {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
    }
}

impl Drop for Proc {
    /// SIGTERM (`dept3r listen` then leaves cleanly), SIGKILL after 2 s, then a sweep of the
    /// resources of dead nodes so no test leaves shared memory behind.
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            // SAFETY: signalling our own child by its pid.
            unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
            let end = Instant::now() + Duration::from_secs(2);
            while matches!(self.child.try_wait(), Ok(None)) && Instant::now() < end {
                std::thread::sleep(Duration::from_millis(20));
            }
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
        let _ = dept3r::ipc::cleanup_stale_resources();
    }
}

/// `key=value` of a `dept3r listen` line.
pub fn field<'a>(line: &'a str, key: &str) -> &'a str {
    line.split_whitespace()
        .find_map(|kv| kv.strip_prefix(key).and_then(|r| r.strip_prefix('=')))
        .unwrap_or_else(|| panic!("no {key}= in {line:?}"))
}

/// `dept3r listen` for one output of `prefix`/`node`.
pub fn listen(prefix: &str, node: &str, output: &str, count: u64) -> Proc {
    Proc::spawn(Command::new(env!("CARGO_BIN_EXE_dept3r")).args([
        "listen",
        "--service",
        output,
        "--prefix",
        prefix,
        "--node",
        node,
        "--count",
        &count.to_string(),
        "--deadline-ms",
        "300",
        "--timeout-s",
        "20",
    ]))
}

/// The floats of a PointCloud2 / Image `data` (little endian).
pub fn floats(data: &[u8]) -> Vec<f32> {
    data.chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect()
}
