"""Planners over beliefs: the :class:`Planner` contract, MCTS-DPW, the roll-out controller, MPC and pathwise MPC."""

from .base import PlanResult, Planner
from .check import check_planner
from .dpw_config import DPWConfig
from .mcts_dpw import MCTSDPW
from .mpc import MPC, MPCConfig
from .pathwise_mpc import PathwiseMPC, PathwiseMPCConfig
from .belief_feedback import BeliefFeedbackPolicy
from .rollout import BeliefPolicy, PositionController
from .tree import Tree
from .factory import PLANNERS, default_in_flight, make_planner

__all__ = ["Planner", "PlanResult", "DPWConfig", "MCTSDPW", "MPC", "MPCConfig", "PathwiseMPC", "PathwiseMPCConfig", "BeliefPolicy", "PositionController", "BeliefFeedbackPolicy", "Tree", "check_planner", "PLANNERS",
           "make_planner", "default_in_flight"]
