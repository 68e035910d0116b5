//! The CPU compute kernels of the network, and the choice of which ops a model runs.
//!
//! The kernels are candle custom ops on contiguous f32 CPU tensors: fused linear layers with
//! an exact-GELU epilogue ([`linear`]), bf16 products on AMX tiles ([`PackedLinear`],
//! [`amx_linear`]), blocked and flash-style exact attention ([`fused_self_attention`],
//! [`blocked_attention`]), the direct 3x3 convolution ([`conv3x3`]) with its backward pass
//! ([`conv3x3_differentiable`]), the per-channel bias ([`channel_bias`]) and the two-tap
//! bilinear resize ([`resize_bilinear_taps`]), and the track head's correlation lookup
//! ([`FeaturePyramid`]). Each splits its work over rayon's pool only
//! when it is large enough.
//!
//! Which of them a model uses is its [`Backend`], chosen once when the model is built
//! ([`Backend::select`] reads the device, the environment and the process-wide switches) and
//! stored in its modules.

mod amx;
mod attention;
#[cfg(target_arch = "x86_64")]
mod attention_avx512;
mod conv;
mod conv_direct;
mod conv_kernel_grad;
mod correlation;
mod linear;
mod math;
mod norm;
mod resize;
mod scratch;
#[cfg(test)]
pub(crate) mod test_util;
mod threading;

use std::sync::atomic::{AtomicBool, Ordering};

use candle_core::{CpuStorage, Device, Layout, Result};

pub use amx::{amx_linear, PackedLinear};
pub use attention::{blocked_attention, fused_self_attention, HeadKernel, QkNormHost, RopeHost};
pub use conv::{channel_bias, conv3x3, conv3x3_bias_differentiable, conv3x3_differentiable};
pub use correlation::FeaturePyramid;
pub use linear::{gelu_erf, linear};
pub use math::{erf, gelu, normal_draws};
pub use norm::{layer_norm_differentiable, softmax_last_dim_differentiable};
pub use resize::{resize_bilinear_taps, resize_bilinear_taps_differentiable};
pub(crate) use threading::on_pool;
pub use threading::{pin_thread_count, shorten_candle_spin_for_training, tune_allocator};

/// Set by [`use_portable_ops`]; read only by [`Backend::select`].
static PORTABLE_OPS: AtomicBool = AtomicBool::new(false);

/// From now on, in this process, models built on the CPU take the path of a non-CPU device
/// too: candle's own ops (its layer norm, softmax, RoPE, conv2d and matmuls, the
/// interpolation-matrix resizes and the query-chunked attention) instead of this crate's CPU
/// kernels (fused linear layers, flash-style attention, the direct 3x3 convolution, the two-tap
/// resize, AMX). That is the path `--device cuda` runs, so a machine without a GPU can check
/// its numerics; it is much slower. `DEPT3R_PORTABLE_OPS=1` in the environment does the same.
/// Applies to models built after the call.
pub fn use_portable_ops() {
    PORTABLE_OPS.store(true, Ordering::Relaxed);
}

/// Whether a model built for inference on `device` now would run this crate's CPU kernels
/// ([`Backend::select`] gives [`Backend::Host`]).
pub fn host_kernels(device: &Device) -> bool {
    Backend::select(device, false).host().is_some()
}

/// What the host kernels of an inference model may use, fixed when it is built.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct HostKernels {
    /// The `bf16` matmul precision runs on AMX tiles (the CPU and OS support AMX and
    /// `DEPT3R_NO_AMX` is not set); otherwise the model runs a bf16 or f16 request in f32,
    /// which is faster there than candle's CPU bf16/f16 matmuls.
    pub amx: bool,
    /// f32 attention heads always take the gemm path, never the flash-style kernel
    /// (benchmarks compare the two).
    pub gemm_attention: bool,
}

impl HostKernels {
    /// The attention heads' products at matmul dtype `bf16` (true) or f32.
    pub fn head_kernel(&self, bf16: bool) -> HeadKernel {
        if bf16 && self.amx {
            HeadKernel::Bf16Amx
        } else if self.gemm_attention {
            HeadKernel::F32Gemm
        } else {
            HeadKernel::F32
        }
    }
}

/// Which ops a model runs; every module stores the one its model was built with.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    /// Inference on the CPU with this crate's kernels (no backward pass).
    Host(HostKernels),
    /// Inference with candle's own ops: a non-CPU device, or the CPU after
    /// [`use_portable_ops`].
    Portable,
    /// Training: ops with a backward pass (candle's composed forms). With `host_kernels` the
    /// CPU kernels that have a backward pass too (the 3x3 convolution, the channel bias) run.
    Differentiable { host_kernels: bool },
}

impl Backend {
    /// The backend of a model on `device`, trainable (its weights are training variables) or
    /// not. The only reader of `DEPT3R_PORTABLE_OPS`, `DEPT3R_NO_AMX` and
    /// [`use_portable_ops`].
    pub fn select(device: &Device, trainable: bool) -> Self {
        let on_host = device.is_cpu() && !portable_ops_requested();
        if trainable {
            return Self::Differentiable {
                host_kernels: on_host,
            };
        }
        if !on_host {
            return Self::Portable;
        }
        let amx = std::env::var_os("DEPT3R_NO_AMX").is_none() && amx::supported();
        Self::Host(HostKernels {
            amx,
            gemm_attention: false,
        })
    }

    /// The host kernels of an inference model on the CPU.
    pub fn host(&self) -> Option<HostKernels> {
        match self {
            Self::Host(h) => Some(*h),
            _ => None,
        }
    }

    /// Whether every op must keep candle's backward pass.
    pub fn is_differentiable(&self) -> bool {
        matches!(self, Self::Differentiable { .. })
    }

    /// Whether the CPU kernels may run at all (for inference, or those with a backward pass
    /// for training).
    pub fn cpu_kernels(&self) -> bool {
        matches!(
            self,
            Self::Host(_) | Self::Differentiable { host_kernels: true }
        )
    }
}

/// [`use_portable_ops`] was called or `DEPT3R_PORTABLE_OPS` is set to something other than
/// empty or `0` (which is logged once).
fn portable_ops_requested() -> bool {
    static FROM_ENV: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let from_env = *FROM_ENV.get_or_init(|| {
        let on = std::env::var("DEPT3R_PORTABLE_OPS").is_ok_and(|v| !v.is_empty() && v != "0");
        if on {
            tracing::info!(
                "DEPT3R_PORTABLE_OPS: running candle's portable ops, not the CPU kernels"
            );
        }
        on
    });
    from_env || PORTABLE_OPS.load(Ordering::Relaxed)
}

/// The f32 elements of a contiguous CPU operand of a custom op; `what` names the op and the
/// operand in the error (e.g. "conv3x3: kernel").
fn f32_contiguous<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(d) => d,
        _ => candle_core::bail!("{what} must be f32"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("{what} must be contiguous"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inference_and_training_get_their_backends() {
        assert!(Backend::select(&Device::Cpu, true).host().is_none());
        assert!(Backend::select(&Device::Cpu, true).is_differentiable());
        // The portable switch is process-wide; this test binary never sets it.
        if !portable_ops_requested() {
            let host = Backend::select(&Device::Cpu, false);
            assert!(host.host().is_some() && host.cpu_kernels() && !host.is_differentiable());
            assert_eq!(
                Backend::select(&Device::Cpu, true),
                Backend::Differentiable { host_kernels: true }
            );
        }
    }

    #[test]
    fn head_kernels_follow_the_host_options() {
        let h = |amx, gemm_attention| HostKernels {
            amx,
            gemm_attention,
        };
        assert_eq!(h(false, false).head_kernel(true), HeadKernel::F32);
        assert_eq!(h(true, false).head_kernel(true), HeadKernel::Bf16Amx);
        assert_eq!(h(true, false).head_kernel(false), HeadKernel::F32);
        assert_eq!(h(true, true).head_kernel(false), HeadKernel::F32Gemm);
    }
}
