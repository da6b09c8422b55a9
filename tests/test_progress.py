"""Progress reports: rates and ETAs without the first (compiling) step, a compile note, plain lines without a
terminal, and the reproduction report's caveat on ratios to the paper. No wall-clock timing: a fake clock."""

import io
import re

import pytest

from torchbamdp.progress import LINE_SECONDS, CompileNote, Progress, compile_note, terminal_columns


class Clock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def test_bar_rate_and_eta_leave_the_compiling_first_step_out():
    clock, out = Clock(), io.StringIO()
    p = Progress(100, "mcts x1", mode="bar", file=out, clock=clock, note=CompileNote("compiling the roll-out step"))
    assert "\rmcts x1: compiling the roll-out step\n" in out.getvalue()  # its own line above the bar
    assert p.bar.postfix == "compiling"  # shown while the first step runs
    clock.t += 200.0  # the first step compiles for 200 s
    p.update()
    for _ in range(9):  # then 1 s per step
        clock.t += 1.0
        p.update()
    fd = p.bar.format_dict
    assert fd["n"] == 10 and fd["initial"] == 1 and fd["elapsed"] == pytest.approx(9.0)
    assert fd["rate"] == pytest.approx(1.0)  # 90 steps left: ETA 90 s
    line = p.bar.format_meter(**fd)
    assert "<01:30" in line and "first step 200 s (compiling)" in line
    p.close()
    # what tqdm alone is told by the same clock: after a 200 s step and a 1 s one, its smoothed rate gives an
    # ETA of hours; ours is the 98 s left at 1 s per step
    from tqdm import tqdm

    clock.t = 1000.0
    raw = tqdm(total=100, file=io.StringIO(), mininterval=0.2)
    raw._time = clock
    raw.start_t = raw.last_print_t = clock()
    ours = Progress(100, "x", mode="bar", file=io.StringIO(), clock=clock)
    for dt in (200.0, 1.0):
        clock.t += dt
        raw.update()
        ours.update()
    assert 98 / raw.format_dict["rate"] > 3600
    assert 98 / ours.bar.format_dict["rate"] == pytest.approx(98.0)
    raw.close()
    ours.close()


def test_lines_without_a_terminal_every_tenth_and_every_30_s():
    clock, out = Clock(), io.StringIO()  # StringIO is not a TTY: plain lines
    p = Progress(50, "run", file=out, clock=clock, note=CompileNote("compiling (x)"))
    assert p.mode == "lines" and p.bar is None
    clock.t += 120.0
    p.update()
    for _ in range(49):
        clock.t += 2.0
        p.update()
    p.close()
    lines = out.getvalue().splitlines()
    assert lines[0] == "run: compiling (x)"
    assert lines[1].startswith("run: 1/50 steps (2%), elapsed 02:00 [first step 120 s (compiling)]")
    # then one line per tenth (every 5 steps = 10 s, below 30 s): 5, 10, ..., 50
    counts = [int(re.match(r"run: (\d+)/50", x).group(1)) for x in lines[1:]]
    assert counts == [1, 5, 10, 15, 20, 25, 30, 35, 40, 45, 50]
    assert "0.5 step/s, ETA 01:30" in lines[2]  # 4 steps in 8 s after the first; 45 left
    assert lines[-1].startswith("run: 50/50 steps (100%), elapsed 03:38, 0.5 step/s, ETA 00:00")

    slow, out = Clock(), io.StringIO()
    p = Progress(1000, "sweep", file=out, clock=slow)
    for _ in range(120):  # 5 s a step: a tenth (100 steps) takes 500 s, so the 30 s rule speaks in between
        slow.t += 5.0
        p.update()
    stamps = [int(re.match(r"sweep: (\d+)/1000", x).group(1)) for x in out.getvalue().splitlines()]
    # the first step, then every 6 steps (30 s) and the tenth at 100, from which the 30 s count restarts
    assert stamps == [1, 7, 13, 19, 25, 31, 37, 43, 49, 55, 61, 67, 73, 79, 85, 91, 97, 100, 106, 112, 118]
    assert LINE_SECONDS == 30.0
    # without first_apart (a bar made after its slow first unit) the rate counts from the start
    clock, out = Clock(), io.StringIO()
    p = Progress(4, "reproduce", unit="task", file=out, clock=clock, first_apart=False)
    clock.t += 10.0
    p.update()
    assert out.getvalue() == "reproduce: 1/4 tasks (25%), elapsed 00:10, 0.1 task/s, ETA 00:30\n"


class _TTY(io.StringIO):
    def isatty(self):
        return True

    def fileno(self):
        return 2


def test_zero_width_terminal_gets_lines(monkeypatch):
    import os

    monkeypatch.setattr(os, "get_terminal_size", lambda fd: os.terminal_size((0, 0)))  # a pty without a size
    assert terminal_columns(_TTY()) == 0
    assert Progress(10, "x", file=_TTY()).mode == "lines"
    monkeypatch.setattr(os, "get_terminal_size", lambda fd: os.terminal_size((80, 24)))
    p = Progress(10, "x", file=_TTY())
    assert p.mode == "bar"
    p.close()
    assert terminal_columns(io.StringIO()) is None


def test_compile_note_cold_then_warm(monkeypatch, tmp_path):
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("TORCHBAMDP_COMPILE", "0")
    assert compile_note("mcts", "double-integrator") is None
    monkeypatch.setenv("TORCHBAMDP_COMPILE", "1")
    assert compile_note("mpc", "double-integrator") is None  # only MCTS compiles
    cold = compile_note("mcts", "double-integrator")
    assert not cold.warm and "first time on this machine" in cold.text and "up to" in cold.text
    assert cold.marker.parent == tmp_path / "torchbamdp"
    p = Progress(3, "x", file=io.StringIO(), note=cold, clock=Clock())
    assert not cold.marker.exists()
    p.update()  # the first step done: the graphs are in the cache
    assert cold.marker.exists()
    warm = compile_note("mcts", "double-integrator")
    assert warm.warm and "first time" not in warm.text and "inductor's cache holds it: about 15-30 s" in warm.text
    assert not compile_note("mcts", "planar-manipulation").warm  # other graphs


def test_run_without_a_terminal_reports_lines(capsys):
    from torchbamdp.cli import main

    assert main(["run", "--planner", "rollout", "--steps", "20", "--trials", "1", "--no-record"]) == 0
    err = [x for x in capsys.readouterr().err.splitlines() if x.startswith("rollout x1: ")]
    assert err[0].startswith("rollout x1: 1/20 steps (5%)") and err[-1].startswith("rollout x1: 20/20 steps (100%)")
    assert len(err) == 11  # the first step, then every tenth


def test_quick_report_marks_its_ratios_not_comparable():
    import torchbamdp as tb
    from torchbamdp.executors import PlannerSpec
    from torchbamdp.reproduce import Case, Experiment, render_report, render_section, summarize_rows

    base = tb.default_scenario().replace(steps=20)
    exp = Experiment("tiny", "process1D", "a tiny check", (Case(base, "process_noise_std", 0.1),),
                     (PlannerSpec("MPC", "mpc", paper_label="MPC"),), (), xlabel="sigma")
    rows = [{"case": 0, "planner": "MPC", "trial": t, "total_reward": v, "ms_per_step": 1.0, "update_failures": 0,
             "mpc_fallbacks": 0} for t, v in enumerate((-100.0, -200.0, -300.0))]
    summ = summarize_rows(exp, rows, paper=tb.plots.paper_results())
    full = render_section(exp, summ, [], seconds=1.0, tasks=1, steps=100)
    assert "| 0.01 |" in full and "not comparable" not in full.lower()
    quick = render_section(exp, summ, [], seconds=1.0, tasks=1, steps=20, quick=True)
    assert "| ours / paper* |" in quick and "| 0.01* |" in quick
    assert "*Not comparable to the paper: these trials have 20 steps, the paper's totals are sums over 100" in quick
    assert "--quick runs MCTS with fewer iterations" in quick
    head = render_report([quick], settings={"steps": 20, "quick": True, "command": "x"}, wall_s=1.0, times={},
                         revision="abc")
    assert "**The ratios ours / paper are not comparable** (these trials have 20 steps" in head
    assert "not comparable" not in render_report([full], settings={"steps": 100, "quick": False}, wall_s=1.0,
                                                 times={}, revision="abc")
