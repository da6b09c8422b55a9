#!/usr/bin/env bash
# The README's first command on a fresh clone, in a fresh venv, with empty numba / matplotlib / inductor caches:
# wall time of the install, of `torchbamdp demo` cold (first run: numba compiles its kernels) and warm, and the
# files the demo wrote (read back with `torchbamdp inspect`).
#   bash scripts/bench_demo.sh [WORKDIR]      (default: a new temporary folder; removed at the end)
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
work="${1:-$(mktemp -d)}"
keep="${1:+yes}"
git clone -q "$repo" "$work/clone"
cd "$work/clone"
echo "revision: $(git rev-parse --short HEAD)   machine: $(nproc) cores, $(python3 --version)"
python3 -m venv .venv
source .venv/bin/activate
export MPLCONFIGDIR="$work/mpl" NUMBA_CACHE_DIR="$work/numba" TORCHINDUCTOR_CACHE_DIR="$work/inductor"
now() { date +%s.%N; }
t0=$(now); pip install -q torch==2.13.0 -e . > "$work/pip.log" 2>&1; t1=$(now)
echo "install (pip install torch==2.13.0 -e .): $(python3 -c "print(round($t1 - $t0, 1))") s"
for run in cold warm; do
  t0=$(now); torchbamdp demo > "$work/demo_$run.out" 2> "$work/demo_$run.err"; t1=$(now)
  echo "torchbamdp demo ($run): $(python3 -c "print(round($t1 - $t0, 1))") s"
done
grep -E "^(MCTS-DPW|     MPC|closed loops)" "$work/demo_cold.out"
folder=$(sed -n 's/^logs: *\([^ ]*\)\/ .*/\1/p' "$work/demo_cold.out")
echo "files written by the cold run:"
(cd "$folder" && find . -type f | sort | sed 's/^/  /')
torchbamdp inspect "$folder" | head -3
[ -n "$keep" ] || rm -rf "$work"
