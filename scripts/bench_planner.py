"""Benchmark the batched MCTS-DPW planner (torchbamdp.planners.MCTSDPW) against the sequential numpy baseline.

    cd /work/main && python scripts/bench_planner.py | tee /tmp/bench_planner.txt   # full run (<= ~13 min, 1 thread)
    python scripts/bench_planner.py --quick                                        # fewer repeats, tighter skips
    python scripts/bench_planner.py --one 1d:2000:20:30                           # one configuration (a child)
    python scripts/bench_planner.py --one 1d:2000:20:30:torch:state               # ... descent kernel, roll-out mode
    python scripts/bench_planner.py --compile-times                                # numba kernel cold/warm load
    python scripts/bench_planner.py --inductor-compile-times                       # compiled steps cold/warm
    python scripts/bench_planner.py --one 1d:2000:20:30:numba:belief:compiled     # ... with TORCHBAMDP_COMPILE=1
    python scripts/bench_planner.py --one 1d:2000:20:30:numba:belief:compiled:g0.2  # ... DPWConfig.wave_growth 0.2
    python scripts/bench_planner.py --seq 1d:200                                   # one sequential numpy config
    python scripts/bench_planner.py --split                                        # wave split only
    python scripts/bench_planner.py --compiled-rollout 1d:2000:20:30              # eager vs compiled roll-out

Measured, with torch.set_num_threads(1) (and OMP/MKL threads 1): milliseconds per planning step per tree = the
wall time of one ``MCTSDPW.plan(belief, generator=torch.Generator().manual_seed(k))`` call divided by B, median
over repeats, after a warm-up call where affordable. A short calibration plan (a few waves, same B and W) in
each child gives the cost estimate: a configuration estimated over ``--max-call-s`` (150 s) per call is skipped,
one estimated over 20 s gets 1 timed call and no warm-up.

Each configuration runs in a fresh subprocess (``--one``); peak memory = ru_maxrss at the end minus ru_maxrss
after imports, model and belief construction (KiB on Linux, reported in MiB).

The sequential numpy planner of scripts/sequential_dpw.py (imported from the scripts folder) runs at B = 1 on
the same presets (it plans one tree at a time, so its per-call time is its per-tree time). The speed-up column
is sequential ms per tree-step / batched ms per tree-step for every row of that preset.

``--split`` instruments one plan call (wrapping ``planner.mdp._generate`` and ``planner._rollout`` on the
instance, library untouched) and reports how a wave's time splits between the W sequential descents (plus
bookkeeping) and the batched expansion G and roll-out on B*W rows.

Every row also reports its shares of the plan call: descents (``MCTSDPW._descend``, numba or torch), roll-out
(``MCTSDPW._rollout``), expansion (``MCTSDPW._expand`` less its roll-out: G for the new children, validity,
proposals) and the rest (backup, bookkeeping), from one instrumented call after the timed ones. ``--compile-times``
measures the numba descent kernel's first use in a fresh process with an empty cache (cold: compile and write
the cache) and again with that cache (warm: load).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

PRESETS = {"1d": ("double-integrator", "paper_1d"), "planar": ("planar-manipulation", "paper_planar")}

# (preset, n, W, B, descent, rollout_mode, compiled): W=1 is the exact semantics; W = min(n // 20, 20) the default
# batched mode (torchbamdp.experiments.default_in_flight; 20 at n = 2000, 5 at n = 100), W = 100 at n = 2000 the
# previous default (n // 20), kept for comparison; compiled = TORCHBAMDP_COMPILE=1 in that row's process.
CONFIGS = [("1d", 2000, 20, 30, "numba", "belief", False), ("1d", 2000, 20, 30, "numba", "belief", True),
           ("1d", 2000, 100, 30, "numba", "belief", True),
           ("1d", 2000, 20, 1, "numba", "belief", False), ("1d", 2000, 20, 1, "numba", "belief", True),
           ("1d", 200, 1, 30, "numba", "belief", False), ("1d", 200, 1, 30, "numba", "belief", True),
           ("1d", 2000, 20, 256, "numba", "belief", True), ("1d", 2000, 20, 30, "numba", "state", True),
           ("planar", 100, 5, 30, "numba", "belief", False), ("planar", 100, 5, 30, "numba", "belief", True),
           ("planar", 100, 5, 30, "numba", "state", False), ("planar", 100, 5, 30, "numba", "state", True),
           ("1d", 2000, 20, 30, "torch", "belief", False)]
SEQ = [("1d", 200), ("1d", 2000), ("planar", 100)]


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _torch():
    import torch
    torch.set_num_threads(1)
    return torch


def _planner(preset: str, n: int, W: int, B: int, descent: str = "auto", mode: str = "belief",
             growth: float | None = None):
    torch = _torch()
    import torchbamdp
    from torchbamdp.planners.dpw_config import DPWConfig
    from torchbamdp.planners.mcts_dpw import MCTSDPW
    scen_name, ctor = PRESETS[preset]
    sc = torchbamdp.default_scenario(scen_name)
    model = sc.make_model()
    belief = sc.initial_belief(B)
    cfg = getattr(DPWConfig, ctor)(n_iterations=n, simulations_in_flight=W, descent=descent, rollout_mode=mode,
                                   wave_growth=growth)
    return torch, MCTSDPW(model, cfg), belief, MCTSDPW, DPWConfig, model, cfg


def _repeats(est_s: float, quick: bool) -> tuple[int, int]:
    """(warm-up calls, timed calls) for a call estimated to take est_s seconds."""
    if est_s > 20.0:
        return 0, 1
    if quick:
        return (1, 1) if est_s < 10.0 else (0, 1)
    return 1, max(1, min(5, int(12.0 / max(est_s, 1e-3))))


def run_one(spec: str, quick: bool, max_call_s: float) -> dict:
    parts = spec.split(":")
    preset, n, W, B = parts[:4]
    descent = parts[4] if len(parts) > 4 else "auto"
    mode = parts[5] if len(parts) > 5 else "belief"
    compiled = len(parts) > 6 and parts[6] == "compiled"
    growth = float(parts[7][1:]) if len(parts) > 7 and parts[7].startswith("g") else None
    os.environ["TORCHBAMDP_COMPILE"] = "1" if compiled else "0"
    n, W, B = int(n), int(W), int(B)
    torch, planner, belief, MCTSDPW, DPWConfig, model, cfg = _planner(preset, n, W, B, descent, mode, growth)
    base_rss = _rss_mib()
    out = dict(preset=preset, n=n, W=W, B=B, descent=descent, mode=mode, compiled=compiled, growth=growth)
    # calibration: a few waves at the same B and W (also warms the kernels up, and compiles)
    n_cal = min(n, max(2 * W, 20))
    cal = MCTSDPW(model, cfg.replace(n_iterations=n_cal))
    t = time.perf_counter()
    cal.plan(belief, generator=torch.Generator().manual_seed(999))  # first-call overheads (the compile)
    out["first_call_s"] = time.perf_counter() - t
    t = time.perf_counter()
    cal.plan(belief, generator=torch.Generator().manual_seed(998))
    est = (time.perf_counter() - t) / n_cal * n * 1.15  # per-iteration cost grows a little with tree size
    del cal
    out["est_s"] = est
    if est > max_call_s:
        out["skipped"] = f"skipped: est. {est:.0f} s"
        return out
    warm, reps = _repeats(est, quick)
    for k in range(warm):
        planner.plan(belief, generator=torch.Generator().manual_seed(1000 + k))
    times = []
    for k in range(reps):
        t = time.perf_counter()
        res = planner.plan(belief, generator=torch.Generator().manual_seed(k))
        times.append(time.perf_counter() - t)
    med = statistics.median(times)
    out.update(call_ms=1e3 * med, tree_ms=1e3 * med / B, warm=warm, reps=reps,
               peak_mib=_rss_mib() - base_rss, base_mib=base_rss,
               tree_size=float(res.info["tree_size"].double().mean()))
    if est < 60:
        out.update(_shares(planner, belief, torch))
    return out


def _shares(planner, belief, torch) -> dict:
    """One instrumented call: shares of descents, roll-out, expansion (less its roll-out) and the rest. With the
    compiled steps and the position controller, G and the roll-outs from the new children are one call
    (``_expand_rollout_compiled``): that call counts as roll-out (it is mostly the roll-out's steps), so the
    expansion share is then the rest of ``_expand`` (proposals, tree writes)."""
    acc = {"descend": 0.0, "expand": 0.0, "rollout": 0.0, "expand_rollout_compiled": 0.0}
    orig = {k: getattr(planner, "_" + k) for k in acc}

    def wrap(k):
        def f(*a, **kw):
            t = time.perf_counter()
            r = orig[k](*a, **kw)
            acc[k] += time.perf_counter() - t
            return r
        return f

    for k in acc:
        setattr(planner, "_" + k, wrap(k))
    t = time.perf_counter()
    planner.plan(belief, generator=torch.Generator().manual_seed(77))
    total = time.perf_counter() - t
    for k in acc:
        delattr(planner, "_" + k)
    rollout = acc["rollout"] + acc["expand_rollout_compiled"]
    expand = acc["expand"] - min(rollout, acc["expand"])  # roll-outs run inside _expand (and once for the root)
    return dict(share_descend=acc["descend"] / total, share_rollout=rollout / total, share_expand=expand / total,
                share_rest=max(0.0, 1 - (acc["descend"] + acc["expand"] + max(0.0, rollout - acc["expand"])) / total))


def run_compile_times() -> dict:
    """The numba kernel's first use in fresh processes: an empty cache (cold), then the same cache (warm)."""
    import tempfile
    code = ("import time, torch, torchbamdp; t = time.perf_counter(); "
            "from torchbamdp.planners._descent_numba import warm_up; warm_up(); print(time.perf_counter() - t)")
    out = {}
    with tempfile.TemporaryDirectory() as d:
        env = dict(os.environ, NUMBA_CACHE_DIR=d, PYTHONPATH=str(ROOT))
        for k in ("cold", "warm"):
            p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT)
            out[k + "_s"] = float(p.stdout.strip().splitlines()[-1]) if p.returncode == 0 else None
    return out


def run_inductor_compile_times() -> dict:
    """The compiled steps' first use in fresh processes (TORCHBAMDP_COMPILE=1): an empty inductor cache (cold:
    trace, compile, write the cache), then the same cache (warm: dynamo still traces, inductor's code is
    loaded). Times the first plan call of a small 1D belief planner (belief step graph), then of a planar
    state-roll-out planner in the same process (planar belief graph for the expansion + state graph)."""
    import tempfile
    code = ("import time, os, torch; torch.set_num_threads(1); import torchbamdp as tb; "
            "from torchbamdp.planners import DPWConfig, MCTSDPW; out = []\n"
            "for name, mk, mode in (('double-integrator', DPWConfig.paper_1d, 'belief'), "
            "('planar-manipulation', DPWConfig.paper_planar, 'state')):\n"
            "    sc = tb.default_scenario(name); pl = MCTSDPW(sc.make_model(), mk(n_iterations=40, "
            "simulations_in_flight=10, rollout_mode=mode))\n"
            "    t = time.perf_counter(); pl.plan(sc.initial_belief(4), generator=torch.Generator().manual_seed(0))\n"
            "    out.append(time.perf_counter() - t)\n"
            "print(*out)")
    out = {}
    with tempfile.TemporaryDirectory() as d:
        env = dict(os.environ, TORCHINDUCTOR_CACHE_DIR=d, TORCHBAMDP_COMPILE="1", PYTHONPATH=str(ROOT))
        for k in ("cold", "warm"):
            p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT)
            vals = p.stdout.strip().splitlines()[-1].split() if p.returncode == 0 and p.stdout.strip() else []
            out[k] = [float(v) for v in vals] if len(vals) == 2 else None
    return out


def _load_seq():
    spec = importlib.util.spec_from_file_location("sequential_dpw", HERE / "sequential_dpw.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["sequential_dpw"] = mod
    spec.loader.exec_module(mod)
    return mod


def run_seq(spec: str, quick: bool, max_call_s: float) -> dict:
    import numpy as np
    preset, n = spec.split(":")
    n = int(n)
    sq = _load_seq()
    p = sq.PRESETS[preset]

    def call(n_it, seed):
        t = time.perf_counter()
        sq.plan(preset, np.array(p["mean"], dtype=float), p["cov"], n_iterations=n_it, depth=20, c=p["c"],
                gain=p["gain"], sigma=p["sigma"], gamma=0.99, rng=np.random.default_rng(seed))
        return time.perf_counter() - t

    n_cal = min(n, 50)
    call(n_cal, 999)
    est = call(n_cal, 998) / n_cal * n * 1.15
    out = dict(preset=preset, n=n, est_s=est)
    if est > max_call_s:
        out["skipped"] = f"skipped: est. {est:.0f} s"
        return out
    warm, reps = _repeats(est, quick)
    for k in range(warm):
        call(n, 1000 + k)
    times = [call(n, k) for k in range(reps)]
    out.update(call_ms=1e3 * statistics.median(times), warm=warm, reps=reps)
    return out


def run_split(preset: str, n: int, W: int, B: int) -> str:
    """Instrument one plan call: time in the expansion G, in the roll-outs, and the rest (descents)."""
    torch, planner, belief, *_ = _planner(preset, n, W, B)
    planner.plan(belief, generator=torch.Generator().manual_seed(5))  # warm-up
    acc = {"expand_G": 0.0, "rollout": 0.0, "rollout_G": 0.0, "n_expand": 0, "n_rollout_G": 0, "rows": 0}
    gen, roll = planner.mdp._generate, planner._rollout
    in_roll = [False]

    def g(mean, cov, u, rng, tag):
        t = time.perf_counter()
        r = gen(mean, cov, u, rng, tag)
        dt = time.perf_counter() - t
        if in_roll[0]:
            acc["rollout_G"] += dt
            acc["n_rollout_G"] += 1
        else:
            acc["expand_G"] += dt
            acc["n_expand"] += 1
            acc["rows"] = mean.shape[0]
        return r

    def ro(*a, **k):
        in_roll[0] = True
        t = time.perf_counter()
        r = roll(*a, **k)
        acc["rollout"] += time.perf_counter() - t
        in_roll[0] = False
        return r

    planner.mdp._generate, planner._rollout = g, ro
    t = time.perf_counter()
    planner.plan(belief, generator=torch.Generator().manual_seed(0))
    total = time.perf_counter() - t
    planner.mdp._generate, planner._rollout = gen, roll
    waves = acc["n_expand"]
    batched = acc["expand_G"] + acc["rollout"]
    desc = total - batched
    n_desc = n  # one descent (over all B trees in lockstep) per simulation
    # one bare G call on B rows (what a descent would cost if it called G itself) for scale
    from torchbamdp.random import RowRNG
    rng = RowRNG.from_generator(torch.Generator().manual_seed(3), B)
    u = torch.zeros(B, planner.model.u_dim, dtype=belief.dtype)
    gen(belief.mean, belief.cov, u, rng, (77,))
    reps = 20
    t = time.perf_counter()
    for i in range(reps):
        gen(belief.mean, belief.cov, u, rng, (77, i))
    g_b = (time.perf_counter() - t) / reps
    rows = acc["rows"]
    Rg = RowRNG.from_generator(torch.Generator().manual_seed(3), rows)
    mr = belief.mean[:1].expand(rows, -1).clone()
    cr = belief.cov[:1].expand(rows, -1, -1).clone()
    ur = torch.zeros(rows, planner.model.u_dim, dtype=belief.dtype)
    t = time.perf_counter()
    for i in range(reps):
        gen(mr, cr, ur, Rg, (78, i))
    g_r = (time.perf_counter() - t) / reps
    return (f"{preset} n={n} W={W} B={B}: one call {1e3 * total:.0f} ms, {waves} waves of {W} simulations; "
            f"per wave {1e3 * total / waves:.1f} ms = descents+bookkeeping {1e3 * desc / waves:.1f} ms "
            f"({100 * desc / total:.0f}%, {1e3 * desc / n_desc:.2f} ms per descent over B trees, "
            f"{1e3 * desc / n_desc / planner.config.depth:.3f} ms per tree level) "
            f"+ batched expansion G {1e3 * acc['expand_G'] / waves:.1f} ms "
            f"+ roll-out {1e3 * acc['rollout'] / waves:.1f} ms "
            f"(of which G {1e3 * acc['rollout_G'] / waves:.1f} ms, {acc['n_rollout_G'] // waves} steps) "
            f"on {rows} rows; bare G: {1e3 * g_b:.2f} ms on B={B} rows, {1e3 * g_r:.2f} ms on {rows} rows")


def _child(args: list[str], timeout: float) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve())] + args
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    except subprocess.TimeoutExpired:
        return {"skipped": f"timed out after {timeout:.0f} s"}
    for line in p.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    return {"skipped": f"failed (rc {p.returncode}): {p.stderr.strip().splitlines()[-1:] if p.stderr else ''}"}


def _fmt(x, spec=".2f"):
    return "—" if x is None else format(x, spec)


def run_compiled_rollout(spec: str, repeats: int) -> dict:
    """Eager vs compiled belief roll-out (``TORCHBAMDP_COMPILE``) in this process, interleaved: ms per tree-step
    of the whole plan call and of its ``_rollout`` calls, the first compiled call's time (the compile, cold or
    from the inductor cache), and whether both plans chose the same action."""
    preset, n, W, B = spec.split(":")[:4]
    n, W, B = int(n), int(W), int(B)
    torch, planner, belief, *_ = _planner(preset, n, W, B, "auto", "belief")
    acc = {"t": 0.0}
    ro = planner._rollout

    def timed(*a, **k):
        t = time.perf_counter()
        try:
            return ro(*a, **k)
        finally:
            acc["t"] += time.perf_counter() - t

    planner._rollout = timed

    def one(flag: str, seed: int):
        os.environ["TORCHBAMDP_COMPILE"] = flag
        acc["t"] = 0.0
        t = time.perf_counter()
        res = planner.plan(belief, generator=torch.Generator().manual_seed(seed))
        return time.perf_counter() - t, acc["t"], res

    one("0", 99)  # eager warm-up
    t = time.perf_counter()
    os.environ["TORCHBAMDP_COMPILE"] = "1"
    planner._compiled_rollout()
    first = one("1", 99)[0]
    first_s = time.perf_counter() - t
    rows = {"0": [], "1": []}
    same = True
    for k in range(repeats):
        got = {}
        for flag in ("0", "1"):
            tot, rol, res = one(flag, k)
            rows[flag].append((tot, rol))
            got[flag] = res
        same &= bool(torch.allclose(got["0"].action, got["1"].action, rtol=0, atol=1e-9))
    med = {f: (statistics.median(r[0] for r in v), statistics.median(r[1] for r in v)) for f, v in rows.items()}
    return dict(spec=spec, repeats=repeats, first_compiled_call_s=first_s, first_plan_s=first,
                eager_tree_ms=1e3 * med["0"][0] / B, compiled_tree_ms=1e3 * med["1"][0] / B,
                eager_rollout_tree_ms=1e3 * med["0"][1] / B, compiled_rollout_tree_ms=1e3 * med["1"][1] / B,
                rollout_speedup=med["0"][1] / med["1"][1], plan_speedup=med["0"][0] / med["1"][0],
                same_actions=same)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--one", help="preset:n:W:B, run in this process and print a RESULT line")
    ap.add_argument("--seq", help="preset:n, sequential numpy, print a RESULT line")
    ap.add_argument("--split", action="store_true", help="only the wave-split instrumentation")
    ap.add_argument("--compile-times", action="store_true", help="numba kernel cold / warm first use")
    ap.add_argument("--inductor-compile-times", action="store_true",
                    help="compiled steps (TORCHBAMDP_COMPILE=1): cold / warm first plan call in fresh processes")
    ap.add_argument("--quick", action="store_true", help="at most 1 timed call (+1 warm-up under 10 s)")
    ap.add_argument("--max-call-s", type=float, default=150.0, help="skip a configuration estimated above this")
    ap.add_argument("--budget-s", type=float, default=720.0, help="skip what would end past this total wall time")
    ap.add_argument("--compiled-rollout", metavar="PRESET:N:W:B", nargs="?", const="1d:2000:100:30",
                    help="eager vs compiled belief roll-out side by side in one process (default 1d:2000:100:30)")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved repeats of --compiled-rollout")
    args = ap.parse_args(argv)
    if args.compiled_rollout:
        print(json.dumps(run_compiled_rollout(args.compiled_rollout, args.repeats)), flush=True)
        return 0
    if args.one:
        print("RESULT " + json.dumps(run_one(args.one, args.quick, args.max_call_s)), flush=True)
        return 0
    if args.seq:
        print("RESULT " + json.dumps(run_seq(args.seq, args.quick, args.max_call_s)), flush=True)
        return 0
    if args.compile_times:
        print(json.dumps(run_compile_times()))
        return 0
    if args.inductor_compile_times:
        print(json.dumps(run_inductor_compile_times()))
        return 0
    if args.split:
        torch = _torch()
        for spec in [("1d", 2000, 100, 30), ("planar", 100, 25, 30)]:
            print(run_split(*spec), flush=True)
        return 0

    torch = _torch()
    import platform
    cmd = "python " + " ".join([os.path.relpath(__file__, ROOT)] + (argv if argv is not None else sys.argv[1:]))
    print(f"command: cd {ROOT} && {cmd}")
    from torchbamdp.runtime import malloc_library
    print(f"machine: torch {torch.__version__}, torch threads {torch.get_num_threads()}, "
          f"{os.cpu_count()} CPUs, {platform.processor() or platform.machine()}, python {platform.python_version()}, "
          f"malloc {malloc_library()} (rows run in subprocesses with this environment)", flush=True)
    t0 = time.perf_counter()
    flags = ["--quick"] if args.quick else []
    flags += ["--max-call-s", str(args.max_call_s)]

    def left():
        return args.budget_s - (time.perf_counter() - t0)

    seq = {}
    for preset, n in SEQ:
        r = _child(["--seq", f"{preset}:{n}"] + flags, timeout=max(30.0, min(left(), 400.0)))
        seq[(preset, n)] = r
        print(f"  seq {preset} n={n}: {r}  [{time.perf_counter() - t0:.0f} s]", flush=True)

    comp = run_compile_times()
    print(f"  numba descent kernel, first use in a fresh process: cold (empty cache) {comp['cold_s']} s, "
          f"warm (cached) {comp['warm_s']} s", flush=True)
    ind = run_inductor_compile_times()
    fmt = lambda v: "failed" if v is None else f"1D belief {v[0]:.1f} s, then planar state {v[1]:.1f} s"  # noqa: E731
    print(f"  compiled steps (TORCHBAMDP_COMPILE=1), first plan call in a fresh process: cold (empty inductor "
          f"cache) {fmt(ind['cold'])}; warm (cached) {fmt(ind['warm'])}  [{time.perf_counter() - t0:.0f} s]",
          flush=True)
    rows = []
    for preset, n, W, B, descent, mode, compiled in CONFIGS:
        key = (preset, n, W, B, descent, mode, compiled)
        if left() < 20:
            r = {"skipped": "skipped: total budget spent"}
        else:
            r = _child(["--one", f"{preset}:{n}:{W}:{B}:{descent}:{mode}:{'compiled' if compiled else 'eager'}"]
                       + flags, timeout=max(20.0, min(left(), 500.0)))
        rows.append((key, r))
        print(f"  {preset} n={n} W={W} B={B} {descent} {mode} {'compiled' if compiled else 'eager'}: {r}  "
              f"[{time.perf_counter() - t0:.0f} s]", flush=True)

    split_lines = []
    if left() > 60:
        p = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--split"], capture_output=True,
                           text=True, cwd=ROOT, timeout=max(30.0, left()))
        split_lines = p.stdout.strip().splitlines() or [f"split failed: {p.stderr.strip()[-300:]}"]

    print()
    print("| preset | n | W | B | descent | roll-out | steps | ms per tree-step (median) | total ms per call "
          "| timed calls (+warm-up) | first call s | peak MiB | shares descents / roll-out / expansion / rest "
          "| seq numpy ms per tree (B=1) | speed-up seq/batched |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for (preset, n, W, B, descent, mode, compiled), r in rows:
        s = seq.get((preset, n), {})
        s_ms = s.get("call_ms")
        s_txt = _fmt(s_ms, ".1f") if s_ms is not None else s.get("skipped", "—")
        head = f"| {preset} | {n} | {W} | {B} | {descent} | {mode} | {'compiled' if compiled else 'eager'} |"
        if "skipped" in r:
            print(f"{head} {r['skipped']} | — | — | — | — | — | {s_txt} | — |")
            continue
        ratio = f"{s_ms / r['tree_ms']:.1f}x" if s_ms is not None else "—"
        sh = ("{:.0f} / {:.0f} / {:.0f} / {:.0f} %".format(*(100 * r[k] for k in (
            "share_descend", "share_rollout", "share_expand", "share_rest"))) if "share_descend" in r else "—")
        print(f"{head} {r['tree_ms']:.2f} | {r['call_ms']:.0f} | {r['reps']} (+{r['warm']}) "
              f"| {r.get('first_call_s', float('nan')):.1f} | {r['peak_mib']:.0f} | {sh} | {s_txt} | {ratio} |")
    print()
    print("sequential numpy (scripts/sequential_dpw.py, B=1): " + "; ".join(
        f"{p} n={n}: " + (f"{v['call_ms']:.0f} ms per call ({v['reps']} timed, +{v['warm']} warm-up)"
                          if "call_ms" in v else v.get("skipped", "?")) for (p, n), v in seq.items()))
    print("peak MiB = ru_maxrss at the end - ru_maxrss after imports/model/belief, in a fresh process per row")
    if split_lines:
        print()
        print("wave split (one instrumented plan call, after a warm-up):")
        for line in split_lines:
            print("  " + line)
    print(f"\ntotal wall time {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
