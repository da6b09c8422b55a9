"""Particle filter consistency (docs/results.md, "Particle filter consistency").

Runs :func:`torchbamdp.filters.consistency` (independent truth simulations: true parameters drawn from the
prior, the paper's roll-out position controller, a failed update continuing from the kept belief) with the
particle filter and prints, at the steps asked, the mean parameter NEES (dof P) and the mean NIS (dof Z)
against the two-sided 99% chi-square bounds of a mean over the trials (chi2(B dof) / B), its median (a
consistent filter's: the chi2(P) median, 0.455 for P = 1, 4.35 for P = 5), the share of
parameter errors beyond 3 standard deviations, the updates whose particles were all impossible, and the
wall time.

    python scripts/pf_consistency.py --model double-integrator --form inverse --particles 1000 --trials 1000
    python scripts/pf_consistency.py --model planar-manipulation --particles 1000 --trials 100
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from scipy.stats import chi2

from torchbamdp.filters import consistency
from torchbamdp.scenarios import default_scenario


def run(model: str, form: str, particles: int, trials: int, steps: int, seed: int, at: tuple[int, ...],
        proposal: str = "optimal", measurement_std: float = 0.0) -> list[dict]:
    sc = default_scenario(model)
    sc = sc.replace(model_options={**dict(sc.model_options), "param_form": form}, filter="pf",
                    filter_options={"particles": particles, "proposal": proposal}, steps=steps,
                    measurement_noise_std=measurement_std)
    t0 = time.perf_counter()
    df = consistency(sc, trials=trials, steps=steps, seed=seed)
    wall = time.perf_counter() - t0
    P, Z = df.attrs["nees_dof"], df.attrs["nis_dof"]
    nees_b = chi2.ppf([0.005, 0.995], trials * P) / trials
    nis_b = chi2.ppf([0.005, 0.995], trials * Z) / trials
    rows = []
    for t in at:
        r = df[df.t == t]
        if r.empty:
            continue
        r = r.iloc[0]
        rows.append({"model": model, "form": form, "R std": measurement_std, "proposal": proposal, "K": particles,
                     "trials": trials, "t": t,
                     "NEES": r.nees_mean, "NEES median": r.nees_median,
                     "NEES 99%": [float(nees_b[0]), float(nees_b[1])],
                     "NEES in": bool(nees_b[0] <= r.nees_mean <= nees_b[1]), ">3sd": r.err3,
                     "NIS": r.nis_mean, "NIS 99%": [float(nis_b[0]), float(nis_b[1])],
                     "NIS in": bool(nis_b[0] <= r.nis_mean <= nis_b[1]),
                     "invalid (all steps)": int(df.invalid.sum()), "updates": trials * steps,
                     "s": wall, "particle-steps/s": trials * particles * steps / wall})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="double-integrator")
    ap.add_argument("--form", default="inverse", choices=("mass", "inverse"))
    ap.add_argument("--particles", type=int, default=1000)
    ap.add_argument("--trials", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--proposal", default="optimal", choices=("optimal", "bootstrap"))
    ap.add_argument("--measurement-std", type=float, default=0.0, help="R std of the true system (default 0)")
    ap.add_argument("--at", type=int, nargs="+", default=[1, 10, 100])
    ap.add_argument("--json", default=None, help="also write the rows to this file")
    a = ap.parse_args()
    torch.set_num_threads(1)
    rows = run(a.model, a.form, a.particles, a.trials, a.steps, a.seed, tuple(a.at), a.proposal, a.measurement_std)
    for r in rows:
        print(f"{r['model']:20s} {r['form']:8s} R={r['R std']:<5g} {r['proposal']:9s} K={r['K']:<6d} "
              f"B={r['trials']:<5d} t={r['t']:<4d} NEES {r['NEES']:.4g} [{r['NEES 99%'][0]:.3f}, {r['NEES 99%'][1]:.3f}] "
              f"{'in ' if r['NEES in'] else 'OUT'} median {r['NEES median']:.3g} >3sd {r['>3sd']:.4f}  "
              f"NIS {r['NIS']:.4g} "
              f"[{r['NIS 99%'][0]:.3f}, {r['NIS 99%'][1]:.3f}] {'in ' if r['NIS in'] else 'OUT'} "
              f"invalid {r['invalid (all steps)']}/{r['updates']}  {r['s']:.0f} s "
              f"({r['particle-steps/s']:.3g} particle-steps/s)")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
