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
        status: per trial ``"complete"``, or ``"failed: ..."`` where the true system returned a non-finite
            state, observation or reward (the step and the model's method named; that trial stopped there:
            its rewards from that step on are NaN and its log keeps the steps before)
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
    status: list = field(default_factory=list)

    @property
    def total_reward(self) -> Tensor:
        """(B,) sum of the true-state rewards of each trial (NaN for a failed trial)."""
        return self.rewards.sum(1)

    @property
    def failed(self) -> Tensor:
        """(B,) True for the trials that stopped on a non-finite value (``status``)."""
        return torch.tensor([not st.startswith("complete") for st in self.status] if self.status else
                            [False] * self.rewards.shape[0], dtype=torch.bool)

    def _complete_totals(self) -> Tensor:
        tot = self.total_reward
        return tot[~self.failed] if self.status and bool(self.failed.any()) else tot

    @property
    def mean_total_reward(self) -> float:
        """Mean total reward of the complete trials (NaN when every trial failed)."""
        tot = self._complete_totals()
        return float(tot.mean()) if tot.numel() else math.nan

    @property
    def sem_total_reward(self) -> float:
        """Standard error of the mean total reward of the complete trials (NaN for one trial)."""
        tot = self._complete_totals()
        n = tot.numel()
        return float(tot.std() / math.sqrt(n)) if n > 1 else math.nan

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


def _run_config(scenario: Scenario, model, planner_config: dict, filt: GaussianFilter, *, order: str, trials: int,
                steps: int, extra: dict | None = None) -> dict:
    """The run's configuration as logged (metadata ``config``) and returned in ``Trajectory.config``."""
    model_cfg = {**model.config(), "position_index": list(model.position_index),
                 "velocity_index": list(model.velocity_index)}
    return {"scenario": scenario.to_dict(), "model": model_cfg, "planner": planner_config,
            "filter": filt.config_dict(), "order": order, "trials": trials, "steps": steps, **(extra or {})}


def _run_recorder(folder: Path, model, cfg: dict, s: Tensor, b: Belief, *, trial_ids: Tensor, seed: int | None,
                  planner_seed: int | None, exclusive: bool):
    """The :class:`~torchbamdp.recording.writer.RunRecorder` of B trials starting from true states ``s`` (B, S)
    and belief ``b`` (the initial state, belief and physical parameters in metadata ``run``)."""
    from .recording.writer import RunRecorder

    return RunRecorder(folder, config=cfg, trials=s.shape[0], dt=model.dt, trial_ids=trial_ids.tolist(), seed=seed,
                       planner_seed=planner_seed, exclusive_folder=exclusive,
                       names={"state": list(model.augmented_names), "action": list(model.action_names),
                              "observation": list(model.observation_names)},
                       scene=_is_planar(model),
                       initial={"state": s, "mean": b.mean, "cov": b.cov,
                                "physical": (model.physical_params(b.mean, b.cov),
                                             model.physical_params(s, torch.zeros_like(b.cov))[0])})


def _true_noise(truth) -> tuple[Tensor, Tensor, bool]:
    """The true system's noise levels: process stds (X,) on the physical state, measurement stds (Z,), and
    whether any measurement std is > 0 (read once per run)."""
    X = truth.x_dim
    lq = torch.diagonal(truth.process_noise_cov())[:X].sqrt()
    rstd = truth.measurement_noise_std
    return lq, rstd, bool((rstd > 0).any())


def _true_step(truth, s: Tensor, u: Tensor, env: RowRNG, t: int, *, order: str,
               noise: tuple[Tensor, Tensor, bool]) -> tuple[Tensor, Tensor]:
    """One step of the true system: s' = f(s, u) + v (process noise on the physical state, tag
    (``_TAG_PROCESS``, t)), o = h(s', u) (``order="paper"``: h(s, u)) + w (tag (``_TAG_MEAS``, t)).

    Args:
        truth: the true system (``scenario.make_model(for_filter=False)``).
        s: (B, S) true states; u: (B, U) actions; env: the trials' streams (B rows); t: the step.
        noise: :func:`_true_noise` of ``truth``.

    Returns:
        s' (B, S), o (B, Z).
    """
    lq, rstd, measured = noise
    X = truth.x_dim
    if order == "paper":
        o = truth.observe(s, u)
    v = torch.zeros_like(s)
    v[:, :X] = lq * env.normal((_TAG_PROCESS, t), X, dtype=s.dtype)
    s = truth.dynamics(s, u) + v
    if order == "propagate-first":
        o = truth.observe(s, u)
    if measured:
        o = o + rstd * env.normal((_TAG_MEAS, t), truth.z_dim, dtype=s.dtype)
    return s, o


def _step_record(model, s: Tensor, b: Belief, ok: Tensor, u: Tensor, o: Tensor, reward: Tensor,
                 belief_reward: Tensor, *, plan_time_s: float, info: dict, value, planner_name: str,
                 t_step: float) -> dict:
    """The step record handed to ``on_step`` and ``RunRecorder.write_step`` (batched tensors, physical
    parameters as lists)."""
    pm_, ps_ = model.physical_params(b.mean, b.cov)
    phys = {"names": list(model.physical_param_names), "mean": pm_.tolist(), "std": ps_.tolist(),
            "true": model.physical_params(s, torch.zeros_like(b.cov))[0].tolist()}
    return {"state": s, "belief": b, "update_ok": ok, "action": u, "observation": o, "physical": phys,
            "reward": reward, "belief_reward": belief_reward, "plan_time_s": plan_time_s, "info": info,
            "value": value, "planner_name": planner_name, "step_wall_s": time.perf_counter() - t_step}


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
    if not (callable(getattr(planner, "plan", None)) and callable(getattr(planner, "config_dict", None))):
        raise ValueError(f"planner: expected a Planner (plan(belief, *, generator, row_ids) and config_dict()), "
                         f"got {type(planner).__name__}")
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
    reset = getattr(planner, "reset", None)
    if callable(reset):  # state kept between calls (PathwiseMPC's warm starts): every run starts fresh
        reset()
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
    _check_models(model, planner, b)
    if oracle_params:
        b = _oracle_belief(b.mean, b.cov, s, model.x_dim)
    X = model.x_dim
    dead, failures = None, {}  # trials stopped on a non-finite true value: (B,) mask, row -> (step, method)
    noise = _true_noise(truth)
    states, means, covs = [s], [b.mean], [b.cov]
    acts, obs, rews, brews, times, infos, update_ok = [], [], [], [], [], [], []
    cfg = _run_config(scenario, model, planner.config_dict(), ekf, order=order, trials=B, steps=T,
                      extra=extra_config)
    if oracle_params:
        cfg["oracle_params"] = True
    pname = planner_name or type(planner).__name__
    recorder = None
    if record is not False:
        from .recording.writer import default_runs_dir, run_folder_name

        if isinstance(record, bool):
            root = Path(runs_dir) if runs_dir is not None else default_runs_dir()
            folder, exclusive = root / run_folder_name(scenario.model_label, pname, seed=seed), True
        else:
            folder, exclusive = Path(record), False
        recorder = _run_recorder(folder, model, cfg, s, b, trial_ids=trial_ids, seed=seed, planner_seed=planner_seed,
                                 exclusive=exclusive)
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
            s, o = _true_step(truth, s, u, env, t, order=order, noise=noise)
            bad = ~(torch.isfinite(rews[-1]) & torch.isfinite(s).all(1) & torch.isfinite(o).all(1))
            if dead is not None or bool(bad.any()):  # stop those trials: hold them, never feed NaN on
                new = bad if dead is None else bad & ~dead
                dead = bad if dead is None else dead | bad
                for i in new.nonzero().flatten().tolist():
                    meth = "reward" if not bool(torch.isfinite(rews[-1][i])) else \
                        "dynamics" if not bool(torch.isfinite(s[i]).all()) else "observe"
                    failures[i] = (t, meth)
                    if recorder is not None:
                        recorder.fail_trial(i, _failure(truth, t, meth), failed_step=t, failed_method=meth)
                s = torch.where(dead[:, None], states[-1], s)
                o = torch.where(dead[:, None], torch.zeros_like(o), o)
                rews[-1] = torch.where(dead, torch.full_like(rews[-1], math.nan), rews[-1])
                brews[-1] = torch.where(dead, torch.full_like(brews[-1], math.nan), brews[-1])
            # a failed update (non-finite or not PSD) continues from the predicted belief, never hands the
            # planner a broken one; update_ok also flags an innovation far outside its covariance
            b_prev = b
            b, valid, nis = closed_loop_belief_step(ekf, b, u, o)
            ok = valid & (nis <= nis_max)
            if dead is not None:  # a stopped trial keeps its belief (a particle belief: its flagged update)
                ok = ok & ~dead
                if type(b) is Belief:
                    b = Belief(torch.where(dead[:, None], b_prev.mean, b.mean),
                               torch.where(dead[:, None, None], b_prev.cov, b.cov))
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
            rec = _step_record(model, s, b, ok, u, o, rews[-1], brews[-1], plan_time_s=times[-1], info=res.info,
                               value=res.value, planner_name=pname, t_step=t_step)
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
                      recorder.paths if recorder is not None else [], torch.stack(update_ok, 1),
                      [_failure(truth, *failures[i]) if i in failures else "complete" for i in range(B)])


def _failure(model, t: int, meth: str) -> str:
    return f"failed: {type(model).__name__}.{meth} returned a non-finite value at step {t}"


def _check_models(model, planner, b: Belief) -> None:
    """The run-start check (:func:`~torchbamdp.models.check.check_run_model`) of the scenario's model and the
    planner's, near the start belief b (B, S), and that the planner was built for this model."""
    from .models.base import Model
    from .models.check import check_planner_model, check_run_model

    m0, sd0 = b.mean[0], torch.diagonal(b.cov[0]).clamp_min(0).sqrt()
    check_run_model(model, mean0=m0, std0=sd0, dtype=b.mean.dtype)
    pm = getattr(planner, "model", None)
    if isinstance(pm, Model) and pm is not model:
        check_planner_model(pm, model)
        check_run_model(pm, role="planner's model", mean0=m0, std0=sd0, dtype=b.mean.dtype)
