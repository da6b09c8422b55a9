"""Planner settings from text: ``name=value`` pairs (the CLI's ``--planner-option``) and TOML files
(``--planner-config``), checked against the chosen planner's config dataclass.

Each planner name maps to its config class (:data:`CONFIG_CLASSES`): ``mcts`` -> :class:`DPWConfig`, ``mpc`` ->
:class:`MPCConfig`, ``pathwise-mpc`` -> :class:`PathwiseMPCConfig`; the roll-out controller has none. A value
is converted by the field's annotated type (bool, int, float, str, None, or a tuple of numbers written
``4,2``), and the config's own checks then run, so every error names the option and what it expects.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Mapping

__all__ = ["CONFIG_CLASSES", "config_fields", "parse_planner_options", "load_planner_config", "planner_changes"]


def _classes() -> dict[str, type]:
    from .dpw_config import DPWConfig
    from .mpc import MPCConfig
    from .pathwise_mpc import PathwiseMPCConfig

    return {"mcts": DPWConfig, "mpc": MPCConfig, "pathwise-mpc": PathwiseMPCConfig}


CONFIG_CLASSES = ("mcts", "mpc", "pathwise-mpc")
"""Planners whose config fields can be set by name."""

# fields that other options own: the iteration count and the in-flight width (--iterations, --in-flight)
_RESERVED = {"mcts": {"n_iterations": "--iterations", "simulations_in_flight": "--in-flight"}}

_TRUE, _FALSE = {"true", "1", "yes", "on"}, {"false", "0", "no", "off"}


def _kinds(annotation: Any) -> set[str]:
    """The base types a field's annotation admits ({"bool", "int", "float", "tuple", "str", "None"})."""
    text = annotation if isinstance(annotation, str) else getattr(annotation, "__name__", str(annotation))
    out = {k for k in ("bool", "int", "float", "tuple", "str") if k in text}
    if "None" in text or "Optional" in text:
        out.add("None")
    return out


def _convert(name: str, text: Any, kinds: set[str]) -> Any:
    """``text`` (a string, or an already typed TOML value) as the field's type (``kinds``: :func:`_kinds`)."""
    if not isinstance(text, str):  # a TOML value: typed already, checked against the field's kinds
        if isinstance(text, bool):
            if "bool" not in kinds:
                raise ValueError(f"{name}: expected {_want(kinds)}, got {text!r}")
            return text
        if isinstance(text, (int, float)):
            if "float" in kinds and "int" not in kinds:
                return float(text)
            if kinds & {"int", "float"}:
                return text
        if isinstance(text, list) and "tuple" in kinds and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in text):
            return tuple(float(v) for v in text)
        raise ValueError(f"{name}: expected {_want(kinds)}, got {text!r}")
    t = text.strip()
    if t.lower() == "none" and "None" in kinds:
        return None
    if "str" in kinds:
        return text
    if "bool" in kinds:
        if t.lower() in _TRUE:
            return True
        if t.lower() in _FALSE:
            return False
        raise ValueError(f"{name}: expected true or false, got {text!r}")
    try:
        if "tuple" in kinds and "," in t:
            return tuple(float(v) for v in t.split(","))
        if "int" in kinds and "float" not in kinds:
            return int(t)
        return float(t)
    except ValueError:
        raise ValueError(f"{name}: expected {_want(kinds)}, got {text!r}") from None


def _want(kinds: set[str]) -> str:
    """The expected value of a field, in words."""
    words = []
    if "bool" in kinds:
        words.append("true or false")
    if "int" in kinds and "float" not in kinds:
        words.append("an integer")
    elif "float" in kinds:
        words.append("a number")
    if "tuple" in kinds:
        words.append("numbers separated by commas")
    if "str" in kinds:
        words.append("a name")
    if "None" in kinds:
        words.append("none")
    return " or ".join(words) or "a value"


def config_fields(planner: str) -> tuple[str, ...]:
    """The field names of ``planner``'s config class (empty for a planner without one)."""
    cls = _classes().get(planner)
    return tuple(f.name for f in dataclasses.fields(cls)) if cls is not None else ()


def planner_changes(planner: str, options: Mapping[str, Any]) -> dict:
    """``options`` (name -> text or typed value) checked and converted for ``planner``'s config class.

    Raises:
        ValueError: a planner without settable fields, an unknown or reserved field, a value of the wrong
            type, or one the config rejects; the message names the option.
    """
    if not options:
        return {}
    classes = _classes()
    if planner not in classes:
        raise ValueError(f"planner {planner!r} has no settable options (options are for {', '.join(classes)}); "
                         f"got {', '.join(sorted(options))}")
    cls = classes[planner]
    fields = {f.name: f for f in dataclasses.fields(cls)}
    out = {}
    for name, value in options.items():
        if name in _RESERVED.get(planner, {}):
            raise ValueError(f"{name}: set it with {_RESERVED[planner][name]}, not as a planner option")
        if name not in fields:
            raise ValueError(f"{name}: not a {cls.__name__} field; expected one of {', '.join(sorted(fields))}")
        v = _convert(name, value, _kinds(fields[name].type))
        if isinstance(v, float) and not math.isfinite(v):
            raise ValueError(f"{name}: expected a finite number, got {value!r}")
        out[name] = v
    try:
        cls(**out)  # the config's own checks, each naming its field
    except (TypeError, ValueError) as e:
        raise ValueError(f"{cls.__name__}: {e}" if isinstance(e, TypeError) else str(e)) from None
    return out


def parse_planner_options(pairs: list[str] | None) -> dict[str, str]:
    """``["name=value", ...]`` -> {name: value} (later pairs win); ValueError for a pair without ``=``."""
    out: dict[str, str] = {}
    for p in pairs or []:
        name, sep, value = p.partition("=")
        if not sep or not name.strip():
            raise ValueError(f"expected NAME=VALUE, got {p!r}")
        out[name.strip()] = value
    return out


def load_planner_config(path: str | Path) -> dict[str, Any]:
    """A TOML file's top-level ``name = value`` pairs (a ``[planner]`` table is read too)."""
    try:
        import tomllib
    except ImportError:  # pragma: no cover - Python 3.10
        import tomli as tomllib  # type: ignore[no-redef]
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except OSError as e:
        raise ValueError(f"{p}: cannot read the file ({e.strerror or e})") from None
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{p}: not valid TOML ({e})") from None
    if isinstance(data.get("planner"), dict):
        data = {**{k: v for k, v in data.items() if k != "planner"}, **data["planner"]}
    return data
