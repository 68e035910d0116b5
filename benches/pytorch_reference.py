#!/usr/bin/env python3
"""PyTorch reference timings of upstream VGGT on the CPU, to run back to back with `dept3r bench`
(the machine's speed swings too much for figures taken at other times to compare).

Not part of the tests. Needs torch 2.15.0, numpy, safetensors, einops, huggingface_hub and pillow
(`pip install torch==2.15.0 numpy safetensors einops huggingface_hub pillow`), and a checkout of
github.com/facebookresearch/vggt (the fixture's commit 44b3afbd1869d8bde4894dd8ea1e293112dd5eba)
whose folder is on PYTHONPATH; this project ships none of its code.

  PYTHONPATH=UPSTREAM python3 benches/pytorch_reference.py --case tiny [--threads 2]
  PYTHONPATH=UPSTREAM python3 benches/pytorch_reference.py --case block [--runs 5]
  PYTHONPATH=UPSTREAM python3 benches/pytorch_reference.py --case 1b --frames S \
      [--threads 2] [--warmup 1] [--runs 2] [--bf16] [--stages] [--device cuda]

--case tiny rebuilds the tiny_a model as tests/fixtures/vggt_tiny_a/README.md describes, checks
its outputs against the fixture and times 50 calls; --case 1b times VGGT() with random weights
on S random 518x518 frames. --stages prints per-stage times (forward hooks) of each 1b call.
"""

import argparse
import contextlib
import os
import resource
import statistics
import sys
import time
from functools import partial

import torch

FIXTURE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "fixtures", "vggt_tiny_a")


def peak_rss_mib():
    # Linux: ru_maxrss is in KiB
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def cur_rss_mib():
    # current resident set size (VmRSS, KiB) from /proc
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def build_tiny():
    from vggt.models.vggt import VGGT
    from vggt.models.aggregator import Aggregator
    from vggt.heads.camera_head import CameraHead
    from vggt.heads.dpt_head import DPTHead
    from vggt.layers.vision_transformer import DinoVisionTransformer
    from vggt.layers import NestedTensorBlock, MemEffAttention

    torch.manual_seed(0)
    # 1.
    model = VGGT(img_size=70, patch_size=14, embed_dim=128, enable_camera=True, enable_point=True,
                 enable_depth=True, enable_track=False)
    # 2.
    model.aggregator = Aggregator(img_size=70, patch_size=14, embed_dim=128, depth=2, num_heads=2, mlp_ratio=4.0,
                                  num_register_tokens=4, qkv_bias=True, proj_bias=True, ffn_bias=True,
                                  patch_embed="dinov2_vits14_reg", aa_order=["frame", "global"], aa_block_size=1,
                                  qk_norm=True, rope_freq=100, init_values=0.01)
    # 3.
    model.aggregator.patch_embed = DinoVisionTransformer(
        img_size=70, patch_size=14, embed_dim=128, depth=2, num_heads=2, mlp_ratio=4,
        block_fn=partial(NestedTensorBlock, attn_class=MemEffAttention), num_register_tokens=4,
        interpolate_antialias=True, interpolate_offset=0.0, block_chunks=0, init_values=1.0)
    model.aggregator.patch_embed.mask_token.requires_grad_(False)
    # 4.
    model.camera_head = CameraHead(dim_in=256, trunk_depth=2, pose_encoding_type="absT_quaR_FoV", num_heads=2,
                                   mlp_ratio=4, init_values=0.01, trans_act="linear", quat_act="linear",
                                   fl_act="relu")
    # 5.
    model.point_head = DPTHead(dim_in=256, patch_size=14, output_dim=4, activation="inv_log",
                               conf_activation="expp1", features=32, out_channels=[16, 32, 64, 64],
                               intermediate_layer_idx=[0, 0, 1, 1], pos_embed=True, feature_only=False,
                               down_ratio=1)
    # 6.
    model.depth_head = DPTHead(dim_in=256, patch_size=14, output_dim=2, activation="exp",
                               conf_activation="expp1", features=32, out_channels=[16, 32, 64, 64],
                               intermediate_layer_idx=[0, 0, 1, 1], pos_embed=True, feature_only=False,
                               down_ratio=1)
    # 7.
    model.float().eval()
    return model


def autocast_ctx(bf16, device="cpu"):
    if bf16:
        return torch.autocast(device, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def synchronize(device):
    if device == "cuda":
        torch.cuda.synchronize()


def run_tiny(args):
    from safetensors.torch import load_file

    model = build_tiny()
    sd = load_file(os.path.join(FIXTURE, "weights.safetensors"))
    model.load_state_dict(sd, strict=True)
    model.eval()
    images = load_file(os.path.join(FIXTURE, "input.safetensors"))["images"]
    ref = load_file(os.path.join(FIXTURE, "output.safetensors"))

    with torch.no_grad():
        with autocast_ctx(args.bf16):
            out = model(images)
        ok = True
        for key in ["pose_enc", "depth", "world_points", "depth_conf", "world_points_conf"]:
            a = out[key].float()
            b = ref[key]
            if tuple(a.shape) != tuple(b.shape):
                print(f"check {key}: SHAPE MISMATCH {tuple(a.shape)} vs {tuple(b.shape)}")
                ok = False
                continue
            d = (a - b).abs().max().item()
            print(f"check {key:18s} shape={list(a.shape)} max_abs_diff={d:.3e}")
            if d > 1e-4:
                ok = False
        pl = torch.stack(out["pose_enc_list"]).float()
        d = (pl - ref["pose_enc_list"]).abs().max().item()
        print(f"check {'pose_enc_list':18s} shape={list(pl.shape)} max_abs_diff={d:.3e}")
        if d > 1e-4:
            ok = False
        if args.bf16:
            print("check: bf16 autocast run, not expected to match the float32 golden outputs (diffs informational)")
            ok = True
        else:
            print("check:", "OK" if ok else "FAILED (diff > 1e-4)")

        for _ in range(args.warmup if args.warmup is not None else 3):
            with autocast_ctx(args.bf16):
                model(images)
        times = []
        for _ in range(args.runs if args.runs is not None else 50):
            t0 = time.perf_counter()
            with autocast_ctx(args.bf16):
                model(images)
            times.append(time.perf_counter() - t0)

    med = statistics.median(times)
    rss = peak_rss_mib()
    print(f"tiny: {len(times)} runs, median {med * 1e3:.3f} ms, min {min(times) * 1e3:.3f} ms, "
          f"peak RSS {rss:.1f} MiB (includes building the default-sized submodules of step 1, "
          f"which are then replaced), current RSS {cur_rss_mib():.1f} MiB")
    print(f"RESULT case=tiny frames={images.shape[0]} threads={args.threads} bf16={int(args.bf16)} "
          f"median_s={med:.6f} min_s={min(times):.6f} "
          f"runs_s=[{','.join(f'{t:.6f}' for t in times)}] peak_rss_mib={rss:.1f}")
    return 0 if ok else 1


def run_1b(args):
    from vggt.models.vggt import VGGT

    torch.manual_seed(0)
    t0 = time.perf_counter()
    model = VGGT()
    model.eval()
    dev = args.device
    model.to(dev)
    nparams = sum(p.numel() for p in model.parameters())
    print(f"1b: built VGGT() with {nparams} parameters in {time.perf_counter() - t0:.1f} s")

    g = torch.Generator().manual_seed(1234)
    images = torch.rand(args.frames, 3, 518, 518, generator=g).to(dev)
    stages = {}
    if args.stages:
        def start(name):
            def hook(module, inputs):
                synchronize(dev)
                stages[name] = -time.perf_counter()
            return hook

        def stop(name):
            def hook(module, inputs, output):
                synchronize(dev)
                stages[name] += time.perf_counter()
            return hook

        parts = {"vit": model.aggregator.patch_embed, "aggregator": model.aggregator,
                 "camera_head": model.camera_head, "depth_head": model.depth_head,
                 "point_head": model.point_head}
        for name, module in parts.items():
            module.register_forward_pre_hook(start(name))
            module.register_forward_hook(stop(name))

    def report_stages():
        if stages:
            print("  stages: " + ", ".join(f"{k} {v:.2f} s" for k, v in stages.items()), flush=True)

    times = []
    with torch.no_grad():
        for i in range(args.warmup if args.warmup is not None else 1):
            t0 = time.perf_counter()
            with autocast_ctx(args.bf16, dev):
                out = model(images)
            synchronize(dev)
            print(f"warmup {i}: {time.perf_counter() - t0:.3f} s", flush=True)
            report_stages()
            del out
        for i in range(args.runs if args.runs is not None else 2):
            t0 = time.perf_counter()
            with autocast_ctx(args.bf16, dev):
                out = model(images)
            synchronize(dev)
            dt = time.perf_counter() - t0
            times.append(dt)
            print(f"run {i}: {dt:.3f} s", flush=True)
            report_stages()
            del out

    med = statistics.median(times) if times else float("nan")
    rss = peak_rss_mib()
    gpu = ""
    if dev == "cuda":
        gpu = f", peak GPU memory {torch.cuda.max_memory_allocated() / 2**20:.0f} MiB"
    print(f"1b: frames={args.frames} median {med:.3f} s, peak RSS {rss:.1f} MiB, current RSS {cur_rss_mib():.1f} MiB{gpu}")
    print(f"RESULT case=1b device={dev} frames={args.frames} threads={args.threads} bf16={int(args.bf16)} "
          f"median_s={med:.4f} runs_s=[{','.join(f'{t:.4f}' for t in times)}] peak_rss_mib={rss:.1f}")
    return 0


def run_block(args):
    """One transformer block of VGGT-1B's shapes (width 1024, 16 heads, MLP 4096) at one and two
    518x518 frames (1374 tokens each): the ViT's block, and the aggregator's with qk-norm and
    RoPE, frame and global attention. Comparable with `cargo bench --bench kernels block`."""
    from vggt.layers import NestedTensorBlock, MemEffAttention
    from vggt.layers.block import Block
    from vggt.layers.rope import RotaryPositionEmbedding2D, PositionGetter

    torch.manual_seed(0)
    vit = NestedTensorBlock(dim=1024, num_heads=16, mlp_ratio=4, qkv_bias=True, proj_bias=True,
                            ffn_bias=True, init_values=1.0, attn_class=MemEffAttention).eval()
    rope = RotaryPositionEmbedding2D(frequency=100)
    agg = Block(dim=1024, num_heads=16, mlp_ratio=4.0, qkv_bias=True, proj_bias=True, ffn_bias=True,
                init_values=0.01, qk_norm=True, rope=rope).eval()
    n = 1374

    def positions(b):
        pos = PositionGetter()(b, 37, 37, device="cpu") + 1
        return torch.cat([torch.zeros(b, 5, 2, dtype=pos.dtype), pos], dim=1)

    x1, x2 = torch.randn(1, n, 1024), torch.randn(2, n, 1024)
    cases = [
        ("block 1374x1024 (ViT)", lambda: vit(x1)),
        ("block 2x1374x1024 (ViT, 2 frames)", lambda: vit(x2)),
        ("block 1374x1024 (aggregator: qk-norm, RoPE)", lambda p=positions(1): agg(x1, pos=p)),
        ("block 2x1374x1024 (frame, 2 frames)", lambda p=positions(2): agg(x2, pos=p)),
        ("block 1x2748x1024 (global, 2 frames)",
         lambda p=positions(2).reshape(1, 2 * n, 2), xg=x2.reshape(1, 2 * n, 1024): agg(xg, pos=p)),
    ]
    runs = args.runs if args.runs is not None else 5
    with torch.no_grad():
        for name, f in cases:
            f()
            times = []
            for _ in range(runs):
                t0 = time.perf_counter()
                f()
                times.append((time.perf_counter() - t0) * 1e3)
            times.sort()
            print(f"{name:<44} best {times[0]:9.3f} ms   median {times[len(times) // 2]:9.3f} ms", flush=True)
    return 0


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--case", choices=["tiny", "1b", "block"], required=True)
    p.add_argument("--frames", type=int, default=1, help="number of frames S (1b case)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--warmup", type=int, default=None, help="warm-up calls (default: tiny 3, 1b 1)")
    p.add_argument("--runs", type=int, default=None, help="timed calls (default: tiny 50, 1b 2)")
    p.add_argument("--bf16", action="store_true", help="wrap the forward in torch.autocast(DEVICE, bfloat16)")
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu", help="1b case: where the model runs")
    p.add_argument("--stages", action="store_true", help="1b case: per-stage times of each call")
    args = p.parse_args()

    torch.set_num_threads(args.threads)
    print(f"RSS after import torch: {cur_rss_mib():.1f} MiB")
    print(f"torch {torch.__version__}, threads={torch.get_num_threads()}, interop={torch.get_num_interop_threads()}, "
          f"bf16={args.bf16}, python {sys.version.split()[0]}", flush=True)
    if args.case == "tiny":
        return run_tiny(args)
    if args.case == "block":
        return run_block(args)
    return run_1b(args)


if __name__ == "__main__":
    sys.exit(main())
