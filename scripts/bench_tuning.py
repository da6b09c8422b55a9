"""Is the gradient worth it? Gradient tuning of roll-out gains against random search, and what a gradient costs.

Usage: python scripts/bench_tuning.py [--steps 200] [--batch 256] [--horizon 20] [--seed 0] [--quick]

Prints (and writes as JSON with --json-out):
1. the cost of one objective evaluation at B x horizon: forward without graph, forward with graph, backward;
2. the wall time of a full tuning run (``--steps`` x ``--batch`` beliefs x ``--horizon``, Adam, position gains,
   1D default scenario, start beliefs from the prior);
3. gradient (Adam) vs random search (log-uniform gains, each candidate scored on a fresh batch of the same size,
   the incumbent re-scored on the fixed validation draws) at the same number of simulated belief transitions;
4. the gradient's variance per batch size (spread of the per-row gradient / sqrt(B) at the start gains).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import torch

import torchbamdp as tb
from torchbamdp.tuning import Objective, ObjectiveConfig, make_policy, tune
from torchbamdp.tuning.tune import sample_beliefs


def _time(fn, reps):
    out = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return statistics.median(out)


def cost_of_a_gradient(obj, batch, reps):
    rows = {}
    for name in ("position", "belief-feedback"):
        pol = make_policy(name, obj.model, kd=0.5)
        b = obj.start.expand(batch)
        rng = tb.RowRNG.from_generator(torch.Generator().manual_seed(0), batch)

        def fwd_nograd():
            with torch.no_grad():
                obj.loss(pol, b, rng)

        def fwd_graph():
            obj.loss(pol, b, rng)

        def fwd_bwd():
            pol.zero_grad()
            obj.loss(pol, b, rng).backward()

        t0, t1, t2 = _time(fwd_nograd, reps), _time(fwd_graph, reps), _time(fwd_bwd, reps)
        rows[name] = {"forward_nograd_s": t0, "forward_graph_s": t1, "forward_backward_s": t2,
                      "step_over_nograd_forward": t2 / t0, "step_over_graph_forward": t2 / t1}
    return rows


def validation(obj, batch, seed):
    rng = tb.RowRNG.from_generator(torch.Generator().manual_seed(seed), batch)
    b = sample_beliefs(obj.start, rng)

    def score(pol):
        with torch.no_grad():
            return float(obj.returns(pol, b, rng, smooth=False).mean())
    return score


def random_search(obj, budget_candidates, batch, seed, score):
    g = torch.Generator().manual_seed(seed)
    best, best_est, trace = None, -math.inf, []
    per = batch * obj.transitions_per_row
    t0 = time.perf_counter()
    for i in range(budget_candidates):
        u = torch.rand(2, generator=g, dtype=torch.float64)
        kp = math.exp(math.log(0.5) + u[0].item() * (math.log(30.0) - math.log(0.5)))
        kd = math.exp(math.log(0.05) + u[1].item() * (math.log(10.0) - math.log(0.05)))
        pol = make_policy("position", obj.model, kp=kp, kd=kd)
        rng = tb.RowRNG.from_generator(g, batch)
        with torch.no_grad():
            est = float(obj.returns(pol, sample_beliefs(obj.start, rng), rng, smooth=False).mean())
        if est > best_est:
            best, best_est = (kp, kd), est
        if (i + 1) % max(1, budget_candidates // 10) == 0 or i + 1 == budget_candidates:
            trace.append({"transitions": (i + 1) * per, "val_return": score(make_policy("position", obj.model,
                                                                                          kp=best[0], kd=best[1])),
                          "wall_s": time.perf_counter() - t0, "kp": best[0], "kd": best[1]})
    return trace


def gradient_variance(obj, sizes, seed):
    """Standard deviation of the batch-mean gradient (d loss / d log kp, d log kd) for each batch size,
    measured over independent batches at the start gains."""
    out = {}
    pol = make_policy("position", obj.model, kd=0.5)
    g = torch.Generator().manual_seed(seed)
    for B in sizes:
        grads = []
        for _ in range(8):
            rng = tb.RowRNG.from_generator(g, B)
            pol.zero_grad()
            obj.loss(pol, sample_beliefs(obj.start, rng), rng).backward()
            grads.append(torch.cat([pol.log_kp_ratio.grad, pol.log_kd_ratio.grad]))
        G = torch.stack(grads)
        out[B] = {"mean": G.mean(0).tolist(), "std": G.std(0).tolist(),
                  "rel_std": (G.std(0) / G.mean(0).abs()).tolist()}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke run)")
    ap.add_argument("--json-out", default=None)
    ap.add_argument("--only-timing", action="store_true", help="only parts 1 and 2 (costs and the tuning run)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    if a.quick:
        a.steps, a.batch, a.horizon = 10, 32, 5
    sc = tb.default_scenario()
    obj = Objective.for_scenario(sc, ObjectiveConfig(horizon=a.horizon))
    report = {"args": vars(a)}

    report["gradient_cost"] = cost_of_a_gradient(obj, a.batch, 3 if a.quick else 5)
    for name, r in report["gradient_cost"].items():
        print(f"[cost] {name:<16} B={a.batch} H={a.horizon}: forward (no graph) {r['forward_nograd_s'] * 1e3:.0f} ms, "
              f"forward (graph) {r['forward_graph_s'] * 1e3:.0f} ms, forward+backward "
              f"{r['forward_backward_s'] * 1e3:.0f} ms -> step / forward = {r['step_over_nograd_forward']:.2f} "
              f"(no graph), {r['step_over_graph_forward']:.2f} (graph)")

    score = validation(obj, a.batch, a.seed + 999)
    t0 = time.perf_counter()
    res = tune(make_policy("position", obj.model, kd=0.5), obj, steps=a.steps, batch=a.batch, lr=0.05, seed=a.seed,
               log=False, progress=False, eval_every=max(1, a.steps // 10))
    wall = time.perf_counter() - t0
    h = res.history
    gtrace = [{"transitions": int(r["transitions"]), "wall_s": float(r["wall_s"]),
               "val_return": score(make_policy("position", obj.model, kp=4.0 * math.exp(r["param.log_kp_ratio[0]"]),
                                               kd=0.5 * math.exp(r["param.log_kd_ratio[0]"])))}
              for _, r in h.iterrows() if not math.isnan(r["val_return"])]
    report["tuning_run"] = {"wall_s": wall, "gains": res.params, "initial_return": score(
        make_policy("position", obj.model, kd=0.5)), "best_return": score(res.policy), "trace": gtrace}
    print(f"[tune] {a.steps} steps x {a.batch} beliefs x horizon {a.horizon}: {wall:.1f} s; gains {res.params}; "
          f"validation return {report['tuning_run']['initial_return']:.1f} -> {report['tuning_run']['best_return']:.1f}")

    if a.only_timing:
        return
    rtrace = random_search(obj, a.steps, a.batch, a.seed + 7, score)
    report["random_search"] = rtrace
    print(f"[compare] validation return (same draws, real clip) at equal belief transitions:")
    print(f"  {'transitions':>12} {'gradient':>10} {'(wall s)':>9} {'random':>10} {'(wall s)':>9}")
    for g, r in zip(gtrace, rtrace):
        print(f"  {g['transitions']:>12} {g['val_return']:>10.1f} {g['wall_s']:>9.1f} {r['val_return']:>10.1f} "
              f"{r['wall_s']:>9.1f}")
    final_g = gtrace[-1]["val_return"]
    first_g = next((g for g in gtrace if g["val_return"] >= rtrace[-1]["val_return"]), None)
    first_r = next((r for r in rtrace if r["val_return"] >= final_g), None)
    print(f"  gradient reaches random search's final value after "
          f"{first_g['transitions'] if first_g else 'more than the budget'} transitions; random search reaches "
          f"the gradient's final value after {first_r['transitions'] if first_r else 'more than the budget'}")

    sizes = (16, 64, 256) if not a.quick else (8, 32)
    report["gradient_variance"] = gradient_variance(obj, sizes, a.seed + 3)
    for B, v in report["gradient_variance"].items():
        print(f"[variance] B={B:>4}: gradient (log kp, log kd) mean {v['mean'][0]:.1f}, {v['mean'][1]:.1f}; "
              f"std {v['std'][0]:.1f}, {v['std'][1]:.1f}; relative std {v['rel_std'][0]:.2f}, {v['rel_std'][1]:.2f}")
    if a.json_out:
        with open(a.json_out, "w") as fh:
            json.dump(report, fh, indent=1)



if __name__ == "__main__":
    main()
