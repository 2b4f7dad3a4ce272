#!/usr/bin/env bash
# For a GPU host without internet; packages carried as wheels (.whl/).
#
#   bash experiments/gpu.sh reproduce [--out DIR ...]   # python -m experiments.reproduce ...
#   bash experiments/gpu.sh premise [...]               # python -m experiments.premise ...
#
# Installs .whl/*.whl (if present) into /tmp/site, puts it and the repository on PYTHONPATH,
# turns off JAX's GPU memory preallocation and runs the experiment from the repository root,
# its log in $OUT/<experiment>.log. With PACK=DIR set, DIR (e.g. the experiment's --out) is
# then packed into one archive, $OUT/<basename of DIR>.tgz, also when the run stopped early.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-.}"
mkdir -p "$OUT"
source experiments/gpu_env.sh || exit 1
name="$1"; shift
python3 -m "experiments.$name" --no-progress "$@" 2>&1 | tee "$OUT/$name.log"
rc=${PIPESTATUS[0]}
if [ -n "${PACK:-}" ] && [ -d "$PACK" ]; then
  tar -czf "$OUT/$(basename "$PACK").tgz" -C "$(dirname "$PACK")" "$(basename "$PACK")"
fi
exit "$rc"
