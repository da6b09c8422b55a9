"""The closed loop of :func:`~torchbamdp.simulate` without its planner: B trials stepped together by actions
from outside (torch only; the Gymnasium classes in :mod:`torchbamdp.envs.belief_env` wrap it)."""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from torch import Tensor

from ..belief import Belief
from ..filters.consistency import closed_loop_filter_step
from ..filters.gaussian import GaussianFilter, nis_threshold
from ..random import RowRNG, _tag_key
from ..scenarios import Scenario
from ..simulation import ORDERS, _run_config, _run_recorder, _step_record, _true_noise, _true_step

__all__ = ["EnvConfig", "ClosedLoop", "episode_seed", "belief_observation", "belief_from_observation"]

_SEED_MAX = 2**63 - 1
_TAG_EPISODE = 31  # the key of episode k > 0's seed (episode_seed)


def episode_seed(seed: int, episode: int) -> int:
    """The ``simulate`` seed of the ``episode``-th episode (0, 1, ...) after ``reset(seed=seed)``: ``seed``
    itself for episode 0, then a hash of (seed, episode) in [0, 2**63 - 1] (RowRNG's tag hash).

    Row i's episode k is trial ``first_trial + i`` of ``simulate(scenario, seed=episode_seed(seed, k))``:
    the same true parameters, process noise and measurement noise, whatever the number of rows.
    """
    for name, v in (("seed", seed), ("episode", episode)):
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= _SEED_MAX:
            raise ValueError(f"{name}: expected an integer in [0, 2**63 - 1], got {v!r}")
    return seed if episode == 0 else _tag_key((_TAG_EPISODE, episode), seed) & _SEED_MAX


def belief_observation(mean: Tensor, cov: Tensor) -> Tensor:
    """The environments' observation of beliefs: (B, S + S (S + 1) / 2), the mean (B, S) then the covariance's
    upper triangle (B, S, S) row by row (``torch.triu_indices`` order: (0,0), (0,1), ..., (0,S-1), (1,1),
    ...). :func:`belief_from_observation` inverts it."""
    iu = _triu(mean.shape[-1], mean.device)
    return torch.cat([mean, cov[:, iu[0], iu[1]]], 1)


@functools.lru_cache(maxsize=16)
def _triu(S: int, device: torch.device) -> Tensor:
    """(2, S (S + 1) / 2) the upper triangle's row and column indices (built once per S and device)."""
    return torch.triu_indices(S, S, device=device)


def belief_from_observation(obs, s_dim: int) -> Belief:
    """The :class:`~torchbamdp.Belief` (B rows, float64) of observations ``obs`` (B, S + S (S + 1) / 2) or one
    observation (S + S (S + 1) / 2,) (a batch of one), for belief policies and planners acting on an
    environment's observations; ``s_dim`` is S (``model.s_dim``)."""
    o = torch.as_tensor(obs, dtype=torch.float64)
    o = o.unsqueeze(0) if o.ndim == 1 else o
    S = int(s_dim)
    n = S + S * (S + 1) // 2
    if o.ndim != 2 or o.shape[1] != n:
        raise ValueError(f"obs: expected shape (B, {n}) or ({n},) for S = {S}, got {tuple(o.shape)}")
    iu = _triu(S, torch.device("cpu"))
    cov = torch.zeros(o.shape[0], S, S, dtype=o.dtype)
    cov[:, iu[0], iu[1]] = o[:, S:]
    cov[:, iu[1], iu[0]] = o[:, S:]
    return Belief(o[:, :S].clone(), cov)


@dataclass(frozen=True)
class EnvConfig:
    """Settings of :class:`~torchbamdp.envs.BeliefEnv` and :class:`~torchbamdp.envs.BeliefVectorEnv`.

    Attributes:
        steps: episode length T (None: the scenario's ``steps``); episodes are truncated there (the model
            has no terminal states, so ``terminated`` is always False).
        order: the closed loop's measurement order, as :func:`~torchbamdp.simulate`'s ``order``
            (``"propagate-first"``, default, or ``"paper"``).
        first_trial: row i replays trial ``first_trial + i`` of ``simulate`` (its random streams); default 0.
        normalized_actions: False (default): the action space is the model's box [-u_max, u_max]; True:
            [-1, 1] per action, scaled by u_max before it is applied (what most RL libraries expect).
        record: None (default): no logs; a folder: each episode (all rows) is written as one run folder
            under it, named as ``simulate``'s (``<time>_<model>_<policy_name>_seed<S>_<tag>``, seed the
            episode's :func:`episode_seed`), one MCAP file per row (``trial_NNN.mcap``, NNN the trial id),
            readable by ``read_run`` / ``load_runs`` / ``torchbamdp inspect``.
        policy_name: the planner label of the logs (default ``"gym"``).
    """

    steps: int | None = None
    order: str = "propagate-first"
    first_trial: int = 0
    normalized_actions: bool = False
    record: str | Path | None = None
    policy_name: str = "gym"

    def __post_init__(self) -> None:
        if self.steps is not None and (isinstance(self.steps, bool) or not isinstance(self.steps, int)
                                       or self.steps < 1):
            raise ValueError(f"steps: expected an integer >= 1 or None, got {self.steps!r}")
        if self.order not in ORDERS:
            raise ValueError(f"order: expected one of {ORDERS}, got {self.order!r}")
        ft = self.first_trial
        if isinstance(ft, bool) or not isinstance(ft, int) or not 0 <= ft < 2**62:
            raise ValueError(f"first_trial: expected an integer in [0, 2**62), got {ft!r}")
        if not isinstance(self.normalized_actions, bool):
            raise ValueError(f"normalized_actions: expected True or False, got {self.normalized_actions!r}")
        if self.record is not None and not isinstance(self.record, (str, Path)):
            raise ValueError(f"record: expected a folder (str or Path) or None, got {type(self.record).__name__}")
        if not isinstance(self.policy_name, str) or not self.policy_name:
            raise ValueError(f"policy_name: expected a non-empty string, got {self.policy_name!r}")

    def replace(self, **changes) -> "EnvConfig":
        return replace(self, **changes)


def _scenario(scenario) -> Scenario:
    from ..scenarios import default_scenario

    if isinstance(scenario, str):
        return default_scenario(scenario)
    if not isinstance(scenario, Scenario):
        raise ValueError(f"scenario: expected a torchbamdp.Scenario or a model name, got {type(scenario).__name__}")
    return scenario


class ClosedLoop:
    """B closed-loop trials of one scenario, stepped by given actions: what ``simulate`` does each step after
    planning (true system, observation, the scenario's filter with its fallback, reward on the true state).

    Args:
        scenario: the experiment (a :class:`~torchbamdp.Scenario` or a model name for its default scenario).
        batch: B, the rows.
        config: :class:`EnvConfig`.
        filter: the filter (default ``scenario.make_filter(scenario.make_model())``).
    """

    def __init__(self, scenario: Scenario | str, batch: int, *, config: EnvConfig,
                 filter: GaussianFilter | None = None) -> None:
        self.scenario = sc = _scenario(scenario)
        if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
            raise ValueError(f"num_envs: expected an integer >= 1, got {batch!r}")
        self.config = config
        self.B = batch
        self.T = sc.steps if config.steps is None else config.steps
        self.model = sc.make_model()
        self.truth = sc.make_model(for_filter=False)
        self.filter = filter if filter is not None else sc.make_filter(self.model)
        if not isinstance(self.filter, GaussianFilter):
            raise ValueError(f"filter: expected a torchbamdp filter (EKF, IteratedEKF, UKF), got "
                             f"{type(self.filter).__name__}")
        self.noise = _true_noise(self.truth)
        self.nis_max = nis_threshold(self.model.z_dim)
        self.trial_ids = torch.arange(batch, dtype=torch.int64) + config.first_trial  # (B,)
        self.u_max = self.model.u_max.detach().clone()  # (U,)
        self.seed: int | None = None
        self.episode = -1
        self.t = 0
        self.s: Tensor | None = None  # (B, S) true states
        self.belief: Belief | None = None
        self._b0 = sc.initial_belief(batch)  # b_0 of every episode (computed once: inverse forms integrate)
        self._rng: RowRNG | None = None
        self._recorder = None
        self._last = time.perf_counter()

    # ----- episodes ----------------------------------------------------------------------------------------
    def reset(self, seed: int | None) -> None:
        """Start the next episode of every row: with ``seed``, episode 0 of that seed; without, the next
        episode of the current seed (a nondeterministic seed if none was ever given)."""
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= _SEED_MAX:
                raise ValueError(f"seed: expected an integer in [0, 2**63 - 1] or None, got {seed!r}")
            self.seed, self.episode = seed, 0
        elif self.seed is None:
            self.seed, self.episode = torch.Generator().seed() & _SEED_MAX, 0
        else:
            self.episode += 1
        self.close_log()
        es = episode_seed(self.seed, self.episode)
        gen = torch.Generator().manual_seed(es)
        self._rng = RowRNG.from_generator(gen, self.B, row_ids=self.trial_ids)  # simulate's draw order
        self.s = self.scenario.sample_true_state(self.B, generator=self._rng, model=self.model)
        self.belief = self._b0
        self._true_params = self.model.physical_params(self.s, torch.zeros_like(self._b0.cov))[0]  # constant
        self.t = 0
        if self.config.record is not None:
            self._open_log(es)
        self._last = time.perf_counter()

    def _open_log(self, es: int) -> None:
        from ..recording.writer import run_folder_name

        c = self.config
        cfg = _run_config(self.scenario, self.model, {"class": c.policy_name, "source": "torchbamdp.envs"},
                          self.filter, order=c.order, trials=self.B, steps=self.T,
                          extra={"env": {"episode": self.episode, "reset_seed": self.seed, "episode_seed": es}})
        folder = Path(c.record) / run_folder_name(self.scenario.model_label, c.policy_name, seed=es)
        self._recorder = _run_recorder(folder, self.model, cfg, self.s, self.belief, trial_ids=self.trial_ids,
                                       seed=es, planner_seed=None, exclusive=True)

    def close_log(self) -> None:
        """Close the episode's files: ``complete`` after T steps, else ``interrupted`` (reset or closed early)."""
        if self._recorder is not None:
            rec, self._recorder = self._recorder, None
            rec.close("complete" if self.t >= self.T else "interrupted")

    @property
    def log_folder(self) -> Path | None:
        """The current episode's run folder (None when not recording)."""
        return self._recorder.folder if self._recorder is not None else None

    # ----- steps -------------------------------------------------------------------------------------------
    def action_tensor(self, action) -> Tensor:
        """(B, U) float64 actions from ``action`` ((B, U), or (U,) when B = 1): finite, clipped to the box
        (scaled by u_max first with ``normalized_actions``)."""
        U = self.model.u_dim
        u = torch.as_tensor(action, dtype=torch.float64)
        if u.shape == (U,) and self.B == 1:
            u = u.unsqueeze(0)
        if u.shape != (self.B, U):
            raise ValueError(f"action: expected shape ({self.B}, {U})" + (f" or ({U},)" if self.B == 1 else "")
                             + f", got {tuple(u.shape)}")
        if not bool(torch.isfinite(u).all()):
            raise ValueError(f"action: expected finite numbers, got {u.tolist()}")
        if self.config.normalized_actions:
            u = u.clamp(-1.0, 1.0) * self.u_max
        return torch.maximum(torch.minimum(u, self.u_max), -self.u_max)

    def step(self, u: Tensor) -> dict:
        """Apply actions u (B, U) (already :meth:`action_tensor`) to every row.

        Returns:
            dict of tensors: ``reward`` (B,) R(s_t, u_t) on the true state, ``belief_reward`` (B,) R(mean_t,
            u_t), ``update_ok`` (B,) as ``Trajectory.update_ok``; ``truncated``: whether t reached T.
        """
        if self.s is None:
            raise RuntimeError("step before reset: call reset() first")
        if self.t >= self.T:
            raise RuntimeError(f"step after the episode's end (t = {self.t} = steps): call reset()")
        t_step = time.perf_counter()
        agent_s = t_step - self._last
        s, b = self.s, self.belief
        with torch.no_grad():
            r = self.truth.reward(s, u)
            br = self.model.reward(b.mean, u)
            s, o = _true_step(self.truth, s, u, self._rng, self.t, order=self.config.order, noise=self.noise)
            nm, nc, valid, nis = closed_loop_filter_step(self.filter, b.mean, b.cov, u, o)
            ok = valid & (nis <= self.nis_max)
        self.s, self.belief = s, Belief(nm, nc)
        if self._recorder is not None:
            rec = _step_record(self.model, s, self.belief, ok, u, o, r, br, plan_time_s=agent_s, info={},
                               value=None, planner_name=self.config.policy_name, t_step=t_step)
            self._recorder.write_step(self.t, rec)
        self.t += 1
        if self.t >= self.T:
            self.close_log()
        self._last = time.perf_counter()
        return {"reward": r, "belief_reward": br, "update_ok": ok, "observation": o, "truncated": self.t >= self.T}

    def observation(self) -> Tensor:
        """(B, S + S (S + 1) / 2) :func:`belief_observation` of the current belief."""
        return belief_observation(self.belief.mean, self.belief.cov)

    def info(self) -> dict:
        """Per-row tensors: ``true_params`` (B, P) the physical parameters of the true system, ``param_mean`` /
        ``param_std`` (B, P) the belief's (``Model.physical_params``), ``true_state`` (B, S), the step
        ``t``, ``trial`` ids (B,) and the ``episode_seed``."""
        m, b = self.model, self.belief
        pm, ps = m.physical_params(b.mean, b.cov)
        return {"true_params": self._true_params, "param_mean": pm, "param_std": ps, "true_state": self.s,
                "trial": self.trial_ids, "episode_seed": episode_seed(self.seed, self.episode), "t": self.t}
