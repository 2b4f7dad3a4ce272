#!/usr/bin/env bash
# One device-tool call (carry .whl) for the batch-1 physics levers, a same-machine A/B:
#   bash experiments/gpu_probe.sh profile   # profile_step per variant, batch 1 and 4096 (<10 min)
#   bash experiments/gpu_probe.sh short     # the baseline and linalg A/B only (~4 min)
#   bash experiments/gpu_probe.sh latency V1,V2,...   # latency_probe's physics+latency rows
#   bash experiments/gpu_probe.sh rebench  # bench rows that change 5a and the packed state move
#                                          # (a.json: physics+latency, b.json: fused)
#   bash experiments/gpu_probe.sh batch1   # the batch-1 rows at 10 and 5 substeps (a.json,
#                                          # c.json; ~6 min)
#   bash experiments/gpu_probe.sh stepper  # profile_step at batch 1: physics (sweep, and the
#                                          # policy's actions), fused loop, per-call packed step
#                                          # (fsrnn, srnn); ~8 min
#   bash experiments/gpu_probe.sh substeps5  # the full reproduction at 5 substeps (~5 min):
#                                            # $OUT/substeps5 -> results/substeps5, then
#                                            # tar -xzf substeps5_figures.tar.gz there
# Results land in $OUT (profile.jsonl / probe.json and the logs).
set -uo pipefail
source "$(dirname "$0")/gpu_env.sh"
prof() {  # prof SECONDS XLA_FLAGS profile_step-args...  (a hang prints its Python stack)
  local secs="$1" flags="$2"; shift 2
  echo "== XLA_FLAGS='$flags' $*"
  XLA_FLAGS="$flags" timeout -s ABRT "$secs" python3 -X faulthandler -m experiments.profile_step \
    --jsonl "$OUT/profile.jsonl" "$@" 2>&1 | grep --line-buffered -v -E "$XLA_NOISE|warp"
}
b() {  # b SECONDS JSON bench-args...: one bench run into $OUT/JSON (rows kept if cut short)
  local secs="$1" json="$2"; shift 2
  echo "== bench $*"
  timeout "$secs" python3 -m experiments.bench --out "$OUT/${json%.json}.md" \
    --json "$OUT/$json" "$@" 2>&1 | grep --line-buffered -v -E "$XLA_NOISE|warp"
}
# Hypothesis for the fixed-loop variants' silent 150 s timeouts on an H100 (2026-12-13): XLA GPU
# fully unrolls small known-trip-count loops, and here they nest 10 x 4 x 6; this flag tests it.
NO_UNROLL="--xla_gpu_enable_while_loop_unrolling=WHILE_LOOP_UNROLLING_NO_UNROLL"
case "${1:-profile}" in
  profile)
    prof 100 "" --linalg library
    prof 100 "" --linalg unrolled
    prof 120 "" --batch 4096 --steps 10 --calls 2 --linalg library
    prof 120 "" --batch 4096 --steps 10 --calls 2 --linalg unrolled
    prof 90 "$NO_UNROLL" --solver-loop fixed --linalg unrolled
    prof 90 "" --solver-loop fixed --linalg unrolled
    prof 120 "" --substep-unroll 10 --linalg unrolled
    ;;
  short)  # the linalg A/B alone (~4 min)
    prof 80 "" --linalg library
    prof 80 "" --linalg unrolled
    prof 100 "" --batch 4096 --steps 10 --calls 2 --linalg library
    prof 100 "" --batch 4096 --steps 10 --calls 2 --linalg unrolled
    ;;
  latency)
    timeout 580 python3 -m experiments.latency_probe --variants "${2:-default,unrolled_linalg}" \
      --json "$OUT/probe.json" 2>&1 | grep --line-buffered -v -E "$XLA_NOISE" | tee "$OUT/probe.log"
    ;;
  # Caps from the H200 walls of 2026-12-13 (physics 92 s, latency 160 s, fused 1024+4096 153 s,
  # 5-substep batch-1 physics+latency 124 s); the old 220/150 s caps cut latency and fused.
  rebench)  # ~9 min; merge locally: bench --from-json <old run JSONs> --from-json a.json ...
    b 300 a.json --sections physics,latency
    b 210 b.json --sections fused --batches 1024,4096
    ;;
  batch1)  # the batch-1 rows, 10 then 5 substeps on one machine (~6 min)
    b 230 a.json --sections physics,latency --batches 1
    b 170 c.json --sections physics,latency --batches 1 --substeps 5
    ;;
  stepper)  # where the per-call step's time goes that neither physics nor the policy explains
    prof 100 "" --target physics
    prof 120 "" --target replay --model fsrnn
    prof 120 "" --target fused --model fsrnn
    prof 120 "" --target stepper --model fsrnn
    prof 100 "" --target stepper --model srnn
    ;;
  substeps5)  # new demos, CAE and the 4 models x 3 seeds at 5 substeps, in one call
    timeout 580 python3 -m experiments.reproduce --substeps 5 --out "$OUT/substeps5" \
      --work /tmp/rs5 --no-progress --log "$OUT/substeps5.log" 2>&1 \
      | grep --line-buffered -v -E "$XLA_NOISE|warp" | tail -20
    # the device tool returns at most 8 files: the 11 figures travel as one archive
    tar -C "$OUT/substeps5" -czf "$OUT/substeps5_figures.tar.gz" figures \
      && rm -r "$OUT/substeps5/figures"
    ;;
  *) echo "usage: $0 profile | short | latency VARIANTS | rebench | batch1 | stepper | substeps5" >&2
     exit 2 ;;
esac
