"""The paper's Table I presets, named by the model (``Model.table_i_preset``), not guessed from its shapes."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

from .dpw_config import DPWConfig

__all__ = ["Preset", "PRESETS", "GENERIC_PRESET", "preset_for"]


@dataclass(frozen=True)
class Preset:
    """The planner settings of one row of Table I.

    Attributes:
        name: ``"1d"`` or ``"planar"``.
        dpw: the MCTS-DPW preset (:meth:`DPWConfig.paper_1d` / :meth:`DPWConfig.paper_planar`).
        gain: the position gain of the roll-out controller (Table I's K_p), also the MPC's fallback gain and
            the tuning's starting gain.
    """

    name: str
    dpw: DPWConfig
    gain: float


PRESETS = {"1d": Preset("1d", DPWConfig.paper_1d(), 4.0), "planar": Preset("planar", DPWConfig.paper_planar(), 8.0)}
#: The preset of a model that names none (with a warning): the 1D row (c = 300 for rewards of the 1D scale).
GENERIC_PRESET = "1d"


def preset_for(model) -> Preset:
    """The Table I preset that ``model`` names in its class attribute ``table_i_preset`` (``"1d"`` or
    ``"planar"``); a model that names none gets :data:`GENERIC_PRESET` and a warning saying how to choose.

    Raises:
        ValueError: ``table_i_preset`` names no preset.
    """
    name = getattr(model, "table_i_preset", None)
    cls = type(model).__name__
    if name is None:
        warnings.warn(f"{cls} names no Table I preset (set the class attribute table_i_preset = '1d' or "
                      f"'planar'); planning with the generic preset {GENERIC_PRESET!r} (DPWConfig.paper_1d(), "
                      f"position gain {PRESETS[GENERIC_PRESET].gain})", stacklevel=3)
        name = GENERIC_PRESET
    if name not in PRESETS:
        raise ValueError(f"{cls}.table_i_preset: expected one of {tuple(PRESETS)} or None, got {name!r}")
    return PRESETS[name]
