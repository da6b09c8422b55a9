"""What every Gaussian filter of torchbamdp shares: noise matrices, bounds, input checks, the innovation.

:class:`GaussianFilter` implements the public, checked half of the :class:`~torchbamdp.filters.Filter`
protocol once (``predict``, ``update``, ``update_with_innovation``, ``step``, ``step_with_innovation``);
an algorithm (EKF, iterated EKF, UKF) supplies only the unchecked ``_predict`` and ``_update`` on raw
tensors, which the planners call directly.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import Tensor, nn

from ..belief import Belief
from ..models.base import Model
from ..shapes import check_finite, check_symmetric_psd, check_tensor
from . import smallmat

__all__ = ["GaussianFilter", "FilterConfig", "Innovation", "BOUND_MODES", "nis_threshold"]

BOUND_MODES = ("project", "clamp", "none")


def nis_threshold(z_dim: int, p: float = 0.999) -> float:
    """The chi-square ``p`` quantile with ``z_dim`` degrees of freedom (an innovation's NIS above it is an
    outlier at that level)."""
    from scipy.stats import chi2

    return float(chi2.ppf(p, z_dim))


@dataclass(frozen=True)
class FilterConfig:
    """Settings every filter shares (the algorithm configs extend it).

    Attributes:
        bound_mode: what to do when an update moves a parameter estimate outside its bounds
            (``model.param_lower``/``model.param_upper``). ``"project"`` (default): estimate projection,
            s <- s - P[:, i] (s_i - b_i) / P_ii, which moves the correlated states consistently and keeps the
            bound exactly; the covariance is kept. ``"clamp"``: set s_i = b_i alone, as the paper does;
            correlated states are left where they are and the gradient with respect to s_i is zero at the
            bound. ``"none"``: no bound (the input check then accepts estimates outside the bounds too).
        min_measurement_var: floor on the diagonal of the measurement noise covariance R used in the update
            (the paper's true system has R = 0, for which S can be singular). Default 1e-9.
        validate: check the inputs of the public methods (type, shape, dtype (promoted to the model's),
            device, finiteness, covariance symmetry/PSD, bounds; ``ValueError`` naming the argument). The
            planners call the unchecked internals.
    """

    bound_mode: str = "project"
    min_measurement_var: float = 1e-9
    validate: bool = True

    def __post_init__(self) -> None:
        name = type(self).__name__
        if self.bound_mode not in BOUND_MODES:
            raise ValueError(f"{name}.bound_mode: expected one of {BOUND_MODES}, got {self.bound_mode!r}")
        if not (isinstance(self.min_measurement_var, (int, float)) and self.min_measurement_var >= 0
                and math.isfinite(self.min_measurement_var)):
            raise ValueError(f"{name}.min_measurement_var: expected a finite number >= 0, "
                             f"got {self.min_measurement_var!r}")


@dataclass(frozen=True)
class Innovation:
    """What one measurement update saw: the predictive distribution of the observation.

    Attributes:
        residual: Tensor        # (B, Z) o - predicted observation (EKF/IEKF: h(mean, u); UKF: sigma-point mean)
        cov: Tensor             # (B, Z, Z) its covariance S (EKF/IEKF: H P H^T + R; UKF: sigma-point cov + R)
        log_likelihood: Tensor  # (B,) log N(o; predicted observation, S); NaN where S is not positive definite
        nis: Tensor             # (B,) normalised innovation squared residual^T S^-1 residual; NaN likewise
    """

    residual: Tensor  # (B, Z)
    cov: Tensor  # (B, Z, Z)
    log_likelihood: Tensor  # (B,)
    nis: Tensor | None = None  # (B,)


def sym(a: Tensor) -> Tensor:
    """(..., n, n) -> its symmetric part."""
    return 0.5 * (a + a.transpose(-1, -2))


def innovation(y: Tensor, S: Tensor, L: Tensor | None = None, ok: Tensor | None = None) -> Innovation:
    """The :class:`Innovation` of residuals y (B, Z) with covariances S (B, Z, Z), never raising; ``L``, ``ok``:
    a Cholesky factor of S already computed (:func:`~torchbamdp.filters.smallmat.cholesky`)."""
    if L is None:
        L, ok = smallmat.cholesky(S)  # a row whose S is not PD gets NaN below
    w = smallmat.solve_lower(L, y.unsqueeze(-1)).squeeze(-1)
    nis = (w * w).sum(-1)
    logdet = 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
    ll = -0.5 * (nis + logdet + y.shape[1] * math.log(2 * math.pi))
    bad = ~ok
    nan = torch.full_like(ll, math.nan)
    return Innovation(y, S, torch.where(bad, nan, ll), torch.where(bad, nan, nis))


def _psd_fast(cov: Tensor, atol: float) -> bool:
    """True when every cov (B, S, S) is symmetric and PSD within ``atol`` of its scale (the criterion of
    :func:`~torchbamdp.shapes.check_symmetric_psd`), by one Cholesky of cov + atol * scale * I; False means
    "maybe not", and the exact check (eigenvalues) then decides and words the error."""
    scale = cov.abs().amax(dim=(-1, -2)).clamp_min(1.0)
    if bool(((cov - cov.transpose(-1, -2)).abs().amax(dim=(-1, -2)) > atol * scale).any()):
        return False
    eye = torch.eye(cov.shape[-1], dtype=cov.dtype, device=cov.device)
    _, ok = smallmat.cholesky(cov + (0.5 * atol * scale)[:, None, None] * eye)
    return bool(ok.all())


class GaussianFilter(nn.Module):
    """Base of the Gaussian filters over s = (x, p) of a :class:`~torchbamdp.models.Model`.

    Pure: the public methods return new beliefs and store nothing but caches of matrices derived from the
    model (keyed on ``model.cache_key()``). Subclasses implement

    * ``_predict(mean (B, S), cov (B, S, S), u (B, U)) -> (mean, cov)`` and
    * ``_update(mean, cov, u, o (B, Z), *, innovation=False) -> (mean, cov, Innovation | None)``,

    unchecked, on tensors of the model's dtype and device; the public methods check and promote the inputs
    and handle an empty batch (B = 0).

    Args:
        model: the system.
        config: the algorithm's config (a :class:`FilterConfig`).
    """

    config_class = FilterConfig

    def __init__(self, model: Model, config: FilterConfig | None = None) -> None:
        super().__init__()
        if not isinstance(model, Model):
            raise ValueError(f"model: expected a torchbamdp.models.Model, got {type(model).__name__}")
        config = config if config is not None else self.config_class()
        if not isinstance(config, self.config_class):
            raise ValueError(f"config: expected a {self.config_class.__name__}, got {type(config).__name__}")
        self.model = model
        self.config = config
        x = model.x_dim
        lo, hi = model.param_lower.tolist(), model.param_upper.tolist()
        self._bounded = [x + i for i in range(model.p_dim) if math.isfinite(lo[i]) or math.isfinite(hi[i])]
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

    def upper_bounds(self) -> Tensor:
        """(S,) upper bounds of the augmented state: +inf on x, ``model.param_upper`` on p."""
        m = self.model
        return torch.cat([torch.full((m.x_dim,), math.inf, dtype=m.dtype, device=m.device), m.param_upper])

    def measurement_cov(self) -> Tensor:
        """(Z, Z) the R used in updates: the model's, with its diagonal floored at ``min_measurement_var``."""
        return self._noise()[1]

    def _noise(self) -> tuple[Tensor, Tensor, Tensor | None, Tensor, Tensor]:
        """(Q, R_floored, diag(R) or None if R is not diagonal, lower (S,), upper (S,) bounds), cached while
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
        val = (q, r, diag, self.lower_bounds(), self.upper_bounds())
        self.__dict__["_noise_cache"] = (key, val)
        return val

    def apply_bounds(self, mean: Tensor, cov: Tensor) -> Tensor:
        """Return the mean (B, S) with bounded parameters brought back inside their bounds (``bound_mode``)."""
        mode = self.config.bound_mode
        if mode == "none" or not self._bounded or mean.shape[0] == 0:
            return mean
        _, _, _, lb, ub = self._noise()
        idx = self._bounded
        sub = mean[:, idx]
        if not bool(((sub < lb[idx]) | (sub > ub[idx])).any()):
            return mean
        if mode == "project":
            for i in idx:
                d = mean[:, i] - mean[:, i].clamp(lb[i], ub[i])  # > 0 above, < 0 below, 0 inside
                pii = cov[:, i, i]
                coef = torch.where((d != 0) & (pii > 0), d / torch.where(pii > 0, pii, torch.ones_like(pii)),
                                   torch.zeros_like(d))
                mean = mean - cov[:, :, i] * coef.unsqueeze(-1)
        return torch.minimum(torch.maximum(mean, lb), ub)

    def clamp_state(self, s: Tensor) -> Tensor:
        """(..., S) -> the same with the parameter block held inside its bounds (no covariance involved)."""
        _, _, _, lb, ub = self._noise()
        return torch.minimum(torch.maximum(s, lb), ub)

    # ----- to implement -------------------------------------------------------------------------------
    def _predict(self, mean: Tensor, cov: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        raise NotImplementedError

    def _update(self, mean: Tensor, cov: Tensor, u: Tensor, o: Tensor, *, innovation: bool = False):
        raise NotImplementedError

    # ----- public, checked ----------------------------------------------------------------------------
    def _inputs(self, belief: Belief, u: Tensor, o: Tensor | None = None
                ) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
        """Checked (when ``validate``) and promoted (mean, cov, u, o) in the model's dtype."""
        m = self.model
        if not isinstance(belief, Belief):
            raise ValueError(f"belief: expected a torchbamdp.Belief, got {type(belief).__name__}")
        dt, dev = m.dtype, m.device
        b = belief.batch_size
        for name, t in (("belief", belief.mean), ("u", u), ("o", o)):
            if t is None:
                continue
            if not isinstance(t, Tensor):
                raise ValueError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
            if t.device != dev:
                raise ValueError(f"{name}: expected a tensor on the model's device {dev}, got {t.device} "
                                 f"(move it with .to({str(dev)!r}) or move the model)")
            if not (t.dtype.is_floating_point or t.dtype in (torch.int32, torch.int64, torch.int16, torch.int8,
                                                             torch.uint8)):
                raise ValueError(f"{name}: expected a real tensor (promoted to the model's {dt}), got {t.dtype}")
        mean, cov = belief.mean.to(dt), belief.cov.to(dt)
        u = u.to(dt)
        o = o.to(dt) if o is not None else None
        if not self.config.validate:
            return mean, cov, u, o
        if mean.shape[1] != m.s_dim:
            raise ValueError(f"belief.mean: expected shape (B, {m.s_dim}), got {tuple(mean.shape)}")
        check_finite("belief.mean", mean)
        check_finite("belief.cov", cov)
        if b and not _psd_fast(cov, 1e-9):
            check_symmetric_psd("belief.cov", cov)
        check_tensor("u", u, (b, m.u_dim))
        check_finite("u", u)
        if o is not None:
            check_tensor("o", o, (b, m.z_dim))
            check_finite("o", o)
        if self.config.bound_mode != "none" and self._bounded and b:
            # a projected estimate sits on its bound up to rounding: accept a relative 1e-12
            for bound, sign, word in ((m.param_lower, 1.0, ">= its lower"), (m.param_upper, -1.0, "<= its upper")):
                tol = 1e-12 * (1 + bound.abs().nan_to_num(posinf=0, neginf=0))
                out = sign * (mean[:, m.x_dim:] - bound) < -tol
                if bool(out.any()):
                    r, j = (int(i) for i in out.nonzero()[0])
                    raise ValueError(f"belief.mean: parameter {m.param_names[j]!r} must be {word} bound "
                                     f"{float(bound[j])}, got {float(mean[r, m.x_dim + j])} in row {r}")
        return mean, cov, u, o

    def _empty_innovation(self, like: Tensor) -> Innovation:
        z = self.model.z_dim
        return Innovation(like.new_zeros(0, z), like.new_zeros(0, z, z), like.new_zeros(0), like.new_zeros(0))

    def predict(self, belief: Belief, u: Tensor) -> Belief:
        """Time update. belief (B, S), u: (B, U) -> the predicted belief."""
        mean, cov, u, _ = self._inputs(belief, u)
        if mean.shape[0] == 0:
            return Belief(mean, cov)
        return Belief(*self._predict(mean, cov, u))

    def update(self, belief: Belief, u: Tensor, o: Tensor) -> Belief:
        """Measurement update with o: (B, Z) = h(s, u) + w at the state of ``belief``."""
        return self.update_with_innovation(belief, u, o)[0]

    def update_with_innovation(self, belief: Belief, u: Tensor, o: Tensor) -> tuple[Belief, Innovation]:
        """As :meth:`update`, also returning the :class:`Innovation` (residual, S, log-likelihood, NIS)."""
        return self._checked_update(belief, u, o, predict=False)

    def step(self, belief: Belief, u: Tensor, o: Tensor) -> Belief:
        """``update(predict(belief, u), u, o)``: o is the measurement of the propagated state."""
        return self.step_with_innovation(belief, u, o)[0]

    def step_with_innovation(self, belief: Belief, u: Tensor, o: Tensor) -> tuple[Belief, Innovation]:
        """As :meth:`step`, also returning the :class:`Innovation` of the update."""
        return self._checked_update(belief, u, o, predict=True)

    def _checked_update(self, belief: Belief, u: Tensor, o: Tensor, *, predict: bool) -> tuple[Belief, Innovation]:
        """Checked inputs, an optional time update, then the measurement update with its innovation."""
        mean, cov, u, o = self._inputs(belief, u, o)
        if mean.shape[0] == 0:
            return Belief(mean, cov), self._empty_innovation(mean)
        if predict:
            mean, cov = self._predict(mean, cov, u)
        mean, cov, inn = self._update(mean, cov, u, o, innovation=True)
        return Belief(mean, cov), inn

    def config_dict(self) -> dict:
        """The filter's class and config as plain data (written into logs)."""
        return {"class": type(self).__name__, **asdict(self.config)}
