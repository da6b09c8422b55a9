"""The graph pass of the entry-wise belief graphs (torchbamdp/planners/_select_pushdown.py).

The pass runs inside inductor on the post-grad graph; here it runs on the same kind of graph traced by
``make_fx`` (symbolic row count, inductor's decompositions), so these tests need no compiler: every rewrite must
keep every output bit for bit, and after it no entry is read back from a stack, a transposition, a copy or a
scatter. That it also runs inside inductor (and what it buys) is checked by the slow compiled tests and
docs/benchmarks.md.
"""

import pytest
import torch
from torch._inductor.decomposition import select_decomp_table
from torch.fx.experimental.proxy_tensor import make_fx

import torchbamdp as tb
from torchbamdp.planners import DPWConfig, MCTSDPW
from torchbamdp.planners import _compiled_rollout as cr
from torchbamdp.planners._select_pushdown import SelectPushdown, push_selects

aten = torch.ops.aten
f64 = torch.float64

#: the stacking and reading ops that no select may read after the pass
_STACKS = {aten.cat.default, aten.permute.default, aten.clone.default, aten.select_scatter.default,
           aten.slice_scatter.default, aten.unsqueeze.default, aten.expand.default}


def _trace(fn, args):
    return make_fx(fn, decomposition_table=select_decomp_table(), tracing_mode="symbolic",
                   _allow_non_fake_inputs=True)(*args)


def _ops(gm):
    return [n for n in gm.graph.nodes if n.op == "call_function"]


def _check(fn, make_args, *, rows=(5, 11)):
    """Trace fn at rows[0], push, and compare with fn at every row count (bit for bit). Returns the graph."""
    gm = _trace(fn, make_args(rows[0]))
    n = push_selects(gm.graph)
    gm.recompile()
    for R in rows:
        args = make_args(R)
        for want, got in zip(fn(*args), gm(*args)):
            assert want.shape == got.shape and want.dtype == got.dtype
            assert torch.equal(want, got), (R, want, got)
    return gm, n


def _rand(*shape, seed=0):
    return torch.rand(*shape, dtype=f64, generator=torch.Generator().manual_seed(seed)) + 0.5


@pytest.mark.parametrize("case", ["stack_rows", "stack_cols", "slice_step", "negative_dims", "expand",
                                  "select_scatter_other_dim", "slice_scatter_part", "reductions", "full",
                                  "cat_other_dim"])
def test_each_rule_keeps_the_values(case):
    # Small functions that hit one rule each (and its corner: another dimension, a step, a partial scatter);
    # the rewritten graph must compute the same tensors for two row counts.
    def fn(x, y):  # x (R, 3), y (R,)
        if x.shape[1] != 3:  # specialises the column count (inductor's graphs: only the rows are symbolic)
            raise AssertionError
        if case == "stack_rows":
            s = torch.stack([y, 2 * y, y * y])  # (3, R)
            return [s[0] + s[2], s.T[:, 1]]
        if case == "stack_cols":
            s = torch.stack([y, -y, y + 1], dim=-1)  # (R, 3)
            return [s[:, 2] * s[:, 0], s.T.contiguous()[1]]
        if case == "slice_step":
            return [x[:, ::2][:, 1], x[:, 1:][:, 0], x[:, -2:][:, 1]]
        if case == "negative_dims":
            return [x.select(-1, -1), torch.stack([y, y], -1).select(-1, -2)]
        if case == "expand":
            c = torch.arange(3, dtype=f64)
            e = c.expand(y.shape[0], 3)
            w = y.unsqueeze(1).expand(-1, 3)
            return [e[:, 1] * y, w[:, 2] + e[:, 0]]
        if case == "select_scatter_other_dim":
            z = torch.zeros(3, y.shape[0], 2, dtype=f64)
            z2 = z.select_scatter(torch.stack([y, -y, 2 * y]), 2, 1)  # (3, R) into [:, :, 1]
            w = torch.zeros(3, y.shape[0], dtype=f64).select_scatter(2 * x[0], 1, -1)  # the last row (symbolic)
            return [z2[1, :, 1], z2[2, :, 0], z2.sum(-1)[0], w[1]]
        if case == "slice_scatter_part":
            z = torch.zeros(y.shape[0], 4, dtype=f64)
            z2 = z.slice_scatter(x[:, :2], 1, 1, 3)
            z3 = x.slice_scatter(x * 2, 0, 0, None)  # the whole tensor
            return [z2[:, 0], z2[:, 1], z2[:, 2], z2[:, 3], z3[:, 1]]
        if case == "reductions":
            return [x.sum(-1), x.amax(1), x.amin(-1), (x * x).sum(1)]
        if case == "full":
            f = torch.full((y.shape[0], 3), 2.5, dtype=f64)
            return [(f * x)[:, 1]]
        if case == "cat_other_dim":  # a cat along the rows: no rule (the value must still be right)
            c = torch.cat([x, x * 2], 0)
            return [c[:, 1]]
        raise AssertionError(case)

    gm, n = _check(fn, lambda R: (_rand(R, 3, seed=R), _rand(R, seed=R + 1)))
    if case not in ("cat_other_dim",):
        assert n > 0


def _entrywise_step(model):
    """(fn, args) of the entry-wise belief step G as the planner calls it (captured from an uncompiled
    CompiledRollout)."""
    pl = MCTSDPW(model, DPWConfig.paper_1d(n_iterations=48, simulations_in_flight=4))
    comp = cr.CompiledRollout(pl, compile=False)
    assert comp.entrywise
    pl.__dict__["_plan_memo"] = {}
    seen = {}
    inner = comp._call

    def capture(name, fn, rows, args):
        seen.setdefault(name, (fn, args))
        return inner(name, fn, rows, args)
    comp._call = capture
    return pl, comp, seen


@pytest.mark.parametrize("model_name", ["double-integrator", pytest.param("pendulum", marks=pytest.mark.slow)])
def test_the_entrywise_step_reads_no_entry_back_from_a_stack(model_name):
    # The real step (the model's functions, the autograd Jacobians by vjp, the EKF update, the draws), traced
    # with a symbolic row count: after the pass it computes the same outputs bit for bit at other row counts, no
    # select reads a stack / transposition / copy / scatter, and no reduction over a small dimension is left.
    if model_name == "pendulum":
        from torchbamdp.examples.pendulum import Pendulum
        model = Pendulum()
        mean0 = torch.tensor([0.3, -0.1, 1.0], dtype=f64)
        cov0 = torch.diag(torch.tensor([0.01, 0.01, 0.04], dtype=f64))
    else:
        sc = tb.default_scenario(model_name)
        model = sc.make_model()
        b0 = sc.initial_belief(1)
        mean0, cov0 = b0.mean[0], b0.cov[0]
    pl, comp, seen = _entrywise_step(model)

    def make_args(R):
        g = torch.Generator().manual_seed(R)
        mean = mean0 + 0.01 * torch.randn(R, mean0.shape[0], dtype=f64, generator=g)
        cov = cov0.expand(R, *cov0.shape).clone()
        u = (torch.rand(R, model.u_dim, dtype=f64, generator=g) * 2 - 1) * model.u_max
        keys = torch.randint(0, 2 ** 62, (R,), generator=g)
        seen.clear()
        comp.expand(mean, cov, u, keys, (3, R))
        return seen["belief"][1]
    args = make_args(6)
    fn = seen["belief"][0]
    before = _ops(_trace(fn, args))
    gm, n = _check(lambda *a: list(fn(*a)), make_args, rows=(6, 9, 17))
    assert n > 50
    for node in _ops(gm):
        if node.target is aten.select.int:
            src = node.args[0]
            assert not (src.op == "call_function" and src.target in _STACKS), (node, src)
        assert node.target not in (aten.sum.dim_IntList, aten.select_scatter.default, aten.slice_scatter.default)
    assert sum(n.target is aten.cat.default for n in before) > sum(n.target is aten.cat.default for n in _ops(gm))


def test_the_pass_is_keyed_by_its_source_for_inductors_cache():
    # inductor caches a graph compiled with a custom pass only when the pass has a uuid; it must change with the
    # pass (its file) and be stable otherwise
    a, b = SelectPushdown(), SelectPushdown()
    assert a.uuid() == b.uuid() and isinstance(a.uuid(), str) and len(a.uuid()) == 64
    assert isinstance(cr.ENTRYWISE_OPTIONS["post_grad_custom_pre_pass"], SelectPushdown)  # registered


def _loop_body_code(code: str) -> str:
    start = code.index("subgraph: while_loop_body")
    return code[start:code.index("\n    }\n", start)]


@pytest.mark.slow
@pytest.mark.parametrize("fixed", [True, False])
def test_a_compiled_loop_body_allocates_only_what_its_kernels_use(fixed):
    # torch 2.13's C++ wrapper keeps the allocation of a buffer that a while_loop body's fused kernel removed
    # (_inductor_fixes): under subgraph_buffers_fix() every buffer the body allocates is passed to a kernel;
    # without it (the torch behaviour the fix exists for) one is allocated and never used.
    import re
    from torch._higher_order_ops.while_loop import while_loop
    from torch._inductor.utils import run_and_get_code
    from torchbamdp.planners._inductor_fixes import subgraph_buffers_fix

    def f(x, n):
        def cond(i, x):
            return i < n

        def body(i, x):
            # heavy ops read twice: each stored, and read in the same kernel (inductor then removes them)
            a = [torch.log(x + k) for k in (2.0, 3.0, 4.0, 5.0)]
            return i + 1, sum(v * v for v in a) + sum(torch.sin(v) for v in a)
        return while_loop(cond, body, (torch.zeros((), dtype=torch.int64), x))[1]

    x, n = torch.rand(8, dtype=f64), torch.tensor(3)
    fn = torch.compile(f, options={"cpp_wrapper": True, "fx_graph_cache": False})
    torch._dynamo.reset()
    if fixed:
        with subgraph_buffers_fix():
            out, code = run_and_get_code(fn, x, n)
    else:
        out, code = run_and_get_code(fn, x, n)
    torch._dynamo.reset()
    torch.testing.assert_close(out, f(x, n), rtol=1e-12, atol=0)
    body = _loop_body_code("\n".join(code))
    allocated = set(re.findall(r"aoti_torch_empty_strided\(.*&(\w+)_handle\)\);", body))
    root = dict(re.findall(r"auto (\w+) = std::move\((\w+)\);\s*// reuse", body))

    def find(name):
        while name in root:
            name = root[name]
        return name
    used = {find(u) for u in re.findall(r"(\w+)\.data_ptr\(\)", body) + re.findall(r"= std::move\((\w+)\);\n", body)}
    assert allocated
    if fixed:
        assert allocated <= used, allocated - used
    else:  # what the work-around is for: if a torch stops doing this, the fix can go
        assert allocated - used
