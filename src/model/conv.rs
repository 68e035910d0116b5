//! The DPT heads' 3x3 convolution module and per-channel bias, dispatched on the model's
//! [`Backend`]: the CPU kernels of [`crate::kernels`] (inference, or the ones with a backward
//! pass for training) or candle's conv2d and `broadcast_add`.

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, VarBuilder};

use crate::kernels::{self, Backend};

/// `x + b` with a per-channel bias `b` [C] over `x` [N, C, H, W]: the CPU kernel (whose
/// backward sums the gradient per channel plane in one pass) where the backend and the dtypes
/// allow it, `broadcast_add` elsewhere.
pub fn add_channel_bias(x: &Tensor, b: &Tensor, backend: Backend) -> Result<Tensor> {
    let c = b.dim(0)?;
    if !(backend.cpu_kernels() && x.dtype() == DType::F32 && b.dtype() == DType::F32)
        || x.rank() != 4
    {
        return x.broadcast_add(&b.reshape((1, c, 1, 1))?);
    }
    debug_assert!(
        backend.is_differentiable() || !(x.track_op() || b.track_op()),
        "an inference backend got a channel bias that needs a gradient"
    );
    kernels::channel_bias(x, b, backend.is_differentiable())
}

/// Conv2d(k=3, stride 1, padding 1) with the CPU kernels' fast paths (inference and
/// training).
#[derive(Clone, Debug)]
pub struct Conv3x3 {
    weight: Tensor,
    bias: Option<Tensor>,
    /// The bias on the host, for the inference kernel (which adds it as it stores).
    bias_host: Option<Vec<f32>>,
    fallback: Conv2d,
    backend: Backend,
}

impl Conv3x3 {
    pub fn new(
        vb: VarBuilder,
        cin: usize,
        cout: usize,
        bias: bool,
        backend: Backend,
    ) -> Result<Self> {
        let weight = vb.get((cout, cin, 3, 3), "weight")?;
        let bias = if bias {
            Some(vb.get(cout, "bias")?)
        } else {
            None
        };
        Self::from_tensors(weight, bias, backend)
    }

    pub fn from_tensors(weight: Tensor, bias: Option<Tensor>, backend: Backend) -> Result<Self> {
        let fallback = Conv2d::new(
            weight.clone(),
            bias.clone(),
            Conv2dConfig {
                padding: 1,
                ..Default::default()
            },
        );
        let bias_host = match (&bias, backend) {
            (Some(b), Backend::Host(_)) => Some(b.to_dtype(DType::F32)?.to_vec1::<f32>()?),
            _ => None,
        };
        Ok(Self {
            weight,
            bias,
            bias_host,
            fallback,
            backend,
        })
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// Whether the CPU kernels take `x` (f32 input and weights on a backend that has them).
    fn cpu_kernels(&self, x: &Tensor) -> bool {
        self.backend.cpu_kernels() && x.dtype() == DType::F32 && self.weight.dtype() == DType::F32
    }

    /// Whether the inference kernel takes `x`.
    fn inference_kernel(&self, x: &Tensor) -> bool {
        let inference = self.cpu_kernels(x) && !self.backend.is_differentiable();
        debug_assert!(
            !inference || !(x.track_op() || self.weight.track_op()),
            "an inference backend got a convolution that needs a gradient"
        );
        inference
    }

    /// The inference kernel: bias (and optionally the ReLU that follows) folded into the store.
    fn run_inference(&self, x: &Tensor, stride: usize, relu: bool) -> Result<Tensor> {
        kernels::conv3x3(x, &self.weight, stride, self.bias_host.as_deref(), relu)
    }

    /// The same convolution at stride 2 (padding 1), e.g. the DPT's downsampling layer: the
    /// inference kernel, or candle's conv2d.
    pub fn forward_stride2(&self, x: &Tensor) -> Result<Tensor> {
        if self.inference_kernel(x) {
            return self.run_inference(x, 2, false);
        }
        let y = x.conv2d(&self.weight, 1, 2, 1, 1)?;
        match &self.bias {
            Some(b) => y.broadcast_add(&b.reshape((1, (), 1, 1))?),
            None => Ok(y),
        }
    }

    /// `relu(conv(x))`, with the ReLU applied as the outputs are stored (in training too, where
    /// the layer has a bias).
    pub fn forward_relu(&self, x: &Tensor) -> Result<Tensor> {
        if self.inference_kernel(x) {
            return self.run_inference(x, 1, true);
        }
        if let Some(y) = self.run_fused_training(x, true)? {
            return Ok(y);
        }
        self.forward(x)?.relu()
    }

    /// Training with the CPU kernels and a bias: the convolution, its bias and optionally the
    /// ReLU as one differentiable op (`None` where that does not apply).
    fn run_fused_training(&self, x: &Tensor, relu: bool) -> Result<Option<Tensor>> {
        match &self.bias {
            Some(b)
                if self.cpu_kernels(x)
                    && self.backend.is_differentiable()
                    && b.dtype() == DType::F32 =>
            {
                kernels::conv3x3_bias_differentiable(x, &self.weight, b, relu).map(Some)
            }
            _ => Ok(None),
        }
    }
}

impl Module for Conv3x3 {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if !self.cpu_kernels(x) {
            return self.fallback.forward(x);
        }
        if self.inference_kernel(x) {
            return self.run_inference(x, 1, false);
        }
        if let Some(y) = self.run_fused_training(x, false)? {
            return Ok(y);
        }
        let y = kernels::conv3x3_differentiable(x, &self.weight)?;
        match &self.bias {
            Some(b) => add_channel_bias(&y, b, self.backend),
            None => Ok(y),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn backends() -> [Backend; 3] {
        [
            Backend::select(&Device::Cpu, false),
            Backend::Differentiable { host_kernels: true },
            Backend::Portable,
        ]
    }

    /// Every backend's forward, stride-2 and fused-ReLU paths give candle's conv2d.
    #[test]
    fn every_backend_matches_candle_conv2d() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (2, 12, 9, 13), &dev).unwrap();
        let k = Tensor::randn(0f32, 1.0, (16, 12, 3, 3), &dev).unwrap();
        let b = Tensor::randn(0f32, 1.0, 16, &dev).unwrap();
        let reference = |stride| {
            x.conv2d(&k, 1, stride, 1, 1)
                .unwrap()
                .broadcast_add(&b.reshape((1, 16, 1, 1)).unwrap())
                .unwrap()
        };
        for backend in backends() {
            let conv = Conv3x3::from_tensors(k.clone(), Some(b.clone()), backend).unwrap();
            let d = crate::model::max_abs_diff(&conv.forward(&x).unwrap(), &reference(1));
            assert!(d < 1e-4, "{backend:?}: {d}");
            let d = crate::model::max_abs_diff(&conv.forward_stride2(&x).unwrap(), &reference(2));
            assert!(d < 1e-4, "{backend:?} stride 2: {d}");
            let relu = reference(1).relu().unwrap();
            let d = crate::model::max_abs_diff(&conv.forward_relu(&x).unwrap(), &relu);
            assert!(d < 1e-4, "{backend:?} relu: {d}");
        }
    }

    #[test]
    fn channel_bias_is_broadcast_add_on_every_backend() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (2, 5, 3, 4), &dev).unwrap();
        let b = Tensor::randn(0f32, 1.0, 5, &dev).unwrap();
        let want = x.broadcast_add(&b.reshape((1, 5, 1, 1)).unwrap()).unwrap();
        for backend in backends() {
            let got = add_channel_bias(&x, &b, backend).unwrap();
            assert!(
                crate::model::max_abs_diff(&got, &want) < 1e-6,
                "{backend:?}"
            );
        }
    }
}
