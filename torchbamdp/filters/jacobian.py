"""Batched Jacobians by reverse-mode autograd, the one place the package differentiates a model, and the
dispatch to a model's optional closed-form dynamics Jacobian (``Model.dynamics_and_jacobian``)."""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

__all__ = ["value_and_jacobian", "dynamics_and_jacobian"]

_EYES: dict = {}


def _tiled_eye(out_dim: int, batch: int, like: Tensor) -> Tensor:
    key = (out_dim, batch, like.dtype, like.device)
    eye = _EYES.get(key)
    if eye is None:
        if len(_EYES) > 64:
            _EYES.clear()
        eye = torch.eye(out_dim, dtype=like.dtype, device=like.device).repeat(batch, 1)
        _EYES[key] = eye
    return eye


def value_and_jacobian(fn: Callable[[Tensor, Tensor], Tensor], s: Tensor, u: Tensor, out_dim: int, *,
                       create_graph: bool = False) -> tuple[Tensor, Tensor]:
    """Evaluate ``fn(s, u)`` and its Jacobian with respect to s in one forward and one backward pass.

    Each row of s is repeated ``out_dim`` times; copy ``j`` of row ``b`` back-propagates the unit vector
    e_j, so a single ``autograd.grad`` call returns every Jacobian row of every batch row. This measured
    faster than ``vmap(jacrev)`` and ``jacrev`` of the batch sum on small systems (docs/benchmarks.md).

    Args:
        fn: a batch-row independent function, s: (B, S), u: (B, U) -> (B, out_dim).
        s: Tensor  # (B, S) the linearisation point
        u: Tensor  # (B, U)
        out_dim: the output dimension of ``fn``.
        create_graph: keep the graph so that the value and Jacobian are differentiable (gradcheck,
            tuning); otherwise both are returned detached from s.

    Returns:
        value: Tensor  # (B, out_dim)
        jac: Tensor    # (B, out_dim, S)
    """
    b, sd = s.shape
    with torch.enable_grad():
        if create_graph and s.requires_grad:
            se = s.repeat_interleave(out_dim, 0)
            leaf = se
        else:
            leaf = s.detach().repeat_interleave(out_dim, 0).requires_grad_()
            se = leaf
        ue = u.repeat_interleave(out_dim, 0)
        out = fn(se, ue)
        if out.shape != (b * out_dim, out_dim):
            raise ValueError(f"model output: expected shape ({b * out_dim}, {out_dim}) for input {tuple(se.shape)}, "
                             f"got {tuple(out.shape)}")
        (g,) = torch.autograd.grad(out, leaf, _tiled_eye(out_dim, b, out), create_graph=create_graph)
    value = out.view(b, out_dim, out_dim)[:, 0]
    if not create_graph:
        value = value.detach()
    return value, g.view(b, out_dim, sd)


def dynamics_and_jacobian(model, s: Tensor, u: Tensor, *, create_graph: bool = False) -> tuple[Tensor, Tensor]:
    """``model.dynamics(s, u)`` (B, S) and its Jacobian in s (B, S, S): the model's closed form
    (``Model.dynamics_and_jacobian``) where it has one, else :func:`value_and_jacobian` (autograd).

    Raises:
        ValueError: naming ``<Model>.dynamics_and_jacobian`` when the closed form returns anything but a
            pair of tensors of shapes (B, S) and (B, S, S).
    """
    out = model.dynamics_and_jacobian(s, u)
    if out is None:
        return value_and_jacobian(model.dynamics, s, u, model.s_dim, create_graph=create_graph)
    b, sd = s.shape
    if not (isinstance(out, tuple) and len(out) == 2 and isinstance(out[0], Tensor) and isinstance(out[1], Tensor)
            and out[0].shape == (b, sd) and out[1].shape == (b, sd, sd)):
        got = tuple(tuple(o.shape) if isinstance(o, Tensor) else type(o).__name__ for o in out) \
            if isinstance(out, tuple) else type(out).__name__
        raise ValueError(f"{type(model).__name__}.dynamics_and_jacobian(s, u): expected (value, jacobian) of "
                         f"shapes ({b}, {sd}) and ({b}, {sd}, {sd}) for s of shape {tuple(s.shape)}, got {got}")
    return out
