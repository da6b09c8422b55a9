"""The oracle bound (simulate(oracle_params=True)), the information ablation (BeliefMDP(learn_params=False),
DPWConfig.learn_in_search) and the value-of-information experiments of ``reproduce --only information``."""

import json

import numpy as np
import pytest
import torch

import torchbamdp as tb
from torchbamdp.belief_mdp import BeliefMDP
from torchbamdp.experiments import make_planner
from torchbamdp.planners import DPWConfig
from torchbamdp.random import RowRNG


def _noisy_1d(r=1.0):
    return tb.Scenario(measurement_noise_std=r, process_noise_std=0.3, param_std=(2.0,))


def test_oracle_belief_holds_the_truth_and_the_state_block_is_the_exact_kalman_filter():
    sc = _noisy_1d()
    model = sc.make_model()
    tr = tb.simulate(sc, make_planner("rollout", model), trials=3, steps=12, seed=4, record=False,
                     oracle_params=True)
    X = model.x_dim
    assert tr.config["oracle_params"] is True
    torch.testing.assert_close(tr.means[:, :, X:], tr.states[:, :, X:], rtol=0, atol=0)
    assert bool((tr.covs[:, :, X:, :] == 0).all()) and bool((tr.covs[:, :, :, X:] == 0).all())
    # known mass, linear in (v, p): the state block must be the exact Kalman filter's (numpy, by hand)
    dt, q2, r2 = model.dt, 0.3 ** 2, 1.0 ** 2
    A = np.array([[1.0, 0.0], [dt, 1.0]])
    for i in range(3):
        m = float(tr.states[i, 0, X])
        Bm = np.array([dt / m, (dt / m) ** 2])
        x, P = tr.means[i, 0, :X].numpy().copy(), np.zeros((2, 2))
        for t in range(12):
            u = float(tr.actions[i, t, 0])
            x, P = A @ x + Bm * u, A @ P @ A.T + q2 * np.eye(2)
            K = P @ np.linalg.inv(P + r2 * np.eye(2))
            x = x + K @ (tr.observations[i, t].numpy() - x)
            P = (np.eye(2) - K) @ P
            np.testing.assert_allclose(tr.means[i, t + 1, :X].numpy(), x, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(tr.covs[i, t + 1, :X, :X].numpy(), P, rtol=1e-9, atol=1e-12)


def test_oracle_changes_only_the_belief_not_the_truth_and_rejects_non_bool():
    sc = _noisy_1d()
    model = sc.make_model()
    a = tb.simulate(sc, make_planner("mpc", model), trials=2, steps=3, seed=1, record=False)
    b = tb.simulate(sc, make_planner("mpc", model), trials=2, steps=3, seed=1, record=False, oracle_params=True)
    torch.testing.assert_close(a.states[:, 0], b.states[:, 0], rtol=0, atol=0)  # paired: the same trials
    assert "oracle_params" not in a.config
    with pytest.raises(ValueError, match="oracle_params: expected True or False"):
        tb.simulate(sc, make_planner("mpc", model), trials=1, steps=1, record=False, oracle_params=1)


def _belief(B, model, gen):
    S = model.s_dim
    mean = torch.tensor([1.0, 5.0, 0.2], dtype=torch.float64).repeat(B, 1)
    mean = mean + 0.1 * torch.randn(B, S, generator=gen, dtype=torch.float64)
    L = 0.3 * torch.randn(B, S, S, generator=gen, dtype=torch.float64)
    cov = L @ L.transpose(1, 2) + 0.05 * torch.eye(S, dtype=torch.float64)
    return mean, cov


def test_ablation_is_the_schmidt_kalman_consider_update_on_the_1d_model():
    from torchbamdp.filters import EKF, EKFConfig

    sc = tb.default_scenario().replace(measurement_noise_std=0.5)
    model = sc.make_model()
    flt = EKF(model, EKFConfig(bound_mode="none"))  # (an active bound's projection is not part of the formula)
    gen = torch.Generator().manual_seed(0)
    mean, cov = _belief(5, model, gen)
    u = torch.full((5, 1), 20.0, dtype=torch.float64)
    learn, fixed = BeliefMDP(model, flt), BeliefMDP(model, flt, learn_params=False)
    rng = RowRNG.from_generator(torch.Generator().manual_seed(3), 5)
    m1, c1, r1 = learn._generate(mean, cov, u, rng, (7,))
    m0, c0, r0 = fixed._generate(mean, cov, u, rng, (7,))
    torch.testing.assert_close(r0, r1, rtol=0, atol=0)
    # the Schmidt-Kalman update by hand: the prediction, then the Kalman gain with the parameter's row zeroed
    _, o = learn.sample_transition(mean, cov, u, rng, (7,))
    pm, pc = flt._predict(mean, cov, u)
    X, Z = model.x_dim, model.z_dim
    H = torch.zeros(Z, model.s_dim, dtype=torch.float64)
    H[:, :X] = torch.eye(X, dtype=torch.float64)
    R = 0.25 * torch.eye(Z, dtype=torch.float64)
    S = H @ pc @ H.T + R
    K = pc @ H.T @ torch.linalg.inv(S)
    K[:, X:, :] = 0.0
    IKH = torch.eye(model.s_dim, dtype=torch.float64) - K @ H
    want_m = pm + (K @ (o - pm[:, :X]).unsqueeze(-1)).squeeze(-1)
    want_c = IKH @ pc @ IKH.transpose(1, 2) + K @ R @ K.transpose(1, 2)
    torch.testing.assert_close(m0, want_m, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(c0, want_c, rtol=1e-10, atol=1e-10)
    # the state block and the cross-covariance are the learning update's; the parameter marginal is not
    torch.testing.assert_close(c0[:, :X, :], c1[:, :X, :], rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(m0[:, :X], m1[:, :X], rtol=0, atol=0)
    assert bool((c1[:, X:, X:] < c0[:, X:, X:]).all())  # learning shrinks the parameter variance


def test_mcts_without_learning_in_search_plans_eagerly_and_differently(monkeypatch):
    from torchbamdp.planners._compiled_rollout import CompiledRollout

    sc = tb.default_scenario().replace(measurement_noise_std=1.0)
    model = sc.make_model()
    flt = sc.make_filter(model)
    b = sc.initial_belief(3)
    res = {}
    for learn in (True, False):
        pl = make_planner("mcts", model, iterations=40, filter=flt, learn_in_search=learn)
        assert pl.mdp.learn_params is learn and pl.config_dict()["learn_in_search"] is learn
        assert CompiledRollout.usable(pl) is learn  # the compiled steps restate the learning update only
        res[learn] = pl.plan(b, generator=torch.Generator().manual_seed(0))
    assert not torch.equal(res[True].action, res[False].action)
    with pytest.raises(ValueError, match="DPWConfig.learn_in_search: expected True or False"):
        DPWConfig(learn_in_search="no")
    with pytest.raises(ValueError, match="learn_params: expected True or False"):
        BeliefMDP(model, flt, learn_params=0)


def test_information_experiments_pair_mpc_with_its_oracle_on_every_cell():
    from torchbamdp.reproduce import GROUPS, INFO_1D, INFO_PLANAR, expand_names, experiment

    assert expand_names(["information", "ablations"]) == ["information-1d", "information-planar",
                                                           "information-planners", "ablations"]
    for name, levels in (("information-1d", INFO_1D), ("information-planar", INFO_PLANAR)):
        e = experiment(name)
        assert name in GROUPS["information"]
        assert len(e.cases) == int(np.prod([len(v) for v in levels.values()]))
        assert [(s.label, s.oracle_params) for s in e.planners] == [("MPC", False), ("MPC oracle", True)]
        assert e.comparisons == (("MPC oracle", "MPC"),)
        seen = set()
        for c in e.cases:
            sc, ex = c.scenario, c.extra
            assert sc.process_noise_std == ex["process_noise_std"]
            assert sc.measurement_noise_std == ex["measurement_noise_std"]
            assert sc.make_model().u_max.tolist() == [ex["u_max"]] * sc.make_model().u_dim
            assert sc.param_std[0] == pytest.approx(ex["initial_mass_std"])
            seen.add(tuple(ex.values()))
        assert len(seen) == len(e.cases)


def test_information_planners_experiment_pairs_each_mcts_with_its_ablation():
    from torchbamdp.reproduce import INFO_PLANNER_N, experiment

    e = experiment("information-planners")
    assert e.cases[0].label == "light-dark" and e.cases[0].scenario.model == "light-dark"
    made = {s.label: s.make(c.scenario) for c in e.cases[:1] for s in e.planners if s.planner == "mcts"}
    m = f"MCTS n={INFO_PLANNER_N}"
    assert {k: (p.config.learn_in_search, p.config.reward_at) for k, p in made.items()} == {
        m: (True, "mean"), f"{m} no-learn": (False, "mean"), f"{m} E[R]": (True, "sample"),
        f"{m} E[R] no-learn": (False, "sample")}
    labels = {s.label for s in e.planners}
    assert all(a in labels and b in labels for a, b in e.comparisons)


def test_run_oracle_params_from_the_command_line(tmp_path, capsys):
    from torchbamdp.cli import main

    assert main(["run", "--planner", "mpc", "--oracle-params", "--trials", "2", "--steps", "3", "--json",
                 "--out", str(tmp_path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["config"]["oracle_params"] is True and "mpc-oracle" in out["files"][0]


def test_sampled_reward_is_an_unbiased_estimate_of_the_expected_l1_reward():
    from scipy.stats import norm

    sc = tb.default_scenario()
    model = sc.make_model()
    flt = sc.make_filter(model)
    B = 40000
    mean = torch.tensor([0.5, 1.0, 0.2], dtype=torch.float64).repeat(B, 1)
    sd = torch.tensor([0.7, 2.0, 0.0], dtype=torch.float64)
    cov = torch.diag_embed(sd ** 2).repeat(B, 1, 1)
    u = torch.full((B, 1), 3.0, dtype=torch.float64)
    rng = RowRNG.from_generator(torch.Generator().manual_seed(11), B)
    _, _, r_mean = BeliefMDP(model, flt)._generate(mean, cov, u, rng, (5,))
    _, _, r = BeliefMDP(model, flt, reward_at="sample")._generate(mean, cov, u, rng, (5,))
    s, _, _ = BeliefMDP(model, flt)._transition(mean, cov, u, rng, (5,))
    torch.testing.assert_close(r, model.reward(s, u), rtol=0, atol=0)  # the drawn state's reward
    torch.testing.assert_close(r_mean, model.reward(mean, u), rtol=0, atol=0)  # the paper's: at the mean

    def e_abs(mu, sig):  # E|x| for x ~ N(mu, sig^2)
        return sig * np.sqrt(2 / np.pi) * np.exp(-mu ** 2 / (2 * sig ** 2)) + mu * (1 - 2 * norm.cdf(-mu / sig))

    want = -3.0 * e_abs(0.5, 0.7) - 10.0 * e_abs(1.0, 2.0) - 1.0 * 3.0  # R_vel, R_pos, R_u (Table I), L1
    se = float(r.std()) / np.sqrt(B)
    assert abs(float(r.mean()) - want) < 4 * se
    assert float(r_mean[0]) > want + 10 * se  # the mean reward ignores the spread (|E p| < E|p|)
    with pytest.raises(ValueError, match="reward_at: expected one of"):
        BeliefMDP(model, flt, reward_at="mode")
    with pytest.raises(ValueError, match="DPWConfig.reward_at"):
        DPWConfig(reward_at="mode")
    pl = make_planner("mcts", model, iterations=20, filter=flt, reward_at="sample")
    from torchbamdp.planners._compiled_rollout import CompiledRollout

    assert pl.mdp.reward_at == "sample" and not CompiledRollout.usable(pl)


def test_a_small_value_of_information_map_runs_end_to_end(tmp_path):
    import csv
    from dataclasses import replace

    from torchbamdp.executors import PlannerSpec
    from torchbamdp.reproduce import _information_map, reproduce

    levels = {"process_noise_std": (0.1,), "measurement_noise_std": (0.0, 1.0), "u_max": (300.0,),
              "initial_mass_std": (1.0, 3.0)}
    e = _information_map("tiny-info", tb.default_scenario(), levels, "1D")
    # the roll-out controller instead of MPC (cvxpy's compile would dominate a fast test): the same pipeline
    e = replace(e, planners=(PlannerSpec("MPC", "rollout"), PlannerSpec("MPC oracle", "rollout", oracle_params=True)))
    res = reproduce(tmp_path, only=[e], trials=3, steps=4)
    paired = list(csv.DictReader((tmp_path / "tiny-info_paired.csv").open()))
    trials = list(csv.DictReader((tmp_path / "tiny-info_trials.csv").open()))
    assert len(paired) == 4 and {(r["a"], r["b"]) for r in paired} == {("MPC oracle", "MPC")}
    for r in paired:
        tot = {lab: [float(t["total_reward"]) for t in trials if t["case"] == r["case"] and t["planner"] == lab]
               for lab in ("MPC", "MPC oracle")}
        assert float(r["diff"]) == pytest.approx(np.mean(tot["MPC oracle"]) - np.mean(tot["MPC"]), abs=1e-9)
    assert (tmp_path / "figures" / "tiny-info.png").stat().st_size > 1000
    assert "## tiny-info" in res["report"].read_text()
    from torchbamdp.recording import load_runs

    table = load_runs(tmp_path / "logs")
    assert set(table.loc[table["sweep.planner"] == "MPC oracle", "oracle_params"]) == {True}
