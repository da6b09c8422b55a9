"""torchbamdp: simultaneous active parameter estimation and control as a Bayes-adaptive MDP, in PyTorch.

Public API (shapes in :mod:`torchbamdp.shapes`):

* :class:`Belief` - Gaussian beliefs over the augmented state (B, S).
* :mod:`torchbamdp.models` - the :class:`~torchbamdp.models.Model` contract and the paper's systems.
* :mod:`torchbamdp.filters` - the :class:`~torchbamdp.filters.EKF`.
* :class:`BeliefMDP` - the generative model G(b, a) -> (b', r).
* :class:`Scenario` - experiment settings as data.
* :class:`RowRNG` - per-row counter-based random streams.
* :mod:`torchbamdp.planners` - MCTS-DPW, MPC and the roll-out controller behind one ``Planner`` protocol.
* :func:`simulate` - the closed loop of Algorithm 1, returning a :class:`Trajectory`.
"""

from . import filters, models, planners
from .belief import Belief
from .belief_mdp import BeliefMDP
from .random import RowRNG
from .scenarios import Scenario, default_scenario
from .simulation import Trajectory, simulate

__version__ = "0.1.0"

__all__ = ["Belief", "BeliefMDP", "RowRNG", "Scenario", "default_scenario", "simulate", "Trajectory", "filters",
           "models", "planners", "__version__"]
