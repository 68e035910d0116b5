//! VGGT's track head: a feature-only DPT head (maps at half the image size, no position
//! embedding) and the iterative tracker. Given query pixels of frame 0, it predicts their 2D
//! positions in every frame, a visibility and a confidence. Inference only.
//!
//! Queries run in chunks ([`TrackOptions::chunk`]). The tracker's space attention mixes all
//! tracks of one call through its virtual tracks, so chunks change the result: it is exact
//! (upstream's) when all queries fit in one chunk.

mod embeddings;
mod tracker;
mod update_former;

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use candle_nn::VarBuilder;

use super::config::{ModelConfig, TrackHeadConfig};
use super::dpt::{DptHead, DptSpec};
use crate::kernels::Backend;
use tracker::Tracker;

/// Bytes of update-former activations one chunk of queries may take, by default, by
/// [`TrackHead::chunk_for_budget`]'s estimate: for VGGT-1B's head 35,853 queries at S = 4 and
/// 14,341 at S = 10 (a larger chunk is exact for more queries and costs more memory).
pub const DEFAULT_CHUNK_BUDGET: usize = 4 << 30;

/// How a forward pass tracks.
#[derive(Clone, Debug, Default)]
pub struct TrackOptions {
    /// Refinement iterations (the config's `iters` when `None`).
    pub iters: Option<usize>,
    /// Queries per tracker run; from [`DEFAULT_CHUNK_BUDGET`] when `None`.
    pub chunk: Option<usize>,
    /// Keep the feature maps in the output (parity tests).
    pub keep_feature_maps: bool,
}

/// The track head's predictions for N queries over S frames.
pub struct TrackPredictions {
    /// [B, S, N, 2] image pixels (x, y) after the last iteration; frame 0 is the query.
    pub track: Tensor,
    /// One [B, S, N, 2] per iteration (the last equals `track`).
    pub track_list: Vec<Tensor>,
    /// [B, S, N] in (0, 1).
    pub vis: Tensor,
    /// [B, S, N] in (0, 1).
    pub conf: Tensor,
    /// [B, S, C, H/2, W/2] when asked for.
    pub feature_maps: Option<Tensor>,
}

#[derive(Clone, Debug)]
pub struct TrackHead {
    cfg: TrackHeadConfig,
    feature_extractor: DptHead,
    tracker: Tracker,
}

impl TrackHead {
    pub fn new(vb: VarBuilder, model: &ModelConfig, backend: Backend) -> anyhow::Result<Self> {
        let cfg = model
            .track_head
            .clone()
            .context("the model config has no track_head section")?;
        let spec = DptSpec {
            dim_in: model.head_dim_in(),
            patch: model.patch_size,
            features: cfg.features,
            out_channels: cfg.out_channels,
            layer_idx: cfg.intermediate_layer_idx,
        };
        Ok(Self {
            feature_extractor: DptHead::feature_extractor(
                vb.pp("feature_extractor"),
                spec,
                2,
                backend,
            )?,
            tracker: Tracker::new(vb.pp("tracker"), &cfg, backend)?,
            cfg,
        })
    }

    pub fn config(&self) -> &TrackHeadConfig {
        &self.cfg
    }

    /// Queries per tracker run that fit `budget` bytes of update-former activations at `frames`
    /// frames (at least 1).
    pub fn chunk_for_budget(&self, frames: usize, budget: usize) -> usize {
        let c = &self.cfg;
        let mlp = (c.hidden_size as f64 * c.mlp_ratio) as usize;
        // Per query and frame, the live activations of one block: tokens, normed copies, qkv,
        // the MLP's hidden layer, plus the correlation features and the input tokens.
        let floats =
            8 * c.hidden_size + 2 * mlp + c.corr_levels * c.taps() + 2 * c.transformer_dim();
        (budget / (frames.max(1) * floats * 4)).max(1)
    }

    /// Checks that an `h` x `w` model input can be tracked on, naming what is short.
    pub fn check_image_size(&self, h: usize, w: usize, patch: usize) -> anyhow::Result<()> {
        let need = 1usize << (self.cfg.corr_levels - 1);
        let fh = self.cfg.feature_side(h, patch);
        let fw = self.cfg.feature_side(w, patch);
        if fh < need || fw < need {
            bail!(
                "a {w}x{h} input gives {fw}x{fh} track feature maps; the track head's {} correlation levels need H/2 and W/2 of at least {need} (an input of at least {}x{} pixels)",
                self.cfg.corr_levels,
                2 * need,
                2 * need
            );
        }
        Ok(())
    }

    /// Tracks `queries` [B, N, 2] (x, y pixels of frame 0 of the `h` x `w` input).
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        levels: &[Option<Tensor>],
        patch_start: usize,
        (h, w): (usize, usize),
        patch: usize,
        frames: usize,
        dpt_chunk: usize,
        queries: &Tensor,
        opts: &TrackOptions,
    ) -> anyhow::Result<TrackPredictions> {
        self.check_image_size(h, w, patch)?;
        let maps = self.feature_extractor.forward_features(
            levels,
            patch_start,
            (h, w),
            frames,
            dpt_chunk,
        )?; // [B, S, C, h, w]
        self.track_maps_here(maps, (h, w), queries, opts)
    }

    /// The track head with random weights (benchmarks).
    pub fn random(model: &ModelConfig, device: &Device) -> anyhow::Result<Self> {
        let vb = VarBuilder::from_backend(
            Box::new(super::loading::RandomBackend { seed: 0 }),
            candle_core::DType::F32,
            device.clone(),
        );
        Self::new(vb.pp("track_head"), model, Backend::select(device, false))
    }

    /// The tracker alone on feature maps `maps` [B, S, C, h/2, w/2] of an `h` x `w` input.
    pub fn track_maps(
        &self,
        maps: Tensor,
        hw: (usize, usize),
        queries: &Tensor,
        opts: &TrackOptions,
    ) -> anyhow::Result<TrackPredictions> {
        if maps.device().is_cpu() {
            crate::kernels::on_pool(|| self.track_maps_here(maps, hw, queries, opts))
        } else {
            self.track_maps_here(maps, hw, queries, opts)
        }
    }

    fn track_maps_here(
        &self,
        maps: Tensor,
        (h, w): (usize, usize),
        queries: &Tensor,
        opts: &TrackOptions,
    ) -> anyhow::Result<TrackPredictions> {
        let frames = maps.dim(1)?;
        let (b, n, two) = queries.dims3()?;
        if two != 2 {
            bail!("query points must be [N, 2] (x, y), got a last axis of {two}");
        }
        let host: Vec<f32> = queries
            .to_device(&Device::Cpu)?
            .to_dtype(candle_core::DType::F32)?
            .flatten_all()?
            .to_vec1()?;
        let points: Vec<[f32; 2]> = host.chunks(2).map(|p| [p[0], p[1]]).collect();
        check_queries(&points, h, w)?;
        let iters = opts.iters.unwrap_or(self.cfg.iters);
        if iters == 0 {
            bail!("track iterations must be at least 1");
        }
        let chunk = opts
            .chunk
            .unwrap_or_else(|| self.chunk_for_budget(frames, DEFAULT_CHUNK_BUDGET))
            .max(1);
        let device = maps.device().clone();
        let mut per_iter: Vec<Vec<f32>> = vec![Vec::with_capacity(b * frames * n * 2); iters];
        let mut vis = Vec::with_capacity(b * frames * n);
        let mut conf = Vec::with_capacity(b * frames * n);
        for item in 0..b {
            let pyramid = self.tracker.pyramid(&maps.get(item)?)?;
            let item_points = &points[item * n..(item + 1) * n];
            // [S, N] rows per iteration, assembled from the chunks.
            let mut item_iters = vec![vec![[0f32; 2]; frames * n]; iters];
            let mut item_vis = vec![0f32; frames * n];
            let mut item_conf = vec![0f32; frames * n];
            let mut start = 0;
            while start < n {
                let len = chunk.min(n - start);
                let out = self.tracker.track(
                    &pyramid,
                    &item_points[start..start + len],
                    iters,
                    &device,
                )?;
                for f in 0..frames {
                    for (it, coords) in out.coords.iter().enumerate() {
                        item_iters[it][f * n + start..f * n + start + len]
                            .copy_from_slice(&coords[f * len..(f + 1) * len]);
                    }
                    item_vis[f * n + start..f * n + start + len]
                        .copy_from_slice(&out.vis[f * len..(f + 1) * len]);
                    item_conf[f * n + start..f * n + start + len]
                        .copy_from_slice(&out.conf[f * len..(f + 1) * len]);
                }
                start += len;
            }
            for (dst, src) in per_iter.iter_mut().zip(&item_iters) {
                dst.extend(src.iter().flatten());
            }
            vis.extend(item_vis);
            conf.extend(item_conf);
        }
        let track_list = per_iter
            .into_iter()
            .map(|v| Tensor::from_vec(v, (b, frames, n, 2), &device))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(TrackPredictions {
            track: track_list.last().context("no track iteration ran")?.clone(),
            track_list,
            vis: Tensor::from_vec(vis, (b, frames, n), &device)?,
            conf: Tensor::from_vec(conf, (b, frames, n), &device)?,
            feature_maps: opts.keep_feature_maps.then_some(maps),
        })
    }
}

/// Queries must be finite pixels of the `h` x `w` input (x in [0, w-1], y in [0, h-1]), and
/// there must be at least one.
pub fn check_queries(points: &[[f32; 2]], h: usize, w: usize) -> anyhow::Result<()> {
    if points.is_empty() {
        bail!("no query points: tracking needs at least one");
    }
    for (i, p) in points.iter().enumerate() {
        let inside = p[0].is_finite()
            && p[1].is_finite()
            && (0.0..=(w - 1) as f32).contains(&p[0])
            && (0.0..=(h - 1) as f32).contains(&p[1]);
        if !inside {
            bail!(
                "query point {i} ({}, {}) is outside the {w}x{h} image (x in [0, {}], y in [0, {}])",
                p[0],
                p[1],
                w - 1,
                h - 1
            );
        }
    }
    Ok(())
}
