#!/usr/bin/env bash
# One device-tool call (carry .whl) for the batch-1 physics levers, a same-machine A/B:
#   bash experiments/gpu_probe.sh profile   # profile_step per variant, batch 1 and 4096 (<10 min)
#   bash experiments/gpu_probe.sh latency V1,V2,...   # latency_probe's physics+latency rows
# Results land in $OUT (profile.jsonl / probe.json and the logs).
set -uo pipefail
source "$(dirname "$0")/gpu_env.sh"
prof() {  # prof SECONDS XLA_FLAGS profile_step-args...  (a hang prints its Python stack)
  local secs="$1" flags="$2"; shift 2
  echo "== XLA_FLAGS='$flags' $*"
  XLA_FLAGS="$flags" timeout -s ABRT "$secs" python3 -X faulthandler -m experiments.profile_step \
    --jsonl "$OUT/profile.jsonl" "$@" 2>&1 | grep --line-buffered -v -E "$XLA_NOISE|warp"
}
case "${1:-profile}" in
  profile)
    prof 120 "" --solver-loop while
    prof 120 "" --linalg unrolled
    prof 150 "" --batch 4096 --steps 10 --calls 2
    prof 150 "" --batch 4096 --steps 10 --calls 2 --linalg unrolled
    prof 150 "" --substep-unroll 10 --linalg unrolled
    prof 200 "" --solver-loop fixed --linalg unrolled
    ;;
  latency)
    timeout 580 python3 -m experiments.latency_probe --variants "${2:-default,fixed_solver}" \
      --json "$OUT/probe.json" 2>&1 | grep --line-buffered -v -E "$XLA_NOISE" | tee "$OUT/probe.log"
    ;;
  *) echo "usage: $0 profile | latency VARIANTS" >&2; exit 2 ;;
esac
