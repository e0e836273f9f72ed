#!/usr/bin/env bash
# One benchmark on an earlier release and on this tree, then the ratios between them.
#
#     benchmarks/compare.sh REV SCRIPT [ARGS...]      e.g. benchmarks/compare.sh v0.1.0 training_throughput.py --quick
#
# REV (a tag or a commit) is exported with `git archive` and installed into its own virtual environment under
# .compare/REV (once; torch pinned to the CPU wheel, as the Makefile does). Its own copy of benchmarks/SCRIPT runs
# there with ARGS, then this tree's copy in this tree's environment ($PYTHON, default .venv/bin/python) with the
# same ARGS: one after the other, never side by side (two torch jobs on the same cores slow each other down).
# `compare.py` then prints this tree's results against the release's. Nothing of the library keeps an old code
# path for this: each side runs its own code.
set -euo pipefail
if [ "$#" -lt 2 ]; then
  echo "usage: benchmarks/compare.sh REV SCRIPT [ARGS...]" >&2
  exit 2
fi
rev=$1 script=$2
shift 2
root=$(cd "$(dirname "$0")/.." && pwd)
python=${PYTHON:-$root/.venv/bin/python}
commit=$(git -C "$root" rev-parse --verify --quiet "$rev^{commit}") || { echo "compare.sh: $rev is not a revision of $root" >&2; exit 2; }
work=$root/.compare/$commit
if [ ! -x "$work/venv/bin/python" ]; then
  rm -rf "$work" && mkdir -p "$work/src"
  git -C "$root" archive "$commit" | tar -x -C "$work/src"
  python3 -m venv "$work/venv.tmp"
  "$work/venv.tmp/bin/pip" install --quiet torch==2.13.0
  "$work/venv.tmp/bin/pip" install --quiet "$work/src${EXTRAS:+[$EXTRAS]}"  # EXTRAS=deploy for onnxruntime
  mv "$work/venv.tmp" "$work/venv"  # complete or absent: an interrupted install is redone
fi
[ -f "$work/src/benchmarks/$script" ] || { echo "compare.sh: $rev has no benchmarks/$script" >&2; exit 2; }
(cd "$work/src/benchmarks" && "$work/venv/bin/python" "$script" "$@" --json "$work/before.json")
(cd "$root/benchmarks" && "$python" "$script" "$@" --json "$work/now.json")
"$python" "$root/benchmarks/compare.py" "$work/before.json" "$work/now.json" --before "$rev" --now "this tree"
