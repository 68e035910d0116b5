//! Micro-benchmarks of the CPU inference kernels at VGGT-1B shapes (one 518x518 frame: 1374
//! tokens, width 1024, 16 heads): the fused self-attention against the composed path it
//! replaced, and the elementwise and skinny-matmul kernels. Prints the best and the median of
//! several runs (the best is the figure least disturbed by other load on a shared machine).
//! Run with `cargo bench --bench kernels [-- FILTER]`.

use candle_core::{DType, Device, Module, Tensor};
use dept3r::kernels::{
    self, blocked_attention, fused_self_attention, Backend, HeadKernel, HostKernels, QkNormHost,
};
use dept3r::model::conv::Conv3x3;
use dept3r::model::layers::{Block, BlockSpec, LayerNorm};
use dept3r::model::rope::{frame_positions, RopeTables};
use std::time::Instant;

fn time(name: &str, runs: usize, mut f: impl FnMut() -> candle_core::Result<Tensor>) {
    let filter = std::env::args().nth(1).filter(|a| !a.starts_with('-'));
    if filter.is_some_and(|f| !name.contains(&f)) {
        return;
    }
    f().expect("warm-up run");
    let mut t: Vec<f64> = (0..runs)
        .map(|_| {
            let s = Instant::now();
            std::hint::black_box(f().expect("run"));
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(|a, b| a.total_cmp(b));
    println!(
        "{name:<44} best {:>9.3} ms   median {:>9.3} ms",
        t[0],
        t[runs / 2]
    );
}

/// Whether the command line asks for a row that only runs when named (the interleaved A/B
/// rows, which take longer): its filter is part of the row's name.
fn asked_for(row: &str) -> bool {
    std::env::args()
        .nth(1)
        .is_some_and(|f| !f.starts_with('-') && row.contains(&f))
}

fn main() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    println!("threads: {}", candle_core::utils::get_num_threads());
    let backend = Backend::select(&dev, false);
    let host = backend
        .host()
        .expect("the CPU kernels (unset DEPT3R_PORTABLE_OPS)");
    // The same kernels with every attention head on the gemm path (the block A/B row).
    let gemm_backend = Backend::Host(HostKernels {
        gemm_attention: true,
        ..host
    });
    let (n, c, heads) = (1374usize, 1024usize, 16usize);
    let hd = c / heads;
    let qkv = Tensor::randn(0f32, 1.0, (1, n, 3 * c), &dev)?;
    let rope = RopeTables::new(&frame_positions(5, 37, 37), hd, 100.0, &dev)?;
    let norm = QkNormHost {
        q_weight: vec![1.0; hd],
        q_bias: vec![0.0; hd],
        k_weight: vec![1.0; hd],
        k_bias: vec![0.0; hd],
        eps: 1e-5,
    };
    let ln = LayerNorm::no_affine(1e-5, backend);
    let vb = candle_nn::VarBuilder::zeros(DType::F32, &dev);
    for qk_norm in [false, true] {
        let spec = BlockSpec {
            dim: c,
            num_heads: heads,
            mlp_ratio: 4.0,
            norm_eps: 1e-6,
            qk_norm,
        };
        let block = Block::new(vb.clone(), spec, backend)?;
        let x = Tensor::randn(0f32, 1.0, (1, n, c), &dev)?;
        let tabs = qk_norm.then_some(&rope);
        let name = if qk_norm {
            "block 1374x1024 (aggregator: qk-norm, RoPE)"
        } else {
            "block 1374x1024 (ViT)"
        };
        time(name, 5, || block.forward(&x, tabs));
        if !qk_norm {
            let x2 = Tensor::randn(0f32, 1.0, (2, n, c), &dev)?;
            time("block 2x1374x1024 (ViT, 2 frames)", 3, || {
                block.forward(&x2, None)
            });
        }
        time("layer norm 1374x1024", 9, || ln.forward(&x));
        if qk_norm {
            // The aggregator's two blocks at two frames: frame attention over each frame's
            // tokens, global attention over both frames' tokens.
            let x2 = Tensor::randn(0f32, 1.0, (2, n, c), &dev)?;
            time("block 2x1374x1024 (frame, 2 frames)", 3, || {
                block.forward(&x2, Some(&rope))
            });
            let global = [frame_positions(5, 37, 37), frame_positions(5, 37, 37)].concat();
            let rope2 = RopeTables::new(&global, hd, 100.0, &dev)?;
            let x2 = x2.reshape((1, 2 * n, c))?;
            time("block 1x2748x1024 (global, 2 frames)", 3, || {
                block.forward(&x2, Some(&rope2))
            });
            // The same block with the gemm attention path and the flash-style kernel,
            // interleaved call by call (this machine's speed swings between runs).
            if asked_for("block A/B") {
                let gemm_block = Block::new(vb.clone(), spec, gemm_backend)?;
                let (mut best_gemm, mut best_flash) = (f64::INFINITY, f64::INFINITY);
                for _ in 0..6 {
                    for gemm in [true, false] {
                        let b = if gemm { &gemm_block } else { &block };
                        let s = Instant::now();
                        std::hint::black_box(b.forward(&x2, Some(&rope2))?);
                        let ms = s.elapsed().as_secs_f64() * 1e3;
                        let best = if gemm {
                            &mut best_gemm
                        } else {
                            &mut best_flash
                        };
                        *best = best.min(ms);
                    }
                }
                println!(
                    "block A/B, global 2 frames: gemm attention best {best_gemm:.1} ms, flash-style kernel best {best_flash:.1} ms"
                );
            }
        }
    }
    time("attention: fused (qk-norm + RoPE)", 7, || {
        fused_self_attention(&qkv, heads, Some(&norm), Some(rope.host()), HeadKernel::F32)
    });
    // Global attention over two frames: 4x the products of one frame.
    let qkv2 = Tensor::randn(0f32, 1.0, (1, 2 * n, 3 * c), &dev)?;
    time("attention: fused, 2 frames (2748 tokens)", 5, || {
        fused_self_attention(&qkv2, heads, None, None, HeadKernel::F32)
    });
    // One head alone runs on one thread (one task): the kernel's single-core speed.
    let head = |seed: f32| Tensor::randn(seed, 1.0, (1, 1, 2 * n, hd), &dev);
    let (q1, k1, v1) = (head(0.0)?, head(0.1)?, head(0.2)?);
    let gflop = 4.0 * (2 * n * 2 * n * hd) as f64 / 1e9;
    time(
        &format!("attention: one head, 2748 tokens, 1 thread ({gflop:.2} GFLOP)"),
        7,
        || blocked_attention(&q1, &k1, &v1, HeadKernel::F32),
    );
    time("attention: composed + blocked (qk-norm + RoPE)", 7, || {
        let t = qkv
            .reshape((1, n, 3, heads, hd))?
            .permute((2, 0, 3, 1, 4))?;
        let q = rope.apply(&ln.forward(&t.get(0)?.contiguous()?)?, false)?;
        let k = rope.apply(&ln.forward(&t.get(1)?.contiguous()?)?, false)?;
        let v = t.get(2)?.contiguous()?;
        blocked_attention(&q, &k, &v, HeadKernel::F32)?
            .transpose(1, 2)?
            .reshape((1, n, c))
    });
    let h = Tensor::randn(0f32, 1.0, (1, n, 4 * c), &dev)?;
    time("gelu (erf) 1374x4096: candle", 7, || h.gelu_erf());
    time("gelu (erf) 1374x4096: fused kernel", 7, || {
        kernels::gelu_erf(&h)
    });
    let x = Tensor::randn(0f32, 1.0, (1, n, c), &dev)?;
    let w = Tensor::randn(0f32, 0.02, (4 * c, c), &dev)?;
    let b = Tensor::zeros(4 * c, DType::F32, &dev)?;
    let fc = candle_nn::Linear::new(w.clone(), Some(b.clone()));
    time("linear 1374x1024 -> 4096: candle", 5, || fc.forward(&x));
    time("linear 1374x1024 -> 4096: fused kernel", 5, || {
        kernels::linear(&x, &w, Some(&b), false)
    });
    time("linear + gelu 1374x1024 -> 4096: fused kernel", 5, || {
        kernels::linear(&x, &w, Some(&b), true)
    });
    // One frame's rows against two frames' (the aggregator's shapes at S = 1 and S = 2),
    // interleaved call by call, as GFLOP/s: whether the products slow down per row when their
    // operands outgrow the caches.
    if asked_for("linear rows A/B") {
        let x2 = Tensor::randn(0f32, 1.0, (1, 2 * n, c), &dev)?;
        for gelu in [false, true] {
            let mut best = [0f64; 2];
            for _ in 0..6 {
                for (i, xi) in [&x, &x2].into_iter().enumerate() {
                    let rows = xi.dim(1)?;
                    let s = Instant::now();
                    std::hint::black_box(kernels::linear(xi, &w, Some(&b), gelu)?);
                    let gflops = 2.0 * (rows * c * 4 * c) as f64 / s.elapsed().as_secs_f64() / 1e9;
                    best[i] = best[i].max(gflops);
                }
            }
            println!(
                "linear rows A/B, 1024 -> 4096{}: 1374 rows best {:.0} GFLOP/s, 2748 rows best {:.0} GFLOP/s",
                if gelu { " + gelu" } else { "" },
                best[0],
                best[1]
            );
        }
    }
    if host.amx {
        use dept3r::kernels::PackedLinear;
        let host = |t: &Tensor| t.flatten_all()?.to_vec1::<f32>();
        let (xh, wh) = (host(&x)?, host(&w)?);
        let fc1 = PackedLinear::new(&wh, 4 * c, c, Some(vec![0.0; 4 * c]));
        time("linear 1374x1024 -> 4096: AMX bf16", 9, || {
            Tensor::from_vec(fc1.forward(&xh, n, false), (n, 4 * c), &dev)
        });
        time("linear + gelu 1374x1024 -> 4096: AMX bf16", 9, || {
            Tensor::from_vec(fc1.forward(&xh, n, true), (n, 4 * c), &dev)
        });
        let hh = host(&h)?;
        let wt2 = host(&w.t()?.contiguous()?)?;
        let fc2 = PackedLinear::new(&wt2, c, 4 * c, None);
        time("linear 1374x4096 -> 1024: AMX bf16", 9, || {
            Tensor::from_vec(fc2.forward(&hh, n, false), (n, c), &dev)
        });
    }
    let wt = w.t()?.contiguous()?;
    let x2 = x.reshape((n, c))?;
    time("matmul 1374x1024 x [1024,4096] contiguous", 5, || {
        x2.matmul(&wt)?.broadcast_add(&b)
    });
    time("matmul 1374x1024 x W^T (2D)", 5, || x2.matmul(&w.t()?));
    let cam = Tensor::randn(0f32, 1.0, (1, 2, 2 * c), &dev)?;
    let w2 = Tensor::randn(0f32, 0.02, (8 * c, 2 * c), &dev)?;
    let fc2 = candle_nn::Linear::new(w2, None);
    time("linear 2x2048 -> 8192 (camera trunk): candle", 9, || {
        fc2.forward(&cam)
    });
    time(
        "linear 2x2048 -> 8192 (camera trunk): fused kernel",
        9,
        || kernels::linear(&cam, fc2.weight(), None, false),
    );
    // DPT convolutions of one 518x518 frame: refinenet1's 256 -> 256 at 148x148 (the heads'
    // largest 3x3 layers), output_conv1's 256 -> 128 at 296x296, output_conv2's 128 -> 32 at
    // 518x518, and the stride-2 1024-channel downsampling at 37x37.
    for (cin, cout, side) in [
        (256usize, 256usize, 148usize),
        (256, 128, 296),
        (128, 32, 518),
    ] {
        let x = Tensor::randn(0f32, 1.0, (1, cin, side, side), &dev)?;
        let w = Tensor::randn(0f32, 0.02, (cout, cin, 3, 3), &dev)?;
        let bias = Tensor::zeros(cout, DType::F32, &dev)?;
        let conv = Conv3x3::from_tensors(w, Some(bias), backend)?;
        let gflop = 2.0 * (side * side * cin * cout * 9) as f64 / 1e9;
        time(
            &format!("conv3x3 {cin}->{cout} at {side}^2 ({gflop:.1} GFLOP)"),
            5,
            || conv.forward(&x),
        );
    }
    let x = Tensor::randn(0f32, 1.0, (1, 1024, 37, 37), &dev)?;
    let w = Tensor::randn(0f32, 0.02, (1024, 1024, 3, 3), &dev)?;
    let cfg = candle_nn::Conv2dConfig {
        padding: 1,
        stride: 2,
        ..Default::default()
    };
    time("conv2d 1024->1024 stride 2 at 37^2 (candle)", 3, || {
        x.conv2d(&w, cfg.padding, cfg.stride, 1, 1)
    });
    let down = Conv3x3::from_tensors(w.clone(), None, backend)?;
    time("conv3x3 1024->1024 stride 2 at 37^2 (ours)", 3, || {
        down.forward_stride2(&x)
    });
    Ok(())
}
