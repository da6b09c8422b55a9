"""Does the light-dark detour pay? A scripted belief policy against CE-MPC on paired trials.

    python scripts/light_dark_detour.py [--trials 20] [--seed 0]

The light-first policy drives the belief mean to the light (PD on the mean, gains kp, kd) until the position's
std falls below ``sd_done``, then to the goal. Each row varies the light-dark scenario (process noise, start
position std, light position, sensor slope a) and prints MPC's mean total reward and light-first - MPC (the
better of two ``sd_done`` values), paired, with SE and p. A positive row would be a setting where gathering
information on purpose pays under the L1 reward.
"""

from __future__ import annotations

import argparse
import itertools

import torch

import torchbamdp as tb
from torchbamdp.analysis import paired_difference
from torchbamdp.experiments import make_planner
from torchbamdp.planners import PlanResult


class LightFirst:
    """Go to the light until the position is known to ``sd_done``, then to the goal (a Planner)."""

    def __init__(self, model, *, target: float, sd_done: float, kp: float = 8.0, kd: float = 4.0) -> None:
        self.model, self.target, self.sd_done, self.kp, self.kd = model, target, sd_done, kp, kd
        self.done = None

    def plan(self, belief, *, generator=None, row_ids=None) -> PlanResult:
        mean, sd = belief.mean, belief.cov[:, 1, 1].clamp_min(0).sqrt()
        if self.done is None or self.done.shape[0] != mean.shape[0]:
            self.done = torch.zeros(mean.shape[0], dtype=torch.bool)
        self.done = self.done | (sd < self.sd_done)
        goal = torch.where(self.done, torch.zeros_like(sd), torch.full_like(sd, self.target))
        u_max = float(self.model.u_max[0])
        u = (-self.kp * (mean[:, 1] - goal) - self.kd * mean[:, 0]).clamp(-u_max, u_max).unsqueeze(1)
        return PlanResult(u, torch.full((mean.shape[0],), float("nan"), dtype=mean.dtype))

    def config_dict(self) -> dict:
        return {"class": "LightFirst", "target": self.target, "sd_done": self.sd_done, "kp": self.kp, "kd": self.kd}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    print("| process noise | x0 std | light at | a | MPC | light-first - MPC +- SE | p |")
    print("|---|---|---|---|---|---|---|")
    grid = itertools.product((0.01, 0.1), (2.0, 4.0), (12.5, 15.0), (0.5, 2.0, 50.0))
    for q, x0s, light, a in grid:
        sc = tb.default_scenario("light-dark").replace(
            process_noise_std=q, x0_std=(0.0, x0s),
            model_options={"param_form": "inverse", "light_position": light, "light_slope": a})
        model = sc.make_model()
        flt = sc.make_filter(model)
        run = lambda pl: tb.simulate(sc, pl, trials=args.trials, steps=100, seed=args.seed, filter=flt,  # noqa: E731
                                     record=False).total_reward.numpy()
        mpc = run(make_planner("mpc", model))
        best = max((paired_difference(run(LightFirst(model, target=light, sd_done=sd)), mpc) for sd in (0.3, 0.6)),
                   key=lambda st: st.diff)
        print(f"| {q:g} | {x0s:g} | {light:g} | {a:g} | {mpc.mean():.0f} | {best.diff:.0f} +- {best.se:.0f} | "
              f"{best.p_value:.2g} |", flush=True)


if __name__ == "__main__":
    main()
