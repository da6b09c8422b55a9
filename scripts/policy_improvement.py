"""Does the search improve on its prior policy? Paired closed loops of a prior policy alone, CE-MPC and MCTS-DPW
variants that use that policy (``default_scenario(--model)``), every planner on the same trials.

    python scripts/policy_improvement.py --sigma 1.0 --iterations 500 --trials 30 --steps 100 \
        --gains docs/gains/1d_tuned-belief-feedback_sigma1.json --save docs/data/policy_improvement/sigma1_n500.json

Variants (``--variants``; every MCTS variant: the model's Table I preset at n = ``--iterations``, the default W,
the prior policy as roll-out policy):

- ``mpc``: the certainty-equivalent MPC (``make_planner("mpc")``); ``policy``: the prior policy alone;
- ``uniform``: the paper's uniform proposals and arg-max Q (the prior only as roll-out policy);
- ``pg``: policy-centred proposals (``policy_gaussian``), the arg-max Q root rule (the paper's);
- ``pg-keep``: the same search, ``root_action="prior_unless_better"`` (family-wise level ``--alpha``);
- ``pg-mpc-keep``: as ``pg-keep`` with CE-MPC's action as the root's first candidate (``root_prior="mpc"``);
- ``pg-crn-keep``: ``pg-keep`` with common random numbers at the root (``root_crn``);
- ``pg-sh``: sequential halving over 16 root candidates (``root_search="sequential_halving"``) with root CRN;
- ``pg-sh-keep``: ``pg-sh`` under the keep-the-prior rule.

``--save FILE`` writes every variant's per-trial totals after each variant (a stopped run keeps what it
finished); ``--load FILE`` adds the variants of an earlier run with the same settings. Prints each variant's
mean +- SE, ms per tree-step, and the paired difference of every variant to ``policy`` and to ``mpc``
(``torchbamdp.analysis.paired_difference``: mean +- SE, t-test p, wins).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from pathlib import Path

import torch

import torchbamdp as tb
from torchbamdp.analysis import paired_difference
from torchbamdp.experiments import make_planner
from torchbamdp.tuning import load_policy

VARIANTS = ("mpc", "policy", "uniform", "pg", "pg-keep", "pg-mpc-keep", "pg-crn-keep", "pg-sh", "pg-sh-keep")


def make(variant: str, model, policy, n: int, z: float):
    if variant == "mpc":
        return make_planner("mpc", model)
    if variant == "policy":
        return policy
    if variant == "uniform":  # the paper's proposals (uniform in the box) with the prior as roll-out policy
        return make_planner("mcts", model, iterations=n, rollout_policy=policy)
    changes = {"action_proposal": "policy_gaussian"}
    if variant.endswith("-keep"):
        changes.update(root_action="prior_unless_better", root_alpha=z)
    if variant == "pg-mpc-keep":
        changes["root_prior"] = "mpc"
    if "crn" in variant or "sh" in variant:
        changes["root_crn"] = True
    if "sh" in variant:
        changes.update(root_search="sequential_halving", root_candidates=16)
    return make_planner("mcts", model, iterations=n, rollout_policy=policy, **changes)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variants", nargs="*", default=["mpc", "policy", "pg", "pg-keep", "pg-sh-keep"], choices=VARIANTS)
    ap.add_argument("--model", default="double-integrator", help="a built-in model name")
    ap.add_argument("--sigma", type=float, default=1.0, help="process noise std")
    ap.add_argument("--iterations", type=int, default=500)
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--seed", type=int, default=100, help="evaluation seed (docs: 100)")
    ap.add_argument("--alpha", dest="z", type=float, default=0.05, help="root_alpha of the keep-the-prior rule")
    ap.add_argument("--gains", required=True, help="the prior policy's gains file (torchbamdp tune --out), or "
                                                   "'paper': the paper's roll-out position controller")
    ap.add_argument("--save")
    ap.add_argument("--load", nargs="*", default=[])
    a = ap.parse_args(argv)
    settings = {k: getattr(a, k) for k in ("sigma", "iterations", "trials", "steps", "seed", "gains")}
    if a.model != "double-integrator":
        settings["model"] = a.model
    torch.set_num_threads(1)
    sc = tb.default_scenario(a.model).replace(process_noise_std=a.sigma)
    model = sc.make_model()
    if a.gains == "paper":  # the paper's roll-out controller (Table I gains) as the prior
        from torchbamdp.planners import PositionController
        from torchbamdp.planners.presets import preset_for

        policy = PositionController(model, preset_for(model).gain)
    else:
        policy = load_policy(a.gains, model)
    rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    out = {"settings": settings, "revision": rev, "variants": {}}
    for f in a.load:
        old = json.loads(Path(f).read_text())
        if old["settings"] != settings:  # (the keep rule's level is recorded per variant)
            raise SystemExit(f"--load {f}: settings {old['settings']} differ from {settings}")
        out["variants"].update(old["variants"])
    for v in a.variants:
        planner = make(v, model, policy, a.iterations, a.z)
        t0 = time.perf_counter()
        tr = tb.simulate(sc, planner, trials=a.trials, steps=a.steps, record=False,
                         generator=torch.Generator().manual_seed(a.seed))
        out["variants"][v] = {"totals": tr.total_reward.tolist(), "ms_per_step": tr.ms_per_step,
                              "wall_s": time.perf_counter() - t0, "revision": rev,
                              "planner": planner.config_dict() if hasattr(planner, "config_dict") else None}
        print(f"{v:>12}: {tr.mean_total_reward:9.1f} +- {tr.sem_total_reward:6.1f}  ({tr.ms_per_step:.1f} ms per "
              f"tree-step, {time.perf_counter() - t0:.0f} s)", flush=True)
        if a.save:
            Path(a.save).parent.mkdir(parents=True, exist_ok=True)
            Path(a.save).write_text(json.dumps(out, indent=1))
    tot = {v: r["totals"] for v, r in out["variants"].items()}
    print(f"\n{a.model} sigma {a.sigma}, n = {a.iterations}, {a.trials} paired trials x {a.steps} steps, seed {a.seed}")
    for ref in ("policy", "mpc"):
        if ref not in tot:
            continue
        for v, x in tot.items():
            if v == ref:
                continue
            s = paired_difference(x, tot[ref])
            wins = sum(p > q for p, q in zip(x, tot[ref]))
            print(f"  {v:>12} - {ref:<6}: {s.diff:+8.1f} +- {s.se:6.1f}  p {s.p_value:.3g}  ({wins} of {len(x)} better)")


if __name__ == "__main__":
    main()
