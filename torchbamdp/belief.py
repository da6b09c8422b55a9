"""Gaussian beliefs over the augmented state: a value, never mutated."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .shapes import check_finite, check_symmetric_psd, check_tensor

#: Tolerance of the validity rule, relative to the largest entry of each covariance (as check_symmetric_psd).
VALID_ATOL = 1e-9


def valid_moments(mean: Tensor, cov: Tensor, *, atol: float = VALID_ATOL) -> Tensor:
    """The one validity rule for beliefs, on raw tensors: (B,) True where

    * every entry of mean (B, S) and cov (B, S, S) is finite,
    * cov is symmetric to ``atol`` relative to its largest entry (at least 1), and
    * cov is positive semi-definite to the same tolerance: cov + atol * scale * I has a Cholesky factor
      (the smallest eigenvalue is above -atol * scale, the criterion of
      :func:`~torchbamdp.shapes.check_symmetric_psd`, without an eigendecomposition).

    The search tree (a child belief or a roll-out step that breaks it is *diverged*) and the closed loop (an
    update that breaks it keeps the previous belief) both use this rule; a row that fails it never raises.
    """
    ok = torch.isfinite(mean).all(-1) & torch.isfinite(cov).flatten(1).all(-1)
    safe = torch.where(ok.view(-1, 1, 1), cov, torch.zeros_like(cov))
    scale = safe.abs().amax(dim=(-1, -2)).clamp_min(1.0)
    asym = (safe - safe.transpose(-1, -2)).abs().amax(dim=(-1, -2)) / scale
    eye = torch.eye(cov.shape[-1], dtype=cov.dtype, device=cov.device)
    sym = 0.5 * (safe + safe.transpose(-1, -2)) + (atol * scale).view(-1, 1, 1) * eye
    _, info = torch.linalg.cholesky_ex(sym)
    return ok & (asym <= atol) & (info == 0)


def valid_rows(belief: "Belief", *, atol: float = VALID_ATOL) -> Tensor:
    """(B,) True where ``belief`` row is valid: :func:`valid_moments` of its mean and covariance."""
    return valid_moments(belief.mean, belief.cov, atol=atol)

__all__ = ["Belief", "valid_rows", "valid_moments"]


@dataclass(frozen=True)
class Belief:
    """A batch of Gaussian beliefs N(mean, cov) over the augmented state s = (x, p).

    Attributes:
        mean: Tensor  # (B, S) physical state first, then the unknown parameters
        cov: Tensor   # (B, S, S) symmetric positive semi-definite

    Construction checks shapes only (cheap); :meth:`validate` checks values.
    """

    mean: Tensor  # (B, S)
    cov: Tensor  # (B, S, S)

    def __post_init__(self) -> None:
        check_tensor("belief.mean", self.mean, ("B", "S"))
        b, s = self.mean.shape
        check_tensor("belief.cov", self.cov, (b, s, s))
        if self.cov.dtype != self.mean.dtype or self.cov.device != self.mean.device:
            raise ValueError(f"belief.cov: expected dtype/device {self.mean.dtype}/{self.mean.device} like mean, "
                             f"got {self.cov.dtype}/{self.cov.device}")

    @classmethod
    def from_diagonal(cls, mean: Tensor, var: Tensor) -> "Belief":
        """Belief with diagonal covariance; ``mean`` (B, S) or (S,), ``var`` broadcastable to it."""
        mean = torch.as_tensor(mean)
        if mean.ndim == 1:
            mean = mean.unsqueeze(0)
        var = torch.as_tensor(var, dtype=mean.dtype, device=mean.device).expand_as(mean)
        return cls(mean, torch.diag_embed(var).clone())

    @property
    def batch_size(self) -> int:
        """B."""
        return self.mean.shape[0]

    @property
    def dim(self) -> int:
        """S."""
        return self.mean.shape[1]

    @property
    def dtype(self) -> torch.dtype:
        return self.mean.dtype

    @property
    def device(self) -> torch.device:
        return self.mean.device

    def __len__(self) -> int:
        return self.batch_size

    def __getitem__(self, index) -> "Belief":
        """Select rows; an integer keeps the batch dimension (B = 1)."""
        if isinstance(index, int):
            index = slice(index, index + 1 if index != -1 else None)
        return Belief(self.mean[index], self.cov[index])

    def to(self, *args, **kwargs) -> "Belief":
        """Same as ``Tensor.to`` applied to both fields."""
        return Belief(self.mean.to(*args, **kwargs), self.cov.to(*args, **kwargs))

    def detach(self) -> "Belief":
        return Belief(self.mean.detach(), self.cov.detach())

    def expand(self, batch: int) -> "Belief":
        """Repeat a B = 1 belief ``batch`` times (a copy, not a view)."""
        if self.batch_size != 1:
            raise ValueError(f"belief: expand needs batch size 1, got {self.batch_size}")
        return Belief(self.mean.expand(batch, -1).clone(), self.cov.expand(batch, -1, -1).clone())

    @staticmethod
    def cat(beliefs: "list[Belief]") -> "Belief":
        return Belief(torch.cat([b.mean for b in beliefs]), torch.cat([b.cov for b in beliefs]))

    def std(self) -> Tensor:
        """Marginal standard deviations, (B, S)."""
        return torch.diagonal(self.cov, dim1=-2, dim2=-1).clamp_min(0).sqrt()

    def valid_rows(self) -> Tensor:
        """(B,) :func:`valid_rows` of this belief: the one validity rule shared by planners and the closed loop."""
        return valid_moments(self.mean, self.cov)

    def validate(self, *, name: str = "belief", s_dim: int | None = None) -> "Belief":
        """Check values: finite mean, symmetric PSD covariance, and S equal to ``s_dim`` when given."""
        if s_dim is not None and self.dim != s_dim:
            raise ValueError(f"{name}.mean: expected shape (B, {s_dim}), got {tuple(self.mean.shape)}")
        check_finite(f"{name}.mean", self.mean)
        check_symmetric_psd(f"{name}.cov", self.cov)
        return self
