//! The network behind the pipeline's [`WindowModel`] trait.

use super::{DensePrediction, WindowInput, WindowModel};
use crate::model::Dept3r;

/// A loaded network and the input width the pipeline resizes frames to.
pub struct NetworkModel {
    model: Dept3r,
    input_width: usize,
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
        Ok(Self { model, input_width })
    }

    pub fn network(&self) -> &Dept3r {
        &self.model
    }
}

impl WindowModel for NetworkModel {
    fn predict(&mut self, input: &WindowInput) -> anyhow::Result<DensePrediction> {
        let ks: Vec<nalgebra::Matrix3<f64>> = input
            .intrinsics
            .iter()
            .map(|k| nalgebra::Matrix3::from_fn(|r, c| k[r][c]))
            .collect();
        self.model.predict_dense(
            &input.images,
            (input.frames, input.height, input.width),
            Some(&ks),
            input.query,
        )
    }

    fn has_motion(&self) -> bool {
        self.model.has_motion()
    }

    fn input_width(&self) -> usize {
        self.input_width
    }
}
