import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.func import functional_call

import torchbamdp as tb
from torchbamdp.planners import BeliefFeedbackPolicy, DPWConfig, MCTSDPW, PositionController, check_planner
from torchbamdp.recording import read_run
from torchbamdp.tuning import (Objective, ObjectiveConfig, beliefs_from_logs, fit_noise,
                               load_policy, make_policy, read_tuning, save_policy, tune)

pytestmark = pytest.mark.filterwarnings("ignore:Converting a tensor with requires_grad")


def _rng(batch, seed=0, row_ids=None):
    return tb.RowRNG.from_generator(torch.Generator().manual_seed(seed), batch, row_ids=row_ids)


def _policies(model):
    bf = BeliefFeedbackPolicy(model, kd=1.0)
    with torch.no_grad():  # a generic point: every term active
        bf.std_gain.fill_(0.5)
        bf.cross_gain.normal_(0, 0.01, generator=torch.Generator().manual_seed(3))
    return [PositionController(model, 4.0, 1.0), bf]


# ----- policies ---------------------------------------------------------------------------------------------
def test_position_gains_are_positive_parameters_that_start_exactly_at_the_given_gains():
    model = tb.default_scenario().make_model()
    pol = PositionController(model, 4.0, 0.5)
    mean = torch.tensor([[1.5, -2.0, 5.0]], dtype=torch.float64)
    assert {n for n, _ in pol.named_parameters()} == {"log_kp_ratio", "log_kd_ratio"}
    assert pol.action(mean).item() == -4.0 * -2.0 - 0.5 * 1.5  # exact, no exp round-off
    with torch.no_grad():
        pol.log_kp_ratio.fill_(-50.0)  # any theta gives a positive gain
    assert 0 < float(pol.kp.detach()) < 1e-20
    with pytest.raises(ValueError, match="kp: expected one or 1 finite gains >= 0"):
        PositionController(model, -1.0)
    with pytest.raises(ValueError, match="kd"):
        PositionController(model, 4.0, [1.0, 2.0])


def test_belief_feedback_starts_as_the_position_controller_and_uses_the_std():
    sc = tb.default_scenario()
    model = sc.make_model()
    b = sc.initial_belief(3)
    b = tb.Belief(b.mean + torch.tensor([[0.5, -3.0, 0.0]], dtype=torch.float64), b.cov)
    ref = PositionController(model, 4.0, 1.0).action(b.mean)
    bf = BeliefFeedbackPolicy(model, kd=1.0)
    assert torch.equal(bf.action(b.mean, b.cov), ref)
    with torch.no_grad():
        bf.std_gain.fill_(2.0)
    sigma_p = b.std()[:, 2:]  # the parameter's std in the model's coordinates (mass or 1/mass)
    assert torch.allclose(bf.action(b.mean, b.cov), ref + 2.0 * sigma_p, rtol=1e-12, atol=1e-12)
    assert torch.equal(bf.action(b.mean), ref)  # no covariance: parameters treated as known
    u = bf.action(b.mean * 20, b.cov)
    assert torch.equal(u.abs(), model.u_max.expand_as(u))  # the clip
    assert bool((bf.action(b.mean * 20, b.cov, smooth=True).abs() < model.u_max).all())  # the surrogate
    with pytest.raises(ValueError, match=r"state_gain: expected shape \(1, 2\)"):
        BeliefFeedbackPolicy(model, state_gain=torch.zeros(2, 2))


@pytest.mark.parametrize("name", ["double-integrator", "planar-manipulation"])
def test_tunable_policies_are_planners_alone_and_as_mcts_rollouts(name):
    sc = tb.default_scenario(name)
    model = sc.make_model()
    b = sc.initial_belief(3)
    for pol in _policies(model) if name == "double-integrator" else [make_policy("position", model),
                                                                        make_policy("belief-feedback", model)]:
        check_planner(pol, b)
        cfg = DPWConfig.paper_1d(n_iterations=12, simulations_in_flight=4) if name == "double-integrator" else \
            DPWConfig.paper_planar(n_iterations=6, simulations_in_flight=3)
        mcts = MCTSDPW(model, cfg, rollout_policy=pol)
        check_planner(mcts, b)
        assert mcts.config_dict()["rollout_policy"]["class"] == type(pol).__name__
    # the untuned policies as roll-outs give exactly the default MCTS (the same roll-out actions)
    cfg = DPWConfig.paper_1d(n_iterations=12, simulations_in_flight=4) if name == "double-integrator" else \
        DPWConfig.paper_planar(n_iterations=6, simulations_in_flight=3)
    base = MCTSDPW(model, cfg).plan(b, generator=torch.Generator().manual_seed(1))
    for pol in (make_policy("position", model), make_policy("belief-feedback", model)):
        got = MCTSDPW(model, cfg, rollout_policy=pol).plan(b, generator=torch.Generator().manual_seed(1))
        assert torch.equal(got.action, base.action)
        torch.testing.assert_close(got.info["root_q"], base.info["root_q"], rtol=0, atol=0, equal_nan=True)


# ----- the objective ----------------------------------------------------------------------------------------
def test_objective_uses_common_random_numbers_and_rows_are_independent():
    sc = tb.default_scenario()
    obj = Objective.for_scenario(sc, ObjectiveConfig(horizon=6))
    pol = PositionController(obj.model, 4.0, 1.0)
    b = sc.initial_belief(4)
    with torch.no_grad():
        r1 = obj.returns(pol, b, _rng(4, 7))
        r2 = obj.returns(pol, b, _rng(4, 7))
        r3 = obj.returns(pol, b, _rng(4, 8))
        alone = obj.returns(pol, b[2], _rng(1, 7, row_ids=torch.tensor([2])))
    assert torch.equal(r1, r2) and not torch.allclose(r1, r3)
    assert torch.allclose(alone, r1[2:3], rtol=1e-12, atol=0)
    # closed loop with no uncertainty and no noise is the deterministic return of the true system
    exact = sc.replace(process_noise_std=0.0).with_mass_std(0.0)
    obj = Objective.for_scenario(exact, ObjectiveConfig(mode="closed_loop", horizon=3, discount=0.5))
    truth = exact.make_model(for_filter=False)
    s = truth.clamp_params(exact.initial_belief(1).mean)
    want = 0.0
    for t in range(3):
        u = (-4.0 * s[:, 1:2] - 1.0 * s[:, 0:1]).clamp(-300, 300)
        want += 0.5 ** t * float(truth.reward(s, u))
        s = truth.dynamics(s, u)
    with torch.no_grad():
        got = obj.returns(pol, exact.initial_belief(1), _rng(1), smooth=False)
    assert float(got) == pytest.approx(want, rel=1e-6)  # G's sampling adds a 1e-6 jitter to a zero covariance
    with pytest.raises(ValueError, match="ObjectiveConfig.mode"):
        ObjectiveConfig(mode="tree")
    with pytest.raises(ValueError, match="rng: expected 4 rows"):
        obj.returns(pol, sc.initial_belief(4), _rng(2))


@pytest.mark.parametrize("mode", ["belief", "closed_loop"])
@pytest.mark.parametrize("meas", [0.0, 0.1])
def test_gradient_equals_central_differences_on_the_same_draws(mode, meas):
    # away from saturation (|u| << u_max), the real clip and the surrogate both: relative error <= 1e-5
    sc = tb.default_scenario().replace(measurement_noise_std=meas)
    obj = Objective.for_scenario(sc, ObjectiveConfig(mode=mode, horizon=8))
    b = sc.initial_belief(6)
    rng = _rng(6, 11)
    for pol in _policies(obj.model):
        for smooth in (False, True):
            pol.zero_grad()
            obj.loss(pol, b, rng, smooth=smooth).backward()
            for name, p in pol.named_parameters():
                g = p.grad.flatten()
                for i in range(min(p.numel(), 4)):
                    h = 1e-6 * max(1.0, abs(float(p.flatten()[i])))
                    with torch.no_grad():
                        p.view(-1)[i] += h
                        lp = obj.loss(pol, b, rng, smooth=smooth)
                        p.view(-1)[i] -= 2 * h
                        lm = obj.loss(pol, b, rng, smooth=smooth)
                        p.view(-1)[i] += h
                    fd = float(lp - lm) / (2 * h)
                    scale = max(abs(fd), 1e-3 * float(g.abs().max()))
                    assert abs(float(g[i]) - fd) <= 1e-5 * scale, (type(pol).__name__, name, i, float(g[i]), fd)


def test_gradcheck_on_a_short_horizon():
    sc = tb.default_scenario().replace(measurement_noise_std=0.1)
    obj = Objective.for_scenario(sc, ObjectiveConfig(mode="belief", horizon=3))
    pol = BeliefFeedbackPolicy(obj.model, kd=1.0)
    b = sc.initial_belief(2)
    rng = _rng(2, 4)

    class Swapped:
        def __init__(self, params):
            self.params = params

        def action(self, mean, cov, *, smooth):
            return functional_call(pol, self.params, (mean, cov), {"smooth": smooth})

    def f(state_gain, std_gain):
        return obj.returns(Swapped({"state_gain": state_gain, "std_gain": std_gain,
                                    "cross_gain": pol.cross_gain.detach()}), b, rng)

    inputs = (pol.state_gain.detach().clone().requires_grad_(), torch.full((1, 1), 0.3, dtype=torch.float64,
                                                                           requires_grad=True))
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)


# ----- tune -------------------------------------------------------------------------------------------------
def test_tune_improves_the_validation_return_and_logs_every_step(tmp_path):
    sc = tb.default_scenario()
    obj = Objective.for_scenario(sc, ObjectiveConfig(horizon=10))
    pol = make_policy("position", obj.model, kd=0.5)
    res = tune(pol, obj, steps=12, batch=16, lr=0.1, seed=3, log=tmp_path / "t" / "tuning.mcap", eval_every=4,
               progress=False)
    h = res.history
    assert list(h["step"]) == list(range(1, 13)) and {"loss", "grad_norm", "val_return", "transitions"} <= set(h)
    assert h["transitions"].iloc[-1] == 12 * 16 * 10 and h["val_return"].notna().sum() == 3
    # the start gains (kp 4, kd 0.5) are not a local optimum: the gradient moves them and the best validated
    # parameters score strictly better than the start on the same validation draws
    assert res.best_step > 0 and res.best_return > res.initial_return
    assert res.params["kd"][0] > 0.5 and res.policy.gains() == res.params
    log = read_run(res.log_path)
    assert log.steps == 0 and len(log.tuning) == 12 and log.complete
    assert log.outcome["best_step"] == res.best_step and log.config["tuning"]["seed"] == 3
    df = read_tuning(res.log_path)
    np.testing.assert_allclose(df["loss"], h["loss"], rtol=1e-15)
    np.testing.assert_allclose(df["param.log_kd_ratio[0]"], h["param.log_kd_ratio[0]"], rtol=1e-15)
    with pytest.raises(ValueError, match="optimizer"):
        tune(pol, obj, steps=1, optimizer="rmsprop", log=False)
    with pytest.raises(ValueError, match="batch"):
        tune(pol, obj, steps=1, batch=0, log=False)


def test_tune_from_logged_beliefs_and_gains_round_trip(tmp_path):
    sc = tb.default_scenario()
    model = sc.make_model()
    tr = tb.simulate(sc, PositionController(model), trials=2, steps=3, record=tmp_path / "runs")
    pool = beliefs_from_logs(tmp_path / "runs")
    assert pool.batch_size == 8
    torch.testing.assert_close(pool.mean, tr.means.reshape(8, 3), rtol=1e-15, atol=0)
    torch.testing.assert_close(pool.cov, tr.covs.reshape(8, 3, 3), rtol=1e-15, atol=0)
    obj = Objective.for_scenario(sc, ObjectiveConfig(horizon=4))
    res = tune(make_policy("belief-feedback", model), obj, steps=2, batch=8, beliefs=pool, seed=1, log=False,
               progress=False, optimizer="lbfgs", lr=0.5)
    assert res.history["transitions"].iloc[-1] >= 2 * 8 * 4
    path = save_policy(res.policy, tmp_path / "gains.json")
    again = load_policy(path, model)
    assert type(again) is BeliefFeedbackPolicy
    assert torch.equal(again.action(pool.mean, pool.cov), res.policy.action(pool.mean, pool.cov))
    with pytest.raises(ValueError, match="tuned for model DoubleIntegrator1D, got PlanarManipulation"):
        load_policy(path, tb.default_scenario("planar-manipulation").make_model())
    (tmp_path / "bad.json").write_text(json.dumps({"class": "Nope", "params": {}}))
    with pytest.raises(ValueError, match="gains file .*bad.json.*expected"):
        load_policy(tmp_path / "bad.json", model)
    with pytest.raises(ValueError, match="no closed-loop runs"):
        beliefs_from_logs(_tuning_log(tmp_path))


def _tuning_log(tmp_path: Path) -> Path:
    sc = tb.default_scenario()
    obj = Objective.for_scenario(sc, ObjectiveConfig(horizon=2))
    return tune(make_policy("position", obj.model), obj, steps=1, batch=2, log=tmp_path / "tl" / "t.mcap",
                progress=False).log_path


# ----- fit_noise --------------------------------------------------------------------------------------------
def _realised_std(sc, tr):
    truth = sc.make_model(for_filter=False)
    T = tr.actions.shape[1]
    pred = torch.stack([truth.dynamics(tr.states[:, t], tr.actions[:, t]) for t in range(T)], 1)
    return float((tr.states[:, 1:, :2] - pred[:, :, :2]).std())


def test_fit_noise_recovers_the_realised_process_noise_when_the_mass_is_known(tmp_path):
    # With the mass known the EKF likelihood is the exact Gaussian one: the fit is the realised noise
    # std within its standard error (and the standard error is sigma / sqrt(2 n) to first order).
    sc = tb.default_scenario().replace(process_noise_std=0.3).with_mass_std(1e-3)
    tr = tb.simulate(sc, PositionController(sc.make_model()), trials=10, steps=100,
                     generator=torch.Generator().manual_seed(2), record=tmp_path / "r")
    fit = fit_noise(tmp_path / "r", init={"process_noise_std": 0.5})
    real = _realised_std(sc, tr)
    se = fit.stderr["process_noise_std"]
    assert fit.innovations == 1000 and se == pytest.approx(0.3 / math.sqrt(2 * 2000), rel=0.1)
    assert abs(fit.values["process_noise_std"] - real) < 2 * se
    with pytest.raises(ValueError, match="params: expected names from"):
        fit_noise(tmp_path / "r", params=("mass",))


@pytest.mark.slow
@pytest.mark.parametrize("sigma", [0.1, 0.3, 1.0])
def test_fit_noise_recovers_the_process_noise_within_10_percent(tmp_path, sigma):
    sc = tb.default_scenario().replace(process_noise_std=sigma)
    tb.simulate(sc, PositionController(sc.make_model()), trials=10, steps=100,
                generator=torch.Generator().manual_seed(5), record=tmp_path / "r")
    fit = fit_noise(tmp_path / "r", init={"process_noise_std": 0.5})
    assert fit.values["process_noise_std"] == pytest.approx(sigma, rel=0.10)
    assert math.isfinite(fit.stderr["process_noise_std"])


@pytest.mark.slow
def test_fit_noise_with_the_papers_zero_measurement_noise_detects_none(tmp_path):
    # R = 0 in the true system: the joint fit must not claim measurement noise (within 2 SE of 0, or at the
    # EKF's floor where the likelihood is flat), and the process noise beside it stays within 10%.
    sc = tb.default_scenario().replace(process_noise_std=0.3)
    tb.simulate(sc, PositionController(sc.make_model()), trials=10, steps=100,
                generator=torch.Generator().manual_seed(5), record=tmp_path / "r")
    both = ("process_noise_std", "measurement_noise_std")
    fit = fit_noise(tmp_path / "r", params=both, init={"process_noise_std": 0.5, "measurement_noise_std": 0.01})
    r, se = fit.values["measurement_noise_std"], fit.stderr["measurement_noise_std"]
    assert fit.at_floor["measurement_noise_std"] or r < 2 * se
    assert fit.values["process_noise_std"] == pytest.approx(0.3, rel=0.1)
    # started below the floor sqrt(1e-9), the likelihood is flat in sigma_R: the fit stays there, says so, and
    # gives no standard error
    low = fit_noise(tmp_path / "r", params=both, init={"process_noise_std": 0.3, "measurement_noise_std": 1e-6})
    assert low.at_floor == {"process_noise_std": False, "measurement_noise_std": True}
    assert low.values["measurement_noise_std"] <= math.sqrt(1e-9)
    assert math.isnan(low.stderr["measurement_noise_std"]) and math.isfinite(low.stderr["process_noise_std"])
    d = low.to_dict()
    assert d["stderr"]["measurement_noise_std"] is None and d["process_noise_std"] == pytest.approx(0.3, rel=0.1)


# ----- CLI --------------------------------------------------------------------------------------------------
def test_cli_tune_then_run_with_the_gains_then_fit_noise(tmp_path, capsys):
    from torchbamdp.cli import main

    g = tmp_path / "gains.json"
    assert main(["tune", "--steps", "3", "--batch", "8", "--horizon", "4", "--out", str(g), "--no-progress",
                 "--runs-out", str(tmp_path / "tl"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    saved = json.loads(g.read_text())
    assert saved["class"] == "PositionController" and saved["params"] == out["gains"]
    assert read_run(out["log"]).config["tuning"]["steps"] == 3
    assert main(["run", "--planner", "rollout", "--rollout-gains", str(g), "--trials", "2", "--steps", "3",
                 "--no-progress", "--out", str(tmp_path / "runs"), "--json"]) == 0
    run = json.loads(capsys.readouterr().out)
    assert run["config"]["planner"]["kp"] == out["gains"]["kp"]
    assert read_run(run["files"][0]).config["rollout_gains"]["kp"] == out["gains"]["kp"]
    assert main(["run", "--planner", "mcts", "--iterations", "8", "--rollout-gains", str(g), "--trials", "1",
                 "--steps", "2", "--no-progress", "--no-record", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["config"]["planner"]["rollout_policy"]["kd"] == out["gains"]["kd"]
    assert main(["fit-noise", str(tmp_path / "runs"), "--json"]) == 0
    fit = json.loads(capsys.readouterr().out)
    assert set(fit) >= {"process_noise_std", "stderr"} and fit["stderr"]["process_noise_std"] > 0
    assert main(["run", "--planner", "rollout", "--rollout-gains", str(tmp_path / "nope.json"), "--no-record",
                 "--trials", "1", "--steps", "1", "--no-progress"]) == 2
    assert "--rollout-gains: gains file" in capsys.readouterr().err


# ----- notebook ---------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_tune_rollout_gains_notebook_runs_and_shows_its_figures(tmp_path, monkeypatch):
    import nbformat
    from nbclient import NotebookClient

    for k, v in {"NB_TRIALS": "3", "NB_STEPS": "20", "NB_TUNE_STEPS": "4", "NB_BATCH": "16",
                 "NB_OUT": str(tmp_path / "nb")}.items():
        monkeypatch.setenv(k, v)
    monkeypatch.setenv("PYTHONPATH", str(Path(__file__).parents[1]))
    nb = nbformat.read(Path(__file__).parents[1] / "notebooks" / "tune_rollout_gains.ipynb", as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    outs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    text = "".join(o.get("text", "") for o in outs)
    figures = sum("image/png" in o.get("data", {}) for o in outs)
    assert figures == 3, figures
    assert "tuned gains" in text and "paired difference tuned - paper" in text and "fitted" in text
    assert (tmp_path / "nb" / "gains.json").is_file() and (tmp_path / "nb" / "tuning.mcap").is_file()
