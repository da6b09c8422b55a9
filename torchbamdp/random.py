"""Counter-based random numbers addressed per batch row.

``torch.randn(B, n, generator=g)`` gives row ``i`` numbers that depend on ``B`` (the CPU kernel
changes path with the tensor size), so a row of a batched run would not equal the same row run
alone. :class:`RowRNG` instead derives every draw from a hash of (row key, tag, element index):
row ``i`` sees the same numbers whatever the other rows are, and draws are *addressed* by a tag
rather than taken in sequence, so a loop that stops early for some rows cannot shift the numbers
of the rest. The hash is splitmix64's finaliser on int64 tensors (wrapping arithmetic).

Keys come from an explicit ``torch.Generator``: one 62-bit seed is drawn from it per
:meth:`RowRNG.from_generator` call and mixed with each row's id. Library code never touches the
global RNG.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["RowRNG"]

_M1 = -4658895280553007687  # 0xbf58476d1ce4e5b9 as a signed int64
_M2 = -7723592293110705685  # 0x94d049bb133111eb
_GOLD = -7046029254386353131  # 0x9e3779b97f4a7c15


def _srl(z: Tensor, k: int) -> Tensor:
    """Logical right shift of int64."""
    return (z >> k) & ((1 << (64 - k)) - 1)


def _mix(z: Tensor) -> Tensor:
    z = (z ^ _srl(z, 30)) * _M1
    z = (z ^ _srl(z, 27)) * _M2
    return z ^ _srl(z, 31)


def _mix_int(z: int) -> int:
    m = (1 << 64) - 1
    z &= m
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & m
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & m
    z ^= z >> 31
    return z - (1 << 64) if z >= (1 << 63) else z


def _tag_key(tag: tuple[int, ...], h: int = 0x1234567) -> int:
    """The int64 key of a tag (a tuple of ints), hashed element by element; ``h`` continues from the key of a
    prefix: ``_tag_key(b, _tag_key(a)) == _tag_key(a + b)``."""
    for t in tag:
        h = _mix_int(h + int(t) * 0x9E3779B97F4A7C15 + 1)
    return h


@dataclass(frozen=True)
class RowRNG:
    """Independent random streams, one per batch row.

    Attributes:
        keys: Tensor  # (B,) int64, one key per row
    """

    keys: Tensor  # (B,)

    @classmethod
    def from_generator(cls, generator: torch.Generator | None, batch: int, *, row_ids: Tensor | None = None,
                       device: torch.device | str | None = None) -> "RowRNG":
        """Draw one seed from ``generator`` and give row ``i`` the key mix(seed, row_ids[i]).

        Args:
            generator: the source of the seed; ``None`` uses a fresh, nondeterministic generator.
            batch: B.
            row_ids: (B,) integer ids; defaults to ``arange(B)``. Row ``j`` of a batch and a batch of one
                with ``row_ids=[j]`` get the same stream.
            device: where the keys live (the belief's device).
        """
        if generator is None:
            generator = torch.Generator()
            generator.seed()
        gdev = generator.device
        seed = int(torch.randint(0, 2**62, (1,), generator=generator, device=gdev).item())
        if row_ids is None:
            row_ids = torch.arange(batch, dtype=torch.int64, device=device)
        else:
            row_ids = torch.as_tensor(row_ids, dtype=torch.int64, device=device)
            if row_ids.shape != (batch,):
                raise ValueError(f"row_ids: expected shape ({batch},), got {tuple(row_ids.shape)}")
        return cls(_mix(_mix(row_ids * _GOLD + seed)))

    def __getitem__(self, index) -> "RowRNG":
        return RowRNG(self.keys[index])

    def child(self, tag: tuple[int, ...]) -> "RowRNG":
        """Independent streams for a sub-purpose addressed by ``tag``: row i's key mixed with the tag's (row i of
        the child depends only on row i's key)."""
        return RowRNG(_mix(self.keys + _tag_key(tuple(tag))))

    def split(self, n: int) -> "RowRNG":
        """B * n streams, row-major: n independent streams per row (row i's in rows i * n .. i * n + n - 1),
        e.g. one per particle, each depending only on row i's key."""
        idx = (torch.arange(n, dtype=torch.int64, device=self.keys.device) + 1) * _GOLD
        return RowRNG(_mix(self.keys.unsqueeze(1) + idx).reshape(-1))

    @property
    def batch_size(self) -> int:
        return self.keys.shape[0]

    def _bits(self, tag: tuple[int, ...], n: int) -> Tensor:
        """(B, n) int64 pseudo-random words for ``tag``."""
        base = _mix(self.keys + _tag_key(tag))  # (B,)
        idx = torch.arange(n, dtype=torch.int64, device=self.keys.device) * _GOLD
        return _mix(base.unsqueeze(1) + idx)

    def uniform(self, tag: tuple[int, ...], *tail: int, dtype: torch.dtype = torch.float64) -> Tensor:
        """Uniform numbers in [0, 1), shape (B, *tail)."""
        n = math.prod(tail)
        u = _srl(self._bits(tag, n), 11).to(dtype) * (2.0 ** -53)
        return u.view(self.batch_size, *tail)

    def normal(self, tag: tuple[int, ...], *tail: int, dtype: torch.dtype = torch.float64) -> Tensor:
        """Standard normal numbers, shape (B, *tail), by the Box-Muller transform."""
        n = math.prod(tail)
        bits = self._bits(tag, 2 * n)
        u1 = (_srl(bits[:, :n], 11).to(dtype) + 1.0) * (2.0 ** -53)  # (0, 1]
        u2 = _srl(bits[:, n:], 11).to(dtype) * (2.0 ** -53)
        z = torch.sqrt(-2.0 * torch.log(u1)) * torch.cos((2.0 * math.pi) * u2)
        return z.view(self.batch_size, *tail)

    def integers(self, tag: tuple[int, ...], high: Tensor) -> Tensor:
        """One integer per row, uniform in [0, high) for ``high`` (B,) >= 1."""
        u = self.uniform(tag, 1).squeeze(1)
        return torch.minimum((u * high).long(), high.long() - 1)
