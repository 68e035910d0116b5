//! The model's outputs as plain host arrays, for the consumers that do not work with tensors
//! (the ROS pipeline, the evaluation, the IPC publishers). One conversion, shared by all.

use anyhow::Context;
use candle_core::{DType, Tensor};
use nalgebra::{Matrix3, Matrix3x4};

use super::Dept3r;

/// One window's predictions for batch item 0, row-major host buffers.
#[derive(Clone, Debug, Default)]
pub struct DensePrediction {
    pub frames: usize,
    pub height: usize,
    pub width: usize,
    /// Camera-from-world per frame (world = frame 0's camera, OpenCV axes).
    pub extrinsics: Vec<Matrix3x4<f64>>,
    /// Predicted intrinsics per frame, model-input pixels.
    pub intrinsics: Vec<Matrix3<f64>>,
    /// [S, H, W]
    pub depth: Vec<f32>,
    /// [S, H, W]
    pub depth_conf: Vec<f32>,
    /// [S, H, W, 3]
    pub world_points: Vec<f32>,
    /// [S, H, W]
    pub world_points_conf: Vec<f32>,
    /// [S, H, W, 3] M_{t->query}, when the model has a motion head.
    pub motion: Option<Vec<f32>>,
    /// [S, H, W]
    pub motion_conf: Option<Vec<f32>>,
}

fn host(t: &Tensor) -> anyhow::Result<Vec<f32>> {
    Ok(t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?)
}

impl Dept3r {
    /// One forward pass on host data: `images` [S, 3, H, W] in [0, 1], optional model-input
    /// intrinsics per frame, query frame index.
    pub fn predict_dense(
        &self,
        images: &[f32],
        (frames, height, width): (usize, usize, usize),
        intrinsics: Option<&[Matrix3<f64>]>,
        query: usize,
    ) -> anyhow::Result<DensePrediction> {
        let expected = frames * 3 * height * width;
        anyhow::ensure!(
            images.len() == expected,
            "image buffer holds {} values, expected {frames}x3x{height}x{width} = {expected}",
            images.len()
        );
        let dev = self.device().clone();
        let t = Tensor::from_slice(images, (frames, 3, height, width), &dev)?;
        let k = match intrinsics {
            Some(ks) => {
                anyhow::ensure!(
                    ks.len() == frames,
                    "{} intrinsics for {frames} frame(s)",
                    ks.len()
                );
                let flat: Vec<f32> = ks
                    .iter()
                    .flat_map(|k| (0..9).map(move |i| k[(i / 3, i % 3)] as f32))
                    .collect();
                Some(Tensor::from_vec(flat, (frames, 3, 3), &dev)?)
            }
            None => None,
        };
        let out = self.forward(&t, k.as_ref(), query)?;
        let ext = host(&out.extrinsics)?;
        let intr = host(&out.intrinsics)?;
        Ok(DensePrediction {
            frames,
            height,
            width,
            extrinsics: ext
                .chunks(12)
                .map(|c| {
                    Matrix3x4::from_row_slice(&c.iter().map(|v| *v as f64).collect::<Vec<_>>())
                })
                .collect(),
            intrinsics: intr
                .chunks(9)
                .map(|c| Matrix3::from_row_slice(&c.iter().map(|v| *v as f64).collect::<Vec<_>>()))
                .collect(),
            depth: host(&out.depth)?,
            depth_conf: host(&out.depth_conf)?,
            world_points: host(&out.world_points)?,
            world_points_conf: host(&out.world_points_conf)?,
            motion: out
                .motion
                .as_ref()
                .map(host)
                .transpose()
                .context("motion")?,
            motion_conf: out
                .motion_conf
                .as_ref()
                .map(host)
                .transpose()
                .context("motion conf")?,
        })
    }
}
