"""Experiment scenarios as data: the model settings, the initial belief and the prior of the true parameters."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
import copy
import inspect
from typing import Any, Callable, Iterable, Mapping

import torch

from .belief import Belief
from .models.base import REWARDS, Model
from .models.double_integrator import DoubleIntegrator1D
from .models.light_dark import LightDark1D
from .models.planar import PlanarManipulation
from .random import RowRNG

__all__ = ["Scenario", "MODELS", "SCENARIO_DEFAULTS", "default_scenario", "model_defaults", "resolve_model"]

MODELS = {"double-integrator": DoubleIntegrator1D, "planar-manipulation": PlanarManipulation,
          "light-dark": LightDark1D}

# Scenario fields that a model *instance* carries itself (they are read from it, and cannot be replaced)
_MODEL_OWNED = ("process_noise_std", "measurement_noise_std", "param_drift_std", "reward", "model_options")
_NOISE_MAX = 1e8  # largest accepted noise / prior std (its square, times horizons, must stay finite)
_TAG_PARAMS, _TAG_X0 = 7, 8  # the environment stream's tags of the true parameters and the true initial state


class _Unset:
    """The default of a Scenario field not given: filled from the model's ``scenario_defaults``, else from
    :data:`SCENARIO_DEFAULTS`."""

    _instance = None

    def __new__(cls):
        if cls._instance is None:
            cls._instance = super().__new__(cls)
        return cls._instance

    def __repr__(self) -> str:
        return "<the model's scenario_defaults, else SCENARIO_DEFAULTS>"

    def __deepcopy__(self, memo):
        return self


UNSET: Any = _Unset()

#: the value of each Scenario field that neither the caller nor the model's ``scenario_defaults`` sets
SCENARIO_DEFAULTS: dict[str, Any] = {
    "process_noise_std": 0.1, "param_mean": (5.0,), "param_std": (math.sqrt(10.0),), "x0": (0.0, 10.0),
    "reward": "l1", "steps": 100, "trials": 30, "param_drift_std": 1e-3, "measurement_noise_std": 0.0,
    "model_options": {}, "filter": "ekf", "x0_std": None, "filter_options": {}}


def model_defaults(model: Any) -> dict:
    """The ``scenario_defaults`` dict a model (name, ``"module:Class"``, class, factory or instance) declares,
    checked against the Scenario's fields ({} when it declares none)."""
    obj = resolve_model(model) if isinstance(model, str) else type(model) if isinstance(model, Model) else model
    d = getattr(obj, "scenario_defaults", None)
    if d is None:
        return {}
    name = getattr(obj, "__name__", type(obj).__name__)
    if not isinstance(d, Mapping):
        raise ValueError(f"{name}.scenario_defaults: expected a dict of Scenario fields, got {type(d).__name__}")
    unknown = sorted(set(d) - set(SCENARIO_DEFAULTS))
    if unknown:
        raise ValueError(f"{name}.scenario_defaults: unknown Scenario fields {unknown} (expected names from "
                         f"{sorted(SCENARIO_DEFAULTS)})")
    return dict(d)


def _keywords(factory: Any) -> set[str] | None:
    """The keyword names ``factory`` accepts, or None when it takes ``**kwargs`` or has no signature."""
    try:
        params = inspect.signature(factory).parameters.values()
    except (TypeError, ValueError):
        return None
    if any(p.kind is p.VAR_KEYWORD for p in params):
        return None
    return {p.name for p in params if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD) and p.name != "self"}


def resolve_model(spec: str) -> Any:
    """A model name (``MODELS``) or ``"package.module:Attribute"`` -> the class or factory it names."""
    if spec in MODELS:
        return MODELS[spec]
    if isinstance(spec, str) and ":" in spec:
        import importlib

        module, _, attr = spec.partition(":")
        try:
            obj = importlib.import_module(module)
            for part in attr.split("."):
                obj = getattr(obj, part)
        except Exception as e:  # any error while importing the user's module (not only ImportError)
            raise ValueError(f"model: cannot import {spec!r} ({type(e).__name__}: {e})") from None
        if not callable(obj):
            raise ValueError(f"model: {spec!r} is not a Model class or factory")
        return obj
    raise ValueError(f"model: expected one of {sorted(MODELS)}, a Model instance, a factory, or "
                     f"'package.module:Class', got {spec!r}")


def _call_factory(factory: Callable[..., Model], kwargs: dict, *, required: Iterable[str] = ()) -> Model:
    """Call ``factory`` with the keywords it accepts (all of them if it takes ``**kwargs``); the keys in
    ``required`` (the scenario's ``model_options``) must be accepted, so a misspelt option is an error."""
    try:
        sig = inspect.signature(factory)
        params = sig.parameters.values()
        if not any(p.kind is p.VAR_KEYWORD for p in params):
            names = {p.name for p in params}
            unknown = sorted(set(required) - names)
            if unknown:
                raise ValueError(f"scenario.model_options: {unknown} not accepted by "
                                 f"{getattr(factory, '__name__', factory)!r} (its keywords: "
                                 f"{sorted(n for n in names if n != 'self')})")
            kwargs = {k: v for k, v in kwargs.items() if k in names}
    except (TypeError, ValueError):  # builtins without a signature: pass everything
        pass
    try:
        model = factory(**kwargs)
    except TypeError as e:  # e.g. required constructor arguments: name the model, not an internal frame
        bad = [k for k in required if f"unexpected keyword argument '{k}'" in str(e)]
        if bad:
            raise ValueError(f"scenario.model_options: {bad} not accepted by "
                             f"{getattr(factory, '__name__', factory)!r} ({e})") from e
        raise ValueError(f"model: cannot build {getattr(factory, '__name__', factory)!r} from the scenario's "
                         f"keywords {sorted(kwargs)} ({e}); pass a Model instance or a factory whose arguments "
                         f"all have defaults") from e
    if not isinstance(model, Model):
        raise ValueError(f"model: the factory {getattr(factory, '__name__', factory)!r} returned "
                         f"{type(model).__name__}, expected a torchbamdp.models.Model")
    return model


def _finite_std(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0 <= v <= _NOISE_MAX):
        raise ValueError(f"scenario.{name}: expected a number in [0, {_NOISE_MAX:g}], got {v!r}")
    return float(v)


def _floats(name: str, v: Any) -> tuple[float, ...]:
    try:
        out = tuple(float(x) for x in (v if isinstance(v, (list, tuple)) else list(v)))
    except (TypeError, ValueError):
        raise ValueError(f"scenario.{name}: expected a sequence of numbers, got {v!r}") from None
    if not all(math.isfinite(x) for x in out):
        raise ValueError(f"scenario.{name}: expected finite numbers, got {out}")
    return out


@dataclass(frozen=True)
class Scenario:
    """One closed-loop experiment setting (the paper is silent on most of these; see docs/scenarios.md).

    A field not given takes the value the model's class (or factory) declares in an optional
    ``scenario_defaults`` dict (``LightDark1D``, the ``Pendulum`` example), else the value below
    (:data:`SCENARIO_DEFAULTS`). A class or factory that does not take a noise keyword (or ``reward``) runs at
    its own value, which the field then holds; giving another value is a ValueError.

    Attributes:
        model: the system: a name (``"double-integrator"``, ``"planar-manipulation"``, ``"light-dark"``), a
            ``"package.module:Class"`` string, a :class:`~torchbamdp.models.Model` subclass or factory
            (called with the keywords it accepts among ``process_noise_std``, ``measurement_noise_std``,
            ``param_drift_std``, ``reward``, ``dtype`` and ``model_options``), or a Model *instance*, used
            as given: its own noise levels, drift and reward are copied into this scenario's fields (which
            then cannot be replaced; pass a factory to sweep them), and the true system is a copy of it
            without parameter drift.
        process_noise_std: sigma of Q = sigma^2 I on the physical state, in the true system and the filter.
        param_mean: prior mean of the unknown parameters (P,), the filter's initial estimate.
        param_std: prior standard deviation of each parameter (P,). The true parameters of each trial are
            drawn from N(param_mean, diag(param_std^2)) and held at the lower bounds.
        x0: the initial physical state (X,): the true one and the belief's mean at t = 0; known exactly
            (zero initial covariance on x) unless ``x0_std`` says otherwise.
        reward: ``"l1"`` or ``"l2"``.
        steps: closed-loop steps per trial (T).
        trials: trials per case.
        param_drift_std: parameter random-walk std in the filter and the belief MDP (the true parameters are
            constant). 1e-3, i.e. variance 1e-6.
        measurement_noise_std: observation noise of the true system (0 in the paper; the filter floors its
            R at ``EKFConfig.min_measurement_var``).
        model_options: extra model keywords (``b_form`` for the 1D model, ``torque_form`` for the planar one,
            ``param_form`` (``"mass"`` or ``"inverse"``) for both). ``param_mean``, ``param_std`` and
            ``param_drift_std`` stay physical; the model maps them to its coordinates.
        filter: the filter of every belief update of a run, closed loop and planner (G) alike: ``"ekf"``,
            ``"iekf"``, ``"ukf"`` or ``"pf"`` (the :class:`~torchbamdp.filters.ParticleFilter` in the closed
            loop; a planner's G then runs its Gaussian ``PFConfig.planning_filter`` on the particles' mean and
            covariance), with its default config changed by ``filter_options`` (:meth:`make_filter`).
        x0_std: prior std of the physical state (X,), or None. Each trial's true initial state is drawn from
            N(x0, diag(x0_std^2)) and the initial belief's state block is diag(x0_std^2). None or all zeros:
            the state starts exactly at x0, known exactly (no draw is made, so the runs are those without
            the field).
        filter_options: fields of the filter's config (``EKFConfig``, ``IEKFConfig``, ``UKFConfig``,
            ``PFConfig``), e.g. ``{"particles": 10000}`` for ``filter="pf"``; checked by that config. Default
            empty (the config's defaults).
    """

    model: Any = "double-integrator"
    process_noise_std: float = UNSET  # type: ignore[assignment]  # 0.1
    param_mean: tuple[float, ...] = UNSET  # type: ignore[assignment]  # (5.0,)
    param_std: tuple[float, ...] = UNSET  # type: ignore[assignment]  # (sqrt(10),)
    x0: tuple[float, ...] = UNSET  # type: ignore[assignment]  # (0.0, 10.0)
    reward: str = UNSET  # type: ignore[assignment]  # "l1"
    steps: int = UNSET  # type: ignore[assignment]  # 100
    trials: int = UNSET  # type: ignore[assignment]  # 30
    param_drift_std: float = UNSET  # type: ignore[assignment]  # 1e-3
    measurement_noise_std: float = UNSET  # type: ignore[assignment]  # 0.0
    model_options: Mapping[str, Any] = UNSET  # type: ignore[assignment]  # {}
    filter: str = UNSET  # type: ignore[assignment]  # "ekf"
    x0_std: tuple[float, ...] | None = UNSET  # type: ignore[assignment]  # None
    filter_options: Mapping[str, Any] = UNSET  # type: ignore[assignment]  # {}

    def __post_init__(self) -> None:
        from .filters import FILTERS

        given = self._fill_defaults()
        if self.filter not in FILTERS:
            raise ValueError(f"scenario.filter: expected one of {tuple(FILTERS)}, got {self.filter!r}")
        if not isinstance(self.filter_options, Mapping):
            raise ValueError(f"scenario.filter_options: expected a mapping of {self.filter!r} config fields, got "
                             f"{type(self.filter_options).__name__}")
        cfg_cls = FILTERS[self.filter].config_class
        known = {f.name for f in fields(cfg_cls)}
        unknown = sorted(set(self.filter_options) - known)
        if unknown:
            raise ValueError(f"scenario.filter_options: {', '.join(map(repr, unknown))} not fields of "
                             f"{cfg_cls.__name__} (filter {self.filter!r}; expected some of {sorted(known)})")
        cfg_cls(**self.filter_options)  # its own checks name the field
        m = self.model
        if isinstance(m, str):
            resolve_model(m)  # raises ValueError naming the model
        elif isinstance(m, type) and issubclass(m, Model) or isinstance(m, Model) or callable(m):
            pass
        else:
            raise ValueError(f"scenario.model: expected a name, 'package.module:Class', a Model instance or a "
                             f"factory, got {type(m).__name__}")
        if isinstance(m, Model):
            object.__setattr__(self, "process_noise_std", float(m.process_noise_std.max()))
            object.__setattr__(self, "measurement_noise_std", float(m.measurement_noise_std.max()))
            object.__setattr__(self, "param_drift_std", float(m.param_drift_std.max()))
            object.__setattr__(self, "reward", m.reward_kind)
        for name in ("process_noise_std", "param_drift_std", "measurement_noise_std"):
            object.__setattr__(self, name, _finite_std(name, getattr(self, name)))
        if self.reward not in REWARDS:
            raise ValueError(f"scenario.reward: expected one of {REWARDS}, got {self.reward!r}")
        if not isinstance(self.model_options, Mapping):
            raise ValueError(f"scenario.model_options: expected a mapping of model keywords, got "
                             f"{type(self.model_options).__name__}")
        object.__setattr__(self, "param_mean", _floats("param_mean", self.param_mean))
        object.__setattr__(self, "param_std", _floats("param_std", self.param_std))
        object.__setattr__(self, "x0", _floats("x0", self.x0))
        ref = self.reference_model()
        p, x = ref.param_names, ref.state_names
        if len(self.param_mean) != len(p) or len(self.param_std) != len(p):
            raise ValueError(f"scenario.param_mean/param_std: expected {len(p)} values for {p}, got "
                             f"{len(self.param_mean)} and {len(self.param_std)}")
        if any(not (0 <= s <= _NOISE_MAX) for s in self.param_std):
            raise ValueError(f"scenario.param_std: expected numbers in [0, {_NOISE_MAX:g}], got {self.param_std}")
        if len(self.x0) != len(x):
            raise ValueError(f"scenario.x0: expected {len(x)} values for {x}, got {len(self.x0)}")
        if self.x0_std is not None:
            std = _floats("x0_std", self.x0_std)
            if len(std) != len(x):
                raise ValueError(f"scenario.x0_std: expected {len(x)} values for {x} (or None), got {len(std)}")
            if any(not (0 <= s <= _NOISE_MAX) for s in std):
                raise ValueError(f"scenario.x0_std: expected numbers in [0, {_NOISE_MAX:g}], got {std}")
            object.__setattr__(self, "x0_std", std)
        for name in ("steps", "trials"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, int) and v >= 1):
                raise ValueError(f"scenario.{name}: expected an integer >= 1, got {v!r}")
        if not isinstance(m, Model):
            self._own_keywords(given)

    def _fill_defaults(self) -> set[str]:
        """Fields left unset take the model's ``scenario_defaults`` (then :data:`SCENARIO_DEFAULTS`); returns
        the names the caller gave."""
        given = {f.name for f in fields(self) if getattr(self, f.name) is not UNSET}
        declared = model_defaults(self.model)
        for f in fields(self):
            if f.name != "model" and f.name not in given:
                object.__setattr__(self, f.name, copy.deepcopy(declared.get(f.name, SCENARIO_DEFAULTS[f.name])))
        return given

    def _own_keywords(self, given: set[str]) -> None:
        """A class or factory that does not take a noise keyword (or ``reward``) runs at its own value: the
        field becomes that value (what the logs and ``inspect`` show), and a different value the caller gave is
        an error (it would be a silent no-op)."""
        m = self.model
        factory = resolve_model(m) if isinstance(m, str) else m
        accepted = _keywords(factory)
        if accepted is None:
            return
        ref = self.reference_model()
        for name in ("process_noise_std", "measurement_noise_std", "param_drift_std", "reward"):
            if name in accepted:
                continue
            own = ref.reward_kind if name == "reward" else float(getattr(ref, name).max())
            if name in given and getattr(self, name) != own:
                raise ValueError(f"scenario.{name}: {self.model_label} does not take the keyword {name} (its "
                                 f"keywords: {sorted(accepted)}), so it runs at its own {name} = {own!r}; got "
                                 f"{getattr(self, name)!r} (leave the field unset, or add the keyword to the "
                                 f"model)")
            object.__setattr__(self, name, own)

    # ----- the model ------------------------------------------------------------------------------------
    @property
    def model_label(self) -> str:
        """A short name of the model for folder names, tables and logs."""
        m = self.model
        if isinstance(m, str):
            return m
        if isinstance(m, Model):
            return type(m).__name__
        return getattr(m, "__name__", type(m).__name__)

    def _model_kwargs(self, dtype: torch.dtype, for_filter: bool) -> dict:
        return {"process_noise_std": self.process_noise_std, "measurement_noise_std": self.measurement_noise_std,
                "param_drift_std": self.param_drift_std if for_filter else 0.0, "reward": self.reward,
                "dtype": dtype, **dict(self.model_options)}

    def reference_model(self) -> Model:
        """A model built from this scenario (cached), for its names and dimensions."""
        cached = self.__dict__.get("_reference")
        if cached is None:
            cached = self.make_model()
            object.__setattr__(self, "_reference", cached)
        return cached

    def replace(self, **changes) -> "Scenario":
        """The scenario with ``changes`` (ValueError for fields a model instance owns); a new ``filter``
        without ``filter_options`` starts from that filter's defaults (options are fields of one config)."""
        if changes.get("filter", self.filter) != self.filter and "filter_options" not in changes:
            changes["filter_options"] = {}
        if isinstance(self.model, Model) and "model" not in changes:
            for k in _MODEL_OWNED:
                if k in changes and changes[k] != getattr(self, k) and not (k == "model_options" and
                                                                             not changes[k]):
                    raise ValueError(f"scenario.{k}: the model is an instance and keeps its own {k}; pass its "
                                     f"class or a factory as scenario.model to change it")
        return replace(self, **changes)

    def with_mass_std(self, std: float) -> "Scenario":
        """The same scenario with the first parameter's (the mass's) prior std set to ``std``."""
        return replace(self, param_std=(float(std),) + self.param_std[1:])

    def make_model(self, *, dtype: torch.dtype = torch.float64, for_filter: bool = True) -> Model:
        """The model the filter and planners use (``for_filter``) or the true system (no drift, exact R)."""
        m = self.model
        if isinstance(m, Model):
            if for_filter and m.dtype == dtype:
                return m
            out = copy.deepcopy(m).to(dtype)
            if not for_filter:
                with torch.no_grad():
                    out.param_drift_std.zero_()
            return out
        factory = resolve_model(m) if isinstance(m, str) else m
        model = _call_factory(factory, self._model_kwargs(dtype, for_filter), required=self.model_options)
        if for_filter and getattr(model, "param_form", "mass") not in ("mass", "direct"):
            # the physical drift in the model's coordinates (Model.drift_from_physical)
            model.param_drift_std = model.drift_from_physical(
                model.param_drift_std.clone(), torch.tensor(self.param_mean, dtype=dtype))
        return model

    def make_filter(self, model: Model | None = None, **config):
        """The scenario's filter (``self.filter``, its config from ``filter_options``) for ``model`` (default
        ``self.make_model()``); keywords override fields of its config."""
        from .filters import make_filter

        return make_filter(self.filter, model if model is not None else self.make_model(),
                           **{**dict(self.filter_options), **config})

    def initial_particles(self, batch: int, particles: int, *, rng: RowRNG, model: Model | None = None):
        """A :class:`~torchbamdp.filters.ParticleBelief` b_0 of ``particles`` equally weighted draws per row from
        the prior of the true state (:meth:`sample_true_state`: the parameters held at the bounds, ``x0_std``),
        particle j of row i on ``rng.split(particles)``'s stream i * K + j; ``rng`` (B rows) is the rows'
        stream from then on."""
        from .filters.particle import ParticleBelief

        if not isinstance(rng, RowRNG) or rng.batch_size != batch:
            raise ValueError(f"rng: expected a RowRNG of {batch} rows, got {getattr(rng, 'batch_size', rng)!r}")
        model = model or self.make_model()
        x = self.sample_true_state(batch * particles, generator=rng.split(particles), model=model,
                                   dtype=model.dtype)
        return ParticleBelief.from_particles(x.view(batch, particles, -1), rng)

    @property
    def uncertain_x0(self) -> bool:
        """Whether the initial physical state is uncertain (``x0_std`` has an entry > 0)."""
        return self.x0_std is not None and any(s > 0 for s in self.x0_std)

    def initial_belief(self, batch: int, *, dtype: torch.dtype = torch.float64,
                       device: torch.device | str | None = None) -> Belief:
        """b_0: mean (x0, param_mean), covariance diag(x0_std^2 (0 without ``x0_std``), param_std^2), repeated
        ``batch`` times (an inverse parameter form maps the prior: ``Model.prior_moments``)."""
        pm = torch.tensor(self.param_mean, dtype=torch.float64)
        pv = torch.tensor(self.param_std, dtype=torch.float64) ** 2
        ref = self.reference_model()
        if getattr(ref, "param_form", "mass") not in ("mass", "direct"):
            pm, pv = ref.prior_moments(pm, pv.sqrt())
        mean = torch.cat([torch.tensor(self.x0, dtype=torch.float64), pm]).to(dtype=dtype, device=device)
        xv = torch.tensor(self.x0_std, dtype=torch.float64) ** 2 if self.uncertain_x0 else \
            torch.zeros(len(self.x0), dtype=torch.float64)
        var = torch.cat([xv, pv]).to(dtype=dtype, device=device)
        return Belief(mean.expand(batch, -1).clone(), torch.diag_embed(var.expand(batch, -1)).clone())

    def sample_true_state(self, batch: int, *, generator: torch.Generator | RowRNG, model: Model | None = None,
                          dtype: torch.dtype = torch.float64) -> torch.Tensor:
        """True augmented states s_0 (B, S): x0 (drawn from N(x0, diag(x0_std^2)) when ``x0_std`` has an entry
        > 0) and physical parameters drawn from the prior, held at the bounds, in the model's coordinates
        (``Model.params_from_physical``). Each row's draws come from its own stream (``RowRNG``), the
        parameters' and the state's under their own tags, so row j does not depend on B."""
        model = model or self.make_model(dtype=dtype)
        rng = generator if isinstance(generator, RowRNG) else RowRNG.from_generator(generator, batch)
        z = rng.normal((_TAG_PARAMS,), len(self.param_mean), dtype=dtype)
        p = torch.tensor(self.param_mean, dtype=dtype) + torch.tensor(self.param_std, dtype=dtype) * z
        x = torch.tensor(self.x0, dtype=dtype).expand(batch, -1)
        if self.uncertain_x0:
            x = x + torch.tensor(self.x0_std, dtype=dtype) * rng.normal((_TAG_X0,), len(self.x0), dtype=dtype)
        return torch.cat([x, model.params_from_physical(p)], -1)

    def to_dict(self) -> dict:
        """Plain data (logs, tables): the model as its name or ``module:qualname`` (instances: the class's,
        with ``"model_is_instance": True``)."""
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        m = self.model
        if not isinstance(m, str):
            obj = type(m) if isinstance(m, Model) else m
            d["model"] = f"{getattr(obj, '__module__', '?')}:{getattr(obj, '__qualname__', self.model_label)}"
            if isinstance(m, Model):
                d["model_is_instance"] = True
        d["param_mean"], d["param_std"], d["x0"] = list(self.param_mean), list(self.param_std), list(self.x0)
        d["model_options"] = dict(self.model_options)
        d["x0_std"] = None if self.x0_std is None else list(self.x0_std)
        d["filter_options"] = dict(self.filter_options)
        return d


def default_scenario(model: Any = "double-integrator") -> Scenario:
    """The default scenario of a model (docs/scenarios.md): the paper's 1D one (filtered on 1/m), the planar one, the
    light-dark one (``LightDark1D.scenario_defaults``), or, for your own model (class, factory, instance or
    ``"package.module:Class"``), the prior and initial state its class declares in an optional
    ``scenario_defaults`` dict (``x0``, ``param_mean``, ``param_std`` and any other Scenario field)."""
    if model == "double-integrator":  # the filter and parameter form from the consistency table
        # (docs/results.md): the EKF on theta = 1/m keeps |error| > 3 std at 0.25% (on m: 12-24%), at the
        # EKF's speed; Scenario() itself stays the paper's literal setting (EKF on m)
        return Scenario(model_options={"param_form": "inverse"}, filter="ekf")
    if model == "planar-manipulation":
        return Scenario(model="planar-manipulation", param_mean=(5.0, 2.0, 2.0, 0.5, 0.5),
                        param_std=(math.sqrt(10.0), math.sqrt(10.0), math.sqrt(10.0), 0.5, 0.5),
                        x0=(10.0, 10.0, 1.0, 0.0, 0.0, 0.0))
    return Scenario(model=model)  # the fields come from the model's scenario_defaults (Scenario._fill_defaults)
