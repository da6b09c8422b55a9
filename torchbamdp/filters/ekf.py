"""The extended Kalman filter of Sec. II-C on the augmented state, batched and differentiable."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import Tensor, nn

from ..belief import Belief
from ..models.base import Model
from ..shapes import check_finite, check_tensor
from .jacobian import value_and_jacobian

__all__ = ["EKF", "EKFConfig", "Innovation", "BOUND_MODES"]

BOUND_MODES = ("project", "clamp", "none")


@dataclass(frozen=True)
class EKFConfig:
    """Settings of :class:`EKF`.

    Attributes:
        bound_mode: what to do when an update moves a parameter estimate below its lower bound.
            ``"project"`` (default): estimate projection, s <- s - P[:, i] (s_i - lb_i) / P_ii, which moves
            the correlated states consistently and keeps the bound exactly; the covariance is kept.
            ``"clamp"``: set s_i = lb_i alone, as the paper does; correlated states are left where they
            are and the gradient with respect to s_i is zero at the bound. ``"none"``: no bound.
        min_measurement_var: floor on the diagonal of the measurement noise covariance R used in the update
            (the paper's true system has R = 0, for which S can be singular). Default 1e-9.
        validate: check shapes, finiteness, covariance symmetry/PSD and bounds of the inputs of the public
            methods (``ValueError`` naming the argument). The planners call the unchecked internals.
    """

    bound_mode: str = "project"
    min_measurement_var: float = 1e-9
    validate: bool = True

    def __post_init__(self) -> None:
        if self.bound_mode not in BOUND_MODES:
            raise ValueError(f"EKFConfig.bound_mode: expected one of {BOUND_MODES}, got {self.bound_mode!r}")
        if not (self.min_measurement_var >= 0 and math.isfinite(self.min_measurement_var)):
            raise ValueError(f"EKFConfig.min_measurement_var: expected a finite number >= 0, "
                             f"got {self.min_measurement_var!r}")


@dataclass(frozen=True)
class Innovation:
    """What one measurement update saw.

    Attributes:
        residual: Tensor        # (B, Z) o - h(mean, u)
        cov: Tensor             # (B, Z, Z) S = H P H^T + R
        log_likelihood: Tensor  # (B,) log N(o; h(mean, u), S); NaN where S is not positive definite
    """

    residual: Tensor  # (B, Z)
    cov: Tensor  # (B, Z, Z)
    log_likelihood: Tensor  # (B,)


def _sym(a: Tensor) -> Tensor:
    return 0.5 * (a + a.transpose(-1, -2))


class EKF(nn.Module):
    """Extended Kalman filter over s = (x, p) for a :class:`~torchbamdp.models.Model`.

    Pure: ``predict``, ``update`` and ``step`` return new beliefs and store nothing. Jacobians come from
    autograd (:func:`~torchbamdp.filters.jacobian.value_and_jacobian`). The update uses a Cholesky
    factorisation of the innovation covariance and linear solves (no inverse), the Joseph form
    (I - KH) P (I - KH)^T + K R K^T, and symmetrises every covariance. Everything is differentiable:
    with respect to the belief, the action, the observation and the model's noise levels.

    Args:
        model: the system.
        config: :class:`EKFConfig`.
    """

    def __init__(self, model: Model, config: EKFConfig | None = None) -> None:
        super().__init__()
        self.model = model
        self.config = config or EKFConfig()
        x = model.x_dim
        self._bounded = [x + i for i, lb in enumerate(model.param_lower.tolist()) if math.isfinite(lb)]
        self._H_cache: dict = {}

    # ----- helpers ------------------------------------------------------------------------------------
    def _needs_graph(self, *tensors: Tensor) -> bool:
        if not torch.is_grad_enabled():
            return False
        return any(t.requires_grad for t in tensors) or any(b.requires_grad for b in self.model.state_tensors())

    def lower_bounds(self) -> Tensor:
        """(S,) lower bounds of the augmented state: -inf on x, ``model.param_lower`` on p."""
        m = self.model
        return torch.cat([torch.full((m.x_dim,), -math.inf, dtype=m.dtype, device=m.device), m.param_lower])

    def measurement_cov(self) -> Tensor:
        """(Z, Z) the R used in updates: the model's, with its diagonal floored at ``min_measurement_var``."""
        return self._noise()[1]

    def _noise(self) -> tuple[Tensor, Tensor, Tensor | None, Tensor]:
        """(Q, R_floored, diag(R) or None if R is not diagonal, lower bounds (S,)), cached while
        ``model.cache_key()`` is unchanged."""
        key = self.model.cache_key()
        hit = self.__dict__.get("_noise_cache")
        if key is not None and hit is not None and hit[0] == key:
            return hit[1]
        self._H_cache.clear()  # the model changed: a cached observation Jacobian may be stale too
        q = self.model.process_noise_cov()
        r = self.model.measurement_noise_cov()
        d = torch.diagonal(r)
        r = r + torch.diag(d.clamp_min(self.config.min_measurement_var) - d)
        rd = torch.diagonal(r)
        diag = rd if bool((r == torch.diag(rd)).all()) else None
        val = (q, r, diag, self.lower_bounds())
        self.__dict__["_noise_cache"] = (key, val)
        return val

    def apply_bounds(self, mean: Tensor, cov: Tensor) -> Tensor:
        """Return the mean (B, S) with bounded parameters brought back to their bounds (``bound_mode``)."""
        mode = self.config.bound_mode
        if mode == "none" or not self._bounded:
            return mean
        lb = self._noise()[3]
        below = mean[:, self._bounded] < lb[self._bounded]
        if not bool(below.any()):
            return mean
        if mode == "project":
            for i in self._bounded:
                d = mean[:, i] - lb[i]
                pii = cov[:, i, i]
                coef = torch.where((d < 0) & (pii > 0), d / torch.where(pii > 0, pii, torch.ones_like(pii)),
                                   torch.zeros_like(d))
                mean = mean - cov[:, :, i] * coef.unsqueeze(-1)
        return torch.maximum(mean, lb)

    # ----- unchecked internals (used by the planners) ------------------------------------------------
    def _predict(self, mean: Tensor, cov: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        m = self.model
        graph = self._needs_graph(mean, cov, u)
        fm, F = value_and_jacobian(m.dynamics, mean, u, m.s_dim, create_graph=graph)
        cov = _sym(F @ cov @ F.transpose(-1, -2) + self._noise()[0])
        return fm, cov

    def _obs_jacobian(self, mean: Tensor, u: Tensor, graph: bool) -> tuple[Tensor, Tensor]:
        m = self.model
        if m.constant_observation_jacobian and not graph:
            self._noise()  # validates the caches against the model's current tensors
            key = (mean.dtype, mean.device)
            H = self._H_cache.get(key)
            if H is None:
                _, H1 = value_and_jacobian(m.observe, mean[:1], u[:1], m.z_dim)
                H = self._H_cache[key] = H1[0]
            return m.observe(mean, u), H.expand(mean.shape[0], -1, -1)
        return value_and_jacobian(m.observe, mean, u, m.z_dim, create_graph=graph)

    def _update(self, mean: Tensor, cov: Tensor, u: Tensor, o: Tensor, *, innovation: bool = False):
        graph = self._needs_graph(mean, cov, u, o)
        hm, H = self._obs_jacobian(mean, u, graph)
        _, R, rdiag, _ = self._noise()
        y = o - hm  # (B, Z)
        PHt = cov @ H.transpose(-1, -2)  # (B, S, Z)
        S = _sym(H @ PHt + R)  # (B, Z, Z)
        Kt, _ = torch.linalg.solve_ex(S, PHt.transpose(-1, -2))  # (B, Z, S): K^T = S^-1 H P; a singular row
        # (a diverged belief) gives non-finite values in that row only, never an exception for the batch
        K = Kt.transpose(-1, -2)
        mean = mean + (K @ y.unsqueeze(-1)).squeeze(-1)
        eye = torch.eye(mean.shape[1], dtype=mean.dtype, device=mean.device)
        IKH = eye - K @ H
        KRKt = (K * rdiag) @ Kt if rdiag is not None else K @ R @ Kt
        cov = _sym(IKH @ cov @ IKH.transpose(-1, -2) + KRKt)
        mean = self.apply_bounds(mean, cov)
        if not innovation:
            return mean, cov, None
        L, info = torch.linalg.cholesky_ex(S)  # never raises: a row whose S is not PD gets NaN below
        w = torch.linalg.solve_triangular(L, y.unsqueeze(-1), upper=False).squeeze(-1)
        logdet = 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
        ll = -0.5 * ((w * w).sum(-1) + logdet + y.shape[1] * math.log(2 * math.pi))
        ll = torch.where(info == 0, ll, torch.full_like(ll, math.nan))
        return mean, cov, Innovation(y, S, ll)

    # ----- public, checked ----------------------------------------------------------------------------
    def _check(self, belief: Belief, u: Tensor, o: Tensor | None = None) -> None:
        if not self.config.validate:
            return
        m = self.model
        if not isinstance(belief, Belief):
            raise ValueError(f"belief: expected a torchbamdp.Belief, got {type(belief).__name__}")
        b = belief.batch_size
        belief.validate(s_dim=m.s_dim)
        check_tensor("u", u, (b, m.u_dim))
        check_finite("u", u)
        if o is not None:
            check_tensor("o", o, (b, m.z_dim))
            check_finite("o", o)
        lb = m.param_lower
        below = belief.mean[:, m.x_dim:] < lb - 1e-12 * (1 + lb.abs().nan_to_num(posinf=0, neginf=0))
        if bool(below.any()):
            r, j = (int(i) for i in below.nonzero()[0])
            raise ValueError(f"belief.mean: parameter {m.param_names[j]!r} must be >= its lower bound "
                             f"{float(lb[j])}, got {float(belief.mean[r, m.x_dim + j])} in row {r}")

    def predict(self, belief: Belief, u: Tensor) -> Belief:
        """Time update. belief (B, S), u: (B, U) -> the predicted belief."""
        self._check(belief, u)
        return Belief(*self._predict(belief.mean, belief.cov, u))

    def update(self, belief: Belief, u: Tensor, o: Tensor) -> Belief:
        """Measurement update with o: (B, Z) = h(s, u) + w at the state of ``belief``."""
        return self.update_with_innovation(belief, u, o)[0]

    def update_with_innovation(self, belief: Belief, u: Tensor, o: Tensor) -> tuple[Belief, Innovation]:
        """As :meth:`update`, also returning the :class:`Innovation` (residual, S, log-likelihood)."""
        self._check(belief, u, o)
        mean, cov, inn = self._update(belief.mean, belief.cov, u, o, innovation=True)
        return Belief(mean, cov), inn

    def step(self, belief: Belief, u: Tensor, o: Tensor) -> Belief:
        """``update(predict(belief, u), u, o)``: o is the measurement of the propagated state."""
        return self.step_with_innovation(belief, u, o)[0]

    def step_with_innovation(self, belief: Belief, u: Tensor, o: Tensor) -> tuple[Belief, Innovation]:
        """As :meth:`step`, also returning the :class:`Innovation` of the update."""
        self._check(belief, u, o)
        mean, cov = self._predict(belief.mean, belief.cov, u)
        mean, cov, inn = self._update(mean, cov, u, o, innovation=True)
        return Belief(mean, cov), inn

    def config_dict(self) -> dict:
        return {"class": type(self).__name__, **asdict(self.config)}
