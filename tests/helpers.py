"""Shared test fixtures: a spring model built with LinearGaussianModel (the README example); an eigh that
fails on marked rows."""

import torch

from torchbamdp.models import LinearGaussianModel

DT = 0.05


def spring_A(p):
    k = p[:, 0]
    one = torch.ones_like(k)
    return torch.stack([torch.stack([one, DT * one], -1), torch.stack([-DT * k, one], -1)], -2)


def make_spring(**kw):
    opts = dict(state_names=("q", "qdot"), param_names=("k",), action_names=("force",), observation_names=("q",),
                dt=DT, u_max=10.0, param_lower=0.0, state_reward_weights=(-1.0, -0.1), action_reward_weights=-0.01,
                position_index=(0,), velocity_index=(1,), process_noise_std=0.01, measurement_noise_std=0.05)
    opts.update(kw)
    return LinearGaussianModel(spring_A, torch.tensor([[0.0], [DT]], dtype=torch.float64), torch.tensor([[1.0, 0.0]], dtype=torch.float64), **opts)


EIGH_FAIL_MARKER = 12345.0


def fail_eigh_on_marker(monkeypatch, marker: float = EIGH_FAIL_MARKER) -> None:
    """Make torch.linalg.eigh raise "failed to converge" (as it did on an ill-conditioned planar belief, Fig.
    mass2D) for any matrix batch holding ``marker``; every other call is the real eigh."""
    real = torch.linalg.eigh

    def flaky(a, *args, **kw):
        if bool((a == marker).any()):
            raise torch._C._LinAlgError("linalg.eigh: The algorithm failed to converge")
        return real(a, *args, **kw)

    monkeypatch.setattr(torch.linalg, "eigh", flaky)
