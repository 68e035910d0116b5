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
  PYTHONPATH=UPSTREAM python3 benches/pytorch_reference.py --case tracker --frames S --queries N \
      [--runs 1] [--warmup 0] [--threads 2] [--mem-limit-gb 20] [--timeout 900] [--stages]
  PYTHONPATH=UPSTREAM python3 benches/pytorch_reference.py --case tracker-sweep \
      [--frames-list 4,10] [--queries-list 1000,...,64000] [same options as tracker]
  python3 benches/pytorch_reference.py --case tracker-estimate [--frames-list ...] [--queries-list ...]

--case tiny rebuilds the tiny_a model as tests/fixtures/vggt_tiny_a/README.md describes, checks
its outputs against the fixture and times 50 calls; --case 1b times VGGT() with random weights
on S random 518x518 frames. --stages prints per-stage times (forward hooks) of each 1b call.

--case tracker times upstream's tracker alone (BaseTrackerPredictor with the arguments
vggt/heads/track_head.py gives it in VGGT(): latent 128, hidden 384, 7 correlation levels of radius
4, stride 2, depth 6, confidence; 4 iterations) with random weights on random [1, S, 128, 259, 259]
feature maps (a 518x518 input at stride 2) and N queries uniform over the 518x518 image, float32
under torch.no_grad, like `dept3r bench tracker`. Each configuration runs in a fresh child process
whose data segment is capped (RLIMIT_DATA: --mem-limit-gb, lowered to MemAvailable less 2 GiB so a
run never drives the machine into its OOM killer) and whose wall time is bounded (--timeout); peak
RSS is the child's (wait4). Upstream materialises every level's full N x S x H x W correlation
volume in every iteration, so past some N it reports "out of memory" with the bytes the failed
allocation asked for, next to needs_gib_estimate (see tracker_memory_estimate). One JSON line per
configuration goes to stdout; progress goes to stderr. --case tracker-estimate prints the estimates
alone, running nothing. --stages adds the seconds spent building the pyramid, in the correlation
lookup and in the update-former.
"""

import argparse
import contextlib
import json
import os
import re
import resource
import signal
import statistics
import subprocess
import sys
import tempfile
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


# VGGT-1B's tracker as vggt/heads/track_head.py builds it (TrackHead's defaults; depth and
# max_scale are BaseTrackerPredictor's), and the grid benches/tracker_vs_pytorch.sh sweeps by default.
TRACKER_ARGS = dict(latent_dim=128, hidden_size=384, corr_levels=7, corr_radius=4, stride=2, depth=6,
                    predict_conf=True)
TRACKER_ITERS = 4
TRACKER_IMAGE = 518
TRACKER_GRID_FRAMES = [4, 10]
TRACKER_GRID_QUERIES = [1000, 2000, 4000, 8000, 16000, 22500, 32000, 64000]
GIB = 2 ** 30


def tracker_map_side():
    # DPTHead(down_ratio=2) gives the feature maps of a 518 input a side of 259
    return TRACKER_IMAGE // TRACKER_ARGS["stride"]


def tracker_level_sides():
    # CorrBlock's pyramid: avg_pool2d(kernel 2, stride 2) floors each side: 259, 129, 64, ..., 4
    sides = [tracker_map_side()]
    for _ in range(TRACKER_ARGS["corr_levels"] - 1):
        sides.append(sides[-1] // 2)
    return sides


def tracker_memory_estimate(frames, queries):
    """Memory upstream's tracker needs at its peak, from the tensor sizes of its forward (float32).

    corr_sample builds each level's volume with one matmul, (S, N, C) x (S, C, H*W), then divides
    it by sqrt(C) into a second tensor of the same size, so the peak holds two level-0 volumes; the
    other levels (a third of level 0 together) come after level 0's pair is down to one. The rest
    is per-token activations of the update-former (N*S tokens of width 384, MLP 1536, nine
    384-wide tensors and the MLP's two 1536-wide ones alive at once), the correlation features
    and embeddings around it, the feature maps (input, layer-normed copy, pyramid), and the
    process itself (torch with its libraries and the 43 M parameters: the RSS right after the
    model is built, about 0.7 GiB here).
    Returns a dict of GiB: volume_sum (every level's N*S*H*W*4 bytes, what one iteration's
    volumes amount to), volume_peak (what is alive at once), rest, total (volume_peak + rest)."""
    s, n, c = frames, queries, TRACKER_ARGS["latent_dim"]
    sides = tracker_level_sides()
    volumes = [n * s * side * side * 4 for side in sides]
    volume_peak = max(2 * volumes[0], volumes[0] + 2 * volumes[1])
    tokens = n * s
    window = (2 * TRACKER_ARGS["corr_radius"] + 1) ** 2 * TRACKER_ARGS["corr_levels"]  # 567
    hidden = TRACKER_ARGS["hidden_size"]
    # update-former block: 9 hidden-wide tensors (tokens, norms, q/k/v, attention, residuals) and
    # the MLP's fc1 output with its GELU; around it: corr features (pyramid list, cat, MLP), the
    # transformer input and its sums (3 x 388), track features and their copies (3 x 128)
    per_token = 4 * (9 * hidden + 2 * 4 * hidden + 3 * window + 2 * hidden + 3 * (3 * c + 4) + 3 * c)
    fmaps = s * c * sides[0] * sides[0] * 4 * (2 + 1 / 3)
    pos_embed = (3 * c + 4) * sides[0] * sides[0] * 4
    process = 0.7 * GIB
    rest = tokens * per_token + fmaps + pos_embed + process
    return {"volume_sum_gib": sum(volumes) / GIB, "volume_peak_gib": volume_peak / GIB,
            "rest_gib": rest / GIB, "needs_gib_estimate": (volume_peak + rest) / GIB}


def mem_available_bytes():
    with open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    return None


def tracker_child(args):
    """One configuration, in this (child) process: cap the data segment, build, time, print."""
    limit = args.rlimit_bytes
    resource.setrlimit(resource.RLIMIT_DATA, (limit, limit))
    result = {"impl": "pytorch", "frames": args.frames, "queries": args.queries}
    try:
        from vggt.heads.track_modules.base_track_predictor import BaseTrackerPredictor
        from vggt.heads.track_modules import blocks

        stages = {"corr_pyramid": 0.0, "corr_sample": 0.0, "updateformer": 0.0}
        if args.stages:
            # time the library's pieces by wrapping them here; upstream's files stay as they are
            def timed(name, f):
                def wrapper(*a, **k):
                    t0 = time.perf_counter()
                    try:
                        return f(*a, **k)
                    finally:
                        stages[name] += time.perf_counter() - t0
                return wrapper

            blocks.CorrBlock.__init__ = timed("corr_pyramid", blocks.CorrBlock.__init__)
            blocks.CorrBlock.corr_sample = timed("corr_sample", blocks.CorrBlock.corr_sample)
            blocks.EfficientUpdateFormer.forward = timed("updateformer", blocks.EfficientUpdateFormer.forward)

        torch.manual_seed(0)
        tracker = BaseTrackerPredictor(**TRACKER_ARGS).float().eval()
        g = torch.Generator().manual_seed(1234)
        side = tracker_map_side()
        fmaps = torch.randn(1, args.frames, TRACKER_ARGS["latent_dim"], side, side, generator=g)
        queries = torch.rand(1, args.queries, 2, generator=g) * (TRACKER_IMAGE - 1)
        result["rss_before_mib"] = round(cur_rss_mib(), 1)
        times, cpu_times = [], []
        with torch.no_grad():
            for i in range(args.warmup + args.runs):
                for k in stages:
                    stages[k] = 0.0
                t0, c0 = time.perf_counter(), time.process_time()
                out = tracker(query_points=queries, fmaps=fmaps, iters=TRACKER_ITERS)
                dt, dc = time.perf_counter() - t0, time.process_time() - c0
                del out
                print(f"  tracker S={args.frames} N={args.queries} {'warmup' if i < args.warmup else 'run'} "
                      f"{i}: {dt:.3f} s wall, {dc:.3f} s CPU", file=sys.stderr, flush=True)
                if i >= args.warmup:
                    times.append(dt)
                    cpu_times.append(dc)
        # cpu_s (all threads' user + system time) stays meaningful when other jobs share the cores
        result.update(status="ok", wall_s=round(statistics.median(times), 4), runs=len(times),
                      runs_s=[round(t, 4) for t in times], cpu_s=round(statistics.median(cpu_times), 4))
        if args.stages:
            result["stages_s"] = {k: round(v, 4) for k, v in stages.items()}
    except (RuntimeError, MemoryError) as e:
        msg = str(e)
        if not isinstance(e, MemoryError) and "allocate" not in msg and "memory" not in msg.lower():
            raise
        tried = re.search(r"tried to allocate (\d+) bytes", msg)
        result.update(status="out of memory", wall_s=None, runs=0,
                      tried_bytes=int(tried.group(1)) if tried else None,
                      detail=msg.strip().splitlines()[-1][:300] if msg.strip() else type(e).__name__)
    print(json.dumps(result), flush=True)
    return 0


def tracker_config(args, frames, queries):
    """Runs one configuration in a fresh child of this script; returns its result dict, with the
    child's peak RSS, the memory limit it ran under and the estimate added."""
    limit = int(args.mem_limit_gb * GIB)
    avail = mem_available_bytes()
    if avail is not None:
        limit = min(limit, avail - 2 * GIB)
    limit = max(limit, GIB)
    est = tracker_memory_estimate(frames, queries)
    base = {"impl": "pytorch", "frames": frames, "queries": queries, "wall_s": None, "runs": 0,
            "peak_rss_mib": None}
    cmd = [sys.executable, os.path.abspath(__file__), "--case", "tracker", "--child",
           "--frames", str(frames), "--queries", str(queries), "--threads", str(args.threads),
           "--warmup", str(args.warmup), "--runs", str(args.runs), "--rlimit-bytes", str(limit)]
    if args.stages:
        cmd.append("--stages")
    print(f"tracker S={frames} N={queries}: child with RLIMIT_DATA {limit / GIB:.1f} GiB, timeout "
          f"{args.timeout:.0f} s, estimated need {est['needs_gib_estimate']:.1f} GiB", file=sys.stderr, flush=True)
    t0 = time.monotonic()
    with tempfile.TemporaryFile(mode="w+") as out:
        child = subprocess.Popen(cmd, stdout=out)
        status, usage, timed_out = None, None, False
        while True:
            pid, status, usage = os.wait4(child.pid, os.WNOHANG)
            if pid:
                break
            if time.monotonic() - t0 > args.timeout:
                child.kill()
                pid, status, usage = os.wait4(child.pid, 0)
                timed_out = True
                break
            time.sleep(0.2)
        child.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        lines = [l for l in out.read().splitlines() if l.startswith("{")]
    result = dict(base)
    if lines:
        result.update(json.loads(lines[-1]))
    elif timed_out:
        result.update(status="timeout", detail=f"killed after {args.timeout:.0f} s")
    elif child.returncode == -signal.SIGKILL:
        result.update(status="out of memory", detail="killed by SIGKILL (the kernel's OOM killer?)")
    else:
        result.update(status="error", detail=f"child exited with {child.returncode}")
    result["peak_rss_mib"] = round(usage.ru_maxrss / 1024.0, 1)  # Linux: KiB
    result["mem_limit_gib"] = round(limit / GIB, 2)
    result["threads"] = args.threads
    result["warmup"] = args.warmup
    result["torch"] = torch.__version__
    result.update({k: round(v, 3) for k, v in est.items()})
    return result


def int_list(text):
    return [int(float(v)) for v in text.split(",") if v.strip()]


def run_tracker(args):
    if args.child:
        return tracker_child(args)
    print(json.dumps(tracker_config(args, args.frames, args.queries)), flush=True)
    return 0


def run_tracker_sweep(args):
    for frames in int_list(args.frames_list):
        for queries in int_list(args.queries_list):
            print(json.dumps(tracker_config(args, frames, queries)), flush=True)
    return 0


def run_tracker_estimate(args):
    for frames in int_list(args.frames_list):
        for queries in int_list(args.queries_list):
            est = tracker_memory_estimate(frames, queries)
            print(json.dumps({"frames": frames, "queries": queries, **{k: round(v, 3) for k, v in est.items()}}))
    return 0


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--case", choices=["tiny", "1b", "block", "tracker", "tracker-sweep", "tracker-estimate"],
                   required=True)
    p.add_argument("--frames", type=int, default=1, help="number of frames S (1b and tracker cases)")
    p.add_argument("--queries", type=int, default=1000, help="tracker case: number of query points N")
    p.add_argument("--frames-list", default=",".join(map(str, TRACKER_GRID_FRAMES)),
                   help="tracker-sweep/-estimate: comma-separated S values")
    p.add_argument("--queries-list", default=",".join(map(str, TRACKER_GRID_QUERIES)),
                   help="tracker-sweep/-estimate: comma-separated N values")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--warmup", type=int, default=None, help="warm-up calls (default: tiny 3, 1b 1, tracker 0)")
    p.add_argument("--runs", type=int, default=None, help="timed calls (default: tiny 50, 1b 2, tracker 1)")
    p.add_argument("--bf16", action="store_true", help="wrap the forward in torch.autocast(DEVICE, bfloat16)")
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu", help="1b case: where the model runs")
    p.add_argument("--stages", action="store_true", help="1b and tracker cases: per-stage times of each call")
    p.add_argument("--mem-limit-gb", type=float, default=20.0,
                   help="tracker cases: the child's data-segment cap in GiB (lowered to MemAvailable - 2 GiB)")
    p.add_argument("--timeout", type=float, default=900.0, help="tracker cases: seconds before a child is killed")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--rlimit-bytes", type=int, default=None, help=argparse.SUPPRESS)
    args = p.parse_args()

    if args.case == "tracker-estimate":
        return run_tracker_estimate(args)
    torch.set_num_threads(args.threads)
    if args.case.startswith("tracker"):
        if args.warmup is None:
            args.warmup = 0
        if args.runs is None:
            args.runs = 1
        # stdout carries the JSON lines alone
        if not args.child:
            print(f"torch {torch.__version__}, threads={torch.get_num_threads()}, python {sys.version.split()[0]}",
                  file=sys.stderr, flush=True)
        if args.case == "tracker":
            return run_tracker(args)
        return run_tracker_sweep(args)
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
