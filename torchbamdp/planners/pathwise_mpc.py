"""Stochastic MPC through the belief: a plan optimised by pathwise gradients over sampled futures of G.

At every call, for each of B beliefs, a plan over H steps is improved by a few Adam steps on the expected
discounted return over M sampled futures of the belief MDP G (:class:`~torchbamdp.BeliefMDP`, through
:class:`~torchbamdp.tuning.Objective`): parameters and states drawn from the belief, process and measurement
noise drawn, the filter updating the belief along each future, so the plan is scored on what it will learn.
Every draw is a standard normal addressed by a :class:`~torchbamdp.RowRNG` tag and the same draws serve every
iteration of a call (common random numbers), so the objective is a deterministic, differentiable function of
the plan and the gradient is pathwise. Unlike the certainty-equivalent :class:`~torchbamdp.planners.MPC` it
sees the noise, the parameter uncertainty and the information the future observations bring.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import torch
from torch import Tensor

from ..belief import Belief
from ..belief_mdp import BeliefMDP
from ..models.base import Model
from ..random import RowRNG
from .base import PlanResult
from .rollout import PositionController, saturate

__all__ = ["PathwiseMPC", "PathwiseMPCConfig", "PARAMETRIZATIONS", "FUTURE_MODES"]

PARAMETRIZATIONS = ("offsets", "open_loop")
"""What the plan holds: offsets added to a feedback policy of the belief, or the actions themselves."""

FUTURE_MODES = ("belief", "closed_loop")
"""How a future is simulated (:class:`~torchbamdp.tuning.ObjectiveConfig` ``mode``)."""


_ADAM_BETAS, _ADAM_EPS = (0.9, 0.999), 1e-8


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class PathwiseMPCConfig:
    """Settings of :class:`PathwiseMPC`.

    Attributes:
        horizon: H, steps of the plan and of every sampled future (default 20, the MCTS depth and the MPC
            horizon of Table I). Integer >= 1.
        futures: M, sampled futures per tree and call (default 16). Integer >= 1.
        optimizer_steps: Adam steps per call (default 10). Integer >= 0 (0: the start plan, scored only).
        lr: Adam's step size in units of ``u_max`` (the plan is stored divided by ``u_max``, so one step
            moves an action by about ``lr * u_max``; default 0.05). Finite number > 0.
        discount: gamma of the return (default 0.99, the planners'). Number in (0, 1].
        parametrization: ``"offsets"`` (default): the plan is an offset sequence d_t added to a feedback policy
            of the belief, u_t = sat(pi(b_t) + d_t), so along each future the action reacts to what that
            future's belief has learned; d = 0 is the policy itself (the cold start). ``"open_loop"``: the
            plan is the action sequence, u_t = sat(d_t), the same along every future (cold start: zeros).
        smooth: the saturation inside the optimised objective: True (default) the surrogate
            u_max * tanh(v / u_max) (:func:`~torchbamdp.planners.rollout.saturate`), which passes gradient
            where the clip passes none; False the clip. The executed action is always the real clip of the
            first raw action, clip(pi(b) + d_0) (offsets, the policy with its clip) or clip(d_0) (open loop).
        warm_start: start each row from its previous plan shifted by one step (default True): kept per row
            id, the last step filled with 0 (offsets: the policy) or a copy of the last action (open loop).
            Rows whose id has no stored plan start cold; the store holds the rows of the last call only, so
            a change of B or of the row ids cold-starts the new ids and forgets the absent ones.
            :meth:`PathwiseMPC.reset` clears it (``simulate`` calls it at the start of every run).
        mode: how a future is simulated: ``"belief"`` (default): through G, the reward at the belief mean, as
            the tree's roll-outs; ``"closed_loop"``: true parameters drawn once per future from the belief, the
            true system moving with its own noise, the filter following it, the reward on the true state
            (:class:`~torchbamdp.tuning.ObjectiveConfig`).
        learn_params: True (default): the futures' filter learns the parameters as the closed loop's does.
            False: the information ablation, futures whose belief never learns the parameters
            (``BeliefMDP(learn_params=False)``, ``mode="belief"`` only); planning-to-learn minus it is the value
            of planning to learn.
        seed: where the futures' draws come from: None (default) one seed drawn from the ``generator`` given
            to ``plan`` per call (so every call sees new futures, and one generator seed gives one run); an
            integer: the same futures at every call, whatever the generator (integer >= 0).
    """

    horizon: int = 20
    futures: int = 16
    optimizer_steps: int = 10
    lr: float = 0.05
    discount: float = 0.99
    parametrization: str = "offsets"
    smooth: bool = True
    warm_start: bool = True
    mode: str = "belief"
    learn_params: bool = True
    seed: int | None = None

    def __post_init__(self) -> None:
        for name, low in (("horizon", 1), ("futures", 1), ("optimizer_steps", 0)):
            v = getattr(self, name)
            if not _is_int(v) or v < low:
                raise ValueError(f"{name}: expected an integer >= {low}, got {v!r}")
        if not _is_num(self.lr) or self.lr <= 0:
            raise ValueError(f"lr: expected a finite number > 0, got {self.lr!r}")
        object.__setattr__(self, "lr", float(self.lr))
        if not _is_num(self.discount) or not 0 < self.discount <= 1:
            raise ValueError(f"discount: expected a number in (0, 1], got {self.discount!r}")
        object.__setattr__(self, "discount", float(self.discount))
        if self.parametrization not in PARAMETRIZATIONS:
            raise ValueError(f"parametrization: expected one of {PARAMETRIZATIONS}, got {self.parametrization!r}")
        if not isinstance(self.learn_params, bool):
            raise ValueError(f"learn_params: expected true or false, got {self.learn_params!r}")
        if not self.learn_params and self.mode != "belief":
            raise ValueError(f"learn_params: False (the information ablation) needs mode 'belief', got mode "
                             f"{self.mode!r}")
        for name in ("smooth", "warm_start"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: expected true or false, got {getattr(self, name)!r}")
        if self.mode not in FUTURE_MODES:
            raise ValueError(f"mode: expected one of {FUTURE_MODES}, got {self.mode!r}")
        if self.seed is not None and (not _is_int(self.seed) or self.seed < 0):
            raise ValueError(f"seed: expected None or an integer >= 0, got {self.seed!r}")

    def replace(self, **changes) -> "PathwiseMPCConfig":
        """A copy with ``changes`` (checked again)."""
        return replace(self, **changes)


@dataclass(frozen=True, eq=False)
class _MemoRNG(RowRNG):
    """A RowRNG that keeps the normals it has drawn: a call's iterations reuse the same draws (common random
    numbers) without hashing them again. Equal to the RowRNG of the same keys, draw for draw."""

    memo: dict = field(default_factory=dict, repr=False)

    def normal(self, tag: tuple[int, ...], *tail: int, dtype: torch.dtype = torch.float64) -> Tensor:
        key = (tuple(tag), tail, dtype)
        z = self.memo.get(key)
        if z is None:
            z = self.memo[key] = super().normal(tag, *tail, dtype=dtype)
        return z


class _Plan:
    """A plan as a time-indexed policy for :meth:`Objective.returns`: u_t = sat(pi(b_t) + d_t) or sat(d_t).

    d: Tensor  # (R, H, U) action units
    """

    time_indexed = True

    def __init__(self, d: Tensor, base, u_max: Tensor) -> None:
        self.d, self.base, self.u_max = d, base, u_max

    def action(self, mean: Tensor, cov: Tensor, *, smooth: bool = False, t: int = 0) -> Tensor:
        v = self.d[:, t]
        if self.base is not None:
            v = self.base.action(mean, cov, smooth=smooth) + v
        return saturate(v, self.u_max, smooth=smooth)


class PathwiseMPC:
    """Stochastic MPC on beliefs: at each call, a gradient-optimised plan over sampled futures of G.

    For each belief row b (B trees, rows independent) the plan w (H, U) (actions or policy offsets divided by
    ``u_max``, :class:`PathwiseMPCConfig` ``parametrization``) maximises

        J(w) = (1/M) sum_k sum_{t<H} gamma^t r_t^(k),

    the discounted return of M futures simulated by :class:`~torchbamdp.tuning.Objective` (G with the
    filter's update, or the closed loop), each future on its own :class:`~torchbamdp.RowRNG` stream keyed by
    (the call's seed, row id, future index): row i's plan depends only on its belief, its id, its warm start
    and the seed, never on the other rows or on B. The draws are the same at every iteration of a call
    (common random numbers), so J is a deterministic function of w, differentiated pathwise through the
    policy, the dynamics, the filter and the belief sampling. ``optimizer_steps`` Adam steps (loss: minus the
    sum over rows of J, so a row's gradient does not depend on B) run from the start plan (the warm start or
    the cold start); every iterate, the last included, is scored on the call's draws and each row keeps its
    best, so the returned plan never scores below the start plan on those draws. A row whose gradient is
    not finite skips that step (plan and Adam moments unchanged).

    Returns the first action of the best plan, clipped to the box (see ``smooth``); ``value`` is its J (the
    optimised estimate of the expected return, NaN-free unless every iterate scored NaN). ``info``:
    ``objective`` (B,) = value (logged), ``objective_first`` (B,) the start plan's J, ``objective_last`` (B,)
    the last iterate's J, ``best_iteration`` (B,) int64 (0: the start plan), ``plan`` (B, H, U) the best plan
    in action units (actions or offsets), ``warm_started`` (B,) bool, ``iterations`` (int, the Adam steps),
    ``plan_time_s``.

    Args:
        model: the system (the model of G and of the policy).
        config: :class:`PathwiseMPCConfig`.
        filter: the filter of G (default ``EKF(model)``); pass the run's (``scenario.make_filter(model)``).
        policy: the feedback policy of ``parametrization="offsets"``: anything with ``action(mean (B, S),
            cov (B, S, S), *, smooth) -> (B, U)`` inside the box, e.g. a tuned
            :class:`~torchbamdp.planners.BeliefFeedbackPolicy` (default: the paper's roll-out
            :class:`~torchbamdp.planners.PositionController`, K_p = 4 in 1D, 8 planar). The planner keeps a
            copy with its parameters frozen (no gradient flows into them). Unused with ``"open_loop"``.
    """

    def __init__(self, model: Model, config: PathwiseMPCConfig | None = None, *, filter=None, policy=None) -> None:
        from ..tuning.objective import Objective, ObjectiveConfig  # noqa: PLC0415 (tuning imports planners)

        if not isinstance(model, Model):
            raise ValueError(f"model: expected a torchbamdp Model, got {type(model).__name__}")
        config = PathwiseMPCConfig() if config is None else config
        if not isinstance(config, PathwiseMPCConfig):
            raise ValueError(f"config: expected a PathwiseMPCConfig, got {type(config).__name__}")
        if policy is None:
            from .presets import preset_for

            policy = PositionController(model, preset_for(model).gain)
        elif not callable(getattr(policy, "action", None)):
            raise ValueError(f"policy: expected a belief policy with action(mean, cov, *, smooth), got "
                             f"{type(policy).__name__}")
        if isinstance(policy, torch.nn.Module):
            policy = copy.deepcopy(policy).requires_grad_(False)
        self.model = model
        self.config = config
        self.policy = policy
        self.objective = Objective(model, ObjectiveConfig(mode=config.mode, horizon=config.horizon,
                                                          discount=config.discount, smooth=config.smooth),
                                   filter=filter)
        if not config.learn_params:  # the information ablation: futures that never learn the parameters
            self.objective.mdp = BeliefMDP(model, self.objective.mdp.filter, learn_params=False)
        self.mdp: BeliefMDP = self.objective.mdp
        self._store: dict[int, Tensor] = {}  # row id -> (H, U) the last call's best plan (scaled by u_max)

    def reset(self) -> None:
        """Forget the stored plans: every row of the next call starts cold."""
        self._store = {}

    # ----- the objective -------------------------------------------------------------------------------
    def futures_rng(self, batch: int, *, generator: torch.Generator | None = None,
                    row_ids: Tensor | None = None) -> RowRNG:
        """The RowRNG of a call's B * M futures (row i's future k on row i * M + k), keyed as ``plan`` keys
        them: one seed drawn from ``generator`` (or from ``config.seed``), mixed with row id * M + k."""
        M = self.config.futures
        ids = torch.arange(batch, dtype=torch.int64) if row_ids is None else row_ids.to(torch.int64).cpu()
        gen = torch.Generator().manual_seed(self.config.seed) if self.config.seed is not None else generator
        fut = ids.repeat_interleave(M) * M + torch.arange(M, dtype=torch.int64).repeat(batch)
        return RowRNG.from_generator(gen, batch * M, row_ids=fut, device=self.model.device)

    def returns(self, belief: Belief, plan: Tensor, rng: RowRNG) -> Tensor:
        """J (B,): the mean over the M futures of ``rng`` (:meth:`futures_rng`) of the discounted return of
        ``plan`` (B, H, U) in action units from ``belief`` (B, S), as ``plan`` scores its iterates."""
        M = self.config.futures
        start = Belief(belief.mean.repeat_interleave(M, 0), belief.cov.repeat_interleave(M, 0))
        return self._returns(plan / self.model.u_max, start, rng)

    def _returns(self, w: Tensor, start: Belief, rng: RowRNG) -> Tensor:
        """J (B,) of the scaled plan w (B, H, U) from the expanded start beliefs (B * M, S)."""
        M = self.config.futures
        base = self.policy if self.config.parametrization == "offsets" else None
        d = (w * self.model.u_max).repeat_interleave(M, 0)
        return self.objective.returns(_Plan(d, base, self.model.u_max), start, rng).view(-1, M).mean(1)

    # ----- planning ------------------------------------------------------------------------------------
    def _start_plan(self, ids: list[int], dtype: torch.dtype, device) -> tuple[Tensor, Tensor]:
        """(w0 (B, H, U), warm (B,) bool): each row's stored plan shifted by one step, or the cold start 0."""
        cfg, U = self.config, self.model.u_dim
        w0 = torch.zeros(len(ids), cfg.horizon, U, dtype=dtype, device=device)
        warm = torch.zeros(len(ids), dtype=torch.bool)
        if not cfg.warm_start:
            return w0, warm
        for i, rid in enumerate(ids):
            prev = self._store.get(rid)
            if prev is None:
                continue
            fill = prev[-1:] if cfg.parametrization == "open_loop" else torch.zeros_like(prev[-1:])
            w0[i] = torch.cat([prev[1:], fill], 0)
            warm[i] = True
        return w0, warm

    def _adam(self, g: Tensor, m1: Tensor, m2: Tensor, n: int) -> tuple[Tensor, Tensor, Tensor]:
        """Adam's n-th step (Kingma and Ba, 2015; beta 0.9 / 0.999, eps 1e-8) for the gradient g (B, H, U) of the
        loss: (new first moment, new second moment, the step to subtract). Written out entry by entry (no
        torch.optim: importing it pulls in torch._dynamo, seconds per process), so a row's steps depend on its
        own gradients only."""
        b1, b2 = _ADAM_BETAS
        m1 = b1 * m1 + (1 - b1) * g
        m2 = b2 * m2 + (1 - b2) * (g * g)
        mhat = m1 / (1 - b1 ** n)
        vhat = m2 / (1 - b2 ** n)
        return m1, m2, self.config.lr * mhat / (torch.sqrt(vhat) + _ADAM_EPS)

    def plan(self, belief: Belief, *, generator: torch.Generator | None = None,
             row_ids: Tensor | None = None) -> PlanResult:
        """The first action of each row's optimised plan (see the class docstring).

        Args:
            belief: (B, S) beliefs (not modified).
            generator: the source of the futures' seed (``config.seed=None``); None: nondeterministic.
            row_ids: Tensor  # (B,) distinct integer ids of the rows (default 0..B-1): their random streams and
                their warm starts.
        """
        t0 = time.perf_counter()
        m, cfg = self.model, self.config
        if not isinstance(belief, Belief):
            raise ValueError(f"belief: expected a torchbamdp Belief, got {type(belief).__name__}")
        belief.validate(s_dim=m.s_dim)
        B = belief.batch_size
        if row_ids is not None:
            if not isinstance(row_ids, Tensor) or row_ids.shape != (B,) or row_ids.is_floating_point():
                raise ValueError(f"row_ids: expected an integer tensor of shape ({B},), got "
                                 f"{tuple(row_ids.shape) if isinstance(row_ids, Tensor) else type(row_ids).__name__}")
            if torch.unique(row_ids).numel() != B:
                raise ValueError(f"row_ids: expected distinct ids, got {row_ids.tolist()}")
        ids = list(range(B)) if row_ids is None else [int(i) for i in row_ids.tolist()]
        rng = _MemoRNG(self.futures_rng(B, generator=generator, row_ids=row_ids).keys)
        mean, cov = belief.mean.detach(), belief.cov.detach()
        M = cfg.futures
        start = Belief(mean.repeat_interleave(M, 0), cov.repeat_interleave(M, 0))
        w0, warm = self._start_plan(ids, mean.dtype, mean.device)
        w = w0.clone().requires_grad_(True)
        m1, m2 = torch.zeros_like(w0), torch.zeros_like(w0)  # Adam's moments
        best_j = torch.full((B,), -math.inf, dtype=mean.dtype, device=mean.device)
        best_w = w0.clone()
        best_it = torch.zeros(B, dtype=torch.int64)
        first = last = best_j
        for k in range(cfg.optimizer_steps + 1):
            j = self._returns(w, start, rng)  # (B,), with the graph on every iterate: one code path for all B
            jd = j.detach()
            better = jd > best_j  # NaN never improves
            best_j = torch.where(better, jd, best_j)
            best_w = torch.where(better.view(-1, 1, 1), w.detach(), best_w)
            best_it = torch.where(better.cpu(), torch.full_like(best_it, k), best_it)
            if k == 0:
                first = jd
            last = jd
            if k == cfg.optimizer_steps:
                break
            (g,) = torch.autograd.grad(-j.sum(), w)
            ok = torch.isfinite(g).flatten(1).all(1).view(-1, 1, 1)  # a row with a non-finite gradient skips
            n1, n2, step = self._adam(torch.where(ok, g, torch.zeros_like(g)), m1, m2, k + 1)
            m1, m2 = torch.where(ok, n1, m1), torch.where(ok, n2, m2)
            w = (w.detach() - torch.where(ok, step, torch.zeros_like(step))).requires_grad_(True)
        with torch.no_grad():
            d0 = best_w[:, 0] * m.u_max  # (B, U)
            v0 = d0 if cfg.parametrization == "open_loop" else self.policy.action(mean, cov, smooth=False) + d0
            u = saturate(v0, m.u_max)
            u = torch.where(torch.isfinite(u), u, torch.zeros_like(u))
        if cfg.warm_start:
            self._store = {rid: best_w[i].clone() for i, rid in enumerate(ids)}
        info: dict[str, Any] = {
            "objective": best_j.clone(), "objective_first": first, "objective_last": last,
            "best_iteration": best_it, "plan": best_w * m.u_max, "warm_started": warm,
            "iterations": cfg.optimizer_steps, "plan_time_s": time.perf_counter() - t0,
        }
        return PlanResult(action=u, value=best_j, info=info)

    def config_dict(self) -> dict:
        """Every setting as plain data (written into logs)."""
        pol = self.policy.config_dict() if callable(getattr(self.policy, "config_dict", None)) else \
            {"class": type(self.policy).__name__}
        return {"class": type(self).__name__, **asdict(self.config), "policy": pol,
                "filter": self.mdp.filter.config_dict()}

    def __repr__(self) -> str:
        return f"PathwiseMPC(model={type(self.model).__name__}, config={self.config!r})"
