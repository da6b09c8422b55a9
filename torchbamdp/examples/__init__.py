"""Example models written against the public :class:`~torchbamdp.models.Model` contract only, the way a user
would write their own (see docs/scenarios.md): :class:`Pendulum` with an unknown length."""

from .pendulum import Pendulum

__all__ = ["Pendulum"]
