"""``check_planner``: a conformance checker for planners, in the spirit of Gymnasium's ``check_env``."""

from __future__ import annotations

import torch

from ..belief import Belief
from .base import PlanResult

__all__ = ["check_planner"]


def check_planner(planner, belief: Belief, *, seed: int = 0) -> PlanResult:
    """Check the :class:`~torchbamdp.planners.Planner` contract on ``belief`` and return one result.

    Checks: ``plan`` returns a ``PlanResult`` with a finite (B, U) action inside the model's box and a (B,)
    value; ``belief`` is left unchanged; the same generator seed gives the same action; row 0 planned alone
    (``row_ids=[0]``) equals row 0 of the batch; ``config_dict()`` is a dict. A planner with ``reset()``
    (state kept between calls) is reset before each of these calls.

    Raises:
        AssertionError: naming the first broken rule.
    """
    name = type(planner).__name__
    model = planner.model
    mean0, cov0 = belief.mean.clone(), belief.cov.clone()
    reset = planner.reset if callable(getattr(planner, "reset", None)) else (lambda: None)
    reset()
    res = planner.plan(belief, generator=torch.Generator().manual_seed(seed))
    B, U = belief.batch_size, model.u_dim
    assert isinstance(res, PlanResult), f"{name}.plan must return a PlanResult, got {type(res).__name__}"
    assert res.action.shape == (B, U), f"{name}: action must be ({B}, {U}), got {tuple(res.action.shape)}"
    assert res.value.shape == (B,), f"{name}: value must be ({B},), got {tuple(res.value.shape)}"
    assert bool(torch.isfinite(res.action).all()), f"{name}: action must be finite"
    assert bool((res.action.abs() <= model.u_max * (1 + 1e-12)).all()), f"{name}: action must be within u_max"
    assert torch.equal(belief.mean, mean0) and torch.equal(belief.cov, cov0), f"{name}: plan modified the belief"
    reset()
    again = planner.plan(belief, generator=torch.Generator().manual_seed(seed))
    assert torch.equal(again.action, res.action), f"{name}: the same seed must give the same action"
    reset()
    one = planner.plan(belief[0], generator=torch.Generator().manual_seed(seed), row_ids=torch.tensor([0]))
    assert torch.allclose(one.action, res.action[:1], rtol=1e-9, atol=1e-9), \
        f"{name}: row 0 alone must equal row 0 of the batch"
    assert isinstance(planner.config_dict(), dict), f"{name}: config_dict() must return a dict"
    return res
