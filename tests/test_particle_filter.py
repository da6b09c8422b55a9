"""The particle filter: the exact Kalman filter on a linear-Gaussian model within Monte Carlo error, rows
independent of B, same seed same run, systematic resampling's counts, the Liu-West move's moments, bad input,
the all-impossible recovery, and the closed loop with ``filter="pf"``."""

import math

import pytest
import torch

from torchbamdp import Scenario, simulate
from torchbamdp.belief import Belief
from torchbamdp.filters import EKF, Filter, ParticleBelief, ParticleFilter, PFConfig
from torchbamdp.filters.consistency import closed_loop_belief_step
from torchbamdp.filters.particle import systematic_resample
from torchbamdp.models import LinearGaussianModel
from torchbamdp.random import RowRNG

DT = 0.05
F64 = torch.float64


def linear_model(r_std=0.05, constant_h=True):
    """x' = A x + B u + v, o = C x + w with constant matrices: the augmented system (x, k) is linear, so the
    EKF is the exact Kalman filter (k is a parameter the dynamics do not read, drifting by its random walk).
    ``constant_h``: declare the observation's Jacobian constant (it is: C is a constant matrix), the PF's
    shared-H path; False takes the per-particle Jacobians (the planar model's path)."""
    A = torch.tensor([[1.0, DT], [-2 * DT, 1.0]], dtype=F64)
    m = LinearGaussianModel(A, torch.tensor([[0.0], [DT]], dtype=F64), torch.tensor([[1.0, 0.0]], dtype=F64),
                            state_names=("q", "qd"), param_names=("k",), action_names=("f",),
                            observation_names=("q",), dt=DT, u_max=10.0, process_noise_std=0.1,
                            measurement_noise_std=r_std, param_drift_std=0.01)
    m.constant_observation_jacobian = constant_h
    return m


VAR0 = torch.tensor([0.04, 0.09, 0.25], dtype=F64)


def prior(batch):
    return Belief.from_diagonal(torch.tensor([[0.5, 0.0, 1.0]], dtype=F64).expand(batch, -1), VAR0)


def observations(model, batch, steps, seed):
    """Observations of a true system drawn from the prior (the model's own noise): (T, B, Z), and u (B, U)."""
    env = RowRNG.from_generator(torch.Generator().manual_seed(seed), batch)
    s = prior(batch).mean + VAR0.sqrt() * env.normal((1,), 3)
    lq = torch.linalg.cholesky(model.process_noise_cov())
    u = torch.full((batch, 1), 0.5, dtype=F64)
    obs = []
    for t in range(steps):
        s = model.dynamics(s, u) + env.normal((2, t), 3) @ lq.T
        obs.append(model.observe(s, u) + model.measurement_noise_std * env.normal((3, t), 1))
    return obs, u


def moment_errors(pb: ParticleBelief, kb: Belief, n_eff: float):
    """|PF - KF| of the mean and covariance in units of their Monte Carlo standard errors with n_eff
    effective independent draws: sqrt(P_ii / n) for the mean, sqrt((P_ii P_jj + P_ij^2) / n) for the
    covariance (the sample covariance's standard error under a Gaussian)."""
    P = kb.cov
    d = torch.diagonal(P, dim1=1, dim2=2)
    z_mean = (pb.mean - kb.mean).abs() / (d / n_eff).sqrt()
    z_cov = (pb.cov - P).abs() / ((d.unsqueeze(-1) * d.unsqueeze(-2) + P * P) / n_eff).sqrt()
    return z_mean, z_cov


def _kalman_check(constant_h):
    # K = 10^4, T steps: each resampling adds at most one more K-sample's variance to the estimate, so the
    # Monte Carlo standard error is at most that of K / (T + 1) independent draws; 5 of those standard errors
    model, B, K, T = linear_model(constant_h=constant_h), 2, 10_000, 3
    pf, ekf = ParticleFilter(model, PFConfig(particles=K)), EKF(model)
    pb = pf.initial_belief(prior(B), RowRNG.from_generator(torch.Generator().manual_seed(1), B))
    kb = prior(B)
    obs, u = observations(model, B, T, seed=2)
    for o in obs:
        kb, pb = ekf.step(kb, u, o), pf.step(pb, u, o)
    z_mean, z_cov = moment_errors(pb, kb, K / (T + 1))
    assert float(z_mean.max()) < 5 and float(z_cov.max()) < 5, (z_mean, z_cov)
    # the test can fail: the Kalman filter's prediction (one observation less) is far outside that tolerance
    _, z_stale = moment_errors(pb, ekf.predict(kb, u), K / (T + 1))
    assert float(z_stale.max()) > 20


def test_optimal_proposal_equals_the_kalman_filter_within_monte_carlo_error():
    _kalman_check(constant_h=True)


def test_optimal_proposal_with_per_particle_jacobians_equals_the_kalman_filter():
    _kalman_check(constant_h=False)


def test_bootstrap_update_equals_the_kalman_update_within_its_effective_sample_size():
    # one predict and one update: an importance sample of the Kalman posterior whose standard error is that of
    # ESS independent draws (the weights before resampling; threshold 1e-9: no resampling)
    model, B, K = linear_model(r_std=0.2), 2, 10_000
    pf = ParticleFilter(model, PFConfig(particles=K, proposal="bootstrap", resample_threshold=1e-9))
    ekf = EKF(model)
    pb = pf.initial_belief(prior(B), RowRNG.from_generator(torch.Generator().manual_seed(3), B))
    obs, u = observations(model, B, 1, seed=4)
    pred = pf.predict(pb, u)
    kp = ekf.predict(prior(B), u)
    z_mean, _ = moment_errors(pred, kp, K)  # the prediction: K draws
    assert float(z_mean.max()) < 5
    post = pf.update(pred, u, obs[0])
    ess = float(post.ess().min())
    assert ess < 0.9 * K  # the update did reweight
    z_mean, z_cov = moment_errors(post, ekf.update(kp, u, obs[0]), ess)
    assert float(z_mean.max()) < 5 and float(z_cov.max()) < 5, (z_mean, z_cov)
    # contract: step is update(predict(.)) with the bootstrap proposal, draw for draw
    assert torch.equal(pf.step(pb, u, obs[0]).particles, post.particles)


def _run(pf, b, u, obs):
    for o in obs:
        b = pf.step(b, u, o)
    return b


@pytest.mark.parametrize("proposal", ["optimal", "bootstrap"])
def test_rows_do_not_depend_on_the_batch_and_the_same_seed_gives_the_same_run(proposal):
    model = linear_model()
    pf = ParticleFilter(model, PFConfig(particles=64, proposal=proposal, resample_threshold=0.9))
    B = 5
    obs, u = observations(model, B, 6, seed=5)

    def start(seed):
        return pf.initial_belief(prior(B), RowRNG.from_generator(torch.Generator().manual_seed(seed), B))

    full = _run(pf, start(7), u, obs)
    alone = _run(pf, start(7)[3], u[3:4], [o[3:4] for o in obs])
    assert torch.equal(alone.particles, full.particles[3:4])
    assert torch.equal(alone.log_weights, full.log_weights[3:4])
    again = _run(pf, start(7), u, obs)
    assert torch.equal(again.particles, full.particles) and again.step == full.step == 12
    other = _run(pf, start(8), u, obs)
    assert not torch.equal(other.particles, full.particles)
    # pure: the inputs are unchanged, and the same call gives the same belief
    b0 = start(7)
    p0 = b0.particles.clone()
    assert torch.equal(pf.step(b0, u, obs[0]).particles, pf.step(b0, u, obs[0]).particles)
    assert torch.equal(b0.particles, p0)


def test_systematic_resampling_counts_are_floor_or_ceil_and_keep_the_weighted_mean_in_expectation():
    g = torch.Generator().manual_seed(0)
    B, K, M = 3, 50, 400
    lw = torch.randn(B, K, generator=g, dtype=F64) * 2
    w = torch.softmax(lw, -1)
    x = torch.randn(B, K, generator=g, dtype=F64)
    mean_count = torch.zeros(B, K, dtype=F64)
    resampled_mean = torch.zeros(B, dtype=F64)
    for j in range(M):  # the uniform on a midpoint grid: the expectation to within 1/M
        idx = systematic_resample(lw, torch.full((B,), (j + 0.5) / M, dtype=F64))
        counts = torch.zeros(B, K, dtype=F64).scatter_add_(1, idx, torch.ones(B, K, dtype=F64))
        assert bool(((counts == torch.floor(K * w)) | (counts == torch.ceil(K * w))).all())
        mean_count += counts / M
        resampled_mean += torch.gather(x, 1, idx).mean(1) / M
    assert float((mean_count - K * w).abs().max()) <= 1.0 / M + 1e-12
    assert torch.allclose(resampled_mean, (w * x).sum(1), atol=x.abs().max().item() / M * 2, rtol=0)


def test_liu_west_move_keeps_the_parameters_mean_and_covariance():
    # a forced resampling (threshold 1) with the move: the parameter cloud's mean and covariance stay those
    # of the weighted cloud before it, within the Monte Carlo error of K draws
    model = linear_model()
    K = 20_000
    pf = ParticleFilter(model, PFConfig(particles=K, resample_threshold=1.0, liu_west_delta=0.9))
    b = pf.initial_belief(prior(2), RowRNG.from_generator(torch.Generator().manual_seed(9), 2))
    lw = -0.5 * (b.particles[..., 2] - 1.3) ** 2 / 0.1  # weights that move the parameter
    b = b._replace(log_weights=lw - torch.logsumexp(lw, -1, keepdim=True))
    out = pf._resample(b)
    assert torch.equal(out.log_weights, torch.full_like(lw, -math.log(K)))
    n_dup = torch.unique(b.particles[0, :, 2]).numel() - torch.unique(
        torch.gather(b.particles[0, :, 2], 0, systematic_resample(b.log_weights[:1], torch.zeros(1, dtype=F64))[0])
    ).numel()
    assert n_dup > 0  # plain resampling would duplicate particles ...
    assert torch.unique(out.particles[0, :, 2]).numel() == K  # ... the move spreads them apart
    v = b.cov[:, 2, 2]
    assert float(((out.mean[:, 2] - b.mean[:, 2]).abs() / (v / K).sqrt()).max()) < 5
    assert float(((out.cov[:, 2, 2] - v).abs() / (v * math.sqrt(2 / K))).max()) < 5


def test_particles_stay_inside_the_parameter_bounds():
    sc = Scenario(model_options={"param_form": "inverse"}, filter="pf", filter_options={"particles": 200})
    model = sc.make_model()
    pf = sc.make_filter(model)
    rng = RowRNG.from_generator(torch.Generator().manual_seed(0), 4)
    b = sc.initial_particles(4, 200, rng=rng, model=model)
    u = torch.full((4, 1), 50.0, dtype=F64)
    s = sc.sample_true_state(4, generator=rng.child((1,)), model=model)
    for _ in range(5):
        s = model.dynamics(s, u)
        b = pf.step(b, u, model.observe(s, u))
    p = b.particles[..., 2]
    assert bool((p >= model.param_lower).all() & (p <= model.param_upper).all())
    assert bool((p == model.param_upper).any() | (p < model.param_upper).all())


@pytest.mark.parametrize("change, field", [({"particles": 1}, "particles"), ({"particles": 2.5}, "particles"),
                                           ({"resample_threshold": 0.0}, "resample_threshold"),
                                           ({"resample_threshold": 1.5}, "resample_threshold"),
                                           ({"proposal": "aux"}, "proposal"),
                                           ({"liu_west_delta": 0.2}, "liu_west_delta"),
                                           ({"min_measurement_var": 0.0}, "min_measurement_var")])
def test_bad_config_names_the_field(change, field):
    with pytest.raises(ValueError, match=f"PFConfig.{field}"):
        PFConfig(**change)
    with pytest.raises(ValueError, match=field):
        Scenario(filter="pf", filter_options=change)


def test_bad_input_names_the_argument():
    model = linear_model()
    pf = ParticleFilter(model, PFConfig(particles=8))
    b = pf.initial_belief(prior(2), RowRNG.from_generator(torch.Generator().manual_seed(0), 2))
    u, o = torch.zeros(2, 1, dtype=F64), torch.zeros(2, 1, dtype=F64)
    assert isinstance(pf, Filter)
    with pytest.raises(ValueError, match="belief: expected a torchbamdp.filters.ParticleBelief"):
        pf.predict(prior(2), u)
    with pytest.raises(ValueError, match=r"u: expected shape \(2, 1\)"):
        pf.predict(b, torch.zeros(3, 1, dtype=F64))
    with pytest.raises(ValueError, match="o: expected finite"):
        pf.update(b, u, torch.full((2, 1), math.nan, dtype=F64))
    with pytest.raises(ValueError, match="belief.log_weights: expected normalised"):
        pf.predict(b._replace(log_weights=b.log_weights + 1.0), u)
    bad = b.particles.clone()
    bad[1, 3, 0] = math.inf
    with pytest.raises(ValueError, match="belief.particles: expected finite"):
        pf.step(b._replace(particles=bad), u, o)
    with pytest.raises(ValueError, match="belief.keys"):
        ParticleBelief(particles=b.particles, log_weights=b.log_weights, keys=b.keys[:1])
    sc = Scenario(model_options={"param_form": "inverse"})
    m1 = sc.make_model()
    pf1 = ParticleFilter(m1, PFConfig(particles=4))
    b1 = pf1.initial_belief(sc.initial_belief(1), RowRNG.from_generator(torch.Generator().manual_seed(0), 1))
    out = b1.particles.clone()
    out[0, 2, 2] = -0.5
    with pytest.raises(ValueError, match="parameter 'inv_m' must be >= its lower bound"):
        pf1.predict(b1._replace(particles=out), torch.zeros(1, 1, dtype=F64))


@pytest.mark.parametrize("proposal", ["optimal", "bootstrap"])
def test_an_observation_no_particle_explains_keeps_the_prediction_and_is_flagged(proposal):
    model = linear_model()
    pf = ParticleFilter(model, PFConfig(particles=32, proposal=proposal))
    b = pf.initial_belief(prior(3), RowRNG.from_generator(torch.Generator().manual_seed(0), 3))
    u = torch.zeros(3, 1, dtype=F64)
    o = torch.tensor([[0.5], [1e200], [0.4]], dtype=F64)  # row 1: impossible under every particle (R > 0)
    out, inn = pf.step_with_innovation(b, u, o)
    assert out.recovered.tolist() == [False, True, False]
    pred = pf.predict(b, u)
    assert torch.equal(out.particles[1], pred.particles[1]) and torch.equal(out.log_weights[1], pred.log_weights[1])
    assert bool(torch.isfinite(out.mean).all() & torch.isfinite(out.cov).all())
    assert math.isnan(float(inn.log_likelihood[1])) and bool(torch.isfinite(inn.log_likelihood[[0, 2]]).all())
    _, ok, _ = closed_loop_belief_step(pf, b, u, o)
    assert ok.tolist() == [True, False, True]
    # particles so large that the weighted moments overflow (finite, so the input check passes): the row keeps
    # the belief handed in, flagged, and nothing infinite is passed on
    big = b.particles.clone()
    big[2, :, 1] = 1e200 * torch.linspace(1, 2, 32, dtype=F64)
    out = pf.step(b._replace(particles=big), u, o)
    assert out.recovered.tolist() == [False, True, True] and torch.equal(out.particles[2], big[2])
    assert bool(torch.isfinite(out.mean[:2]).all() & torch.isfinite(out.cov[:2]).all())


def test_the_log_likelihood_is_the_kalman_one_on_a_linear_model():
    # log p(o_t | o_1..t-1): the optimal proposal's weights are exact, the particle estimate is the Kalman
    # innovation likelihood within Monte Carlo error (a few 1/sqrt(K) of relative weight spread)
    model, B, K = linear_model(), 2, 10_000
    pf, ekf = ParticleFilter(model, PFConfig(particles=K)), EKF(model)
    pb = pf.initial_belief(prior(B), RowRNG.from_generator(torch.Generator().manual_seed(1), B))
    obs, u = observations(model, B, 2, seed=2)
    pb, inn = pf.step_with_innovation(pb, u, obs[0])
    _, kinn = ekf.step_with_innovation(prior(B), u, obs[0])
    assert torch.allclose(inn.log_likelihood, kinn.log_likelihood, atol=10 / math.sqrt(K), rtol=0)
    assert torch.allclose(inn.nis, kinn.nis, atol=10 / math.sqrt(K) * (1 + float(kinn.nis.max())), rtol=0)


def test_closed_loop_with_the_particle_filter_runs_and_logs(tmp_path):
    from torchbamdp.experiments import make_planner
    from torchbamdp.recording import read_run

    sc = Scenario(model_options={"param_form": "inverse"}, filter="pf", filter_options={"particles": 50},
                  steps=3, trials=2)
    model = sc.make_model()
    flt = sc.make_filter(model)
    tr = simulate(sc, make_planner("rollout", model), filter=flt, record=tmp_path / "run")
    assert bool(tr.update_ok.all()) and bool(torch.isfinite(tr.means).all())
    log = read_run(tr.log_paths[0])
    assert log.config["filter"]["class"] == "ParticleFilter" and log.config["filter"]["particles"] == 50
    assert log.config["scenario"]["filter_options"] == {"particles": 50}
    assert torch.allclose(torch.as_tensor(log.means[-1]), tr.means[0, -1])
    again = simulate(sc, make_planner("rollout", model), filter=flt, record=False)
    assert torch.equal(again.means, tr.means)  # same seed, same run
    # MCTS plans with a Gaussian G on the particles' moments (the PF's planning filter)
    mcts = make_planner("mcts", model, iterations=10, filter=flt)
    assert mcts.mdp.filter.config_dict() == flt.gaussian.config_dict()
    tr = simulate(sc.replace(steps=1), mcts, filter=flt, record=False)
    assert tr.actions.shape == (2, 1, 1)
    with pytest.raises(ValueError, match="belief MDP filters with"):
        simulate(sc, make_planner("mcts", model, iterations=10, filter=sc.replace(filter="ukf").make_filter(model)),
                 filter=flt, record=False)
    with pytest.raises(ValueError, match="oracle_params: needs a Gaussian filter"):
        simulate(sc, make_planner("rollout", model), filter=flt, record=False, oracle_params=True)


@pytest.mark.parametrize("planner", ["rollout", "mpc", pytest.param("mcts", marks=pytest.mark.slow)])
def test_planners_meet_their_contract_on_a_particle_belief(planner):
    from torchbamdp.experiments import make_planner
    from torchbamdp.planners.check import check_planner

    sc = Scenario(model_options={"param_form": "inverse"}, filter="pf", filter_options={"particles": 40})
    model = sc.make_model()
    pf = sc.make_filter(model)
    b = sc.initial_particles(2, 40, rng=RowRNG.from_generator(torch.Generator().manual_seed(0), 2), model=model)
    b = pf.step(b, torch.full((2, 1), 20.0, dtype=F64), torch.tensor([[1.0, 10.1], [0.5, 10.0]], dtype=F64))
    check_planner(make_planner(planner, model, iterations=8, filter=pf), b)


def test_cli_particles_need_the_particle_filter(capsys, tmp_path):
    import json

    from torchbamdp.cli import main
    from torchbamdp.recording import load_runs

    assert main(["run", "--planner", "rollout", "--particles", "10", "--trials", "1", "--steps", "1",
                 "--no-record"]) == 2
    assert "--particles 10: needs the particle filter" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["run", "--planner", "rollout", "--filter", "pf", "--particles", "1", "--no-record"])
    assert e.value.code == 2 and "--particles expects an integer >= 2" in capsys.readouterr().err
    assert main(["run", "--planner", "rollout", "--filter", "pf", "--particles", "20", "--trials", "1",
                 "--steps", "2", "--no-record", "--json"]) == 0
    spec = tmp_path / "s.json"
    spec.write_text(json.dumps({"name": "pf", "base": {"model": "double-integrator"}, "swept": "process_noise_std",
                                "values": [0.1], "planners": ["rollout"]}))
    capsys.readouterr()
    assert main(["sweep", str(spec), "--particles", "20", "--trials", "1", "--steps", "2", "--out", str(tmp_path)]) == 2
    assert "--particles 20: needs the particle filter" in capsys.readouterr().err
    assert main(["sweep", str(spec), "--filter", "pf", "--particles", "20", "--trials", "2", "--steps", "2",
                 "--out", str(tmp_path), "--no-progress"]) == 0
    runs = load_runs(tmp_path)
    assert len(runs) == 2 and set(runs["filter.class"]) == {"ParticleFilter"} and set(runs["filter.particles"]) == {20}
