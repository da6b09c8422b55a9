"""Evaluate a random and a scripted policy on the belief MDP through Gymnasium (``torchbamdp.envs``).

    python scripts/gym_example.py [--episodes 16] [--steps 100] [--seed 0] [--record runs/gym]

Both policies run on the same ``BeliefVectorEnv`` rows and seed, so they meet the same true masses and noise
(paired). The scripted policy is the paper's roll-out controller (``PositionController``, K_p = 4) acting on
the belief it gets as the observation (``belief_from_observation``); its totals are those of
``simulate(scenario, PositionController(model), seed=seed)`` trial by trial. The random policy draws
uniformly from the action box (the action space seeded from ``--seed``). A single-env loop of one episode
shows the per-step API and ``info``.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

import torchbamdp as tb
from torchbamdp.envs import BeliefEnv, BeliefVectorEnv, belief_from_observation
from torchbamdp.planners import PositionController


def _evaluate(env: BeliefVectorEnv, act, seed: int) -> tuple[np.ndarray, dict]:
    """Total reward (B,) of one episode of every row under ``act(obs) -> actions``, and the last info."""
    obs, info = env.reset(seed=seed)
    total = np.zeros(env.num_envs)
    while True:
        obs, r, term, trunc, info = env.step(act(obs))
        total += r
        if (term | trunc).all():
            return total, info


def _line(name: str, total: np.ndarray, info: dict) -> str:
    se = total.std(ddof=1) / math.sqrt(len(total)) if len(total) > 1 else math.nan
    err = np.abs(info["param_mean"][:, 0] - info["true_params"][:, 0])
    return (f"{name:>10}: total reward {total.mean():9.1f} +- {se:6.1f} (SE), final |mass error| median "
            f"{np.median(err):.3f}, final mass std median {np.median(info['param_std'][:, 0]):.3f}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=16, help="rows of the vector env (paired episodes)")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--record", default=None, help="a folder: log the scripted policy's episodes to MCAP there")
    a = ap.parse_args(argv)
    sc = tb.default_scenario().replace(steps=a.steps)
    model = sc.make_model()
    pc = PositionController(model, 4.0)

    env = BeliefVectorEnv(sc, num_envs=a.episodes)
    env.action_space.seed(a.seed)
    rand, rinfo = _evaluate(env, lambda obs: env.action_space.sample(), a.seed)
    scripted_env = BeliefVectorEnv(sc, num_envs=a.episodes, record=a.record, policy_name="position")
    scripted, sinfo = _evaluate(scripted_env, lambda obs: pc.plan(belief_from_observation(obs, model.s_dim)).action
                                .numpy(), a.seed)
    scripted_env.close()
    print(f"{a.episodes} paired episodes x {a.steps} steps, seed {a.seed}, scenario {sc.model_label} "
          f"(filter {sc.filter}, {dict(sc.model_options)})")
    print(_line("random", rand, rinfo))
    print(_line("position", scripted, sinfo))
    d = scripted - rand
    print(f"position - random: {d.mean():.1f} +- {d.std(ddof=1) / math.sqrt(len(d)):.1f} (paired SE)")

    one = BeliefEnv(sc)
    obs, info = one.reset(seed=a.seed)
    total = 0.0
    for t in range(a.steps):
        obs, r, terminated, truncated, info = one.step(pc.plan(belief_from_observation(obs, model.s_dim)).action[0]
                                                       .numpy())
        total += r
        if terminated or truncated:
            break
    print(f"single env, trial 0: total {total:.1f} after {info['t']} steps (the vector env's row 0: "
          f"{scripted[0]:.1f}); true mass {info['true_params'][0]:.3f}, belief {info['param_mean'][0]:.3f} +- "
          f"{info['param_std'][0]:.3f}, last update_ok {info['update_ok']}")
    if a.record:
        print(f"logs: {a.record} (torchbamdp inspect {a.record})")


if __name__ == "__main__":
    main()
