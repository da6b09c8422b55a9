"""The planner contract shared by MCTS-DPW, MPC and the roll-out controller."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import torch
from torch import Tensor

from ..belief import Belief

__all__ = ["Planner", "PlanResult"]


@dataclass(frozen=True)
class PlanResult:
    """What one planning call returns, for B beliefs.

    Attributes:
        action: Tensor  # (B, U) the action to apply, inside [-u_max, u_max]
        value: Tensor   # (B,) the planner's estimate of the value of acting so (NaN where it has none)
        info: per-row statistics as tensors with leading dimension B (planner specific; MCTS: root
            children actions (B, Ka, U), q (B, Ka), n (B, Ka), tree_size (B,), max_depth (B,); MPC: objective
            (B,), status codes (B,), fallback (B,) bool), plus ``plan_time_s`` (float, whole batch).
    """

    action: Tensor  # (B, U)
    value: Tensor  # (B,)
    info: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Planner(Protocol):
    """Anything that maps a batch of beliefs to actions.

    ``plan(belief, *, generator)`` must return a :class:`PlanResult` whose ``action`` is (B, U), finite and
    inside the model's action box; it must not modify ``belief``. Randomness comes only from ``generator``
    (a ``torch.Generator``), so the same generator state gives the same result. ``row_ids`` (B,) names the
    rows for per-row random streams: row j planned alone with ``row_ids=[j]`` equals row j of the batch.
    ``config_dict()`` returns every setting as plain data (written into logs). A planner that keeps state
    between calls (:class:`~torchbamdp.planners.PathwiseMPC`'s warm starts) offers ``reset()``, which forgets
    it: ``simulate`` calls it at the start of each run, ``check_planner`` before each checked call.
    """

    def plan(self, belief: Belief, *, generator: torch.Generator | None = None,
             row_ids: Tensor | None = None) -> PlanResult: ...

    def config_dict(self) -> dict: ...
