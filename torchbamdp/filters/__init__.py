"""Bayes filters: the :class:`Filter` contract, the Gaussian :class:`EKF`, :class:`IteratedEKF` and
:class:`UKF`, the :class:`ParticleFilter` over :class:`ParticleBelief` values, and a consistency harness."""

import dataclasses

from .base import Filter
from .ekf import EKF, EKFConfig
from .gaussian import BOUND_MODES, FilterConfig, GaussianFilter, Innovation, nis_threshold
from .iekf import IEKFConfig, IteratedEKF
from .jacobian import value_and_jacobian
from .particle import ParticleBelief, ParticleFilter, PFConfig
from .ukf import UKF, UKFConfig

FILTERS = {"ekf": EKF, "iekf": IteratedEKF, "ukf": UKF, "pf": ParticleFilter}

__all__ = ["Filter", "GaussianFilter", "FilterConfig", "EKF", "EKFConfig", "IteratedEKF", "IEKFConfig", "UKF",
           "UKFConfig", "ParticleFilter", "PFConfig", "ParticleBelief", "Innovation", "BOUND_MODES", "FILTERS",
           "make_filter", "nis_threshold", "value_and_jacobian"]


def make_filter(name: str, model, **config) -> GaussianFilter | ParticleFilter:
    """A filter by name (``"ekf"``, ``"iekf"``, ``"ukf"`` or ``"pf"``) for ``model``, its config from keywords
    (fields of its ``config_class``: ``EKFConfig``, ``IEKFConfig``, ``UKFConfig`` or ``PFConfig``)."""
    if name not in FILTERS:
        raise ValueError(f"filter: expected one of {tuple(FILTERS)}, got {name!r}")
    cls = FILTERS[name]
    fields = {f.name for f in dataclasses.fields(cls.config_class)}
    unknown = sorted(set(config) - fields)
    if unknown:
        raise ValueError(f"filter options: {', '.join(unknown)} not fields of {cls.config_class.__name__} "
                         f"(expected some of {sorted(fields)})")
    return cls(model, cls.config_class(**config))


from .consistency import consistency, summarize  # noqa: E402  (needs make_filter's names above)

__all__ += ["consistency", "summarize"]
