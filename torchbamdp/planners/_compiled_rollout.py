"""One compiled belief roll-out step for :class:`~torchbamdp.planners.MCTSDPW` (opt-in, ``TORCHBAMDP_COMPILE=1``).

:func:`rollout_step` is a single side-effect-free function of tensors: the roll-out policy's action (a
:class:`PositionController`'s gains passed in, or an action computed outside), the reward, the transition
sample from standard-normal draws passed in (drawn outside from the :class:`~torchbamdp.random.RowRNG` with
the eager path's tags, so randomness is identical), the EKF predict and update with the Jacobians by
reverse-mode autograd (``torch.func.jacrev`` of the batch sum of the model's ``dynamics``/``observe``: rows
are independent, so the sum's Jacobian holds every row's), the bounds, and the
validity of the new belief (:func:`~torchbamdp.belief.valid_moments`). It reads no Python cache (Q, R, the
noise factors and the bounds come in as tensors) and has no data-dependent branch: the two rare fallbacks of
the eager code (the eigenvalue factor of a covariance that is not PD to working precision, the LU gain of an
innovation covariance that is not PD) are reported in one flag, and the caller redoes that step eagerly.

:class:`CompiledRollout` wraps it with ``torch.compile(dynamic=True)`` (the row count varies with every wave
and must not recompile) and is called once per roll-out step, never unrolled. The eager
``MCTSDPW._rollout`` stays the reference and the fallback: ``TORCHBAMDP_COMPILE=0`` (the default), no
working compiler, another filter than :class:`~torchbamdp.filters.EKF`, or a model whose tensors require
grad all use it; a compile that fails warns once and the planner stays eager. Compiled and eager returns agree
to 1e-10 on 1D and to 1e-7 relative on planar, where inductor's rounding meets an ill-conditioned update
(tests/test_planner.py; uncompiled, the fused step is bit-identical to eager on both).

Inductor's compiled code persists in its on-disk cache (``TORCHINDUCTOR_CACHE_DIR``, default
``/tmp/torchinductor_$USER``; the FX graph cache is on by default in torch >= 2.4), so only the first process
pays the cold compile (docs/benchmarks.md).
"""

from __future__ import annotations

import os

import torch
from torch import Tensor

from ..belief import VALID_ATOL
from ..filters.ekf import EKF
from ..filters.gaussian import sym
from ..filters import smallmat
from ..filters.smallmat import UNROLL
from .rollout import PositionController

__all__ = ["CompiledRollout", "rollout_step", "compile_requested"]


def compile_requested() -> bool:
    """True when the environment asks for the compiled roll-out: ``TORCHBAMDP_COMPILE=1``."""
    return os.environ.get("TORCHBAMDP_COMPILE", "0").strip() not in ("", "0", "false", "False", "no")


def _mm(a: Tensor, b: Tensor) -> Tensor:
    """a (R, n, k) @ b (R, k, m) as a broadcast product and sum, which inductor fuses into one loop (a batched
    ``bmm`` of tiny matrices stays a library call per row batch)."""
    if a.shape[-1] > UNROLL:
        return a @ b
    return (a.unsqueeze(-1) * b.unsqueeze(-3)).sum(-2)


def _chol(a: Tensor) -> tuple[Tensor, Tensor]:
    """(L (R, n, n), ok (R,)): :func:`~torchbamdp.filters.smallmat.cholesky` unrolled at every batch size (n is
    static; LAPACK beyond ``UNROLL``); a row that is not positive definite gets ok False and NaN in L."""
    return smallmat.cholesky(a, min_batch=0)


def _solve_lower(L: Tensor, b: Tensor) -> Tensor:
    """X with L X = b, unrolled at every batch size (:func:`~torchbamdp.filters.smallmat.solve_lower`)."""
    return smallmat.solve_lower(L, b, min_batch=0)


def _solve_upper_t(L: Tensor, b: Tensor) -> Tensor:
    """X with L^T X = b, unrolled at every batch size (:func:`~torchbamdp.filters.smallmat.solve_upper_t`)."""
    return smallmat.solve_upper_t(L, b, min_batch=0)


def _valid(mean: Tensor, cov: Tensor, atol: float = VALID_ATOL) -> Tensor:
    """:func:`~torchbamdp.belief.valid_moments` with the unrolled Cholesky (same criterion)."""
    ok = torch.isfinite(mean).all(-1) & torch.isfinite(cov).flatten(1).all(-1)
    safe = torch.where(ok.view(-1, 1, 1), cov, torch.zeros_like(cov))
    scale = safe.abs().amax(dim=(-1, -2)).clamp_min(1.0)
    asym = (safe - safe.transpose(-1, -2)).abs().amax(dim=(-1, -2)) / scale
    eye = torch.eye(cov.shape[-1], dtype=cov.dtype, device=cov.device)
    _, pd = _chol(0.5 * (safe + safe.transpose(-1, -2)) + (atol * scale).view(-1, 1, 1) * eye)
    return ok & (asym <= atol) & pd


def _value_and_jac(fn, s: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
    """fn(s, u) (B, O) and its Jacobian (B, O, S) in s, by ``jacrev`` of the batch sum (exact because rows
    are independent; reverse mode as :func:`~torchbamdp.filters.jacobian.value_and_jacobian`, which rounds
    the same: forward mode (``jacfwd``) differed by 1e-8 relative on the ill-conditioned planar updates)."""
    def g(x):
        out = fn(x, u)
        return out.sum(0), out

    jac, val = torch.func.jacrev(g, has_aux=True)(s)  # (O, B, S)
    return val, jac.permute(1, 0, 2)


def rollout_step(model, mean: Tensor, cov: Tensor, u: Tensor | None, kp: Tensor | None, kd: Tensor | None,
                 z1: Tensor, z2: Tensor, z3: Tensor | None, lq: Tensor, lr: Tensor | None, Q: Tensor, R: Tensor,
                 lb: Tensor, ub: Tensor, *, pos: tuple[int, ...], vel: tuple[int, ...], bounded: tuple[int, ...],
                 bound_mode: str) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """One belief roll-out step, as ``MCTSDPW._rollout`` does it eagerly.

    Args:
        model: the :class:`~torchbamdp.models.Model` (its ``dynamics``, ``observe``, ``reward``,
            ``clamp_params``).
        mean: Tensor  # (R, S)
        cov: Tensor  # (R, S, S)
        u: Tensor | None  # (R, U) the action, or None to compute the position controller's from kp, kd
        kp, kd: Tensor | None  # (U,) the position controller's gains (when u is None)
        z1, z2: Tensor  # (R, S) standard normal draws: the state sample and the process noise
        z3: Tensor | None  # (R, Z) standard normal draws of the measurement noise (None when lr is None)
        lq: Tensor  # (S, S) lower factor of Q;  lr: (Z, Z) of R, or None for no measurement noise
        Q: Tensor  # (S, S);  R: (Z, Z) the floored measurement noise of the update
        lb, ub: Tensor  # (S,) bounds of the augmented state
        pos, vel: the position and velocity indices of the controller; bounded: the bounded state indices;
        bound_mode: the filter's ``bound_mode``.

    Returns:
        (new mean (R, S), new cov (R, S, S), reward (R,), valid (R,) bool, fallback () bool: some row needed
        an eager fallback (eigenvalue factor or LU gain), this step must be redone eagerly).
    """
    if u is None:
        u = -kp * mean[:, list(pos)] - kd * mean[:, list(vel)]
        u = torch.maximum(torch.minimum(u, model.u_max), -model.u_max)
    r = model.reward(mean, u)
    S = mean.shape[1]
    eye = torch.eye(S, dtype=mean.dtype, device=mean.device)
    # (1)-(3) the transition sample (belief_mdp.sample_transition with _chol_psd's Cholesky branch)
    scale = torch.diagonal(cov, dim1=-2, dim2=-1).amax(-1).clamp_min(1.0)
    Lc, pd = _chol(cov + (1e-12 * scale)[:, None, None] * eye)
    fallback = (~pd).any()
    s = model.clamp_params(mean + _mm(Lc, z1.unsqueeze(-1)).squeeze(-1))
    s_next = model.clamp_params(model.dynamics(s, u) + z2 @ lq.T)
    o = model.observe(s_next, u)
    if lr is not None:
        o = o + z3 @ lr.T
    # EKF predict
    fm, F = _value_and_jac(model.dynamics, mean, u)
    pc = sym(_mm(_mm(F, cov), F.transpose(-1, -2)) + Q)
    # EKF update (Joseph form), the gain by Cholesky of S
    hm, H = _value_and_jac(model.observe, fm, u)
    y = o - hm
    PHt = _mm(pc, H.transpose(-1, -2))
    Sv = sym(_mm(H, PHt) + R)
    L, ok = _chol(Sv)
    fallback = fallback | (~ok).any()
    Kt = _solve_upper_t(L, _solve_lower(L, PHt.transpose(-1, -2)))
    K = Kt.transpose(-1, -2)
    IKH = eye - _mm(K, H)
    nc = sym(_mm(_mm(IKH, pc), IKH.transpose(-1, -2)) + _mm(_mm(K, R), Kt))
    nm = fm + _mm(K, y.unsqueeze(-1)).squeeze(-1)
    if bound_mode != "none" and bounded:
        if bound_mode == "project":
            for i in bounded:
                d = nm[:, i] - nm[:, i].clamp(lb[i], ub[i])
                pii = nc[:, i, i]
                coef = torch.where((d != 0) & (pii > 0), d / torch.where(pii > 0, pii, torch.ones_like(pii)),
                                   torch.zeros_like(d))
                nm = nm - nc[:, :, i] * coef.unsqueeze(-1)
        nm = torch.minimum(torch.maximum(nm, lb), ub)
    return nm, nc, r, _valid(nm, nc), fallback


class CompiledRollout:
    """The compiled :func:`rollout_step` for one planner's model, filter and roll-out policy.

    Args:
        planner: the :class:`~torchbamdp.planners.MCTSDPW` whose ``_rollout`` calls :meth:`step`.
    """

    def __init__(self, planner) -> None:
        self.planner = planner
        self._fn = torch.compile(rollout_step, dynamic=True)

    @staticmethod
    def usable(planner) -> bool:
        """True when the compiled step computes what the eager one does: an exact :class:`EKF` and a model
        whose tensors do not require grad."""
        f = planner.mdp.filter
        return type(f) is EKF and planner.model.cache_key() is not None

    def step(self, mean: Tensor, cov: Tensor, rng, tag: tuple[int, ...]):
        """(new mean, new cov, reward, valid, fallback) of one roll-out step from mean (R, S), cov (R, S, S),
        the draws taken from ``rng`` at ``tag`` exactly as ``BeliefMDP.sample_transition`` takes them."""
        p = self.planner
        m, f = p.model, p.mdp.filter
        lq, lr = p.mdp._noise_factors()
        Q, R, _, lb, ub = f._noise()
        pol = p.rollout_policy
        if type(pol) is PositionController:
            kp, kd = pol._gains()
            u = None
        else:
            with torch.no_grad():
                u = pol.action(mean, cov)
            kp = kd = None
        dt = mean.dtype
        z1 = rng.normal(tag + (1,), m.s_dim, dtype=dt)
        z2 = rng.normal(tag + (2,), m.s_dim, dtype=dt)
        z3 = rng.normal(tag + (3,), m.z_dim, dtype=dt) if lr is not None else None
        pos = tuple(pol._pos) if u is None else ()
        vel = tuple(pol._vel) if u is None else ()
        with torch.no_grad():
            return self._fn(m, mean, cov, u, kp, kd, z1, z2, z3, lq, lr, Q, R, lb, ub, pos=pos, vel=vel,
                            bounded=tuple(f._bounded), bound_mode=f.config.bound_mode)

