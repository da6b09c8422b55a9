"""Parameter coordinates of the paper's models: the physical ones, or 1/m and 1/J (``param_form="inverse"``).

The 1D dynamics are linear in theta = 1/m (with ``b_form="physical"``; quadratic with the printed
b2 = (dt/m)^2), and the planar ones in 1/m and 1/J, so a Gaussian filter on theta linearises far less
than one on m under the paper's wide mass prior.

Mappings for an inverted parameter theta = 1/q with physical lower bound q >= lb > 0:

* bounds: 0 <= theta <= 1/lb (q -> infinity at theta = 0);
* true parameters: theta = 1 / max(q, lb) (the true q is held at its bound as in the mass form);
* prior: the exact mean and variance of 1 / max(q, lb) for q ~ N(mean, std^2) (numerical integration), so
  the initial belief has the moments of the true parameters it will meet; in this form the other bounded
  parameters (the planar mu_v) likewise get the moments of max(q, lb);
* drift: std_theta = std_q / mean_q^2 (first order at the prior mean);
* reporting (logs, ``read_run``, plots, CLI): q_hat = 1/theta_hat, std_q = std_theta / theta_hat^2 (the
  first-order, delta-method transform of N(theta_hat, std_theta^2)); infinite where theta_hat <= 0.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["PARAM_FORMS", "InverseParams"]

PARAM_FORMS = ("mass", "inverse")


def clipped_moments(mean: float, std: float, lb: float, *, inverse: bool) -> tuple[float, float]:
    """E and Var of g(max(q, lb)) for q ~ N(mean, std^2), g(q) = 1/q (``inverse``, lb > 0) or q."""
    g = (lambda q: 1.0 / q) if inverse else (lambda q: q)
    if std == 0:
        return g(max(mean, lb)), 0.0
    from scipy import integrate
    from scipy.stats import norm

    p_lb = float(norm.cdf((lb - mean) / std))
    hi = max(mean + 12 * std, lb + 1.0)

    def moment(k):
        val, _ = integrate.quad(lambda q: g(q) ** k * norm.pdf(q, mean, std), lb, hi, limit=200,
                                points=[mean] if mean > lb else None)
        return p_lb * g(lb) ** k + val

    m1, m2 = moment(1), moment(2)
    return m1, max(m2 - m1 * m1, 0.0)


class InverseParams:
    """Mixin for a :class:`~torchbamdp.models.Model` whose parameters at ``_inverted`` (indices into p) are
    1/q in the ``"inverse"`` form; the others stay physical. Call :meth:`_form_bounds` in ``__init__``."""

    _inverted: tuple[int, ...] = ()

    @staticmethod
    def _check_form(param_form: str) -> None:
        if param_form not in PARAM_FORMS:
            raise ValueError(f"param_form: expected one of {PARAM_FORMS}, got {param_form!r}")

    def _form_bounds(self, lower: list[float]) -> tuple[list[float], list[float]]:
        """Physical lower bounds (P,) -> (lower, upper) in the model's coordinates."""
        upper = [math.inf] * len(lower)
        lower = list(lower)
        if self.param_form == "inverse":
            for i in self._inverted:
                lb = lower[i]
                if not lb > 0:
                    raise ValueError(f"param_form='inverse': the lower bound of {self._physical_names[i]!r} "
                                     f"must be > 0, got {lb}")
                lower[i], upper[i] = 0.0, 1.0 / lb
        return lower, upper

    def _inv_idx(self) -> list[int]:
        return list(self._inverted) if self.param_form == "inverse" else []

    def physical_param_lower(self) -> Tensor:
        """(P,) lower bounds of the physical parameters."""
        lo = self.param_lower.clone()
        for i in self._inv_idx():
            lo[i] = 1.0 / self.param_upper[i]
        return lo

    def params_from_physical(self, p: Tensor) -> Tensor:
        p = torch.maximum(p, self.physical_param_lower().to(p))
        idx = self._inv_idx()
        if idx:
            p = p.clone()
            p[..., idx] = 1.0 / p[..., idx]
        return torch.minimum(torch.maximum(p, self.param_lower), self.param_upper)

    def physical_params(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor]:
        x = self.x_dim
        m = mean[..., x:].clone()
        std = torch.diagonal(cov, dim1=-2, dim2=-1)[..., x:].clamp_min(0).sqrt()
        for i in self._inv_idx():
            th = m[..., i]
            pos = th > 0
            safe = torch.where(pos, th, torch.ones_like(th))
            inf = torch.full_like(th, math.inf)
            std[..., i] = torch.where(pos, std[..., i] / (safe * safe), inf)
            m[..., i] = torch.where(pos, 1.0 / safe, inf)
        return m, std

    def prior_moments(self, mean: Tensor, std: Tensor) -> tuple[Tensor, Tensor]:
        mean, var = mean.clone(), std * std
        if self.param_form != "inverse":
            return mean, var
        lo = self.physical_param_lower()
        for i in range(len(mean)):
            if math.isfinite(float(lo[i])):  # every bounded parameter: the moments of the truth's prior
                mean[i], var[i] = clipped_moments(float(mean[i]), float(std[i]), float(lo[i]),
                                                  inverse=i in self._inverted)
        return mean, var

    def drift_from_physical(self, drift_std: Tensor, at: Tensor) -> Tensor:
        d = drift_std.clone()
        for i in self._inv_idx():
            d[i] = drift_std[i] / float(at[i]) ** 2
        return d

    @property
    def physical_param_names(self) -> tuple[str, ...]:
        """The physical parameters' names (whatever the form)."""
        return self._physical_names
