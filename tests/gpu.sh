#!/usr/bin/env bash
# The whole test suite (notebooks included) on one GPU. For a GPU host without internet;
# packages carried as wheels (.whl/).
#
#   bash tests/gpu.sh [pytest args...]            # e.g. bash tests/gpu.sh -k camera
#   LIMIT=500 bash tests/gpu.sh                    # stop at 500 s, keeping what ran
#   RESUME=prev/outcomes.jsonl bash tests/gpu.sh   # run only what that run did not finish
#
# Installs .whl/*.whl (if present; experiments/gpu_env.sh), then runs pytest with $WORKERS
# (default 8) pytest-xdist workers sharing the GPU, one test file per worker at a time. Each
# worker (and each notebook's kernel) is its own JAX process: none preallocates GPU memory, and
# each may grow to $XLA_PYTHON_CLIENT_MEM_FRACTION (default 0.08) of it, so 8 workers and the
# kernels fit on one card together. Output goes to $OUT (default: the current directory):
# pytest.log (every test's outcome as it finishes), failures.txt (each failure's report as it
# happens), outcomes.jsonl (each test's outcome as it is known; tests/run_log.py), suite.json
# (counts, card, date, commit, wall time: the record `python tests/suite_record.py --add
# suite.json` turns into BENCHMARKS.md's table) and the counts printed at the end. LIMIT=S
# interrupts pytest after S seconds (the tests still running at that moment get no outcome and
# count as not run); RESUME=FILE, a cut-short run's outcomes.jsonl, deselects every test it
# gives an outcome, and suite.json then counts both runs as one. The exit status is pytest's
# (124 when LIMIT stopped it).
# COMMIT=<hash> names the commit (a copied checkout may carry no .git, or a stale one);
# FSRNN_MATMUL_PRECISION / FSRNN_DETERMINISTIC_OPS choose other settings than the project's
# policy (fsrnn_jax/precision.py).
set -uo pipefail
[ -n "${RESUME:-}" ] && RESUME=$(realpath -m "$RESUME")  # as given from the caller's folder
cd "$(dirname "$0")/.."
OUT="${OUT:-.}"
mkdir -p "$OUT"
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
resume=() previous=()
if [ -n "${RESUME:-}" ]; then
  [ -f "$RESUME" ] || { echo "tests/gpu.sh: RESUME=$RESUME: no such outcomes log" >&2; exit 2; }
  resume=(--resume "$RESUME") previous=(--outcomes "$RESUME")
fi
# SIGINT, so that pytest stops its workers and ends as after Ctrl-C; SIGKILL 30 s later if not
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
  --command "WORKERS=$WORKERS XLA_PYTHON_CLIENT_MEM_FRACTION=$XLA_PYTHON_CLIENT_MEM_FRACTION bash tests/gpu.sh $*"
exit "$rc"
