"""The compiled belief-MDP steps of MCTS-DPW (torchbamdp/planners/_compiled_rollout.py, TORCHBAMDP_COMPILE=1).

Fast tests run the same step functions uncompiled (``CompiledRollout(planner, compile=False)``): the fused
arithmetic, the in-graph draws, the bookkeeping and the fallback rule against the eager reference. Tests that
compile are ``slow`` (a cold inductor compile takes 10-90 s on this machine).
"""

import pytest
import torch

import torchbamdp as tb
from torchbamdp.planners import DPWConfig, MCTSDPW
from torchbamdp.planners import _compiled_rollout as cr
from torchbamdp.random import RowRNG, _tag_key

f64 = torch.float64


def _setup(scenario: str, monkeypatch, *, compile: bool, **cfg):
    sc = tb.default_scenario(scenario)
    model = sc.make_model()
    base = DPWConfig.paper_planar if model.u_dim > 1 else DPWConfig.paper_1d
    pl = MCTSDPW(model, base(**cfg))
    monkeypatch.setenv("TORCHBAMDP_COMPILE", "1")
    if not compile:
        pl.__dict__["_compiled"] = cr.CompiledRollout(pl, compile=False)
    return sc, model, pl


def _plans(pl, sc, monkeypatch, B, seed):
    """(eager, compiled-path) PlanResults of the same call."""
    b = sc.initial_belief(B)
    monkeypatch.setenv("TORCHBAMDP_COMPILE", "0")
    eager = pl.plan(b, generator=torch.Generator().manual_seed(seed))
    monkeypatch.setenv("TORCHBAMDP_COMPILE", "1")
    fused = pl.plan(b, generator=torch.Generator().manual_seed(seed))
    return eager, fused


def _assert_same_plan(eager, fused, *, atol, rtol=0.0):
    assert torch.equal(eager.info["tree_size"], fused.info["tree_size"])
    assert torch.equal(eager.info["root_n"], fused.info["root_n"])
    assert torch.equal(eager.action, fused.action)
    torch.testing.assert_close(fused.info["root_q"], eager.info["root_q"], rtol=rtol, atol=atol, equal_nan=True)


def test_row_normals_are_rowrng_normals_transposed():
    # The draws written for the graph (batch-last, one Box-Muller call for all three) are RowRNG's numbers.
    gold = cr.gold_table(8)
    for R in (2, 7, 33):
        rng = RowRNG.from_generator(torch.Generator().manual_seed(R), R)
        tags = [(15, 3, 9, 1), (15, 3, 9, 2), (13, -17, 3)]
        tk = torch.tensor([_tag_key(t) for t in tags])
        zs = cr.row_normals(rng.keys, tk, (3, 3, 2), f64, gold)
        for z, tag, n in zip(zs, tags, (3, 3, 2)):
            assert z.shape == (n, R)
            assert torch.equal(z.T, rng.normal(tag, n))
        assert torch.equal(cr.row_normal(rng.keys, tk[2], 2, f64, gold).T, rng.normal(tags[2], 2))
        es = cr.row_normal_entries(rng.keys, tk, (3, 3, 2), f64, gold)  # the entry-wise step's draws
        for e, tag, n in zip(es, tags, (3, 3, 2)):
            assert len(e) == n and torch.equal(torch.stack(e, 1), rng.normal(tag, n))


def test_the_entrywise_step_computes_the_batch_last_step(monkeypatch):
    # S, Z <= UNROLL (1D) runs the belief step on entries (one fused loop over rows when compiled); planar keeps
    # the batch-last tensor form. On the same inputs both forms give the same new belief, reward, return, alive
    # and fallback flags, to rounding (a different association of no sum; products of 0-d and (R,) entries),
    # for valid rows, rows whose update breaks (a huge action) and a row that needs the eigenvalue fallback.
    sc, model, pl = _setup("double-integrator", monkeypatch, compile=False)
    comp = pl._compiled_rollout()
    assert comp.entrywise and not cr.CompiledRollout(_setup("planar-manipulation", monkeypatch, compile=False)[2],
                                                     compile=False).entrywise
    assert comp.belief_options["force_pointwise_cat"] is False and comp.options["force_pointwise_cat"] is True
    entry_step, _, _ = comp._make_entry_graphs()
    dense_step = comp._make_belief_step()
    R = 9
    b = sc.initial_belief(R)
    g = torch.Generator().manual_seed(3)
    mean = b.mean + 0.3 * torch.randn(R, 3, generator=g, dtype=f64)
    A = torch.randn(R, 3, 3, generator=g, dtype=f64)
    cov = b.cov + 0.05 * A @ A.transpose(1, 2)
    cov[4] = torch.diag(torch.tensor([1.0, 1.0, -1e-6], dtype=f64))  # not PD: the fallback flag
    u_in = torch.linspace(-279.0, 279.0, R, dtype=f64).unsqueeze(1)
    u_in[7] = float("nan")  # an update that breaks (unless the policy acts)
    keys = RowRNG.from_generator(torch.Generator().manual_seed(4), R).keys
    tk = comp._step_table((15, 2), 3, (1, 2, 3))
    for use_pol in (False, True):
        kp, kd = comp._gains(f64)
        args = (u_in, torch.tensor(use_pol), kp, kd, keys, tk, torch.tensor(1), torch.tensor(0.9),
                torch.full((R,), 4), torch.zeros(R, dtype=f64), torch.ones(R, dtype=torch.bool),
                torch.zeros(R, dtype=torch.bool), *comp._consts())
        mT, cT = comp._soa(mean, cov)
        e, d = entry_step(mT, cT, *args), dense_step(mT, cT, *args)
        for x, y in zip(e, d):
            assert x.shape == y.shape and x.dtype == y.dtype
            torch.testing.assert_close(x, y, rtol=1e-12, atol=1e-12, equal_nan=True)
        assert bool(e[5][4]) and bool(e[3][7]) is use_pol  # the fallback row flagged, the broken row not alive
        assert int(e[3].sum()) >= R - 2


def test_the_cpp_wrapper_is_used_where_the_step_has_no_library_call(monkeypatch):
    # 1D (S = 3, Z = 2: every factorisation unrolled) runs the loop in inductor's C++ wrapper; planar (S = 9: LAPACK
    # inside the graph) keeps the Python wrapper; TORCHBAMDP_INDUCTOR_OPTIONS overrides either.
    _, _, pl1 = _setup("double-integrator", monkeypatch, compile=False)
    _, _, pl2 = _setup("planar-manipulation", monkeypatch, compile=False)
    assert pl1.__dict__["_compiled"].options.get("cpp_wrapper") is True
    assert "cpp_wrapper" not in pl2.__dict__["_compiled"].options
    monkeypatch.setenv("TORCHBAMDP_INDUCTOR_OPTIONS", '{"cpp_wrapper": false}')
    assert cr.CompiledRollout(pl1, compile=False).options["cpp_wrapper"] is False


def test_a_failure_with_the_cpp_wrapper_retries_with_the_python_wrapper(monkeypatch):
    # A model whose step the C++ wrapper cannot compile: one warning, the graphs rebuilt without it, the same plan.
    sc, model, pl = _setup("double-integrator", monkeypatch, compile=False, n_iterations=40, simulations_in_flight=5)
    orig = cr.CompiledRollout.expand_rollout

    def fails_with_cpp(self, *a):
        if self.options.get("cpp_wrapper"):
            raise RuntimeError("C++ wrapper: no shim for this op")
        return orig(self, *a)

    monkeypatch.setattr(cr.CompiledRollout, "expand_rollout", fails_with_cpp)
    with pytest.warns(RuntimeWarning, match="retrying with its Python wrapper"):
        eager, fused = _plans(pl, sc, monkeypatch, 3, 4)
    comp = pl.__dict__["_compiled"]
    assert isinstance(comp, cr.CompiledRollout) and "cpp_wrapper" not in comp.options and not comp.compiled
    _assert_same_plan(eager, fused, atol=1e-10)
    # failing without the C++ wrapper too (even when the environment asks for it): one retry, then eager
    monkeypatch.setenv("TORCHBAMDP_INDUCTOR_OPTIONS", '{"cpp_wrapper": true}')
    monkeypatch.setattr(cr.CompiledRollout, "expand_rollout", lambda self, *a: 1 / 0)
    sc, model, pl = _setup("double-integrator", monkeypatch, compile=False, n_iterations=40, simulations_in_flight=5)
    with pytest.warns(RuntimeWarning, match="using the eager roll-out"):
        eager, fused = _plans(pl, sc, monkeypatch, 3, 4)
    assert pl.__dict__["_compiled"] is False
    _assert_same_plan(eager, fused, atol=0.0)


@pytest.mark.parametrize("scenario,mode", [("double-integrator", "belief"), ("double-integrator", "state"),
                                           ("planar-manipulation", "state")])
def test_uncompiled_steps_plan_like_eager(scenario, mode, monkeypatch):
    # Expansion G, belief or state roll-outs and their bookkeeping, run through the fused step functions
    # uncompiled: the same trees as the eager planner (W = 1 and W > 1); root Q to 1e-9 in 1D, and to 1e-7
    # relative on planar (the planar G's 9 x 9 products sum in another order than bmm: measured 1.6e-10).
    for W in (1, 8):
        sc, model, pl = _setup(scenario, monkeypatch, compile=False, n_iterations=48, simulations_in_flight=W,
                               depth=6, rollout_mode=mode)
        eager, fused = _plans(pl, sc, monkeypatch, 3, W)
        _assert_same_plan(eager, fused, atol=1e-9, rtol=1e-7 if model.u_dim > 1 else 0.0)


def test_the_entrywise_steps_plan_like_eager_for_a_user_model(monkeypatch):
    # A model written against the public contract only (the pendulum example: S = 3, Z = 1, its own dynamics and
    # observation) gets the entry-wise graphs too; run uncompiled they build the eager planner's trees.
    from torchbamdp.belief import Belief
    from torchbamdp.examples.pendulum import Pendulum
    model = Pendulum()
    pl = MCTSDPW(model, DPWConfig.paper_1d(n_iterations=48, simulations_in_flight=4))
    monkeypatch.setenv("TORCHBAMDP_COMPILE", "1")
    comp = pl.__dict__["_compiled"] = cr.CompiledRollout(pl, compile=False)
    assert comp.entrywise and comp.fused_expansion
    calls = []
    inner = comp.expand_rollout
    monkeypatch.setattr(comp, "expand_rollout", lambda *a, **k: calls.append(1) or inner(*a, **k))
    mean = torch.tensor([[0.3, 0.0, 1.0], [-0.2, 0.5, 1.2], [0.0, -0.4, 0.8]], dtype=f64)
    b = Belief(mean, torch.diag(torch.tensor([0.01, 0.01, 0.04], dtype=f64)).expand(3, 3, 3).clone())
    monkeypatch.setenv("TORCHBAMDP_COMPILE", "0")
    eager = pl.plan(b, generator=torch.Generator().manual_seed(0))
    monkeypatch.setenv("TORCHBAMDP_COMPILE", "1")
    fused = pl.plan(b, generator=torch.Generator().manual_seed(0))
    assert len(calls) > 0  # the entry-wise graphs ran
    _assert_same_plan(eager, fused, atol=1e-9)


def test_the_rollout_gains_are_read_once_per_plan_call_and_a_change_between_calls_counts(monkeypatch):
    # The compiled steps read the position controller's gains (two host syncs) once per plan call; gains changed
    # between calls (a tuning step, or a bare ``.data`` edit that bumps no version counter) reach the next call.
    sc, model, pl = _setup("double-integrator", monkeypatch, compile=False, n_iterations=48,
                           simulations_in_flight=8, depth=6)
    pol = pl.rollout_policy
    reads = {"n": 0}
    real = pol._gains

    def counted():
        reads["n"] += 1
        return real()

    pol._gains = counted
    eager0, fused0 = _plans(pl, sc, monkeypatch, 2, 3)
    _assert_same_plan(eager0, fused0, atol=1e-9)
    reads["n"] = 0
    with torch.no_grad():
        pol.log_kp_ratio.data.fill_(0.7)
    eager1, fused1 = _plans(pl, sc, monkeypatch, 2, 3)
    _assert_same_plan(eager1, fused1, atol=1e-9)
    assert not torch.equal(fused0.info["root_q"].nan_to_num(), fused1.info["root_q"].nan_to_num())
    assert reads["n"] <= 1 + 48  # the eager plan's per-step reads, and the compiled path's one
    reads["n"] = 0
    monkeypatch.setenv("TORCHBAMDP_COMPILE", "1")
    pl.plan(sc.initial_belief(2), generator=torch.Generator().manual_seed(3))
    assert reads["n"] == 1


@pytest.mark.parametrize("looped", [True, False])
def test_one_call_per_wave_and_per_step_calls_plan_alike(looped, monkeypatch):
    # With the position controller the expansion and its roll-outs are one call (G, then the step in a
    # while_loop); without the loop (an older torch) every step is its own call. Both give the eager plans.
    sc, model, pl = _setup("double-integrator", monkeypatch, compile=False, n_iterations=48,
                           simulations_in_flight=8, depth=6)
    comp = pl.__dict__["_compiled"]
    comp._looped = looped
    assert comp.fused_expansion is looped
    calls = {"fused": 0}
    real = comp.expand_rollout

    def counted(*a, **k):
        calls["fused"] += 1
        return real(*a, **k)

    comp.expand_rollout = counted
    eager, fused = _plans(pl, sc, monkeypatch, 3, 5)
    _assert_same_plan(eager, fused, atol=1e-9)
    assert (calls["fused"] > 0) is looped


def test_fallback_redoes_the_rollout_eagerly(monkeypatch):
    # A covariance that is not PD to working precision needs _chol_psd's eigenvalue factor: the fused roll-out
    # flags that row (one flag per row over the roll-out, no host read per step) and MCTSDPW redoes it eagerly,
    # so the returns are exactly the eager ones; a PD batch is not flagged. The expansion likewise.
    sc, model, pl = _setup("double-integrator", monkeypatch, compile=False)
    comp = pl._compiled_rollout()
    R = 6
    b = sc.initial_belief(R)
    cov = b.cov.clone()
    cov[2] = torch.diag(torch.tensor([1.0, 1.0, -1e-6], dtype=f64))  # slightly indefinite: Cholesky fails
    rng = RowRNG.from_generator(torch.Generator().manual_seed(0), R)
    steps = torch.full((R,), 5)
    _, fb = comp.rollout(b.mean, cov, steps, rng.keys, (15, 0), 5)
    assert fb.tolist() == [False, False, True, False, False, False]  # that row only
    _, fb_ok = comp.rollout(b.mean, b.cov, steps, rng.keys, (15, 0), 5)
    assert not bool(fb_ok.any())
    monkeypatch.setenv("TORCHBAMDP_COMPILE", "0")
    eager = pl._rollout(b.mean, cov, steps, rng, 0)
    monkeypatch.setenv("TORCHBAMDP_COMPILE", "1")
    assert torch.equal(pl._rollout(b.mean, cov, steps, rng, 0), eager)
    u = torch.full((R, 1), 50.0, dtype=f64)
    fused = pl._generate_checked(b.mean, cov, u, rng, (13, 0))
    ref = pl._generate_eager(b.mean, cov, u, rng, (13, 0))
    for x, y in zip(fused, ref):  # the fused rows to rounding (product-sums instead of bmm), the redone row eager
        torch.testing.assert_close(x, y, rtol=0, atol=1e-10)


@pytest.mark.slow
def test_compiled_draws_are_rowrng_draws_to_rounding():
    # Inside an inductor graph: the int64 hash (wrapping multiplication in C++) gives RowRNG's words bit for bit,
    # and the Box-Muller transform (inductor's vectorised log/cos) its normals to an ulp or two, for any row
    # count and tag (the tag keys are data: one graph).
    pytest.importorskip("torch._inductor")
    from torch._dynamo.utils import counters
    gold = cr.gold_table(8)
    fn = torch.compile(lambda k, tk, g: cr.row_normals(k, tk, (3, 3, 2), f64, g))
    graphs = None
    n_diff = n_all = 0
    for R in (5, 64, 3001):
        rng = RowRNG.from_generator(torch.Generator().manual_seed(R), R)
        torch._dynamo.mark_dynamic(rng.keys, 0)
        for tag in [(15, R, 0), (13, -17), (15, 2, 19)]:
            tags = [tag + (j,) for j in (1, 2, 3)]
            zs = fn(rng.keys, torch.tensor([_tag_key(t) for t in tags]), gold)
            for z, t, n in zip(zs, tags, (3, 3, 2)):
                ref = rng.normal(t, n)
                torch.testing.assert_close(z.T, ref, rtol=1e-15, atol=1e-15)
                n_diff += int((z.T != ref).sum())
                n_all += ref.numel()
            graphs = counters["stats"]["unique_graphs"] if graphs is None else graphs
    assert counters["stats"]["unique_graphs"] == graphs  # no recompile for another row count or tag
    assert n_diff < 0.2 * n_all  # rounding in a few draws, not another formula


@pytest.mark.slow
def test_compiled_planner_equals_eager_without_recompiles(monkeypatch):
    # torch.compile of the belief and state steps: 1D plans equal the eager ones (the same trees, root Q to
    # 1e-10), and after the first compile no wave size, batch size, W or tag compiles again.
    pytest.importorskip("torch._inductor")
    from torch._dynamo.utils import counters
    graphs = None
    for mode in ("belief", "state"):
        for B, W, seed in ((4, 10, 0), (1, 10, 1), (3, 1, 2), (5, 7, 3)):
            sc, model, pl = _setup("double-integrator", monkeypatch, compile=True, n_iterations=60,
                                   simulations_in_flight=W, rollout_mode=mode)
            eager, fused = _plans(pl, sc, monkeypatch, B, seed)
            _assert_same_plan(eager, fused, atol=1e-10)
            assert pl.__dict__.get("_compiled") is not False  # it did run compiled
            if graphs is None or (B, W, seed) == (4, 10, 0):
                graphs = counters["stats"]["unique_graphs"]  # after each mode's first (compiling) call
            assert counters["stats"]["unique_graphs"] == graphs


def test_uncompiled_steps_with_another_rollout_policy_plan_like_eager(monkeypatch):
    # A roll-out policy other than the position controller acts outside the graph (its action passed in).
    from torchbamdp.planners import BeliefFeedbackPolicy
    sc = tb.default_scenario()
    model = sc.make_model()
    pol = BeliefFeedbackPolicy(model, kp=3.0, kd=1.0)
    pl = MCTSDPW(model, DPWConfig.paper_1d(n_iterations=48, simulations_in_flight=8, depth=6), rollout_policy=pol)
    monkeypatch.setenv("TORCHBAMDP_COMPILE", "1")
    pl.__dict__["_compiled"] = cr.CompiledRollout(pl, compile=False)
    eager, fused = _plans(pl, sc, monkeypatch, 3, 0)
    _assert_same_plan(eager, fused, atol=1e-9)


def test_long_running_cli_commands_compile_by_default(monkeypatch):
    # run / sweep / reproduce set TORCHBAMDP_COMPILE=1 unless the environment says otherwise; others do not.
    import os
    from torchbamdp import cli
    seen = {}

    def handler(args):
        seen[args.command] = os.environ.get("TORCHBAMDP_COMPILE")
        return 0

    for name in ("run", "inspect"):
        monkeypatch.setitem(cli.COMMANDS, name, cli.COMMANDS[name][:2] + (handler,))
    monkeypatch.delenv("TORCHBAMDP_COMPILE", raising=False)
    assert cli.main(["run"]) == 0 and seen["run"] == "1"
    monkeypatch.delenv("TORCHBAMDP_COMPILE", raising=False)
    assert cli.main(["inspect", "x"]) == 0 and seen["inspect"] is None
    monkeypatch.setenv("TORCHBAMDP_COMPILE", "0")
    assert cli.main(["run"]) == 0 and seen["run"] == "0"


_LOOP_PROGRAM = """
import sys, torch
from torch._higher_order_ops.while_loop import while_loop
from torch._dynamo.utils import counters
from torchbamdp.planners._compiled_rollout import INDUCTOR_OPTIONS
c0 = float(sys.argv[1])
def run(x):
    return while_loop(lambda t, x: t < 5, lambda t, x: (t + 1, x * c0 + 1.0),
                      (torch.zeros((), dtype=torch.int64), x))[1]
x = torch.ones(3, dtype=torch.float64)
out = torch.compile(run, options=INDUCTOR_OPTIONS)(x)
print(repr(float(out[0])), counters["inductor"]["fxgraph_cache_hit"], counters["inductor"]["fxgraph_cache_miss"])
"""


@pytest.mark.slow
def test_the_cached_rollout_loop_is_keyed_by_its_body(tmp_path):
    # INDUCTOR_OPTIONS marks while_loop cacheable in inductor's on-disk cache (torch bypasses the cache for
    # higher-order ops): a second process loads the loop, and a loop whose body differs compiles its own graph
    # (the cache key hashes the body) and computes its own numbers.
    import os
    import subprocess
    import sys
    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "cache")}

    def run(c):
        out = subprocess.run([sys.executable, "-c", _LOOP_PROGRAM, str(c)], env=env, capture_output=True,
                             text=True, check=True).stdout.split()
        return float(out[0]), int(out[1]), int(out[2])

    def exact(c):
        x = 1.0
        for _ in range(5):
            x = x * c + 1.0
        return x

    assert run(0.5) == (exact(0.5), 0, 1)  # compiled and written
    assert run(0.5) == (exact(0.5), 1, 0)  # loaded
    assert run(0.25) == (exact(0.25), 0, 1)  # another body: compiled again, its own value
