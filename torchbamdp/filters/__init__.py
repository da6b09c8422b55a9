"""Bayes filters over Gaussian beliefs: the :class:`Filter` contract, the :class:`EKF`, the
:class:`IteratedEKF` and the :class:`UKF`, and a consistency harness."""

from .base import Filter
from .ekf import EKF, EKFConfig
from .gaussian import BOUND_MODES, FilterConfig, GaussianFilter, Innovation, nis_threshold
from .iekf import IEKFConfig, IteratedEKF
from .jacobian import value_and_jacobian
from .ukf import UKF, UKFConfig

FILTERS = {"ekf": EKF, "iekf": IteratedEKF, "ukf": UKF}

__all__ = ["Filter", "GaussianFilter", "FilterConfig", "EKF", "EKFConfig", "IteratedEKF", "IEKFConfig", "UKF",
           "UKFConfig", "Innovation", "BOUND_MODES", "FILTERS", "make_filter", "nis_threshold",
           "value_and_jacobian"]


def make_filter(name: str, model, **config) -> GaussianFilter:
    """A filter by name (``"ekf"``, ``"iekf"`` or ``"ukf"``) for ``model``, its config from keywords."""
    if name not in FILTERS:
        raise ValueError(f"filter: expected one of {tuple(FILTERS)}, got {name!r}")
    cls = FILTERS[name]
    return cls(model, cls.config_class(**config))


from .consistency import consistency, summarize  # noqa: E402  (needs make_filter's names above)

__all__ += ["consistency", "summarize"]
