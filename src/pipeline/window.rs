//! The sliding window: the last N frames, a model run every K new frames once it is full.
//!
//! Waiting for a full window (rather than running on 1, 2, .. frames at start-up) keeps the
//! model's input length fixed, which is what it was trained and benchmarked with; a reset (new
//! resolution or intrinsics) empties it and the warm-up starts again.

use super::PipelineError;
use std::collections::VecDeque;

/// A bounded window of frames with a run stride.
#[derive(Debug, Clone)]
pub struct SlidingWindow<F> {
    size: usize,
    stride: usize,
    frames: VecDeque<F>,
    since_run: usize,
    has_run: bool,
}

impl<F> SlidingWindow<F> {
    /// A window of `size` frames (at least 2: one forward pass needs a reference and a query)
    /// that runs every `stride` frames (at least 1).
    pub fn new(size: usize, stride: usize) -> Result<Self, PipelineError> {
        if size < 2 {
            return Err(PipelineError::Config(format!(
                "window size {size} is too small: the model needs at least 2 frames"
            )));
        }
        if stride == 0 {
            return Err(PipelineError::Config(
                "window stride 0 is invalid: it must be at least 1".into(),
            ));
        }
        Ok(SlidingWindow {
            size,
            stride,
            frames: VecDeque::with_capacity(size),
            since_run: 0,
            has_run: false,
        })
    }

    /// Adds the newest frame (dropping the oldest when full); returns true when the model should
    /// run on the window now.
    pub fn push(&mut self, frame: F) -> bool {
        if self.frames.len() == self.size {
            self.frames.pop_front();
        }
        self.frames.push_back(frame);
        self.since_run += 1;
        let due =
            self.frames.len() == self.size && (!self.has_run || self.since_run >= self.stride);
        if due {
            self.since_run = 0;
            self.has_run = true;
        }
        due
    }

    /// Frames, oldest first.
    pub fn frames(&self) -> &VecDeque<F> {
        &self.frames
    }

    /// Frames, oldest first, to update in place.
    pub fn frames_mut(&mut self) -> &mut VecDeque<F> {
        &mut self.frames
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    pub fn size(&self) -> usize {
        self.size
    }

    /// Empties the window; the next run waits for it to fill again.
    pub fn reset(&mut self) {
        self.frames.clear();
        self.since_run = 0;
        self.has_run = false;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn runs_when_full_then_every_stride() {
        let mut w = SlidingWindow::new(3, 2).unwrap();
        let runs: Vec<usize> = (0..10).filter(|&i| w.push(i)).collect();
        assert_eq!(runs, [2, 4, 6, 8]);
        assert_eq!(w.frames().iter().copied().collect::<Vec<_>>(), [7, 8, 9]);
    }

    #[test]
    fn reset_waits_for_a_full_window_again() {
        let mut w = SlidingWindow::new(2, 1).unwrap();
        assert!(!w.push(0));
        assert!(w.push(1));
        assert!(w.push(2));
        w.reset();
        assert!(w.is_empty());
        assert!(!w.push(3));
        assert!(w.push(4));
    }

    #[test]
    fn invalid_settings_are_errors() {
        assert!(matches!(
            SlidingWindow::<u8>::new(1, 1),
            Err(PipelineError::Config(_))
        ));
        assert!(SlidingWindow::<u8>::new(4, 0).is_err());
    }
}
