"""Gymnasium environments over the belief MDP's closed loop (optional extra ``[gym]``).

* :class:`BeliefEnv` - one trial: observation the belief (mean, covariance upper triangle), action to the true
  system, reward on the true state, the scenario's filter; episodes truncated at ``steps``.
* :class:`BeliefVectorEnv` - B trials stepped together (one batched filter call), Gymnasium's vector API with
  next-step autoreset.
* :class:`EnvConfig` - their settings; :func:`episode_seed` - the ``simulate`` seed of an episode;
  :func:`belief_observation` / :func:`belief_from_observation` - the observation layout and its inverse.

Registered with Gymnasium as ``"torchbamdp/Belief-v0"`` (``gym.make`` and ``gym.make_vec``). This package
imports gymnasium; ``import torchbamdp`` does not.
"""

from __future__ import annotations

try:
    import gymnasium as _gym
except ImportError as e:  # pragma: no cover - exercised without the extra
    raise ImportError("torchbamdp.envs needs gymnasium (the optional extra): pip install 'torchbamdp[gym]'") from e

from ._loop import ClosedLoop, EnvConfig, belief_from_observation, belief_observation, episode_seed
from .belief_env import BeliefEnv, BeliefVectorEnv

__all__ = ["BeliefEnv", "BeliefVectorEnv", "EnvConfig", "ClosedLoop", "episode_seed", "belief_observation",
           "belief_from_observation", "ENV_ID"]

ENV_ID = "torchbamdp/Belief-v0"

if ENV_ID not in _gym.registry:
    _gym.register(id=ENV_ID, entry_point="torchbamdp.envs.belief_env:BeliefEnv",
                  vector_entry_point="torchbamdp.envs.belief_env:BeliefVectorEnv")
