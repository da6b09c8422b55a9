"""PPO (Stable-Baselines3) on the belief MDP through ``BeliefEnv``: a check that the environment trains, not a
tuned result. Stable-Baselines3 is not a torchbamdp dependency: ``pip install stable-baselines3`` first.

    python scripts/gym_ppo.py [--timesteps 50000] [--episodes 16] [--seed 0]

Training: 4 ``BeliefEnv`` copies (trials 1000-1003 onwards, so no training episode is an evaluation one) in
SB3's ``DummyVecEnv`` with ``VecNormalize`` (observations and rewards), actions normalised to [-1, 1],
``PPO("MlpPolicy", n_steps=256, batch_size=64)``. Evaluation: the deterministic policy on ``--episodes`` rows
of ``BeliefVectorEnv`` at ``--seed``, the same trials as ``simulate(seed=seed)`` and ``scripts/gym_example.py``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np
import torch

import torchbamdp as tb
from torchbamdp.envs import BeliefEnv, BeliefVectorEnv


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--timesteps", type=int, default=50_000)
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    try:
        from stable_baselines3 import PPO
        from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
    except ImportError:
        print("gym_ppo.py: needs stable-baselines3 (pip install stable-baselines3); not a torchbamdp dependency",
              file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    sc = tb.default_scenario()
    train = VecNormalize(DummyVecEnv([lambda i=i: BeliefEnv(sc, normalized_actions=True, first_trial=1000 + i)
                                      for i in range(4)]), norm_obs=True, norm_reward=True, gamma=0.99)
    model = PPO("MlpPolicy", train, seed=a.seed, verbose=0, n_steps=256, batch_size=64, device="cpu")
    t0 = time.perf_counter()
    model.learn(total_timesteps=a.timesteps)
    train_s = time.perf_counter() - t0
    train.training = False
    ev = BeliefVectorEnv(sc, num_envs=a.episodes, normalized_actions=True)
    obs, _ = ev.reset(seed=a.seed)
    total = np.zeros(a.episodes)
    for _ in range(sc.steps):
        act, _ = model.predict(train.normalize_obs(obs), deterministic=True)
        obs, r, _, _, _ = ev.step(act)
        total += r
    se = total.std(ddof=1) / math.sqrt(a.episodes) if a.episodes > 1 else math.nan
    print(f"PPO {a.timesteps} steps ({train_s:.0f} s): {a.episodes} episodes at seed {a.seed}: total reward "
          f"{total.mean():.1f} +- {se:.1f} (SE)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
