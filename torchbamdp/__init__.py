"""torchbamdp: simultaneous active parameter estimation and control as a Bayes-adaptive MDP, in PyTorch.

Public API (shapes in :mod:`torchbamdp.shapes`):

* :class:`Belief` - Gaussian beliefs over the augmented state (B, S).
* :mod:`torchbamdp.models` - the :class:`~torchbamdp.models.Model` contract and the paper's systems.
* :mod:`torchbamdp.filters` - the :class:`~torchbamdp.filters.EKF` (and IEKF, UKF) and the
  :class:`~torchbamdp.filters.ParticleFilter` over :class:`~torchbamdp.filters.ParticleBelief` values.
* :class:`BeliefMDP` - the generative model G(b, a) -> (b', r).
* :class:`Scenario` - experiment settings as data.
* :class:`RowRNG` - per-row counter-based random streams.
* :mod:`torchbamdp.planners` - MCTS-DPW, MPC and the roll-out controller behind one ``Planner`` protocol.
* :func:`simulate` - the closed loop of Algorithm 1, returning a :class:`Trajectory`.

Names are imported on first use (PEP 562), so ``import torchbamdp`` (and ``torchbamdp --help``) does not
import torch until something that needs it is touched.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# public name -> module that defines it (relative to this package)
_LAZY = {
    "Belief": ".belief", "BeliefMDP": ".belief_mdp", "RowRNG": ".random", "Scenario": ".scenarios",
    "default_scenario": ".scenarios", "simulate": ".simulation", "Trajectory": ".simulation",
}
_SUBMODULES = ("filters", "models", "planners", "recording", "experiments", "plots", "examples", "analysis",
               "executors", "reproduce")

__all__ = ["Belief", "BeliefMDP", "RowRNG", "Scenario", "default_scenario", "simulate", "Trajectory", "filters",
           "models", "planners", "__version__"]


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name], __name__), name)
    elif name in _SUBMODULES:
        value = importlib.import_module(f".{name}", __name__)
    else:
        raise AttributeError(f"module 'torchbamdp' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
