"""What every Gaussian filter of torchbamdp shares: noise matrices, bounds, input checks, the innovation.

:class:`GaussianFilter` implements the public, checked half of the :class:`~torchbamdp.filters.Filter`
protocol once (``predict``, ``update``, ``update_with_innovation``, ``step``, ``step_with_innovation``);
an algorithm (EKF, iterated EKF, UKF) supplies only the unchecked ``_predict`` and ``_update`` on raw
tensors, which the planners call directly.

How the shared part is made cheap: the noise matrices and bounds are prepared once per call under one
``model.cache_key()`` (:meth:`GaussianFilter._prepare`); the public input check is one fused validity pass
(finiteness, symmetry, the jittered-Cholesky PSD test, the bounds) with one host sync, and the checks run one by
one only to word an error (:meth:`GaussianFilter._explain`). At most ``_NUMPY_CHECK_MAX_ROWS`` CPU rows are checked
on numpy views of the same memory (float64 in one :func:`._few_rows.values_ok` call), at most ``FEW_ROWS`` float64
CPU rows without a graph run their arithmetic in :mod:`._few_rows`' loops (:meth:`GaussianFilter._few`); a
constant observation Jacobian that picks states (H = I[sel], :meth:`GaussianFilter._selection`) turns its
products into indexing.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import Tensor, nn

from ..belief import Belief
from ..models.base import Model
from ..shapes import check_finite, check_symmetric_psd, check_tensor
from . import smallmat
from .jacobian import value_and_jacobian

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


def innovation(y: Tensor, S: Tensor, L: Tensor | None = None, ok: Tensor | None = None, *,
               all_ok: bool | None = None) -> Innovation:
    """The :class:`Innovation` of residuals y (B, Z) with covariances S (B, Z, Z), never raising; ``L``, ``ok``:
    a Cholesky factor of S already computed (:func:`~torchbamdp.filters.smallmat.cholesky`); ``all_ok``:
    ``bool(ok.all())`` when the caller knows it."""
    if L is None:
        L, ok = smallmat.cholesky(S)  # a row whose S is not PD gets NaN below
    w = smallmat.solve_lower(L, y.unsqueeze(-1)).squeeze(-1)
    nis = (w * w).sum(-1)
    logdet = 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
    ll = -0.5 * (nis + logdet + y.shape[1] * math.log(2 * math.pi))
    if all_ok if all_ok is not None else bool(ok.all()):
        return Innovation(y, S, ll, nis)
    bad = ~ok
    nan = torch.full_like(ll, math.nan)
    return Innovation(y, S, torch.where(bad, nan, ll), torch.where(bad, nan, nis))


def _as(t: Tensor, dtype: torch.dtype) -> Tensor:
    return t if t.dtype == dtype else t.to(dtype)


def _selection_of(H: Tensor):
    """A slice (contiguous) or index tensor sel with H = I[sel] (each row of H (Z, S) picks one state,
    no state twice), else None."""
    if not bool(((H == 0) | (H == 1)).all()) or not bool(((H == 1).sum(1) == 1).all()):
        return None
    cols = [int(c) for c in (H == 1).to(torch.int64).argmax(1).tolist()]
    if len(set(cols)) != len(cols):
        return None
    if cols == list(range(cols[0], cols[0] + len(cols))):
        return slice(cols[0], cols[0] + len(cols))
    return torch.tensor(cols, device=H.device)


def _psd_fast(cov: Tensor, atol: float) -> bool:
    """True when every cov (B, S, S) is symmetric and PSD within ``atol`` of its scale (the criterion of
    :func:`~torchbamdp.shapes.check_symmetric_psd`), by one Cholesky of cov + atol * scale * I; False means
    "maybe not", and the exact check (eigenvalues) then decides and words the error."""
    return bool(_psd_fast_rows(cov, atol).all())


def _psd_fast_rows(cov: Tensor, atol: float, extra: tuple[Tensor, ...] = ()) -> Tensor:
    """(B,) the rows of :func:`_psd_fast`: every entry finite, symmetric to atol * scale (scale = max |entry|
    of the upper triangle, at least 1: never above the full maximum, so never looser) and
    cov + atol/2 * scale * I has a Cholesky factor. ``extra``: (B, k) tensors (mean, u, o) whose entries must
    be finite too (their sum per row; one that overflows is a false alarm, never a miss)."""
    b, n = cov.shape[0], cov.shape[-1]
    k = sum(e.shape[1] for e in extra)
    key = (n, k, cov.dtype, cov.device)
    M = _SCALE_ASYM.get(key)
    if M is None:  # rows: a_ij (i <= j), a_ij - a_ji (i < j), then the sum of the extra columns; exact values
        eye = torch.eye(n * n + k, dtype=cov.dtype, device=cov.device)
        upper = [i * n + j for i in range(n) for j in range(i, n)]
        strict = [i * n + j for i in range(n) for j in range(i + 1, n)]
        lower = [j * n + i for i in range(n) for j in range(i + 1, n)]
        rows = [eye[upper], eye[strict] - eye[lower]] + ([eye[n * n:].sum(0, keepdim=True)] if k else [])
        M = _SCALE_ASYM[key] = torch.cat(rows, 0)
    x = cov.reshape(b, n * n)
    if k:
        x = torch.cat([x, *extra], 1)
    with torch.no_grad():  # batch-last (rows, B), so the reductions run along B (fast on CPU)
        stats = (M @ x.T).abs_()
        u = n * (n + 1) // 2
        scale = stats[:u].amax(0).clamp_min_(1.0)
        asym = stats[u:u + n * (n - 1) // 2].amax(0) if n > 1 else torch.zeros_like(scale)
        # a non-finite entry leaves a non-finite value in its own row (coefficient +-1)
        return torch.isfinite(stats).all(0) & (asym <= atol * scale) & \
            smallmat.is_pd(cov, shift=scale, shift_scale=0.5 * atol)


_SCALE_ASYM: dict = {}

_NUMPY_CHECK_MAX_ROWS = 8
"""Public calls with at most this many CPU rows run their input check in numpy (:meth:`GaussianFilter._values_ok_numpy`)."""


_NUMPY_DTYPES = (torch.float64, torch.float32)


FEW_ROWS = 8
"""Unchecked predicts and updates of at most this many float64 CPU rows without an autograd graph run their
arithmetic in the compiled loops of :mod:`._few_rows` (0: never; the torch path is the reference)."""


@functools.lru_cache(maxsize=1)
def _few_kernels():
    """The :mod:`._few_rows` kernels, or None when numba does not import (then the torch path)."""
    try:
        from . import _few_rows
    except Exception:  # numba missing or broken
        return None
    return _few_rows


_is_compiling = getattr(torch.compiler, "is_compiling", None) or (lambda: False)  # torch < 2.3: no such hook


def _c64(t: Tensor) -> np.ndarray:
    """A C-contiguous float64 numpy array of a CPU tensor's values (a view when it already is one)."""
    return np.ascontiguousarray(_np(t), dtype=np.float64)


def _few_cpu_rows(t: Tensor) -> bool:
    """Whether a check of t takes the numpy path: at most ``_NUMPY_CHECK_MAX_ROWS`` rows on the CPU, float."""
    return t.device.type == "cpu" and t.shape[0] <= _NUMPY_CHECK_MAX_ROWS and t.dtype in _NUMPY_DTYPES


def _np(t: Tensor) -> np.ndarray:
    """A numpy view of a CPU tensor (detached: the check reads values only)."""
    return (t.detach() if t.requires_grad else t).numpy()


@functools.lru_cache(maxsize=16)
def _triu(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.triu_indices(n)



def check_input_tensors(named, device, dtype) -> None:
    """The filters' input check: each (name, tensor or None) is a real tensor on ``device`` (promotable to
    ``dtype``); a ValueError names the first that is not."""
    for name, t in named:
        if t is None:
            continue
        if not isinstance(t, Tensor):
            raise ValueError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
        if t.device != device:
            raise ValueError(f"{name}: expected a tensor on the model's device {device}, got {t.device} "
                             f"(move it with .to({str(device)!r}) or move the model)")
        if not (t.dtype.is_floating_point or t.dtype in (torch.int32, torch.int64, torch.int16, torch.int8,
                                                         torch.uint8)):
            raise ValueError(f"{name}: expected a real tensor (promoted to the model's {dtype}), got {t.dtype}")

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
        return self._prepare(*tensors)[1]

    def _prepare(self, *tensors: Tensor) -> tuple[tuple, bool, bool]:
        """(the :meth:`_noise` tuple, graph: whether the outputs must stay differentiable (grad enabled and
        an input or a model tensor requires grad), cacheable: whether the model's tensors allow caches),
        with one ``model.cache_key()``: what every unchecked ``_predict``/``_update`` call reads first."""
        key = self.model.cache_key()
        hit = self.__dict__.get("_noise_cache")
        if key is not None and hit is not None and hit[0] == key:
            noise = hit[1]
        else:
            noise = self._fresh_noise(key)
        graph = torch.is_grad_enabled() and (key is None or any(t.requires_grad for t in tensors))
        return noise, graph, key is not None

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
        return self._prepare()[0]

    def _fresh_noise(self, key) -> tuple[Tensor, Tensor, Tensor | None, Tensor, Tensor]:
        self._H_cache.clear()  # the model changed: a cached observation Jacobian may be stale too
        self.__dict__.pop("_check_cache", None)
        self.__dict__.pop("_bound_floats_cache", None)
        q = self.model.process_noise_cov()
        r = self.model.measurement_noise_cov()
        d = torch.diagonal(r)
        r = r + torch.diag(d.clamp_min(self.config.min_measurement_var) - d)
        rd = torch.diagonal(r)
        diag = rd if bool((r == torch.diag(rd)).all()) else None
        val = (q, r, diag, self.lower_bounds(), self.upper_bounds())
        self.__dict__["_noise_cache"] = (key, val)
        return val

    def _selection(self, mean: Tensor, u: Tensor, cacheable: bool) -> tuple[Tensor, object] | None:
        """(H (Z, S), sel) for a model with ``constant_observation_jacobian``: H taken once from autograd and
        cached (under ``model.cache_key()``, so ``cacheable`` must hold), and ``sel`` a slice or index tensor
        where every row of H picks one state (H = I[sel], the 1D H = [I, 0]), else None; None when the
        Jacobian is not declared constant, nothing may be cached, or the batch is empty."""
        m = self.model
        if not (m.constant_observation_jacobian and cacheable) or mean.shape[0] == 0:
            return None
        key = (mean.dtype, mean.device)
        hit = self._H_cache.get(key)
        if hit is None:
            _, H1 = value_and_jacobian(m.observe, mean[:1].detach(), u[:1].detach(), m.z_dim)
            H = H1[0]
            hit = self._H_cache[key] = (H, _selection_of(H))
        return hit

    def apply_bounds(self, mean: Tensor, cov: Tensor, noise: tuple | None = None) -> Tensor:
        """Return the mean (B, S) with bounded parameters brought back inside their bounds (``bound_mode``);
        ``noise``: the :meth:`_noise` tuple when the caller has it."""
        mode = self.config.bound_mode
        if mode == "none" or not self._bounded or mean.shape[0] == 0:
            return mean
        _, _, _, lb, ub = noise if noise is not None else self._noise()
        m = self.model
        sub = mean[:, m.x_dim:]  # unbounded parameters have infinite bounds
        if _few_cpu_rows(sub) and not sub.requires_grad:  # the same test in numpy (NaN inside, as below)
            p, (lo, hi) = sub.numpy(), self._bounds_numpy()
            if not ((p < lo) | (p > hi)).any():
                return mean
        elif not bool(((sub < m.param_lower) | (sub > m.param_upper)).any()):
            return mean
        if mode == "project":
            for i, lo, hi in self._bound_floats():
                mi = mean[:, i]
                d = mi - mi.clamp(lo, hi)  # > 0 above, < 0 below, 0 inside
                pii = cov[:, i, i]
                pos = pii > 0
                coef = torch.where(pos, d / torch.where(pos, pii, 1.0), 0.0)  # 0 where d = 0 or P_ii <= 0
                mean = mean - cov[:, :, i] * coef.unsqueeze(-1)
        return torch.minimum(torch.maximum(mean, lb), ub)  # (not clamp: its gradient at a tie differs)

    def _bound_floats(self) -> list[tuple[int, float, float]]:
        """(state index, lower, upper) of every bounded state, as Python numbers (cached with the noise
        matrices, which the callers have just validated)."""
        hit = self.__dict__.get("_bound_floats_cache")
        if hit is None:
            m = self.model
            lo, hi = m.param_lower.tolist(), m.param_upper.tolist()
            hit = [(i, lo[i - m.x_dim], hi[i - m.x_dim]) for i in self._bounded]
            if m.cache_key() is not None:
                self.__dict__["_bound_floats_cache"] = hit
        return hit

    def clamp_state(self, s: Tensor) -> Tensor:
        """(..., S) -> the same with the parameter block held inside its bounds (no covariance involved)."""
        _, _, _, lb, ub = self._noise()
        return torch.minimum(torch.maximum(s, lb), ub)

    # ----- a few rows: compiled loops -----------------------------------------------------------------
    def _few(self, mean: Tensor, graph: bool):
        """The :mod:`._few_rows` kernels when (mean (B, S)) may take them: 1 <= B <= ``FEW_ROWS`` float64 CPU
        rows, no graph to keep, and not inside ``torch.compile`` (which traces the torch path); else None."""
        if graph or not 0 < mean.shape[0] <= FEW_ROWS or mean.dtype != torch.float64 or mean.device.type != "cpu" \
                or _is_compiling():
            return None
        return _few_kernels()

    def _few_consts(self, noise: tuple) -> tuple:
        """numpy forms of the :meth:`_noise` tuple for the kernels: (Q (S, S), R (Z, Z), the bounded states'
        indices (nb,), the parameters' lower and upper bounds (P,), ``bound_mode`` as the kernels' integer,
        whether sigma points are held inside the bounds), cached with the tuple and the config."""
        hit = self.__dict__.get("_few_cache")
        if hit is not None and hit[0] is noise and hit[2] is self.config:
            return hit[1]
        from . import _few_rows as k

        Q, R, _, lb, ub = noise
        x = self.model.x_dim
        mode = {"project": k.PROJECT, "clamp": k.CLAMP, "none": k.NONE}[self.config.bound_mode]
        val = (_c64(Q).copy(), _c64(R).copy(), np.array(self._bounded, dtype=np.int64), _c64(lb[x:]).copy(),
               _c64(ub[x:]).copy(), mode, bool(self._bounded) and mode != k.NONE)
        self.__dict__["_few_cache"] = (noise, val, self.config)
        return val

    def _sel_np(self, sel) -> np.ndarray:
        """The states a selection ``sel`` (slice or index tensor, :meth:`_selection`) picks, as int64 (Z,)."""
        hit = self.__dict__.get("_sel_np_cache")
        if hit is not None and hit[0] is sel:
            return hit[1]
        cols = np.arange(self.model.s_dim)[sel] if isinstance(sel, slice) else sel.cpu().numpy()
        cols = np.ascontiguousarray(cols, dtype=np.int64)
        self.__dict__["_sel_np_cache"] = (sel, cols)
        return cols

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
        check_input_tensors((("belief", belief.mean), ("u", u), ("o", o)), dev, dt)
        mean, cov = _as(belief.mean, dt), _as(belief.cov, dt)
        u = _as(u, dt)
        o = _as(o, dt) if o is not None else None
        if not self.config.validate:
            return mean, cov, u, o
        if mean.shape[1] != m.s_dim:
            raise ValueError(f"belief.mean: expected shape (B, {m.s_dim}), got {tuple(mean.shape)}")
        check_tensor("u", u, (b, m.u_dim))
        if o is not None:
            check_tensor("o", o, (b, m.z_dim))
        if b and not self._values_ok(mean, cov, u, o):
            self._explain(mean, cov, u, o)  # raises, naming the argument (or finds a false alarm)
        return mean, cov, u, o

    def _values_ok(self, mean: Tensor, cov: Tensor, u: Tensor, o: Tensor | None) -> bool:
        """One fused validity pass over the inputs (one sync): every entry finite, cov symmetric PSD (the
        :func:`_psd_fast` criterion), the parameter estimates within their bounds (1e-12 relative). True
        means all hold; False means "maybe not" and :meth:`_explain` decides (a sum that overflows reads
        as non-finite: a false alarm, never a miss)."""
        if _few_cpu_rows(cov):
            kern = _few_kernels() if cov.dtype == torch.float64 and cov.shape[0] <= FEW_ROWS else None
            if kern is None:
                return self._values_ok_numpy(mean, cov, u, o)
            bounds = self.config.bound_mode != "none" and bool(self._bounded)
            lo, hi = self._bounds_numpy(tolerances=True)
            mn = _c64(mean)
            return kern.values_ok(mn, _c64(cov), _c64(u), mn if o is None else _c64(o), o is not None, lo, hi,
                                  bounds)
        if not bool(_psd_fast_rows(cov, 1e-9, (mean, u) if o is None else (mean, u, o)).all()):
            return False
        if self.config.bound_mode != "none" and self._bounded:
            lo, hi = self._bound_tolerances()
            p = mean[:, self.model.x_dim:]
            return torch.equal(torch.clamp(p, lo, hi), p)
        return True

    def _values_ok_numpy(self, mean: Tensor, cov: Tensor, u: Tensor, o: Tensor | None) -> bool:
        """:meth:`_values_ok` for a few CPU rows, on numpy views of the same memory: the same criteria
        (:func:`_psd_fast_rows`'s finite / symmetric / shifted-Cholesky test, then the bound tolerances), in about
        a dozen numpy calls of ~1 us instead of ~20 torch calls of 2-4 us (what a B = 1 step paid for its checks)."""
        c, mn = _np(cov), _np(mean)
        if not np.isfinite(c).all() or not np.isfinite(mn).all() or not np.isfinite(_np(u)).all() or \
                (o is not None and not np.isfinite(_np(o)).all()):
            return False
        n = c.shape[-1]
        iu, ju = _triu(n)
        up = c[:, iu, ju]
        scale = np.maximum(np.abs(up).max(-1), 1.0)  # (B,) max |a_ij| over i <= j, at least 1
        if n > 1 and not (np.abs(c - c.transpose(0, 2, 1)).max((-2, -1)) <= 1e-9 * scale).all():
            return False
        try:
            np.linalg.cholesky(c + (0.5e-9 * scale)[:, None, None] * np.eye(n))
        except np.linalg.LinAlgError:
            return False
        if self.config.bound_mode != "none" and self._bounded:
            p = mn[:, self.model.x_dim:]
            lo_n, hi_n = self._bounds_numpy(tolerances=True)
            return bool(((p >= lo_n) & (p <= hi_n)).all())
        return True

    def _bounds_numpy(self, tolerances: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(lower (P,), upper (P,)) as numpy arrays, the model's bounds or (``tolerances``) those of
        :meth:`_bound_tolerances`, cached on the bound tensors' ids and versions (a numpy view of a tensor costs
        four dispatches per call)."""
        m = self.model
        lo, hi = m.param_lower, m.param_upper
        key = (id(lo), lo._version, id(hi), hi._version, tolerances)
        cache = self.__dict__.setdefault("_bounds_np", {})
        hit = cache.get(tolerances)
        if hit is None or hit[0] != key:
            a, b = self._bound_tolerances() if tolerances else (lo, hi)
            hit = cache[tolerances] = (key, _np(a).copy(), _np(b).copy())
        return hit[1], hit[2]

    def _bound_tolerances(self) -> tuple[Tensor, Tensor]:
        """(lower (P,), upper (P,)) of the fast input check, cached on the bound tensors' ids and versions: the bounds
        widened by 1e-12 (1 + |bound|) and rounded inwards, so that p >= lower implies p - bound >= -tol,
        the exact check of :meth:`_explain` (near the bound p - bound is exact): never looser than it."""
        m = self.model
        lo, hi = m.param_lower, m.param_upper
        key = (id(lo), lo._version, id(hi), hi._version)
        hit = self.__dict__.get("_check_cache")
        if hit is None or hit[0] != key:
            lo_w = lo - 1e-12 * (1 + lo.abs().nan_to_num(posinf=0, neginf=0))
            hi_w = hi + 1e-12 * (1 + hi.abs().nan_to_num(posinf=0, neginf=0))
            hit = (key, torch.nextafter(lo_w, torch.full_like(lo_w, math.inf)).detach(),
                   torch.nextafter(hi_w, torch.full_like(hi_w, -math.inf)).detach())
            self.__dict__["_check_cache"] = hit
        return hit[1], hit[2]

    def _explain(self, mean: Tensor, cov: Tensor, u: Tensor, o: Tensor | None) -> None:
        """The input checks one by one, raising ``ValueError`` at the first that fails (the words of the
        error); returns when all pass (a false alarm of :meth:`_values_ok`)."""
        m = self.model
        b = mean.shape[0]
        check_finite("belief.mean", mean)
        check_finite("belief.cov", cov)
        if not _psd_fast(cov, 1e-9):
            check_symmetric_psd("belief.cov", cov)
        check_finite("u", u)
        if o is not None:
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
        return self._checked_update(belief, u, o, predict=False, with_innovation=False)[0]

    def update_with_innovation(self, belief: Belief, u: Tensor, o: Tensor) -> tuple[Belief, Innovation]:
        """As :meth:`update`, also returning the :class:`Innovation` (residual, S, log-likelihood, NIS)."""
        return self._checked_update(belief, u, o, predict=False)

    def step(self, belief: Belief, u: Tensor, o: Tensor) -> Belief:
        """``update(predict(belief, u), u, o)``: o is the measurement of the propagated state."""
        return self._checked_update(belief, u, o, predict=True, with_innovation=False)[0]

    def step_with_innovation(self, belief: Belief, u: Tensor, o: Tensor) -> tuple[Belief, Innovation]:
        """As :meth:`step`, also returning the :class:`Innovation` of the update."""
        return self._checked_update(belief, u, o, predict=True)

    def _checked_update(self, belief: Belief, u: Tensor, o: Tensor, *, predict: bool, with_innovation: bool = True
                        ) -> tuple[Belief, Innovation | None]:
        """Checked inputs, an optional time update, then the measurement update with its innovation (None
        unless ``with_innovation``)."""
        mean, cov, u, o = self._inputs(belief, u, o)
        if mean.shape[0] == 0:
            return Belief(mean, cov), self._empty_innovation(mean)
        if predict:
            mean, cov = self._predict(mean, cov, u)
        mean, cov, inn = self._update(mean, cov, u, o, innovation=with_innovation)
        return Belief(mean, cov), inn

    def config_dict(self) -> dict:
        """The filter's class and config as plain data (written into logs)."""
        return {"class": type(self).__name__, **asdict(self.config)}
