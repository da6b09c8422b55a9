"""Gaussian beliefs over the augmented state: a value, never mutated."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .shapes import check_finite, check_symmetric_psd, check_tensor

__all__ = ["Belief"]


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

    def validate(self, *, name: str = "belief", s_dim: int | None = None) -> "Belief":
        """Check values: finite mean, symmetric PSD covariance, and S equal to ``s_dim`` when given."""
        if s_dim is not None and self.dim != s_dim:
            raise ValueError(f"{name}.mean: expected shape (B, {s_dim}), got {tuple(self.mean.shape)}")
        check_finite(f"{name}.mean", self.mean)
        check_symmetric_psd(f"{name}.cov", self.cov)
        return self
