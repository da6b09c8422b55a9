"""A user's path through the library: own models end to end, seeds, logs that cannot be mixed up, atomic
recovery, packaged data, the CLI's surface (help, version, progress, inspect)."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import torchbamdp as tb
from torchbamdp.cli import main
from torchbamdp.examples import Pendulum
from torchbamdp.experiments import make_planner
from torchbamdp.planners import PositionController
from torchbamdp.recording import LogError, RecordingError, find_logs, load_runs, read_run, recover

ROOT = Path(__file__).resolve().parents[1]


def _cli(*argv, env=None, cwd=None, timeout=300):
    e = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
    return subprocess.run([sys.executable, "-m", "torchbamdp", *argv], capture_output=True, text=True, env=e,
                          cwd=cwd, timeout=timeout)


class _Zero:
    """A planner that always applies zero torque (the do-nothing baseline)."""

    def __init__(self, model):
        self.model = model

    def plan(self, belief, *, generator=None, row_ids=None):
        from torchbamdp.planners import PlanResult

        return PlanResult(torch.zeros(belief.mean.shape[0], self.model.u_dim, dtype=belief.mean.dtype), None, {})

    def config_dict(self):
        return {"class": "Zero"}


# ----- any Model end to end ---------------------------------------------------------------------------------


@pytest.mark.slow
def test_readme_python_quick_start_runs(tmp_path, capsys):
    code = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    assert code, "the README has no Python block"
    ns: dict = {}
    for block in code:  # in order, in one namespace, as a reader would paste them
        exec(compile(block, "README.md", "exec"), ns)
    out = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in out] == ["mpc", "mcts"]
    for line in out:
        assert np.isfinite(float(line.split()[1])) and read_run(line.split()[2]).complete


@pytest.mark.slow
def test_pendulum_runs_mpc_and_mcts_and_both_beat_doing_nothing(tmp_path):
    from torchbamdp.models import check_model
    from torchbamdp.plots import profile_labels

    check_model(Pendulum())
    sc = tb.default_scenario(Pendulum)
    model = sc.make_model()
    flt = sc.make_filter(model)  # the example's own filter (its scenario_defaults: the UKF) in the planner's G too
    runs = {name: tb.simulate(sc, planner, trials=3, steps=30, seed=5, record=tmp_path / name)
            for name, planner in (("zero", _Zero(model)), ("mpc", make_planner("mpc", model)),
                                  ("mcts", make_planner("mcts", model, iterations=40, filter=flt)))}
    assert torch.equal(runs["mpc"].states[:, 0], runs["mcts"].states[:, 0])  # paired: same true lengths
    zero = runs["zero"].total_reward
    # the undriven pendulum swings from theta = 1 rad through the bottom and back (1.5 s); MPC holds it nearer
    # the bottom on every paired trial, MCTS at n = 40 on average (measured with the UKF of the example's
    # scenario_defaults: zero -23.4, -25.3, -24.3; MCTS -23.5, -22.9, -22.5; MPC -7.4, -8.5, -10.5)
    assert bool((runs["mpc"].total_reward > zero).all()) and runs["mcts"].mean_total_reward > float(zero.mean())
    for name in ("mpc", "mcts"):  # the closed loop learns the length: prior std 0.3 -> a few centimetres
        assert bool((runs[name].covs[:, -1, 2, 2].sqrt() < 0.05).all())
    log = read_run(runs["mcts"].log_paths[0])
    assert log.config["model"]["class"] == "Pendulum" and log.config["scenario"]["model"].endswith(":Pendulum")
    assert profile_labels(log.config["model"])["labels"] == ["theta (position)", "omega (velocity)",
                                                             "torque (action)", "length estimate"]
    df = log.to_dataframe()
    assert {"true.length", "mean.length", "std.length", "u.torque"} <= set(df.columns) and len(df) == 31


def test_scenario_takes_an_instance_a_class_a_factory_or_an_import_path():
    from helpers import make_spring

    spring = make_spring()
    sc = tb.Scenario(model=spring, x0=(1.0, 0.0), param_mean=(2.0,), param_std=(0.5,))
    assert sc.make_model() is spring and sc.process_noise_std == pytest.approx(0.01)
    truth = sc.make_model(for_filter=False)
    assert truth is not spring and float(truth.param_drift_std.abs().max()) == 0.0
    assert float(spring.param_drift_std[0]) == pytest.approx(1e-3)  # the user's model is left as it was
    with pytest.raises(ValueError, match="scenario.process_noise_std: the model is an instance"):
        sc.replace(process_noise_std=0.5)
    seen = {}

    def factory(*, process_noise_std, reward, dtype):
        seen.update(noise=process_noise_std, reward=reward)
        return make_spring(process_noise_std=process_noise_std, reward=reward, dtype=dtype)

    fs = tb.Scenario(model=factory, x0=(1.0, 0.0), param_mean=(2.0,), param_std=(0.5,), process_noise_std=0.3,
                     reward="l2")
    m = fs.make_model()
    assert seen == {"noise": 0.3, "reward": "l2"} and float(m.process_noise_std[0]) == pytest.approx(0.3)
    assert tb.default_scenario(Pendulum) == tb.default_scenario("torchbamdp.examples.pendulum:Pendulum").replace(
        model=Pendulum)
    with pytest.raises(ValueError, match="scenario.x0: expected 2 values"):
        tb.Scenario(model=Pendulum, x0=(1.0, 2.0, 3.0), param_mean=(1.0,), param_std=(0.1,))
    with pytest.raises(ValueError, match="cannot import 'no_such_module:X'"):
        tb.Scenario(model="no_such_module:X")
    with pytest.raises(ValueError, match="wrap it with its prior"):
        tb.simulate(Pendulum(), PositionController(Pendulum()))


def test_cli_runs_a_model_given_as_an_import_path(capsys, tmp_path):
    assert main(["run", "--model", "torchbamdp.examples.pendulum:Pendulum", "--planner", "rollout", "--trials",
                 "2", "--steps", "3", "--json", "--out", str(tmp_path)]) == 0
    cap = capsys.readouterr()
    out = json.loads(cap.out)
    assert out["config"]["model"]["class"] == "Pendulum" and len(out["files"]) == 2
    assert "3/3" in cap.err  # the progress bar is on stderr, also with --json


# ----- seeds --------------------------------------------------------------------------------------------------


def test_seed_seeds_every_generator_and_the_log_says_which(tmp_path):
    sc = tb.default_scenario().replace(process_noise_std=1.0)
    model = sc.make_model()

    def run(seed, name):
        return tb.simulate(sc, make_planner("mcts", model, iterations=8, depth=3), trials=2, steps=4, seed=seed,
                           record=tmp_path / name)

    a, b, c = run(0, "a"), run(0, "b"), run(123, "c")
    assert torch.equal(a.states, b.states) and torch.equal(a.actions, b.actions)
    assert not torch.equal(a.states[:, 1:], c.states[:, 1:]) and not torch.equal(a.states[:, 0], c.states[:, 0])
    for pa, pb in zip(a.log_paths, b.log_paths):  # same seed, same logs
        la, lb = read_run(pa), read_run(pb)
        np.testing.assert_array_equal(la.states, lb.states)
        np.testing.assert_array_equal(la.actions, lb.actions)
        assert la.run["seed"] == 0 and la.run["planner_seed"] == lb.run["planner_seed"]
    lc = read_run(c.log_paths[0])
    assert lc.run["seed"] == 123 and lc.run["planner_seed"] != read_run(a.log_paths[0]).run["planner_seed"]


# ----- logs that cannot be mixed up ----------------------------------------------------------------------------


@pytest.mark.slow
def test_two_processes_recording_into_one_out_folder_keep_their_files_apart(tmp_path):
    argv = [sys.executable, "-m", "torchbamdp", "run", "--planner", "rollout", "--trials", "3", "--steps", "5",
            "--no-progress", "--json", "--out", str(tmp_path)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    procs = [subprocess.Popen(argv + ["--seed", str(s)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=env) for s in (1, 2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1] for o in outs]
    files = [json.loads(o[0])["files"] for o in outs]
    assert len({os.path.dirname(f[0]) for f in files}) == 2
    table = load_runs(tmp_path)
    assert len(table) == 6 and set(table["status"]) == {"complete"}
    assert sorted(table.groupby("seed")["trial"].apply(sorted).tolist()) == [[0, 1, 2], [0, 1, 2]]
    for run_files, seed in zip(files, (1, 2)):
        for f in run_files:
            log = read_run(f)
            assert log.complete and log.run["seed"] == seed and log.steps == 5


def test_a_trial_file_is_never_written_over(tmp_path):
    sc = tb.default_scenario()
    first = tb.simulate(sc, PositionController(sc.make_model()), trials=2, steps=3, record=tmp_path / "r")
    before = [p.read_bytes() for p in first.log_paths]
    with pytest.raises(RecordingError, match="trial_000.mcap: already exists"):
        tb.simulate(sc, PositionController(sc.make_model()), trials=2, steps=3, record=tmp_path / "r")
    assert [p.read_bytes() for p in first.log_paths] == before and len(list((tmp_path / "r").iterdir())) == 2


def test_open_file_limit_checked_before_anything_is_written(tmp_path, monkeypatch, capsys):
    import resource

    monkeypatch.setattr(resource, "getrlimit", lambda which: (64, 64) if which == resource.RLIMIT_NOFILE else
                        (resource.RLIM_INFINITY, resource.RLIM_INFINITY))
    sc = tb.default_scenario()
    with pytest.raises(RecordingError, match="open-file limit"):
        tb.simulate(sc, PositionController(sc.make_model()), trials=100, steps=2, record=tmp_path / "r")
    assert not (tmp_path / "r").exists()
    assert main(["run", "--planner", "rollout", "--trials", "100", "--steps", "2", "--out", str(tmp_path / "o")]) == 2
    assert "open-file limit" in capsys.readouterr().err and not list((tmp_path / "o").rglob("*.mcap"))
    # within the limit it records as usual
    assert len(tb.simulate(sc, PositionController(sc.make_model()), trials=8, steps=1,
                           record=tmp_path / "ok").log_paths) == 8


@pytest.mark.slow
def test_more_trials_than_the_open_file_limit_is_refused_before_anything_is_written(tmp_path):
    code = ("import resource, sys; resource.setrlimit(resource.RLIMIT_NOFILE, (64, 64)); "
            "from torchbamdp.cli import main; "
            f"sys.exit(main(['run', '--planner', 'rollout', '--trials', '100', '--steps', '2', '--out', "
            f"{str(tmp_path / 'out')!r}]))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=300)
    assert p.returncode == 2 and "open-file limit" in p.stderr and "--no-record" in p.stderr, p.stderr
    assert not list((tmp_path / "out").rglob("*.mcap"))


def test_sweep_names_cannot_leave_out_and_tables_are_per_run(tmp_path, capsys):
    spec = tmp_path / "s.json"
    spec.write_text(json.dumps({"name": "../../escape", "swept": "process_noise_std", "values": [0.1]}))
    assert main(["sweep", str(spec), "--out", str(tmp_path / "o")]) == 2
    assert "sweep name" in capsys.readouterr().err
    spec.write_text(json.dumps({"name": "t", "swept": "process_noise_std", "values": [0.1], "planners": ["rollout"]}))
    for seed in ("1", "2"):
        assert main(["sweep", str(spec), "--trials", "2", "--steps", "2", "--seed", seed, "--no-progress", "--out",
                     str(tmp_path / "o")]) == 0
    tables = sorted((tmp_path / "o").glob("*.csv"))
    import csv

    seeds = {row["seed"] for t in tables for row in csv.DictReader(t.open())}
    assert len(tables) == 2 and seeds == {"1", "2"}
    assert not list(tmp_path.parent.glob("escape*"))


# ----- atomic recover ----------------------------------------------------------------------------------------------


def test_recover_is_atomic_and_refuses_to_overwrite(tmp_path, monkeypatch):
    from torchbamdp.recording.writer import TrialWriter

    sc = tb.default_scenario()
    tr = tb.simulate(sc, PositionController(sc.make_model()), trials=1, steps=6, record=tmp_path / "r")
    src = tr.log_paths[0]
    real = TrialWriter.write_step

    def disk_full(self, step, rec):
        if step == 3:
            raise OSError(28, "No space left on device")
        real(self, step, rec)

    monkeypatch.setattr(TrialWriter, "write_step", disk_full)
    with pytest.raises(LogError, match="No space left on device"):
        recover(src)
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == ["trial_000.mcap"]  # no partial file
    assert find_logs(tmp_path) == [src]
    monkeypatch.setattr(TrialWriter, "write_step", real)
    dst = recover(src)
    assert read_run(dst).steps == 6 and read_run(dst).outcome["status"] == "complete"
    with pytest.raises(LogError, match="already exists; pass force=True"):
        recover(src)
    assert recover(src, force=True) == dst


def test_cli_recover_refuses_to_overwrite_without_force(tmp_path, capsys):
    sc = tb.default_scenario()
    tr = tb.simulate(sc, PositionController(sc.make_model()), trials=1, steps=2, record=tmp_path / "r")
    src = str(tr.log_paths[0])
    assert main(["recover", src]) == 0
    capsys.readouterr()
    assert main(["recover", src]) == 2
    assert "--force" in capsys.readouterr().err
    assert main(["recover", src, "--force"]) == 0


# ----- packaged data, CLI surface ----------------------------------------------------------------------------------


def test_packaged_data_is_read_through_importlib_resources():
    from torchbamdp.plots import data_file, paper_results

    assert len(paper_results()) > 10
    assert "configById" in json.loads(data_file("foxglove_layout.json").read_text())
    assert not (ROOT / "data").exists()  # the only copy is inside the package


def test_help_and_version_do_not_import_torch():
    code = ("import contextlib, io, sys; from torchbamdp.cli import COMMANDS, main\n"
            "for argv in [['--help'], ['--version']] + [[c, '--help'] for c in COMMANDS]:\n"
            "    with contextlib.redirect_stdout(io.StringIO()):\n"
            "        try: main(argv)\n"
            "        except SystemExit as e: assert e.code == 0, argv\n"
            "print([m for m in ('torch', 'numpy', 'pandas', 'mcap', 'matplotlib', 'cvxpy') if m in sys.modules])")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert p.returncode == 0 and p.stdout.strip() == "[]", p.stdout + p.stderr
    v = _cli("--version")
    assert v.returncode == 0 and v.stdout.strip() == f"torchbamdp {tb.__version__}"


def test_inspect_prints_one_row_per_trial_and_json(tmp_path, capsys):
    sc = tb.default_scenario()
    tb.simulate(sc, PositionController(sc.make_model()), trials=3, steps=4, seed=9, record=tmp_path / "r")
    assert main(["inspect", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 4 and lines[0].split()[:3] == ["file", "status", "steps"]
    for line in lines[1:]:
        cells = line.split()
        assert cells[1] == "complete" and cells[2] == "4" and re.fullmatch(r"-?\d+\.\d", cells[3])
    assert main(["inspect", "--json", str(tmp_path)]) == 0
    infos = json.loads(capsys.readouterr().out)
    assert len(infos) == 3 and all(i["run"]["seed"] == 9 and i["outcome"]["status"] == "complete" for i in infos)


def test_inspect_lists_the_good_logs_beside_an_unreadable_file(tmp_path, capsys):
    """A full disk can leave a headerless trial file; the folder's other logs stay listed, the bad one is named."""
    sc = tb.default_scenario()
    tb.simulate(sc, PositionController(sc.make_model()), trials=2, steps=3, record=tmp_path / "r")
    (tmp_path / "r" / "trial_009.mcap").write_bytes(b"")  # what a full disk leaves
    assert main(["inspect", str(tmp_path)]) == 0
    cap = capsys.readouterr()
    assert len(cap.out.strip().splitlines()) == 3 and "trial_009.mcap" not in cap.out
    assert cap.err.strip().splitlines() == [f"torchbamdp: warning: skipped {tmp_path / 'r' / 'trial_009.mcap'}: "
                                            "not an MCAP file (bad magic bytes)"]
    assert main(["inspect", str(tmp_path / "r" / "trial_009.mcap")]) == 2  # nothing readable: an error


def test_load_runs_and_plot_skip_an_unreadable_file_with_a_warning(tmp_path, capsys):
    """The same full-disk leftover must not make ``load_runs`` or ``plot`` give up on the folder."""
    sc = tb.default_scenario()
    tb.simulate(sc, PositionController(sc.make_model()), trials=2, steps=3, record=tmp_path / "r")
    bad = tmp_path / "r" / "trial_009.mcap"
    bad.write_bytes(b"")
    with pytest.warns(UserWarning, match=r"skipped .*trial_009\.mcap: not an MCAP file"):
        table = load_runs(tmp_path)
    assert sorted(Path(p).name for p in table["path"]) == ["trial_000.mcap", "trial_001.mcap"]
    with pytest.raises(LogError, match="trial_009"):
        load_runs(tmp_path, skip_unreadable=False)
    with pytest.raises(LogError, match="not an MCAP file"):
        load_runs(bad)  # nothing readable: still an error
    assert main(["plot", str(tmp_path), "--out", str(tmp_path / "fig")]) == 0
    cap = capsys.readouterr()
    assert "torchbamdp: warning: skipped" in cap.err and "trial_009.mcap" in cap.err
    assert (tmp_path / "fig" / "profile.png").is_file()
    assert main(["plot", str(bad), "--out", str(tmp_path / "fig2")]) == 2


def test_a_full_disk_during_a_run_names_the_file_and_keeps_the_steps_on_disk(tmp_path, capsys, monkeypatch):
    import errno

    from torchbamdp.recording import writer

    real = writer.TrialWriter.write_step

    def write_step(self, step, rec):
        if step >= 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, step, rec)

    def close(self, *, status, total_reward=None, sync=False):
        raise OSError(errno.ENOSPC, "No space left on device")  # the summary cannot be written either

    monkeypatch.setattr(writer.TrialWriter, "write_step", write_step)
    monkeypatch.setattr(writer.TrialWriter, "close", close)
    assert main(["run", "--planner", "rollout", "--trials", "2", "--steps", "10", "--out", str(tmp_path),
                 "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "trial_000.mcap: cannot write step 3 (No space left on device)" in err[0]
    assert "torchbamdp recover" in err[0]
    monkeypatch.undo()
    logs = [read_run(p) for p in find_logs(tmp_path)]
    assert [log.steps for log in logs] == [3, 3] and not any(log.complete for log in logs)


def test_a_misspelt_model_option_is_an_error_naming_it():
    with pytest.raises(ValueError, match=r"scenario\.model_options: \['bogus'\] not accepted by 'DoubleIntegrator1D'"):
        tb.Scenario(model_options={"bogus": 0}).make_model()
    assert tb.Scenario(model_options={"b_form": "physical"}).make_model() is not None


def test_planning_time_unit_says_per_trial_beside_the_bars_batched_step_rate(capsys):
    """tqdm's rate is per batched step (s/step); the postfix and the table give ms per step and trial: the
    labels must not both say "step" for numbers three orders apart at 500 trials."""
    assert main(["run", "--planner", "rollout", "--trials", "3", "--steps", "2", "--no-record"]) == 0
    cap = capsys.readouterr()
    assert "ms/trial-step" in cap.err and " ms/step" not in cap.err
    header, row = cap.out.strip().splitlines()[:2]
    assert header.split()[-1] == "ms/trial-step" and float(row.split()[-1]) >= 0


def test_interrupt_message_starts_on_its_own_line(tmp_path, capsys, monkeypatch):
    import torchbamdp.simulation as simulation

    real = simulation.simulate

    def interrupted(*a, on_step=None, **k):
        def step(t, rec):
            on_step(t, rec)
            if t == 1:
                raise KeyboardInterrupt
        return real(*a, on_step=step, **k)

    monkeypatch.setattr(simulation, "simulate", interrupted)
    assert main(["run", "--planner", "rollout", "--trials", "1", "--steps", "5", "--out", str(tmp_path)]) == 130
    err = capsys.readouterr().err
    assert "\ntorchbamdp: interrupted" in err and read_run(next(tmp_path.rglob("*.mcap"))).outcome["status"] == \
        "interrupted"


def test_sweep_plot_warns_when_steps_differ_from_the_papers(tmp_path):
    from torchbamdp.experiments import load_sweep, run_sweep
    from torchbamdp.plots import sweep_figures

    sw = load_sweep("1d-process-noise")
    sw = sw.replace(cases=sw.cases[:1], planners=("rollout",))
    run_sweep(sw, trials=2, steps=3, out=tmp_path)
    with pytest.warns(UserWarning, match="3 steps per trial, the paper's values are for 100"):
        figs = sweep_figures(load_runs(tmp_path))
    (fig,) = figs.values()
    labels = fig.axes[0].get_legend_handles_labels()[1]
    assert "rollout" in labels and any(lab.startswith("paper") and "(100 steps)" in lab for lab in labels)


# ----- bad input: a clear error naming the user's option or field ---------------------------------------------

def _sweep_file(tmp_path, spec):
    f = tmp_path / "bad_sweep.json"
    f.write_text(json.dumps(spec))
    return str(f)


_OK = {"name": "t", "swept": "process_noise_std", "values": [0.1], "planners": ["rollout"]}

CLI_CASES = [
    (["run", "--param-std", "1e308"], "--param-std"),
    (["run", "--process-noise", "1e200"], "--process-noise"),
    (["run", "--seed", str(2**70)], "--seed"),
    (["run", "--seed", "-1"], "--seed"),
    (["run", "--trials", str(10**9), "--no-record"], "--trials 1000000000"),
    (["run", "--iterations", "0"], "--iterations"),
    (["run", "--out", "/proc/no/such/folder", "--trials", "1", "--steps", "1"], "--out /proc/no/such/folder"),
    (["run", "--model", "no_such_pkg.mod:Model"], "--model"),
    (["run", "--model", "foo"], "--model"),
    (["run", "--model", "torchbamdp.models:LinearGaussianModel"], "cannot build 'LinearGaussianModel'"),  # needs A, B, C
    (["sweep", "1d-l1-vs-l2", "--iterations", "0"], "--iterations"),
    (["sweep", {**_OK, "values": 5}], '"values": expected a non-empty list'),
    (["sweep", {**_OK, "values": []}], '"values": expected a non-empty list'),
    (["sweep", {**_OK, "swept": "no_such_field"}], '"swept": expected initial_mass_std or a Scenario field'),
    (["sweep", [_OK]], "expected a JSON object"),
    (["sweep", {**_OK, "planners": "rollout"}], '"planners": expected a list'),
    (["sweep", {**_OK, "planners": ["mcts"], "iterations": [0]}], "iterations: expected integers >= 1"),
    (["sweep", {**_OK, "base": {"no_such": 1}}], "unknown Scenario fields ['no_such']"),
    (["sweep", {**_OK, "values": ["x"]}], '"values": \'x\' for process_noise_std'),
    (["sweep", {**_OK, "name": "../../x"}], "sweep name"),
]


@pytest.mark.parametrize("argv,needle", CLI_CASES, ids=[" ".join(map(str, a))[:40] for a, _ in CLI_CASES])
def test_bad_cli_input_exits_2_naming_the_option(argv, needle, tmp_path, capsys):
    argv = [_sweep_file(tmp_path, a) if not isinstance(a, str) else a for a in argv]
    try:
        code = main(argv)
    except SystemExit as e:  # argparse's own checks
        code = e.code
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("torchbamdp: error: ") and needle in lines[0], lines
    if "sweep file" in lines[0]:
        assert "bad_sweep.json" in lines[0]  # the file is named


def _api_cases():
    import math

    from torchbamdp.models import DoubleIntegrator1D

    sc = tb.default_scenario()
    model = sc.make_model()
    mdp = tb.BeliefMDP(model)
    b = sc.initial_belief(2)
    g = torch.Generator().manual_seed(0)
    nan_u = torch.tensor([[float("nan")], [0.0]], dtype=torch.float64)
    big_u = torch.tensor([[1e6], [0.0]], dtype=torch.float64)
    return [
        ("u_max", lambda: DoubleIntegrator1D(u_max=math.inf)),
        ("u_max", lambda: DoubleIntegrator1D(u_max=1e300)),
        ("process_noise_std", lambda: DoubleIntegrator1D(process_noise_std=math.inf)),
        ("mass_lower", lambda: DoubleIntegrator1D(mass_lower=0)),
        ("u_max", lambda: tb.Scenario(model_options={"u_max": math.inf})),
        ("action: expected finite", lambda: mdp.generate(b, nan_u, generator=g)),
        ("action box", lambda: mdp.generate(b, big_u, generator=g)),
        ("iterations", lambda: make_planner("mcts", model, iterations=0)),
        ("scenario.param_mean", lambda: tb.Scenario(param_mean=(math.nan,))),
        ("scenario.param_std", lambda: tb.Scenario(param_std=(1e308,))),
        ("scenario.process_noise_std", lambda: tb.Scenario(process_noise_std=1e200)),
        ("trials", lambda: tb.simulate(sc, PositionController(model), trials=True, record=False)),
        ("seed", lambda: tb.simulate(sc, PositionController(model), trials=1, steps=1, seed=2**70, record=False)),
        ("trials x steps", lambda: tb.simulate(sc, PositionController(model), trials=10**9, record=False)),
    ]


@pytest.mark.parametrize("case", range(14))
def test_bad_api_input_raises_a_value_error_naming_the_field(case):
    needle, call = _api_cases()[case]
    with pytest.raises(ValueError, match=re.escape(needle)):
        call()


def test_a_closed_pipe_on_stdout_ends_inspect_quietly(tmp_path):
    sc = tb.default_scenario()
    tb.simulate(sc, PositionController(sc.make_model()), trials=2, steps=2, record=tmp_path / "r")
    r, w = os.pipe()
    os.close(r)  # the reader is gone before anything is written: every write fails with EPIPE
    try:
        p = subprocess.run([sys.executable, "-m", "torchbamdp", "inspect", str(tmp_path)], stdout=w,
                           stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    finally:
        os.close(w)
    assert p.returncode == 141 and p.stderr == ""


def test_profile_figure_labels_come_from_the_model(tmp_path):
    from torchbamdp.plots import profile_figure

    sc = tb.default_scenario()  # filters 1/m; the figure shows the physical mass and says so
    tr = tb.simulate(sc, PositionController(sc.make_model()), trials=2, steps=3, record=tmp_path / "r")
    fig = profile_figure([read_run(p) for p in tr.log_paths])
    assert [a.get_ylabel() for a in fig.axes] == ["p (position)", "v (velocity)", "f (action)", "m estimate"]
    assert len(fig.axes[0].lines) == 2


def test_physical_parameters_include_the_prior_at_k0(tmp_path):
    """to_dataframe keeps t = 0 for the physical parameters too (the prior), and the profile's parameter
    panel starts at t = 0 (it started one step late)."""
    from torchbamdp.plots import profile_figure

    sc = tb.default_scenario()  # the mass filter runs in 1/m: the physical m is the delta-method transform
    tr = tb.simulate(sc, PositionController(sc.make_model()), trials=1, steps=3, record=tmp_path / "r")
    log = read_run(tr.log_paths[0])
    df = log.to_dataframe()
    assert len(df) == 4 and np.isfinite(df["physical_mean.m"]).all() and np.isfinite(df["physical_std.m"]).all()
    m0, s0 = sc.make_model().physical_params(tr.means[:, 0], tr.covs[:, 0])
    assert df["physical_mean.m"][0] == pytest.approx(float(m0[0, 0])) and df["physical_std.m"][0] == pytest.approx(
        float(s0[0, 0]))
    assert (df["physical_true.m"] == df["physical_true.m"][3]).all()  # the true mass is constant
    assert df["physical_std.m"][0] > df["physical_std.m"][3]  # the prior is wider than the posterior
    ax = profile_figure([log]).axes[3]
    assert list(ax.lines[0].get_xdata()) == pytest.approx([0.0, 0.1, 0.2, 0.3])


def test_recover_keeps_the_physical_parameters(tmp_path):
    """A recovered file of a 1/m filter still reports the physical mass (its profile said inv_m before)."""
    from torchbamdp.plots import profile_figure

    sc = tb.default_scenario()
    tr = tb.simulate(sc, PositionController(sc.make_model()), trials=1, steps=4, record=tmp_path / "r")
    src = read_run(tr.log_paths[0])
    got = read_run(recover(tr.log_paths[0]))
    assert got.physical is not None and got.physical["names"] == ["m"]
    for k in ("mean", "std", "true"):
        np.testing.assert_allclose(got.physical[k], src.physical[k], rtol=1e-15)
    assert profile_figure([got]).axes[3].get_ylabel() == "m estimate"


def test_a_seed_that_disagrees_with_the_given_generator_is_refused():
    """The logs must not record a seed the run did not use (seed=5 with a generator seeded 0 ran seed 0)."""
    sc = tb.default_scenario()
    pol = PositionController(sc.make_model())
    with pytest.raises(ValueError, match="seed: 5 would be written"):
        tb.simulate(sc, pol, trials=1, steps=1, seed=5, generator=torch.Generator().manual_seed(0), record=False)
    tr = tb.simulate(sc, pol, trials=1, steps=1, seed=3, generator=torch.Generator().manual_seed(3), record=False)
    assert tr.states.shape == (1, 2, 3)  # a matching pair (the tuning notebook passes both) still runs
