#!/usr/bin/env bash
# One device-tool call: install the carried wheels, then run the benchmark on the GPU.
# Usage (device tool, carry .whl): bash experiments/gpu_bench.sh [bench args...]
# Also runs on a CPU box with the packages installed (no GPU: the wheel install is skipped),
# e.g. `bash experiments/gpu_bench.sh --quick`.
# The bench is capped at BENCH_TIMEOUT seconds (default 530, inside the tool's 600 s); if it is
# cut short, the rows it finished (bench.json, written after every row) are still rendered.
set -uo pipefail
source "$(dirname "$0")/gpu_env.sh"
timeout "${BENCH_TIMEOUT:-530}" python3 -m experiments.bench --out "$OUT/BENCHMARKS.md" \
  --json "$OUT/bench.json" "$@" 2>&1 \
  | grep --line-buffered -v -E "$XLA_NOISE" \
  | tee "$OUT/bench.log"
rc=${PIPESTATUS[0]}
if [ "$rc" -ne 0 ] && [ -f "$OUT/bench.json" ]; then
  echo "bench exited with $rc: rendering the rows it finished from $OUT/bench.json"
  python3 -m experiments.bench --from-json "$OUT/bench.json" --out "$OUT/BENCHMARKS.md" > /dev/null
fi
exit "$rc"
