#!/usr/bin/env bash
# Where a training step's time goes: records one `dept3r train` run of the throughput bench's
# command (benches/train_speed.sh) under perf with call graphs, then prints each class's share
# of the samples taken inside the steps (benches/train_step_shares.py explains the classes).
#
# Needs (it builds nothing): a dept3r binary, perf, python3.
#
#   benches/train_profile.sh target/release/dept3r
#   STEPS=12 THREADS=1 benches/train_profile.sh target/release/dept3r
#
# Settings (environment): STEPS (default 10), THREADS (RAYON_NUM_THREADS, default 2),
# FREQ (perf samples per second, default 97).
set -euo pipefail
if [ $# -ne 1 ] || [ ! -x "$1" ]; then
    sed -n '2,12p' "$0" | sed 's/^# \{0,1\}//'
    exit 2
fi
BIN=$1
STEPS=${STEPS:-10}
THREADS=${THREADS:-2}
FREQ=${FREQ:-97}
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
HERE=$(cd "$(dirname "$0")" && pwd)
echo "CPU: $(lscpu | sed -n 's/^Model name: *//p'); threads $THREADS, $STEPS steps; load average $(cut -d' ' -f1-3 /proc/loadavg)"
env -u RUST_BACKTRACE RAYON_NUM_THREADS="$THREADS" perf record -q -F "$FREQ" \
    --call-graph dwarf,32768 -o "$WORK/perf.data" \
    "$BIN" train --config dept3r-tiny --phase 2 --frames 3-3 --steps "$STEPS" \
    --max-stride 3 --lr2 3e-4 --warmup 50 --motion-weight 2 --eval-every 500 \
    --eval-sequences 1 --eval-frames 2 --checkpoint-every 100 --data synth:1 \
    --out "$WORK/m.safetensors" 2>&1 | sed 's/\x1b\[[0-9;]*m//g' | grep -E "sequences/s|per step" || true
perf script -i "$WORK/perf.data" 2>/dev/null >"$WORK/perf.txt"
python3 "$HERE/train_step_shares.py" "$WORK/perf.txt"
