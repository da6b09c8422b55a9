"""Closed-loop proof of tuned roll-out policies and the planar filter check (docs/results.md, "Tuned roll-out
policies").

Three subcommands; every one only calls the library:

  tune    record the paper's roll-out controller on the *tuning* seed, take every logged belief as a start
          belief (``--pool logs``; or the prior, ``--pool prior``) and tune a policy on them
          (``torchbamdp.tuning.tune``, belief-MDP objective or ``--mode closed_loop``) from each start and at
          each learning rate given; the best validation return (the same validation draws for all) wins and is written to GAINS/<prefix>_tuned-<policy>_sigma<s>.json
          with the whole sweep in its "tuned" record (and a CSV of the sweep).
  eval    run cases on the *evaluation* seed (paired trials: every case meets the same true parameters and
          noise) and merge their per-trial totals into a JSON file (with the command, the git revision, the
          trials, steps and seed of each case), case by case, so a stopped run keeps what it finished.
  report  paired differences (``torchbamdp.analysis.paired_table``: SE, bootstrap 95% CI, paired t-test p,
          trials better) of every case against reference cases, from one or more totals files; refuses to
          pair cases run on other seeds, trials or steps.

Cases: ``rollout:<policy>``, ``mcts:<policy>`` (policy: ``paper``, ``tuned-position``,
``tuned-belief-feedback``) and ``mpc``. ``--filter``/``--param-form`` replace the scenario's filter (the
planner's G uses the same one).

Examples:
  python scripts/tuning_proof.py tune --model double-integrator --policy belief-feedback --start tuned-position \
      --lrs 0.05 0.2 1.0 --steps 600 --gains docs/gains --prefix 1d --csv docs/tuning_proof/1d_tuning.csv
  TORCHBAMDP_COMPILE=1 python scripts/tuning_proof.py eval --model double-integrator --sigmas 0.1 \
      --cases mcts:paper --mcts-n 2000 --gains docs/gains --prefix 1d --totals docs/tuning_proof/1d_mcts_paper.json
  python scripts/tuning_proof.py report --totals docs/tuning_proof/1d_*.json --against mpc "rollout paper" \
      --csv docs/tuning_proof/1d_proof.csv
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

import torchbamdp as tb
from torchbamdp.analysis import paired_table
from torchbamdp.experiments import make_planner
from torchbamdp.tuning import Objective, ObjectiveConfig, beliefs_from_logs, load_policy, make_policy, save_policy, tune

TUNE_SEED, EVAL_SEED = 0, 100
POLICY_NAMES = ("paper", "tuned-position", "tuned-belief-feedback")


def revision() -> str:
    """The git revision of the code, ``+dirty`` when torchbamdp/ or scripts/ differ from it."""
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True, text=True,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", "torchbamdp", "scripts"],
                               cwd=here.parent,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return rev + ("+dirty" if dirty else "")


def scenario(a, sigma: float):
    sc = tb.default_scenario(a.model).replace(process_noise_std=sigma)
    if getattr(a, "filter", None):
        sc = sc.replace(filter=a.filter)
    if getattr(a, "param_form", None):
        sc = sc.replace(model_options={**sc.model_options, "param_form": a.param_form})
    return sc


def gains_path(a, name: str, sigma: float) -> Path:
    return Path(a.gains) / f"{a.prefix}_{name}_sigma{sigma:g}.json"


def policy(a, name: str, model, sigma: float):
    if name == "paper":
        return make_planner("rollout", model)
    if name not in POLICY_NAMES:
        raise SystemExit(f"policy: expected one of {POLICY_NAMES}, got {name!r}")
    return load_policy(gains_path(a, name, sigma), model)


def cmd_tune(a) -> None:
    torch.set_num_threads(1)
    sweep_rows = []
    for sigma in a.sigmas:
        sc = scenario(a, sigma)
        model = sc.make_model()
        obj = Objective.for_scenario(sc, ObjectiveConfig(mode=a.mode, horizon=a.horizon))
        if a.pool == "logs":
            with tempfile.TemporaryDirectory() as tmp:
                tb.simulate(sc, make_planner("rollout", model), trials=a.trials, steps=a.steps,
                            generator=torch.Generator().manual_seed(TUNE_SEED), record=Path(tmp), seed=TUNE_SEED)
                pool = beliefs_from_logs(tmp)
            pool_text = f"every belief of the paper roll-out, {a.trials} x {a.steps}, seed {TUNE_SEED}"
        else:
            pool, pool_text = obj.start, "the scenario's prior"
        best = None
        for start_name, lr in ((st, lr) for st in a.start for lr in a.lrs):
            if start_name == "paper":
                start = make_policy(a.policy, model, **({"kd": 0.5} if a.policy == "position" else {}))
            else:  # the tuned position controller's gains: the richer policy starts where the simpler one ended
                pos = load_policy(gains_path(a, "tuned-position", sigma), model).gains()
                start = make_policy(a.policy, model, kp=pos["kp"], kd=pos["kd"])
            t0 = time.perf_counter()
            res = tune(start, obj, steps=a.tune_steps, batch=a.batch, lr=lr, seed=TUNE_SEED, beliefs=pool,
                       log=False, progress=False)
            wall = time.perf_counter() - t0
            row = {"model": a.model, "sigma": sigma, "policy": a.policy, "mode": a.mode, "pool": a.pool,
                   "start": start_name, "lr": lr,
                   "steps": a.tune_steps, "batch": a.batch, "start_beliefs": pool.batch_size,
                   "initial_return": res.initial_return, "best_return": res.best_return, "best_step": res.best_step,
                   "skipped_steps": int(res.history["skipped"].sum()), "wall_s": wall}
            sweep_rows.append(row)
            print(f"sigma {sigma:g} {a.policy} from {start_name}, lr {lr:g}: validation {res.initial_return:.1f} -> "
                  f"{res.best_return:.1f} (step {res.best_step} of {a.tune_steps}, {row['skipped_steps']} steps skipped: "
                  f"gradient not finite, {wall:.0f} s)", flush=True)
            if best is None or res.best_return > best[0].best_return:
                best = (res, lr, start_name)
        res, lr, start_name = best
        out = save_policy(res.policy, gains_path(a, f"tuned-{a.policy}", sigma), extra={"tuned": {
            "sigma": sigma, "mode": a.mode, "horizon": a.horizon, "discount": 0.99, "steps": a.tune_steps,
            "batch": a.batch, "lr": lr, "seed": TUNE_SEED, "start": start_name,
            "start_beliefs": pool_text,
            "best_return": res.best_return, "initial_return": res.initial_return, "best_step": res.best_step,
            "lr_sweep": [r for r in sweep_rows if r["sigma"] == sigma], "revision": revision(),
            "command": "python " + shlex.join(sys.argv)}})
        print(f"  best: from {start_name}, lr {lr:g} -> {out}", flush=True)
    if a.csv:
        import pandas as pd

        Path(a.csv).parent.mkdir(parents=True, exist_ok=True)
        pd.DataFrame(sweep_rows).to_csv(a.csv, index=False)


def case_label(case: str, a) -> str:
    kind, _, pol = case.partition(":")
    if kind == "mpc":
        label = "mpc"
    elif kind == "rollout":
        label = f"rollout {pol}"
    elif kind == "mcts":
        label = f"mcts n={a.mcts_n}{' ' + a.mcts_proposal if a.mcts_proposal else ''} rollout {pol}"
    else:
        raise SystemExit(f"case: expected mpc, rollout:<policy> or mcts:<policy>, got {case!r}")
    if a.filter or a.param_form:
        label += f" [{a.filter or 'default filter'}, {a.param_form or 'default form'}]"
    return label


def cmd_eval(a) -> None:
    torch.set_num_threads(1)
    path = Path(a.totals)
    data = json.loads(path.read_text()) if path.exists() else {}
    rev, command = revision(), shlex.join(sys.argv)
    if os.environ.get("TORCHBAMDP_COMPILE"):
        command = f"TORCHBAMDP_COMPILE={os.environ['TORCHBAMDP_COMPILE']} python {command}"
    else:
        command = f"python {command}"
    ids = None if a.trial_ids is None else torch.tensor(a.trial_ids)
    trials = a.trials if ids is None else len(a.trial_ids)
    for sigma in a.sigmas:
        sc = scenario(a, sigma)
        model = sc.make_model()
        flt = sc.make_filter(model)
        for case in a.cases:
            kind, _, pol = case.partition(":")
            label = case_label(case, a)
            if kind == "mpc":
                planner = make_planner("mpc", model)
            elif kind == "rollout":
                planner = policy(a, pol, model, sigma)
            else:
                extra = {} if a.mcts_proposal is None else {"action_proposal": a.mcts_proposal}
                planner = make_planner("mcts", model, iterations=a.mcts_n, filter=flt,
                                       rollout_policy=policy(a, pol, model, sigma), **extra)
            t0 = time.perf_counter()
            tr = tb.simulate(sc, planner, trials=trials, steps=a.steps, trial_ids=ids, filter=flt,
                             generator=torch.Generator().manual_seed(a.eval_seed), record=False, seed=a.eval_seed)
            wall = time.perf_counter() - t0
            tot = tr.total_reward
            flagged = int((~tr.update_ok).sum()) if tr.update_ok is not None else None
            data.setdefault(f"{sigma:g}", {})[label] = {
                "totals": tot.tolist(), "trials": trials, "trial_ids": a.trial_ids, "steps": a.steps,
                "eval_seed": a.eval_seed, "tune_seed": TUNE_SEED, "model": a.model, "sigma": sigma,
                "filter": sc.filter, "param_form": sc.model_options.get("param_form", "mass"),
                "revision": rev, "command": command, "wall_s": wall,
                "plan_ms_per_step_trial": 1e3 * float(tr.plan_time_s.sum()) / (trials * a.steps),
                "update_flagged": flagged}
            tmp = path.with_name(path.name + ".partial")
            tmp.write_text(json.dumps(data, indent=1) + "\n")
            os.replace(tmp, path)
            print(f"sigma {sigma:g} {label:<48} {float(tot.mean()):>10.1f} +- "
                  f"{float(tot.std() / math.sqrt(tot.numel())):6.1f} ({wall:.0f} s, flagged updates {flagged})",
                  flush=True)


def cmd_report(a) -> None:
    import pandas as pd

    groups: dict[str, dict] = {}
    for p in a.totals:
        for sigma, cases in json.loads(Path(p).read_text()).items():
            for label, rec in cases.items():
                g = groups.setdefault(sigma, {})
                if label in g and g[label]["totals"] != rec["totals"]:
                    raise SystemExit(f"{p}: case {label!r} at sigma {sigma} differs from an earlier file's")
                g[label] = rec
    tables = []
    for sigma, cases in groups.items():
        keys = {(r["eval_seed"], r["steps"], r["trials"], str(r.get("trial_ids"))) for r in cases.values()}
        if len(keys) > 1:
            raise SystemExit(f"sigma {sigma}: cases on different seeds/steps/trials, not paired: {sorted(keys)}")
        df = paired_table({k: v["totals"] for k, v in cases.items()}, against=a.against)
        df.insert(0, "sigma", float(sigma))
        for col in ("revision", "plan_ms_per_step_trial", "update_flagged", "eval_seed", "steps", "command"):
            df[col] = [cases[c].get(col) for c in df["case"]]
        tables.append(df)
    out = pd.concat(tables, ignore_index=True)
    if a.csv:
        out.to_csv(a.csv, index=False)
    show = ["sigma", "case", "mean", "sem"] + [c for r in a.against for c in (f"diff_vs_{r}", f"se_vs_{r}",
                                                                               f"p_vs_{r}", f"better_vs_{r}")
                                               if c in out.columns] + ["revision"]
    with pd.option_context("display.width", 250, "display.max_columns", 30, "display.float_format", "{:.4g}".format):
        print(out[show].to_string(index=False))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)
    for name in ("tune", "eval"):
        p = sub.add_parser(name)
        p.add_argument("--model", default="double-integrator")
        p.add_argument("--sigmas", type=float, nargs="+", default=[0.1, 1.0])
        p.add_argument("--trials", type=int, default=30)
        p.add_argument("--steps", type=int, default=100)
        p.add_argument("--gains", default="docs/gains", help="folder of <prefix>_tuned-<policy>_sigma<s>.json")
        p.add_argument("--prefix", default="1d")
        p.add_argument("--filter", default=None, choices=("ekf", "iekf", "ukf"))
        p.add_argument("--param-form", default=None, choices=("mass", "inverse"))
    t = sub.choices["tune"]
    t.add_argument("--policy", choices=("position", "belief-feedback"), required=True)
    t.add_argument("--start", choices=("paper", "tuned-position"), nargs="+", default=["paper"],
                   help="start gains (each is tried with each --lrs): the paper's controller (position: kd 0.5) or the tuned position gains")
    t.add_argument("--lrs", type=float, nargs="+", default=[0.05])
    t.add_argument("--tune-steps", type=int, default=200)
    t.add_argument("--batch", type=int, default=256)
    t.add_argument("--horizon", type=int, default=20)
    t.add_argument("--csv", default=None, help="write the learning-rate sweep here")
    t.add_argument("--mode", choices=("belief", "closed_loop"), default="belief", help="the objective's mode")
    t.add_argument("--pool", choices=("logs", "prior"), default="logs",
                   help="start beliefs: every belief of the paper roll-out on the tuning seed, or the prior")
    e = sub.choices["eval"]
    e.add_argument("--cases", nargs="+", required=True)
    e.add_argument("--mcts-n", type=int, default=2000)
    e.add_argument("--mcts-proposal", default=None, help="DPWConfig.action_proposal (default: the preset's)")
    e.add_argument("--eval-seed", type=int, default=EVAL_SEED)
    e.add_argument("--trial-ids", type=int, nargs="+", default=None, help="a subset of trials (checks)")
    e.add_argument("--totals", required=True, help="JSON file the per-trial totals are merged into")
    r = sub.add_parser("report")
    r.add_argument("--totals", nargs="+", required=True)
    r.add_argument("--against", nargs="+", default=["mpc", "rollout paper"])
    r.add_argument("--csv", default=None)
    a = ap.parse_args()
    {"tune": cmd_tune, "eval": cmd_eval, "report": cmd_report}[a.command](a)


if __name__ == "__main__":
    main()
