#!/usr/bin/env bash
# For a GPU host without internet; packages carried as wheels (.whl/).
#
#   bash benchmarks/gpu.sh [benchmarks args...]              # python -m benchmarks ...
#   bash benchmarks/gpu.sh profile_step [profile_step args]  # python -m benchmarks.profile_step
#   bash benchmarks/gpu.sh latency_probe [args...]           # python -m benchmarks.latency_probe
#
# Installs .whl/*.whl (if present) into /tmp/site, puts it and the repository on PYTHONPATH,
# turns off JAX's GPU memory preallocation and runs the module from the repository root. Output
# goes to $OUT (default: the current directory): the benchmark's table (BENCHMARKS.md), its rows
# (bench.json, rewritten after every row), the scale section's plot (bench_scale.png) and the
# log; profile_step appends to profile.jsonl, latency_probe writes probe.json.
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
  *)
    python3 -m benchmarks --out "$OUT/BENCHMARKS.md" --json "$OUT/bench.json" "$@" 2>&1 \
      | tee "$OUT/bench.log"
    exit "${PIPESTATUS[0]}" ;;
esac
