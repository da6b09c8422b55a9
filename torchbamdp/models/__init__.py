"""System models: the :class:`Model` contract, the paper's two systems, a light-dark benchmark and a builder
for linear ones."""

from .base import REWARDS, Model
from .check import ModelError, check_model, check_planner_model, check_run_model
from .double_integrator import DoubleIntegrator1D
from .light_dark import LightDark1D
from .linear import LinearGaussianModel
from .planar import PlanarManipulation

__all__ = ["Model", "REWARDS", "DoubleIntegrator1D", "PlanarManipulation", "LightDark1D", "LinearGaussianModel",
           "check_model", "check_run_model", "check_planner_model", "ModelError"]
