"""The generative model G(b, a) -> (b', r) of the belief MDP (Sec. III), batched."""

from __future__ import annotations

import torch
from torch import Tensor

from .belief import Belief
from .filters.ekf import EKF
from .filters.smallmat import eig_root
from .models.base import Model
from .random import RowRNG
from .shapes import check_tensor

__all__ = ["BeliefMDP", "sample_gaussian", "REWARD_AT"]

REWARD_AT = ("mean", "sample")
"""Where G evaluates the reward: at the belief mean (the paper) or at the state it draws from the belief."""


def _chol_psd(cov: Tensor) -> Tensor:
    """A lower factor L with L L^T ~= cov for (B, S, S) PSD matrices, including singular ones."""
    s = cov.shape[-1]
    eye = torch.eye(s, dtype=cov.dtype, device=cov.device)
    scale = torch.diagonal(cov, dim1=-2, dim2=-1).amax(-1).clamp_min(1.0)
    L, info = torch.linalg.cholesky_ex(cov + (1e-12 * scale)[:, None, None] * eye)
    if bool((info > 0).any()):  # not PSD to working precision: clip the spectrum of those rows
        rows = (info > 0).nonzero().squeeze(1)
        L = L.index_put((rows,), eig_root(0.5 * (cov[rows] + cov[rows].transpose(-1, -2))))
    return L


def sample_gaussian(mean: Tensor, cov: Tensor, rng: RowRNG, tag: tuple[int, ...]) -> Tensor:
    """One draw from N(mean, cov) per row. mean: (B, S), cov: (B, S, S) -> (B, S)."""
    z = rng.normal(tag, mean.shape[1], dtype=mean.dtype)
    return mean + (_chol_psd(cov) @ z.unsqueeze(-1)).squeeze(-1)


class BeliefMDP:
    """G(b, a): the belief-MDP transition of Sec. III, for B beliefs at once.

    One call: (1) sample s ~ b with the parameters held at their lower bounds; (2) s' = f(s, a) + v,
    v ~ N(0, diag(Q, P_drift)), parameters again held at their bounds; (3) a random observation o = h(s', a) + w, w ~ N(0, R) (not the most likely
    one); (4) b' = EKF.step(b, a, o); (5) r = R(mean(b), a), the reward at the current belief mean
    (``reward_at="sample"``: at the state drawn in (1)).

    ``learn_params=False`` is the information ablation: a model of the future that does not learn the
    parameters. Step (4)'s update leaves the parameters' mean and their covariance block at the predicted
    values (the state block and the state-parameter cross-covariance are updated as usual). Where the
    observation does not depend on the parameters (dh/dp = 0, the 1D model) and no bound is active this is
    exactly the Schmidt-Kalman "consider" update, the Kalman update with the parameters' gain rows set to
    zero (Schmidt, 1966; Simon, "Optimal State Estimation", 2006, Sec. 7.5). Elsewhere it keeps the updated
    state block and restores the parameter block, which keeps the covariance PSD (a PSD matrix, the
    update's parameter-block decrease, is added back to one diagonal block). The planner's beliefs then
    keep their parameter uncertainty along every simulated future, while the closed loop's filter still
    learns: planning-to-learn minus this is the value the planner places on what it will learn.

    Args:
        model: the system.
        filter: the EKF used for the update (default: ``EKF(model)``).
        learn_params: False for the information ablation (see above). Default True.
        reward_at: ``"mean"`` (default, the paper): r = R(mean(b), a), blind to the belief's spread.
            ``"sample"``: r = R(s, a) at the state s ~ b that step (1) draws, a one-sample unbiased estimate of
            E_b[R(s, a)]. The L1 and L2 rewards' expectations grow with the variance (E|p| >= |E p|), so a
            search on these rewards values information about the state and the parameters, which the mean
            reward values only through its effect on later means.
    """

    def __init__(self, model: Model, filter: EKF | None = None, *, learn_params: bool = True,
                 reward_at: str = "mean") -> None:
        if not isinstance(learn_params, bool):
            raise ValueError(f"learn_params: expected True or False, got {learn_params!r}")
        if reward_at not in REWARD_AT:
            raise ValueError(f"reward_at: expected one of {REWARD_AT}, got {reward_at!r}")
        self.model = model
        self.filter = filter if filter is not None else EKF(model)
        self.learn_params = learn_params
        self.reward_at = reward_at

    def generate(self, belief: Belief, action: Tensor, *, generator: torch.Generator | RowRNG,
                 tag: tuple[int, ...] = (0,)) -> tuple[Belief, Tensor]:
        """Sample (b', r) ~ G(b, a).

        Args:
            belief: (B, S) beliefs.
            action: Tensor  # (B, U)
            generator: a ``torch.Generator`` (one seed is drawn from it per call) or a :class:`RowRNG`
                (then ``tag`` addresses the draw, and each row's result is independent of the others).
            tag: integers naming this draw within a ``RowRNG``.

        Returns:
            The next beliefs and the rewards, (B,).
        """
        m = self.model
        belief.validate(s_dim=m.s_dim)
        check_tensor("action", action, (belief.batch_size, m.u_dim))
        if not bool(torch.isfinite(action).all()):
            raise ValueError("action: expected finite values, got NaN or infinity")
        if bool((action.abs() > m.u_max * (1 + 1e-12)).any()):
            raise ValueError(f"action: expected values inside the action box |u| <= u_max = {m.u_max.tolist()}, "
                             f"got max |u| = {action.abs().amax(0).tolist()}")
        rng = generator if isinstance(generator, RowRNG) else RowRNG.from_generator(
            generator, belief.batch_size, device=belief.device)
        mean, cov, r = self._generate(belief.mean, belief.cov, action, rng, tag)
        return Belief(mean, cov), r

    def sample_transition(self, mean: Tensor, cov: Tensor, u: Tensor, rng: RowRNG, tag: tuple[int, ...]
                          ) -> tuple[Tensor, Tensor]:
        """Steps (1)-(3): s' (B, S) and o (B, Z)."""
        return self._transition(mean, cov, u, rng, tag)[1:]

    def _transition(self, mean: Tensor, cov: Tensor, u: Tensor, rng: RowRNG, tag: tuple[int, ...]
                    ) -> tuple[Tensor, Tensor, Tensor]:
        """Steps (1)-(3) with the drawn state: s (B, S), s' (B, S), o (B, Z)."""
        m = self.model
        s = m.clamp_params(sample_gaussian(mean, cov, rng, tag + (1,)))
        lq, lr = self._noise_factors()
        s_next = m.clamp_params(m.dynamics(s, u) + rng.normal(tag + (2,), m.s_dim, dtype=mean.dtype) @ lq.T)
        o = m.observe(s_next, u)
        if lr is not None:
            o = o + rng.normal(tag + (3,), m.z_dim, dtype=mean.dtype) @ lr.T
        return s, s_next, o

    def _noise_factors(self) -> tuple[Tensor, Tensor | None]:
        """Lower factors of the process noise (S, S) and of the measurement noise (Z, Z), or None for no
        measurement noise; cached while ``model.cache_key()`` is unchanged."""
        m = self.model
        key = m.cache_key()
        hit = self.__dict__.get("_factors")
        if key is not None and hit is not None and hit[0] == key:
            return hit[1]
        lq = _chol_psd(m.process_noise_cov().unsqueeze(0))[0]
        rcov = m.measurement_noise_cov()
        lr = _chol_psd(rcov.unsqueeze(0))[0] if bool((rcov != 0).any()) else None
        self._factors = (key, (lq, lr))
        return lq, lr

    def _generate(self, mean: Tensor, cov: Tensor, u: Tensor, rng: RowRNG, tag: tuple[int, ...]
                  ) -> tuple[Tensor, Tensor, Tensor]:
        """Unchecked G on raw tensors: (mean', cov', r)."""
        s, _, o = self._transition(mean, cov, u, rng, tag)
        r = self.model.reward(s if self.reward_at == "sample" else mean, u)
        f = self.filter
        pm, pc = f._predict(mean, cov, u)
        nm, nc, _ = f._update(pm, pc, u, o)
        if not self.learn_params:  # the information ablation: the parameters' marginal stays as predicted
            X = self.model.x_dim
            nm = torch.cat([nm[:, :X], pm[:, X:]], 1)
            nc = nc.clone()
            nc[:, X:, X:] = pc[:, X:, X:]
        return nm, nc, r
