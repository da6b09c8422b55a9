"""PathwiseMPC: known optima, common random numbers, row independence, the best-iterate guard, config errors."""

import json

import pytest
import torch

import torchbamdp as tb
from torchbamdp import Belief
from torchbamdp.cli import main
from torchbamdp.experiments import make_planner
from torchbamdp.models import LinearGaussianModel
from torchbamdp.planners import MPC, MPCConfig, PathwiseMPC, PathwiseMPCConfig, PositionController
from torchbamdp.planners.options import planner_changes

f64 = torch.float64
SMALL = dict(horizon=4, futures=3, optimizer_steps=3)


def _scalar_model():
    """x' = x + b u with b the (known) parameter, o = x; L2 reward -x^2 - 0.1 u^2; no noise."""
    return LinearGaussianModel(torch.ones(1, 1, dtype=f64), lambda p: p.view(-1, 1, 1), torch.ones(1, 1, dtype=f64),
                               state_names=("x",), param_names=("b",), action_names=("u",), observation_names=("x",),
                               u_max=10.0, state_reward_weights=-1.0, action_reward_weights=-0.1, reward="l2",
                               process_noise_std=0.0, measurement_noise_std=0.0, param_drift_std=0.0)


@pytest.mark.parametrize("parametrization", ["open_loop", "offsets"])
def test_two_step_problem_reaches_the_analytic_optimum(parametrization):
    # J = -0.1 u0^2 + g (-(x0 + b u0)^2 - 0.1 u1^2) at a known belief (zero variance, no noise):
    # u0* = -g b x0 / (0.1 + g b^2), u1* = 0
    model = _scalar_model()
    x0, b, g = 2.0, 0.5, 0.9
    belief = Belief(torch.tensor([[x0, b]], dtype=f64), torch.zeros(1, 2, 2, dtype=f64))
    cfg = PathwiseMPCConfig(horizon=2, futures=1, optimizer_steps=80, lr=0.02, discount=g, smooth=False,
                            parametrization=parametrization, warm_start=False)
    res = PathwiseMPC(model, cfg, policy=PositionController(model, 0.1)).plan(
        belief, generator=torch.Generator().manual_seed(0))
    u_star = -g * b * x0 / (0.1 + g * b * b)
    j_star = -x0 ** 2 - 0.1 * u_star ** 2 - g * (x0 + b * u_star) ** 2  # R(mean_0, u_0) includes -x0^2
    assert res.action.item() == pytest.approx(u_star, abs=0.02)
    assert res.value.item() == pytest.approx(j_star, abs=1e-3)
    assert res.info["objective_first"].item() < j_star - 0.5  # the start (u = 0 or the policy) was far off


@pytest.mark.slow
def test_agrees_with_ce_mpc_when_nothing_is_uncertain():
    # zero parameter variance and no noise: the expected return is the CE problem's (L2: a QP). The MPC's
    # objective covers x_1..x_H and u_0..u_{H-1} undiscounted; G's return over H + 1 steps covers x_0..x_H and
    # u_0..u_H (x_0 fixed, u_H optimal at 0), so both have the same optimal first action.
    sc = tb.default_scenario().replace(reward="l2", process_noise_std=0.0, measurement_noise_std=0.0)
    model = sc.make_model()
    mean = torch.tensor([[20.0, 5.0, float(sc.initial_belief(1).mean[0, 2])]], dtype=f64)
    belief = Belief(mean, torch.zeros(1, 3, 3, dtype=f64))
    H = 4
    ce = MPC(model, MPCConfig(horizon=H, tie_breaker=0.0)).plan(belief)
    cfg = PathwiseMPCConfig(horizon=H + 1, futures=1, optimizer_steps=100, lr=0.003, discount=1.0, smooth=False,
                            parametrization="open_loop", warm_start=False)
    res = PathwiseMPC(model, cfg, filter=sc.make_filter(model)).plan(belief, generator=torch.Generator().manual_seed(0))
    assert 1.0 < abs(ce.action.item()) < 0.5 * model.u_max.item()  # neither zero nor at the bound
    assert res.action.item() == pytest.approx(ce.action.item(), rel=0.01)


def _sc1d():
    sc = tb.default_scenario().replace(process_noise_std=1.0)
    m = sc.make_model()
    return sc, m, sc.make_filter(m)


def test_same_seed_same_plan_and_rows_independent_of_the_batch():
    sc, m, flt = _sc1d()
    belief = sc.initial_belief(3)
    belief = Belief(belief.mean + torch.tensor([[0.0, 0, 0], [3.0, -1, 0], [-2.0, 1, 0]], dtype=f64), belief.cov)
    ids = torch.tensor([7, 9, 11])
    batch = PathwiseMPC(m, PathwiseMPCConfig(**SMALL), filter=flt)
    alone = PathwiseMPC(m, PathwiseMPCConfig(**SMALL), filter=flt)
    for call in range(2):  # the second call is warm-started from the first: still row by row
        gen = lambda: torch.Generator().manual_seed(5 + call)  # noqa: E731
        res = batch.plan(belief, generator=gen(), row_ids=ids)
        one = alone.plan(belief[1:2], generator=gen(), row_ids=ids[1:2])
        assert bool(res.info["warm_started"].all()) == (call == 1)
        torch.testing.assert_close(one.action, res.action[1:2], rtol=0, atol=1e-9)
        torch.testing.assert_close(one.value, res.value[1:2], rtol=1e-12, atol=1e-9)
    fresh = PathwiseMPC(m, PathwiseMPCConfig(**SMALL), filter=flt)
    a = fresh.plan(belief, generator=torch.Generator().manual_seed(5), row_ids=ids)
    fresh.reset()
    b = fresh.plan(belief, generator=torch.Generator().manual_seed(5), row_ids=ids)
    other = fresh.plan(belief, generator=torch.Generator().manual_seed(6), row_ids=ids)  # warm, other futures
    assert torch.equal(a.action, b.action) and torch.equal(a.value, b.value)
    assert not torch.equal(a.info["objective_first"], other.info["objective_first"])
    # a fixed config seed: the same futures whatever the generator
    fixed = PathwiseMPC(m, PathwiseMPCConfig(**SMALL, seed=3, warm_start=False), filter=flt)
    r1 = fixed.plan(belief, generator=torch.Generator().manual_seed(1))
    r2 = fixed.plan(belief, generator=torch.Generator().manual_seed(2))
    assert torch.equal(r1.action, r2.action)


def test_returned_plan_never_scores_below_the_warm_start_on_the_calls_draws():
    sc, m, flt = _sc1d()
    belief = sc.initial_belief(4)
    # a step size far too large: Adam overshoots, so the last iterate is often worse than the start
    planner = PathwiseMPC(m, PathwiseMPCConfig(horizon=4, futures=3, optimizer_steps=4, lr=1.5), filter=flt)
    first = planner.plan(belief, generator=torch.Generator().manual_seed(0))
    res = planner.plan(belief, generator=torch.Generator().manual_seed(1))
    assert bool(res.info["warm_started"].all())
    rng = planner.futures_rng(4, generator=torch.Generator().manual_seed(1))
    shifted = torch.cat([first.info["plan"][:, 1:], torch.zeros_like(first.info["plan"][:, :1])], 1)
    j_warm = planner.returns(belief, shifted, rng)
    torch.testing.assert_close(res.info["objective_first"], j_warm, rtol=1e-12, atol=1e-9)  # the start, scored
    torch.testing.assert_close(planner.returns(belief, res.info["plan"], rng), res.value, rtol=1e-12, atol=1e-9)
    assert bool((res.value >= j_warm).all())
    assert bool((res.info["objective_last"] < j_warm).any())  # the guard mattered for some row
    kept = res.info["best_iteration"] == 0
    assert bool(kept.any())  # ... and kept the warm start there: the executed action is its first one
    pol = PositionController(m, 4.0)
    u_warm = torch.maximum(torch.minimum(pol.action(belief.mean) + shifted[:, 0], m.u_max), -m.u_max)
    torch.testing.assert_close(res.action[kept], u_warm[kept], rtol=0, atol=1e-12)


@pytest.mark.parametrize("field,value", [("horizon", 0), ("futures", 0), ("optimizer_steps", -1), ("lr", 0.0),
                                         ("lr", float("nan")), ("discount", 1.5), ("parametrization", "both"),
                                         ("smooth", 1), ("warm_start", "yes"), ("mode", "tree"), ("seed", -1),
                                         ("horizon", 2.0)])
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=rf"^{field}: expected"):
        PathwiseMPCConfig(**{field: value})


def test_registered_by_name_and_options_and_the_cli():
    sc, m, flt = _sc1d()
    p = make_planner("pathwise-mpc", m, filter=flt, optimizer_steps=2, parametrization="open_loop")
    assert isinstance(p, PathwiseMPC) and p.config.optimizer_steps == 2 and p.config.parametrization == "open_loop"
    assert planner_changes("pathwise-mpc", {"futures": "4", "smooth": "false", "seed": "none"}) == \
        {"futures": 4, "smooth": False, "seed": None}
    with pytest.raises(ValueError, match="^futures: expected an integer >= 1"):
        planner_changes("pathwise-mpc", {"futures": "0"})
    with pytest.raises(ValueError, match="not a PathwiseMPCConfig field"):
        planner_changes("pathwise-mpc", {"depth": "3"})
    from torchbamdp.executors import PlannerSpec

    spec = PlannerSpec("pathwise", "pathwise-mpc", options={"horizon": 3, "futures": 2}).make(sc)
    assert isinstance(spec, PathwiseMPC) and (spec.config.horizon, spec.config.futures) == (3, 2)
    assert spec.mdp.filter.config_dict() == flt.config_dict()
    with pytest.raises(ValueError, match="row_ids: expected distinct ids"):
        p.plan(sc.initial_belief(2), row_ids=torch.tensor([1, 1]))


def test_cli_run_logs_its_config(capsys, tmp_path):
    from torchbamdp.recording import read_run

    assert main(["run", "--planner", "pathwise-mpc", "--planner-option", "horizon=3", "--planner-option", "futures=2",
                 "--planner-option", "optimizer_steps=1", "--trials", "2", "--steps", "2", "--json", "--out",
                 str(tmp_path), "--no-progress"]) == 0
    out = json.loads(capsys.readouterr().out)
    log = read_run(out["files"][0])
    cfg = log.config["planner"]
    assert cfg == out["config"]["planner"]
    assert cfg["class"] == "PathwiseMPC" and cfg["horizon"] == 3 and cfg["futures"] == 2
    assert cfg["policy"]["class"] == "PositionController" and cfg["filter"] == log.config["filter"]


def test_simulate_resets_the_warm_starts_so_runs_repeat():
    sc, m, flt = _sc1d()
    p = PathwiseMPC(m, PathwiseMPCConfig(horizon=3, futures=2, optimizer_steps=1), filter=flt)
    a = tb.simulate(sc, p, trials=2, steps=2, seed=4, record=False)
    b = tb.simulate(sc, p, trials=2, steps=2, seed=4, record=False)
    assert torch.equal(a.total_reward, b.total_reward)
    assert [bool(i["warm_started"].all()) for i in b.planner_info] == [False, True]


@pytest.mark.parametrize("argv,needle", [
    (["run", "--planner", "pathwise-mpc", "--planner-option", "futures=0"], "futures: expected an integer >= 1"),
    (["run", "--planner", "pathwise-mpc", "--planner-option", "parametrization=both"], "parametrization: expected"),
    (["sweep", "1d-process-noise", "--planners", "pathwise"], "planner 'pathwise' not in"),
])
def test_bad_cli_input_exits_2_naming_the_option(argv, needle, capsys):
    code = main(argv + ["--no-record"])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("torchbamdp: error: ") and needle in lines[0], lines


def test_the_information_ablation_plans_with_futures_that_never_learn():
    sc = tb.default_scenario()
    model = sc.make_model()
    b = sc.initial_belief(2)
    out = {}
    for learn in (True, False):
        pl = PathwiseMPC(model, PathwiseMPCConfig(horizon=4, futures=4, optimizer_steps=2, learn_params=learn, seed=0))
        assert pl.mdp.learn_params is learn
        out[learn] = pl.plan(b)
        # one step of the planner's G under a force: the parameters' variance shrinks only when it learns
        m1, c1, _ = pl.mdp._generate(b.mean, b.cov, torch.full((2, 1), 50.0, dtype=b.dtype), tb.RowRNG.from_generator(torch.Generator().manual_seed(0), 2), (1,))
        shrinks = bool((c1[:, -1, -1] < b.cov[:, -1, -1] - 1e-12).all())
        assert shrinks is learn
    assert not torch.equal(out[True].value, out[False].value)
    with pytest.raises(ValueError, match="learn_params"):
        PathwiseMPCConfig(learn_params=False, mode="closed_loop")
