"""Gymnasium environments of the closed loop: the agent sees the belief and acts on the true system."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ..filters.gaussian import GaussianFilter
from ..scenarios import Scenario
from ._loop import ClosedLoop, EnvConfig

__all__ = ["BeliefEnv", "BeliefVectorEnv"]


def _config(config: EnvConfig | None, fields: dict) -> EnvConfig:
    if config is not None and not isinstance(config, EnvConfig):
        raise ValueError(f"config: expected a torchbamdp.envs.EnvConfig or None, got {type(config).__name__}")
    cfg = config or EnvConfig()
    return cfg.replace(**fields) if fields else cfg


def _spaces(loop: ClosedLoop) -> tuple[spaces.Box, spaces.Box]:
    m = loop.model
    S = m.s_dim
    obs = spaces.Box(-np.inf, np.inf, (S + S * (S + 1) // 2,), np.float64)
    hi = np.ones(m.u_dim) if loop.config.normalized_actions else loop.u_max.numpy().copy()
    return obs, spaces.Box(-hi, hi, dtype=np.float64)


def _seed(seed, expected: str) -> int | None:
    if isinstance(seed, np.integer):
        seed = int(seed)
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63):
        raise ValueError(f"seed: expected {expected}, got {seed!r}")
    return seed


def _check_options(options: dict | None) -> None:
    if options:
        raise ValueError(f"options: expected None or an empty dict (the environments take no reset options), got "
                         f"{sorted(options)}")


class _OnLoop:
    """What both envs read from their :class:`ClosedLoop` ``self.loop``."""

    loop: ClosedLoop

    @property
    def scenario(self) -> Scenario:
        return self.loop.scenario

    @property
    def model(self):
        """The filter's model (names, dimensions, ``s_dim`` for ``belief_from_observation``)."""
        return self.loop.model


class BeliefEnv(_OnLoop, gym.Env):
    """One closed-loop trial of ``scenario`` as a Gymnasium environment: the observation is the belief,
    the action goes to the true system.

    Each :meth:`step` does what :func:`~torchbamdp.simulate` does after its planner: the reward R(s_t, u_t)
    on the true state, the true system's step with its process and measurement noise, the scenario's filter
    (``Scenario.make_filter``) with the closed loop's fallback (``closed_loop_filter_step``). Episodes last
    ``steps`` (default ``scenario.steps``) and end truncated (``terminated`` is always False).

    Observation: float64 (S + S (S + 1) / 2,): the belief mean (S,) then the covariance's upper triangle row by
    row (:func:`~torchbamdp.envs.belief_observation`; :func:`~torchbamdp.envs.belief_from_observation`
    rebuilds the :class:`~torchbamdp.Belief`), in the filter's coordinates (1/m under
    ``param_form="inverse"``). float64 throughout (Stable-Baselines3 casts observations to its own dtype).
    Action: float64 Box [-u_max, u_max] (or [-1, 1] with ``normalized_actions``); actions outside it are
    clipped, non-finite ones raise ValueError.

    Randomness: ``reset(seed=S)`` starts episode 0 of seed S; each ``reset()`` without a seed starts the
    next episode (k = 1, 2, ...). Episode k is trial ``first_trial`` of
    ``simulate(scenario, seed=episode_seed(S, k))``: the same true parameters and noise, so a policy that
    replays simulate's actions gets simulate's rewards and beliefs. Without any seed the first reset draws
    one nondeterministically.

    ``info`` (numpy / Python values): ``true_params`` (P,) the true physical parameters, ``param_mean`` /
    ``param_std`` (P,) the belief's (physical), ``true_state`` (S,), ``update_ok`` (the filter's update was
    kept and its NIS below the 99.9% point; True at reset), ``t``, ``trial``, ``episode_seed``; after a step
    also ``belief_reward`` R(mean_t, u_t).

    Args:
        scenario: a :class:`~torchbamdp.Scenario` or a model name (its default scenario).
        config: :class:`~torchbamdp.envs.EnvConfig`; keyword ``fields`` override its fields (``steps``,
            ``order``, ``first_trial``, ``normalized_actions``, ``record``, ``policy_name``).
        filter: the closed loop's filter (default the scenario's).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, scenario: Scenario | str = "double-integrator", *, config: EnvConfig | None = None,
                 filter: GaussianFilter | None = None, **fields) -> None:
        self.loop = ClosedLoop(scenario, 1, config=_config(config, fields), filter=filter)
        self.observation_space, self.action_space = _spaces(self.loop)

    def _info(self) -> dict:
        d = self.loop.info()
        return {"true_params": d["true_params"][0].numpy().copy(), "param_mean": d["param_mean"][0].numpy(),
                "param_std": d["param_std"][0].numpy(), "true_state": d["true_state"][0].numpy().copy(),
                "t": d["t"], "trial": int(d["trial"][0]), "episode_seed": d["episode_seed"]}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        seed = _seed(seed, "an integer in [0, 2**63 - 1] or None")
        super().reset(seed=seed)
        _check_options(options)
        self.loop.reset(seed)
        return self.loop.observation()[0].numpy(), {**self._info(), "update_ok": True}

    def step(self, action):
        out = self.loop.step(self.loop.action_tensor(action))
        info = {**self._info(), "update_ok": bool(out["update_ok"][0]),
                "belief_reward": float(out["belief_reward"][0])}
        return self.loop.observation()[0].numpy(), float(out["reward"][0]), False, bool(out["truncated"]), info

    def close(self) -> None:
        self.loop.close_log()
        super().close()


class BeliefVectorEnv(_OnLoop, VectorEnv):
    """``num_envs`` closed-loop trials of ``scenario`` stepped together: one batched filter call per step.

    Row i is :class:`BeliefEnv` with ``first_trial + i`` (the same draws and, to rounding, the same beliefs:
    the filters' few-row and batched paths agree to ~1e-15), so row i's episodes do not depend on
    ``num_envs``. Observations (B, S + S (S + 1) / 2), actions (B, U), rewards, ``terminated`` (always False)
    and ``truncated`` (B,).

    Autoreset (``metadata["autoreset_mode"]``: Gymnasium's ``NEXT_STEP``): every episode lasts ``steps``, so all
    rows truncate at the same step; the step after that ignores its actions, starts every row's next episode
    (as ``reset()`` without a seed) and returns its first observations with reward 0 and
    terminated = truncated = False. ``reset(seed=S)`` takes one integer seed for all rows (row i = trial
    ``first_trial + i`` of ``simulate(seed=episode_seed(S, k))``), not a list.

    ``info``: the keys of :class:`BeliefEnv`'s, each an array over rows with its Gymnasium ``_key`` mask (all
    True): ``true_params``, ``param_mean``, ``param_std`` (B, P), ``true_state`` (B, S), ``update_ok``,
    ``trial`` (B,), ``t``, ``episode_seed`` (B,) (the same in every row); after a step ``belief_reward`` (B,).

    Args:
        scenario: a :class:`~torchbamdp.Scenario` or a model name.
        num_envs: B >= 1.
        config, filter, fields: as :class:`BeliefEnv`.
    """

    metadata: dict[str, Any] = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, scenario: Scenario | str = "double-integrator", num_envs: int = 1, *,
                 config: EnvConfig | None = None, filter: GaussianFilter | None = None, **fields) -> None:
        self.loop = ClosedLoop(scenario, num_envs, config=_config(config, fields), filter=filter)
        self.num_envs = num_envs
        self.single_observation_space, self.single_action_space = _spaces(self.loop)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._autoreset = False

    def _info(self, ok) -> dict:
        d = self.loop.info()
        B = self.num_envs
        info = {"true_params": d["true_params"].numpy().copy(), "param_mean": d["param_mean"].numpy(),
                "param_std": d["param_std"].numpy(), "true_state": d["true_state"].numpy().copy(),
                "update_ok": np.broadcast_to(np.asarray(ok, dtype=bool), (B,)).copy(),
                "trial": d["trial"].numpy().copy(), "t": np.full(B, d["t"], dtype=np.int64),
                "episode_seed": np.full(B, d["episode_seed"], dtype=np.int64)}
        return info

    @staticmethod
    def _masked(info: dict) -> dict:
        B = len(info["trial"])
        return {**info, **{f"_{k}": np.ones(B, dtype=bool) for k in info}}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        seed = _seed(seed, "one integer for all rows or None")
        super().reset(seed=seed)
        _check_options(options)
        self.loop.reset(seed)
        self._autoreset = False
        return self.loop.observation().numpy(), self._masked(self._info(True))

    def step(self, actions):
        B = self.num_envs
        if self._autoreset:  # NEXT_STEP: the actions of the step after the episodes' end are ignored
            self.loop.reset(None)
            self._autoreset = False
            zeros = np.zeros(B, dtype=bool)
            return (self.loop.observation().numpy(), np.zeros(B), zeros, zeros.copy(),
                    self._masked(self._info(True)))
        out = self.loop.step(self.loop.action_tensor(actions))
        self._autoreset = bool(out["truncated"])
        info = {**self._info(out["update_ok"].numpy()), "belief_reward": out["belief_reward"].numpy().copy()}
        return (self.loop.observation().numpy(), out["reward"].numpy().copy(), np.zeros(B, dtype=bool),
                np.full(B, self._autoreset), self._masked(info))

    def close_extras(self, **kwargs) -> None:
        self.loop.close_log()
