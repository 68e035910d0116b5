//! The network behind the pipeline's [`WindowModel`] trait.

use super::{DensePrediction, WindowInput, WindowModel};
use crate::model::Dept3r;

/// A loaded network and the input width the pipeline resizes frames to.
pub struct NetworkModel {
    model: Dept3r,
    input_width: usize,
    /// Queries per track-head run (the model's memory-budget default when `None`).
    track_chunk: Option<usize>,
}

impl NetworkModel {
    /// `input_width` defaults to the config's `img_size` (518 for VGGT-1B); it must be a
    /// multiple of the patch size.
    pub fn new(model: Dept3r, input_width: Option<usize>) -> anyhow::Result<Self> {
        let p = model.config().patch_size;
        let input_width = input_width.unwrap_or(model.config().img_size);
        anyhow::ensure!(
            input_width >= p && input_width.is_multiple_of(p),
            "model input width {input_width} must be a positive multiple of the patch size {p}"
        );
        Ok(Self {
            model,
            input_width,
            track_chunk: None,
        })
    }

    pub fn network(&self) -> &Dept3r {
        &self.model
    }

    /// Queries per track-head run; chunks see only their own tracks in the tracker's space
    /// attention, so the result is upstream's only when all queries fit in one.
    pub fn set_track_chunk(&mut self, chunk: Option<usize>) {
        self.track_chunk = chunk;
    }
}

impl WindowModel for NetworkModel {
    fn predict(&mut self, input: &WindowInput) -> anyhow::Result<DensePrediction> {
        let ks: Vec<nalgebra::Matrix3<f64>> = input
            .intrinsics
            .iter()
            .map(|k| nalgebra::Matrix3::from_fn(|r, c| k[r][c]))
            .collect();
        let track =
            input
                .track_queries
                .as_deref()
                .map(|queries| crate::model::dense::TrackRequest {
                    queries,
                    chunk: self.track_chunk,
                });
        self.model.predict_dense_with(
            &input.images,
            (input.frames, input.height, input.width),
            Some(&ks),
            input.query,
            track,
        )
    }

    fn has_tracker(&self) -> bool {
        self.model.has_tracker()
    }

    fn has_motion(&self) -> bool {
        self.model.has_motion()
    }

    fn input_width(&self) -> usize {
        self.input_width
    }
}
