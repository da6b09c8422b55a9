"""Logged runs as tuning data: start beliefs for ``tune`` and replayable trajectories for ``fit_noise``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np
import torch
from torch import Tensor

from ..belief import Belief
from ..shapes import valid_gaussian_rows

__all__ = ["beliefs_from_logs", "LoggedTrajectories", "trajectories_from_logs", "scenario_from_log"]


def _runs(paths_or_dir):
    from ..recording.reader import find_logs, read_run

    logs = [read_run(p) for p in find_logs(paths_or_dir)]
    logs = [g for g in logs if g.means.shape[1] > 0 and not g.tuning]  # tuning logs hold no beliefs
    if not logs:
        raise ValueError(f"logs: no closed-loop runs found in {paths_or_dir!r}")
    return logs


def beliefs_from_logs(paths_or_dir: str | Path | Iterable[str | Path], *, every: int = 1,
                      include_initial: bool = True, dtype: torch.dtype = torch.float64) -> Belief:
    """Every belief logged in MCAP runs (files, folders searched recursively, globs) as one ``Belief`` batch.

    Rows that are not a valid Gaussian (non-finite, not PSD) are dropped; so are tuning logs.

    Args:
        paths_or_dir: what :func:`~torchbamdp.recording.find_logs` accepts.
        every: keep every ``every``-th step of each run.
        include_initial: keep each run's initial belief b_0 (from the run metadata).

    Raises:
        ValueError: no closed-loop run found, or runs of different state dimensions.
    """
    logs = _runs(paths_or_dir)
    dims = {g.means.shape[1] for g in logs}
    if len(dims) != 1:
        raise ValueError(f"logs: runs of different state dimensions {sorted(dims)}; pass one model's runs")
    first = 0 if include_initial else 1
    means = np.concatenate([g.means[first::every] for g in logs])
    covs = np.concatenate([g.covs[first::every] for g in logs])
    mean = torch.as_tensor(means, dtype=dtype)
    cov = torch.as_tensor(covs, dtype=dtype)
    ok = valid_gaussian_rows(mean, cov)
    if not bool(ok.any()):
        raise ValueError(f"logs: no valid belief in {paths_or_dir!r}")
    return Belief(mean[ok].contiguous(), cov[ok].contiguous())


def scenario_from_log(config: dict):
    """The :class:`~torchbamdp.Scenario` a run's configuration records."""
    from ..scenarios import Scenario

    try:
        return Scenario(**config["scenario"])
    except (KeyError, TypeError) as e:
        raise ValueError(f"logs: the run's config has no readable scenario ({e})") from None


@dataclass(frozen=True)
class LoggedTrajectories:
    """N logged trials padded to T steps, ready to replay through a filter.

    Attributes:
        mean0: Tensor        # (N, S) initial belief means
        cov0: Tensor         # (N, S, S)
        actions: Tensor      # (N, T, U)
        observations: Tensor  # (N, T, Z)
        mask: Tensor         # (N, T) bool, False past a trial's end
        config: the first run's configuration
    """

    mean0: Tensor
    cov0: Tensor
    actions: Tensor
    observations: Tensor
    mask: Tensor
    config: dict


def trajectories_from_logs(paths_or_dir, *, dtype: torch.dtype = torch.float64) -> LoggedTrajectories:
    """Read every closed-loop run into :class:`LoggedTrajectories`.

    Raises:
        ValueError: no run, runs of different models, or runs recorded with ``order="paper"`` (their
            observations precede the step and do not fit the filter's predict-then-update).
    """
    logs = _runs(paths_or_dir)
    names = {g.config.get("model", {}).get("class") for g in logs}
    if len(names) != 1:
        raise ValueError(f"logs: runs of different models {sorted(map(str, names))}; pass one model's runs")
    for g in logs:
        if g.config.get("order", "propagate-first") != "propagate-first":
            raise ValueError(f"logs: {g.path} was recorded with order={g.config.get('order')!r}; "
                             "fit_noise needs 'propagate-first' runs")
    T = max(g.steps for g in logs)
    N = len(logs)
    U, Z = logs[0].actions.shape[1], logs[0].observations.shape[1]
    acts = np.zeros((N, T, U))
    obs = np.zeros((N, T, Z))
    mask = np.zeros((N, T), dtype=bool)
    for i, g in enumerate(logs):
        acts[i, : g.steps] = g.actions
        obs[i, : g.steps] = g.observations
        mask[i, : g.steps] = np.isfinite(g.observations).all(1) & np.isfinite(g.actions).all(1)
    obs = np.nan_to_num(obs)
    acts = np.nan_to_num(acts)
    t = lambda a: torch.as_tensor(a, dtype=dtype)  # noqa: E731
    return LoggedTrajectories(t(np.stack([g.means[0] for g in logs])), t(np.stack([g.covs[0] for g in logs])),
                              t(acts), t(obs), torch.as_tensor(mask), logs[0].config)
