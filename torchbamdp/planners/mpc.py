"""Certainty-equivalent model predictive control, the baseline of Sec. IV-B (Slade et al.).

At every call the dynamics are linearised at the belief mean and u = 0, the parameters are frozen at
their estimate p_hat, and a convex finite-horizon problem is solved with cvxpy; the first action of the
open-loop plan is returned. cvxpy is imported lazily (it is an optional, heavy dependency).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..belief import Belief
from ..filters.jacobian import value_and_jacobian
from ..models.base import Model
from .base import PlanResult

__all__ = ["MPC", "MPCConfig", "FALLBACKS"]

FALLBACKS = ("rollout", "zero")


def _cvxpy():
    import cvxpy  # noqa: PLC0415  (lazy: heavy optional import)

    return cvxpy


def _known_solvers() -> tuple[str, ...]:
    import cvxpy.settings  # noqa: PLC0415

    return tuple(cvxpy.settings.SOLVERS)


@dataclass(frozen=True)
class MPCConfig:
    """Settings of the certainty-equivalent MPC baseline.

    Attributes:
        horizon: planning horizon H in steps (20 in Table I). Must be >= 1. Default 20.
        solver: cvxpy solver name (e.g. ``"HIGHS"``, ``"CLARABEL"``, ``"ECOS"``), case-insensitive, or None
            (default) for automatic choice: the pure L1 LP (``tie_breaker == 0``) goes to ``"HIGHS"`` if
            installed, else ``"CLARABEL"``; the L1 problem with the tie-breaking quadratic (then a QP) and
            the L2 QP go to ``"CLARABEL"`` (HiGHS's QP solver measured 3-8 times slower than its LP solver
            and than Clarabel on these problems: scripts/bench_mpc.py). OSQP is refused for the L1 problem
            (it stops at its iteration limit there).
        tie_breaker: weight eps >= 0 of a tiny quadratic on actions added to the cost,
            eps * sum_t sum_j |w_u,j| u_tj^2 / u_max,j (so at |u_j| = u_max,j it is eps times the L1 action
            cost). The L1 problem can have ties (several optimal plans with different first actions, which
            different solvers break differently); the strictly convex term makes the solution unique and
            reproducible across solvers. 0 disables it. Default 1e-6.
        fallback: action used when a solve fails or is inaccurate (exception, status other than
            ``"optimal"``, non-finite linearisation or solution): ``"rollout"`` (default), the clipped
            proportional position controller u_j = clip(-fallback_gain * p_hat[position_index[j]]) of the
            paper's MCTS roll-out, evaluated at the belief mean; or ``"zero"``.
        fallback_gain: gain of the ``"rollout"`` fallback (4.0, the 1D roll-out gain of Table I; the planar
            model's roll-out gain in Table I is 8.0). Must be finite and >= 0. Default 4.0.
        verbose: pass ``verbose=True`` to the solver. Default False.
        swap_initial_state: one of the paper code's quirks, off by default. In the snapshot's 1D MPC file
            (shared/notes/paper-code.md) the two initial-state constraints appear swapped: the velocity
            estimate constrains the position and vice versa. True reproduces that: x_0 is the estimate with
            its first and second halves exchanged ((v, p) -> (p, v) in 1D; planar positions <-> velocities).
            Needs an even state dimension. Kept as a named ablation (``torchbamdp reproduce --ablations``).
        terminal_constraint: the paper code's other quirk, off by default: the snapshot's MPC adds
            x_H = 0 (and uses horizon 100, where Table I says 20). True adds the constraint; an infeasible
            problem (the goal out of reach within H steps at u_max) then falls back like a failed solve.
    """

    horizon: int = 20
    solver: str | None = None
    tie_breaker: float = 1e-6
    fallback: str = "rollout"
    fallback_gain: float = 4.0
    verbose: bool = False
    swap_initial_state: bool = False
    terminal_constraint: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int) or self.horizon < 1:
            raise ValueError(f"horizon: expected an integer >= 1, got {self.horizon!r}")
        if self.solver is not None:
            if not isinstance(self.solver, str):
                raise ValueError(f"solver: expected a cvxpy solver name or None, got {self.solver!r}")
            name = self.solver.upper()
            if name not in _known_solvers():
                raise ValueError(f"solver: unknown cvxpy solver {self.solver!r}")
            object.__setattr__(self, "solver", name)
        tb = self.tie_breaker
        if isinstance(tb, bool) or not isinstance(tb, (int, float)) or not math.isfinite(tb) or tb < 0:
            raise ValueError(f"tie_breaker: expected a finite number >= 0, got {tb!r}")
        object.__setattr__(self, "tie_breaker", float(tb))
        if self.fallback not in FALLBACKS:
            raise ValueError(f"fallback: expected one of {FALLBACKS}, got {self.fallback!r}")
        g = self.fallback_gain
        if isinstance(g, bool) or not isinstance(g, (int, float)) or not math.isfinite(g) or g < 0:
            raise ValueError(f"fallback_gain: expected a finite number >= 0, got {g!r}")
        object.__setattr__(self, "fallback_gain", float(g))
        for name in ("verbose", "swap_initial_state", "terminal_constraint"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: expected a bool, got {getattr(self, name)!r}")


class MPC:
    """Certainty-equivalent MPC on beliefs (Sec. IV-B): plan with the mean model, apply the first action.

    For each belief row with mean (x_hat, p_hat) the model is linearised by autograd at (x_hat, p_hat) and
    u = 0:  x' ~= A x + B u + c with A = df/dx, B = df/du, c = f(x_hat, p_hat, 0) - A x_hat, where f is
    the physical-state block of ``model.dynamics``. The parameters are frozen at p_hat (certainty
    equivalence); only the physical state x (the first ``model.x_dim`` entries of the mean) is planned.
    For the 1D double integrator the dynamics are linear in (x, u) at fixed m, so this is exact at p_hat.
    For the planar model the input matrix B(theta) (world-frame lever arm of the grip point) is frozen at
    theta_hat and the friction/inertia terms at p_hat: the plan uses one linearisation for the whole
    horizon (the receding horizon re-linearises every step).

    The problem, solved with cvxpy,

        maximise   sum_{t=1..H} R_x(x_t) + sum_{t=0..H-1} R_u(u_t) - tie_breaker term
        subject to x_0 = x_hat,  x_{t+1} = A x_t + B u_t + c,  |u_t| <= u_max  (elementwise),

    with R_x(x) = sum_i w_i |x_i| (L1) or sum_i w_i x_i^2 (L2), R_u likewise with the action weights
    (``model.state_reward_weights``, ``model.action_reward_weights``, all <= 0), is built once (lazily on
    the first plan, with ``cp.Parameter`` for x_hat, A, B, c so it is DPP and compiled once) and re-solved
    for each row. The state reward covers x_1..x_H: x_0 is fixed, so including it would only shift the
    objective. The L1 problem is an LP after canonicalisation (plus the tiny tie-breaking quadratic of
    :class:`MPCConfig`); the L2 problem is a QP. If the model's weights change the problem is rebuilt.

    ``plan`` never raises on a failed solve: the fallback action of the config is used and recorded.
    ``PlanResult.info``: ``objective`` (B,) float64, the reward of the planned trajectory (the sum above
    without the tie-breaker; NaN on fallback), ``status`` (list of B strings: cvxpy's status, or
    ``"error: <exception>"``, ``"nonfinite_linearisation"``, ``"nonfinite_solution"``), ``fallback`` (B,)
    bool, ``solve_time_s`` (B,) float64 (wall time of the solver call), ``plan_time_s`` (float, the whole
    batch). ``PlanResult.value`` equals ``objective``.
    """

    def __init__(self, model: Model, config: MPCConfig | None = None) -> None:
        if not isinstance(model, Model):
            raise ValueError(f"model: expected a torchbamdp Model, got {type(model).__name__}")
        config = MPCConfig() if config is None else config
        if not isinstance(config, MPCConfig):
            raise ValueError(f"config: expected an MPCConfig, got {type(config).__name__}")
        if model.reward_kind == "l1" and config.solver == "OSQP":
            raise ValueError("solver: OSQP does not solve the L1 (linear-programming) MPC problem reliably; "
                             "use HIGHS, CLARABEL or ECOS")
        if config.swap_initial_state and model.x_dim % 2:
            raise ValueError(f"swap_initial_state: needs an even state dimension (positions and velocities), "
                             f"got x_dim = {model.x_dim}")
        self.model = model
        self.config = config
        self._problem = None
        self._built_for: tuple | None = None
        self._solver: str | None = None

    # ----- problem construction ------------------------------------------------------------------------
    @property
    def solver(self) -> str:
        """The cvxpy solver name in use (resolved from ``config.solver``)."""
        if self._solver is None:
            self._solver = self._resolve_solver()
        return self._solver

    def _resolve_solver(self) -> str:
        if self.config.solver is not None:
            return self.config.solver
        if self.model.reward_kind == "l1" and self.config.tie_breaker == 0:
            return "HIGHS" if "HIGHS" in _cvxpy().installed_solvers() else "CLARABEL"
        return "CLARABEL"

    def _weights(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        m = self.model
        wx = m.state_reward_weights.detach().cpu().double().numpy().copy()
        wu = m.action_reward_weights.detach().cpu().double().numpy().copy()
        umax = m.u_max.detach().cpu().double().numpy().copy()
        if (wx > 0).any() or (wu > 0).any():
            raise ValueError("model: MPC needs non-positive reward weights (a concave reward), got "
                             f"state {wx.tolist()} and action {wu.tolist()}")
        return wx, wu, umax

    def _build(self) -> None:
        cp = _cvxpy()
        m, H = self.model, self.config.horizon
        X, U = m.x_dim, m.u_dim
        wx, wu, umax = self._weights()
        x0 = cp.Parameter(X, name="x0")
        A = cp.Parameter((X, X), name="A")
        Bm = cp.Parameter((X, U), name="B")
        c = cp.Parameter(X, name="c")
        x = cp.Variable((H + 1, X), name="x")
        u = cp.Variable((H, U), name="u")
        ones = np.ones((H, 1))
        cons = [x[0] == x0,
                x[1:] == x[:-1] @ A.T + u @ Bm.T + ones @ cp.reshape(c, (1, X), order="C"),
                u <= np.broadcast_to(umax, (H, U)), u >= -np.broadcast_to(umax, (H, U))]
        if self.config.terminal_constraint:  # the paper code's quirk: x_H = 0
            cons.append(x[H] == 0)
        ax, au = np.abs(wx), np.abs(wu)
        if m.reward_kind == "l1":
            cost = cp.sum(cp.abs(x[1:]) @ ax) + cp.sum(cp.abs(u) @ au)
        else:
            cost = cp.sum(cp.square(x[1:]) @ ax) + cp.sum(cp.square(u) @ au)
        if self.config.tie_breaker > 0:
            cost = cost + cp.sum(cp.square(u) @ (self.config.tie_breaker * au / umax))
        problem = cp.Problem(cp.Minimize(cost), cons)
        if not problem.is_dpp():  # pragma: no cover - a construction bug, not a user error
            raise RuntimeError("MPC problem is not DPP")
        self._problem = problem
        self._params = (x0, A, Bm, c)
        self._vars = (x, u)
        self._w = (wx, wu, umax)
        self._built_for = (wx.tobytes(), wu.tobytes(), umax.tobytes())

    def _ensure_built(self) -> None:
        m = self.model
        key = tuple(t.detach().cpu().double().numpy().tobytes()
                    for t in (m.state_reward_weights, m.action_reward_weights, m.u_max))
        if self._problem is None or key != self._built_for:
            self._build()

    # ----- linearisation and fallback ------------------------------------------------------------------
    def linearize(self, mean: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """A (B, X, X), B (B, X, U), c (B, X) of x' ~= A x + B u + c at (mean, u = 0); mean is (B, S)."""
        m = self.model
        X, S, U = m.x_dim, m.s_dim, m.u_dim
        mean = mean.detach().to(m.dtype)
        z = torch.cat([mean, mean.new_zeros(mean.shape[0], U)], dim=-1)  # (B, S + U)

        def f(zz: Tensor, _unused: Tensor) -> Tensor:
            return m.dynamics(zz[:, :S], zz[:, S:])[:, :X]

        val, jac = value_and_jacobian(f, z, z[:, :0], X)  # (B, X), (B, X, S + U)
        A = jac[:, :, :X]
        Bm = jac[:, :, S:]
        c = val - (A @ mean[:, :X].unsqueeze(-1)).squeeze(-1)
        return A, Bm, c

    def fallback_action(self, mean: Tensor) -> Tensor:
        """The fallback action (B, U) at belief means (B, S), inside the action box and finite."""
        m = self.model
        mean = mean.detach().to(m.dtype)
        umax = m.u_max
        if self.config.fallback == "zero":
            return mean.new_zeros(mean.shape[0], m.u_dim)
        pos = mean[:, list(m.position_index)]
        u = torch.maximum(torch.minimum(-self.config.fallback_gain * pos, umax), -umax)
        return torch.where(torch.isfinite(u), u, torch.zeros_like(u))

    # ----- planning ------------------------------------------------------------------------------------
    def plan(self, belief: Belief, *, generator: torch.Generator | None = None,
             row_ids: Tensor | None = None) -> PlanResult:
        """First MPC action for each belief row. Deterministic: ``generator`` and ``row_ids`` are unused
        (rows are solved independently, so row j alone equals row j of a batch)."""
        t_start = time.perf_counter()
        m = self.model
        if not isinstance(belief, Belief):
            raise ValueError(f"belief: expected a torchbamdp Belief, got {type(belief).__name__}")
        if belief.dim != m.s_dim:
            raise ValueError(f"belief: expected S = {m.s_dim} ({m.augmented_names}), got S = {belief.dim}")
        b = belief.batch_size
        if row_ids is not None and (not isinstance(row_ids, Tensor) or row_ids.shape != (b,)):
            raise ValueError(f"row_ids: expected a tensor of shape ({b},), got "
                             f"{tuple(row_ids.shape) if isinstance(row_ids, Tensor) else type(row_ids).__name__}")
        self._ensure_built()
        X, U = m.x_dim, m.u_dim
        mean = belief.mean.detach().to(m.dtype)
        A, Bm, c = self.linearize(mean)
        A_np = A.cpu().numpy()
        B_np = Bm.cpu().numpy()
        c_np = c.cpu().numpy()
        x0_np = mean[:, :X].cpu().numpy()
        if self.config.swap_initial_state:  # the paper code's quirk: halves of x_0 exchanged
            x0_np = np.roll(x0_np, X // 2, axis=1)
        fb_np = self.fallback_action(mean).cpu().numpy()
        wx, wu, umax = self._w

        actions = np.empty((b, U))
        objective = np.full(b, math.nan)
        fallback = np.zeros(b, dtype=bool)
        solve_time = np.zeros(b)
        status: list[str] = []
        for i in range(b):
            st, u0, obj, dt = self._solve_row(x0_np[i], A_np[i], B_np[i], c_np[i], wx, wu)
            solve_time[i] = dt
            status.append(st)
            if u0 is None:
                fallback[i] = True
                actions[i] = fb_np[i]
            else:
                actions[i] = np.clip(u0, -umax, umax)
                objective[i] = obj
        action_t = torch.as_tensor(actions, dtype=torch.float64)
        obj_t = torch.as_tensor(objective, dtype=torch.float64)
        info: dict[str, Any] = {
            "objective": obj_t,
            "status": status,
            "fallback": torch.as_tensor(fallback),
            "solve_time_s": torch.as_tensor(solve_time, dtype=torch.float64),
            "plan_time_s": time.perf_counter() - t_start,
        }
        return PlanResult(action=action_t, value=obj_t.clone(), info=info)

    def _solve_row(self, x0, A, Bm, c, wx, wu):
        """-> (status, u_0 or None, reward of the plan, solve wall time)."""
        if not (np.isfinite(x0).all() and np.isfinite(A).all() and np.isfinite(Bm).all() and np.isfinite(c).all()):
            return "nonfinite_linearisation", None, math.nan, 0.0
        p_x0, p_A, p_B, p_c = self._params
        p_x0.value, p_A.value, p_B.value, p_c.value = x0, A, Bm, c
        t0 = time.perf_counter()
        try:
            self._problem.solve(solver=self.solver, verbose=self.config.verbose, warm_start=False)
        except Exception as exc:  # noqa: BLE001 - any solver failure falls back, never raises
            return f"error: {type(exc).__name__}: {exc}"[:200], None, math.nan, time.perf_counter() - t0
        dt = time.perf_counter() - t0
        st = str(self._problem.status)
        if st != "optimal":
            return st, None, math.nan, dt
        xv, uv = self._vars[0].value, self._vars[1].value
        if xv is None or uv is None or not (np.isfinite(xv).all() and np.isfinite(uv).all()):
            return "nonfinite_solution", None, math.nan, dt
        return st, uv[0].copy(), self._plan_reward(xv, uv, wx, wu), dt

    def _plan_reward(self, xv: np.ndarray, uv: np.ndarray, wx: np.ndarray, wu: np.ndarray) -> float:
        if self.model.reward_kind == "l1":
            return float((np.abs(xv[1:]) @ wx).sum() + (np.abs(uv) @ wu).sum())
        return float((xv[1:] ** 2 @ wx).sum() + (uv ** 2 @ wu).sum())

    def config_dict(self) -> dict:
        """Every setting as plain data (written into logs)."""
        d = {"class": type(self).__name__, **asdict(self.config), "resolved_solver": self.solver,
             "reward": self.model.reward_kind}
        return d

    def __repr__(self) -> str:
        return f"MPC(model={type(self.model).__name__}, config={self.config!r})"
