#!/usr/bin/env bash
# The whole test suite (notebooks included) on one GPU. For a GPU host without internet;
# packages carried as wheels (.whl/).
#
#   bash tests/gpu.sh [pytest args...]            # e.g. bash tests/gpu.sh -k camera
#   LIMIT=500 OUT=p1 bash tests/gpu.sh             # stop at 500 s, keeping what ran
#   OUT=p2 RESUME=p1/outcomes.jsonl bash tests/gpu.sh   # run only what p1 did not finish
#   OUT=p3 RESUME="p1/outcomes.jsonl p2/outcomes.jsonl" bash tests/gpu.sh   # and so on
#
# Installs .whl/*.whl (if present; experiments/gpu_env.sh), then runs pytest with $WORKERS
# (default 8) pytest-xdist workers sharing the GPU, one test file per worker at a time. Each
# worker (and each notebook's kernel) is its own JAX process: none preallocates GPU memory, and
# each may grow to $XLA_PYTHON_CLIENT_MEM_FRACTION (default 0.08) of it, so 8 workers and the
# kernels fit on one card together. Output goes to $OUT (default: the caller's folder):
# pytest.log (every test's outcome as it finishes), failures.txt (each failure's report as it
# happens), outcomes.jsonl (each test's outcome as it is known; tests/run_log.py), suite.json
# (counts, card, date, commit, wall time: the record `python tests/suite_record.py --add
# suite.json` turns into BENCHMARKS.md's table) and the counts printed at the end. LIMIT=S
# interrupts pytest after S seconds (the tests still running at that moment get no outcome and
# count as not run; a Ctrl-C then stops this script but not pytest, which timeout runs in its
# own process group). RESUME, the outcomes.jsonl of every earlier part (space-separated paths),
# deselects each test they give an outcome, and suite.json then counts all the parts as one
# run; each part needs its own OUT, since a part overwrites its OUT's files. The exit status is
# this part's pytest's: 124 when LIMIT stopped it (137 if pytest then ignored the interrupt for
# 30 s), 5 when the earlier parts left nothing to run (unless a file fails to collect again);
# the earlier parts' failures are in suite.json, not in the status.
# COMMIT=<hash> names the commit (a copied checkout may carry no .git, or a stale one);
# FSRNN_MATMUL_PRECISION / FSRNN_DETERMINISTIC_OPS choose other settings than the project's
# policy (fsrnn_jax/precision.py).
set -uo pipefail
# OUT and the earlier parts' logs as given from the caller's folder (split on spaces, no globs)
OUT=$(realpath -m "${OUT:-.}")
read -ra given <<< "${RESUME:-}"
parts=()
for f in "${given[@]}"; do parts+=("$(realpath -m "$f")"); done
cd "$(dirname "$0")/.."
mkdir -p "$OUT"
resume=() previous=()
for f in "${parts[@]}"; do
  [ -f "$f" ] || { echo "tests/gpu.sh: RESUME: $f: no such outcomes log" >&2; exit 2; }
  if [ "$(dirname "$f")" = "$OUT" ]; then
    echo "tests/gpu.sh: RESUME: $f is in OUT=$OUT, which this part overwrites; give each part" \
      "its own OUT" >&2
    exit 2
  fi
  resume+=(--resume "$f") previous+=(--outcomes "$f")
done
source experiments/gpu_env.sh || exit 1
export JAX_PLATFORMS="${JAX_PLATFORMS:-cuda}"
export XLA_PYTHON_CLIENT_MEM_FRACTION="${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.08}"
WORKERS="${WORKERS:-8}"
missing=$(python3 - <<'EOF'
import importlib.util
need = ("pytest", "xdist", "nbclient", "nbformat", "ipykernel")
print(" ".join(m for m in need if importlib.util.find_spec(m) is None))
EOF
)
if [ -n "$missing" ]; then
  echo "tests/gpu.sh: missing test packages: $missing (carry their wheels in .whl/)" >&2
  exit 2
fi
COMMIT="${COMMIT:-$(git rev-parse --short HEAD 2>/dev/null || echo unknown)}"
# -v writes each test's outcome to pytest.log as it finishes; outcomes.jsonl and failures.txt
# keep the outcomes and the reasons of a run cut short (pytest's summary comes only at its end).
# The console leaves out the tests' start lines, passes and skips
rm -f "$OUT/failures.txt" "$OUT/outcomes.jsonl"
# SIGINT to pytest and its workers (timeout signals its own process group), so that pytest
# ends as after Ctrl-C; SIGKILL 30 s later if not
limit=()
[ -n "${LIMIT:-}" ] && limit=(timeout -s INT -k 30 "$LIMIT")
"${limit[@]}" python3 -m pytest -v -n "$WORKERS" --dist loadfile \
  --failures-log "$OUT/failures.txt" --outcomes-log "$OUT/outcomes.jsonl" "${resume[@]}" \
  tests "$@" 2>&1 \
  | tee "$OUT/pytest.log" \
  | grep --line-buffered -vE '^(\[gw[0-9]+\] \[ *[0-9]+%\] (PASSED|SKIPPED|XFAIL|XPASS) |tests/\S+::.* $)'
rc=${PIPESTATUS[0]}
python3 tests/suite_record.py "${previous[@]}" --outcomes "$OUT/outcomes.jsonl" \
  --commit "$COMMIT" --json "$OUT/suite.json" \
  --command "WORKERS=$WORKERS XLA_PYTHON_CLIENT_MEM_FRACTION=$XLA_PYTHON_CLIENT_MEM_FRACTION \
${LIMIT:+LIMIT=$LIMIT }${RESUME:+RESUME=\"$RESUME\" }bash tests/gpu.sh $*"
exit "$rc"
