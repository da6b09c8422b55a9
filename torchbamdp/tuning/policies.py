"""Tunable policies by name, and their parameters as a JSON file (``gains.json``)."""

from __future__ import annotations

import json
from pathlib import Path

from ..models.base import Model
from ..planners.belief_feedback import BeliefFeedbackPolicy
from ..planners.rollout import PositionController

__all__ = ["POLICIES", "make_policy", "save_policy", "load_policy", "policy_from_dict"]

POLICIES = {"position": PositionController, "belief-feedback": BeliefFeedbackPolicy}
_BY_CLASS = {cls.__name__: cls for cls in POLICIES.values()}
FORMAT = "torchbamdp.gains/1"


def make_policy(name: str, model: Model, **params):
    """A tunable policy by name: ``"position"`` (:class:`PositionController`, the paper's gains unless given)
    or ``"belief-feedback"`` (:class:`BeliefFeedbackPolicy`, starting as the position controller)."""
    if name not in POLICIES:
        raise ValueError(f"policy: expected one of {sorted(POLICIES)}, got {name!r}")
    if name == "position" and "kp" not in params:
        from ..planners.presets import preset_for

        params["kp"] = preset_for(model).gain
    return POLICIES[name](model, **params)


def policy_from_dict(data: dict, model: Model):
    """Rebuild a policy from ``{"class": ..., "params": {...}}`` for ``model``."""
    if not isinstance(data, dict) or data.get("class") not in _BY_CLASS or not isinstance(data.get("params"), dict):
        raise ValueError(f"gains: expected {{'class': one of {sorted(_BY_CLASS)}, 'params': {{...}}}}, got "
                         f"{str(data)[:120]}")
    try:
        return _BY_CLASS[data["class"]](model, **data["params"])
    except TypeError as e:
        raise ValueError(f"gains: params do not fit {data['class']}: {e}") from None


def save_policy(policy, path: str | Path, *, extra: dict | None = None) -> Path:
    """Write ``{"format", "class", "params", "model", ...extra}`` to ``path`` (JSON) and return it."""
    from ..atomic import atomic_write

    data = {"format": FORMAT, "class": type(policy).__name__, "params": policy.gains(),
            "model": type(policy.model).__name__, **(extra or {})}
    return atomic_write(Path(path), json.dumps(data, indent=1, allow_nan=False) + "\n")


def load_policy(path: str | Path, model: Model):
    """The policy saved by :func:`save_policy` (or ``torchbamdp tune --out``), built on ``model``.

    Raises:
        ValueError: unreadable file, unknown class, parameters of the wrong shape, or a model that differs
            from the one the gains were tuned for.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"gains file {str(path)!r}: {e}") from None
    want = data.get("model") if isinstance(data, dict) else None
    if want is not None and want != type(model).__name__:
        raise ValueError(f"gains file {str(path)!r}: tuned for model {want}, got {type(model).__name__}")
    try:
        return policy_from_dict(data, model)
    except ValueError as e:
        raise ValueError(f"gains file {str(path)!r}: {e}") from None
