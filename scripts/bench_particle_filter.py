"""Particle filter throughput: particle-steps per second of ``ParticleFilter.step`` (docs/benchmarks.md,
"Particle filter throughput").

One closed-loop-like step per call (the observation of a true system under a constant action), B x K
particles in all, medians of ``--repeats`` timed calls after one warm-up call, for the 1D model (on 1/m, the
default scenario: a shared observation Jacobian) and the planar one (per-particle Jacobians of the
grip-point observation by autograd), with the optimal and the bootstrap proposal.

    python scripts/bench_particle_filter.py                 # B x K = 10^5: (100 x 1000) and (10 x 10000)
    python scripts/bench_particle_filter.py --threads 2 --repeats 9
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from torchbamdp.random import RowRNG
from torchbamdp.scenarios import default_scenario


def bench(model: str, batch: int, particles: int, proposal: str, repeats: int) -> dict:
    sc = default_scenario(model).replace(filter="pf", filter_options={"particles": particles, "proposal": proposal})
    m = sc.make_model()
    pf = sc.make_filter(m)
    truth = sc.make_model(for_filter=False)
    rng = RowRNG.from_generator(torch.Generator().manual_seed(0), batch)
    b = sc.initial_particles(batch, particles, rng=rng, model=m)
    s = sc.sample_true_state(batch, generator=rng.child((1,)), model=m)
    u = torch.full((batch, m.u_dim), 1.0, dtype=m.dtype)
    times = []
    for i in range(repeats + 1):
        s = truth.dynamics(s, u)
        o = truth.observe(s, u)
        t0 = time.perf_counter()
        b = pf.step(b, u, o)
        if i:
            times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return {"model": model, "proposal": proposal, "B": batch, "K": particles, "ms/step": med * 1e3,
            "particle-steps/s": batch * particles / med, "min ms": min(times) * 1e3, "max ms": max(times) * 1e3}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--shapes", default="100x1000,10x10000", help="comma-separated BxK")
    ap.add_argument("--models", default="double-integrator,planar-manipulation")
    ap.add_argument("--proposals", default="optimal,bootstrap")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), medians of {a.repeats} steps")
    print(f"| model | proposal | B | K | ms per step | particle-steps/s | min-max ms |")
    print("|---|---|---|---|---|---|---|")
    for model in a.models.split(","):
        for proposal in a.proposals.split(","):
            for shape in a.shapes.split(","):
                bsz, k = (int(v) for v in shape.split("x"))
                r = bench(model, bsz, k, proposal, a.repeats)
                print(f"| {model} | {proposal} | {bsz} | {k} | {r['ms/step']:.0f} | {r['particle-steps/s']:.3g} | "
                      f"{r['min ms']:.0f}-{r['max ms']:.0f} |", flush=True)


if __name__ == "__main__":
    main()
