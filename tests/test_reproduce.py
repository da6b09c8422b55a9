"""The reproduction: paired statistics against known answers, the MPC quirks, tasks and resumption, the report,
Ray against the local executor (optional extra), and the --quick run (slow)."""

import csv
import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch

import torchbamdp as tb
from torchbamdp.analysis import mean_sem, paired_difference
from torchbamdp.executors import PARTIAL, PlannerSpec, run_task
from torchbamdp.planners.mpc import MPC, MPCConfig
from torchbamdp.reproduce import (EXPERIMENTS, PAPER_EXPERIMENTS, Case, Experiment, build_tasks, experiment,
                                  paired_rows, quick, render_section, reproduce, summarize_rows)

TIMING = ("ms_per_step", "task_s")


# ----- statistics -------------------------------------------------------------------------------------------

def test_paired_t_test_against_the_closed_form_for_three_degrees_of_freedom():
    a = [1.0, 2.0, 3.0, 4.0]
    b = [0.0, 0.0, 1.0, 1.0]  # d = 1, 2, 2, 3: mean 2, sd sqrt(2/3), se sqrt(1/6)
    st = paired_difference(a, b)
    se = math.sqrt(1 / 6)
    t = 2 / se
    # Student t with 3 d.o.f.: P(|T| > t) = 1 - (2/pi) (theta + sin(theta) cos(theta)), theta = atan(t/sqrt(3))
    th = math.atan(t / math.sqrt(3))
    p = 1 - (2 / math.pi) * (th + math.sin(th) * math.cos(th))
    assert st.n == 4 and st.diff == pytest.approx(2.0) and st.se == pytest.approx(se)
    assert st.t == pytest.approx(t) and st.p_value == pytest.approx(p, rel=1e-9)
    assert st.mean_a == pytest.approx(2.5) and st.mean_b == pytest.approx(0.5)
    # the bootstrap interval of the mean of {1, 2, 2, 3} lies within the sample's range and holds the mean
    assert 1.0 <= st.ci_low < 2.0 < st.ci_high <= 3.0
    assert paired_difference(b, a).diff == pytest.approx(-2.0)
    assert paired_difference(b, a).p_value == pytest.approx(p, rel=1e-9)


def test_bootstrap_interval_is_reproducible_and_matches_the_normal_interval_for_large_samples():
    g = torch.Generator().manual_seed(5)
    d = torch.randn(400, generator=g, dtype=torch.float64).numpy() * 3.0 + 1.0
    b = np.zeros_like(d)
    s1 = paired_difference(d, b, generator=torch.Generator().manual_seed(1))
    s2 = paired_difference(d, b, generator=torch.Generator().manual_seed(1))
    assert (s1.ci_low, s1.ci_high) == (s2.ci_low, s2.ci_high)
    # percentile bootstrap of a mean: ~ mean +- 1.96 se for n = 400
    assert s1.ci_low == pytest.approx(s1.diff - 1.96 * s1.se, abs=0.15 * s1.se)
    assert s1.ci_high == pytest.approx(s1.diff + 1.96 * s1.se, abs=0.15 * s1.se)
    const = paired_difference([5.0, 6.0, 7.0], [4.0, 5.0, 6.0])  # every difference 1
    assert const.ci_low == const.ci_high == pytest.approx(1.0) and const.se == 0 and math.isnan(const.p_value)
    one = paired_difference([1.0], [0.0])
    assert one.diff == 1.0 and math.isnan(one.se) and math.isnan(one.p_value)
    m, se = mean_sem([1.0, 2.0, 3.0])
    assert m == 2.0 and se == pytest.approx(1 / math.sqrt(3))


def test_paired_difference_rejects_unpaired_or_bad_input():
    with pytest.raises(ValueError, match="same non-zero length"):
        paired_difference([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="finite"):
        paired_difference([1.0, math.nan], [1.0, 2.0])
    with pytest.raises(ValueError, match="n_boot"):
        paired_difference([1.0, 2.0], [1.0, 2.0], n_boot=3)


# ----- MPC quirks of the paper's code -----------------------------------------------------------------------

def test_mpc_swapped_initial_state_plans_from_the_exchanged_estimate():
    sc = tb.default_scenario()
    model = sc.make_model()
    b = sc.initial_belief(2)
    mean = b.mean.clone()
    mean[:, 0], mean[:, 1] = torch.tensor([2.0, -1.0]), torch.tensor([10.0, 4.0])  # (v, p)
    swapped = mean.clone()
    swapped[:, 0], swapped[:, 1] = mean[:, 1], mean[:, 0]
    quirk = MPC(model, MPCConfig(swap_initial_state=True)).plan(tb.Belief(mean, b.cov))
    plain_mpc = MPC(model)
    plain = plain_mpc.plan(tb.Belief(swapped, b.cov))
    torch.testing.assert_close(quirk.action, plain.action, atol=1e-5, rtol=0)
    assert not torch.allclose(quirk.action, plain_mpc.plan(tb.Belief(mean, b.cov)).action, atol=1e-3)
    with pytest.raises(ValueError, match="swap_initial_state"):
        MPCConfig(swap_initial_state=1)


def test_mpc_terminal_constraint_reaches_the_goal_or_falls_back_when_infeasible():
    sc = tb.default_scenario()
    model = sc.make_model()
    b = sc.initial_belief(1)  # (v, p) = (0, 10), m_hat = 5
    mpc = MPC(model, MPCConfig(horizon=30, terminal_constraint=True))
    res = mpc.plan(b)
    assert res.info["status"] == ["optimal"]
    x = mpc._vars[0].value
    assert np.abs(x[-1]).max() < 1e-6  # x_H = 0
    # 2 steps at |u| <= 300, m = 5 cannot move the mass 10 m: infeasible, the fallback acts
    short = MPC(model, MPCConfig(horizon=2, terminal_constraint=True)).plan(b)
    assert bool(short.info["fallback"][0]) and short.info["status"][0] != "optimal"
    assert float(short.action[0, 0]) == pytest.approx(-40.0)  # the roll-out fallback, -4 p_hat


# ----- catalogue, tasks, resumption and the report ----------------------------------------------------------

def test_catalogue_uses_the_papers_settings_and_pairs_every_planner_on_the_same_trials():
    assert set(PAPER_EXPERIMENTS) <= set(EXPERIMENTS)
    e = experiment("1d-process-noise")
    assert [round(c.x, 4) for c in e.cases] == [0.0316, 0.1, 0.3162, 1.0, 2.2361]
    assert [s.label for s in e.planners] == ["MPC", "MCTS n=2000"]
    assert all(c.scenario == tb.Scenario().replace(process_noise_std=c.x) for c in e.cases)  # the paper's EKF on m
    voi = experiment("value-of-information")
    assert len(voi.cases) == 27 and {float(c.scenario.make_model().u_max) for c in voi.cases} == {30.0, 100.0, 300.0}
    m1 = experiment("1d-mass-uncertainty")
    assert all(c.scenario.process_noise_std == pytest.approx(math.sqrt(3.0)) for c in m1.cases)
    assert [c.scenario.param_std[0] for c in m1.cases] == pytest.approx([c.x for c in m1.cases])
    assert [s.label for s in experiment("pm-mass-uncertainty").planners] == ["MPC", "MCTS n=10", "MCTS n=100"]
    tasks = build_tasks(e, trials=30, steps=100, seed=7, chunk=8)
    assert len(tasks) == 5 * 2 * 4 and len({t.key for t in tasks}) == len(tasks)
    for ci in range(5):
        for spec in e.planners:
            ids = [i for t in tasks if t.case == ci and t.spec.label == spec.label for i in t.trial_ids]
            assert ids == list(range(30))
    assert {t.seed for t in tasks} == {7}
    q = quick(e)
    assert [s.label for s in q.planners] == ["MPC", "MCTS n=20"] and q.comparisons == (("MCTS n=20", "MPC"),)
    assert q.planners[1].paper_label == "MCTS n=2000" and len(q.cases) == 3
    with pytest.raises(ValueError, match="experiment"):
        experiment("fig-9")


def _tiny_experiment(sigmas=(0.1, 1.0), mpc=True):
    base = tb.default_scenario().replace(steps=4)
    cases = tuple(Case(base.replace(process_noise_std=s), "process_noise_std", s) for s in sigmas)
    specs = (PlannerSpec("MPC", "mpc", paper_label="MPC"),) * mpc + (
        PlannerSpec("rollout", "rollout"), PlannerSpec("MCTS n=4", "mcts", iterations=4, in_flight=2))
    return Experiment("tiny", "process1D", "a tiny check", cases, specs,
                      (("MCTS n=4", "MPC"), ("rollout", "MPC")), xlabel="sigma")


def _read(path: Path, drop=TIMING) -> list[dict]:
    with path.open() as fh:
        return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(fh)]


def test_named_sweeps_and_the_reproduction_use_the_x_values_and_settings_of_the_papers_table():
    import pandas as pd

    from torchbamdp.experiments import SWEEPS
    from torchbamdp.plots import data_file

    paper = pd.read_csv(data_file("paper_results.csv"))
    figures = {"1d-process-noise": "process1D", "1d-mass-uncertainty": "mass1D", "pm-process-noise": "process2D",
               "pm-mass-uncertainty": "mass2D"}
    for name, fig in figures.items():
        want = sorted(set(pd.to_numeric(paper.loc[paper.figure == fig, "x"]).round(6)))
        assert sorted(round(c.x, 6) for c in SWEEPS[name]().cases) == want, name
        assert sorted(round(c.x, 6) for c in experiment(name).cases) == want, name
    # the text's settings: mass1D at process noise variance 3.0, mass2D at process noise std 0.1
    for sweep_or_exp in (SWEEPS["1d-mass-uncertainty"](), experiment("1d-mass-uncertainty")):
        assert [c.scenario.process_noise_std for c in sweep_or_exp.cases] == pytest.approx([math.sqrt(3.0)] * 6)
    for sweep_or_exp in (SWEEPS["pm-mass-uncertainty"](), experiment("pm-mass-uncertainty")):
        assert [c.scenario.process_noise_std for c in sweep_or_exp.cases] == pytest.approx([0.1] * 7)


def test_experiment_figures_are_plain_figures_saved_as_png_and_pdf(tmp_path):
    from matplotlib.figure import Figure

    from torchbamdp.plots import experiment_figure, save_figure

    e = experiment("1d-l1-vs-l2")
    summary = [{"planner": s.label, "case": ci, "x": c.x, "mean_total_reward": -100.0 * (ci + 1), "sem": 5.0,
                "paper_mean": -90.0, "paper_sem": 1.0} for ci, c in enumerate(e.cases) for s in e.planners]
    fig = experiment_figure(e, summary, [])
    assert isinstance(fig, Figure) and len(fig.axes[0].patches) == 2 * len(summary)  # ours + the paper's outline
    paths = save_figure(fig, tmp_path / "figs", "rewardcomp")
    assert [p.suffix for p in paths] == [".png", ".pdf"] and all(p.stat().st_size > 1000 for p in paths)
    voi = experiment("value-of-information")
    paired = [{**c.extra, "diff": float(i), "se": 1.0, "p_value": 0.005 if i % 2 else 0.02}
              for i, c in enumerate(voi.cases)]
    hm = experiment_figure(voi, [], paired)
    assert len(hm.axes) == 4  # three measurement-noise panels and the colour bar
    texts = [t.get_text() for t in hm.axes[0].texts]
    assert len(texts) == 9 and sum("*" in t for t in texts) == 4  # p < 0.01 cells starred (not p = 0.02)


def test_reproduce_resumes_chunks_do_not_change_rows_and_no_partial_logs_remain(tmp_path):
    exp = _tiny_experiment((1.0,), mpc=False)  # (MPC's cvxpy compile is slow; MPC rows are checked with Ray)
    a = reproduce(tmp_path / "a", only=[exp], trials=3, steps=3, figures=False)
    assert a["ran"] == 2 and a["skipped"] == 0
    rows_a = _read(tmp_path / "a" / "tiny_trials.csv")
    assert len(rows_a) == 2 * 3
    # the same trials in chunks of 2 + 1 give the same rows (each trial has its own random streams)
    c = reproduce(tmp_path / "c", only=[exp], trials=3, steps=3, chunk=2, figures=False)
    assert c["ran"] == 4
    assert _read(tmp_path / "c" / "tiny_trials.csv", drop=TIMING + ("log",)) == \
        [{k: v for k, v in r.items() if k != "log"} for r in rows_a]
    # kill one task: its folder gone, a half-written .partial folder left behind; the rerun runs it alone
    task = build_tasks(exp, trials=3, steps=3, seed=0)[1]
    final = tmp_path / "a" / task.key
    for p in final.iterdir():
        p.unlink()
    final.rmdir()
    stale = final.with_name(final.name + PARTIAL + "dead")
    stale.mkdir()
    (stale / "trial_000.mcap").write_bytes(b"\x89MCAP0\r\nhalf")
    b = reproduce(tmp_path / "a", only=[exp], trials=3, steps=3, figures=False)
    assert b["ran"] == 1 and b["skipped"] == 1
    assert _read(tmp_path / "a" / "tiny_trials.csv") == rows_a
    logs = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a" / "logs").rglob("*.mcap"))
    assert len(logs) == 6 and not any(PARTIAL in str(p) for p in logs)
    assert all(tb.recording.read_run(tmp_path / "a" / p).complete for p in logs)
    with pytest.raises(ValueError, match="trials"):
        reproduce(tmp_path / "a", only=[exp], trials=4, steps=3, figures=False)


def test_summary_paired_table_and_report_hold_the_known_numbers():
    exp = _tiny_experiment()
    rows = []
    totals = {"MPC": [-100.0, -200.0, -300.0], "MCTS n=4": [-90.0, -180.0, -290.0], "rollout": [-1.0, -2.0, -3.0]}
    for ci in range(2):
        for lab, vals in totals.items():
            for t, v in enumerate(vals):
                rows.append({"case": ci, "planner": lab, "trial": t, "total_reward": v + ci, "ms_per_step": 1.0,
                             "update_failures": 0, "mpc_fallbacks": 0})
    paper = tb.plots.paper_results()
    summ = summarize_rows(exp, rows, paper=paper)
    mpc0 = next(r for r in summ if r["case"] == 0 and r["planner"] == "MPC")
    assert mpc0["mean_total_reward"] == pytest.approx(-200.0) and mpc0["sem"] == pytest.approx(100 / math.sqrt(3))
    assert mpc0["paper_mean"] == pytest.approx(-19007.11246279398)  # Fig. process1D, sigma 0.1, MPC
    assert mpc0["ratio_to_paper"] == pytest.approx(-200.0 / -19007.11246279398)
    assert math.isnan(next(r for r in summ if r["planner"] == "rollout")["paper_mean"])
    pr = paired_rows(exp, rows)
    p0 = next(r for r in pr if r["case"] == 0 and r["a"] == "MCTS n=4")
    # d = 10, 20, 10: mean 40/3, sd sqrt(100/3), se 10/3; p from the t distribution with 2 d.o.f.
    assert p0["diff"] == pytest.approx(40 / 3) and p0["se"] == pytest.approx(10 / 3)
    t = 4.0
    assert p0["p_value"] == pytest.approx(1 - t / math.sqrt(2 + t * t), rel=1e-9)  # 2 d.o.f. closed form
    text = render_section(exp, summ, pr, seconds=1.5, tasks=6)
    assert "| 0.1 | MPC | 3 | -200.0 +- 57.7 | -19007.1 +- 74.3 | 0.01 |" in text
    assert "| 0.1 | MCTS n=4 - MPC | 3 | 13.3 +- 3.3 |" in text and "Run time: 1.5 s over 6 tasks" in text


def test_run_task_returns_the_completed_rows_without_running_again(tmp_path):
    exp = _tiny_experiment()
    task = build_tasks(exp, trials=2, steps=3, seed=1)[0]
    rows = run_task(task, tmp_path)
    mtime = (tmp_path / task.key / "rows.json").stat().st_mtime_ns
    assert run_task(task, tmp_path) == rows
    assert (tmp_path / task.key / "rows.json").stat().st_mtime_ns == mtime
    assert [r["trial"] for r in rows] == [0, 1] and all(math.isfinite(r["total_reward"]) for r in rows)


# ----- Ray (optional extra) ---------------------------------------------------------------------------------

def _flaky_task(task, out):
    """Dies (like a lost worker) half-way through the first attempt of the first case's tasks (one per
    planner), then runs normally."""
    marker = Path(out) / f".attempted_{task.key.replace('/', '_')}"
    if task.case == 0 and task.trial_ids[0] == 0 and not marker.exists():
        marker.write_text("1")

        def die(t, rec):
            if t == 1:
                os._exit(1)
        return run_task(task, out, on_step=die)
    return run_task(task, out)


@pytest.mark.slow
def test_ray_gives_the_rows_of_a_local_run_and_retries_lost_tasks_without_duplicates(tmp_path):
    ray = pytest.importorskip("ray")
    from torchbamdp.executors import RayExecutor

    exp = _tiny_experiment()
    reproduce(tmp_path / "local", only=[exp], trials=3, steps=4, figures=False)
    try:
        root = Path(tb.__file__).parents[1]  # workers import this torchbamdp, and this module (_flaky_task)
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
                 runtime_env={"env_vars": {"PYTHONPATH": f"{root}{os.pathsep}{Path(__file__).parent}"}})
        r = reproduce(tmp_path / "ray", only=[exp], trials=3, steps=4, chunk=2, figures=False,
                      executor=RayExecutor(num_cpus=2))
        assert r["ran"] == 12
        f = reproduce(tmp_path / "flaky", only=[exp], trials=3, steps=4, chunk=2, figures=False,
                      executor=RayExecutor(task_fn=_flaky_task, max_retries=2))
        assert f["ran"] == 12
    finally:
        ray.shutdown()
    local = [{k: v for k, v in row.items() if k != "log"} for row in _read(tmp_path / "local" / "tiny_trials.csv")]
    assert len(list((tmp_path / "flaky").glob(".attempted_*"))) == 3  # three workers died mid-task
    for name in ("ray", "flaky"):
        assert _read(tmp_path / name / "tiny_trials.csv", drop=TIMING + ("log",)) == local
        logs = list((tmp_path / name / "logs").rglob("*.mcap"))
        assert len(logs) == 18 and not any(PARTIAL in str(p) for p in logs)
        assert all(tb.recording.read_run(p).complete for p in logs)


# ----- the whole --quick reproduction (slow) ----------------------------------------------------------------

@pytest.mark.slow
def test_quick_reproduction_writes_the_report_and_five_figures_with_numbers(tmp_path):
    from torchbamdp.cli import main

    assert main(["reproduce", "--quick", "--out", str(tmp_path)]) == 0
    report = (tmp_path / "report.md").read_text()
    for name in PAPER_EXPERIMENTS:
        assert f"## {name}" in report
        for ext in ("png", "pdf"):
            assert (tmp_path / "figures" / f"{name}.{ext}").stat().st_size > 1000
        summ = list(csv.DictReader((tmp_path / f"{name}.csv").open()))
        assert summ and all(math.isfinite(float(r["mean_total_reward"])) for r in summ)
        paired = list(csv.DictReader((tmp_path / f"{name}_paired.csv").open()))
        assert paired and all(math.isfinite(float(r["diff"])) for r in paired)
    assert "Git revision: `" in report and "scipy" in report and "paired t-test p" in report


def test_sweep_through_an_executor_gives_the_rows_of_the_plain_loop(tmp_path):
    from torchbamdp.executors import LocalExecutor
    from torchbamdp.experiments import load_sweep, run_sweep

    spec = tmp_path / "s.json"
    spec.write_text('{"name": "s", "swept": "process_noise_std", "values": [0.1, 1.0], "planners": ["mpc", "rollout"]}')
    sw = load_sweep(str(spec))
    plain = run_sweep(sw, trials=2, steps=3, out=tmp_path / "plain")
    viaex = run_sweep(sw, trials=2, steps=3, out=tmp_path / "ex", executor=LocalExecutor())
    keys = ("swept", "x", "planner", "trials", "mean_total_reward", "sem")
    assert [{k: r[k] for k in keys} for r in viaex] == [{k: r[k] for k in keys} for r in plain]
    assert len(list((tmp_path / "ex").glob("*.csv"))) == 1 and len(list((tmp_path / "ex").rglob("*.mcap"))) == 8
    # a sweep-wide filter and parameter form reach the executor's runs as they reach the plain loop's
    kw = dict(trials=2, steps=3, filter="ukf", param_form="mass")
    plain_ukf = run_sweep(sw, out=tmp_path / "plain_ukf", **kw)
    ex_ukf = run_sweep(sw, out=tmp_path / "ex_ukf", executor=LocalExecutor(), **kw)
    assert [{k: r[k] for k in keys} for r in ex_ukf] == [{k: r[k] for k in keys} for r in plain_ukf]
    assert [r["mean_total_reward"] for r in ex_ukf] != [r["mean_total_reward"] for r in viaex]
    from torchbamdp.recording import load_runs

    table = load_runs(tmp_path / "ex_ukf")
    assert set(table["filter.class"]) == {"UKF"}


def test_planner_options_reach_every_variant_of_their_kind_and_are_kept_in_the_manifest(tmp_path):
    from torchbamdp.reproduce import with_planner_options

    exp = _tiny_experiment((1.0,), mpc=True)
    ablation = PlannerSpec("no-learn", "mcts", iterations=4, in_flight=2, dpw={"learn_in_search": False})
    exp = Experiment(exp.name, exp.figure, exp.title, exp.cases, exp.planners + (ablation,), exp.comparisons)
    got = with_planner_options(exp, {"mcts": {"exploration": 30.0, "learn_in_search": True}, "mpc": {"horizon": 5}})
    specs = {s.label: s for s in got.planners}
    assert dict(specs["MCTS n=4"].dpw) == {"exploration": 30.0, "learn_in_search": True}
    assert dict(specs["no-learn"].dpw) == {"exploration": 30.0, "learn_in_search": False}  # the variant's own wins
    assert dict(specs["MPC"].mpc) == {"horizon": 5} and specs["rollout"] == exp.planners[1]
    with pytest.raises(ValueError, match="planner_options: planner 'rollout'"):
        with_planner_options(exp, {"rollout": {"kp": 1.0}})
    pw = {s.label: s for s in with_planner_options(experiment("planners"), {
        "pathwise-mpc": {"futures": 4, "learn_params": True}}).planners}  # PathwiseMPC fields live in `options`
    assert dict(pw["PathwiseMPC no-learn"].options) == {"futures": 4, "learn_params": False}
    made = pw["PathwiseMPC no-learn"].make(experiment("planners").cases[0].scenario)
    assert made.config.futures == 4 and made.mdp.learn_params is False
    small = _tiny_experiment((1.0,), mpc=False)
    a = reproduce(tmp_path / "a", only=[small], trials=2, steps=2, figures=False,
                  planner_options={"mcts": {"exploration": 30.0}})
    logs = sorted((tmp_path / "a" / "logs").rglob("*.mcap"))
    cfgs = [tb.recording.read_run(p).config["planner"] for p in logs]
    assert {c.get("exploration") for c in cfgs if c.get("class") == "MCTSDPW"} == {30.0}
    assert a["ran"] == 2
    with pytest.raises(ValueError, match="planner_options"):  # the folder was started with other options
        reproduce(tmp_path / "a", only=[small], trials=2, steps=2, figures=False)


def test_the_planners_experiment_pairs_each_belief_planner_with_its_information_ablation():
    from torchbamdp.executors import TUNED_GAINS
    from torchbamdp.reproduce import PLANNERS_PRIOR_STDS, PLANNERS_SIGMAS

    exp = experiment("planners")
    grid = {(c.extra["process_noise_std"], c.extra["initial_mass_std"]) for c in exp.cases}
    assert grid == {(s, m) for s in PLANNERS_SIGMAS for m in PLANNERS_PRIOR_STDS}
    for c in exp.cases:
        assert c.scenario.process_noise_std == c.extra["process_noise_std"]
        assert c.scenario.param_std == (c.extra["initial_mass_std"],)
    specs = {s.label: s for s in exp.planners}
    for a, b in exp.comparisons:
        assert a in specs and b in specs
    for label, s in specs.items():  # every belief planner's ablation differs from it in learning alone
        if s.planner in ("mcts", "pathwise-mpc") and not label.endswith("no-learn"):
            abl = specs[label + " no-learn"]
            assert (label, abl.label) in exp.comparisons and abl.rollout_gains == s.rollout_gains
            if s.planner == "mcts":
                assert {**s.dpw, "learn_in_search": False} == dict(abl.dpw)
            else:
                assert {**s.options, "learn_params": False} == dict(abl.options)
                assert abl.make(exp.cases[0].scenario).mdp.learn_params is False
    # the packaged gains: the tuned file nearest the case's noise, equal to the docs' copy
    pol = specs["policy"]
    for sigma, want in ((0.1, 0.1), (0.3, 0.1), (1.0, 1.0), (2.2, 1.0)):
        sc = exp.cases[0].scenario.replace(process_noise_std=sigma)
        got = pol.make(sc)
        ref = tb.tuning.load_policy(Path(__file__).parents[1] / "docs" / "gains" /
                                    f"1d_tuned-belief-feedback_sigma{want:g}.json", sc.make_model())
        assert got.config_dict() == ref.config_dict(), (sigma, TUNED_GAINS[want])


@pytest.mark.slow
def test_quick_planners_experiment_runs_and_reports_every_comparison(tmp_path):
    res = reproduce(tmp_path, only=["planners"], quick_mode=True, figures=False)
    paired = res["experiments"]["planners"]["paired"]
    assert len(paired) == len(experiment("planners").cases) * len(experiment("planners").comparisons)
