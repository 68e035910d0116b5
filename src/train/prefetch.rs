//! The next training clip, rendered on its own thread while the current step runs, and the
//! time a run's steps spend in each of their parts.
//!
//! Rendering a clip (ray casting, the dense ground truth, augmentation) is a few per cent of a
//! one-thread step, and more of a two-thread one, where the model's ops leave gaps that a
//! second thread can fill. A clip is a function of the data seed and the step alone, so a
//! prefetched clip is the clip the step would have rendered itself.

use std::thread::JoinHandle;

use super::data::{sample, Sample, SampleConfig};
use super::phase::Phase;

/// A clip being rendered for a given step and phase.
pub struct NextClip {
    step: usize,
    phase: Phase,
    clip: Clip,
}

enum Clip {
    Rendering(JoinHandle<anyhow::Result<Sample>>),
    /// No thread could be started, so the clip was rendered on the caller's.
    Rendered(Box<anyhow::Result<Sample>>),
}

impl NextClip {
    /// Starts rendering the clip of `step` in `phase` on a new thread.
    pub fn render(
        data_seed: u64,
        step: usize,
        cfg: SampleConfig,
        phase: Phase,
        patch: usize,
    ) -> Self {
        let thread_cfg = cfg.clone();
        let spawned = std::thread::Builder::new()
            .name(format!("clip-{step}"))
            .spawn(move || sample(data_seed, step as u64, &thread_cfg, phase, patch));
        let clip = match spawned {
            Ok(handle) => Clip::Rendering(handle),
            Err(_) => Clip::Rendered(Box::new(sample(data_seed, step as u64, &cfg, phase, patch))),
        };
        Self { step, phase, clip }
    }

    /// The clip, when it is the one of `step` in `phase` (`None` for another step or phase:
    /// the caller renders its own). A render that failed is that error; one that panicked
    /// is an error too.
    pub fn take(self, step: usize, phase: Phase) -> anyhow::Result<Option<Sample>> {
        let clip = match self.clip {
            Clip::Rendering(handle) => match handle.join() {
                Ok(clip) => clip?,
                Err(_) => anyhow::bail!("rendering the clip of step {} panicked", self.step),
            },
            Clip::Rendered(clip) => (*clip)?,
        };
        Ok((self.step == step && self.phase == phase).then_some(clip))
    }
}

/// Wall seconds of a run's steps by part, summed over the steps this process ran.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepTimes {
    pub steps: usize,
    /// Waiting for the clip and building its tensors.
    pub data: f64,
    pub forward: f64,
    pub losses: f64,
    pub backward: f64,
    /// Gradient clipping and the Adam update.
    pub optimiser: f64,
}

impl StepTimes {
    pub fn total(&self) -> f64 {
        self.data + self.forward + self.losses + self.backward + self.optimiser
    }

    /// One line: the mean milliseconds per step of each part and its share.
    pub fn summary(&self) -> String {
        let n = self.steps.max(1) as f64;
        let total = self.total().max(1e-12);
        let part = |name: &str, s: f64| {
            format!("{name} {:.0} ms ({:.0}%)", 1e3 * s / n, 100.0 * s / total)
        };
        format!(
            "per step over {} steps: {}, {}, {}, {}, {}",
            self.steps,
            part("data", self.data),
            part("forward", self.forward),
            part("losses", self.losses),
            part("backward", self.backward),
            part("optimiser", self.optimiser)
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> SampleConfig {
        SampleConfig {
            width: 56,
            height: 42,
            min_frames: 2,
            max_frames: 3,
            ..SampleConfig::default()
        }
    }

    #[test]
    fn a_prefetched_clip_is_the_clip_the_step_renders() {
        let cfg = tiny();
        let want = sample(7, 3, &cfg, Phase::Motion, 14).unwrap();
        let got = NextClip::render(7, 3, cfg.clone(), Phase::Motion, 14)
            .take(3, Phase::Motion)
            .unwrap()
            .expect("the same step and phase");
        assert_eq!(got.scene_seed, want.scene_seed);
        assert_eq!(got.query, want.query);
        assert_eq!(got.images, want.images);
        assert_eq!(got.motion, want.motion);
    }

    #[test]
    fn a_clip_for_another_step_or_phase_is_not_used() {
        let cfg = tiny();
        let other_step = NextClip::render(7, 3, cfg.clone(), Phase::Motion, 14);
        assert!(other_step.take(4, Phase::Motion).unwrap().is_none());
        let other_phase = NextClip::render(7, 3, cfg, Phase::Motion, 14);
        assert!(other_phase
            .take(3, Phase::Reconstruction)
            .unwrap()
            .is_none());
    }

    #[test]
    fn the_summary_gives_each_part_per_step_and_its_share() {
        let t = StepTimes {
            steps: 2,
            data: 0.2,
            forward: 0.6,
            losses: 0.2,
            backward: 0.8,
            optimiser: 0.2,
        };
        let s = t.summary();
        assert!(s.contains("over 2 steps"), "{s}");
        assert!(s.contains("forward 300 ms (30%)"), "{s}");
        assert!(s.contains("backward 400 ms (40%)"), "{s}");
    }
}
