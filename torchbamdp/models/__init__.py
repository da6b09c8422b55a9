"""System models: the :class:`Model` contract, the paper's two systems and a builder for linear ones."""

from .base import REWARDS, Model
from .check import check_model
from .double_integrator import DoubleIntegrator1D
from .linear import LinearGaussianModel
from .planar import PlanarManipulation

__all__ = ["Model", "REWARDS", "DoubleIntegrator1D", "PlanarManipulation", "LinearGaussianModel", "check_model"]
