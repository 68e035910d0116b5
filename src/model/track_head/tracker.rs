//! VGGT's `BaseTrackerPredictor`: iterative refinement of 2D tracks on feature maps.
//!
//! Each iteration looks up the correlation of every track's feature with the pyramid around
//! its current position (without building the correlation volume,
//! [`crate::kernels::FeaturePyramid`]), embeds it with the flow from the query and the
//! track's feature, and lets the update-former predict a coordinate and a feature update.
//! Frame 0 (the query frame) stays pinned to the query.

use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use super::embeddings::{flow_embedding, sampled_grid_embedding};
use super::update_former::UpdateFormer;
use crate::kernels::{Backend, FeaturePyramid};
use crate::model::config::TrackHeadConfig;
use crate::model::layers::{linear, CastLinear, LayerNorm, Mlp};

/// One batch item's tracks: coordinates in image pixels.
pub struct TrackerOutput {
    /// Coordinates after each iteration, each [S, N, 2] row-major.
    pub coords: Vec<Vec<[f32; 2]>>,
    /// [S, N] sigmoid visibility.
    pub vis: Vec<f32>,
    /// [S, N] sigmoid confidence.
    pub conf: Vec<f32>,
}

#[derive(Clone, Debug)]
pub struct Tracker {
    cfg: TrackHeadConfig,
    fmap_norm: LayerNorm,
    corr_mlp: Mlp,
    /// [2, transformer_dim]: the query frame's token and the other frames'.
    query_ref_token: Tensor,
    updateformer: UpdateFormer,
    /// `GroupNorm(1, C)` on [rows, C]: a LayerNorm over C with per-channel affine.
    ffeat_norm: LayerNorm,
    ffeat_updater: CastLinear,
    vis_predictor: CastLinear,
    conf_predictor: CastLinear,
}

impl Tracker {
    pub fn new(vb: VarBuilder, cfg: &TrackHeadConfig, backend: Backend) -> Result<Self> {
        let c = cfg.features;
        let corr_in = cfg.corr_levels * cfg.taps();
        Ok(Self {
            cfg: cfg.clone(),
            fmap_norm: LayerNorm::new(vb.pp("fmap_norm"), c, 1e-5, backend)?,
            corr_mlp: Mlp::new(vb.pp("corr_mlp"), corr_in, cfg.hidden_size, c, backend)?,
            query_ref_token: vb
                .get((1, 2, cfg.transformer_dim()), "query_ref_token")?
                .reshape((2, cfg.transformer_dim()))?,
            updateformer: UpdateFormer::new(vb.pp("updateformer"), cfg, backend)?,
            ffeat_norm: LayerNorm::new(vb.pp("ffeat_norm"), c, 1e-5, backend)?,
            ffeat_updater: CastLinear::new(linear(vb.pp("ffeat_updater.0"), c, c, true)?, backend),
            vis_predictor: CastLinear::new(linear(vb.pp("vis_predictor.0"), c, 1, true)?, backend),
            conf_predictor: CastLinear::new(
                linear(vb.pp("conf_predictor.0"), c, 1, true)?,
                backend,
            ),
        })
    }

    /// The LayerNorm-ed maps of one batch item, channels-last, as a pyramid. `fmaps` is
    /// [S, C, H, W].
    pub fn pyramid(&self, fmaps: &Tensor) -> anyhow::Result<FeaturePyramid> {
        let (s, c, h, w) = fmaps.dims4()?;
        let normed = self
            .fmap_norm
            .forward(&fmaps.permute((0, 2, 3, 1))?.contiguous()?)?;
        let host = normed
            .to_device(&Device::Cpu)?
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        FeaturePyramid::new(host, (s, h, w, c), self.cfg.corr_levels).map_err(anyhow::Error::msg)
    }

    /// Tracks `queries` (x, y image pixels of frame 0) through the pyramid's frames, `iters`
    /// times refined. Exact for any number of queries: the update-former's space attention
    /// sees all of them.
    pub fn track(
        &self,
        pyramid: &FeaturePyramid,
        queries: &[[f32; 2]],
        iters: usize,
        device: &Device,
    ) -> anyhow::Result<TrackerOutput> {
        let cfg = &self.cfg;
        let s = pyramid.frames();
        let n = queries.len();
        let c = cfg.features;
        let stride = cfg.stride as f32;
        let (fh, fw) = pyramid.level_size(0);
        let query_feat: Vec<[f32; 2]> = queries
            .iter()
            .map(|q| [q[0] / stride, q[1] / stride])
            .collect();
        // coords [N, S] (track-major, the update-former's layout), in feature-map pixels.
        let mut coords: Vec<[f32; 2]> = query_feat
            .iter()
            .flat_map(|q| std::iter::repeat_n(*q, s))
            .collect();
        let query_track_feat = pyramid.sample_border(0, &query_feat); // [N, C]
        let mut track_feats = Tensor::from_vec(query_track_feat, (n, 1, c), device)?
            .broadcast_as((n, s, c))?
            .contiguous()?;
        // The position embedding of the (pinned) query pixel, and the frame tokens: constant.
        let pos = sampled_grid_embedding(cfg.transformer_dim(), (fh, fw), &query_feat);
        let pos = Tensor::from_vec(pos, (n, 1, cfg.transformer_dim()), device)?;
        let mut rows = vec![self.query_ref_token.narrow(0, 0, 1)?];
        if s > 1 {
            rows.push(
                self.query_ref_token
                    .narrow(0, 1, 1)?
                    .broadcast_as((s - 1, cfg.transformer_dim()))?
                    .contiguous()?,
            );
        }
        let ref_tokens = Tensor::cat(&rows, 0)?.to_device(device)?;
        let bias = pos.broadcast_add(&ref_tokens.unsqueeze(0)?)?; // [N, S, D]
        let mut all_coords = Vec::with_capacity(iters);
        for _ in 0..iters {
            let feats_host = track_feats
                .to_device(&Device::Cpu)?
                .flatten_all()?
                .to_vec1::<f32>()?;
            let corr = pyramid.correlate(&feats_host, &coords, cfg.corr_radius);
            let corr = Tensor::from_vec(corr, (n, s, cfg.corr_levels * cfg.taps()), device)?;
            let corr = self.corr_mlp.forward(&corr)?;
            let flows: Vec<[f32; 2]> = coords
                .chunks(s)
                .flat_map(|track| {
                    let q = track[0];
                    track.iter().map(move |p| [p[0] - q[0], p[1] - q[1]])
                })
                .collect();
            let flow_emb = flow_embedding(&flows, c / 2, cfg.max_scale as f32);
            let flow_emb = Tensor::from_vec(flow_emb, (n, s, c + 4), device)?;
            let x = Tensor::cat(&[&flow_emb, &corr, &track_feats], D::Minus1)?;
            let x = (x + &bias)?;
            let delta = self.updateformer.forward(&x)?; // [N, S, C + 2]
            let delta_coords = delta
                .narrow(D::Minus1, 0, 2)?
                .to_device(&Device::Cpu)?
                .flatten_all()?
                .to_vec1::<f32>()?;
            let delta_feats = delta.narrow(D::Minus1, 2, c)?.contiguous()?;
            let update = self
                .ffeat_updater
                .forward_gelu(&self.ffeat_norm.forward(&delta_feats)?)?;
            track_feats = (update + &track_feats)?;
            for (i, p) in coords.iter_mut().enumerate() {
                if i % s == 0 {
                    // Frame 0 stays the query.
                    continue;
                }
                p[0] += delta_coords[2 * i];
                p[1] += delta_coords[2 * i + 1];
            }
            all_coords.push(to_frame_major(&coords, s, stride));
        }
        let head = |lin: &CastLinear| -> anyhow::Result<Vec<f32>> {
            let v = candle_nn::ops::sigmoid(&lin.forward(&track_feats)?.squeeze(D::Minus1)?)?
                .t()?
                .contiguous()?
                .to_device(&Device::Cpu)?
                .flatten_all()?
                .to_vec1::<f32>()?;
            Ok(v)
        };
        Ok(TrackerOutput {
            coords: all_coords,
            vis: head(&self.vis_predictor)?,
            conf: head(&self.conf_predictor)?,
        })
    }
}

/// [N, S] feature-map coordinates to [S, N] image pixels.
fn to_frame_major(coords: &[[f32; 2]], s: usize, stride: f32) -> Vec<[f32; 2]> {
    let n = coords.len() / s;
    let mut out = vec![[0f32; 2]; coords.len()];
    for i in 0..n {
        for f in 0..s {
            let p = coords[i * s + f];
            out[f * n + i] = [p[0] * stride, p[1] * stride];
        }
    }
    out
}
