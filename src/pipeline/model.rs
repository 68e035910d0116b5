//! The network behind the pipeline's [`WindowModel`] trait.

use super::{WindowInput, WindowModel, WindowPrediction};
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

fn to_array<const R: usize, const C: usize>(m: impl Fn(usize, usize) -> f64) -> [[f64; C]; R] {
    std::array::from_fn(|r| std::array::from_fn(|c| m(r, c)))
}

impl WindowModel for NetworkModel {
    fn predict(&mut self, input: &WindowInput) -> anyhow::Result<WindowPrediction> {
        let ks: Vec<nalgebra::Matrix3<f64>> = input
            .intrinsics
            .iter()
            .map(|k| nalgebra::Matrix3::from_fn(|r, c| k[r][c]))
            .collect();
        let p = self.model.predict_dense(
            &input.images,
            (input.frames, input.height, input.width),
            Some(&ks),
            input.query,
        )?;
        Ok(WindowPrediction {
            extrinsics: p
                .extrinsics
                .iter()
                .map(|e| to_array(|r, c| e[(r, c)]))
                .collect(),
            intrinsics: p
                .intrinsics
                .iter()
                .map(|k| to_array(|r, c| k[(r, c)]))
                .collect(),
            depth: p.depth,
            depth_conf: p.depth_conf,
            world_points: p.world_points,
            world_points_conf: p.world_points_conf,
            motion: p.motion,
            motion_conf: p.motion_conf,
        })
    }

    fn has_motion(&self) -> bool {
        self.model.has_motion()
    }

    fn input_width(&self) -> usize {
        self.input_width
    }
}
