#!/usr/bin/env bash
# The test suite and the compiled planner on another torch: a fresh venv with torch==VERSION and the project,
# then (in a clone of the committed revision) the README's test command, the compiled roll-out tests (slow marker) and one compiled plan compared with
# the eager one. Prints one line per check; the exit status is the first failure's.
#   bash scripts/check_torch.sh 2.14.1 [WORKDIR]      (default: a new temporary folder; removed at the end)
set -uo pipefail
version="${1:?usage: check_torch.sh VERSION [WORKDIR]}"
repo="$(cd "$(dirname "$0")/.." && pwd)"
work="${2:-$(mktemp -d)}"
keep="${2:+yes}"
status=0
git clone -q "$repo" "$work/clone"  # the committed revision, whatever the working tree holds meanwhile
cd "$work/clone"
echo "revision: $(git rev-parse --short HEAD)"
"${PYTHON:-python}" -m venv "$work/venv"
source "$work/venv/bin/activate"
t0=$(date +%s)
if ! pip install -q "torch==$version" -e '.[dev]' > "$work/pip.log" 2>&1; then
  echo "install torch==$version: FAILED (see $work/pip.log)"; exit 1
fi
echo "install torch==$version: $(( $(date +%s) - t0 )) s, $(python -c 'import torch; print(torch.__version__)')"
export TORCHINDUCTOR_CACHE_DIR="$work/inductor"
run() {  # name, command...
  local name="$1"; shift
  local t=$(date +%s)
  if "$@" > "$work/$name.log" 2>&1; then r=ok; else r="FAILED"; [ $status -eq 0 ] && status=1; fi
  echo "$name: $r in $(( $(date +%s) - t )) s: $(tail -1 "$work/$name.log")"
}
run fast-suite python -m pytest -q -p no:cacheprovider
run compiled-rollout python -m pytest -q -p no:cacheprovider -m slow tests/test_compiled_rollout.py
run compiled-plan python - <<'PY'
import os, torch, torchbamdp as tb
from torchbamdp.experiments import make_planner
sc = tb.default_scenario()
model = sc.make_model()
b = sc.initial_belief(4)
out = {}
for flag in ("0", "1"):
    os.environ["TORCHBAMDP_COMPILE"] = flag
    out[flag] = make_planner("mcts", model, iterations=200).plan(b, generator=torch.Generator().manual_seed(0))
same = torch.allclose(out["0"].action, out["1"].action, rtol=1e-9, atol=1e-9)
print(f"compiled plan equals eager: {same}, torch {torch.__version__}")
raise SystemExit(0 if same else 1)
PY
deactivate
[ -n "$keep" ] || rm -rf "$work"
exit $status
