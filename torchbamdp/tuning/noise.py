"""``fit_noise``: maximum-likelihood noise levels from logged runs, through the EKF's innovations."""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ..filters.ekf import EKF, EKFConfig
from ..models.base import Model
from .data import LoggedTrajectories, scenario_from_log, trajectories_from_logs

__all__ = ["fit_noise", "NoiseFit", "NOISE_FIELDS", "innovation_log_likelihood"]

NOISE_FIELDS = ("process_noise_std", "measurement_noise_std", "param_drift_std")


@dataclass(frozen=True)
class NoiseFit:
    """The result of :func:`fit_noise`.

    Attributes:
        values: fitted std per field (one number shared by the field's components).
        stderr: its standard error from the curvature of the log-likelihood (delta method from log sigma);
            NaN where the curvature is not positive (a flat likelihood, e.g. below the EKF's R floor).
        at_floor: per field, True where the fit is not identifiable from these logs: for
            ``measurement_noise_std`` when the fitted R is at or below the EKF's ``min_measurement_var``
            floor, where the likelihood no longer changes (the paper's R = 0 ends here).
        log_likelihood: the maximised sum of innovation log-likelihoods.
        innovations: the number of measurement updates it sums over.
        iterations: likelihood evaluations used.
    """

    values: dict
    stderr: dict
    at_floor: dict
    log_likelihood: float
    innovations: int
    iterations: int
    history: list = field(default_factory=list)

    def to_dict(self) -> dict:
        """``{field: value, ..., "stderr": {field: se}, "at_floor": {...}, "log_likelihood", "innovations"}``
        (what ``torchbamdp fit-noise --json`` prints; NaN becomes None)."""
        clean = lambda v: None if not math.isfinite(v) else v  # noqa: E731
        return {**{k: clean(v) for k, v in self.values.items()},
                "stderr": {k: clean(v) for k, v in self.stderr.items()}, "at_floor": dict(self.at_floor),
                "log_likelihood": clean(self.log_likelihood), "innovations": self.innovations,
                "iterations": self.iterations}


def innovation_log_likelihood(model: Model, data: LoggedTrajectories, *, filter_config: EKFConfig | None = None,
                              skip_steps: int = 0) -> Tensor:
    """Sum over trials and steps t >= ``skip_steps`` of log N(o_t; h(m_t^-), S_t) for the EKF on ``model``
    replaying ``data`` (differentiable in the model's noise tensors); skipped steps are filtered, not
    counted."""
    ekf = EKF(model, filter_config)
    mean, cov = data.mean0, data.cov0
    total = torch.zeros((), dtype=mean.dtype)
    for t in range(data.actions.shape[1]):
        u, o, keep = data.actions[:, t], data.observations[:, t], data.mask[:, t]
        pm, pc = ekf._predict(mean, cov, u)
        nm, nc, inn = ekf._update(pm, pc, u, o, innovation=True)
        ll = inn.log_likelihood
        good = keep & torch.isfinite(ll) & (t >= skip_steps)
        total = total + torch.where(good, ll, torch.zeros_like(ll)).sum()
        mean = torch.where(keep.unsqueeze(1), nm, mean)
        cov = torch.where(keep.view(-1, 1, 1), nc, cov)
    return total


def fit_noise(logs, model: Model | None = None, params: tuple[str, ...] = ("process_noise_std",), *,
              init: dict | None = None, method: str = "lbfgs", steps: int = 100, lr: float = 0.1,
              filter_config: EKFConfig | None = None, skip_steps: int = 0) -> NoiseFit:
    """Fit noise levels by maximum likelihood of the filter's innovations on logged trajectories.

    The logged actions and observations are replayed through an EKF on ``model`` whose noise fields named
    in ``params`` are exp(theta) (one theta per field, shared by its components, e.g. sigma of Q = sigma^2 I
    on (v, p)); the sum of innovation log-likelihoods is maximised over theta = log sigma by L-BFGS (or
    Adam), and the standard error comes from the inverse Hessian in theta (central differences of the
    autograd gradient), mapped to sigma by the delta method, SE(sigma) = sigma * SE(theta).

    Zero measurement noise (the paper's true system): the EKF floors R at ``min_measurement_var``
    (1e-9 by default), so the likelihood stops changing once sigma_R is below sqrt(1e-9) ~ 3.2e-5:
    the fit ends at or under that floor, its gradient and curvature vanish, the standard error is NaN and
    ``at_floor["measurement_noise_std"]`` is True. It means "no measurement noise detectable", not an
    estimate. The process noise is still fitted correctly in that case.

    The replay is an EKF whatever filter recorded the logs. The particle filter's per-step likelihood
    (``ParticleFilter.step_with_innovation(...)[1].log_likelihood``, log sum_k w_k p(o | particle k)) is not
    usable here: L-BFGS and the Hessian standard error need a smooth objective with an autograd gradient,
    and the particle estimate is neither: the filter runs without a graph, its resampling picks ancestors by
    comparing cumulative weights with fixed uniforms (piecewise constant in theta, so the likelihood jumps
    where an ancestor changes and its gradient is zero elsewhere), and the estimate carries Monte Carlo noise
    of order 1/sqrt(ESS) per step. A particle fit would need a smooth resampling (e.g. Corenflos et al. 2021,
    differentiable particle filtering via entropy-regularised optimal transport) or a gradient-free search.

    Args:
        logs: MCAP files or folders (:func:`~torchbamdp.recording.find_logs`) or :class:`LoggedTrajectories`.
        model: the filter's model (default: built from the runs' recorded scenario); not modified.
        params: the fields to fit, from :data:`NOISE_FIELDS`.
        init: starting values per field (default: the model's current mean value, or 0.1 if it is 0).
        method: ``"lbfgs"`` (default) or ``"adam"`` (``steps`` iterations at ``lr``).
        filter_config: the EKF settings of the replay.
        skip_steps: leave the first steps' innovations out of the likelihood (they are still filtered).
    """
    for p in params:
        if p not in NOISE_FIELDS:
            raise ValueError(f"params: expected names from {NOISE_FIELDS}, got {p!r}")
    if not params:
        raise ValueError("params: expected at least one field to fit")
    if method not in ("lbfgs", "adam"):
        raise ValueError(f"method: expected 'lbfgs' or 'adam', got {method!r}")
    if isinstance(skip_steps, bool) or not isinstance(skip_steps, int) or skip_steps < 0:
        raise ValueError(f"skip_steps: expected an integer >= 0, got {skip_steps!r}")
    data = logs if isinstance(logs, LoggedTrajectories) else trajectories_from_logs(logs)
    T = data.actions.shape[1]
    if skip_steps >= T:
        raise ValueError(f"skip_steps: {skip_steps} leaves no innovation to fit (the longest of these logs has {T} "
                         f"steps); expected an integer in [0, {T - 1}]")
    if model is None:
        model = scenario_from_log(data.config).make_model()
    logged = data.config.get("model", {}).get("class", "?")
    for what, got, want in (("state", data.mean0.shape[1], model.s_dim), ("action", data.actions.shape[2], model.u_dim),
                            ("observation", data.observations.shape[2], model.z_dim)):
        if got != want:
            raise ValueError(f"model: {type(model).__name__} has {want} {what} dimensions, the logs ({logged}) "
                             f"{got}; pass the model the logs were recorded with, or leave model unset")
    model = copy.deepcopy(model)
    dtype = model.dtype
    init = dict(init or {})
    theta0 = []
    for p in params:
        v = float(init.get(p, float(getattr(model, p).mean())))
        theta0.append(math.log(v if v > 0 else 0.1))
    theta = torch.tensor(theta0, dtype=dtype, requires_grad=True)
    sizes = {p: getattr(model, p).shape[0] for p in params}
    history: list = []

    def nll(th: Tensor) -> Tensor:
        for i, p in enumerate(params):
            setattr(model, p, torch.exp(th[i]).expand(sizes[p]))
        return -innovation_log_likelihood(model, data, filter_config=filter_config, skip_steps=skip_steps)

    def grad_at(th: Tensor) -> Tensor:
        th = th.detach().clone().requires_grad_(True)
        (g,) = torch.autograd.grad(nll(th), th)
        return g

    evals = [0]
    if method == "lbfgs":
        opt = torch.optim.LBFGS([theta], lr=1.0, max_iter=steps, tolerance_grad=1e-9, tolerance_change=1e-12,
                                line_search_fn="strong_wolfe")

        def closure():
            opt.zero_grad()
            loss = nll(theta)
            loss.backward()
            evals[0] += 1
            history.append({"nll": float(loss.detach()), **{p: math.exp(float(theta[i].detach())) for i, p in
                                                              enumerate(params)}})
            return loss

        opt.step(closure)
    else:
        opt = torch.optim.Adam([theta], lr=lr)
        for _ in range(steps):
            opt.zero_grad()
            loss = nll(theta)
            loss.backward()
            opt.step()
            evals[0] += 1
            history.append({"nll": float(loss.detach()), **{p: math.exp(float(theta[i].detach())) for i, p in
                                                              enumerate(params)}})
    th = theta.detach()
    with torch.no_grad():
        ll = -float(nll(th))
    k = len(params)
    h = 1e-4
    H = torch.zeros(k, k, dtype=dtype)
    for j in range(k):
        e = torch.zeros(k, dtype=dtype)
        e[j] = h
        H[:, j] = (grad_at(th + e) - grad_at(th - e)) / (2 * h)
    H = 0.5 * (H + H.T)
    evals[0] += 2 * k
    values = {p: math.exp(float(th[i])) for i, p in enumerate(params)}
    floor = math.sqrt(EKF(model, filter_config).config.min_measurement_var)
    at_floor = {p: (p == "measurement_noise_std" and values[p] <= floor * 1.01) for p in params}
    # standard errors from the curvature of the identifiable fields only (a field at the floor is flat)
    keep = [i for i, p in enumerate(params) if not at_floor[p]]
    se_theta = torch.full((k,), math.nan, dtype=dtype)
    if keep:
        Hk = H[keep][:, keep]
        try:
            var = torch.diagonal(torch.linalg.inv(Hk))
            se_theta[keep] = torch.where(var > 0, var.clamp_min(0).sqrt(), torch.full_like(var, math.nan))
        except RuntimeError:  # singular curvature: no standard error
            pass
    stderr = {p: values[p] * float(se_theta[i]) for i, p in enumerate(params)}
    n_inn = int(data.mask[:, skip_steps:].sum())
    return NoiseFit(values, stderr, at_floor, ll, n_inn, evals[0], history)
