"""Build a model from the matrices A(p), B(p), C(p), D(p) of Sec. III."""

from __future__ import annotations

from typing import Callable, Sequence

import torch
from torch import Tensor

from .base import Model

__all__ = ["LinearGaussianModel"]

MatrixFn = Callable[[Tensor], Tensor]


class LinearGaussianModel(Model):
    """x' = A(p) x + B(p) u + v,  o = C(p) x + D(p) u + w, with p unknown and constant (Sec. III).

    Each of ``A``, ``B``, ``C``, ``D`` is a function of the parameters p: (B, P) returning a batch of
    matrices, (B, X, X), (B, X, U), (B, Z, X) and (B, Z, U); a tensor of the unbatched shape is also
    accepted for a matrix that does not depend on p. The EKF linearises the augmented system in (x, p)
    by autograd, so the functions only need to be written with torch operations.

    Args:
        A, B, C, D: the matrix functions (or constant tensors).
        state_names, param_names, action_names, observation_names: names, which also fix X, P, U, Z.
        dt: the time step the matrices are discretised with.
        u_max: action bound, one or U numbers.
        param_lower: lower bounds of p (``-inf`` for none), one or P numbers.
        state_reward_weights, action_reward_weights: the (negative) reward weights.
        position_index, velocity_index: for each action, the state index it drives (roll-out controller);
            default: action j drives state j; without a velocity index
            the roll-out controller's K_d must stay 0.
        process_noise_std, measurement_noise_std, param_drift_std, reward, dtype: as for every model.
    """

    def __init__(self, A: MatrixFn | Tensor, B: MatrixFn | Tensor, C: MatrixFn | Tensor, D: MatrixFn | Tensor | None
                 = None, *, state_names: Sequence[str], param_names: Sequence[str], action_names: Sequence[str],
                 observation_names: Sequence[str], dt: float = 0.1, u_max=1.0, param_lower=float("-inf"),
                 state_reward_weights=-1.0, action_reward_weights=-0.1, position_index: Sequence[int] | None
                 = None, velocity_index: Sequence[int] | None = None, process_noise_std=0.1,
                 measurement_noise_std=0.0, param_drift_std=1e-3, reward: str = "l1",
                 dtype: torch.dtype = torch.float64) -> None:
        u = len(action_names)
        pos = list(range(u)) if position_index is None else position_index
        vel = list(pos) if velocity_index is None else velocity_index
        self._fns = {"A": A, "B": B, "C": C, "D": D}
        super().__init__(dt=dt, process_noise_std=process_noise_std, measurement_noise_std=measurement_noise_std,
                         param_drift_std=param_drift_std, param_lower=param_lower, u_max=u_max,
                         state_reward_weights=state_reward_weights, action_reward_weights=action_reward_weights,
                         position_index=pos, velocity_index=vel, reward=reward, dtype=dtype,
                         state_names=state_names, param_names=param_names, action_names=action_names,
                         observation_names=observation_names)

    def matrix(self, name: str, p: Tensor) -> Tensor:
        """Evaluate matrix ``name`` ("A", "B", "C" or "D") at p: (B, P) -> (B, rows, cols), shape-checked."""
        rows, cols = {"A": (self.x_dim, self.x_dim), "B": (self.x_dim, self.u_dim),
                      "C": (self.z_dim, self.x_dim), "D": (self.z_dim, self.u_dim)}[name]
        fn = self._fns[name]
        b = p.shape[0]
        if fn is None:
            return p.new_zeros(b, rows, cols)
        m = fn(p) if callable(fn) else torch.as_tensor(fn, dtype=p.dtype, device=p.device)
        if m.shape == (rows, cols):
            m = m.expand(b, rows, cols)
        if m.shape != (b, rows, cols):
            raise ValueError(f"{name}(p): expected shape ({b}, {rows}, {cols}) or ({rows}, {cols}), "
                             f"got {tuple(m.shape)}")
        return m

    def dynamics(self, s: Tensor, u: Tensor) -> Tensor:
        x, p = self.split(s)
        xn = (self.matrix("A", p) @ x.unsqueeze(-1) + self.matrix("B", p) @ u.unsqueeze(-1)).squeeze(-1)
        return torch.cat([xn, p], dim=-1)

    def observe(self, s: Tensor, u: Tensor) -> Tensor:
        x, p = self.split(s)
        return (self.matrix("C", p) @ x.unsqueeze(-1) + self.matrix("D", p) @ u.unsqueeze(-1)).squeeze(-1)
