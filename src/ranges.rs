//! The allowed range of every count, size, time and threshold a user sets: the `dept3r` flags
//! and the node's parameters read the same table, so both accept the same values and reject
//! the rest with the same message (the value, the range and why the range is what it is).
//!
//! The upper bounds are what the code can finish in reasonable time and memory, not what
//! the types hold: a window of 2^64 frames, a 14000-pixel-wide input or a 10^9-step run would
//! allocate without bound or never return.

use std::fmt;

/// An integer range, optionally restricted to multiples of a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Count {
    /// What the value is, as the message names it (flags and parameters add their own name).
    pub what: &'static str,
    pub min: u64,
    pub max: u64,
    /// Values must be multiples of this (1: any).
    pub multiple_of: u64,
    /// Why the bounds are where they are.
    pub why: &'static str,
}

/// A range of finite reals (NaN and the infinities are always rejected).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Real {
    pub what: &'static str,
    pub min: f64,
    pub max: f64,
    pub why: &'static str,
}

/// A value outside its range; the message names the value, the range and the reason.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RangeError(pub String);

impl fmt::Display for RangeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for RangeError {}

impl Count {
    const fn new(what: &'static str, min: u64, max: u64, why: &'static str) -> Self {
        Count {
            what,
            min,
            max,
            multiple_of: 1,
            why,
        }
    }

    /// The range as written in messages and `--help`: `1..=64` or `14..=1036, a multiple of 14`.
    pub fn describe(&self) -> String {
        if self.multiple_of > 1 {
            format!(
                "{}..={}, a multiple of {}",
                self.min, self.max, self.multiple_of
            )
        } else {
            format!("{}..={}", self.min, self.max)
        }
    }

    pub fn check(&self, v: u64) -> Result<u64, RangeError> {
        if !(self.min..=self.max).contains(&v) || !v.is_multiple_of(self.multiple_of) {
            return Err(RangeError(format!(
                "{} {v} is outside {} ({})",
                self.what,
                self.describe(),
                self.why
            )));
        }
        Ok(v)
    }

    /// [`Count::check`] on a `usize`.
    pub fn check_usize(&self, v: usize) -> Result<usize, RangeError> {
        self.check(v as u64).map(|v| v as usize)
    }

    /// [`Count::check`] on a signed value (the node's integer parameters are i64).
    pub fn check_i64(&self, v: i64) -> Result<i64, RangeError> {
        match u64::try_from(v) {
            Ok(u) => self.check(u).map(|_| v),
            Err(_) => Err(RangeError(format!(
                "{} {v} is outside {} ({})",
                self.what,
                self.describe(),
                self.why
            ))),
        }
    }

    /// Parses and checks a flag value (clap's `value_parser`).
    pub fn parse(&self, s: &str) -> Result<u64, String> {
        let v: u64 = s.trim().parse().map_err(|_| {
            format!(
                "{} {s:?} is not a whole number in {}",
                self.what,
                self.describe()
            )
        })?;
        self.check(v).map_err(|e| e.0)
    }

    pub fn parse_usize(&self, s: &str) -> Result<usize, String> {
        self.parse(s).map(|v| v as usize)
    }
}

impl Real {
    const fn new(what: &'static str, min: f64, max: f64, why: &'static str) -> Self {
        Real {
            what,
            min,
            max,
            why,
        }
    }

    pub fn describe(&self) -> String {
        format!("a finite number in {}..={}", self.min, self.max)
    }

    pub fn check(&self, v: f64) -> Result<f64, RangeError> {
        if !v.is_finite() || v < self.min || v > self.max {
            return Err(RangeError(format!(
                "{} {v} is not {} ({})",
                self.what,
                self.describe(),
                self.why
            )));
        }
        Ok(v)
    }

    pub fn parse(&self, s: &str) -> Result<f64, String> {
        let v: f64 = s
            .trim()
            .parse()
            .map_err(|_| format!("{} {s:?} is not {}", self.what, self.describe()))?;
        self.check(v).map_err(|e| e.0)
    }

    pub fn parse_f32(&self, s: &str) -> Result<f32, String> {
        self.parse(s).map(|v| v as f32)
    }
}

/// Frames per forward pass. The model needs two; 64 frames of VGGT-1B at 518 px already hold
/// ~87k tokens in global attention (tens of GB), and the engine keeps the window in memory.
pub const WINDOW: Count = Count::new(
    "window size",
    2,
    64,
    "the model needs 2 frames; global attention over more than 64 frames does not fit memory",
);

/// Frames between forward passes.
pub const STRIDE: Count = Count::new(
    "stride",
    1,
    64,
    "at least every frame, at most once per largest window",
);

/// Model input width in pixels. The patch grid needs a multiple of the patch size (14); the
/// upper bound is twice VGGT's training size (518): the position embedding is interpolated to
/// the grid, and attention cost grows with the fourth power of the width.
pub const INPUT_WIDTH: Count = Count {
    what: "input width",
    min: 14,
    max: 1036,
    multiple_of: 14,
    why: "whole 14-pixel patches, at most twice VGGT's 518-pixel training size",
};

/// Spacing of the track grid in model-input pixels.
pub const TRACK_STEP: Count = Count::new(
    "track step",
    1,
    1036,
    "at least one pixel, at most the largest input width",
);

/// Queries per track-head run (`--track-chunk`, `track_chunk`).
pub const TRACK_CHUNK: Count = Count::new(
    "track chunk",
    1,
    1 << 20,
    "queries per tracker run; each holds its update-former activations",
);

/// The node's `track_chunk` parameter: 0 is the memory-budget default.
pub const TRACK_CHUNK_PARAM: Count = Count::new(
    "track chunk",
    0,
    1 << 20,
    "queries per tracker run (0: as many as fit the memory budget)",
);

/// Query points one tracker call follows (`dept3r bench tracker --queries`).
pub const TRACK_QUERIES: Count = Count::new(
    "query count",
    1,
    1 << 20,
    "each query is tracked through every frame",
);

/// Frames of one synthetic sequence (`dept3r synth`, training clips): rendering and the
/// ground-truth tracks are linear in the frames, and a sequence is held in memory whole.
pub const SYNTH_FRAMES: Count = Count::new(
    "frame count",
    1,
    1000,
    "a rendered sequence is held in memory whole",
);

/// Frames of one forward pass outside the sliding window (`dept3r infer`, `bench`, an
/// evaluated sequence): the same memory bound as [`WINDOW`], but one frame is allowed.
pub const FORWARD_FRAMES: Count = Count::new(
    "frame count",
    1,
    64,
    "the frames go through the model as one window; more than 64 do not fit memory",
);

/// Model input height in pixels (`dept3r bench`, `infer` inputs): as [`INPUT_WIDTH`].
pub const INPUT_HEIGHT: Count = Count {
    what: "input height",
    ..INPUT_WIDTH
};

/// Side of a synthetic render in pixels.
pub const RENDER_SIDE: Count = Count::new(
    "render size",
    1,
    2048,
    "a frame and its ground truth are held in memory per frame",
);

/// Camera-head refinement iterations (a model config's `camera_head.iterations`).
pub const CAMERA_ITERATIONS: Count = Count::new(
    "camera head iterations",
    1,
    64,
    "each iteration runs the camera trunk again; VGGT uses 4",
);

/// Training steps of one run: the bundled tiny model trains at about one step per second on
/// two cores, so 10^6 steps is already weeks.
pub const TRAIN_STEPS: Count = Count::new(
    "step count",
    1,
    1_000_000,
    "10^6 steps is weeks of training already",
);

/// Held-out sequences per evaluation during training (0: no evaluation).
pub const EVAL_SEQUENCES: Count = Count::new(
    "sequence count",
    0,
    1000,
    "each is a full forward pass per evaluation",
);

/// Synthetic sequences of one `dept3r eval --data synth:N`.
pub const SEQUENCES: Count = Count::new(
    "sequence count",
    1,
    100_000,
    "each is rendered and evaluated; the list of them is built up front",
);

/// Largest frame stride of training clips.
pub const CLIP_STRIDE: Count = Count::new(
    "clip stride",
    1,
    64,
    "frames further apart than 64 share too little of the scene",
);

/// Milliseconds the iceoryx2 publisher stays up after the last output.
pub const LINGER_MS: Count = Count::new(
    "linger time (ms)",
    0,
    60_000,
    "a minute is ample for running consumers to collect the last samples",
);

/// Milliseconds without a sample before `dept3r listen` reports a silent publisher.
pub const DEADLINE_MS: Count = Count::new(
    "deadline (ms)",
    1,
    3_600_000,
    "between a millisecond and an hour",
);

/// Largest MCAP record read into memory, in MiB.
pub const RECORD_LIMIT_MIB: Count = Count::new(
    "record limit (MiB)",
    1,
    4096,
    "a record is read into memory whole",
);

/// Benchmark warm-up and timed runs.
pub const BENCH_RUNS: Count = Count::new("run count", 0, 1000, "each run is a full forward pass");

/// Paired frames queued for the node's worker, and the outputs' history depth.
pub const QUEUE: Count = Count::new("queue size", 1, 1000, "each entry holds a whole image");

/// Poses the odometry path keeps (`path.max_poses`): each is one PoseStamped of ~60 bytes
/// in every `~/path` message.
pub const PATH_POSES: Count = Count::new(
    "path length",
    1,
    1_000_000,
    "every ~/path message carries all of them",
);

/// Points the accumulated map keeps (`map.max_points`).
pub const MAP_POINTS: Count = Count::new(
    "map size",
    1,
    10_000_000,
    "each ~/map message carries all of them, 16 bytes each",
);

/// Voxel edge of the map in odometry units (`map.voxel_size`).
pub const MAP_VOXEL: Real = Real::new(
    "voxel size",
    1e-6,
    1e3,
    "a positive length in odometry units",
);

/// Largest map publication rate, Hz (`map.rate`).
pub const MAP_RATE: Real = Real::new(
    "map rate (Hz)",
    1e-3,
    100.0,
    "at most one map per run, and the node runs far below 100 Hz",
);

/// Confidence under which points are dropped (VGGT's confidence is `1 + exp(x)`, so >= 1 is
/// meaningful; the bound only keeps out nonsense).
pub const CONFIDENCE: Real = Real::new(
    "confidence threshold",
    0.0,
    1e6,
    "the model's confidence is 1 + exp(x)",
);

/// The share of each frame's pixels a quantile confidence filter (`q0.5`) drops.
pub const CONFIDENCE_QUANTILE: Real = Real::new(
    "confidence quantile",
    0.0,
    1.0,
    "the share of each frame's least confident pixels dropped",
);

/// Largest stamp difference for pairing an image with a CameraInfo, seconds.
pub const SYNC_SLOP_S: Real = Real::new(
    "sync slop (s)",
    0.0,
    10.0,
    "images and camera infos further apart than 10 s are not one frame",
);

/// Largest stamp difference between an image and the latest CameraInfo it falls back to, s.
pub const INFO_MAX_AGE_S: Real = Real::new(
    "camera_info max age (s)",
    0.0,
    86400.0,
    "a day; a driver that publishes camera_info once needs a large value",
);

/// Start and end offsets into a bag, seconds (stamps are i64 nanoseconds: ~292 years).
pub const BAG_OFFSET_S: Real = Real::new(
    "bag offset (s)",
    0.0,
    1e9,
    "seconds after the bag's first message; stamps are 64-bit nanoseconds",
);

/// Seconds `dept3r listen` waits for a first sample.
pub const LISTEN_TIMEOUT_S: Real = Real::new("timeout (s)", 0.0, 86_400.0, "at most a day");

/// Frame rate of a synthetic bag.
pub const FPS: Real = Real::new("frame rate", 1e-3, 1000.0, "stamps are nanoseconds apart");

/// A learning rate or its multiplier.
pub const LEARNING_RATE: Real = Real::new(
    "learning rate",
    0.0,
    1.0,
    "Adam steps larger than 1 diverge",
);

pub const FAST_FACTOR: Real = Real::new("fast-group factor", 0.0, 1000.0, "the paper uses 10");

/// A fraction (of steps, of the peak learning rate, a probability).
pub const FRACTION: Real = Real::new("fraction", 0.0, 1.0, "a fraction");

/// A loss weight.
pub const LOSS_WEIGHT: Real = Real::new("loss weight", 0.0, 1e6, "VGGT's weights are 1 to 5");

/// The `--help` line of a range: "(1..=64)".
pub fn help(c: &Count) -> String {
    format!("({})", c.describe())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_name_the_value_and_the_range() {
        assert_eq!(WINDOW.check(8), Ok(8));
        let e = WINDOW.check(u64::MAX).unwrap_err().0;
        assert!(
            e.contains("18446744073709551615") && e.contains("2..=64"),
            "{e}"
        );
        let e = WINDOW.parse("100000000000").unwrap_err();
        assert!(
            e.contains("window size 100000000000") && e.contains("2..=64"),
            "{e}"
        );
        let e = WINDOW.parse("-3").unwrap_err();
        assert!(e.contains("\"-3\"") && e.contains("2..=64"), "{e}");
        assert!(WINDOW.check_i64(-1).unwrap_err().0.contains("-1"));
        assert_eq!(WINDOW.check_i64(64), Ok(64));
    }

    #[test]
    fn input_width_is_whole_patches_up_to_twice_the_training_size() {
        assert_eq!(INPUT_WIDTH.parse_usize("518"), Ok(518));
        assert_eq!(INPUT_WIDTH.parse_usize("1036"), Ok(1036));
        let e = INPUT_WIDTH.parse("14000").unwrap_err();
        assert!(
            e.contains("14000") && e.contains("14..=1036, a multiple of 14"),
            "{e}"
        );
        assert!(INPUT_WIDTH.parse("520").is_err());
        assert!(INPUT_WIDTH.parse("0").is_err());
    }

    #[test]
    fn reals_reject_nan_and_infinity() {
        for s in ["NaN", "nan", "inf", "-inf", "1e400"] {
            let e = BAG_OFFSET_S.parse(s).unwrap_err();
            assert!(e.contains("finite") && e.contains("bag offset"), "{s}: {e}");
        }
        assert!(BAG_OFFSET_S.parse("-1").is_err());
        assert_eq!(BAG_OFFSET_S.parse("2.5"), Ok(2.5));
        assert!(CONFIDENCE.parse_f32("NaN").is_err());
        assert!(SYNC_SLOP_S.parse("11").unwrap_err().contains("0..=10"));
    }

    #[test]
    fn linger_is_at_most_a_minute() {
        assert_eq!(LINGER_MS.parse("0"), Ok(0));
        let e = LINGER_MS.parse(&u64::MAX.to_string()).unwrap_err();
        assert!(e.contains("0..=60000"), "{e}");
    }
}
