import dataclasses
import math

import pytest
import torch

import torchbamdp as tb
from torchbamdp.models import DoubleIntegrator1D
from torchbamdp.planners import DPWConfig, MCTSDPW, PositionController, check_planner
from torchbamdp.planners.mcts_dpw import numba_available
from dpw_reference import ReferenceDPW
from helpers import make_spring

f64 = torch.float64


def _plan(cfg, B=1, seed=0, scenario=None, **kw):
    sc = scenario or tb.default_scenario()
    model = sc.make_model()
    planner = MCTSDPW(model, cfg)
    res = planner.plan(sc.initial_belief(B), generator=torch.Generator().manual_seed(seed), return_tree=True, **kw)
    return planner, res


@pytest.mark.parametrize("field,value", [("exploration", -1.0), ("alpha_action", 1.5), ("alpha_state", -0.1),
                                         ("depth", 0), ("n_iterations", 0), ("discount", 2.0),
                                         ("root_action", "best"), ("simulations_in_flight", 0),
                                         ("time_budget_s", 0.0), ("action_proposal", "greedy"),
                                         ("rollout_mode", "mean"), ("proposal_std", 0.0), ("descent", "cuda"),
                                         ("rollout_depth", -1), ("wave_growth", 0.0), ("wave_growth", math.inf)])
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"DPWConfig.{field}"):
        DPWConfig(**{field: value})


def test_presets_follow_table_one():
    c = DPWConfig.paper_1d()
    assert (c.exploration, c.k_action, c.alpha_action, c.depth, c.n_iterations, c.rollout_kp) == (300, 8, .2, 20,
                                                                                                   2000, 4.0)
    p = DPWConfig.paper_planar(10)
    assert (p.exploration, p.n_iterations, p.rollout_kp) == (100, 10, 8.0)
    assert c.action_slots == 38 and c.child_slots == 38


def test_one_step_problem_best_action_approaches_zero_force():
    # depth 1: Q(root, a) = R(mean, a) = const - |a|, so the best action is 0 and Q is exact.
    errs = []
    for n in (10, 100, 1000):
        cfg = DPWConfig.paper_1d(n_iterations=n, depth=1, k_action=4.0, alpha_action=0.5,
                                 simulations_in_flight=1 if n < 1000 else 25)  # depth 1: Q exact for any W
        planner, res = _plan(cfg)
        tree = res.info["tree"]
        na = int(tree.n_actions[0, 0])
        acts = tree.actions[0, 0, :na, 0]
        expect_q = planner.model.reward(tb.default_scenario().initial_belief(na).mean, acts.unsqueeze(1))
        torch.testing.assert_close(tree.q[0, 0, :na], expect_q)
        assert res.action[0, 0].abs().item() == pytest.approx(acts.abs().min().item())
        errs.append(res.action[0, 0].abs().item())
    assert errs[2] <= errs[1] <= errs[0] and errs[2] < 15  # ~127 candidates at n = 1000


def _expected_widened(visits: int, k: float, alpha: float, cap: int, first_always: bool = False) -> int:
    a = 0
    for v in range(visits):
        if a < cap and (a <= k * v ** alpha or (first_always and a == 0)):
            a += 1
    return a


def test_widening_counts_and_tree_consistency():
    cfg = DPWConfig.paper_1d(n_iterations=200, depth=3, k_action=2.0, alpha_action=0.5, k_state=1.5,
                             alpha_state=0.4)
    _, res = _plan(cfg, B=2)
    for row in range(2):
        t = res.info["tree"]
        ex = t.export(row)
        nodes, edges = ex["nodes"], ex["edges"]
        assert len(nodes) == int(t.size[row]) and nodes[0]["visits"] == 200
        by_node: dict = {}
        for e in edges:
            by_node.setdefault(e["node"], []).append(e)
        for nd in nodes:
            es = by_node.get(nd["id"], [])
            assert len(es) == _expected_widened(nd["visits"], 2.0, 0.5, cfg.action_slots)
            if nd["depth"] < cfg.depth:
                assert sum(e["visits"] for e in es) == nd["visits"]
        for e in edges:
            assert len(e["children"]) == _expected_widened(e["visits"], 1.5, 0.4, cfg.child_slots, True)
            for c in e["children"]:
                assert nodes[c]["parent"] == e["node"] and nodes[c]["depth"] == nodes[e["node"]]["depth"] + 1
            if nodes[e["node"]]["depth"] + 1 < cfg.depth:
                # every visit of the edge either created a child or passed through one
                assert e["visits"] == len(e["children"]) + sum(nodes[c]["visits"] for c in e["children"])


def test_q_is_the_mean_of_backed_up_returns():
    # depth 2: the return through (root, a) is r_a + gamma * (rollout value on expansion, else child edge Q)
    cfg = DPWConfig.paper_1d(n_iterations=150, depth=2)
    planner, res = _plan(cfg)
    t = res.info["tree"]
    ex = t.export(0)
    nodes = ex["nodes"]
    model = planner.model
    pol = PositionController(model, 4.0)
    g = cfg.discount
    for e in [e for e in ex["edges"] if e["node"] == 0]:
        total = 0.0
        for c in e["children"]:
            m = torch.tensor([nodes[c]["mean"]], dtype=f64)
            rollout = model.reward(m, pol.action(m)).item()  # one roll-out step from depth 1
            total += nodes[c]["reward"] + g * rollout
            for ce in [x for x in ex["edges"] if x["node"] == c]:
                total += ce["visits"] * (nodes[c]["reward"] + g * ce["q"])
        assert e["q"] == pytest.approx(total / e["visits"], rel=1e-10)


def test_rows_independent_of_batch_and_seed_deterministic():
    cfg = DPWConfig.paper_1d(n_iterations=60, depth=6, simulations_in_flight=6)
    sc = tb.default_scenario()
    model = sc.make_model()
    planner = MCTSDPW(model, cfg)
    g = torch.Generator().manual_seed(0)
    s = sc.sample_true_state(30, generator=g, model=model)
    b = sc.initial_belief(30)
    b = tb.Belief(b.mean + torch.cat([torch.zeros(30, 2, dtype=f64), s[:, 2:] - 5], 1) * 0.5, b.cov)
    big = planner.plan(b, generator=torch.Generator().manual_seed(4))
    again = planner.plan(b, generator=torch.Generator().manual_seed(4))
    assert torch.equal(big.action, again.action) and torch.equal(big.value, again.value)
    for j in (0, 13, 29):
        one = planner.plan(b[j], generator=torch.Generator().manual_seed(4), row_ids=torch.tensor([j]))
        torch.testing.assert_close(one.action, big.action[j:j + 1], rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(one.value, big.value[j:j + 1], rtol=1e-9, atol=1e-9)
    other = planner.plan(b, generator=torch.Generator().manual_seed(5))
    assert not torch.equal(other.action, big.action)


@pytest.mark.parametrize("W,extra", [(1, {}), (7, {}), (7, dict(action_proposal="policy_gaussian",
                                                                 rollout_mode="state", descent="torch")),
                                     (7, dict(learn_in_search=False, reward_at="sample")),
                                     (7, dict(root_prior="policy", root_action="prior_unless_better", root_crn=True,
                                              root_search="sequential_halving", root_candidates=4))])
def test_check_planner_on_mcts_and_rollout(W, extra):
    sc = tb.default_scenario("planar-manipulation")
    model = sc.make_model()
    check_planner(MCTSDPW(model, DPWConfig.paper_planar(10, depth=6, simulations_in_flight=W, **extra)),
                  sc.initial_belief(3))
    check_planner(PositionController(model, 8.0), sc.initial_belief(3))


def test_check_planner_on_the_light_dark_model():
    from torchbamdp.experiments import make_planner

    sc = tb.default_scenario("light-dark")
    model = sc.make_model()
    for name in ("mcts", "mpc", "rollout"):
        kw = dict(iterations=20, filter=sc.make_filter(model), reward_at="sample") if name == "mcts" else {}
        check_planner(make_planner(name, model, **kw), sc.initial_belief(3))


@pytest.mark.parametrize("model,B,extra", [("double-integrator", 3, {}),
                                           ("planar-manipulation", 2, {"parametrization": "open_loop"})])
def test_check_planner_on_pathwise_mpc(model, B, extra):
    from torchbamdp.experiments import make_planner

    sc = tb.default_scenario(model)
    m = sc.make_model()
    p = make_planner("pathwise-mpc", m, filter=sc.make_filter(m), horizon=3, futures=2, optimizer_steps=2, **extra)
    res = check_planner(p, sc.initial_belief(B))
    assert bool((res.value >= res.info["objective_first"]).all())


def test_parallel_mode_keeps_the_counts():
    cfg = DPWConfig.paper_1d(n_iterations=200, simulations_in_flight=20)
    _, res = _plan(cfg, B=2)
    t = res.info["tree"]
    assert res.info["root_n"].sum(1).tolist() == [200, 200]
    assert t.size.tolist() == [201, 201]
    assert res.info["iterations"] == 200


def test_time_budget_stops_early():
    cfg = DPWConfig.paper_1d(n_iterations=2000, simulations_in_flight=10, time_budget_s=0.05)
    _, res = _plan(cfg)
    assert 10 <= res.info["iterations"] < 2000


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_runs_on_cuda_like_on_cpu():
    sc = tb.default_scenario()
    model = sc.make_model()
    cfg = DPWConfig.paper_1d(n_iterations=50)
    cpu = MCTSDPW(model, cfg).plan(sc.initial_belief(4), generator=torch.Generator().manual_seed(0))
    gpu = MCTSDPW(model.to("cuda"), cfg).plan(sc.initial_belief(4).to("cuda"),
                                             generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(gpu.action.cpu(), cpu.action, rtol=1e-6, atol=1e-6)


def test_check_planner_on_mpc():
    from torchbamdp.planners import MPC
    for name in ("double-integrator", "planar-manipulation"):
        sc = tb.default_scenario(name)
        check_planner(MPC(sc.make_model()), sc.initial_belief(2))


def test_closed_loop_paired_and_reproducible():
    sc = tb.default_scenario().replace(process_noise_std=1.0)
    model = sc.make_model()
    pol = PositionController(model, 4.0)
    a = tb.simulate(sc, pol, trials=4, steps=15, generator=torch.Generator().manual_seed(3))
    b = tb.simulate(sc, pol, trials=4, steps=15, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a.states, b.states) and torch.equal(a.rewards, b.rewards)
    mcts = MCTSDPW(model, DPWConfig.paper_1d(n_iterations=20, simulations_in_flight=10))
    c = tb.simulate(sc, mcts, trials=4, steps=3, generator=torch.Generator().manual_seed(3))
    assert torch.equal(c.states[:, 0], a.states[:, 0])  # same true parameters for every planner
    one = tb.simulate(sc, pol, trials=1, steps=15, generator=torch.Generator().manual_seed(3),
                      trial_ids=torch.tensor([2]))
    torch.testing.assert_close(one.states[0], a.states[2])
    assert a.total_reward.shape == (4,) and math.isfinite(a.sem_total_reward)


def _mcts_vs_rollout(n, W, trials):
    # the paper's setting (EKF on m), where these margins were measured; with the default EKF on 1/m the
    # n = 200 margin over 4 trials is +412.6 +- 107.3 (measured)
    sc = tb.Scenario().replace(process_noise_std=0.1)
    model = sc.make_model()
    kw = dict(trials=trials, steps=40, seed=11, record=False)  # a fresh generator per run: paired
    mcts = tb.simulate(sc, MCTSDPW(model, DPWConfig.paper_1d(n_iterations=n, simulations_in_flight=W)), **kw)
    roll = tb.simulate(sc, PositionController(model, 4.0), **kw)
    diff = mcts.total_reward - roll.total_reward
    se = float(diff.std() / math.sqrt(diff.numel()))
    assert float(diff.mean()) > 2 * se, (mcts.total_reward, roll.total_reward)


@pytest.mark.slow
def test_mcts_beats_its_rollout_policy_in_closed_loop():
    # Paired seeds: the same true masses and noise for both controllers; 40 steps from p = 10 at sigma = 0.1.
    # The un-damped roll-out controller alone overshoots and keeps oscillating around the goal, which the
    # search avoids. Small search (n = 200, 20 in flight): measured +599.7 +- 217.1 over 4 trials.
    _mcts_vs_rollout(200, 20, 4)


@pytest.mark.slow
def test_mcts_with_the_paper_preset_beats_its_rollout_policy_in_closed_loop():
    # The paper's 1D preset (n = 2000) with 100 in flight: measured +1681.8 +- 297.5 over 6 trials.
    _mcts_vs_rollout(2000, 100, 6)


# ------------------------------------------------------------------------------------------------------------
# exactness (W = 1 is MCTS.jl), the two descent kernels, the in-flight rule, diverged children, settings
# ------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name,cfg", [
    ("double-integrator", DPWConfig.paper_1d(n_iterations=100, depth=5)),
    ("planar-manipulation", DPWConfig.paper_planar(50, depth=4)),
])
def test_w1_builds_the_tree_of_a_line_by_line_port_of_mcts_jl(name, cfg):
    sc = tb.default_scenario(name)
    planner = MCTSDPW(sc.make_model(), cfg)
    b = sc.initial_belief(1)
    act, q, ns, qs, size = ReferenceDPW(planner, torch.Generator().manual_seed(3)).plan(b)
    res = planner.plan(b, generator=torch.Generator().manual_seed(3))
    na = len(ns)
    assert res.info["tree_size"].tolist() == [size]
    assert res.info["root_n"][0, :na].tolist() == ns
    torch.testing.assert_close(res.info["root_q"][0, :na], torch.tensor(qs, dtype=f64), rtol=1e-12, atol=1e-9)
    assert torch.equal(res.action[0], act) and res.value.item() == pytest.approx(q, rel=1e-12)


@pytest.mark.skipif(not numba_available(), reason="numba not installed")
@pytest.mark.parametrize("name,cfg", [
    ("double-integrator", DPWConfig.paper_1d(n_iterations=80, depth=3)),
    ("double-integrator", DPWConfig.paper_1d(n_iterations=240, depth=6, simulations_in_flight=12)),
    ("planar-manipulation", DPWConfig.paper_planar(100, depth=4, simulations_in_flight=5)),
    ("diverging", DPWConfig.paper_1d(n_iterations=120, depth=5, simulations_in_flight=10)),
    ("double-integrator", DPWConfig.paper_1d(n_iterations=150, depth=4, simulations_in_flight=12, root_crn=True,
                                             action_proposal="policy_gaussian", root_search="sequential_halving",
                                             root_candidates=6, root_action="prior_unless_better")),
    ("double-integrator", DPWConfig.paper_1d(n_iterations=150, depth=4, simulations_in_flight=8, exploration=1.0,
                                             q_normalization="min_max")),
])
def test_numba_descents_give_bit_identical_plans_to_the_torch_reference(name, cfg):
    # The numba kernels (descents, with the child-choice draws made inside, the expansion's gathers and writes,
    # and the backup's gathers and scatters) against the torch reference: the same plans and the same whole
    # trees, bit for bit ("diverging": the model of the diverged-children test, so terminal children too).
    sc = tb.default_scenario("double-integrator" if name == "diverging" else name)
    model = _DivergesForPositiveForce() if name == "diverging" else sc.make_model()
    out, trees = {}, {}
    for d in ("torch", "numba"):
        pl = MCTSDPW(model, cfg.replace(descent=d))
        out[d] = pl.plan(sc.initial_belief(3), generator=torch.Generator().manual_seed(5))
        trees[d] = pl.plan(sc.initial_belief(3), generator=torch.Generator().manual_seed(6),
                           return_tree=True).info["tree"]
    if name == "diverging":
        assert bool(trees["numba"].terminal.any())
    for f in dataclasses.fields(trees["torch"]):
        x, y = getattr(trees["torch"], f.name), getattr(trees["numba"], f.name)
        assert torch.equal(x.nan_to_num(), y.nan_to_num()), f.name
    a, b = out["torch"], out["numba"]
    assert torch.equal(a.action, b.action) and torch.equal(a.value, b.value)
    assert torch.equal(a.info["root_n"], b.info["root_n"]) and torch.equal(a.info["tree_size"], b.info["tree_size"])
    assert torch.equal(a.info["root_q"].nan_to_num(), b.info["root_q"].nan_to_num())
    assert torch.equal(a.info["root_unreturned"], b.info["root_unreturned"])


def _child_bound_violations(ex: dict, cfg: DPWConfig) -> int:
    """Edges with more children than one-at-a-time DPW allows after N visits: k_s (N - 1)^alpha_s + 1."""
    bad = 0
    for e in ex["edges"]:
        n = e["visits"]
        allowed = 0 if n == 0 else math.floor(cfg.k_state * (n - 1) ** cfg.alpha_state) + 1
        bad += len(e["children"]) > allowed
    return bad


@pytest.mark.parametrize("W,n", [(1, 80), (10, 400), (100, 1500)])
def test_no_edge_gets_more_children_than_sequential_dpw_allows(W, n):
    # k_s = 2: the bound binds early, so an in-flight rule that forced children would show at once.
    cfg = DPWConfig.paper_1d(n_iterations=n, depth=4, k_state=2.0, alpha_state=0.3, simulations_in_flight=W)
    _, res = _plan(cfg, B=2)
    for row in range(2):
        ex = res.info["tree"].export(row)
        assert _child_bound_violations(ex, cfg) == 0
        assert sum(len(e["children"]) for e in ex["edges"]) == int(res.info["tree_size"][row]) - 1
    assert res.info["root_n"].sum(1).tolist() == (n - res.info["void_simulations"]).tolist()


def test_in_flight_descents_to_actions_without_a_return_are_bounded():
    # 1D preset at the initial belief, W = 100 (the default n // 20 at n = 2000 before the cap of 20), n = 1000. Before the in-flight
    # rule one freshly unlocked root action took up to 38 of a wave's 100 descents (Q = 0 while in flight, with
    # all-negative returns). With the parent-value prior such an action looks average: measured 14 at most.
    cfg = DPWConfig.paper_1d(n_iterations=1000, depth=6, simulations_in_flight=100)
    _, res = _plan(cfg, B=2)
    ru = res.info["root_unreturned"]  # (B, waves, Ka)
    assert ru.shape[1] == 10
    assert float(ru[:, 1:].amax()) <= 20  # per action and wave, once the root has returns
    share = ru[:, 1:].sum((1, 2)) / (1000 - 100)
    assert float(share.max()) < 0.15
    one = _plan(cfg.replace(simulations_in_flight=1, n_iterations=100, depth=3), B=1)[1].info["root_unreturned"]
    assert float(one.amax()) == 1.0  # W = 1: an action's only descent without a return is its first


def test_reused_working_tree_gives_the_plans_of_fresh_storage():
    # the planner keeps its working tree between calls of the same shapes and resets it in place
    sc = tb.default_scenario()
    model = sc.make_model()
    cfg = DPWConfig.paper_1d(n_iterations=120, depth=4, simulations_in_flight=6)
    planner = MCTSDPW(model, cfg)
    runs = [(2, 1), (2, 2), (3, 1), (2, 1)]  # B, seed: same shapes twice, other shapes, then back
    got = [planner.plan(sc.initial_belief(B), generator=torch.Generator().manual_seed(k)) for B, k in runs]
    assert "_tree_cache" in planner.__dict__
    for (B, k), res in zip(runs, got):
        ref = MCTSDPW(model, cfg).plan(sc.initial_belief(B), generator=torch.Generator().manual_seed(k))
        assert torch.equal(res.action, ref.action) and torch.equal(res.value, ref.value)
        assert torch.equal(res.info["root_n"], ref.info["root_n"])
        assert torch.equal(res.info["tree_size"], ref.info["tree_size"])
        assert torch.equal(res.info["root_q"].nan_to_num(), ref.info["root_q"].nan_to_num())
    # a returned tree is a value: the next call does not write into it
    res = planner.plan(sc.initial_belief(2), generator=torch.Generator().manual_seed(1), return_tree=True)
    before = res.info["tree"].q.clone()
    planner.plan(sc.initial_belief(2), generator=torch.Generator().manual_seed(9))
    assert torch.equal(res.info["tree"].q.nan_to_num(), before.nan_to_num())
    planner.release()
    assert "_tree_cache" not in planner.__dict__


def test_default_in_flight_is_n_over_20_capped_at_20():
    from torchbamdp.experiments import default_in_flight, make_planner
    assert [default_in_flight(n) for n in (1, 10, 20, 100, 399, 400, 1000, 2000)] == [1, 1, 1, 5, 19, 20, 20, 20]
    model = tb.Scenario().make_model()
    p = make_planner("mcts", model)  # the 1D preset, n = 2000
    assert p.config.simulations_in_flight == 20 and p.config.wave_growth is None
    assert make_planner("mcts", model, in_flight=1).config.simulations_in_flight == 1
    assert make_planner("mcts", model, iterations=100).config.simulations_in_flight == 5


def _schedule(n: int, W: int, g: float | None) -> list[int]:
    """The wave sizes DPWConfig.wave_growth documents: max(1, floor(g k)) after k simulations, at most W."""
    it, out = 0, []
    while it < n:
        w = min(W, n - it) if g is None else min(W, n - it, max(1, math.floor(g * it)))
        out.append(w)
        it += w
    return out


def test_growing_waves_follow_their_schedule_and_start_one_at_a_time():
    cfg = DPWConfig.paper_1d(n_iterations=300, depth=5, simulations_in_flight=40, wave_growth=0.2)
    sizes = _schedule(300, 40, 0.2)
    assert sizes[:5] == [1] * 5 and max(sizes) == 40 and sum(sizes) == 300
    _, res = _plan(cfg, B=2)
    ru = res.info["root_unreturned"]  # (B, waves, Ka): one entry per wave
    assert ru.shape[1] == len(sizes)
    assert ru.sum(2).le(torch.tensor(sizes, dtype=f64)).all()  # never more unreturned descents than the wave
    for row in range(2):
        assert _child_bound_violations(res.info["tree"].export(row), cfg) == 0
    # the first 1/g = 5 simulations run one at a time: a 5-simulation search equals exact W = 1
    few = dict(n_iterations=5, depth=4)
    a = _plan(DPWConfig.paper_1d(**few, simulations_in_flight=40, wave_growth=0.2), B=2)[1]
    b = _plan(DPWConfig.paper_1d(**few), B=2)[1]
    assert torch.equal(a.info["root_n"], b.info["root_n"]) and torch.equal(a.action, b.action)
    assert torch.equal(a.info["root_q"].nan_to_num(), b.info["root_q"].nan_to_num())
    assert torch.equal(a.info["tree_size"], b.info["tree_size"])


def test_growing_waves_keep_rows_independent_of_the_batch():
    cfg = DPWConfig.paper_1d(n_iterations=200, depth=4, simulations_in_flight=30, wave_growth=0.3)
    _, big = _plan(cfg, B=3, seed=4)
    _, one = _plan(cfg, B=1, seed=4)
    assert torch.equal(big.action[:1], one.action) and torch.equal(big.info["root_n"][:1], one.info["root_n"])


class _DivergesForPositiveForce(DoubleIntegrator1D):
    """The 1D model whose dynamics return NaN for u > 0: every EKF update after a > 0 diverges."""

    def dynamics(self, s, u):
        out = super().dynamics(s, u)
        return out + torch.where(u[:, :1] > 0, math.nan, 0.0)


def test_diverged_children_are_pessimistic_so_the_planner_avoids_them():
    sc = tb.default_scenario()
    model = _DivergesForPositiveForce()
    cfg = DPWConfig.paper_1d(n_iterations=200, depth=6, simulations_in_flight=10)
    res = MCTSDPW(model, cfg).plan(sc.initial_belief(2), generator=torch.Generator().manual_seed(0),
                                   return_tree=True)
    assert (res.action[:, 0] <= 0).all()
    acts, q = res.info["root_actions"][:, :, 0], res.info["root_q"]
    for row in range(2):
        pos, neg = q[row][acts[row] > 0], q[row][acts[row] <= 0]
        pos, neg = pos[~pos.isnan()], neg[~neg.isnan()]
        assert pos.numel() > 0 and float(pos.max()) < float(neg.min())
        t = res.info["tree"]
        term = t.terminal[row, : int(t.size[row])]
        assert term.any()
        # the pessimistic value: the worst reward under u_max at the parent's mean (-10 |p| - 3 |v| - 300) for
        # every step of the horizon left, never 0
        ex = t.export(row)
        for nd in ex["nodes"]:
            if nd["terminal"]:
                par = ex["nodes"][nd["parent"]]
                v, p = par["mean"][0], par["mean"][1]
                left = cfg.depth - nd["depth"]
                geo = sum(cfg.discount ** k for k in range(left))
                assert nd["terminal_value"] == pytest.approx((-3 * abs(v) - 10 * abs(p) - 300.0) * geo, rel=1e-12)


def test_most_visited_root_action():
    cfg = DPWConfig.paper_1d(n_iterations=200, depth=4, root_action="most_visited", simulations_in_flight=10)
    _, res = _plan(cfg, B=3)
    n, acts = res.info["root_n"], res.info["root_actions"]
    best = n.argmax(1)
    assert torch.equal(res.action, acts[torch.arange(3), best])
    assert torch.equal(res.value, res.info["root_q"][torch.arange(3), best])
    _, mq = _plan(cfg.replace(root_action="max_q"), B=3)
    assert torch.equal(mq.info["root_n"], n)  # the rule only changes the decision, not the search


def _deterministic_spring():
    model = make_spring(process_noise_std=0.0, measurement_noise_std=0.0, param_drift_std=0.0)
    b = tb.Belief(torch.tensor([[1.0, 0.0, 4.0]], dtype=f64), torch.zeros(1, 3, 3, dtype=f64))
    return model, b


def _by_hand(model, mean, a, k, gamma, kp=4.0, mode="belief"):
    """r(b0, a) + gamma * (k-step roll-out of u = clip(-kp q)) on the noise-free spring."""
    s = mean.clone()
    q = float(model.reward(s, a))
    s = model.dynamics(s, a)
    disc = gamma
    for _ in range(k):
        u = torch.clamp(-kp * s[:, :1], -10.0, 10.0)
        q += disc * float(model.reward(s, u))
        s = model.dynamics(s, u)
        disc *= gamma
    return q


@pytest.mark.parametrize("depth,rollout_depth,mode", [(1, None, "belief"), (1, 3, "belief"), (3, 5, "belief"),
                                                      (3, None, "state"), (1, 4, "state")])
def test_rollout_depth_is_a_fixed_roll_out_length(depth, rollout_depth, mode):
    # Noise-free spring with a known parameter and an exact initial state: each root edge's first return is
    # r + gamma * V with V the roll-out of exactly rollout_depth steps (None: depth - 1, the depth left).
    model, b = _deterministic_spring()
    cfg = DPWConfig(n_iterations=8, depth=depth, exploration=1.0, k_action=8.0, alpha_action=0.0,
                    rollout_depth=rollout_depth, rollout_mode=mode)
    res = MCTSDPW(model, cfg).plan(b, generator=torch.Generator().manual_seed(0), return_tree=True)
    k = depth - 1 if rollout_depth is None else rollout_depth
    for slot in range(8):  # alpha_action = 0: 8 actions, each visited once
        a = res.info["root_actions"][:, slot]
        assert int(res.info["root_n"][0, slot]) == 1
        expect = _by_hand(model, b.mean, a, k, cfg.discount)
        # (the G sampler's 1e-12 jitter on the zero covariance moves the samples by ~1e-6)
        assert float(res.info["root_q"][0, slot]) == pytest.approx(expect, rel=1e-5, abs=1e-5)


def test_action_proposals_put_the_policy_action_first():
    sc = tb.default_scenario()
    model = sc.make_model()
    pol = PositionController(model, 4.0)
    b = sc.initial_belief(2)
    first = pol.action(b.mean)
    for prop in ("policy_first", "policy_gaussian"):
        cfg = DPWConfig.paper_1d(n_iterations=300, depth=3, action_proposal=prop, proposal_std=0.05,
                                 simulations_in_flight=30)
        res = MCTSDPW(model, cfg).plan(b, generator=torch.Generator().manual_seed(0), return_tree=True)
        t = res.info["tree"]
        assert torch.equal(t.actions[:, 0, 0], first)
        for row in range(2):  # every node's first candidate is the policy's action at its own mean
            nm = t.mean[row, : int(t.size[row])]
            torch.testing.assert_close(t.actions[row, : int(t.size[row]), 0], pol.action(nm))
        rest = t.actions[:, :, 1:, 0].reshape(-1)
        if prop == "policy_gaussian":  # around the policy action (-40 at the root), std 0.05 * 300 = 15
            r0 = t.actions[:, 0, 1:, 0].reshape(-1)
            assert abs(float(r0.mean()) + 40.0) < 3 * 15.0 / math.sqrt(r0.numel()) + 1e-9
            assert 8.0 < float(r0.std()) < 22.0
        else:
            assert float(rest.abs().max()) > 200.0  # uniform over [-300, 300]


def test_gains_that_require_grad_plan_like_plain_ones():
    # Tunable roll-out gains (nn.Parameter-like tensors) must not change the search or build a graph through it.
    sc = tb.default_scenario()
    model = sc.make_model()
    cfg = DPWConfig.paper_1d(n_iterations=100, depth=4, simulations_in_flight=10)
    plain = MCTSDPW(model, cfg).plan(sc.initial_belief(2), generator=torch.Generator().manual_seed(0))
    pol = PositionController(model, torch.tensor([4.0], dtype=f64, requires_grad=True))
    tuned = MCTSDPW(model, cfg, rollout_policy=pol).plan(sc.initial_belief(2), generator=torch.Generator().manual_seed(0))
    assert torch.equal(plain.action, tuned.action) and torch.equal(plain.value, tuned.value)
    assert not tuned.value.requires_grad


def _fused_vs_eager_returns(scenario: str, R: int, monkeypatch, *, compiled: bool):
    """Roll-out returns (eager, fused) from the same beliefs and RowRNG: the fused step of
    torchbamdp.planners._compiled_rollout, run uncompiled (fast) or through torch.compile (slow: a cold compile)."""
    from torchbamdp.planners import _compiled_rollout as cr
    from torchbamdp.random import RowRNG
    sc = tb.default_scenario(scenario)
    model = sc.make_model()
    cfg = DPWConfig.paper_planar() if model.u_dim > 1 else DPWConfig.paper_1d()
    pl = MCTSDPW(model, cfg)
    b = sc.initial_belief(R)
    rng = RowRNG.from_generator(torch.Generator().manual_seed(0), R)
    steps = torch.arange(R) % 21  # varied roll-out lengths, some 0
    monkeypatch.setenv("TORCHBAMDP_COMPILE", "0")
    assert pl._compiled_rollout() is None  # the default is eager
    eager = pl._rollout(b.mean, b.cov, steps, rng, 3)
    monkeypatch.setenv("TORCHBAMDP_COMPILE", "1")
    comp = pl._compiled_rollout()
    assert isinstance(comp, cr.CompiledRollout)
    assert comp.belief_rollout == (model.s_dim <= cr.BELIEF_ROLLOUT_MAX_STATE)  # planar's default: eager
    pl.__dict__["_compiled"] = cr.CompiledRollout(pl, compile=compiled, belief_rollout=True)
    fused = pl._rollout(b.mean, b.cov, steps, rng, 3)
    return eager, fused


def _assert_returns_match(eager, fused, scenario, *, planar_rtol=1e-10):
    if scenario == "double-integrator":
        torch.testing.assert_close(fused, eager, rtol=0, atol=1e-10)
        return
    # planar: a few rows' belief roll-outs blow up (|return| up to ~1e19, the eager ones too), where any rounding
    # difference changes the value; every other row agrees to planar_rtol relative
    sane = eager.abs() < 1e6
    assert int(sane.sum()) >= 0.9 * eager.numel()
    torch.testing.assert_close(fused[sane], eager[sane], rtol=planar_rtol, atol=1e-10)


@pytest.mark.parametrize("scenario", ["double-integrator", "planar-manipulation"])
def test_fused_rollout_step_equals_eager(scenario, monkeypatch):
    # The fused, side-effect-free step (draws passed in, jacfwd Jacobians, no data-dependent branch), run
    # uncompiled: the same returns as the eager roll-out (fast; no compile).
    eager, fused = _fused_vs_eager_returns(scenario, 200, monkeypatch, compiled=False)
    # planar to 1e-7 relative (measured 3e-9 on 8 of 196 rows): the rows that needed an eager fallback are redone
    # eagerly as a smaller batch, and the planar eager EKF rounds differently at another batch size
    _assert_returns_match(eager, fused, scenario, planar_rtol=1e-7)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["double-integrator", "planar-manipulation"])
def test_compiled_rollout_equals_eager(scenario, monkeypatch):
    # torch.compile of the fused step (cold compile 30-95 s in 1D, 1.5-5 min planar: slow): returns equal the
    # eager ones, 1D to 1e-10. Planar to 1e-7 relative only: inductor's fused kernels round differently, and
    # the planar EKF update with R ~ 0 (S's condition ~1e9) amplifies it.
    pytest.importorskip("torch._inductor")
    eager, fused = _fused_vs_eager_returns(scenario, 200, monkeypatch, compiled=True)
    _assert_returns_match(eager, fused, scenario, planar_rtol=1e-7)


def test_compiled_rollout_falls_back_to_eager_when_compiling_fails(monkeypatch):
    # No working compiler: TORCHBAMDP_COMPILE=1 warns once and plans exactly as eager (no compile is run here).
    from torchbamdp.planners import _compiled_rollout as cr

    def broken(self, *a, **k):
        raise RuntimeError("no C++ compiler")

    sc = tb.default_scenario()
    model = sc.make_model()
    cfg = DPWConfig.paper_1d(n_iterations=60, depth=4, simulations_in_flight=10)
    b = sc.initial_belief(3)
    monkeypatch.setenv("TORCHBAMDP_COMPILE", "0")
    eager = MCTSDPW(model, cfg).plan(b, generator=torch.Generator().manual_seed(0))
    monkeypatch.setenv("TORCHBAMDP_COMPILE", "1")
    monkeypatch.setattr(cr.CompiledRollout, "rollout", broken)
    monkeypatch.setattr(cr.CompiledRollout, "expand", broken)
    pl = MCTSDPW(model, cfg)
    with pytest.warns(RuntimeWarning, match="compiled roll-out failed"):
        res = pl.plan(b, generator=torch.Generator().manual_seed(0))
    assert pl._compiled_rollout() is None
    assert torch.equal(res.action, eager.action) and torch.equal(res.value, eager.value)
