"""The filter contract."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from torch import Tensor

from ..belief import Belief

__all__ = ["Filter"]


@runtime_checkable
class Filter(Protocol):
    """A pure Bayes filter over beliefs of a :class:`~torchbamdp.models.Model`: Gaussian (EKF, IEKF, UKF) or
    particle (:class:`~torchbamdp.filters.ParticleFilter`, whose :class:`~torchbamdp.filters.ParticleBelief`
    is a :class:`Belief` with the particles' weighted moments as mean and cov).

    Every method returns a new :class:`Belief` and leaves its inputs and the filter unchanged, so a
    search tree can hold one belief per node. Shapes: belief (B, S), u (B, U), o (B, Z).
    """

    def predict(self, belief: Belief, u: Tensor) -> Belief:
        """Time update through the dynamics: the belief of s' given b and u."""

    def update(self, belief: Belief, u: Tensor, o: Tensor) -> Belief:
        """Measurement update with observation o taken at the state of ``belief`` under action u."""

    def step(self, belief: Belief, u: Tensor, o: Tensor) -> Belief:
        """``update(predict(belief, u), u, o)``: o is the measurement of the propagated state."""
