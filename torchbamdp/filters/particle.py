"""A particle filter over s = (x, p): weighted samples instead of a Gaussian, for posteriors no Gaussian
represents (the planar model's grip-point observation measures bilinear functions of the unknowns).

Pieces and their references:

* **Belief.** :class:`ParticleBelief`: K particles (B, K, S) with normalised log-weights (B, K) per row, a
  :class:`~torchbamdp.belief.Belief` whose ``mean`` and ``cov`` are the weighted moments (computed once, at
  construction), so every consumer of Gaussian beliefs (planners on the mean, logs, validity) reads it as is.
* **Randomness.** The belief carries its rows' :class:`~torchbamdp.random.RowRNG` keys and a step counter;
  every random operation draws under the tag (purpose, counter) and returns a belief with the counter
  advanced. The filter stays pure (the same belief, action and observation give the same new belief) and a
  run is reproducible from its seed; row i's draws depend only on its key, never on B or the other rows.
* **Transition.** s' = f(s, u) + v, v ~ N(0, Q) (Q = ``model.process_noise_cov()``: process noise on x,
  the parameter drift on p), per particle.
* **Proposal** (``PFConfig.proposal``). ``"bootstrap"``: the transition; the weight is multiplied by
  N(o; h(s'), R). ``"optimal"`` (default, :meth:`ParticleFilter.step` only): the locally optimal importance
  density of Doucet, Godsill & Andrieu (2000), "On sequential Monte Carlo sampling methods for Bayesian
  filtering", Stat. Comput. 10, Sec. II-D: h linearised at each particle's predicted mean mu_k = f(s_k, u),
  H_k = dh/ds(mu_k), S_k = H_k Q H_k^T + R, the particle drawn from N(mu_k + G_k (o - h(mu_k)),
  (I - G_k H_k) Q (I - G_k H_k)^T + G_k R G_k^T), G_k = Q H_k^T S_k^-1, and weighted by N(o; h(mu_k), S_k).
  For an observation affine in s (``constant_observation_jacobian``: the 1D model, linear models) this is
  the exact optimal proposal and the weights are exact; otherwise it is the linearised approximation
  (biased by the curvature of h over one step's process noise). With R ~ 0 the bootstrap proposal almost
  never lands within the observation's width (the 1D model: 1e-7 of the particles at R = 1e-9), so it is
  the reference, not the default.
* **Measurement noise.** The paper's true systems have R = 0; the likelihood needs R > 0, so R's diagonal is
  floored at ``PFConfig.min_measurement_var`` (1e-9, the Gaussian filters' ``FilterConfig`` default).
* **Resampling.** Systematic (Kitagawa 1996; Douc, Cappe & Moulines 2005): one uniform per row, particle i
  copied floor(K w_i) or ceil(K w_i) times, when the effective sample size 1 / sum w_i^2 falls below
  ``resample_threshold * K``.
* **Parameter move.** After each resampling, the parameter block is moved by the kernel shrinkage of Liu &
  West (2001), "Combined parameter and state estimation in simulation-based filtering" (in Doucet, de
  Freitas & Gordon, eds., Sequential Monte Carlo Methods in Practice): theta_k <- a theta_k + (1 - a)
  theta_bar + h eps, eps ~ N(0, V), with theta_bar, V the weighted mean and covariance of the parameters
  before resampling, a = (3 delta - 1) / (2 delta), h^2 = 1 - a^2, so the cloud's mean and covariance are kept
  while the duplicates resampling made are spread apart (static parameters would otherwise collapse onto a
  few values). ``liu_west_delta = 1`` turns the move off.
* **Bounds.** A particle whose parameter leaves ``model.param_lower``/``param_upper`` (after the transition
  or the move) is clamped onto the bound, the rule of :meth:`~torchbamdp.Scenario.sample_true_state`, which
  holds the true parameters at the bounds (a prior with an atom on the bound, which clamped particles
  represent).
* **All particles impossible.** A row whose new weights are all zero or not finite (an observation no
  particle explains, or dynamics that overflowed), or whose weighted moments overflow, keeps the particles
  and weights of the prediction without the measurement (the observation is ignored, as the Gaussian closed
  loop falls back to the prediction; ``update`` alone: the particles handed in) and is flagged in
  ``ParticleBelief.recovered``; a row whose prediction overflows too keeps the belief handed in. No NaN or
  infinity is passed on.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
from torch import Tensor, nn

from ..belief import Belief
from ..models.base import Model
from ..random import _GOLD, RowRNG, _mix
from ..shapes import check_finite, check_tensor
from .gaussian import Innovation, check_input_tensors
from .jacobian import value_and_jacobian

__all__ = ["ParticleFilter", "PFConfig", "ParticleBelief", "PROPOSALS", "systematic_resample",
           "weighted_moments"]

PROPOSALS = ("optimal", "bootstrap")

_TAG_INIT, _TAG_PREDICT, _TAG_RESAMPLE, _TAG_MOVE = 41, 42, 43, 44


def weighted_moments(particles: Tensor, log_weights: Tensor) -> tuple[Tensor, Tensor]:
    """The weighted mean (B, S) and covariance (B, S, S) of particles (B, K, S) under normalised
    log-weights (B, K) (no small-sample correction: the moments of the weighted empirical measure)."""
    w = torch.softmax(log_weights, -1)
    mean = (w.unsqueeze(-1) * particles).sum(1)
    d = particles - mean.unsqueeze(1)
    cov = (d * w.unsqueeze(-1)).transpose(1, 2) @ d
    return mean, 0.5 * (cov + cov.transpose(1, 2))


def systematic_resample(log_weights: Tensor, uniforms: Tensor) -> Tensor:
    """Ancestor indices (B, K) of systematic resampling: positions (u_b + j) / K, j = 0..K-1, through the
    cumulative normalised weights; ``uniforms`` (B,) in [0, 1). Particle i is copied floor(K w_i) or
    ceil(K w_i) times, and its expected count is K w_i."""
    b, k = log_weights.shape
    w = torch.softmax(log_weights, -1)
    cdf = torch.cumsum(w, -1)
    cdf = torch.cat([cdf[:, :-1], torch.ones_like(cdf[:, -1:])], 1)  # the last edge exactly 1
    pos = (uniforms.unsqueeze(1) + torch.arange(k, dtype=w.dtype, device=w.device)) / k
    return torch.searchsorted(cdf, pos, right=True).clamp_max_(k - 1)


def _factor(a: Tensor) -> Tensor:
    """A factor L (R, n, n), L L^T = a, of symmetric PSD rows a (R, n, n): the Cholesky factor, and for rows
    without one (singular to rounding) :func:`~torchbamdp.filters.smallmat.eig_root` (NaN where that fails)."""
    from .smallmat import eig_root

    L, info = torch.linalg.cholesky_ex(a)
    bad = info != 0
    if bool(bad.any()):
        L = L.clone()
        L[bad] = eig_root(a[bad])
    return L


def _finite_moments(particles: Tensor, log_weights: Tensor) -> Tensor:
    """(B,) whether the rows' weighted mean and covariance are finite (no particle so large that they
    overflow) and some weight is positive."""
    ok = torch.isfinite(torch.logsumexp(log_weights, -1))
    lw = torch.where(ok.unsqueeze(1), log_weights, torch.zeros_like(log_weights))
    mean, cov = weighted_moments(torch.where(torch.isfinite(particles), particles, torch.zeros_like(particles)), lw)
    return ok & torch.isfinite(mean).all(-1) & torch.isfinite(cov).flatten(1).all(-1)


def _normalise(log_weights: Tensor) -> Tensor:
    return log_weights - torch.logsumexp(log_weights, -1, keepdim=True)


@dataclass(frozen=True)
class ParticleBelief(Belief):
    """A batch of particle beliefs over s = (x, p); a :class:`~torchbamdp.belief.Belief` whose ``mean`` and
    ``cov`` are the weighted moments of the particles.

    Attributes:
        particles: Tensor    # (B, K, S) finite
        log_weights: Tensor  # (B, K) normalised (logsumexp 0 per row); -inf marks a particle of weight zero
        keys: Tensor         # (B,) int64, the rows' RowRNG keys (``RowRNG(keys)``)
        step: the counter of random operations taken (the tag every next draw uses)
        recovered: Tensor | None  # (B,) bool: True where the last update found every particle impossible
            and kept the weights from before it (None: no update yet)
        mean: Tensor  # (B, S) weighted mean (derived, not an argument)
        cov: Tensor   # (B, S, S) weighted covariance (derived)
    """

    mean: Tensor = field(init=False, repr=False, compare=False)
    cov: Tensor = field(init=False, repr=False, compare=False)
    particles: Tensor  # (B, K, S)
    log_weights: Tensor  # (B, K)
    keys: Tensor  # (B,)
    step: int = 0
    recovered: Tensor | None = None  # (B,)

    def __post_init__(self) -> None:
        check_tensor("belief.particles", self.particles, ("B", "K", "S"))
        b, k, s = self.particles.shape
        check_tensor("belief.log_weights", self.log_weights, (b, k), dtype=self.particles.dtype)
        check_tensor("belief.keys", self.keys, (b,), dtype=torch.int64)
        if self.recovered is not None:
            check_tensor("belief.recovered", self.recovered, (b,), dtype=torch.bool)
        if isinstance(self.step, bool) or not isinstance(self.step, int) or self.step < 0:
            raise ValueError(f"belief.step: expected an integer >= 0, got {self.step!r}")
        mean, cov = weighted_moments(self.particles, self.log_weights) if b else \
            (self.particles.new_zeros(0, s), self.particles.new_zeros(0, s, s))
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "cov", cov)
        super().__post_init__()

    @classmethod
    def from_particles(cls, particles: Tensor, rng: RowRNG, *, log_weights: Tensor | None = None
                       ) -> "ParticleBelief":
        """A belief of particles (B, K, S) (uniform weights unless ``log_weights`` (B, K), normalised here)
        drawing from ``rng`` (B rows) from now on."""
        if log_weights is None:
            k = particles.shape[1]
            log_weights = torch.full(particles.shape[:2], -math.log(k), dtype=particles.dtype,
                                     device=particles.device)
        else:
            log_weights = _normalise(log_weights)
        return cls(particles=particles, log_weights=log_weights, keys=rng.keys)

    @classmethod
    def from_gaussian(cls, belief: Belief, particles: int, rng: RowRNG, *, model: Model | None = None
                      ) -> "ParticleBelief":
        """K = ``particles`` draws from N(mean, cov) of each row of ``belief`` (its factor by
        :func:`~torchbamdp.filters.smallmat.eig_root`: a singular covariance is fine), the parameters clamped
        to ``model``'s bounds when given, under the tag of the initial draw of ``rng``."""
        from .smallmat import eig_root

        b, s = belief.mean.shape
        z = rng.normal((_TAG_INIT,), particles, s, dtype=belief.dtype)
        root = eig_root(belief.cov)
        x = belief.mean.unsqueeze(1) + z @ root.transpose(1, 2)
        if model is not None:
            x = _clamp_params(x, model)
        return cls.from_particles(x, rng)

    # ----- Belief's methods, keeping the particles ----------------------------------------------------
    @property
    def n_particles(self) -> int:
        """K."""
        return self.particles.shape[1]

    @property
    def weights(self) -> Tensor:
        """(B, K) normalised weights."""
        return torch.softmax(self.log_weights, -1)

    def ess(self) -> Tensor:
        """(B,) effective sample size 1 / sum w_i^2."""
        w = self.weights
        return 1.0 / (w * w).sum(-1)

    def rng(self) -> RowRNG:
        """The rows' random streams."""
        return RowRNG(self.keys)

    def _replace(self, **changes) -> "ParticleBelief":
        kw = {"particles": self.particles, "log_weights": self.log_weights, "keys": self.keys, "step": self.step,
              "recovered": self.recovered}
        kw.update(changes)
        return ParticleBelief(**kw)

    def __getitem__(self, index) -> "ParticleBelief":
        if isinstance(index, int):
            index = slice(index, index + 1 if index != -1 else None)
        rec = self.recovered[index] if self.recovered is not None else None
        return self._replace(particles=self.particles[index], log_weights=self.log_weights[index],
                             keys=self.keys[index], recovered=rec)

    def to(self, *args, **kwargs) -> "ParticleBelief":
        """``Tensor.to`` on the particles and weights (the keys stay int64, moved with a device argument)."""
        p = self.particles.to(*args, **kwargs)
        rec = self.recovered.to(p.device) if self.recovered is not None else None
        return self._replace(particles=p, log_weights=self.log_weights.to(*args, **kwargs),
                             keys=self.keys.to(p.device), recovered=rec)

    def detach(self) -> "ParticleBelief":
        return self._replace(particles=self.particles.detach(), log_weights=self.log_weights.detach())

    def expand(self, batch: int) -> "ParticleBelief":
        """Repeat a B = 1 belief ``batch`` times; every copy keeps the row's key (the same random stream)."""
        if self.batch_size != 1:
            raise ValueError(f"belief: expand needs batch size 1, got {self.batch_size}")
        rec = self.recovered.expand(batch).clone() if self.recovered is not None else None
        return self._replace(particles=self.particles.expand(batch, -1, -1).clone(),
                             log_weights=self.log_weights.expand(batch, -1).clone(),
                             keys=self.keys.expand(batch).clone(), recovered=rec)

    @staticmethod
    def cat(beliefs: "list[ParticleBelief]") -> "ParticleBelief":
        """Rows of beliefs with the same K and the same step counter, one after another."""
        steps = {b.step for b in beliefs}
        if len(steps) != 1:
            raise ValueError(f"beliefs: expected one step counter, got {sorted(steps)}")
        rec = None if any(b.recovered is None for b in beliefs) else torch.cat([b.recovered for b in beliefs])
        return ParticleBelief(particles=torch.cat([b.particles for b in beliefs]),
                              log_weights=torch.cat([b.log_weights for b in beliefs]),
                              keys=torch.cat([b.keys for b in beliefs]), step=steps.pop(), recovered=rec)

    def sample(self, rng: RowRNG, tag: tuple[int, ...], n: int | None = None) -> Tensor:
        """States drawn from the particle distribution, one per row (B, S) or ``n`` per row (B, n, S): the
        particle index by inverting the cumulative weights at ``rng.uniform(tag, ...)``."""
        m = 1 if n is None else int(n)
        u = rng.uniform(tuple(tag), m, dtype=self.particles.dtype)
        cdf = torch.cumsum(self.weights, -1)
        cdf = torch.cat([cdf[:, :-1], torch.ones_like(cdf[:, -1:])], 1)
        idx = torch.searchsorted(cdf, u, right=True).clamp_max_(self.n_particles - 1)
        out = torch.gather(self.particles, 1, idx.unsqueeze(-1).expand(-1, -1, self.particles.shape[2]))
        return out[:, 0] if n is None else out


def _clamp_params(x: Tensor, model: Model) -> Tensor:
    """(..., S) with the parameter block clamped to the model's bounds."""
    X = model.x_dim
    p = torch.minimum(torch.maximum(x[..., X:], model.param_lower), model.param_upper)
    return torch.cat([x[..., :X], p], -1)


@dataclass(frozen=True)
class PFConfig:
    """Settings of the :class:`ParticleFilter`.

    Attributes:
        particles: K, particles per belief (>= 2). Default 1000.
        resample_threshold: resample a row when its effective sample size 1 / sum w^2 is below
            ``resample_threshold * K``; in (0, 1] (1: whenever the weights are not uniform). Default 0.5.
        proposal: ``"optimal"`` (default): the linearised optimal importance density in :meth:`ParticleFilter.step`
            (exact for an observation affine in s); ``"bootstrap"``: the transition (module docstring).
        liu_west_delta: the discount factor delta of the Liu-West parameter move after each resampling, in
            (1/3, 1] (a = (3 delta - 1) / (2 delta) in (0, 1]); 1 turns the move off. Default 0.99 (Liu and
            West's range is 0.95-0.99).
        min_measurement_var: floor on the diagonal of R in the likelihood (the paper's R = 0 has none).
            Default 1e-9, as ``FilterConfig``.
        planning_filter: the Gaussian filter (``"ekf"``, ``"iekf"``, ``"ukf"``) a planner's belief MDP G uses
            when this filter runs the closed loop: G propagates Gaussians N(mean, cov) from the particle
            belief's moments (MCTS-DPW's tree holds Gaussians). Default ``"ekf"``.
        validate: check the inputs of the public methods (``ValueError`` naming the argument).
    """

    particles: int = 1000
    resample_threshold: float = 0.5
    proposal: str = "optimal"
    liu_west_delta: float = 0.99
    min_measurement_var: float = 1e-9
    planning_filter: str = "ekf"
    validate: bool = True

    def __post_init__(self) -> None:
        n = type(self).__name__
        k = self.particles
        if isinstance(k, bool) or not isinstance(k, int) or k < 2:
            raise ValueError(f"{n}.particles: expected an integer >= 2, got {k!r}")
        t = self.resample_threshold
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not 0 < t <= 1:
            raise ValueError(f"{n}.resample_threshold: expected a number in (0, 1], got {t!r}")
        if self.proposal not in PROPOSALS:
            raise ValueError(f"{n}.proposal: expected one of {PROPOSALS}, got {self.proposal!r}")
        d = self.liu_west_delta
        if isinstance(d, bool) or not isinstance(d, (int, float)) or not 1 / 3 < d <= 1:
            raise ValueError(f"{n}.liu_west_delta: expected a number in (1/3, 1], got {d!r}")
        v = self.min_measurement_var
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0 < v < math.inf):
            raise ValueError(f"{n}.min_measurement_var: expected a finite number > 0 (the likelihood needs "
                             f"R > 0), got {v!r}")
        if self.planning_filter not in ("ekf", "iekf", "ukf"):
            raise ValueError(f"{n}.planning_filter: expected one of ('ekf', 'iekf', 'ukf'), got "
                             f"{self.planning_filter!r}")
        if not isinstance(self.validate, bool):
            raise ValueError(f"{n}.validate: expected True or False, got {self.validate!r}")


class ParticleFilter(nn.Module):
    """A pure particle filter with the :class:`~torchbamdp.filters.Filter` contract over
    :class:`ParticleBelief` values (module docstring: proposal, resampling, Liu-West move, bounds,
    recovery).

    ``predict`` propagates every particle through the transition; ``update`` reweights by N(o; h(s), R),
    resamples (and moves the parameters) where the ESS is low; ``step`` is ``update(predict(b, u), u, o)``
    with the bootstrap proposal, and draws the particles from the optimal proposal (the same target, a
    better sample) with ``proposal="optimal"``. Each returns a new belief with its step counter advanced.

    Args:
        model: the system.
        config: a :class:`PFConfig`.
    """

    config_class = PFConfig

    def __init__(self, model: Model, config: PFConfig | None = None) -> None:
        super().__init__()
        if not isinstance(model, Model):
            raise ValueError(f"model: expected a torchbamdp.models.Model, got {type(model).__name__}")
        config = config if config is not None else PFConfig()
        if not isinstance(config, PFConfig):
            raise ValueError(f"config: expected a PFConfig, got {type(config).__name__}")
        self.model = model
        self.config = config
        self._gaussian = None

    # ----- beliefs -----------------------------------------------------------------------------------
    def initial_belief(self, belief: Belief, rng: RowRNG) -> ParticleBelief:
        """``config.particles`` draws from each Gaussian row of ``belief`` (parameters clamped to the bounds);
        ``rng`` (B rows) is the rows' stream from then on."""
        if not isinstance(rng, RowRNG) or rng.batch_size != belief.batch_size:
            raise ValueError(f"rng: expected a RowRNG of {belief.batch_size} rows, got "
                             f"{getattr(rng, 'batch_size', type(rng).__name__)}")
        return ParticleBelief.from_gaussian(belief, self.config.particles, rng, model=self.model)

    @property
    def gaussian(self):
        """The Gaussian filter of ``config.planning_filter`` on the same model and R floor: what a planner's
        belief MDP G runs on the particle belief's moments."""
        if self._gaussian is None:
            from . import make_filter

            self.__dict__["_gaussian"] = make_filter(self.config.planning_filter, self.model,
                                                     min_measurement_var=self.config.min_measurement_var)
        return self._gaussian

    def config_dict(self) -> dict:
        """The filter's class and config as plain data (written into logs)."""
        return {"class": type(self).__name__, **asdict(self.config)}

    # ----- pieces ------------------------------------------------------------------------------------
    def _noise(self) -> tuple[Tensor, Tensor, Tensor]:
        """(a factor L of Q (S, S) with L L^T = Q, R floored (Z, Z), its Cholesky factor)."""
        from .smallmat import eig_root

        q = self.model.process_noise_cov()
        r = self.model.measurement_noise_cov()
        d = torch.diagonal(r)
        r = r + torch.diag(d.clamp_min(self.config.min_measurement_var) - d)
        lq = eig_root(q.unsqueeze(0))[0]
        return lq, r, torch.linalg.cholesky(r)

    def _flat_dyn(self, particles: Tensor, u: Tensor) -> Tensor:
        b, k, s = particles.shape
        return self.model.dynamics(particles.reshape(b * k, s), u.repeat_interleave(k, 0)).view(b, k, s)

    def _flat_obs(self, particles: Tensor, u: Tensor) -> Tensor:
        b, k, s = particles.shape
        return self.model.observe(particles.reshape(b * k, s), u.repeat_interleave(k, 0)).view(b, k, -1)

    @staticmethod
    def _finite_rows(particles: Tensor, log_weights: Tensor) -> Tensor:
        """log_weights with -inf for particles that are not finite."""
        ok = torch.isfinite(particles).all(-1)
        return torch.where(ok, log_weights, torch.full_like(log_weights, -math.inf))

    def _predict(self, b: ParticleBelief, u: Tensor) -> ParticleBelief:
        lq, _, _ = self._noise()
        k, s = b.particles.shape[1:]
        eps = b.rng().normal((_TAG_PREDICT, b.step), k, s, dtype=b.particles.dtype)
        x = _clamp_params(self._flat_dyn(b.particles, u) + eps @ lq.T, self.model)
        lw = self._finite_rows(x, b.log_weights)
        dead = torch.isinf(lw).all(-1) & ~torch.isinf(b.log_weights).all(-1)
        x = torch.where(torch.isfinite(x), x, torch.zeros_like(x))
        if bool(dead.any()):  # no finite particle left: keep the belief handed in for those rows
            x = torch.where(dead.view(-1, 1, 1), b.particles, x)
            lw = torch.where(dead.view(-1, 1), b.log_weights, lw)
        return b._replace(particles=x, log_weights=_normalise(lw), step=b.step + 1)

    def _bootstrap_loglik(self, x: Tensor, u: Tensor, o: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(log N(o; h(x_k), R) (B, K), h(x_k) (B, K, Z), the per-particle covariance R (Z, Z))."""
        _, r, lr = self._noise()
        h = self._flat_obs(x, u)
        y = o.unsqueeze(1) - h
        w = torch.linalg.solve_triangular(lr, y.unsqueeze(-1), upper=False).squeeze(-1)
        logdet = 2.0 * torch.log(torch.diagonal(lr)).sum()
        ll = -0.5 * ((w * w).sum(-1) + logdet + o.shape[1] * math.log(2 * math.pi))
        return ll, h, r

    def _optimal_proposal(self, b: ParticleBelief, u: Tensor, o: Tensor
                          ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Particles (B, K, S) drawn from the linearised optimal proposal, their log-weight increments
        log N(o; h(mu_k), S_k) (B, K), h(mu_k) (B, K, Z) and S_k (B, K, Z, Z) or (Z, Z).

        The draw is Matheron's rule (pathwise conditioning): x~ = mu + L_Q e1 and o~ = h(mu) + H (x~ - mu) +
        L_R e2 are jointly Gaussian with the linearised model's covariance, so x = x~ + G (o - o~) has exactly
        the conditional law N(mu + G (o - h(mu)), (I - G H) Q): no factor of the proposal covariance is
        needed, only the Cholesky factor of S (G = Q H^T S^-1 from it)."""
        m = self.model
        lq, r, lr = self._noise()
        q = lq @ lq.T
        bb, k, s = b.particles.shape
        z = m.z_dim
        mu = self._flat_dyn(b.particles, u).reshape(bb * k, s)
        uf = u.repeat_interleave(k, 0)
        e = b.rng().normal((_TAG_PREDICT, b.step), k, s + z, dtype=mu.dtype).view(bb * k, s + z)
        dx = e[:, :s] @ lq.T  # (N, S) ~ N(0, Q)
        dr = e[:, s:] @ lr.T  # (N, Z) ~ N(0, R)
        if m.constant_observation_jacobian:
            h = m.observe(mu, uf)
            _, H1 = value_and_jacobian(m.observe, mu[:1].detach(), uf[:1].detach(), z)
            H = H1[0]  # (Z, S), the same for every particle
            S = H @ q @ H.T + r
            L = torch.linalg.cholesky(0.5 * (S + S.T))
            G = torch.cholesky_solve(H @ q, L).T  # (S, Z) = Q H^T S^-1
            y = o.repeat_interleave(k, 0) - h
            x = mu + dx + (y - dx @ H.T - dr) @ G.T
            wv = torch.linalg.solve_triangular(L, y.unsqueeze(-1), upper=False).squeeze(-1)
            logdet = 2.0 * torch.log(torch.diagonal(L)).sum()
            Sk = S
        else:
            h, H = value_and_jacobian(m.observe, mu, uf, z)  # (N, Z), (N, Z, S)
            HQ = H @ q
            S = HQ @ H.transpose(1, 2) + r
            L, info = torch.linalg.cholesky_ex(0.5 * (S + S.transpose(1, 2)))
            y = o.repeat_interleave(k, 0) - h
            innov = y - (H @ dx.unsqueeze(-1)).squeeze(-1) - dr  # (N, Z)
            # G (o - o~) = Q H^T S^-1 (o - o~): one solve with the factor of S
            x = mu + dx + (HQ.transpose(1, 2) @ torch.cholesky_solve(innov.unsqueeze(-1), L)).squeeze(-1)
            wv = torch.linalg.solve_triangular(L, y.unsqueeze(-1), upper=False).squeeze(-1)
            logdet = 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
            bad = info != 0
            if bool(bad.any()):
                logdet = torch.where(bad, torch.full_like(logdet, math.nan), logdet)
            Sk = S.view(bb, k, z, z)
        ll = -0.5 * ((wv * wv).sum(-1) + logdet + z * math.log(2 * math.pi))
        x = _clamp_params(x.view(bb, k, s), m)
        return x, ll.view(bb, k), h.view(bb, k, z), Sk

    def _reweight(self, prior: ParticleBelief, x: Tensor, ll: Tensor, h: Tensor, Sk: Tensor, o: Tensor,
                  step: int, fallback=None, last: ParticleBelief | None = None) -> tuple[ParticleBelief, Innovation]:
        """New particles x (B, K, S) with log-likelihood increments ll (B, K) on ``prior``'s weights: the
        recovery rule, the innovation, then resampling where the ESS is low. ``fallback()``: the particles
        and log-weights a recovered row keeps (default ``prior``'s); ``last``: the belief a row keeps when those
        overflow too (default ``prior``)."""
        lw0 = prior.log_weights
        ll = torch.where(torch.isfinite(ll) & torch.isfinite(x).all(-1), ll, torch.full_like(ll, -math.inf))
        lw = lw0 + ll
        lse = torch.logsumexp(lw, -1)  # log p(o | past): the weights' normaliser
        x = torch.where(torch.isfinite(x), x, torch.zeros_like(x))
        recovered = ~torch.isfinite(lse) | ~_finite_moments(x, lw)
        if bool(recovered.any()):  # every particle impossible: ignore the observation in those rows
            keep = recovered.view(-1, 1)
            fx, flw = fallback() if fallback is not None else (prior.particles, lw0)
            bad = ~_finite_moments(fx, flw)  # the fallback overflowed too: the belief handed in
            last = prior if last is None else last
            fx = torch.where(bad.view(-1, 1, 1), last.particles, fx)
            flw = torch.where(bad.view(-1, 1), last.log_weights, flw)
            x = torch.where(keep.unsqueeze(-1), fx, x)
            lw = torch.where(keep, flw, lw)
            lse = torch.where(recovered, torch.full_like(lse, math.nan), lse)
        lw = _normalise(lw)
        inn = self._innovation(lw0, h, Sk, o, lse)
        out = self._resample(prior._replace(particles=x, log_weights=lw, step=step, recovered=recovered))
        return out, inn

    def _innovation(self, lw0: Tensor, h: Tensor, Sk: Tensor, o: Tensor, lse: Tensor) -> Innovation:
        """The predictive distribution of o as a moment-matched Gaussian: mean sum w_k h_k, covariance
        sum w_k ((h_k - zbar)(h_k - zbar)^T + S_k) under the weights before the update; ``log_likelihood`` is
        the particle estimate log sum_k w_k p(o | particle k) (NaN in recovered rows), ``nis`` the residual's
        squared Mahalanobis length under the moment-matched covariance."""
        w = torch.softmax(lw0, -1)
        zbar = (w.unsqueeze(-1) * h).sum(1)
        d = h - zbar.unsqueeze(1)
        C = (d * w.unsqueeze(-1)).transpose(1, 2) @ d
        C = C + (Sk if Sk.ndim == 2 else (w.view(*w.shape, 1, 1) * Sk).sum(1))
        C = 0.5 * (C + C.transpose(1, 2))
        y = o - zbar
        L, info = torch.linalg.cholesky_ex(C)
        v = torch.linalg.solve_triangular(L, y.unsqueeze(-1), upper=False).squeeze(-1)
        nis = torch.where(info == 0, (v * v).sum(-1), torch.full_like(lse, math.nan))
        return Innovation(y, C, lse, nis)

    def _resample(self, b: ParticleBelief) -> ParticleBelief:
        """Systematic resampling of the rows whose ESS is below ``resample_threshold * K``, then the Liu-West
        move of their parameters; other rows unchanged."""
        k = b.n_particles
        need = b.ess() < self.config.resample_threshold * k
        if not bool(need.any()):
            return b
        rng = b.rng()
        idx = systematic_resample(b.log_weights, rng.uniform((_TAG_RESAMPLE, b.step), 1, dtype=b.particles.dtype)
                                  .squeeze(1))
        x = torch.gather(b.particles, 1, idx.unsqueeze(-1).expand(-1, -1, b.particles.shape[2]))
        X = self.model.x_dim
        delta = self.config.liu_west_delta
        if delta < 1 and self.model.p_dim:
            a = (3 * delta - 1) / (2 * delta)
            hh = math.sqrt(1 - a * a)
            th, V = b.mean[:, X:], b.cov[:, X:, X:]
            root = _factor(V)  # (B, P, P), root root^T = V
            eps = rng.normal((_TAG_MOVE, b.step), k, self.model.p_dim, dtype=x.dtype)
            p = a * x[..., X:] + (1 - a) * th.unsqueeze(1) + hh * eps @ root.transpose(1, 2)
            x = _clamp_params(torch.cat([x[..., :X], p], -1), self.model)
        uniform = torch.full_like(b.log_weights, -math.log(k))
        x = torch.where(need.view(-1, 1, 1), x, b.particles)
        lw = torch.where(need.view(-1, 1), uniform, b.log_weights)
        return b._replace(particles=x, log_weights=lw)

    # ----- checked, public ---------------------------------------------------------------------------
    def _inputs(self, belief: ParticleBelief, u: Tensor, o: Tensor | None = None
                ) -> tuple[ParticleBelief, Tensor, Tensor | None]:
        m = self.model
        if not isinstance(belief, ParticleBelief):
            raise ValueError(f"belief: expected a torchbamdp.filters.ParticleBelief (ParticleFilter.initial_belief "
                             f"makes one from a Gaussian belief), got {type(belief).__name__}")
        dt, dev = m.dtype, m.device
        check_input_tensors((("belief.particles", belief.particles), ("u", u), ("o", o)), dev, dt)
        if belief.particles.dtype != dt:
            belief = belief.to(dt)
        u = u if u.dtype == dt else u.to(dt)
        o = o if o is None or o.dtype == dt else o.to(dt)
        if not self.config.validate:
            return belief, u, o
        b = belief.batch_size
        if belief.particles.shape[2] != m.s_dim:
            raise ValueError(f"belief.particles: expected shape (B, K, {m.s_dim}), got "
                             f"{tuple(belief.particles.shape)}")
        check_tensor("u", u, (b, m.u_dim))
        if o is not None:
            check_tensor("o", o, (b, m.z_dim))
        if not b:
            return belief, u, o
        check_finite("belief.particles", belief.particles)
        check_finite("u", u)
        if o is not None:
            check_finite("o", o)
        lw = belief.log_weights
        if bool(torch.isnan(lw).any() | (lw == math.inf).any()):
            raise ValueError("belief.log_weights: expected numbers or -inf, got NaN or +inf")
        lse = torch.logsumexp(lw, -1)
        if not bool((lse.abs() <= 1e-9).all()):
            row = int((lse.abs()).nan_to_num(math.inf).argmax())
            raise ValueError(f"belief.log_weights: expected normalised weights (logsumexp 0 per row), got "
                             f"{float(lse[row]):.3g} in row {row}")
        p = belief.particles[..., m.x_dim:]
        for bound, sign, word in ((m.param_lower, 1.0, ">= its lower"), (m.param_upper, -1.0, "<= its upper")):
            tol = 1e-12 * (1 + bound.abs().nan_to_num(posinf=0, neginf=0))
            out = sign * (p - bound) < -tol
            if bool(out.any()):
                r, kk, j = (int(i) for i in out.nonzero()[0])
                raise ValueError(f"belief.particles: parameter {m.param_names[j]!r} must be {word} bound "
                                 f"{float(bound[j])}, got {float(p[r, kk, j])} in row {r}, particle {kk}")
        return belief, u, o

    def predict(self, belief: ParticleBelief, u: Tensor) -> ParticleBelief:
        """Time update: every particle through the transition. belief (B, K, S), u (B, U)."""
        belief, u, _ = self._inputs(belief, u)
        if belief.batch_size == 0:
            return belief
        with torch.no_grad():
            return self._predict(belief, u)

    def update(self, belief: ParticleBelief, u: Tensor, o: Tensor) -> ParticleBelief:
        """Measurement update with o (B, Z) = h(s, u) + w at the particles of ``belief``."""
        return self.update_with_innovation(belief, u, o)[0]

    def update_with_innovation(self, belief: ParticleBelief, u: Tensor, o: Tensor
                               ) -> tuple[ParticleBelief, Innovation]:
        """As :meth:`update`, also returning the :class:`Innovation` (moment-matched residual and covariance,
        the particle estimate of log p(o | past) as ``log_likelihood``, NIS)."""
        belief, u, o = self._inputs(belief, u, o)
        if belief.batch_size == 0:
            return belief, self._empty_innovation(belief)
        with torch.no_grad():
            ll, h, r = self._bootstrap_loglik(belief.particles, u, o)
            return self._reweight(belief, belief.particles, ll, h, r, o, belief.step + 1)

    def step(self, belief: ParticleBelief, u: Tensor, o: Tensor) -> ParticleBelief:
        """Predict and update with o (B, Z), the measurement of the propagated state (class docstring)."""
        return self.step_with_innovation(belief, u, o)[0]

    def step_with_innovation(self, belief: ParticleBelief, u: Tensor, o: Tensor
                             ) -> tuple[ParticleBelief, Innovation]:
        """As :meth:`step`, also returning the update's :class:`Innovation`."""
        belief, u, o = self._inputs(belief, u, o)
        if belief.batch_size == 0:
            return belief, self._empty_innovation(belief)
        with torch.no_grad():
            return self._step(belief, u, o)

    def _step(self, belief: ParticleBelief, u: Tensor, o: Tensor) -> tuple[ParticleBelief, Innovation]:
        """The unchecked step (the closed loop's)."""
        if self.config.proposal == "bootstrap":
            pred = self._predict(belief, u)
            ll, h, r = self._bootstrap_loglik(pred.particles, u, o)
            return self._reweight(pred, pred.particles, ll, h, r, o, pred.step + 1, last=belief)
        x, ll, h, Sk = self._optimal_proposal(belief, u, o)

        def fallback():  # the transition's draws (the bootstrap prediction): the observation ignored
            pred = self._predict(belief, u)
            return pred.particles, pred.log_weights

        return self._reweight(belief, x, ll, h, Sk, o, belief.step + 2, fallback)

    def _empty_innovation(self, b: ParticleBelief) -> Innovation:
        z = self.model.z_dim
        like = b.log_weights
        return Innovation(like.new_zeros(0, z), like.new_zeros(0, z, z), like.new_zeros(0), like.new_zeros(0))
