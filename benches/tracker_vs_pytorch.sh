#!/usr/bin/env bash
# The track head's tracker, dept3r against upstream VGGT under PyTorch, run back to back on this
# machine for each (S frames, N queries) and printed as a markdown table (the CPU's speed swings
# too much between runs taken at other times for their figures to compare).
#
# Needs (it builds nothing):
#  - a dept3r binary with `dept3r bench tracker` (e.g. `cargo build --release --bin dept3r`, then
#    target/release/dept3r), given as the first argument;
#  - python3 with torch 2.15.0, numpy and einops (see benches/pytorch_reference.py), and a
#    checkout of github.com/facebookresearch/vggt at 44b3afbd1869d8bde4894dd8ea1e293112dd5eba
#    (VGGT_SRC, the folder holding vggt/); this project ships none of its code;
#  - lscpu, timeout (coreutils); Linux (/proc/meminfo, RLIMIT_DATA).
#
#   benches/tracker_vs_pytorch.sh target/release/dept3r
#   FRAMES=4 QUERIES="1000 2000" RUNS=1 VGGT_SRC=~/vggt benches/tracker_vs_pytorch.sh target/release/dept3r
#   SIDES=pytorch FRAMES=4 QUERIES=1000 benches/tracker_vs_pytorch.sh -
#
# Settings (environment):
#   FRAMES        S values, space-separated              (default "4 10")
#   QUERIES       N values, space-separated              (default "1000 2000 4000 8000 16000 22500 32000 64000")
#   RUNS          timed calls per configuration           (default 1; the median is reported)
#   WARMUP        untimed calls before them               (default 0)
#   THREADS       threads of both sides (torch.set_num_threads, RAYON_NUM_THREADS)  (default 2)
#   VGGT_SRC      upstream checkout put on PYTHONPATH     (default /work/upstream-vggt)
#   PYTHON        interpreter with torch                  (default python3)
#   MEM_LIMIT_GB  data-segment cap of each run in GiB, lowered to MemAvailable - 2 GiB (default 20)
#   TIMEOUT_S     wall-time cap of each run in seconds    (default 900)
#   NICE          niceness of both sides                  (default 10: the machine is shared)
#   SIDES         both | dept3r | pytorch                 (default both; "-" may stand for the
#                 binary when SIDES=pytorch)
#   JSONL         file that also receives every JSON line (default: none)
#
# Each configuration runs in a fresh process on each side, so peak RSS is per configuration.
# Upstream builds every correlation level's full N x S x H x W volume in each of its 4 iterations,
# so from some N on its cell reads "OOM" with the bytes its failed allocation asked for and the
# memory it would need (`python3 benches/pytorch_reference.py --case tracker-estimate` prints the
# estimates without running anything). A run past TIMEOUT_S reads "timeout". The output starts
# with the CPU's model name (lscpu), the load average and the versions. Wall times on a loaded
# machine mislead; the CPU seconds (all threads) are shown beside them where a side reports them.
set -uo pipefail
cd "$(dirname "$0")/.."

usage() { sed -n '2,/^set -uo/p' "$0" | sed '$d' | sed 's/^# \{0,1\}//'; }
if [ $# -lt 1 ] || [ "$1" = "-h" ] || [ "$1" = "--help" ]; then
  usage
  exit 2
fi
DEPT3R=$1
FRAMES=${FRAMES:-"4 10"}
QUERIES=${QUERIES:-"1000 2000 4000 8000 16000 22500 32000 64000"}
RUNS=${RUNS:-1}
WARMUP=${WARMUP:-0}
THREADS=${THREADS:-2}
VGGT_SRC=${VGGT_SRC:-/work/upstream-vggt}
PYTHON=${PYTHON:-python3}
MEM_LIMIT_GB=${MEM_LIMIT_GB:-20}
TIMEOUT_S=${TIMEOUT_S:-900}
NICE=${NICE:-10}
SIDES=${SIDES:-both}
JSONL=${JSONL:-}

case "$SIDES" in both | dept3r | pytorch) ;; *) echo "SIDES must be both, dept3r or pytorch, not '$SIDES'" >&2; exit 2 ;; esac
if [ "$SIDES" != pytorch ] && [ ! -x "$DEPT3R" ]; then
  echo "the dept3r binary '$DEPT3R' is not an executable file (build it first; this script builds nothing)" >&2
  exit 2
fi
if [ "$SIDES" != dept3r ] && [ ! -f "$VGGT_SRC/vggt/heads/track_modules/base_track_predictor.py" ]; then
  echo "VGGT_SRC='$VGGT_SRC' holds no vggt/heads/track_modules/base_track_predictor.py (upstream checkout at 44b3afb)" >&2
  exit 2
fi
for v in RUNS WARMUP THREADS TIMEOUT_S NICE; do
  if ! [[ ${!v} =~ ^[0-9]+$ ]]; then echo "$v must be a whole number, not '${!v}'" >&2; exit 2; fi
done
if ! [[ $MEM_LIMIT_GB =~ ^[0-9]+([.][0-9]+)?$ ]]; then echo "MEM_LIMIT_GB must be a number, not '$MEM_LIMIT_GB'" >&2; exit 2; fi

RESULTS=$(mktemp)
trap 'rm -f "$RESULTS"' EXIT

record() { # one JSON line: into the results, to stderr as progress, and to JSONL if set
  echo "$1" >>"$RESULTS"
  echo "$1" >&2
  if [ -n "$JSONL" ]; then echo "$1" >>"$JSONL"; fi
}

# the data-segment cap in KiB for ulimit -d: MEM_LIMIT_GB, at most MemAvailable - 2 GiB
limit_kib() {
  awk -v gb="$MEM_LIMIT_GB" '/^MemAvailable:/ { a = $2 - 2 * 1024 * 1024 } END {
    l = gb * 1024 * 1024; if (a != "" && a < l) l = a; if (l < 1024 * 1024) l = 1024 * 1024; printf "%d", l }' /proc/meminfo
}

run_dept3r() { # S N
  local s=$1 n=$2 kib out rc line
  kib=$(limit_kib)
  out=$( (ulimit -d "$kib" && exec env RAYON_NUM_THREADS="$THREADS" timeout -s KILL "$TIMEOUT_S" \
    nice -n "$NICE" "$DEPT3R" bench tracker --frames "$s" --queries "$n" --warmup "$WARMUP" --runs "$RUNS" --json) )
  rc=$?
  line=$(printf '%s\n' "$out" | grep '^{' | tail -n 1)
  if [ -n "$line" ]; then
    record "$line"
  elif [ $rc -eq 137 ] || [ $rc -eq 124 ]; then
    record "{\"impl\":\"dept3r\",\"frames\":$s,\"queries\":$n,\"status\":\"timeout\",\"detail\":\"killed after $TIMEOUT_S s (or by the OOM killer)\"}"
  else
    record "{\"impl\":\"dept3r\",\"frames\":$s,\"queries\":$n,\"status\":\"error\",\"detail\":\"exit status $rc under a $((kib / 1024)) MiB data limit\"}"
  fi
}

run_pytorch() { # S N
  local s=$1 n=$2 out rc line
  out=$(PYTHONPATH="$VGGT_SRC${PYTHONPATH:+:$PYTHONPATH}" timeout -s KILL $((TIMEOUT_S + 300)) \
    nice -n "$NICE" "$PYTHON" benches/pytorch_reference.py --case tracker --frames "$s" --queries "$n" \
    --warmup "$WARMUP" --runs "$RUNS" --threads "$THREADS" --mem-limit-gb "$MEM_LIMIT_GB" --timeout "$TIMEOUT_S")
  rc=$?
  line=$(printf '%s\n' "$out" | grep '^{' | tail -n 1)
  if [ -n "$line" ]; then
    record "$line"
  else
    record "{\"impl\":\"pytorch\",\"frames\":$s,\"queries\":$n,\"status\":\"error\",\"detail\":\"pytorch_reference.py exited with $rc\"}"
  fi
}

CPU=$(lscpu | sed -n 's/^Model name:[[:space:]]*//p' | head -n 1)
echo "# Tracker: dept3r vs upstream VGGT (PyTorch), VGGT-1B sizes, random weights, 518x518 input"
echo
echo "- CPU: ${CPU:-unknown} ($(nproc) cores visible); threads per side: $THREADS; nice $NICE"
echo "- load average at start: $(cut -d' ' -f1-3 /proc/loadavg)"
echo "- $(date -u '+%Y-%m-%d %H:%M UTC'); runs $RUNS (median), warmup $WARMUP; caps: ${MEM_LIMIT_GB} GiB data (at most MemAvailable - 2 GiB), ${TIMEOUT_S} s"
if [ "$SIDES" != pytorch ]; then
  echo "- dept3r: $DEPT3R ($("$DEPT3R" --version 2>/dev/null | head -n 1))"
fi
if [ "$SIDES" != dept3r ]; then
  echo "- PyTorch: $("$PYTHON" -c 'import torch; print("torch", torch.__version__)' 2>/dev/null), upstream $VGGT_SRC"
fi
echo

for s in $FRAMES; do
  for n in $QUERIES; do
    if [ "$SIDES" != pytorch ]; then run_dept3r "$s" "$n"; fi
    if [ "$SIDES" != dept3r ]; then run_pytorch "$s" "$n"; fi
  done
done

"$PYTHON" - "$RESULTS" "$FRAMES" "$QUERIES" <<'EOF'
import json, sys

results = {}
for line in open(sys.argv[1]):
    try:
        r = json.loads(line)
        results[(r["impl"], int(r["frames"]), int(r["queries"]))] = r
    except (ValueError, KeyError):
        pass


def wall(r):
    if r is None:
        return "-"
    status = r.get("status")
    if status == "ok":
        cpu = r.get("cpu_s")
        return f"{r['wall_s']:.2f}" + (f" ({cpu:.1f} CPU)" if cpu is not None else "")
    if status == "out of memory":
        return "OOM"
    return status or "?"


def rss(r):
    if r is None:
        return "-"
    status = r.get("status")
    if status == "out of memory":
        tried = r.get("tried_bytes")
        need = r.get("needs_gib_estimate")
        parts = []
        if tried:
            parts.append(f"tried {tried / 2**30:.1f} GiB")
        if need is not None:
            parts.append(f"needs ~{need:.1f} GiB" if need < 10 else f"needs ~{need:.0f} GiB")
        return "OOM" + (f" ({', '.join(parts)})" if parts else "")
    if r.get("peak_rss_mib") is None:
        return "-"
    return f"{r['peak_rss_mib']:.0f}"


def ratio(d, p):
    if d and p and d.get("status") == "ok" and p.get("status") == "ok" and d["wall_s"] > 0:
        return f"{p['wall_s'] / d['wall_s']:.1f}x"
    return "-"


print("| S | N | dept3r wall s | dept3r peak RSS MiB | PyTorch wall s | PyTorch peak RSS MiB | PyTorch / dept3r |")
print("|---|---|---|---|---|---|---|")
for s in sys.argv[2].split():
    for n in sys.argv[3].split():
        d = results.get(("dept3r", int(s), int(n)))
        p = results.get(("pytorch", int(s), int(n)))
        print(f"| {s} | {n} | {wall(d)} | {rss(d)} | {wall(p)} | {rss(p)} | {ratio(d, p)} |")
EOF
