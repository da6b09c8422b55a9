"""The one shape legend of torchbamdp, and the checks applied where user data enters.

Every tensor in the package is batch-first. Fields and arguments carry a comment with their shape in
these letters:

====  =====================================================================================
B     batch: independent beliefs, trees or trials advanced together
X     physical state dimension (``model.x_dim``)
P     unknown-parameter dimension (``model.p_dim``)
S     augmented dimension X + P (``model.s_dim``): physical state first, then parameters
U     action dimension (``model.u_dim``)
Z     observation dimension (``model.z_dim``)
T     time steps of a closed-loop run
N     belief nodes of a search tree (``n_iterations + 1``)
Ka    action slots per belief node (``ceil(k_action * n**alpha_action) + 1``)
Ks    child slots per action edge (``ceil(k_state * n**alpha_state) + 1``)
====  =====================================================================================

The helpers below raise ``ValueError`` naming the argument, the expected shape or range and what
was given. They are called at public entry points only; the inner loops of the planner trust
their own data.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

__all__ = ["check_tensor", "check_finite", "check_symmetric_psd", "valid_gaussian_rows"]


def _fmt(shape: Sequence[int | str | None]) -> str:
    return "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"


def check_tensor(name: str, x: object, shape: Sequence[int | str | None], *, dtype: torch.dtype | None = None,
                 device: torch.device | None = None) -> Tensor:
    """Check that ``x`` is a tensor of the given shape (``None`` or a letter matches any size).

    Returns ``x`` unchanged. Raises ``ValueError`` naming ``name`` otherwise.
    """
    if not isinstance(x, Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor of shape {_fmt(shape)}, got {type(x).__name__}")
    if x.ndim != len(shape) or any(isinstance(s, int) and s != d for s, d in zip(shape, x.shape)):
        raise ValueError(f"{name}: expected shape {_fmt(shape)}, got {tuple(x.shape)}")
    if dtype is not None and x.dtype != dtype:
        raise ValueError(f"{name}: expected dtype {dtype}, got {x.dtype}")
    if device is not None and x.device != torch.device(device):
        raise ValueError(f"{name}: expected device {device}, got {x.device}")
    return x


def check_finite(name: str, x: Tensor) -> Tensor:
    """Raise ``ValueError`` if ``x`` holds NaN or infinity, saying where the first one is."""
    bad = ~torch.isfinite(x)
    if bool(bad.any()):
        idx = tuple(int(i) for i in bad.nonzero()[0])
        raise ValueError(f"{name}: expected finite values, got {x[idx].item()} at index {idx}")
    return x


def _psd_stats(cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Relative asymmetry (B,), smallest eigenvalue (B,) and that eigenvalue relative to the scale (B,)."""
    scale = cov.abs().amax(dim=(-1, -2)).clamp_min(1.0)
    asym = (cov - cov.transpose(-1, -2)).abs().amax(dim=(-1, -2)) / scale
    eig = torch.linalg.eigvalsh(0.5 * (cov + cov.transpose(-1, -2)))[..., 0]
    return asym, eig, eig / scale


def valid_gaussian_rows(mean: Tensor, cov: Tensor, *, atol: float = 1e-9) -> Tensor:
    """Alias of :func:`torchbamdp.belief.valid_moments`, the one validity rule for beliefs."""
    from .belief import valid_moments

    return valid_moments(mean, cov, atol=atol)


def check_symmetric_psd(name: str, cov: Tensor, *, atol: float = 1e-9) -> Tensor:
    """Check that every matrix of ``cov`` (B, S, S) is symmetric and positive semi-definite (tolerance
    ``atol`` relative to the largest entry of each matrix)."""
    check_finite(name, cov)
    asym, eig, low = _psd_stats(cov)
    if bool((asym > atol).any()):
        row = int(torch.argmax(asym))
        raise ValueError(f"{name}: expected symmetric matrices, row {row} has asymmetry {float(asym[row]):.3g}")
    if bool((low < -atol).any()):
        row = int(torch.argmin(low))
        raise ValueError(f"{name}: expected positive semi-definite matrices, row {row} has eigenvalue "
                         f"{float(eig[row]):.3g}")
    return cov
