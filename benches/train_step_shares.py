#!/usr/bin/env python3
"""Where a training step's CPU time goes, from a `perf script` dump of a `dept3r train` run
recorded with call graphs (benches/train_profile.sh makes one).

Only samples taken while the steps ran count, on every thread: from the first sample inside
the trainer's step loop (`Trainer::run`) to the first one of the evaluation at its end (the
bench's command evaluates only after its last step). Each sample is put in the first class
that matches, in this order:
  products      the matrix-product microkernels and packing (gemm), the 3x3 convolution's
                direct microkernels (AVX-512, AVX2) and its kernel gradient's (AVX2); a sample
                counts when one of its four frames nearest the leaf is one: the multiply-adds
                themselves
  data          rendering and normalising the training clips
  optimiser     gradient clipping and Adam
  autograd      candle's gradient bookkeeping: the zero-filled buffers and the additions that
                accumulate each node's gradient (GradStore::or_insert, the adds under backward)
  waiting       threads spinning or sleeping between parallel ops (rayon's and candle's pools)
  elementwise on candle's pool thread   candle's worker's share of an elementwise op (its
                stack does not say which)
  everything else, by the candle op or dept3r kernel nearest the leaf
and the table gives each class's share of the step samples. Threads are summed, so with two
threads a share is of CPU time, not of wall time.

  python3 benches/train_step_shares.py perf.txt
"""
import collections
import re
import sys

# perf names an inlined frame without its module path, and the convolution's microkernels are
# inlined into `conv_direct::conv_tile` and `conv_kernel_grad::accumulate` (their leaves are the
# FMA, broadcast and load intrinsics).
PRODUCT = re.compile(r"gemm_f32::microkernel|gemm_common::(pack|gemm)|gemm_f32::gemm|"
                     r"conv_direct::micro|^micro_8x48|^micro_4x3|conv_kernel_grad::micro|"
                     r"dept3r::kernels::amx")


def samples(path):
    block = []
    with open(path, errors="replace") as f:
        for line in f:
            line = line.rstrip("\n")
            if not line.strip():
                if block:
                    yield block
                block = []
            else:
                block.append(line.strip())
    if block:
        yield block


def frame_name(line):
    parts = line.split(" ", 1)
    return parts[1] if len(parts) == 2 else line


def classify(frames):
    joined = "\n".join(frames)
    leaf = frames[0]
    if any(PRODUCT.search(f) for f in frames[:4]):
        return "products"
    if any("candle_core::utils::call_trampoline" in f for f in frames[:4]):
        return "elementwise on candle's pool thread"
    # The first frame from the leaf that names one of these decides (deeper frames of a pool
    # thread's stack can be stale: dwarf unwinding reads whatever the stack holds there).
    for f in frames:
        if re.search(r"candle_core::(tensor|backprop|cpu_backend|storage)|dept3r::(kernels|model)", f):
            break
        if re.search(r"dept3r::train::data::|dept3r::synth::(render|scene|texture|motion)", f):
            return "data"
        if "Adam::step" in f:
            return "optimiser"
    if "Adam::step" in joined:
        return "optimiser"
    if re.search(r"BarrierGuard|rayon_core::(registry::WorkerThread::wait|sleep)|"
                 r"std::thread::park|futex|sched_yield|finish_task_switch|__schedule", joined) \
            and not re.search(r"dept3r::|candle_core::(tensor|backprop|cpu_backend)", leaf):
        if not re.search(r"dept3r::(kernels|model|train)|candle_core::(tensor|backprop)", joined):
            return "waiting"
    if re.match(r"std::sys::backtrace::__rust_begin_short_backtrace", leaf):
        return "waiting"
    in_backward = "backprop" in joined and "::backward" in joined
    if in_backward:
        for f in frames:
            if "GradStore::or_insert" in f or "zeros_like" in f:
                return "autograd: zero-filled gradient buffers"
        # The first candle tensor op from the leaf: an `add` right under `backward` is an
        # accumulation.
        for i, f in enumerate(frames):
            m = re.search(r"candle_core::tensor::Tensor::(\w+)", f)
            if m:
                nxt = frames[i + 1] if i + 1 < len(frames) else ""
                if m.group(1) in ("add", "sub") and "::backward" in nxt:
                    return "autograd: gradient accumulation"
                return f"backward: {m.group(1)}"
            m = re.search(r"<dept3r::kernels::(\w+)::(\w+) as", f)
            if m:
                return f"backward: {m.group(2)}"
        return "backward: other"
    for f in frames:
        m = re.search(r"<dept3r::kernels::(\w+)::(\w+) as", f)
        if m:
            return f"forward: {m.group(2)}"
        m = re.search(r"candle_core::tensor::Tensor::(\w+)", f)
        if m:
            return f"forward: {m.group(1)}"
    return "other"


def main():
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    timed = []
    for block in samples(sys.argv[1]):
        m = re.search(r" (\d+\.\d+): ", block[0])
        if not m:
            continue
        timed.append((float(m.group(1)), [frame_name(l) for l in block[1:]]))
    timed.sort(key=lambda t: t[0])
    start = next((t for t, f in timed if any("Trainer::run" in x for x in f)
                  and not any("evaluate" in x for x in f)), None)
    end = next((t for t, f in timed if start is not None and t > start
                and any("evaluate" in x for x in f)), None)
    if start is None:
        sys.exit("no sample inside the training steps (was the run recorded with --call-graph?)")
    end = end if end is not None else timed[-1][0] + 1
    counts = collections.Counter()
    skipped = 0
    for t, frames in timed:
        if not (start <= t < end) or not frames:
            skipped += 1
            continue
        counts[classify(frames)] += 1
    total = sum(counts.values())
    print(f"{total} samples while the steps ran, {end - start:.1f} s ({skipped} before or after)")
    print("| share | class |")
    print("|---|---|")
    for name, n in counts.most_common(25):
        print(f"| {100 * n / total:.1f}% | {name} |")
    print(f"outside the products: {100 * (total - counts['products']) / total:.1f}%")


if __name__ == "__main__":
    main()
