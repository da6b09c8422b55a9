"""``check_model``: a conformance checker for user models, in the spirit of Gymnasium's ``check_env``."""

from __future__ import annotations

import math
import weakref

import torch

from ..filters.jacobian import value_and_jacobian
from .base import REWARDS, Model

__all__ = ["check_model", "check_run_model", "check_planner_model", "ModelError"]


def _fail(model: Model, what: str) -> None:
    raise AssertionError(f"{type(model).__name__}: {what}")


def _check_jacobian_hook(model: Model, s: torch.Tensor, u: torch.Tensor, fs: torch.Tensor, F: torch.Tensor) -> None:
    """A closed-form ``dynamics_and_jacobian`` (when the model has one) returns (B, S) and (B, S, S) tensors
    equal to ``dynamics`` and to autograd's Jacobian within 1e-12 (relative and absolute)."""
    out = model.dynamics_and_jacobian(s, u)
    if out is None:
        return
    b, S = s.shape
    if not (isinstance(out, tuple) and len(out) == 2 and all(isinstance(t, torch.Tensor) for t in out)
            and out[0].shape == (b, S) and out[1].shape == (b, S, S)):
        got = tuple(tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__ for t in out) \
            if isinstance(out, tuple) else type(out).__name__
        _fail(model, f"dynamics_and_jacobian(s, u) must return (value ({b}, {S}), jacobian ({b}, {S}, {S})) or "
                     f"None, got {got}")
    value, jac = (t.detach() for t in out)
    if not torch.allclose(value, fs, rtol=1e-12, atol=1e-12):
        _fail(model, f"dynamics_and_jacobian's value differs from dynamics(s, u) by up to "
                     f"{float((value - fs).abs().max()):.3g}")
    if not torch.allclose(jac, F, rtol=1e-12, atol=1e-12):
        _fail(model, f"dynamics_and_jacobian's jacobian differs from autograd's by up to "
                     f"{float((jac - F).abs().max()):.3g}")


def check_model(model: Model, *, batch: int = 5, seed: int = 0) -> None:
    """Check that ``model`` honours the :class:`~torchbamdp.models.Model` contract.

    Checks: names and dimensions agree; buffer shapes; ``dynamics``/``observe`` return (B, S)/(B, Z)
    finite tensors of the model's dtype; the parameter block is carried unchanged by ``dynamics``;
    rows are independent (row 0 alone equals row 0 in the batch); autograd reaches every output (the
    Jacobians are finite); a closed-form ``dynamics_and_jacobian`` equals ``dynamics`` and autograd's
    Jacobian to 1e-12; a declared constant observation Jacobian is constant; noise covariances are
    symmetric PSD of the right size; the reward is (B,), finite and at most 0 with the model's weights;
    ``position_index``/``velocity_index`` are valid state indices.

    Raises:
        AssertionError: naming the first broken rule.
    """
    if not isinstance(model, Model):
        raise TypeError(f"check_model: expected a torchbamdp.models.Model, got {type(model).__name__}")
    X, P, S, U, Z = model.x_dim, model.p_dim, model.s_dim, model.u_dim, model.z_dim
    if min(X, U, Z) < 1:
        _fail(model, f"needs at least one state, action and observation name, got X={X}, U={U}, Z={Z}")
    if S != X + P:
        _fail(model, "s_dim must equal x_dim + p_dim")
    names = model.augmented_names
    if len(set(names)) != len(names):
        _fail(model, f"state and parameter names must be distinct, got {names}")
    for name, n in (("process_noise_std", X), ("measurement_noise_std", Z), ("param_drift_std", P),
                    ("param_lower", P), ("u_max", U), ("state_reward_weights", X), ("action_reward_weights", U)):
        t = getattr(model, name)
        if t.shape != (n,):
            _fail(model, f"{name} must have shape ({n},), got {tuple(t.shape)}")
    for idx_name in ("position_index", "velocity_index"):
        idx = getattr(model, idx_name)
        if len(idx) != U or not all(0 <= i < X for i in idx):
            _fail(model, f"{idx_name} must hold {U} indices into the state (0..{X - 1}), got {idx}")
    if model.reward_kind not in REWARDS:
        _fail(model, f"reward_kind must be one of {REWARDS}")
    dtype, dev = model.dtype, model.device
    g = torch.Generator(device=dev).manual_seed(seed)
    lb = torch.where(torch.isfinite(model.param_lower), model.param_lower, torch.zeros_like(model.param_lower))
    x = torch.randn(batch, X, generator=g, dtype=dtype, device=dev)
    p = lb + 1.0 + torch.rand(batch, P, generator=g, dtype=dtype, device=dev)
    s = torch.cat([x, p], -1)
    u = (2 * torch.rand(batch, U, generator=g, dtype=dtype, device=dev) - 1) * model.u_max
    with torch.no_grad():
        fs = model.dynamics(s, u)
        hs = model.observe(s, u)
    for what, out, n in (("dynamics", fs, S), ("observe", hs, Z)):
        if not isinstance(out, torch.Tensor) or out.shape != (batch, n):
            _fail(model, f"{what}(s, u) must return shape ({batch}, {n}), got "
                         f"{getattr(out, 'shape', type(out).__name__)}")
        if out.dtype != dtype:
            _fail(model, f"{what} must return the model's dtype {dtype}, got {out.dtype}")
        if not bool(torch.isfinite(out).all()):
            _fail(model, f"{what} returned non-finite values")
    if not torch.equal(fs[:, X:], s[:, X:]):
        _fail(model, "dynamics must carry the parameter block unchanged")
    with torch.no_grad():
        f0, h0 = model.dynamics(s[:1], u[:1]), model.observe(s[:1], u[:1])
    if not (torch.allclose(f0, fs[:1], rtol=1e-12, atol=1e-12) and torch.allclose(h0, hs[:1], rtol=1e-12,
                                                                                   atol=1e-12)):
        _fail(model, "batch rows must be independent (row 0 alone differs from row 0 in the batch)")
    _, F = value_and_jacobian(model.dynamics, s, u, S)
    _, H = value_and_jacobian(model.observe, s, u, Z)
    if not (bool(torch.isfinite(F).all()) and bool(torch.isfinite(H).all())):
        _fail(model, "autograd Jacobians must be finite at interior points")
    _check_jacobian_hook(model, s, u, fs, F)
    if model.constant_observation_jacobian and not torch.allclose(H, H[:1].expand_as(H), rtol=1e-12, atol=1e-12):
        _fail(model, "declares constant_observation_jacobian but the observation Jacobian varies with s and u")
    for what, c, n in (("process_noise_cov", model.process_noise_cov(), S),
                       ("measurement_noise_cov", model.measurement_noise_cov(), Z)):
        if c.shape != (n, n):
            _fail(model, f"{what}() must be ({n}, {n}), got {tuple(c.shape)}")
        if not torch.allclose(c, c.T) or float(torch.linalg.eigvalsh(c)[0]) < -1e-12:
            _fail(model, f"{what}() must be symmetric positive semi-definite")
    r = model.reward(s, u)
    if r.shape != (batch,) or not bool(torch.isfinite(r).all()):
        _fail(model, f"reward(s, u) must return ({batch},) finite values, got {tuple(r.shape)}")
    rx = model.reward(s[:, :X], u)
    if not torch.allclose(r, rx):
        _fail(model, "reward must accept a state (B, X) or an augmented state (B, S) alike")
    if bool((model.state_reward_weights <= 0).all() and (model.action_reward_weights <= 0).all()):
        if bool((r > 0).any()):
            _fail(model, "with non-positive weights the reward must be <= 0")
    if not math.isfinite(model.dt) or model.dt <= 0:
        _fail(model, "dt must be positive")


# ----- the quick check at the start of every run -----------------------------------------------------------------

class ModelError(ValueError):
    """A model (or the planner's model) breaks the contract where a run starts or during a run: the message
    names the model's method and what it returned."""


_CHECKED: "weakref.WeakKeyDictionary[Model, tuple]" = weakref.WeakKeyDictionary()  # model -> cache_key checked


def _describe(out) -> str:
    if isinstance(out, torch.Tensor):
        return f"a {out.dtype} tensor of shape {tuple(out.shape)}"
    return type(out).__name__


def _probe_rows(model: Model, mean0: torch.Tensor | None, std0: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Three rows (s (3, S), u (3, U)): the start belief's mean and +-0.5 std (parameters held in the bounds;
    without a belief: zeros and the parameters at 1 past the lower bound), actions 0 and +-u_max / 2."""
    dtype, dev = model.dtype, model.device
    c = torch.tensor([0.0, 0.5, -0.5], dtype=dtype, device=dev)
    if mean0 is None:
        lb = torch.where(torch.isfinite(model.param_lower), model.param_lower, torch.zeros_like(model.param_lower))
        mean0 = torch.cat([torch.zeros(model.x_dim, dtype=dtype, device=dev), lb + 1.0])
        std0 = torch.zeros_like(mean0)
    s = mean0.to(dtype=dtype, device=dev) + c[:, None] * std0.to(dtype=dtype, device=dev)
    X = model.x_dim
    p = torch.maximum(torch.minimum(s[:, X:], model.param_upper), model.param_lower)
    s = torch.cat([s[:, :X], p], 1)
    u = c[:, None] * model.u_max
    return s, u


def check_run_model(model: Model, *, role: str = "model", mean0: torch.Tensor | None = None,
                    std0: torch.Tensor | None = None, dtype: torch.dtype | None = None) -> None:
    """The fast contract check made where a run starts (:func:`~torchbamdp.simulate`): on three rows near the
    start belief (``mean0`` (S,), ``std0`` (S,)), ``dynamics`` and ``observe`` return tensors of shape (3, S) and
    (3, Z) in the model's dtype, finite, the parameter block carried unchanged; ``reward`` returns (3,) finite
    values. ``dtype``: the dtype the run computes in (the model's must equal it). Cached per model instance
    (until a buffer changes): a sweep checks each model once. The full check is :func:`check_model`.

    Raises:
        ModelError: naming ``role``, the model's class and method, and what it returned.
    """
    if not isinstance(model, Model):
        raise ModelError(f"{role}: expected a torchbamdp.models.Model, got {type(model).__name__}")
    key = model.cache_key()
    if key is not None and _CHECKED.get(model) == key:
        return
    name = type(model).__name__
    if dtype is not None and model.dtype != dtype:
        raise ModelError(f"{role}: {name} holds {model.dtype} buffers, the run computes in {dtype} (a model class "
                         f"must pass the dtype keyword it is given on to Model.__init__)")
    S, Z = model.s_dim, model.z_dim
    s, u = _probe_rows(model, mean0, std0)
    X = model.x_dim
    where = f"at s = {s[0].tolist()}, u = {u[0].tolist()} (and +-0.5 std, +-u_max / 2)"
    with torch.no_grad():
        outs = {}
        for meth in ("dynamics", "observe", "reward"):
            try:
                outs[meth] = getattr(model, meth)(s, u)
            except Exception as e:
                raise ModelError(f"{role}: {name}.{meth}(s (3, {S}), u (3, {model.u_dim})) raised "
                                 f"{type(e).__name__}: {e}") from e
    for meth, shape in (("dynamics", (3, S)), ("observe", (3, Z)), ("reward", (3,))):
        out = outs[meth]
        if not isinstance(out, torch.Tensor) or tuple(out.shape) != shape:
            raise ModelError(f"{role}: {name}.{meth}(s (3, {S}), u (3, {model.u_dim})) returned {_describe(out)}, "
                             f"expected shape {shape}")
        if out.dtype != model.dtype:
            raise ModelError(f"{role}: {name}.{meth} returned {out.dtype}, expected the model's dtype {model.dtype}")
        if not bool(torch.isfinite(out).all()):
            raise ModelError(f"{role}: {name}.{meth} returned non-finite values {out.tolist()} {where}")
    if not torch.equal(outs["dynamics"][:, X:], s[:, X:]):
        raise ModelError(f"{role}: {name}.dynamics changed the parameter block {model.param_names}: "
                         f"{s[:, X:].tolist()} -> {outs['dynamics'][:, X:].tolist()} (it must carry them unchanged; "
                         f"parameters drift only through the filter's process noise)")
    if key is not None:
        _CHECKED[model] = key


def check_planner_model(planner_model: Model, model: Model) -> None:
    """The planner was built for ``model``: same class, state / parameter / action dimensions and dtype.

    Raises:
        ModelError: naming what differs.
    """
    if planner_model is model:
        return
    got = (type(planner_model).__name__, planner_model.x_dim, planner_model.p_dim, planner_model.u_dim,
           planner_model.dtype)
    want = (type(model).__name__, model.x_dim, model.p_dim, model.u_dim, model.dtype)
    if got != want:
        raise ModelError(f"planner: built for {got[0]} (X={got[1]}, P={got[2]}, U={got[3]}, {got[4]}), the scenario's "
                         f"model is {want[0]} (X={want[1]}, P={want[2]}, U={want[3]}, {want[4]}); build it with "
                         f"make_planner(name, scenario.make_model())")
