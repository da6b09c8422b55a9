"""The closed loop of Algorithm 1: plan on the belief, act on the true system, observe, filter."""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import torch
from torch import Tensor

from .belief import Belief
from .filters.consistency import closed_loop_belief_step, initial_belief
from .filters.gaussian import GaussianFilter, nis_threshold
from .filters.particle import ParticleFilter
from .planners.base import Planner
from .random import RowRNG
from .scenarios import Scenario

__all__ = ["simulate", "Trajectory", "ORDERS"]

ORDERS = ("propagate-first", "paper")
_TAG_PROCESS, _TAG_MEAS = 21, 22


@dataclass(frozen=True)
class Trajectory:
    """B closed-loop trials of T steps.

    Attributes:
        states: Tensor        # (B, T+1, S) true augmented states (parameters constant)
        means: Tensor         # (B, T+1, S) belief means
        covs: Tensor          # (B, T+1, S, S) belief covariances
        actions: Tensor       # (B, T, U)
        observations: Tensor  # (B, T, Z)
        rewards: Tensor       # (B, T) R(x_t, u_t) on the true state
        belief_rewards: Tensor  # (B, T) R(mean_t, u_t) on the belief mean (what the planners optimise)
        plan_time_s: Tensor   # (T,) wall time of each planning call (whole batch)
        planner_info: per-step planner ``info`` dicts (length T)
        config: the settings of the run (scenario, model, planner, filter, order)
        log_paths: the MCAP files written (one per trial; empty when not recording)
        update_ok: Tensor     # (B, T) False where the filter's update gave a non-finite or non-PSD belief (the
            trial then continues from the predicted belief instead of crashing the run) or where its
            innovation was far outside its covariance (NIS above the chi-square 99.9% point; the update is
            kept)
    """

    states: Tensor
    means: Tensor
    covs: Tensor
    actions: Tensor
    observations: Tensor
    rewards: Tensor
    belief_rewards: Tensor
    plan_time_s: Tensor
    planner_info: list = field(default_factory=list)
    config: dict = field(default_factory=dict)
    log_paths: list = field(default_factory=list)
    update_ok: Tensor | None = None  # (B, T) False: update failed (predicted belief kept) or NIS outlier

    @property
    def total_reward(self) -> Tensor:
        """(B,) sum of the true-state rewards of each trial."""
        return self.rewards.sum(1)

    @property
    def mean_total_reward(self) -> float:
        return float(self.total_reward.mean())

    @property
    def sem_total_reward(self) -> float:
        """Standard error of the mean total reward (NaN for one trial)."""
        n = self.total_reward.numel()
        return float(self.total_reward.std() / math.sqrt(n)) if n > 1 else math.nan

    @property
    def ms_per_step(self) -> float:
        """Median planning time per step and trial, in milliseconds."""
        return float(self.plan_time_s.median()) * 1e3 / self.rewards.shape[0]


def _oracle_belief(mean: Tensor, cov: Tensor, s: Tensor, X: int) -> Belief:
    """The belief (mean (B, S), cov (B, S, S)) with its parameter block replaced by the true parameters
    s[:, X:] (B, P) at zero variance and zero cross-covariance: ``simulate(oracle_params=True)``."""
    mean = torch.cat([mean[:, :X], s[:, X:]], 1)
    cov = cov.clone()
    cov[:, X:, :] = 0.0
    cov[:, :, X:] = 0.0
    return Belief(mean, cov)


def _is_planar(model) -> bool:
    from .models.planar import PlanarManipulation

    return isinstance(model, PlanarManipulation)


def _check_memory(B: int, T: int, S: int) -> None:
    """A clear error, before anything is allocated or written, when the trajectory cannot fit in memory."""
    need = 8 * B * (T + 1) * (S * S + 3 * S)
    try:
        have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - not on this platform
        return
    if need > have:
        raise ValueError(f"trials x steps: {B} trials of {T} steps need about {need / 2**30:.1f} GiB for the "
                         f"trajectory, more than this machine's {have / 2**30:.1f} GiB; run fewer trials per call")


def simulate(scenario: Scenario, planner: Planner, *, trials: int | None = None, steps: int | None = None,
             generator: torch.Generator | None = None, planner_generator: torch.Generator | None = None,
             trial_ids: Tensor | None = None, order: str = "propagate-first",
             filter: GaussianFilter | ParticleFilter | None = None,
             on_step: Callable[[int, dict[str, Any]], None] | None = None, record: bool | str | Path = True,
             seed: int | None = None, planner_name: str | None = None, extra_config: dict | None = None,
             runs_dir: str | Path | None = None, oracle_params: bool = False) -> Trajectory:
    """Run Algorithm 1 for ``trials`` trials at once.

    Each step: u_t = planner(b_t); s_{t+1} = f(s_t, u_t) + v_t; o = h(s_{t+1}, u_t) (+ w_t);
    b_{t+1} = EKF.step(b_t, u_t, o), so the filter sees the measurement of the propagated state
    (``order="propagate-first"``). ``order="paper"`` follows the listing literally: o = h(s_t, u_t) is
    measured before propagating and then used to update the predicted belief, which is one step stale.

    The true parameters of each trial are drawn from the scenario's prior and held at the bounds. The
    environment (true parameters, process and measurement noise) draws from ``generator`` and the planner
    from ``planner_generator`` (default: a generator seeded from ``generator``), on per-trial streams: for
    one seed every planner meets the same true parameters and noise sequence (paired comparisons). A run
    advances ``generator``: hand each run its own (``seed=``, or a freshly seeded generator) to pair them; one
    generator object passed to two runs gives the second run other draws.
    ``seed`` seeds every generator not given (``generator = Generator().manual_seed(seed)``; default seed 0;
    with a ``generator`` it must equal ``generator.initial_seed()``, else ValueError),
    and the logs record the seeds used: ``seed`` (None when a ``generator`` was passed without one) and
    ``planner_seed``.

    Args:
        scenario: the experiment (:class:`~torchbamdp.Scenario`).
        planner: anything satisfying :class:`~torchbamdp.planners.Planner`, built on ``scenario.make_model()``.
        trials, steps: B and T (default: the scenario's).
        generator, planner_generator: randomness sources.
        trial_ids: (B,) ids of the trials' random streams (default ``arange(B)``): trial j run alone with
            ``trial_ids=[j]`` equals trial j of a batch.
        order: ``"propagate-first"`` or ``"paper"``.
        filter: the filter of the closed loop (default ``scenario.make_filter(scenario.make_model())``, the
            scenario's ``filter``). A planner with a belief MDP (``planner.mdp.filter``) must use the same
            filter class and config (build it with ``make_planner(..., filter=scenario.make_filter(model))``),
            else ValueError: one filter for every belief update of the run. A
            :class:`~torchbamdp.filters.ParticleFilter` runs the closed loop on a
            :class:`~torchbamdp.filters.ParticleBelief` (K draws of the prior of the true state per trial, its
            streams the environment's ``child((23,))``); planners read its weighted mean and covariance, and a
            belief MDP's G must filter with the PF's Gaussian ``planning_filter`` (``make_planner`` hands it
            over). ``oracle_params`` needs a Gaussian filter.
        on_step: called as ``on_step(t, record)`` after each step (progress bars, logging); ``record`` holds
            the step's tensors.
        record: MCAP recording (:mod:`torchbamdp.recording`), on by default: ``True`` writes a new folder
            under :func:`~torchbamdp.recording.default_runs_dir` (``$TORCHBAMDP_RUNS_DIR`` or ``./runs``),
            a path writes into that folder, ``False`` records nothing. One file per trial, flushed every
            step; an exception or Ctrl-C marks the files ``interrupted`` and is re-raised.
        seed: seeds ``generator`` when it is not given (default 0); written into the logs.
        planner_name: a label for the planner in logs and folder names (default: its class name).
        extra_config: more entries for the run's configuration (a sweep's name, swept variable and value).
        runs_dir: where ``record=True`` creates the run's new folder (default
            :func:`~torchbamdp.recording.default_runs_dir`).
        oracle_params: the oracle bound. True: the belief's parameter block is the trial's true parameters
            with zero variance (and zero cross-covariance with the state) at t = 0 and after every filter
            step, so the planner acts knowing the parameters while the physical state is estimated as usual.
            Oracle minus learning, on paired trials, is the value of perfect information (VPI) about the
            parameters for that planner: the ceiling on what planning to learn can add. Recorded in the
            run's configuration (``oracle_params``).
    """
    from .models.base import Model

    if isinstance(scenario, Model):
        raise ValueError("scenario: expected a torchbamdp.Scenario, got a Model; wrap it with its prior and "
                         "initial state: Scenario(model=your_model, x0=(...), param_mean=(...), param_std=(...))")
    if not isinstance(scenario, Scenario):
        raise ValueError(f"scenario: expected a torchbamdp.Scenario, got {type(scenario).__name__}")
    if order not in ORDERS:
        raise ValueError(f"order: expected one of {ORDERS}, got {order!r}")
    B = scenario.trials if trials is None else trials
    T = scenario.steps if steps is None else steps
    for name, v in (("trials", B), ("steps", T)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name}: expected an integer >= 1, got {v!r}")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63):
        raise ValueError(f"seed: expected an integer in [0, 2**63 - 1], got {seed!r}")
    _check_memory(B, T, scenario.reference_model().s_dim)
    trial_ids = torch.arange(B) if trial_ids is None else torch.as_tensor(trial_ids, dtype=torch.int64)
    if trial_ids.shape != (B,):
        raise ValueError(f"trial_ids: expected shape ({B},), got {tuple(trial_ids.shape)}")
    model = scenario.make_model()
    if generator is not None and seed is not None and generator.initial_seed() != seed:
        raise ValueError(f"seed: {seed} would be written into the logs, but the run draws from the given "
                         f"generator (seeded {generator.initial_seed()}); pass one of seed= and generator=")
    if generator is None:
        seed = 0 if seed is None else seed
        generator = torch.Generator().manual_seed(seed)
    truth = scenario.make_model(for_filter=False)
    ekf = filter if filter is not None else scenario.make_filter(model)
    inner = getattr(getattr(planner, "mdp", None), "filter", None)
    plan_filter = ekf.gaussian if isinstance(ekf, ParticleFilter) else ekf
    if inner is not None and inner.config_dict() != plan_filter.config_dict():
        raise ValueError(f"planner: its belief MDP filters with {inner.config_dict()}, the closed loop with "
                         f"{plan_filter.config_dict()}; build the planner with the run's filter "
                         f"(make_planner(..., filter=scenario.make_filter(model)))")
    nis_max = nis_threshold(model.z_dim)
    env = RowRNG.from_generator(generator, B, row_ids=trial_ids)
    planner_seed = None
    if planner_generator is None:
        planner_seed = int(torch.randint(0, 2**62, (1,), generator=generator))
        planner_generator = torch.Generator().manual_seed(planner_seed)
    if not isinstance(oracle_params, bool):
        raise ValueError(f"oracle_params: expected True or False, got {oracle_params!r}")
    if oracle_params and isinstance(ekf, ParticleFilter):
        raise ValueError("oracle_params: needs a Gaussian filter (the oracle replaces the belief's parameter "
                         "block by the truth at zero variance), got the particle filter")
    s = scenario.sample_true_state(B, generator=env, model=model)
    b = initial_belief(scenario, ekf, B, env)
    if oracle_params:
        b = _oracle_belief(b.mean, b.cov, s, model.x_dim)
    X = model.x_dim
    lq = torch.diagonal(truth.process_noise_cov())[:X].sqrt()
    rstd = truth.measurement_noise_std
    states, means, covs = [s], [b.mean], [b.cov]
    acts, obs, rews, brews, times, infos, update_ok = [], [], [], [], [], [], []
    model_cfg = {**model.config(), "position_index": list(model.position_index),
                 "velocity_index": list(model.velocity_index)}
    cfg = {"scenario": scenario.to_dict(), "model": model_cfg, "planner": planner.config_dict(),
           "filter": ekf.config_dict(), "order": order, "trials": B, "steps": T, **(extra_config or {})}
    if oracle_params:
        cfg["oracle_params"] = True
    pname = planner_name or type(planner).__name__
    recorder = None
    if record is not False:
        from .recording.writer import RunRecorder, default_runs_dir, run_folder_name

        if isinstance(record, bool):
            root = Path(runs_dir) if runs_dir is not None else default_runs_dir()
            folder, exclusive = root / run_folder_name(scenario.model_label, pname, seed=seed), True
        else:
            folder, exclusive = Path(record), False
        recorder = RunRecorder(folder, config=cfg, trials=B, dt=model.dt, trial_ids=trial_ids.tolist(), seed=seed,
                               planner_seed=planner_seed, exclusive_folder=exclusive,
                               names={"state": list(model.augmented_names), "action": list(model.action_names),
                                      "observation": list(model.observation_names)},
                               scene=_is_planar(model),
                               initial={"state": s, "mean": b.mean, "cov": b.cov,
                                        "physical": (model.physical_params(b.mean, b.cov),
                                                     model.physical_params(s, torch.zeros_like(b.cov))[0])})
    try:
        for t in range(T):
            t_step = time.perf_counter()
            res = planner.plan(b, generator=planner_generator, row_ids=trial_ids)
            times.append(time.perf_counter() - t_step)
            u = res.action
            if u.shape != (B, model.u_dim) or not bool(torch.isfinite(u).all()):
                raise ValueError(f"planner returned action of shape {tuple(u.shape)} (expected "
                                 f"({B}, {model.u_dim}), finite)")
            rews.append(truth.reward(s, u))
            brews.append(model.reward(b.mean, u))
            if order == "paper":
                o = truth.observe(s, u)
            noise = torch.zeros_like(s)
            noise[:, :X] = lq * env.normal((_TAG_PROCESS, t), X, dtype=s.dtype)
            s = truth.dynamics(s, u) + noise
            if order == "propagate-first":
                o = truth.observe(s, u)
            if bool((rstd > 0).any()):
                o = o + rstd * env.normal((_TAG_MEAS, t), model.z_dim, dtype=s.dtype)
            # a failed update (non-finite or not PSD) continues from the predicted belief, never hands the
            # planner a broken one; update_ok also flags an innovation far outside its covariance
            b, valid, nis = closed_loop_belief_step(ekf, b, u, o)
            ok = valid & (nis <= nis_max)
            if oracle_params:
                b = _oracle_belief(b.mean, b.cov, s, X)
            update_ok.append(ok)
            states.append(s)
            means.append(b.mean)
            covs.append(b.cov)
            acts.append(u)
            obs.append(o)
            infos.append(res.info)
            if recorder is None and on_step is None:
                continue  # nobody reads the step record: do not build it
            pm_, ps_ = model.physical_params(b.mean, b.cov)
            phys = {"names": list(model.physical_param_names), "mean": pm_.tolist(), "std": ps_.tolist(),
                    "true": model.physical_params(s, torch.zeros_like(b.cov))[0].tolist()}
            rec = {"state": s, "belief": b, "update_ok": ok, "action": u, "observation": o, "physical": phys,
                   "reward": rews[-1],
                   "belief_reward": brews[-1], "plan_time_s": times[-1], "info": res.info, "value": res.value,
                   "planner_name": pname, "step_wall_s": time.perf_counter() - t_step}
            if recorder is not None:
                recorder.write_step(t, rec)
            if on_step is not None:
                on_step(t, rec)
    except BaseException as e:
        if recorder is not None:
            try:
                recorder.close("interrupted" if isinstance(e, KeyboardInterrupt) else f"error: {type(e).__name__}")
            except OSError:  # e.g. the disk that failed the step cannot take the summary either: the original
                pass         # error says more, and every flushed step stays readable (read_run, recover)
        raise
    if recorder is not None:
        recorder.close("complete")
    return Trajectory(torch.stack(states, 1), torch.stack(means, 1), torch.stack(covs, 1), torch.stack(acts, 1),
                      torch.stack(obs, 1), torch.stack(rews, 1), torch.stack(brews, 1),
                      torch.tensor(times, dtype=torch.float64), infos, cfg,
                      recorder.paths if recorder is not None else [], torch.stack(update_ok, 1))
