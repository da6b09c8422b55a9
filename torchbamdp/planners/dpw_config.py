"""``DPWConfig``: every hyperparameter of the MCTS-DPW planner, with the paper's presets."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

__all__ = ["DPWConfig", "ROOT_ACTION_RULES"]

ROOT_ACTION_RULES = ("max_q", "most_visited")


@dataclass(frozen=True)
class DPWConfig:
    """Settings of :class:`~torchbamdp.planners.MCTSDPW` (MCTS.jl's ``DPWSolver`` semantics).

    Attributes:
        n_iterations: simulations per tree and planning call (n). Default 2000 (Table I, 1D).
        depth: maximum tree depth; a roll-out runs for the remaining depth. Default 20.
        exploration: UCB constant c in Q + c sqrt(log N(b) / N(b, a)). Default 300 (1D).
        k_action, alpha_action: action widening: a new action is drawn at a belief node when
            #actions <= k_action * N(b)^alpha_action. Default 8, 0.2.
        k_state, alpha_state: state widening: a new child belief is generated for (b, a) when it has none
            or #children <= k_state * N(b, a)^alpha_state; otherwise an existing child is revisited,
            drawn uniformly among the generated transitions. Default 8, 0.2.
        discount: gamma of the discounted returns. Default 0.99 (the paper's code).
        time_budget_s: stop adding simulations once this much wall time is spent (checked between waves;
            at least one wave runs). ``None``: no budget.
        root_action: ``"max_q"`` (MCTS.jl: the root action of largest Q among those visited) or
            ``"most_visited"``.
        rollout_kp, rollout_kd: gains of the roll-out position controller
            u = clip(-K_p p_hat - K_d v_hat) per actuated axis (Table I: K_p = 4 in 1D, 8 planar; K_d = 0).
        rollout_depth: roll-out length; ``None`` (default, the paper): the remaining tree depth.
        simulations_in_flight: W, simulations per tree whose expansion and roll-out are batched together.
            1 (default) is MCTS.jl's exact one-at-a-time semantics. With W > 1, W descents run one after
            another on the current statistics, counting in-flight visits in N (as WU-UCT does) while Q
            averages completed returns only; the W new children and their roll-outs are then computed as
            one batch and backed up. A child still in flight cannot be revisited.

    The action generator draws uniformly in the box [-u_max, u_max]^U; all Ka candidate actions of a node
    are drawn when the node is created and unlocked in order (same distribution, static shapes).
    """

    n_iterations: int = 2000
    depth: int = 20
    exploration: float = 300.0
    k_action: float = 8.0
    alpha_action: float = 0.2
    k_state: float = 8.0
    alpha_state: float = 0.2
    discount: float = 0.99
    time_budget_s: float | None = None
    root_action: str = "max_q"
    rollout_kp: float | tuple[float, ...] = 4.0
    rollout_kd: float | tuple[float, ...] = 0.0
    rollout_depth: int | None = None
    simulations_in_flight: int = 1

    def __post_init__(self) -> None:
        def bad(field: str, expected: str) -> None:
            raise ValueError(f"DPWConfig.{field}: expected {expected}, got {getattr(self, field)!r}")

        for f in ("n_iterations", "depth", "simulations_in_flight"):
            v = getattr(self, f)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                bad(f, "an integer >= 1")
        for f in ("exploration", "k_action", "k_state"):
            v = getattr(self, f)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                bad(f, "a finite number >= 0")
        for f in ("alpha_action", "alpha_state"):
            v = getattr(self, f)
            if not isinstance(v, (int, float)) or not 0 <= v <= 1:
                bad(f, "a number in [0, 1]")
        if not isinstance(self.discount, (int, float)) or not 0 <= self.discount <= 1:
            bad("discount", "a number in [0, 1]")
        if self.time_budget_s is not None and not (self.time_budget_s > 0):
            bad("time_budget_s", "None or a positive number of seconds")
        if self.root_action not in ROOT_ACTION_RULES:
            bad("root_action", f"one of {ROOT_ACTION_RULES}")
        if self.rollout_depth is not None and (not isinstance(self.rollout_depth, int) or self.rollout_depth < 0):
            bad("rollout_depth", "None or an integer >= 0")

    @property
    def action_slots(self) -> int:
        """Ka = ceil(k_action * n^alpha_action) + 1: the most actions a node can get."""
        return math.ceil(self.k_action * self.n_iterations ** self.alpha_action) + 1

    @property
    def child_slots(self) -> int:
        """Ks = ceil(k_state * n^alpha_state) + 1: the most children an action edge can get."""
        return math.ceil(self.k_state * self.n_iterations ** self.alpha_state) + 1

    def replace(self, **changes) -> "DPWConfig":
        return replace(self, **changes)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def paper_1d(cls, **changes) -> "DPWConfig":
        """Table I, 1D: c = 300, k = 8, alpha = 0.2 (actions and states), depth 20, n = 2000, gain 4."""
        return replace(cls(n_iterations=2000, depth=20, exploration=300.0, rollout_kp=4.0), **changes)

    @classmethod
    def paper_planar(cls, n_iterations: int = 100, **changes) -> "DPWConfig":
        """Table I, planar: c = 100, k = 8, alpha = 0.2, depth 20, n in {10, 100}, gain 8."""
        return replace(cls(n_iterations=n_iterations, depth=20, exploration=100.0, rollout_kp=8.0), **changes)
