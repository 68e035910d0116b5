//! The network as an evaluation [`Predictor`].

use super::predictor::{Predictor, SequenceInput, SequencePrediction};
use crate::model::Dept3r;

impl Predictor for Dept3r {
    fn predict(&self, input: &SequenceInput) -> anyhow::Result<SequencePrediction> {
        let p = self.predict_dense(
            &input.images,
            (input.frames, input.height, input.width),
            input.intrinsics.as_deref(),
            input.query,
        )?;
        Ok(SequencePrediction {
            world_points: p.world_points,
            world_points_conf: p.world_points_conf,
            motion: p.motion,
            depth: Some(p.depth),
            extrinsics: Some(p.extrinsics),
            intrinsics: Some(p.intrinsics),
        })
    }

    fn has_motion(&self) -> bool {
        Dept3r::has_motion(self)
    }
}
