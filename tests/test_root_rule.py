"""The root's prior and its keep-the-prior decision rule (``DPWConfig.root_prior``, ``root_action=
"prior_unless_better"``): known answers, the return statistics against the tree, and the prior's action."""

import math

import pytest
import torch

import torchbamdp as tb
from torchbamdp.planners import MPC, DPWConfig, MCTSDPW, PositionController, check_planner
from torchbamdp.planners.mcts_dpw import numba_available

f64 = torch.float64


def _setup(B=3):
    sc = tb.default_scenario()
    return sc, sc.make_model(), sc.initial_belief(B)


def test_keep_the_prior_rule_on_known_statistics():
    _, model, _ = _setup()
    pl = MCTSDPW(model, DPWConfig(n_iterations=10, root_prior="policy", root_action="prior_unless_better",
                                  root_alpha=0.05))
    # Bonferroni z = Phi^-1(1 - 0.05 / k) for k candidates: 1.96 in rows 0, 1 (k = 2), 1.645 in row 2 (k = 1).
    # row 0: slot 2 beats the prior by 10 with se sqrt(4/4 + 4/4) = 1.41 -> chosen (lcb 0 - 2.77 > -10);
    # row 1: slot 1 is better by 1 only (lcb -11.77 below the prior) -> the prior; row 2: slot 1 has one return
    # (no variance of its own: not a candidate) -> the prior, though its Q is larger; slot 2 is worse.
    q = torch.tensor([[-10.0, -12.0, 0.0], [-10.0, -9.0, -20.0], [-10.0, 50.0, -11.0]], dtype=f64)
    n = torch.tensor([[4.0, 4.0, 4.0], [4.0, 4.0, 4.0], [4.0, 1.0, 4.0]], dtype=f64)
    var = torch.full((3, 3), 4.0, dtype=f64)
    q2 = (var * (n - 1) + n * q.square()) * (n >= 2) + q.square() * (n == 1)
    visited = n > 0
    pick, se = pl._prior_unless_better(q, n, q2, visited)
    assert pick.tolist() == [2, 0, 0]
    torch.testing.assert_close(se[0], torch.full((3,), math.sqrt(2.0), dtype=f64))
    # a prior with one return takes the variance pooled over the root's edges: (3 * 4 + 3 * 4) / 6 = 4
    n1 = torch.tensor([[1.0, 4.0, 4.0]], dtype=f64)
    q1 = q[:1]
    q21 = (var[:1] * (n1 - 1) + n1 * q1.square())
    _, se1 = pl._prior_unless_better(q1, n1, q21, n1 > 0)
    torch.testing.assert_close(se1[0, 1], torch.tensor(math.sqrt(4.0 / 4 + 4.0 / 1), dtype=f64))


@pytest.mark.parametrize("descent", ["torch", "numba"])
def test_root_return_variance_is_that_of_the_childrens_rewards(descent):
    # Depth 1, a new child at every visit (k_state = 1, alpha_state = 1) and the reward at the drawn state: every
    # return through a root edge is the reward of a child of its own, so the edge's returns are its children's
    # rewards, known from the exported tree, and their sample variance gives the standard errors.
    if descent == "numba" and not numba_available():
        pytest.skip("numba not installed")
    sc, model, b = _setup(2)
    b = tb.Belief(b.mean, b.cov + torch.diag(torch.tensor([4.0, 4.0, 0.0], dtype=f64)))  # an uncertain state
    cfg = DPWConfig.paper_1d(n_iterations=60, depth=1, simulations_in_flight=4, action_proposal="policy_gaussian",
                             proposal_std=0.5, root_action="prior_unless_better", descent=descent, k_state=1.0,
                             alpha_state=1.0, reward_at="sample")
    res = MCTSDPW(model, cfg).plan(b, generator=torch.Generator().manual_seed(3), return_tree=True)
    tr = res.info["tree"]
    for row in range(2):
        size = int(tr.size[row])
        kids = (tr.parent[row, :size] == 0).nonzero().squeeze(1)
        Ka = tr.q.shape[-1]
        slot, r = tr.parent_slot[row, kids], tr.reward[row, kids]
        n = torch.zeros(Ka, dtype=f64).index_add_(0, slot, torch.ones_like(r))
        torch.testing.assert_close(n, tr.edge_visits[row, 0].to(f64))  # one child per return
        mean = torch.zeros(Ka, dtype=f64).index_add_(0, slot, r) / n.clamp_min(1)
        dev2 = torch.zeros(Ka, dtype=f64).index_add_(0, slot, (r - mean[slot]).square())
        var = dev2 / (n - 1).clamp_min(1)
        both = n >= 2
        assert int(both.sum()) >= 3 and bool((var[both] > 0).all())
        exp_se = torch.sqrt(var / n.clamp_min(1) + var[0] / n[0])
        torch.testing.assert_close(res.info["root_se"][row][both], exp_se[both], rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("prior", ["policy", "mpc"])
def test_infinite_confidence_acts_like_the_prior(prior):
    sc, model, b = _setup(3)
    b = tb.Belief(b.mean + torch.tensor([[0.0, 3.0, 0.0], [1.0, -2.0, 0.0], [0.0, 0.5, 0.0]], dtype=f64), b.cov)
    cfg = DPWConfig.paper_1d(n_iterations=100, simulations_in_flight=5, root_prior=prior,
                             root_action="prior_unless_better", root_alpha=1e-300)
    res = MCTSDPW(model, cfg).plan(b, generator=torch.Generator().manual_seed(0))
    if prior == "policy":
        expect = PositionController(model, 4.0).action(b.mean, b.cov)
    else:
        expect = MPC(model, tb.planners.MPCConfig(fallback_gain=4.0)).plan(b).action
    torch.testing.assert_close(res.info["prior_action"], expect)
    torch.testing.assert_close(res.info["root_actions"][:, 0], expect)
    torch.testing.assert_close(res.action, expect)
    assert (res.info["root_n"][:, 1:] > 0).any()  # the search did look elsewhere


def test_the_rule_takes_the_best_lower_bound_among_the_candidates_that_pass():
    from scipy.stats import norm

    sc, model, b = _setup(4)
    cfg = DPWConfig.paper_1d(n_iterations=200, simulations_in_flight=10, action_proposal="policy_gaussian",
                             proposal_std=0.3, root_action="prior_unless_better", root_alpha=1.0)
    res = MCTSDPW(model, cfg).plan(b, generator=torch.Generator().manual_seed(1))
    q, n, se = res.info["root_q"], res.info["root_n"], res.info["root_se"]
    switched = 0
    for row in range(4):
        tested = [a for a in range(1, q.shape[1]) if n[row, a] >= 2]
        z = norm.ppf(1 - 1.0 / len(tested))
        cand = [(float(q[row, a] - z * se[row, a]), a) for a in tested if q[row, a] - z * se[row, a] > q[row, 0]]
        slot = max(cand)[1] if cand else 0
        switched += slot != 0
        torch.testing.assert_close(res.action[row], res.info["root_actions"][row, slot])
    assert switched >= 1  # (alpha = 1: the rule does move away from the prior here)


def test_a_given_prior_planner_is_used_and_logged():
    sc, model, b = _setup(2)
    mpc = MPC(model, tb.planners.MPCConfig(horizon=5, fallback_gain=4.0))
    pl = MCTSDPW(model, DPWConfig.paper_1d(n_iterations=40, simulations_in_flight=4, root_prior="mpc"), root_prior=mpc)
    res = pl.plan(b, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(res.info["root_actions"][:, 0], mpc.plan(b).action)
    assert pl.config_dict()["root_prior_planner"]["horizon"] == 5
    check_planner(pl, b)


@pytest.mark.parametrize("kw,field", [
    (dict(root_alpha=0.0), "root_alpha"), (dict(root_alpha=math.nan), "root_alpha"), (dict(root_alpha=2), "root_alpha"),
    (dict(root_prior="lqr"), "root_prior"), (dict(root_action="prior_unless_better"), "root_action")])
def test_bad_root_settings_name_the_field(kw, field):
    with pytest.raises(ValueError, match=f"DPWConfig.{field}"):
        DPWConfig(**kw)


def test_a_prior_planner_without_root_prior_mpc_is_refused():
    _, model, _ = _setup()
    with pytest.raises(ValueError, match="root_prior"):
        MCTSDPW(model, DPWConfig(n_iterations=10), root_prior=MPC(model))


@pytest.mark.parametrize("descent", ["torch", "numba"])
def test_common_random_numbers_pair_the_root_actions(descent):
    # Candidates within 1e-14 N of each other: with root_crn the k-th child of every root action meets the same
    # draws, so the first children agree across actions while an action's own children differ (k-th vs (k+1)-th);
    # without it each child has its descent's draws. Every tree of the batch, not only the first.
    if descent == "numba" and not numba_available():
        pytest.skip("numba not installed")
    sc, model, b = _setup(3)
    cfg = DPWConfig.paper_1d(n_iterations=90, depth=3, simulations_in_flight=6, action_proposal="policy_gaussian",
                             proposal_std=1e-14, descent=descent)
    for crn in (False, True):
        res = MCTSDPW(model, cfg.replace(root_crn=crn)).plan(b, generator=torch.Generator().manual_seed(2),
                                                             return_tree=True)
        tr = res.info["tree"]
        for row in range(3):
            kids = (tr.parent[row, :int(tr.size[row])] == 0).nonzero().squeeze(1)
            slots = tr.parent_slot[row, kids]
            by_slot = {int(a): kids[slots == a] for a in torch.unique(slots)}  # children in creation order
            firsts = torch.stack([c[0] for c in by_slot.values()])
            seconds = [c[:2] for c in by_slot.values() if c.numel() >= 2]
            assert firsts.numel() >= 5 and seconds
            spread = float((tr.mean[row, firsts] - tr.mean[row, firsts[:1]]).abs().max())
            own = min(float((tr.mean[row, c[1]] - tr.mean[row, c[0]]).abs().max()) for c in seconds)
            assert own > 1e-3  # an action's children are different futures either way
            if crn:
                assert spread < 1e-9, (row, spread)
            else:
                assert spread > 1e-3, (row, spread)

def test_sequential_halving_schedule():
    from torchbamdp.planners.mcts_dpw import _halving_schedule

    assert _halving_schedule(500, 16) == [(7, 16), (15, 8), (31, 4), (72, 2)]  # 112 + 120 + 124 + 144 = 500
    for n, m in ((100, 16), (37, 5), (2000, 36), (10, 10), (3, 2)):
        ph = _halving_schedule(n, m)
        assert [r for _, r in ph] == [math.ceil(m / 2 ** p) for p in range(len(ph))]
        used = sum(k * r for k, r in ph)
        assert n - ph[-1][1] < used <= n


def test_sequential_halving_gives_the_schedules_visits_and_keeps_the_best():
    from torchbamdp.planners.mcts_dpw import _halving_schedule

    sc, model, b = _setup(3)
    n, m = 64, 8
    cfg = DPWConfig.paper_1d(n_iterations=n, depth=6, simulations_in_flight=1, action_proposal="policy_gaussian",
                             proposal_std=0.3, root_search="sequential_halving", root_candidates=m)
    res = MCTSDPW(model, cfg).plan(b, generator=torch.Generator().manual_seed(4))
    ph = _halving_schedule(n, m)
    cum = [sum(k for k, _ in ph[:p + 1]) for p in range(len(ph))]
    # a candidate dropped after phase p has cum[p] visits; the last two have cum[-1]
    expect = sorted([cum[p] for p in range(len(ph)) for _ in range(ph[p][1] - (ph[p + 1][1] if p + 1 < len(ph)
                                                                                else 0))])
    for row in range(3):
        nr = res.info["root_n"][row]
        assert sorted(nr[:m].tolist()) == expect and int(nr[m:].sum()) == 0
        last = (nr == cum[-1]).nonzero().squeeze(1)
        best = last[res.info["root_q"][row, last].argmax()]
        torch.testing.assert_close(res.action[row], res.info["root_actions"][row, best])


def test_presets_are_named_by_the_model_not_guessed_from_its_shapes():
    from torchbamdp.experiments import make_planner
    from torchbamdp.models import LinearGaussianModel, PlanarManipulation
    from torchbamdp.planners.presets import preset_for

    one = tb.default_scenario().make_model()
    planar = tb.default_scenario("planar-manipulation").make_model()
    assert preset_for(one).dpw == DPWConfig.paper_1d() and preset_for(planar).dpw == DPWConfig.paper_planar()
    assert make_planner("mpc", planar).config.fallback_gain == 8.0 and make_planner("rollout", one).kp.tolist() == [4.0]

    class TwoActuators(PlanarManipulation):  # a user's two-actuator model that names no preset
        table_i_preset = None

    user = TwoActuators()
    with pytest.warns(UserWarning, match="TwoActuators names no Table I preset"):
        pl = make_planner("mcts", user, iterations=10)
    assert pl.config.exploration == DPWConfig.paper_1d().exploration  # the generic preset, not the planar one

    class Bad(PlanarManipulation):
        table_i_preset = "3d"

    with pytest.raises(ValueError, match="Bad.table_i_preset: expected one of"):
        make_planner("mcts", Bad(), iterations=10)


def test_normalised_q_makes_the_search_invariant_to_the_reward_scale():
    # Rewards x 4 (exact in binary floating point): with Q normalised by its min and max at each node the trees
    # are the same bit for bit; with raw Q and the same c they are not.
    from torchbamdp.models import DoubleIntegrator1D

    class Scaled(DoubleIntegrator1D):
        def reward(self, s, u):
            return 4.0 * super().reward(s, u)

    sc, model, b = _setup(2)
    scaled = sc.replace(model=Scaled).make_model()
    out = {}
    for norm, c in (("min_max", 1.0), ("none", 300.0)):
        cfg = DPWConfig.paper_1d(n_iterations=80, depth=8, simulations_in_flight=5, q_normalization=norm,
                                 exploration=c)
        for name, m in (("plain", model), ("scaled", scaled)):
            out[norm, name] = MCTSDPW(m, cfg).plan(b, generator=torch.Generator().manual_seed(7))
    a, s = out["min_max", "plain"], out["min_max", "scaled"]
    assert torch.equal(a.info["root_n"], s.info["root_n"]) and torch.equal(a.action, s.action)
    torch.testing.assert_close(4.0 * a.value, s.value, rtol=1e-12, atol=0)
    assert not torch.equal(out["none", "plain"].info["root_n"], out["none", "scaled"].info["root_n"])
