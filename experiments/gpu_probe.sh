#!/usr/bin/env bash
# One device-tool call (carry .whl) for the batch-1 physics levers, a same-machine A/B:
#   bash experiments/gpu_probe.sh profile   # profile_step per variant, batch 1 and 4096 (~5 min)
#   bash experiments/gpu_probe.sh latency V1,V2,...   # latency_probe's physics+latency rows
# Results land in $OUT (profile.jsonl / probe.json and the logs).
set -uo pipefail
source "$(dirname "$0")/gpu_env.sh"
CMDBUF="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
prof() {  # prof XLA_FLAGS profile_step-args...
  local flags="$1"; shift
  echo "== XLA_FLAGS='$flags' $*"
  XLA_FLAGS="$flags" timeout 150 python3 -m experiments.profile_step --jsonl "$OUT/profile.jsonl" \
    "$@" 2>&1 | grep --line-buffered -v -E "$XLA_NOISE"
}
case "${1:-profile}" in
  profile)
    prof "" --solver-loop while
    prof "" --solver-loop fixed
    prof "$CMDBUF" --solver-loop while
    prof "$CMDBUF" --solver-loop fixed
    prof "$CMDBUF" --solver-loop fixed --substep-unroll 10
    prof "" --solver-loop fixed --substep-unroll 10
    prof "" --solver-loop while --batch 4096 --steps 10 --calls 2
    prof "" --solver-loop fixed --batch 4096 --steps 10 --calls 2
    ;;
  latency)
    timeout 580 python3 -m experiments.latency_probe --variants "${2:-default,fixed_solver}" \
      --json "$OUT/probe.json" 2>&1 | grep --line-buffered -v -E "$XLA_NOISE" | tee "$OUT/probe.log"
    ;;
  *) echo "usage: $0 profile | latency VARIANTS" >&2; exit 2 ;;
esac
