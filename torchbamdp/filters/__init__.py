"""Bayes filters over Gaussian beliefs: the :class:`Filter` contract and the :class:`EKF`."""

from .base import Filter
from .ekf import EKF, BOUND_MODES, EKFConfig, Innovation
from .jacobian import value_and_jacobian

__all__ = ["Filter", "EKF", "EKFConfig", "Innovation", "BOUND_MODES", "value_and_jacobian"]
