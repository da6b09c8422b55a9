import math

import pytest
import torch

import torchbamdp as tb
from torchbamdp.planners import DPWConfig, MCTSDPW, PositionController, check_planner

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
                                         ("time_budget_s", 0.0)])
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
        cfg = DPWConfig.paper_1d(n_iterations=n, depth=1, k_action=4.0, alpha_action=0.5)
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
    cfg = DPWConfig.paper_1d(n_iterations=300, depth=4, k_action=2.0, alpha_action=0.5, k_state=1.5,
                             alpha_state=0.4)
    _, res = _plan(cfg, B=2)
    for row in range(2):
        t = res.info["tree"]
        ex = t.export(row)
        nodes, edges = ex["nodes"], ex["edges"]
        assert len(nodes) == int(t.size[row]) and nodes[0]["visits"] == 300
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
    cfg = DPWConfig.paper_1d(n_iterations=60)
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


@pytest.mark.parametrize("W", [1, 7])
def test_check_planner_on_mcts_and_rollout(W):
    sc = tb.default_scenario("planar-manipulation")
    model = sc.make_model()
    check_planner(MCTSDPW(model, DPWConfig.paper_planar(10, simulations_in_flight=W)), sc.initial_belief(3))
    check_planner(PositionController(model, 8.0), sc.initial_belief(3))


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


def test_mcts_with_the_paper_preset_beats_its_rollout_policy_in_closed_loop():
    # Paired seeds: the same true masses and noise for both controllers. The paper's 1D preset (n = 2000),
    # in the batched mode (100 simulations in flight), 6 trials of 40 steps: the un-damped roll-out controller
    # alone overshoots and keeps oscillating around the goal, which the search avoids.
    sc = tb.default_scenario().replace(process_noise_std=0.1)
    model = sc.make_model()
    kw = dict(trials=6, steps=40, generator=torch.Generator().manual_seed(11), record=False)
    mcts = tb.simulate(sc, MCTSDPW(model, DPWConfig.paper_1d(simulations_in_flight=100)), **kw)
    roll = tb.simulate(sc, PositionController(model, 4.0), **kw)
    diff = mcts.total_reward - roll.total_reward
    se = float(diff.std() / math.sqrt(diff.numel()))
    assert float(diff.mean()) > 2 * se, (mcts.total_reward, roll.total_reward)
