"""A differentiable objective: the expected discounted return of a policy run from a batch of beliefs."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import Tensor

from ..belief import Belief
from ..belief_mdp import BeliefMDP, sample_gaussian
from ..filters.ekf import EKF
from ..models.base import Model
from ..random import RowRNG

__all__ = ["Objective", "ObjectiveConfig", "MODES"]

MODES = ("belief", "closed_loop")
_TAG_OBJECTIVE, _TAG_TRUE, _TAG_PROC, _TAG_MEAS = 31, 32, 33, 34


@dataclass(frozen=True)
class ObjectiveConfig:
    """Settings of :class:`Objective`.

    Attributes:
        mode: ``"belief"`` (default): the policy runs through G, the belief MDP, and earns the reward at the
            belief mean, which is what the tree's roll-outs estimate. ``"closed_loop"``: the true parameters
            are drawn from each start belief, the true system moves with its own process and measurement
            noise, the EKF follows it and the reward is earned on the true state, which is what a real run
            sees.
        horizon: steps per roll-out (default 20, the planner's depth).
        discount: gamma (default 0.99, the planner's discount).
        smooth: use the tanh surrogate of the action saturation (default True, for tuning). Evaluations
            (``tune``'s validation, the benchmark) set it False and use the real clip.
    """

    mode: str = "belief"
    horizon: int = 20
    discount: float = 0.99
    smooth: bool = True

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"ObjectiveConfig.mode: expected one of {MODES}, got {self.mode!r}")
        if not (isinstance(self.horizon, int) and self.horizon >= 1):
            raise ValueError(f"ObjectiveConfig.horizon: expected an integer >= 1, got {self.horizon!r}")
        if not (isinstance(self.discount, (int, float)) and 0 < self.discount <= 1):
            raise ValueError(f"ObjectiveConfig.discount: expected a number in (0, 1], got {self.discount!r}")


class Objective:
    """J(theta) = E[sum_t gamma^t r_t] of a policy from a batch of start beliefs, differentiable in theta.

    The gradient is pathwise (reparametrisation): every random draw is a standard normal addressed by a
    :class:`~torchbamdp.RowRNG` tag, so for fixed draws the return is a deterministic function of the
    policy's parameters, through the policy, the dynamics, the EKF (autograd Jacobians with
    ``create_graph``) and the belief sampling (a Cholesky factor of the covariance). Pass the same ``rng``
    to evaluate several parameter values on the same draws (common random numbers); ``tune`` draws fresh
    ones at every optimiser step.

    What is not smooth, and what that does to the gradient:

    * the action saturation at ``u_max``: the clip passes no gradient where it is active. With
      ``smooth=True`` (tuning) the policy uses u_max * tanh(u / u_max) instead; evaluate with the clip.
    * parameter bounds: sampled parameters are held at their lower bound (``clamp_params``, gradient 0 in
      the clamped direction) and the EKF's bound projection switches on where an estimate crosses the bound;
      both are kinks: the gradient is one-sided there and finite differences across them disagree.
    * a diverged EKF row (non-finite or non-PSD belief) stops earning reward from that step on, as in the
      tree; a NaN that reaches the loss makes that optimiser step's gradient non-finite (``tune`` skips it).
    * the reward's |x| (L1) is a kink at 0 only, met with probability 0 under continuous noise.

    Args:
        model: the model of the filter and of G (``scenario.make_model()``).
        config: :class:`ObjectiveConfig`.
        truth: the true system for ``mode="closed_loop"`` (default: ``model``, its process noise on x only,
            no parameter drift); ``Scenario.make_model(for_filter=False)``.
        filter: the EKF (default ``EKF(model)``).
        start: default start beliefs (a pool ``tune`` draws from), e.g. ``scenario.initial_belief(1)``.
    """

    def __init__(self, model: Model, config: ObjectiveConfig | None = None, *, truth: Model | None = None,
                 filter: EKF | None = None, start: Belief | None = None) -> None:
        self.model = model
        self.config = config or ObjectiveConfig()
        self.truth = truth if truth is not None else model
        self.mdp = BeliefMDP(model, filter)
        self.start = start

    @classmethod
    def for_scenario(cls, scenario, config: ObjectiveConfig | None = None, **kwargs) -> "Objective":
        """The objective of a :class:`~torchbamdp.Scenario`: its filter model, its true system and its prior
        as the default start beliefs."""
        return cls(scenario.make_model(), config, truth=scenario.make_model(for_filter=False),
                   start=scenario.initial_belief(1), **kwargs)

    @property
    def transitions_per_row(self) -> int:
        """Belief transitions (EKF steps) simulated per start belief: the horizon."""
        return self.config.horizon

    def returns(self, policy, belief: Belief, rng: RowRNG, *, smooth: bool | None = None) -> Tensor:
        """(B,) discounted returns of ``policy`` from ``belief`` (B, S) on the draws of ``rng`` (B rows).

        ``policy`` is anything with ``action(mean (B, S), cov (B, S, S), *, smooth) -> (B, U)``; a policy with
        ``time_indexed = True`` (a plan over the steps, :class:`~torchbamdp.planners.PathwiseMPC`'s) is called
        with the step too, ``action(mean, cov, smooth=smooth, t=t)``, t = 0 .. horizon - 1.
        """
        cfg = self.config
        smooth = cfg.smooth if smooth is None else smooth
        m = self.model
        if belief.dim != m.s_dim:
            raise ValueError(f"belief.mean: expected shape (B, {m.s_dim}), got {tuple(belief.mean.shape)}")
        if rng.batch_size != belief.batch_size:
            raise ValueError(f"rng: expected {belief.batch_size} rows like the belief, got {rng.batch_size}")
        mean, cov = belief.mean, belief.cov
        B = belief.batch_size
        ret = torch.zeros(B, dtype=mean.dtype, device=mean.device)
        alive = torch.ones(B, dtype=torch.bool, device=mean.device)
        disc = 1.0
        f = self.mdp.filter
        if cfg.mode == "closed_loop":
            tr = self.truth
            s = m.clamp_params(sample_gaussian(mean, cov, rng, (_TAG_OBJECTIVE, _TAG_TRUE)))
            X = m.x_dim
            q = tr.process_noise_std
            rstd = tr.measurement_noise_std
            meas = bool((rstd > 0).any())
        by_step = bool(getattr(policy, "time_indexed", False))
        for t in range(cfg.horizon):
            u = policy.action(mean, cov, smooth=smooth, t=t) if by_step else policy.action(mean, cov, smooth=smooth)
            if cfg.mode == "belief":
                nm, nc, r = self.mdp._generate(mean, cov, u, rng, (_TAG_OBJECTIVE, t))
            else:
                r = tr.reward(s, u)
                sx = tr.dynamics(s, u)
                s = torch.cat([sx[:, :X] + q * rng.normal((_TAG_OBJECTIVE, _TAG_PROC, t), X, dtype=mean.dtype),
                               sx[:, X:]], -1)
                o = tr.observe(s, u)
                if meas:
                    o = o + rstd * rng.normal((_TAG_OBJECTIVE, _TAG_MEAS, t), m.z_dim, dtype=mean.dtype)
                pm, pc = f._predict(mean, cov, u)
                nm, nc, _ = f._update(pm, pc, u, o)
            ret = ret + torch.where(alive, disc * r, torch.zeros_like(r))
            ok = torch.isfinite(nm).all(1) & torch.isfinite(nc).flatten(1).all(1)
            alive = alive & ok
            mean = torch.where(alive.unsqueeze(1), nm, mean)
            cov = torch.where(alive.view(-1, 1, 1), nc, cov)
            disc *= cfg.discount
        return ret

    def loss(self, policy, belief: Belief, rng: RowRNG, *, smooth: bool | None = None) -> Tensor:
        """The scalar to minimise: minus the mean discounted return."""
        return -self.returns(policy, belief, rng, smooth=smooth).mean()

    def config_dict(self) -> dict:
        return {"class": type(self).__name__, **asdict(self.config), "filter": self.mdp.filter.config_dict()}

