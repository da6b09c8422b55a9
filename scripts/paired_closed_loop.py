"""Paired closed-loop comparisons of MCTS-DPW variants on the 1D model (the same true masses and noise for all).

    python scripts/paired_closed_loop.py --variants w1 default --iterations 200 --trials 10 --steps 50
    python scripts/paired_closed_loop.py --variants default policy_first policy_gaussian rollout --trials 10 --steps 50
    python scripts/paired_closed_loop.py --variants default state --trials 10 --steps 50

Variants (all on DPWConfig.paper_1d(n_iterations=--iterations)): ``default`` (the library's default W,
:func:`torchbamdp.experiments.default_in_flight`, uniform proposals, belief roll-out), ``w1`` (W = 1, MCTS.jl's
exact order), ``wK`` for any integer K (W = K), ``wKgG`` (W = K with ``wave_growth`` G, e.g. ``w100g0.1``), ``policy_first``, ``policy_gaussian`` (action proposals, default
W), ``state`` (state-space roll-out, default W), ``rollout`` (the roll-out position controller alone).

``--save FILE`` writes every variant's per-trial totals (and the settings) as JSON; ``--load FILE ...`` adds
variants from earlier runs with the same settings (checked), so an expensive reference such as ``w1`` is run
once and paired with later variants (a trial's result depends only on its seed and row, never on the run).
Prints each variant's mean total reward +- standard error, the paired difference of every variant to the first
(mean +- SE of the differences, a two-sided t-test p-value when scipy is installed), and the root visit
distribution of each MCTS variant at the initial belief (sorted N(b0, a) and their actions) for one seed.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import time

import torch

import torchbamdp as tb
from torchbamdp.experiments import default_in_flight
from torchbamdp.planners import DPWConfig, MCTSDPW, PositionController

VARIANTS = ("default", "w1", "policy_first", "policy_gaussian", "state", "rollout")


_WK = r"w([1-9][0-9]*)(?:g([0-9]*\.?[0-9]+))?"


def _variant(v: str) -> str:
    if v in VARIANTS or re.fullmatch(_WK, v):
        return v
    raise argparse.ArgumentTypeError(f"variant: expected one of {VARIANTS} or wK / wKgG (K an integer >= 1, G > 0), got {v!r}")


def make(variant: str, model, n: int, kp: float, kd: float, std: float):
    w = default_in_flight(n)
    cfg = DPWConfig.paper_1d(n_iterations=n, simulations_in_flight=w, rollout_kp=kp, rollout_kd=kd,
                             proposal_std=std)
    if variant == "rollout":
        return PositionController(model, kp, kd)
    hit = re.fullmatch(_WK, variant)
    if hit:
        cfg = cfg.replace(simulations_in_flight=int(hit[1]),
                          wave_growth=None if hit[2] is None else float(hit[2]))
    elif variant in ("policy_first", "policy_gaussian"):
        cfg = cfg.replace(action_proposal=variant)
    elif variant == "state":
        cfg = cfg.replace(rollout_mode="state")
    elif variant != "default":
        raise ValueError(f"variant: expected one of {VARIANTS} or wK, got {variant!r}")
    return MCTSDPW(model, cfg)


def _p_value(d: torch.Tensor) -> str:
    try:
        from scipy import stats
    except ImportError:
        return ""
    if float(d.std()) == 0.0:
        return ""
    return f", p = {stats.ttest_1samp(d.numpy(), 0.0).pvalue:.3g}"


def _save(path: str, settings: dict, order: list, totals: dict, times: dict, dists: dict) -> None:
    import subprocess
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    except OSError:
        rev = None
    with open(path, "w") as fh:
        json.dump({"settings": settings, "revision": rev, "variants": {
            v: {"totals": totals[v].tolist(), "ms_per_step": times[v], "root_visits": dists[v]}
            for v in order}}, fh, indent=1)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variants", nargs="*", default=["w1", "default"], type=_variant,
                    help="variants to run (none: only the loaded ones are compared)")
    ap.add_argument("--iterations", type=int, default=2000)
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--noise", type=float, default=1.0, help="process noise sigma")
    ap.add_argument("--kp", type=float, default=4.0)
    ap.add_argument("--kd", type=float, default=0.0)
    ap.add_argument("--proposal-std", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--default-scenario", action="store_true",
                    help="tb.default_scenario() (its parameter form and filter) instead of the paper's literal "
                         "Scenario() (EKF on the mass m)")
    ap.add_argument("--save", help="write the per-trial totals of every variant here (JSON)")
    ap.add_argument("--load", nargs="*", default=[], help="JSON files of earlier runs with the same settings")
    args = ap.parse_args(argv)
    settings = {k: getattr(args, k) for k in ("iterations", "trials", "steps", "noise", "kp", "kd",
                                             "proposal_std", "seed", "default_scenario")}
    torch.set_num_threads(1)
    sc = (tb.default_scenario() if args.default_scenario else tb.Scenario()).replace(process_noise_std=args.noise)
    model = sc.make_model()
    print(f"1D ({'default_scenario()' if args.default_scenario else 'Scenario(), EKF on m'}), sigma = {args.noise}, n = {args.iterations}, {args.trials} trials x {args.steps} steps, seed "
          f"{args.seed}, roll-out gains kp = {args.kp}, kd = {args.kd}", flush=True)
    totals, dists, times = {}, {}, {}
    order = []
    for f in args.load:
        with open(f) as fh:
            old = json.load(fh)
        if old["settings"] != settings:
            raise SystemExit(f"--load {f}: settings {old['settings']} differ from this run's {settings}")
        for v, rec in old["variants"].items():
            totals[v] = torch.tensor(rec["totals"], dtype=torch.float64)
            dists[v] = [tuple(x) for x in rec["root_visits"]] if rec["root_visits"] else None
            times[v] = rec["ms_per_step"]
            order.append(v)
            print(f"{v:>16}: {float(totals[v].mean()):10.1f} +- {float(totals[v].std() / math.sqrt(totals[v].numel())):6.1f}"
                  f"   ({rec['ms_per_step']:.1f} ms per tree-step; loaded from {f}, revision {old.get('revision')})")
    for v in args.variants:
        planner = make(v, model, args.iterations, args.kp, args.kd, args.proposal_std)
        t0 = time.perf_counter()
        tr = tb.simulate(sc, planner, trials=args.trials, steps=args.steps, record=False,
                         generator=torch.Generator().manual_seed(args.seed))
        totals[v] = tr.total_reward
        times[v] = tr.ms_per_step
        order.append(v)
        dists[v] = None
        print(f"{v:>16}: {tr.mean_total_reward:10.1f} +- {tr.sem_total_reward:6.1f}   "
              f"({tr.ms_per_step:.1f} ms per tree-step, {time.perf_counter() - t0:.0f} s)", flush=True)
        if isinstance(planner, MCTSDPW):
            res = planner.plan(sc.initial_belief(1), generator=torch.Generator().manual_seed(args.seed))
            n = res.info["root_n"][0]
            rank = torch.argsort(n, descending=True)
            k = int((n > 0).sum())
            dists[v] = [(int(n[i]), float(res.info["root_actions"][0, i, 0])) for i in rank[:k]]
        if args.save:  # after every variant: a later failure loses nothing already run
            _save(args.save, settings, order, totals, times, dists)
    ref = order[0]
    print()
    for v in order[1:]:
        d = totals[v] - totals[ref]
        wins = int((d > 0).sum())
        print(f"paired difference {v} - {ref}: {float(d.mean()):+.1f} +- {float(d.std() / math.sqrt(d.numel())):.1f}"
              f" ({wins} of {d.numel()} trials better{_p_value(d)})")
    print()
    print("root visit distribution at the initial belief (N(b0, a) @ a, most visited first):")
    for v, dist in dists.items():
        if dist is None:
            continue
        print(f"  {v:>16}: " + ", ".join(f"{c}@{a:+.0f}" for c, a in dist[:15]) + (" ..." if len(dist) > 15 else ""))


if __name__ == "__main__":
    main()
