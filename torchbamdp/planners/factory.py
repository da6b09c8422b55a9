"""Planners by name: ``make_planner`` (the model's Table I preset, the batched mode's default W)."""

from __future__ import annotations

from typing import Any

from ..models.base import Model
from .mcts_dpw import MCTSDPW
from .mpc import MPC, MPCConfig
from .pathwise_mpc import PathwiseMPC, PathwiseMPCConfig
from .presets import preset_for
from .rollout import PositionController

__all__ = ["PLANNERS", "IN_FLIGHT_DIVISOR", "IN_FLIGHT_MAX", "default_in_flight", "make_planner"]

PLANNERS = ("mcts", "mpc", "rollout", "pathwise-mpc")



IN_FLIGHT_DIVISOR = 20
"""The batched mode's default: W = max(1, min(n // IN_FLIGHT_DIVISOR, IN_FLIGHT_MAX)) simulations in flight."""

IN_FLIGHT_MAX = 20
"""The batched mode's largest default W. Measured at n = 2000 (1D, sigma 1, 10 paired trials x 100 steps,
``scripts/paired_closed_loop.py``; docs/results.md, "Batched MCTS (default W) against exact (W = 1)"):
against exact W = 1, W = 20 collected -109 +- 157 (within one standard error), W = 50 -218 +- 120 (1.8 SE),
W = 100 (n // 20) -486 +- 216; waves growing to 100 (``DPWConfig.wave_growth`` 0.1-0.5) -341 to -554.
Below n = 400 the default is n // 20 (n = 100: W = 5 was within one SE of W = 1)."""

def default_in_flight(n_iterations: int) -> int:
    """The default number of MCTS simulations in flight per tree for n simulations (the batched mode).

    Every default W of the library (``make_planner``, the CLI, sweeps, reproduce) comes from here (fixed waves
    of W: ``DPWConfig.wave_growth`` did not help, :data:`IN_FLIGHT_MAX`).
    """
    return max(1, min(n_iterations // IN_FLIGHT_DIVISOR, IN_FLIGHT_MAX))


def make_planner(name: str, model: Model, *, iterations: int | None = None, in_flight: int | None = None,
                 filter: Any = None, rollout_policy=None,
                 **changes) -> Any:
    """A planner by name for ``model``, with the paper's preset for the model (Table I): the one its class names
    (``Model.table_i_preset``, :func:`~torchbamdp.planners.presets.preset_for`; none: the generic preset and a
    warning).

    ``mcts``: :class:`MCTSDPW` with ``DPWConfig.paper_1d()`` or ``paper_planar()``; ``iterations`` overrides n,
    ``in_flight`` sets ``simulations_in_flight`` (default: :func:`default_in_flight`, the batched mode; 1 is exact).
    ``mpc``: :class:`MPC` (horizon 20). ``rollout``: the roll-out position controller alone.
    ``pathwise-mpc``: :class:`PathwiseMPC` (:class:`PathwiseMPCConfig` defaults: H 20, 16 futures, 10 Adam steps,
    offsets on the roll-out policy).
    ``filter``: the filter of the planner's belief MDP G (MCTS, pathwise MPC; default ``EKF(model)``); pass the
    run's filter (``scenario.make_filter(model)``) so that one filter makes every belief update of a run.
    ``rollout_policy`` (e.g. tuned gains, :func:`torchbamdp.tuning.load_policy`) replaces the paper's roll-out
    policy: MCTS values its leaves with it, ``rollout`` runs it alone, pathwise MPC offsets it; MPC ignores it.
    ``changes``: config fields changed from the preset, :class:`DPWConfig` fields for ``mcts``,
    :class:`MPCConfig` fields for ``mpc``, :class:`PathwiseMPCConfig` fields for ``pathwise-mpc``
    (``planners.options.planner_changes`` converts them from text); the roll-out controller takes none.
    """
    for opt, v in (("iterations", iterations), ("in_flight", in_flight)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise ValueError(f"{opt}: expected an integer >= 1 or None (the preset), got {v!r}")
    if name not in PLANNERS:
        raise ValueError(f"planner: expected one of {PLANNERS}, got {name!r}")
    from ..filters.particle import ParticleFilter

    if isinstance(filter, ParticleFilter):  # G stays Gaussian: the PF's planning filter, started from its moments
        filter = filter.gaussian
    preset = preset_for(model)
    if name == "mcts":
        cfg = preset.dpw
        n = cfg.n_iterations if iterations is None else iterations
        w = in_flight if in_flight is not None else default_in_flight(n)
        return MCTSDPW(model, cfg.replace(n_iterations=n, simulations_in_flight=w, **changes), filter=filter,
                       rollout_policy=rollout_policy)
    if name == "mpc":
        return MPC(model, MPCConfig(**{"fallback_gain": preset.gain, **changes}))
    if name == "pathwise-mpc":
        return PathwiseMPC(model, PathwiseMPCConfig(**changes), filter=filter, policy=rollout_policy)
    if name == "rollout":
        if changes:
            raise ValueError(f"planner 'rollout' takes no config fields, got {', '.join(sorted(changes))}")
        return rollout_policy if rollout_policy is not None else PositionController(model, preset.gain)
    raise ValueError(f"planner: expected one of {PLANNERS}, got {name!r}")
