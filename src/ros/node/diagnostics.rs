//! The node's counters and the `/diagnostics` message made from them once a second.

use super::now_ns;
use crate::msgs::diagnostic::{DiagnosticArray, DiagnosticStatus, KeyValue};
use crate::msgs::{Header, Time};
use std::collections::{BTreeMap, VecDeque};
use std::time::{Duration, Instant};

/// A bounded sample of recent values for percentiles.
#[derive(Debug, Default, Clone)]
pub struct Recent(VecDeque<f64>);

impl Recent {
    const CAP: usize = 512;
    pub fn push(&mut self, v: f64) {
        if self.0.len() == Self::CAP {
            self.0.pop_front();
        }
        self.0.push_back(v);
    }
    /// Nearest-rank percentile, `None` when empty.
    pub fn percentile(&self, p: f64) -> Option<f64> {
        let mut v: Vec<f64> = self.0.iter().copied().collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        let n = v.len();
        Some(v[((n as f64 * p).ceil() as usize).clamp(1, n) - 1])
    }
    pub fn values(&self) -> impl Iterator<Item = f64> + '_ {
        self.0.iter().copied()
    }
}

/// Counters shared by the threads (and returned by [`run`]).
#[derive(Debug, Default, Clone)]
pub struct Stats {
    pub images: u64,
    pub camera_infos: u64,
    pub windows: u64,
    /// Pairs dropped because the worker was busy (queue full).
    pub queue_dropped: u64,
    /// Images that had no CameraInfo.
    pub no_camera_info: u64,
    /// Rejected input by cause.
    pub bad_input: BTreeMap<String, u64>,
    pub model_errors: u64,
    pub publish_errors: u64,
    pub resets: u64,
    pub inference_ms: Recent,
    pub end_to_end_ms: Recent,
    /// Per-window node cost: everything but the model forward.
    pub overhead_ms: Recent,
    /// Per-image reader cost: CDR take and image decode.
    pub decode_ms: Recent,
    /// Per-frame preprocessing (measured on frames that only entered the window).
    pub preprocess_ms: Recent,
    pub window_fill: usize,
    pub window_size: usize,
    pub last_camera_info: Option<Instant>,
    pub worker_error: Option<String>,
    /// The lifecycle state's label (`active` for a node without lifecycle once running).
    pub lifecycle_state: &'static str,
    /// `~/reset` calls answered.
    pub reset_requests: u64,
    /// When the last stale-camera_info warning was logged (they are throttled).
    pub stale_warned: Option<Instant>,
    /// Segments of the odometry chain, and why the last one started.
    pub segments: u64,
    pub last_segment_reason: Option<String>,
    /// With a `base_frame`: the static chain's state (`None` until the first image).
    pub base_chain: Option<BaseChainState>,
}

/// Where the node is with the static chain from `base_frame` to the image frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BaseChainState {
    /// Not on `/tf_static` (yet): `odom -> base_frame` is not published.
    Waiting(String),
    /// Read: `"base_link -> camera_optical"`.
    Known(String),
}

/// Stale-camera_info warnings are logged at most this often.
pub const STALE_WARN_PERIOD: Duration = Duration::from_secs(5);

impl Stats {
    /// Counts an image dropped for a stale CameraInfo under `cause`, with a warning at most
    /// every [`STALE_WARN_PERIOD`] (a camera that stopped publishing camera_info would
    /// otherwise log every frame, or only once and then never again).
    pub fn stale(&mut self, cause: &str, detail: &str) {
        let n = self.bad_input.entry(cause.to_string()).or_insert(0);
        *n += 1;
        let n = *n;
        if self
            .stale_warned
            .is_none_or(|t| t.elapsed() >= STALE_WARN_PERIOD)
        {
            self.stale_warned = Some(Instant::now());
            tracing::warn!(
                "image dropped, {cause}: {detail} ({n} so far; raise info_max_age for a camera \
                 that publishes camera_info rarely; warned at most every {} s)",
                STALE_WARN_PERIOD.as_secs()
            );
        }
    }

    /// Counts a bad input whose warning the caller logged.
    pub fn count_bad(&mut self, cause: &str) {
        *self.bad_input.entry(cause.to_string()).or_insert(0) += 1;
    }

    /// Counts a bad input; the first of each cause is logged with its detail.
    pub fn bad(&mut self, cause: &str, detail: &str) {
        let n = self.bad_input.entry(cause.to_string()).or_insert(0);
        *n += 1;
        if *n == 1 {
            tracing::warn!(
                "bad input: {cause}: {detail} (logged once; further ones are counted in \
                 /diagnostics)"
            );
        }
    }

    pub(super) fn model_error(&mut self, e: &anyhow::Error) {
        self.model_errors += 1;
        if self.model_errors == 1 {
            tracing::error!("model run failed: {e:#} (logged once; counted in /diagnostics)");
        }
    }
}

/// When the next `/diagnostics` message is due, and the counts at the last one (for rates).
pub(super) struct DiagnosticsClock {
    next: Instant,
    last: (Instant, u64, u64),
    seq: u64,
}

impl DiagnosticsClock {
    pub(super) fn new() -> Self {
        let now = Instant::now();
        DiagnosticsClock {
            next: now + Duration::from_secs(1),
            last: (now, 0, 0),
            seq: 0,
        }
    }

    /// How long the reader may wait for input before the next message is due (at most 100 ms,
    /// so a shutdown request is seen promptly).
    pub(super) fn wait(&self) -> Duration {
        self.next
            .saturating_duration_since(Instant::now())
            .min(Duration::from_millis(100))
    }

    /// The message for `st` when one is due, at 1 Hz without catching up on missed ticks.
    pub(super) fn due(&mut self, fqn: &str, st: &Stats) -> Option<DiagnosticArray> {
        if Instant::now() < self.next {
            return None;
        }
        self.next += Duration::from_secs(1);
        if self.next < Instant::now() {
            self.next = Instant::now() + Duration::from_secs(1);
        }
        let dt = self.last.0.elapsed().as_secs_f64().max(1e-3);
        let rates = (
            (st.images - self.last.1) as f64 / dt,
            (st.windows - self.last.2) as f64 / dt,
        );
        self.last = (Instant::now(), st.images, st.windows);
        let msg = diagnostics_message(fqn, st, rates, self.seq);
        self.seq += 1;
        Some(msg)
    }
}

fn ms(v: Option<f64>) -> String {
    v.map(|v| format!("{v:.2}")).unwrap_or_else(|| "n/a".into())
}

/// The `/diagnostics` message for the current counters; `rates` = (input, output) per second.
pub fn diagnostics_message(fqn: &str, st: &Stats, rates: (f64, f64), _seq: u64) -> DiagnosticArray {
    let kv = |k: &str, v: String| KeyValue {
        key: k.to_string(),
        value: v,
    };
    let info_age = st.last_camera_info.map(|t| t.elapsed().as_secs_f64());
    let mut values = vec![
        kv("input rate (Hz)", format!("{:.2}", rates.0)),
        kv("output rate (Hz)", format!("{:.2}", rates.1)),
        kv("images received", st.images.to_string()),
        kv("camera_infos received", st.camera_infos.to_string()),
        kv("windows published", st.windows.to_string()),
        kv(
            "inference latency p50 (ms)",
            ms(st.inference_ms.percentile(0.5)),
        ),
        kv(
            "inference latency p95 (ms)",
            ms(st.inference_ms.percentile(0.95)),
        ),
        kv(
            "end-to-end latency p50 (ms)",
            ms(st.end_to_end_ms.percentile(0.5)),
        ),
        kv(
            "end-to-end latency p95 (ms)",
            ms(st.end_to_end_ms.percentile(0.95)),
        ),
        kv(
            "node overhead per window p50 (ms)",
            ms(st.overhead_ms.percentile(0.5)),
        ),
        kv(
            "node overhead per window p95 (ms)",
            ms(st.overhead_ms.percentile(0.95)),
        ),
        kv("image decode p50 (ms)", ms(st.decode_ms.percentile(0.5))),
        kv(
            "frame preprocessing p50 (ms)",
            ms(st.preprocess_ms.percentile(0.5)),
        ),
        kv("queue drops", st.queue_dropped.to_string()),
        kv(
            "window fill",
            format!("{}/{}", st.window_fill, st.window_size),
        ),
        kv("window resets", st.resets.to_string()),
        kv("images without camera_info", st.no_camera_info.to_string()),
        kv(
            "camera_info age (s)",
            info_age
                .map(|a| format!("{a:.1}"))
                .unwrap_or_else(|| "never received".into()),
        ),
        kv("model errors", st.model_errors.to_string()),
        kv("reset requests", st.reset_requests.to_string()),
        kv("publish errors", st.publish_errors.to_string()),
    ];
    values.push(kv("odometry segments", st.segments.to_string()));
    if let Some(r) = &st.last_segment_reason {
        values.push(kv("last new segment", r.clone()));
    }
    match &st.base_chain {
        Some(BaseChainState::Waiting(why)) => {
            values.push(kv("base_frame chain", format!("waiting: {why}")))
        }
        Some(BaseChainState::Known(c)) => values.push(kv("base_frame chain", c.clone())),
        None => {}
    }
    if !st.lifecycle_state.is_empty() {
        values.push(kv("lifecycle state", st.lifecycle_state.to_string()));
    }
    for (cause, n) in &st.bad_input {
        values.push(kv(&format!("bad input: {cause}"), n.to_string()));
    }
    let bad_total: u64 = st.bad_input.values().sum();
    let (level, message) = if let Some(e) = &st.worker_error {
        (DiagnosticStatus::ERROR, format!("worker stopped: {e}"))
    } else if st.images > 0 && st.camera_infos == 0 {
        (DiagnosticStatus::WARN, "camera_info missing".to_string())
    } else if let Some(BaseChainState::Waiting(why)) = &st.base_chain {
        (
            DiagnosticStatus::WARN,
            format!("waiting for /tf_static: {why}"),
        )
    } else if st.model_errors > 0 {
        (
            DiagnosticStatus::WARN,
            format!("{} model errors", st.model_errors),
        )
    } else if bad_total > 0 {
        (
            DiagnosticStatus::WARN,
            format!("{bad_total} bad input messages"),
        )
    } else if st.images == 0 {
        (DiagnosticStatus::OK, "waiting for images".to_string())
    } else {
        (DiagnosticStatus::OK, "running".to_string())
    };
    DiagnosticArray {
        header: Header {
            stamp: Time::from_nanos(now_ns()),
            frame_id: String::new(),
        },
        status: vec![DiagnosticStatus {
            level,
            name: format!("{}: pipeline", fqn.trim_start_matches('/')),
            message,
            hardware_id: fqn.to_string(),
            values,
        }],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn diagnostics_report_causes_and_levels() {
        let mut st = Stats {
            images: 10,
            ..Default::default()
        };
        st.bad("empty image", "0x0");
        st.bad("empty image", "0x0");
        st.inference_ms.push(3.0);
        let d = diagnostics_message("/dept3r", &st, (30.0, 3.0), 0);
        let s = &d.status[0];
        assert_eq!(s.level, DiagnosticStatus::WARN);
        assert_eq!(s.message, "camera_info missing");
        let get = |k: &str| {
            s.values
                .iter()
                .find(|v| v.key == k)
                .map(|v| v.value.clone())
        };
        assert_eq!(get("bad input: empty image").as_deref(), Some("2"));
        assert_eq!(get("input rate (Hz)").as_deref(), Some("30.00"));
        assert_eq!(get("inference latency p95 (ms)").as_deref(), Some("3.00"));
        assert_eq!(get("end-to-end latency p50 (ms)").as_deref(), Some("n/a"));
    }

    #[test]
    fn stale_camera_info_is_counted_every_time_and_warned_throttled() {
        let mut st = Stats::default();
        st.stale("camera_info too old", "first");
        let first = st.stale_warned.unwrap();
        st.stale("camera_info too old", "second");
        assert_eq!(
            st.stale_warned,
            Some(first),
            "warned twice within the period"
        );
        assert_eq!(st.bad_input["camera_info too old"], 2);
        st.stale_warned = first.checked_sub(STALE_WARN_PERIOD);
        st.stale("camera_info too old", "third");
        assert!(st.stale_warned.unwrap() > first);
    }
}
