"""Filter consistency in closed loop: per-step NEES of the parameters and NIS of the innovations against
their chi-square bounds (Bar-Shalom, Li and Kirubarajan, Estimation with Applications to Tracking, 5.4)."""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from ..random import RowRNG
from ..shapes import valid_gaussian_rows
from .gaussian import GaussianFilter, nis_threshold

__all__ = ["consistency", "summarize", "closed_loop_filter_step", "closed_loop_belief_step", "initial_belief"]

_TAG_FILTER = 23  # the environment stream's child tag of a particle filter's streams (simulation.py too)


def initial_belief(scenario, filt, batch: int, env: RowRNG):
    """b_0 of a closed loop: ``scenario.initial_belief`` for a Gaussian filter; for a
    :class:`~torchbamdp.filters.ParticleFilter`, ``K`` draws per row from the scenario's prior of the true state
    (:meth:`~torchbamdp.Scenario.initial_particles`) on the rows' streams ``env.child((23,))``."""
    from .particle import ParticleFilter

    if isinstance(filt, ParticleFilter):
        return scenario.initial_particles(batch, filt.config.particles, rng=env.child((_TAG_FILTER,)),
                                          model=filt.model)
    return scenario.initial_belief(batch)


def closed_loop_belief_step(filt, belief, u: Tensor, o: Tensor):
    """:func:`closed_loop_filter_step` on a belief of either kind: (new belief, valid (B,), nis (B,)). A
    :class:`~torchbamdp.filters.ParticleFilter` takes its unchecked step (its recovery rule keeps the
    pre-measurement particles where every particle is impossible); valid is False in those rows and where the
    moments are not a valid Gaussian (they are then still the particles' moments)."""
    from ..belief import Belief
    from .particle import ParticleFilter

    if isinstance(filt, ParticleFilter):
        nb, inn = filt._step(belief, u, o)
        return nb, ~nb.recovered & valid_gaussian_rows(nb.mean, nb.cov), inn.nis
    nm, nc, ok, nis = closed_loop_filter_step(filt, belief.mean, belief.cov, u, o)
    return Belief(nm, nc), ok, nis


def closed_loop_filter_step(filt: GaussianFilter, mean: Tensor, cov: Tensor, u: Tensor, o: Tensor):
    """One closed-loop belief update that trusts its filter: predict, update, and fall back to the predicted
    belief in rows whose update is not a valid Gaussian (non-finite or not PSD), or to the belief handed in
    where the prediction is not valid either.

    Returns:
        mean (B, S), cov (B, S, S): the new belief; valid (B,): the update was kept; nis (B,): its NIS
        (NaN where S was not positive definite).
    """
    pm, pc = filt._predict(mean, cov, u)
    nm, nc, inn = filt._update(pm, pc, u, o, innovation=True)
    ok = valid_gaussian_rows(nm, nc)
    if not bool(ok.all()):
        pok = (valid_gaussian_rows(pm, pc) | ok).unsqueeze(1)  # a broken prediction too: keep the old belief
        nm = torch.where(ok.unsqueeze(1), nm, torch.where(pok, pm, mean))
        nc = torch.where(ok.view(-1, 1, 1), nc, torch.where(pok.unsqueeze(2), pc, cov))
    return nm, nc, ok, inn.nis


def _nees(err: Tensor, cov: Tensor) -> Tensor:
    """(B,) err^T cov^-1 err, NaN where cov is not positive definite."""
    L, info = torch.linalg.cholesky_ex(cov)
    w = torch.linalg.solve_triangular(L, err.unsqueeze(-1), upper=False).squeeze(-1)
    out = (w * w).sum(-1)
    return torch.where(info == 0, out, torch.full_like(out, math.nan))


def consistency(scenario, filter: GaussianFilter | str | None = None, *, trials: int = 2000,
                steps: int | None = None, policy: Any = None, seed: int = 0):
    """Run ``trials`` closed-loop trials of ``scenario`` and measure the filter's consistency at every step.

    The true parameters are drawn from the scenario's prior (held at the bounds), the true system is the
    scenario's (no drift, its measurement noise), and the loop is the one of
    :func:`~torchbamdp.simulate` (``order="propagate-first"``, a failed update falls back to the predicted
    belief) under ``policy``.

    Args:
        scenario: a :class:`~torchbamdp.Scenario`.
        filter: a filter built on ``scenario.make_model()``, a name (``"ekf"``, ``"iekf"``, ``"ukf"``,
            ``"pf"`` with the scenario's ``filter_options``), or None for the scenario's own
            (:meth:`~torchbamdp.Scenario.make_filter`). A particle filter starts from K draws of the prior
            of the true state (:func:`initial_belief`); its NEES and NIS use the particles' weighted moments.
        trials: B, rows run side by side.
        steps: T (default ``scenario.steps``).
        policy: a :class:`~torchbamdp.planners.Planner` (``plan(belief, ...)``) or a callable mapping the belief
            mean (B, S) to actions (B, U); default the paper's roll-out position controller (K_p 4 in 1D, 8
            planar).
        seed: seed of the environment (true parameters and noise; the same draws as ``simulate`` with
            ``generator=torch.Generator().manual_seed(seed)``).

    Returns:
        A pandas DataFrame, one row per step t = 1..T, after the t-th update: ``nees_mean``, ``nees_median``
        of the parameter NEES (dof P, the filter's own parameter coordinates), ``nees_lo``/``nees_hi`` the
        two-sided 95% chi-square bounds of the mean NEES of B rows (chi2(B P) / B), ``nees_out`` the share of
        rows whose NEES is outside the 95% interval of chi2(P) (NaN counts as outside), ``err3`` the share of
        parameter errors beyond 3 standard deviations, and the same for the NIS of the update (dof Z:
        ``nis_mean``, ``nis_lo``, ``nis_hi``, ``nis_out``), ``invalid`` the number of updates that gave no
        valid Gaussian and ``nis_flag`` the number with NIS above the chi-square 99.9% point (what
        ``simulate`` flags in ``update_ok``). ``df.attrs`` holds the filter config and the scenario.
    """
    import pandas as pd
    from scipy.stats import chi2

    from ..planners.rollout import PositionController
    from ..simulation import _true_noise, _true_step

    model = scenario.make_model()
    truth = scenario.make_model(for_filter=False)
    if filter is None:
        filt = scenario.make_filter(model)
    elif isinstance(filter, str):
        filt = scenario.replace(filter=filter).make_filter(model)
    else:
        filt = filter
        model = filt.model
    if policy is None:
        from ..planners.presets import preset_for

        policy = PositionController(model, preset_for(model).gain)
    B = int(trials)
    T = scenario.steps if steps is None else int(steps)
    if B < 1 or T < 1:
        raise ValueError(f"trials, steps: expected integers >= 1, got {trials!r}, {steps!r}")
    gen = torch.Generator().manual_seed(seed)
    env = RowRNG.from_generator(gen, B, row_ids=torch.arange(B))
    pgen = torch.Generator().manual_seed(int(torch.randint(0, 2**62, (1,), generator=gen)))
    s = scenario.sample_true_state(B, generator=env, model=model)
    b = initial_belief(scenario, filt, B, env)
    X, P, Z = model.x_dim, model.p_dim, model.z_dim
    noise = _true_noise(truth)
    nees_b = chi2.ppf([0.025, 0.975], P)
    nis_b = chi2.ppf([0.025, 0.975], Z)
    mean_b = chi2.ppf([0.025, 0.975], B * P) / B
    nis_mb = chi2.ppf([0.025, 0.975], B * Z) / B
    flag = nis_threshold(Z)
    rows = []
    ids = torch.arange(B)

    def act(b) -> Tensor:
        if hasattr(policy, "plan"):
            return policy.plan(b, generator=pgen, row_ids=ids).action
        return policy(b.mean)

    for t in range(T):
        with torch.no_grad():
            u = act(b)
            s, o = _true_step(truth, s, u, env, t, order="propagate-first", noise=noise)
            b, ok, nis = closed_loop_belief_step(filt, b, u, o)
            mean, cov = b.mean, b.cov
            err = s[:, X:] - mean[:, X:]
            pp = cov[:, X:, X:]
            nees = _nees(err, pp)
            std = torch.diagonal(pp, dim1=-2, dim2=-1).clamp_min(0).sqrt()
            z = (err.abs() / std)
            err3 = float(((z > 3) | ~torch.isfinite(z)).double().mean())
        ne = nees.numpy()
        ni = nis.numpy()
        rows.append({
            "t": t + 1,
            "nees_mean": float(pd.Series(ne).mean()), "nees_median": float(pd.Series(ne).median()),
            "nees_lo": float(mean_b[0]), "nees_hi": float(mean_b[1]),
            "nees_out": float(((ne < nees_b[0]) | (ne > nees_b[1]) | ~(ne == ne)).mean()),
            "err3": err3,
            "nis_mean": float(pd.Series(ni).mean()), "nis_lo": float(nis_mb[0]), "nis_hi": float(nis_mb[1]),
            "nis_out": float(((ni < nis_b[0]) | (ni > nis_b[1]) | ~(ni == ni)).mean()),
            "invalid": int((~ok).sum()), "nis_flag": int(((ni > flag) | ~(ni == ni)).sum()),
        })
    df = pd.DataFrame(rows)
    df.attrs.update({"filter": filt.config_dict(), "scenario": scenario.to_dict(), "trials": B,
                     "nees_dof": P, "nis_dof": Z})
    return df


def summarize(df, at=(1, 10, 50, 100)):
    """One dict of the headline numbers of a :func:`consistency` table at the steps ``at`` (those <= T):
    mean NEES and share outside its 95% interval, share beyond 3 std, mean NIS, and invalid / flagged counts
    over the whole run."""
    out = {}
    for t in at:
        r = df[df.t == t]
        if r.empty:
            continue
        r = r.iloc[0]
        out[f"nees@{t}"] = r.nees_mean
        out[f"out@{t}"] = r.nees_out
        out[f"3sd@{t}"] = r.err3
    out["nis_mean"] = float(df.nis_mean.mean())
    out["invalid"] = int(df.invalid.sum())
    out["nis_flag"] = int(df.nis_flag.sum())
    return out
