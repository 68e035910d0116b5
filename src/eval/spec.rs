//! `--data SPEC`: which sequences to evaluate.

use super::data::EvalSequence;
use crate::synth::SynthConfig;
use std::path::PathBuf;

/// A parsed dataset spec.
#[derive(Debug, Clone, PartialEq)]
pub enum DataSpec {
    /// `synth:N[:seed]`: N held-out synthetic sequences starting at `seed`.
    Synth { count: usize, seed: u64 },
    /// `tapvid3d:DIR`: every `.npz` in DIR (or one `.npz` file).
    TapVid3d(PathBuf),
    /// `tum:DIR`: one TUM RGB-D sequence folder.
    Tum(PathBuf),
    /// `pointodyssey:DIR`: one PointOdyssey sequence folder.
    PointOdyssey(PathBuf),
    /// `synthdir:DIR`: folders written by `dept3r synth` (DIR or its subfolders).
    SynthDir(PathBuf),
}

/// How to cut and size the sequences.
#[derive(Debug, Clone)]
pub struct LoadOptions {
    /// Frames per sequence (the first ones, after the stride).
    pub frames: usize,
    /// Take every `stride`-th frame.
    pub stride: usize,
    /// Model-input width for real datasets (the height keeps the aspect, multiple of 14).
    pub width: usize,
    /// Rendering configuration of synthetic sequences (seed and frames are overridden).
    pub synth: SynthConfig,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self {
            frames: 8,
            stride: 1,
            width: 224,
            synth: SynthConfig::default(),
        }
    }
}

impl std::str::FromStr for DataSpec {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let (kind, rest) = s
            .split_once(':')
            .ok_or_else(|| format!("expected KIND:ARG (synth:N[:seed], synthdir:DIR, tapvid3d:DIR, tum:DIR, pointodyssey:DIR), got {s:?}"))?;
        let path = || {
            if rest.is_empty() {
                Err(format!("{kind}: a path is required"))
            } else {
                Ok(PathBuf::from(rest))
            }
        };
        match kind {
            "synth" => {
                let (n, seed) = match rest.split_once(':') {
                    Some((n, seed)) => (
                        n,
                        seed.parse::<u64>()
                            .map_err(|e| format!("synth: bad seed {seed:?}: {e}"))?,
                    ),
                    None => (rest, super::synth::HELD_OUT_SEED),
                };
                let count: usize = n
                    .parse()
                    .map_err(|e| format!("synth: bad sequence count {n:?}: {e}"))?;
                crate::ranges::SEQUENCES
                    .check_usize(count)
                    .map_err(|e| format!("synth: {e}"))?;
                Ok(Self::Synth { count, seed })
            }
            "tapvid3d" => Ok(Self::TapVid3d(path()?)),
            "tum" => Ok(Self::Tum(path()?)),
            "pointodyssey" => Ok(Self::PointOdyssey(path()?)),
            "synthdir" => Ok(Self::SynthDir(path()?)),
            other => Err(format!(
                "unknown dataset kind {other:?} (synth, synthdir, tapvid3d, tum, pointodyssey)"
            )),
        }
    }
}

/// One sequence to load.
#[derive(Debug, Clone)]
pub enum SequenceRef {
    Synth { seed: u64, index: usize },
    TapVid3d(PathBuf),
    Tum(PathBuf),
    PointOdyssey(PathBuf),
    SynthDir(PathBuf),
}

impl DataSpec {
    /// The sequences of the spec (files are listed, not read yet).
    pub fn list(&self) -> anyhow::Result<Vec<SequenceRef>> {
        Ok(match self {
            DataSpec::Synth { count, seed } => (0..*count)
                .map(|index| SequenceRef::Synth { seed: *seed, index })
                .collect(),
            DataSpec::TapVid3d(p) => super::tapvid3d::list(p)?
                .into_iter()
                .map(SequenceRef::TapVid3d)
                .collect(),
            DataSpec::Tum(p) => vec![SequenceRef::Tum(p.clone())],
            DataSpec::PointOdyssey(p) => vec![SequenceRef::PointOdyssey(p.clone())],
            DataSpec::SynthDir(p) => super::synth::list_dirs(p)?
                .into_iter()
                .map(SequenceRef::SynthDir)
                .collect(),
        })
    }
}

impl SequenceRef {
    pub fn load(&self, opts: &LoadOptions) -> anyhow::Result<EvalSequence> {
        let seq = match self {
            SequenceRef::Synth { seed, index } => {
                let cfg = SynthConfig {
                    frames: opts.frames,
                    ..opts.synth.clone()
                };
                super::synth::load(*seed, *index, &cfg)?
            }
            SequenceRef::TapVid3d(p) => super::tapvid3d::load(p, opts)?,
            SequenceRef::Tum(p) => super::tum::load(p, opts)?,
            SequenceRef::PointOdyssey(p) => super::pointodyssey::load(p, opts)?,
            SequenceRef::SynthDir(p) => super::synth::load_dir(p, opts.frames)?,
        };
        seq.check()?;
        Ok(seq)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_every_kind_and_rejects_bad_specs() {
        assert_eq!(
            "synth:4".parse::<DataSpec>(),
            Ok(DataSpec::Synth {
                count: 4,
                seed: super::super::synth::HELD_OUT_SEED
            })
        );
        assert_eq!(
            "synth:2:17".parse::<DataSpec>(),
            Ok(DataSpec::Synth { count: 2, seed: 17 })
        );
        assert_eq!(
            "tum:/d/rgbd_dataset_freiburg1_xyz".parse::<DataSpec>(),
            Ok(DataSpec::Tum("/d/rgbd_dataset_freiburg1_xyz".into()))
        );
        assert!(matches!(
            "pointodyssey:x".parse::<DataSpec>(),
            Ok(DataSpec::PointOdyssey(_))
        ));
        assert!(matches!(
            "tapvid3d:x".parse::<DataSpec>(),
            Ok(DataSpec::TapVid3d(_))
        ));
        for bad in [
            "synth",
            "synth:0",
            "synth:x",
            "synth:2:y",
            "tum:",
            "kitti:x",
        ] {
            assert!(bad.parse::<DataSpec>().is_err(), "{bad}");
        }
    }
}
