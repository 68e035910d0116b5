#!/usr/bin/env bash
# Training throughput of two dept3r binaries, run back to back on this machine on the same
# command, alternating (A B A B ...), and printed as a markdown table. This machine's speed
# swings 20-40% over minutes, so only runs taken together compare.
#
# Needs (it builds nothing): two dept3r binaries with `dept3r train` (for example the trainer of
# commit e13dc48 and the current one, each `cargo build --release --bin dept3r` in its own
# checkout), GNU time (/usr/bin/time), lscpu.
#
#   benches/train_speed.sh /path/to/dept3r-e13dc48 target/release/dept3r
#   ROUNDS=3 STEPS=12 THREADS=2 benches/train_speed.sh OLD NEW
#
# The command is run 1 of the bundled model's training (docs/training.md) at phase 2 with
# 3-frame clips (`--phase 2 --frames 3-3`), from scratch, evaluated only at the end on two short
# sequences. The figure is the trainer's own "sequences/s": steps over the seconds spent in
# steps (model build, evaluation and writing files excluded). Each run also reports its CPU
# seconds (user + system, all threads) and peak RSS; a binary that logs where its steps went
# ("per step over ...") has that line printed below the table.
#
# Settings (environment):
#   ROUNDS   runs of each binary, alternating             (default 2; the best is reported too)
#   STEPS    training steps per run                       (default 10)
#   THREADS  RAYON_NUM_THREADS of both                    (default 2)
#   NICE     niceness of both                             (default 0)
set -uo pipefail

if [ $# -ne 2 ]; then
    sed -n '2,24p' "$0" | sed 's/^# \{0,1\}//'
    exit 2
fi
A=$1
B=$2
for bin in "$A" "$B"; do
    if [ ! -x "$bin" ]; then
        echo "not an executable: $bin" >&2
        exit 2
    fi
done
ROUNDS=${ROUNDS:-2}
STEPS=${STEPS:-10}
THREADS=${THREADS:-2}
NICE=${NICE:-0}
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT

echo "CPU: $(lscpu | sed -n 's/^Model name: *//p'), $(nproc) logical CPUs; load average $(cut -d' ' -f1-3 /proc/loadavg)"
echo "threads $THREADS, $STEPS steps per run, $ROUNDS rounds; $(date -u +%Y-%m-%dT%H:%MZ)"
echo

# One run: prints "sequences/s cpu_s peak_mib" and keeps the log.
run() {
    local bin=$1 tag=$2
    local log="$WORK/$tag.log"
    env -u RUST_BACKTRACE RAYON_NUM_THREADS="$THREADS" /usr/bin/time -f "TIME %U %S %M" \
        nice -n "$NICE" "$bin" train --config dept3r-tiny --phase 2 --frames 3-3 --steps "$STEPS" \
        --max-stride 3 --lr2 3e-4 --warmup 50 --motion-weight 2 --eval-every 500 \
        --eval-sequences 2 --eval-frames 4 --checkpoint-every 100 --data synth:1 \
        --out "$WORK/$tag.safetensors" >"$log" 2>&1
    local rc=$?
    if [ $rc -ne 0 ]; then
        echo "run $tag of $bin failed (exit $rc); its log:" >&2
        tail -20 "$log" >&2
        return 1
    fi
    local sps cpu mib
    sps=$(sed -n 's/.* \([0-9.]*\) sequences\/s.*/\1/p' "$log" | tail -1)
    cpu=$(awk '/^TIME /{printf "%.1f", $2 + $3}' "$log")
    mib=$(awk '/^TIME /{printf "%.0f", $4 / 1024}' "$log")
    if [ -z "$sps" ]; then
        echo "run $tag of $bin printed no sequences/s; its log:" >&2
        tail -20 "$log" >&2
        return 1
    fi
    echo "$sps $cpu $mib"
}

declare -a RA RB
echo "| round | binary | sequences/s | CPU s | peak RSS MiB |"
echo "|---|---|---|---|---|"
for r in $(seq 1 "$ROUNDS"); do
    ra=$(run "$A" "a$r") || exit 1
    echo "| $r | A | ${ra// / | } |"
    rb=$(run "$B" "b$r") || exit 1
    echo "| $r | B | ${rb// / | } |"
    RA+=("${ra%% *}")
    RB+=("${rb%% *}")
done
best() { printf '%s\n' "$@" | sort -g | tail -1; }
ba=$(best "${RA[@]}")
bb=$(best "${RB[@]}")
echo
echo "A: $A"
echo "B: $B"
echo "best of $ROUNDS: A $ba, B $bb sequences/s; B/A = $(awk -v a="$ba" -v b="$bb" 'BEGIN{printf "%.2f", b / a}')x"
for tag in a1 b1; do
    split=$(grep -o 'per step over.*' "$WORK/$tag.log" | sed 's/\x1b\[[0-9;]*m//g' | tail -1)
    [ -n "$split" ] && echo "${tag%1} ${split}"
done
exit 0
