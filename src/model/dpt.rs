//! VGGT's DPT head (point, depth and DePT3R's motion head share this code).
//!
//! Four aggregator levels are normalised (one shared LayerNorm), projected, given the UV
//! position embedding, brought to 4x / 2x / 1x / 0.5x the patch grid, fused coarse-to-fine by
//! RefineNet blocks, upsampled to the image size (bilinear, align_corners=True), given the UV
//! embedding again and mapped to the output channels. Silent traps handled here (spec §10.1,
//! §10.7): the residual units add `relu(x)`, not `x`; refinenet4 has no first residual unit;
//! no ReLU after the last conv.

use candle_core::{Module, Result, Tensor, D};
use candle_nn::{Linear, VarBuilder};

use super::config::ModelConfig;
use super::conv::{add_channel_bias, Conv3x3};
use super::layers::{CastLinear, LayerNorm};
use super::resize::resize_bilinear;
use crate::kernels::Backend;

/// How the raw output channels become predictions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    /// `exp(y)` (depth)
    Exp,
    /// `sign(y) * (exp(|y|) - 1)` (world points, motion)
    InvLog,
}

/// A 1x1 convolution as a matmul over channels: [N, Cin, H, W] -> [N, Cout, H, W].
#[derive(Clone, Debug)]
struct Conv1x1 {
    weight: Tensor, // [Cout, Cin]
    bias: Tensor,
    backend: Backend,
}

impl Conv1x1 {
    fn new(vb: VarBuilder, cin: usize, cout: usize, backend: Backend) -> Result<Self> {
        Ok(Self {
            weight: vb.get((cout, cin, 1, 1), "weight")?.reshape((cout, cin))?,
            bias: vb.get(cout, "bias")?,
            backend,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (n, c, h, w) = x.dims4()?;
        let cout = self.weight.dim(0)?;
        let y = self
            .weight
            .broadcast_left(n)?
            .matmul(&x.reshape((n, c, h * w))?)?
            .reshape((n, cout, h, w))?;
        add_channel_bias(&y, &self.bias, self.backend)
    }
}

/// ConvTranspose2d whose kernel equals its stride (windows don't overlap), as one matmul and a
/// pixel shuffle. Weight layout [Cin, Cout, k, k] as in PyTorch.
#[derive(Clone, Debug)]
struct PatchTransposeConv {
    weight: Tensor, // [Cin, Cout * k * k]
    bias: Tensor,
    cout: usize,
    k: usize,
    backend: Backend,
}

impl PatchTransposeConv {
    fn new(vb: VarBuilder, c: usize, k: usize, backend: Backend) -> Result<Self> {
        Ok(Self {
            weight: vb.get((c, c, k, k), "weight")?.reshape((c, c * k * k))?,
            bias: vb.get(c, "bias")?,
            cout: c,
            k,
            backend,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (n, cin, h, w) = x.dims4()?;
        let k = self.k;
        let y = x
            .permute((0, 2, 3, 1))?
            .contiguous()?
            .reshape((n * h * w, cin))?
            .matmul(&self.weight)?
            .reshape((n, h, w, self.cout, k, k))?
            .permute((0, 3, 1, 4, 2, 5))?
            .contiguous()?
            .reshape((n, self.cout, h * k, w * k))?;
        add_channel_bias(&y, &self.bias, self.backend)
    }
}

/// Conv2d(k3, s2, p1). candle 0.11's backward of a strided conv mis-sizes the gradient when
/// the input side is odd, so the differentiable path runs the 3x3 conv at stride 1 (the
/// shifted-GEMM conv, which has a fast backward) and keeps every second row and column: the
/// same values for 4x the work of a small layer, on the training path only. Inference runs the
/// shifted-GEMM conv at stride 2 directly (candle's im2col conv2d took ~90 ms per frame here).
#[derive(Clone, Debug)]
struct DownConv {
    conv: Conv3x3,
    differentiable: bool,
}

impl DownConv {
    fn new(vb: VarBuilder, c: usize, backend: Backend) -> Result<Self> {
        Ok(Self {
            conv: Conv3x3::new(vb, c, c, true, backend)?,
            differentiable: backend.is_differentiable(),
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if !self.differentiable {
            return self.conv.forward_stride2(x);
        }
        let y = self.conv.forward(x)?;
        let (_, _, h, w) = y.dims4()?;
        let rows: Vec<u32> = (0..h as u32).step_by(2).collect();
        let cols: Vec<u32> = (0..w as u32).step_by(2).collect();
        let rows = Tensor::new(rows.as_slice(), x.device())?;
        let cols = Tensor::new(cols.as_slice(), x.device())?;
        y.index_select(&rows, 2)?.index_select(&cols, 3)
    }
}

#[derive(Clone, Debug)]
enum ResizeLayer {
    Up(PatchTransposeConv),
    Identity,
    Down(DownConv),
}

impl ResizeLayer {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Self::Up(c) => c.forward(x),
            Self::Identity => Ok(x.clone()),
            Self::Down(c) => c.forward(x),
        }
    }
}

/// `conv2(relu(conv1(relu(x)))) + relu(x)`: upstream's `ReLU(inplace=True)` overwrites x, so
/// the skip carries relu(x).
#[derive(Clone, Debug)]
struct ResidualConvUnit {
    conv1: Conv3x3,
    conv2: Conv3x3,
}

impl ResidualConvUnit {
    fn new(vb: VarBuilder, f: usize, backend: Backend) -> Result<Self> {
        Ok(Self {
            conv1: Conv3x3::new(vb.pp("conv1"), f, f, true, backend)?,
            conv2: Conv3x3::new(vb.pp("conv2"), f, f, true, backend)?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = x.relu()?;
        let y = self.conv2.forward(&self.conv1.forward_relu(&x)?)?;
        y + x
    }
}

#[derive(Clone, Debug)]
struct FusionBlock {
    res1: Option<ResidualConvUnit>,
    res2: ResidualConvUnit,
    out_conv: Conv1x1,
    backend: Backend,
}

impl FusionBlock {
    fn new(vb: VarBuilder, f: usize, has_residual: bool, backend: Backend) -> Result<Self> {
        Ok(Self {
            res1: if has_residual {
                Some(ResidualConvUnit::new(vb.pp("resConfUnit1"), f, backend)?)
            } else {
                None
            },
            res2: ResidualConvUnit::new(vb.pp("resConfUnit2"), f, backend)?,
            out_conv: Conv1x1::new(vb.pp("out_conv"), f, f, backend)?,
            backend,
        })
    }

    /// `size` None means twice the input size.
    fn forward(
        &self,
        x0: &Tensor,
        x1: Option<&Tensor>,
        size: Option<(usize, usize)>,
    ) -> Result<Tensor> {
        let mut out = x0.clone();
        if let (Some(res1), Some(x1)) = (&self.res1, x1) {
            out = (out + res1.forward(x1)?)?;
        }
        let out = self.res2.forward(&out)?;
        let (_, _, h, w) = out.dims4()?;
        let size = size.unwrap_or((2 * h, 2 * w));
        let out = resize_bilinear(&out, size.0, size.1, self.backend)?;
        self.out_conv.forward(&out)
    }
}

/// torch.linspace in float32 (start + step*i on the first half, end - step*(n-1-i) on the rest).
fn linspace_f32(start: f64, end: f64, steps: usize) -> Vec<f32> {
    let (s, e) = (start as f32, end as f32);
    if steps == 1 {
        return vec![s];
    }
    let step = (e - s) / (steps - 1) as f32;
    let half = steps / 2;
    (0..steps)
        .map(|i| {
            if i < half {
                s + step * i as f32
            } else {
                e - step * (steps - i - 1) as f32
            }
        })
        .collect()
}

/// The UV embedding's grid: column and row coordinates (normalised by the image diagonal, as
/// upstream) and the `C/4` frequencies omega_d = 100^(-d/(C/4)).
fn uv_grid(c: usize, gh: usize, gw: usize, aspect: f64) -> (Vec<f32>, Vec<f32>, Vec<f64>) {
    let diag = (aspect * aspect + 1.0).sqrt();
    let (span_x, span_y) = (aspect / diag, 1.0 / diag);
    let xs = linspace_f32(
        -span_x * (gw as f64 - 1.0) / gw as f64,
        span_x * (gw as f64 - 1.0) / gw as f64,
        gw,
    );
    let ys = linspace_f32(
        -span_y * (gh as f64 - 1.0) / gh as f64,
        span_y * (gh as f64 - 1.0) / gh as f64,
        gh,
    );
    let quarter = c / 4;
    let omega = (0..quarter)
        .map(|d| 1.0 / 100f64.powf(d as f64 / quarter as f64))
        .collect();
    (xs, ys, omega)
}

/// The UV position embedding [C, h, w] (already multiplied by 0.1) for a `gh` x `gw` grid of an
/// image with aspect `W/H`: x in channels [0, C/2), y in [C/2, C), each `[sin, cos]` of
/// `coord * omega_d`, omega_d = 100^(-d/(C/4)), computed in float64 as upstream. The
/// reference form of [`uv_embedding_parts`], kept for the tests.
#[cfg(test)]
fn uv_position_embedding(c: usize, gh: usize, gw: usize, aspect: f64) -> Vec<f32> {
    let (xs, ys, omega) = uv_grid(c, gh, gw, aspect);
    let quarter = c / 4;
    let mut out = vec![0f32; c * gh * gw];
    for y in 0..gh {
        for x in 0..gw {
            let (u, v) = (xs[x] as f64, ys[y] as f64);
            for (d, om) in omega.iter().enumerate() {
                let vals = [
                    (u * om).sin(),
                    (u * om).cos(),
                    (v * om).sin(),
                    (v * om).cos(),
                ];
                for (block, val) in vals.iter().enumerate() {
                    let ch = block * quarter + d;
                    out[(ch * gh + y) * gw + x] = ((*val as f32) as f64 * 0.1) as f32;
                }
            }
        }
    }
    out
}

/// The UV embedding factorises: channels [0, C/2) depend only on the column, [C/2, C) only on
/// the row. Returns ([C/2, gw], [C/2, gh]) with the same values as the full-grid form (tested against it)
/// (O((h + w) C) sin/cos instead of O(h w C): at 518² that is 34 M f64 sin/cos saved per head
/// and frame).
pub fn uv_embedding_parts(c: usize, gh: usize, gw: usize, aspect: f64) -> (Vec<f32>, Vec<f32>) {
    let (xs, ys, omega) = uv_grid(c, gh, gw, aspect);
    let quarter = c / 4;
    let table = |coords: &[f32]| {
        let n = coords.len();
        let mut out = vec![0f32; 2 * quarter * n];
        for (i, &p) in coords.iter().enumerate() {
            for (d, om) in omega.iter().enumerate() {
                let a = p as f64 * om;
                out[d * n + i] = ((a.sin() as f32) as f64 * 0.1) as f32;
                out[(quarter + d) * n + i] = ((a.cos() as f32) as f64 * 0.1) as f32;
            }
        }
        out
    };
    (table(&xs), table(&ys))
}

/// `x + uv` for an f32 CPU tensor [N, C, H, W] in one pass, whose gradient passes to `x`
/// unchanged. Composed (two narrows, two broadcast additions and a concatenation), the
/// embedding at the heads' full resolution was five nodes of the training graph, each with its
/// own zero-filled gradient buffer in candle's backward pass.
struct UvEmbeddingAdd {
    /// [C/2, W]: added to channel c < C/2 along each row.
    ux: Vec<f32>,
    /// [C/2, H]: added to channel C/2 + c down each column.
    vy: Vec<f32>,
}

impl candle_core::CustomOp1 for UvEmbeddingAdd {
    fn name(&self) -> &'static str {
        "uv-embedding-add"
    }

    fn cpu_fwd(
        &self,
        s: &candle_core::CpuStorage,
        l: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let (candle_core::CpuStorage::F32(data), Some((a, b))) = (s, l.contiguous_offsets()) else {
            candle_core::bail!("uv embedding: the input must be contiguous f32");
        };
        let (_, c, h, w) = l.shape().dims4()?;
        let half = c / 2;
        let mut out = data[a..b].to_vec();
        for (plane_index, plane) in out.chunks_mut(h * w).enumerate() {
            let ch = plane_index % c;
            for (y, row) in plane.chunks_mut(w).enumerate() {
                if ch < half {
                    let u = &self.ux[ch * w..(ch + 1) * w];
                    row.iter_mut().zip(u).for_each(|(v, e)| *v += e);
                } else {
                    let e = self.vy[(ch - half) * h + y];
                    row.iter_mut().for_each(|v| *v += e);
                }
            }
        }
        Ok((candle_core::CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.clone()))
    }
}

fn add_uv_embedding(x: &Tensor, aspect: f64) -> Result<Tensor> {
    let (_, c, h, w) = x.dims4()?;
    let (ux, vy) = uv_embedding_parts(c, h, w, aspect);
    let half = c / 2;
    if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 && c % 2 == 0 {
        return x.contiguous()?.apply_op1(UvEmbeddingAdd { ux, vy });
    }
    let ux = Tensor::from_vec(ux, (1, half, 1, w), x.device())?.to_dtype(x.dtype())?;
    let vy = Tensor::from_vec(vy, (1, half, h, 1), x.device())?.to_dtype(x.dtype())?;
    let lo = x.narrow(1, 0, half)?.broadcast_add(&ux)?;
    let hi = x.narrow(1, half, half)?.broadcast_add(&vy)?;
    Tensor::cat(&[lo, hi], 1)
}

#[derive(Clone, Debug)]
pub struct DptHead {
    norm: LayerNorm,
    /// 1x1 convs applied in token space: [oc, 2E] weights.
    projects: Vec<CastLinear>,
    resize_layers: Vec<ResizeLayer>,
    layer_rn: Vec<Conv3x3>,
    refinenets: Vec<FusionBlock>, // refinenet1..4
    output_conv1: Conv3x3,
    /// The prediction convolutions; absent for a feature extractor.
    output_conv2: Option<(Conv3x3, Conv1x1)>,
    layer_idx: [usize; 4],
    patch: usize,
    activation: Activation,
    /// The UV position embedding after the projections and after the upsampling.
    pos_embed: bool,
    /// The output is the image size divided by this.
    down_ratio: usize,
    backend: Backend,
}

/// The sizes of one DPT head.
#[derive(Clone, Copy, Debug)]
pub struct DptSpec {
    pub dim_in: usize,
    pub patch: usize,
    pub features: usize,
    pub out_channels: [usize; 4],
    pub layer_idx: [usize; 4],
}

impl DptSpec {
    /// The depth, point and motion heads' sizes.
    pub fn dense(cfg: &ModelConfig) -> Self {
        Self {
            dim_in: cfg.head_dim_in(),
            patch: cfg.patch_size,
            features: cfg.dpt.features,
            out_channels: cfg.dpt.out_channels,
            layer_idx: cfg.dpt.intermediate_layer_idx,
        }
    }
}

/// Predictions of one DPT head: values [B, S, H, W, C-1] and confidence [B, S, H, W].
pub struct DptOutput {
    pub values: Tensor,
    pub conf: Tensor,
}

impl DptHead {
    /// A prediction head: `output_dim` channels (the last is the confidence) at the image size.
    pub fn new(
        vb: VarBuilder,
        cfg: &ModelConfig,
        output_dim: usize,
        activation: Activation,
        backend: Backend,
    ) -> Result<Self> {
        let spec = DptSpec::dense(cfg);
        let mut head = Self::trunk(vb.clone(), spec, spec.features / 2, backend)?;
        let f = spec.features;
        let scratch = vb.pp("scratch");
        head.output_conv2 = Some((
            Conv3x3::new(scratch.pp("output_conv2.0"), f / 2, 32, true, backend)?,
            Conv1x1::new(scratch.pp("output_conv2.2"), 32, output_dim, backend)?,
        ));
        head.activation = activation;
        Ok(head)
    }

    /// VGGT's `feature_only` head (the track head's feature extractor): `features` channels at
    /// the image size over `down_ratio`, without position embedding.
    pub fn feature_extractor(
        vb: VarBuilder,
        spec: DptSpec,
        down_ratio: usize,
        backend: Backend,
    ) -> Result<Self> {
        let mut head = Self::trunk(vb, spec, spec.features, backend)?;
        head.pos_embed = false;
        head.down_ratio = down_ratio.max(1);
        Ok(head)
    }

    /// Everything up to `output_conv1` (whose width is `conv1_out`).
    fn trunk(vb: VarBuilder, spec: DptSpec, conv1_out: usize, backend: Backend) -> Result<Self> {
        let dim_in = spec.dim_in;
        let oc = spec.out_channels;
        let f = spec.features;
        let projects = (0..4)
            .map(|i| {
                let p = vb.pp(format!("projects.{i}"));
                Ok(CastLinear::new(
                    Linear::new(
                        p.get((oc[i], dim_in, 1, 1), "weight")?
                            .reshape((oc[i], dim_in))?,
                        Some(p.get(oc[i], "bias")?),
                    ),
                    backend,
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        let resize_layers = vec![
            ResizeLayer::Up(PatchTransposeConv::new(
                vb.pp("resize_layers.0"),
                oc[0],
                4,
                backend,
            )?),
            ResizeLayer::Up(PatchTransposeConv::new(
                vb.pp("resize_layers.1"),
                oc[1],
                2,
                backend,
            )?),
            ResizeLayer::Identity,
            ResizeLayer::Down(DownConv::new(vb.pp("resize_layers.3"), oc[3], backend)?),
        ];
        let scratch = vb.pp("scratch");
        let layer_rn = (0..4)
            .map(|i| {
                let name = format!("layer{}_rn", i + 1);
                Conv3x3::new(scratch.pp(name), oc[i], f, false, backend)
            })
            .collect::<Result<Vec<_>>>()?;
        let refinenets = (1..=4)
            .map(|i| FusionBlock::new(scratch.pp(format!("refinenet{i}")), f, i != 4, backend))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            norm: LayerNorm::new(vb.pp("norm"), dim_in, 1e-5, backend)?,
            projects,
            resize_layers,
            layer_rn,
            refinenets,
            output_conv1: Conv3x3::new(scratch.pp("output_conv1"), f, conv1_out, true, backend)?,
            output_conv2: None,
            layer_idx: spec.layer_idx,
            patch: spec.patch,
            activation: Activation::Exp,
            pos_embed: true,
            down_ratio: 1,
            backend,
        })
    }

    /// Raw output channels [n, C, H, W] for frames `start..start+len` of every batch item.
    fn forward_frames(
        &self,
        levels: &[Option<Tensor>],
        patch_start: usize,
        (h, w): (usize, usize),
        start: usize,
        len: usize,
    ) -> Result<Tensor> {
        let (hp, wp) = (h / self.patch, w / self.patch);
        let aspect = w as f64 / h as f64;
        let mut feats = Vec::with_capacity(4);
        for k in 0..4 {
            let level = levels
                .get(self.layer_idx[k])
                .and_then(|l| l.as_ref())
                .ok_or_else(|| {
                    candle_core::Error::Msg(format!(
                        "DPT head needs aggregator level {} which was not kept",
                        self.layer_idx[k]
                    ))
                })?;
            let (b, _s, p, c) = level.dims4()?;
            let n = b * len;
            let t = level
                .narrow(1, start, len)?
                .narrow(2, patch_start, p - patch_start)?
                .contiguous()?
                .reshape((n, hp * wp, c))?;
            let t = self.norm.forward(&t)?;
            let proj = &self.projects[k];
            let oc = proj.out_dim()?;
            let t = proj
                .forward(&t)?
                .transpose(1, 2)?
                .contiguous()?
                .reshape((n, oc, hp, wp))?;
            let t = if self.pos_embed {
                add_uv_embedding(&t, aspect)?
            } else {
                t
            };
            feats.push(self.resize_layers[k].forward(&t)?);
        }
        let rn: Vec<Tensor> = feats
            .iter()
            .zip(&self.layer_rn)
            .map(|(f, conv)| conv.forward(f))
            .collect::<Result<_>>()?;
        let hw = |t: &Tensor| -> Result<(usize, usize)> {
            let (_, _, a, b) = t.dims4()?;
            Ok((a, b))
        };
        let out = self.refinenets[3].forward(&rn[3], None, Some(hw(&rn[2])?))?;
        let out = self.refinenets[2].forward(&out, Some(&rn[2]), Some(hw(&rn[1])?))?;
        let out = self.refinenets[1].forward(&out, Some(&rn[1]), Some(hw(&rn[0])?))?;
        let out = self.refinenets[0].forward(&out, Some(&rn[0]), None)?;
        let out = self.output_conv1.forward(&out)?;
        // Upstream's int(patch_h * patch_size / down_ratio).
        let (oh, ow) = (
            hp * self.patch / self.down_ratio,
            wp * self.patch / self.down_ratio,
        );
        let out = resize_bilinear(&out, oh, ow, self.backend)?;
        let Some((conv2a, conv2b)) = &self.output_conv2 else {
            return Ok(out);
        };
        let out = add_uv_embedding(&out, aspect)?;
        let out = conv2a.forward_relu(&out)?;
        conv2b.forward(&out)
    }

    /// The head's raw maps [B, S, C, H', W'], `chunk` frames at a time: a feature extractor's
    /// features (H/down_ratio x W/down_ratio), or a prediction head's output before its
    /// activation.
    pub fn forward_features(
        &self,
        levels: &[Option<Tensor>],
        patch_start: usize,
        image_hw: (usize, usize),
        frames: usize,
        chunk: usize,
    ) -> Result<Tensor> {
        let chunk = chunk.max(1);
        let b = batch_of(levels)?;
        let mut parts = Vec::new();
        let mut start = 0;
        while start < frames {
            let len = chunk.min(frames - start);
            let r = self.forward_frames(levels, patch_start, image_hw, start, len)?;
            let (_, c, h, w) = r.dims4()?;
            parts.push(r.reshape((b, len, c, h, w))?);
            start += len;
        }
        Tensor::cat(&parts, 1)
    }

    /// Runs the head over all frames, `chunk` frames at a time (exact: frames are independent).
    pub fn forward(
        &self,
        levels: &[Option<Tensor>],
        patch_start: usize,
        image_hw: (usize, usize),
        frames: usize,
        chunk: usize,
    ) -> Result<DptOutput> {
        // [B, S, C, H, W] -> [B, S, H, W, C].
        let y = self
            .forward_features(levels, patch_start, image_hw, frames, chunk)?
            .permute((0, 1, 3, 4, 2))?
            .contiguous()?;
        let c = y.dim(D::Minus1)?;
        let raw_values = y.narrow(D::Minus1, 0, c - 1)?;
        let conf = (y.narrow(D::Minus1, c - 1, 1)?.squeeze(D::Minus1)?.exp()? + 1.0)?;
        let values = match self.activation {
            Activation::Exp => raw_values.exp()?,
            Activation::InvLog => {
                let sign = raw_values.sign()?;
                (sign * (raw_values.abs()?.exp()? - 1.0)?)?
            }
        };
        Ok(DptOutput { values, conf })
    }
}

/// The batch size of the kept aggregator levels.
fn batch_of(levels: &[Option<Tensor>]) -> Result<usize> {
    Ok(levels
        .iter()
        .flatten()
        .next()
        .map(|l| l.dim(0))
        .transpose()?
        .unwrap_or(1))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The residual skip carries relu(x): with zero conv weights the unit returns relu(x), not x.
    #[test]
    fn residual_unit_adds_relu_of_input() {
        let dev = Device::Cpu;
        let zeros = |shape: &[usize]| Tensor::zeros(shape, candle_core::DType::F32, &dev).unwrap();
        let backend = Backend::select(&dev, false);
        let conv =
            || Conv3x3::from_tensors(zeros(&[2, 2, 3, 3]), Some(zeros(&[2])), backend).unwrap();
        let unit = ResidualConvUnit {
            conv1: conv(),
            conv2: conv(),
        };
        let x = Tensor::new(&[-1f32, 2.0, -3.0, 4.0, 5.0, -6.0, 7.0, -8.0], &dev)
            .unwrap()
            .reshape((1, 2, 2, 2))
            .unwrap();
        let y: Vec<f32> = unit
            .forward(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(y, vec![0.0, 2.0, 0.0, 4.0, 5.0, 0.0, 7.0, 0.0]);
    }

    #[test]
    fn patch_transpose_conv_matches_candle_conv_transpose() {
        let dev = Device::Cpu;
        let w = Tensor::randn(0f32, 1.0, (3, 3, 2, 2), &dev).unwrap();
        let b = Tensor::randn(0f32, 1.0, 3, &dev).unwrap();
        let x = Tensor::randn(0f32, 1.0, (2, 3, 4, 5), &dev).unwrap();
        let ours = PatchTransposeConv {
            weight: w.reshape((3, 12)).unwrap(),
            bias: b.clone(),
            cout: 3,
            k: 2,
            backend: Backend::select(&dev, false),
        }
        .forward(&x)
        .unwrap();
        let theirs = x
            .conv_transpose2d(&w, 0, 0, 2, 1)
            .unwrap()
            .broadcast_add(&b.reshape((1, 3, 1, 1)).unwrap())
            .unwrap();
        let d = crate::model::max_abs_diff(&ours, &theirs);
        assert!(d < 1e-5, "{d}");
    }

    #[test]
    fn uv_embedding_by_hand() {
        // 1x2 grid, aspect 1: diag sqrt2, span 1/sqrt2, x = -/+ span/2, y = 0.
        let c = 4; // quarter = 1, omega = 1
        let pe = uv_position_embedding(c, 1, 2, 1.0);
        let u = -(0.5f64 / 2f64.sqrt()) as f32 as f64;
        assert!((pe[0] as f64 - 0.1 * u.sin()).abs() < 1e-7); // sin(u), x = 0
        assert!((pe[2] as f64 - 0.1 * u.cos()).abs() < 1e-7); // cos(u) channel 1
        assert!((pe[4] as f64).abs() < 1e-9); // sin(v = 0)
        assert!((pe[6] as f64 - 0.1).abs() < 1e-7); // cos(0) * 0.1
    }

    #[test]
    fn separable_uv_embedding_equals_full_grid() {
        let (c, h, w, aspect) = (16, 5, 7, 7.0 / 5.0);
        let full = uv_position_embedding(c, h, w, aspect);
        let x = Tensor::zeros((1, c, h, w), candle_core::DType::F32, &Device::Cpu).unwrap();
        let sep: Vec<f32> = add_uv_embedding(&x, aspect)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(full, sep);
    }

    /// The one-pass op against the composed form (an f64 input takes that path), and its
    /// gradient: the embedding is a constant, so the input's gradient is the output's.
    #[test]
    fn the_one_pass_uv_embedding_equals_the_composed_one_with_its_gradient() {
        let dev = Device::Cpu;
        let (c, h, w, aspect) = (8, 4, 6, 1.5);
        let x = candle_core::Var::randn(0f32, 1.0, (2, c, h, w), &dev).unwrap();
        let y = add_uv_embedding(x.as_tensor(), aspect).unwrap();
        let composed = add_uv_embedding(
            &x.as_tensor().to_dtype(candle_core::DType::F64).unwrap(),
            aspect,
        )
        .unwrap()
        .to_dtype(candle_core::DType::F32)
        .unwrap();
        assert!(crate::model::max_abs_diff(&y, &composed) < 1e-6);
        let r = Tensor::randn(0f32, 1.0, (2, c, h, w), &dev).unwrap();
        let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let gx = g.get(x.as_tensor()).expect("gradient");
        assert!(crate::model::max_abs_diff(gx, &r) < 1e-7);
    }

    #[test]
    fn linspace_matches_torch_symmetry() {
        let v = linspace_f32(-0.3, 0.3, 5);
        assert_eq!(v[0], -0.3f32);
        assert_eq!(v[4], 0.3f32);
        assert!((v[2]).abs() < 1e-7);
    }
}
