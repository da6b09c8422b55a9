"""Closed-loop check of tuned roll-out policies: paper gains vs tuned position gains vs tuned belief feedback.

Usage: python scripts/tuning_proof.py --out DIR [--sigmas 0.1 1.0] [--trials 30] [--steps 100]
       [--tune-steps 200] [--batch 256] [--mcts-n 0] [--mcts-trials 30] [--model double-integrator]

For each process noise sigma: (1) record the paper's roll-out controller alone on the *tuning* seed and take
every logged belief as start beliefs; (2) tune the position gains and the belief-feedback policy on them
(belief-MDP objective, horizon 20, discount 0.99, tuning seed); (3) evaluate on a different seed, paired
trials: each roll-out policy alone, MPC, and (with --mcts-n > 0) MCTS-DPW with each policy as its roll-out.
Writes DIR/proof.csv (one row per case), DIR/gains_*.json and prints a table with paired differences.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import time
from pathlib import Path

import torch

import torchbamdp as tb
from torchbamdp.experiments import make_planner
from torchbamdp.tuning import Objective, ObjectiveConfig, beliefs_from_logs, make_policy, save_policy, tune

TUNE_SEED, EVAL_SEED = 0, 100


def paired(a: torch.Tensor, b: torch.Tensor) -> tuple[float, float, float]:
    """Mean of a - b, its standard error and a two-sided p-value (paired t-test)."""
    d = (a - b).double()
    n = d.numel()
    m, se = float(d.mean()), float(d.std() / math.sqrt(n))
    try:
        from scipy import stats

        p = float(stats.ttest_rel(a.numpy(), b.numpy()).pvalue)
    except ImportError:  # normal approximation
        p = math.erfc(abs(m / se) / math.sqrt(2)) if se > 0 else float("nan")
    return m, se, p


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--model", default="double-integrator")
    ap.add_argument("--sigmas", type=float, nargs="+", default=[0.1, 1.0])
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--tune-steps", type=int, default=200)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--mcts-n", type=int, default=0)
    ap.add_argument("--mcts-trials", type=int, default=None)
    ap.add_argument("--no-mpc", action="store_true")
    ap.add_argument("--no-rollouts", action="store_true", help="do not evaluate the roll-out policies alone")
    ap.add_argument("--gains-from", default=None, help="reuse DIR/gains_<policy>_sigma<s>.json of an earlier run "
                                                        "instead of tuning")
    ap.add_argument("--mcts-proposal", default=None, help="DPWConfig.action_proposal for MCTS (default: the "
                                                           "preset's, uniform)")
    ap.add_argument("--mcts-rollouts", nargs="+", default=["paper", "tuned-position", "tuned-belief-feedback"],
                    help="which roll-out policies MCTS is run with")
    a = ap.parse_args()
    torch.set_num_threads(1)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for sigma in a.sigmas:
        sc = tb.default_scenario(a.model).replace(process_noise_std=sigma)
        model = sc.make_model()
        paper = make_planner("rollout", model)
        policies = {"paper": paper}
        if a.gains_from:
            from torchbamdp.tuning import load_policy

            for name in ("tuned-position", "tuned-belief-feedback"):
                policies[name] = load_policy(Path(a.gains_from) / f"gains_{name}_sigma{sigma:g}.json", model)
        else:
            logs = out / f"tuning_logs_sigma{sigma:g}"
            tb.simulate(sc, paper, trials=a.trials, steps=a.steps,
                        generator=torch.Generator().manual_seed(TUNE_SEED), record=logs, seed=TUNE_SEED)
            pool = beliefs_from_logs(logs)
            obj = Objective.for_scenario(sc, ObjectiveConfig(horizon=a.horizon))
        for name, start in (() if a.gains_from else (
                ("tuned-position", make_policy("position", model, kd=0.5)),
                ("tuned-belief-feedback", make_policy("belief-feedback", model)))):
            t0 = time.perf_counter()
            res = tune(start, obj, steps=a.tune_steps, batch=a.batch, lr=0.05, seed=TUNE_SEED, beliefs=pool,
                       log=out / f"tuning_{name}_sigma{sigma:g}.mcap", progress=False)
            save_policy(res.policy, out / f"gains_{name}_sigma{sigma:g}.json",
                        extra={"tuned": {"sigma": sigma, "best_return": res.best_return,
                                         "initial_return": res.initial_return, "best_step": res.best_step}})
            print(f"sigma {sigma:g} {name}: {time.perf_counter() - t0:.0f} s, validation return "
                  f"{res.initial_return:.1f} -> {res.best_return:.1f}, gains {json.dumps(res.params)[:200]}",
                  flush=True)
            policies[name] = res.policy
        results = {}

        def run(label, planner, trials):
            t0 = time.perf_counter()
            tr = tb.simulate(sc, planner, trials=trials, steps=a.steps,
                             generator=torch.Generator().manual_seed(EVAL_SEED), record=False, seed=EVAL_SEED)
            results[label] = tr.total_reward
            print(f"  sigma {sigma:g} {label:<34} {tr.mean_total_reward:>10.1f} +- {tr.sem_total_reward:6.1f} "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)

        for name, pol in policies.items() if not a.no_rollouts else ():
            run(f"rollout {name}", pol, a.trials)
        if not a.no_mpc:
            run("mpc", make_planner("mpc", model), a.trials)
        if a.mcts_n > 0:
            for name, pol in ((k, policies[k]) for k in a.mcts_rollouts):
                extra = {} if a.mcts_proposal is None else {"action_proposal": a.mcts_proposal}
                tag = "" if a.mcts_proposal is None else f" {a.mcts_proposal}"
                run(f"mcts n={a.mcts_n}{tag} rollout {name}", make_planner("mcts", model, iterations=a.mcts_n,
                                                                            rollout_policy=pol, **extra),
                    a.mcts_trials or a.trials)
        with open(out / f"totals_sigma{sigma:g}.json", "w") as fh:  # per-trial totals, for later pairing
            json.dump({k: v.tolist() for k, v in results.items()}, fh)
        for label, tot in results.items():
            row = {"model": a.model, "sigma": sigma, "case": label, "trials": tot.numel(), "steps": a.steps,
                   "eval_seed": EVAL_SEED, "tune_seed": TUNE_SEED, "mean_total_reward": float(tot.mean()),
                   "sem": float(tot.std() / math.sqrt(tot.numel()))}
            for ref in ("mpc", "rollout paper"):
                if ref in results and ref != label and results[ref].numel() == tot.numel():
                    m, se, p = paired(tot, results[ref])
                    row[f"minus_{ref.replace(' ', '_')}"] = m
                    row[f"minus_{ref.replace(' ', '_')}_se"] = se
                    row[f"minus_{ref.replace(' ', '_')}_p"] = p
            rows.append(row)
        keys = sorted({k for r in rows for k in r}, key=lambda k: list(rows[0]).index(k) if k in rows[0] else 99)
        with open(out / "proof.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=keys)
            w.writeheader()
            w.writerows(rows)
    print(f"{'sigma':>6} {'case':<36} {'mean':>10} {'sem':>7} {'- MPC':>10} {'se':>7} {'p':>8}")
    for r in rows:
        d = r.get("minus_mpc")
        print(f"{r['sigma']:>6g} {r['case']:<36} {r['mean_total_reward']:>10.1f} {r['sem']:>7.1f} "
              + (f"{d:>10.1f} {r['minus_mpc_se']:>7.1f} {r['minus_mpc_p']:>8.2g}" if d is not None else ""))


if __name__ == "__main__":
    main()
