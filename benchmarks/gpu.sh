#!/usr/bin/env bash
# For a GPU host without internet; packages carried as wheels (.whl/).
#
#   bash benchmarks/gpu.sh [benchmarks args...]              # python -m benchmarks ...
#   bash benchmarks/gpu.sh profile_step [profile_step args]  # python -m benchmarks.profile_step
#   bash benchmarks/gpu.sh latency_probe [args...]           # python -m benchmarks.latency_probe
#   bash benchmarks/gpu.sh precision [args...]               # python -m benchmarks.precision
#
# Installs .whl/*.whl (if present) into /tmp/site, puts it and the repository on PYTHONPATH,
# turns off JAX's GPU memory preallocation and runs the module from the repository root. Output
# goes to $OUT (default: the current directory): the benchmark's table (BENCHMARKS.md), its rows
# (bench.json, rewritten after every row), the scale section's plot (bench_scale.png) and the
# log; profile_step appends to profile.jsonl, latency_probe writes probe.json; precision
# writes precision.json (or its --json) and appends to precision.log, works in
# /tmp/fsrnn_precision (emptied first) and copies its children's logs to precision_logs/.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-.}"
mkdir -p "$OUT"
source experiments/gpu_env.sh || exit 1
case "${1:-}" in
  profile_step)
    shift; exec python3 -m benchmarks.profile_step --jsonl "$OUT/profile.jsonl" "$@" ;;
  latency_probe)
    shift; exec python3 -m benchmarks.latency_probe --json "$OUT/probe.json" "$@" ;;
  precision)
    shift
    root=/tmp/fsrnn_precision
    python3 -m benchmarks.precision --root "$root" --force --json "$OUT/precision.json" "$@" \
      2>&1 | tee -a "$OUT/precision.log"
    rc=${PIPESTATUS[0]}
    mkdir -p "$OUT/precision_logs"
    for f in "$root"/*.log "$root"/*/run.log; do
      [ -f "$f" ] && cp "$f" "$OUT/precision_logs/$(basename "$(dirname "$f")")_$(basename "$f")"
    done
    exit "$rc" ;;
  *)
    python3 -m benchmarks --out "$OUT/BENCHMARKS.md" --json "$OUT/bench.json" "$@" 2>&1 \
      | tee "$OUT/bench.log"
    exit "${PIPESTATUS[0]}" ;;
esac
