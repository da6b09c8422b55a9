"""Bad input from a new user, one table: every case raises (API) or exits 2 with one line (CLI) naming the field,
option, method or path and what was expected, before any work where the check can be made up front. Below the
tables: what a user's own model gets (its scenario_defaults, its own noise), failed trials that keep their
steps, and outputs that are never lost (atomic files, recovered tuning logs, interrupted tuning, the
reproduction's lock)."""

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import torchbamdp as tb
from torchbamdp.atomic import OutputError
from torchbamdp.cli import main
from torchbamdp.examples import Pendulum
from torchbamdp.models import DoubleIntegrator1D, ModelError
from torchbamdp.planners import PositionController
from torchbamdp.recording import LogError, read_run

# ----- a user's broken models (importable as test_bad_input:<Class>, tests/ is on the path) ----------------------


class ParamChange(Pendulum):
    """Dynamics that scale the parameter block (the contract: carried unchanged)."""

    def dynamics(self, s, u):
        out = super().dynamics(s, u)
        return torch.cat([out[:, :2], out[:, 2:] * 1.01], -1)


class NaNAlways(Pendulum):
    def dynamics(self, s, u):
        return super().dynamics(s, u) * math.nan


class NaNMid(Pendulum):
    """Finite at the start (theta = 1 +- 0), NaN once the pendulum swings below |theta| = 0.9."""

    def dynamics(self, s, u):
        out = super().dynamics(s, u)
        return torch.where((s[:, :1].abs() < 0.9), torch.full_like(out, math.nan), out)


class NaNReward(Pendulum):
    def reward(self, s, u):
        return super().reward(s, u) * math.nan


class WrongShape(Pendulum):
    def dynamics(self, s, u):
        return super().dynamics(s, u)[:, :2]


class WrongObs(Pendulum):
    def observe(self, s, u):
        return s[:, :2]


class WrongReward(Pendulum):
    def reward(self, s, u):
        return super().reward(s, u)[:, None]


class Raises(Pendulum):
    def dynamics(self, s, u):
        return s[:, 7]


class Float32Out(Pendulum):
    def dynamics(self, s, u):
        return super().dynamics(s, u).float()


class F32(Pendulum):
    """Ignores the dtype it is given (float32 buffers)."""

    def __init__(self, **kw):
        kw["dtype"] = torch.float32
        super().__init__(**kw)


class NoNoiseKw(Pendulum):
    """Takes no keywords: runs at its own noise (0.02) and reward."""

    def __init__(self):
        super().__init__(process_noise_std=0.02, measurement_noise_std=0.01)


class BadDefaults(Pendulum):
    scenario_defaults = {**Pendulum.scenario_defaults, "x00": (1.0, 0.0)}


class BadDefaultsType(Pendulum):
    scenario_defaults = [("x0", (1.0, 0.0))]


# ----- shared, cheap resources --------------------------------------------------------------------------------


class Ctx:
    """Lazily made resources of one test: logs of a 1D and a planar run, a module that fails at import."""

    def __init__(self, tmp_path, monkeypatch):
        self.tmp, self.mp = tmp_path, monkeypatch

    def logs(self, which: str = "1d") -> str:
        folder = self.tmp / f"logs_{which}"
        if not folder.exists():
            sc = tb.default_scenario() if which == "1d" else tb.default_scenario("planar-manipulation")
            tb.simulate(sc, PositionController(sc.make_model()), trials=1, steps=5, record=folder)
        return str(folder)

    def bad_module(self) -> str:
        (self.tmp / "raises_at_import.py").write_text('raise RuntimeError("boom at import")\n')
        self.mp.syspath_prepend(str(self.tmp))
        sys.modules.pop("raises_at_import", None)
        return "raises_at_import:Model"

    def under_a_file(self, name: str = "out") -> str:
        f = self.tmp / "a_file"
        f.write_text("x")
        return str(f / name)  # its folder is a file: cannot be created

    def busy(self) -> str:
        out = self.tmp / "busy"
        out.mkdir(exist_ok=True)
        (out / "reproduce.lock").write_text(f"{os.getppid()}\n")  # a live process other than this one
        return str(out)


@pytest.fixture
def ctx(tmp_path, monkeypatch):
    return Ctx(tmp_path, monkeypatch)


def _sim(model_cls, planner="rollout", **kw):
    sc = tb.default_scenario(model_cls)
    m = sc.make_model()
    from torchbamdp.experiments import make_planner

    pl = PositionController(m) if planner == "rollout" else make_planner(planner, m, filter=sc.make_filter(m), **kw)
    return tb.simulate(sc, pl, trials=2, steps=3, record=False)


def _tune(**kw):
    from torchbamdp.tuning import Objective, ObjectiveConfig, make_policy, tune

    obj = Objective.for_scenario(tb.default_scenario(), ObjectiveConfig(horizon=2))
    return tune(make_policy("position", obj.model), obj, steps=2, batch=2, log=False, progress=False, **kw)


def _fit(c, logs="1d", **kw):
    from torchbamdp.tuning import fit_noise

    return fit_noise(c.logs(logs), **kw)


def _save_policy(path):
    from torchbamdp.tuning import save_policy

    return save_policy(PositionController(tb.default_scenario().make_model()), path)


def _reproduce_busy(c):
    from torchbamdp.reproduce import reproduce

    return reproduce(c.busy(), quick_mode=True, only=["ablations"], figures=False)


# (id, call(ctx), error type, needle in the message)
API_CASES = [
    ("param-block", lambda c: _sim(ParamChange), ModelError, "ParamChange.dynamics changed the parameter block"),
    ("nan-dynamics", lambda c: _sim(NaNAlways), ModelError, "NaNAlways.dynamics returned non-finite values"),
    ("nan-reward", lambda c: _sim(NaNReward), ModelError, "NaNReward.reward returned non-finite values"),
    ("dynamics-shape", lambda c: _sim(WrongShape), ModelError,
     "WrongShape.dynamics(s (3, 3), u (3, 1)) returned a torch.float64 tensor of shape (3, 2), expected shape (3, 3)"),
    ("observe-shape", lambda c: _sim(WrongObs), ModelError, "WrongObs.observe(s (3, 3), u (3, 1)) returned"),
    ("reward-shape", lambda c: _sim(WrongReward), ModelError, "expected shape (3,)"),
    ("dynamics-raises", lambda c: _sim(Raises), ModelError, "Raises.dynamics(s (3, 3), u (3, 1)) raised IndexError"),
    ("dynamics-dtype", lambda c: _sim(Float32Out), ModelError, "Float32Out.dynamics returned torch.float32"),
    ("float32-model-mcts", lambda c: _sim(F32, "mcts", iterations=4), ModelError, "F32 holds torch.float32 buffers"),
    ("planner-of-another-model", lambda c: tb.simulate(tb.default_scenario(Pendulum), PositionController(
        DoubleIntegrator1D()), trials=1, steps=1, record=False), ModelError, "planner: built for DoubleIntegrator1D"),
    ("planner-none", lambda c: tb.simulate(tb.default_scenario(), None, trials=1, steps=1, record=False), ValueError,
     "planner: expected a Planner"),
    ("order", lambda c: tb.simulate(tb.default_scenario(), PositionController(DoubleIntegrator1D()), order="x",
                                    record=False), ValueError, "order: expected one of"),
    ("oracle-params", lambda c: tb.simulate(tb.default_scenario(), PositionController(DoubleIntegrator1D()),
                                            trials=1, steps=1, oracle_params="yes", record=False), ValueError,
     "oracle_params"),
    ("steps-0", lambda c: tb.simulate(tb.default_scenario(), PositionController(DoubleIntegrator1D()), steps=0,
                                      record=False), ValueError, "steps: expected an integer >= 1"),
    ("noise-not-taken", lambda c: tb.Scenario(model=NoNoiseKw, process_noise_std=0.5), ValueError,
     "scenario.process_noise_std: NoNoiseKw does not take the keyword process_noise_std"),
    ("reward-not-taken", lambda c: tb.Scenario(model=NoNoiseKw, reward="l2"), ValueError, "scenario.reward"),
    ("noise-not-taken-replace", lambda c: tb.Scenario(model=NoNoiseKw).replace(measurement_noise_std=1.0),
     ValueError, "scenario.measurement_noise_std"),
    ("model-option-not-taken", lambda c: tb.Scenario(model=Pendulum, model_options={"no_such": 1}), ValueError,
     "scenario.model_options: ['no_such'] not accepted"),
    ("scenario-defaults-key", lambda c: tb.Scenario(model=BadDefaults), ValueError,
     "BadDefaults.scenario_defaults: unknown Scenario fields ['x00']"),
    ("scenario-defaults-type", lambda c: tb.Scenario(model=BadDefaultsType), ValueError,
     "BadDefaultsType.scenario_defaults: expected a dict"),
    ("import-time-error", lambda c: tb.Scenario(model=c.bad_module()), ValueError,
     "cannot import 'raises_at_import:Model' (RuntimeError: boom at import)"),
    ("x0-length", lambda c: tb.Scenario(model=Pendulum, x0=(1.0,)), ValueError, "scenario.x0: expected 2 values"),
    ("filter-name", lambda c: tb.Scenario(model=Pendulum, filter="kf"), ValueError, "scenario.filter"),
    ("param-std-negative", lambda c: tb.Scenario(model=Pendulum, param_std=(-1.0,)), ValueError, "scenario.param_std"),
    ("tune-eval-every-0", lambda c: _tune(eval_every=0), ValueError, "eval_every: expected None or an integer >= 1"),
    ("tune-eval-batch-0", lambda c: _tune(eval_batch=0), ValueError, "eval_batch"),
    ("fit-noise-skip-negative", lambda c: _fit(c, skip_steps=-3), ValueError, "skip_steps: expected an integer >= 0"),
    ("fit-noise-skip-float", lambda c: _fit(c, skip_steps=1.5), ValueError, "skip_steps: expected an integer"),
    ("fit-noise-skip-all", lambda c: _fit(c, skip_steps=1000), ValueError,
     "skip_steps: 1000 leaves no innovation to fit (the longest of these logs has 5 steps)"),
    ("fit-noise-model-dims", lambda c: _fit(c, "planar", model=DoubleIntegrator1D()), ValueError,
     "model: DoubleIntegrator1D has 3 state dimensions, the logs (PlanarManipulation) 11"),
    ("fit-noise-params", lambda c: _fit(c, params=("noise",)), ValueError, "params: expected names from"),
    ("gains-under-a-file", lambda c: _save_policy(c.under_a_file("gains.json")), OutputError,
     "a_file/gains.json: cannot write"),
    ("gains-onto-a-folder", lambda c: _save_policy(c.tmp), OutputError, "cannot write"),
    ("reproduce-busy", _reproduce_busy, ValueError, "busy/reproduce.lock"),
    ("recover-a-folder", lambda c: tb.recording.recover(c.tmp), LogError, "is a folder"),
    ("scenario-steps-0", lambda c: tb.Scenario(model=Pendulum, steps=0), ValueError, "scenario.steps"),
    ("trial-ids-shape", lambda c: tb.simulate(tb.default_scenario(), PositionController(DoubleIntegrator1D()),
                                              trials=2, steps=1, trial_ids=[0], record=False), ValueError,
     "trial_ids: expected shape (2,)"),
    ("factory-returns-str", lambda c: tb.Scenario(model="os:getcwd"), ValueError,
     "the factory 'getcwd' returned str, expected a torchbamdp.models.Model"),
    ("tune-lr-0", lambda c: _tune(lr=0.0), ValueError, "lr: expected a positive number"),
    ("gains-not-json", lambda c: __import__("torchbamdp.tuning", fromlist=["load_policy"]).load_policy(
        _gains(c), DoubleIntegrator1D()), ValueError, "gains file"),
    ("reproduce-trials-0", lambda c: __import__("torchbamdp.reproduce", fromlist=["reproduce"]).reproduce(
        c.tmp / "r", trials=0), ValueError, "trials: expected an integer >= 1"),
    ("record-under-a-file", lambda c: tb.simulate(tb.default_scenario(), PositionController(DoubleIntegrator1D()),
                                                  trials=1, steps=1, record=c.under_a_file()), ValueError,
     "cannot create the record folder"),
]


@pytest.mark.parametrize("case", API_CASES, ids=[c[0] for c in API_CASES])
def test_bad_api_input_raises_naming_the_field(case, ctx):
    _, call, exc, needle = case
    with pytest.raises(exc, match=re.escape(needle)) as info:
        call(ctx)
    assert type(info.value) not in (RuntimeError, AttributeError, ZeroDivisionError, OSError)


def _gains(c):
    p = c.tmp / "g.json"
    p.write_text("{not json")
    return str(p)


def _model(name):
    return ["--model", f"test_bad_input:{name}", "--planner", "rollout", "--no-record", "--no-progress"]


# (id, argv(ctx), needle in the one error line); every case: exit 2, no traceback
CLI_CASES = [
    ("nan-dynamics", lambda c: ["run", *_model("NaNAlways")], "NaNAlways.dynamics returned non-finite values"),
    ("param-block", lambda c: ["run", *_model("ParamChange")], "changed the parameter block ('length',)"),
    ("dynamics-shape", lambda c: ["run", *_model("WrongShape")], "WrongShape.dynamics(s (3, 3), u (3, 1)) returned"),
    ("nan-reward", lambda c: ["run", *_model("NaNReward")], "NaNReward.reward returned non-finite"),
    ("float32-mcts", lambda c: ["run", "--model", "test_bad_input:F32", "--planner", "mcts", "--iterations", "4",
                                "--no-record", "--no-progress", "--trials", "1"], "F32 holds torch.float32"),
    ("import-time-error", lambda c: ["run", "--model", c.bad_module(), "--no-record"],
     "--model: model: cannot import 'raises_at_import:Model' (RuntimeError: boom at import)"),
    ("noise-not-taken", lambda c: ["run", *_model("NoNoiseKw"), "--process-noise", "0.5"],
     "--process-noise 0.5: scenario.process_noise_std: test_bad_input:NoNoiseKw does not take"),
    ("reward-not-taken", lambda c: ["run", *_model("NoNoiseKw"), "--reward", "l2"], "--reward l2: scenario.reward"),
    ("scenario-defaults", lambda c: ["run", *_model("BadDefaults")], "BadDefaults.scenario_defaults: unknown"),
    ("run-steps-0", lambda c: ["run", "--steps", "0"], "--steps expects an integer >= 1"),
    ("run-iterations-mpc", lambda c: ["run", "--planner", "mpc", "--iterations", "5"], "--iterations: only"),
    ("run-planner-option", lambda c: ["run", "--planner-option", "no_such=1", "--no-record"], "--planner-option"),
    ("run-bad-gains", lambda c: ["run", "--planner", "rollout", "--rollout-gains", _gains(c), "--no-record"],
     "--rollout-gains: gains file"),
    ("run-out-under-a-file", lambda c: ["run", "--planner", "rollout", "--out", c.under_a_file()], "--out"),
    ("tune-out-under-a-file", lambda c: ["tune", "--out", c.under_a_file("gains.json"), "--no-record"],
     "--out " + "{tmp}/a_file/gains.json: cannot create the folder"),
    ("tune-out-a-folder", lambda c: ["tune", "--out", str(c.tmp), "--no-record"], "is a folder, expected a file"),
    ("tune-runs-out", lambda c: ["tune", "--out", str(c.tmp / "g.json"), "--runs-out", c.under_a_file()],
     "--runs-out"),
    ("tune-steps-0", lambda c: ["tune", "--out", str(c.tmp / "g.json"), "--steps", "0"], "--steps"),
    ("plot-out", lambda c: ["plot", str(c.tmp / "no_logs"), "--out", c.under_a_file()], "--out " + "{tmp}/a_file/out"),
    ("fit-noise-skip-all", lambda c: ["fit-noise", c.logs(), "--skip-steps", "1000"],
     "--skip-steps 1000 leaves no innovation to fit (the longest of these logs has 5 steps)"),
    ("fit-noise-skip-negative", lambda c: ["fit-noise", c.logs(), "--skip-steps", "-3"], "--skip-steps"),
    ("fit-noise-no-logs", lambda c: ["fit-noise", str(c.tmp / "none")], "no such file"),
    ("reproduce-busy", lambda c: ["reproduce", "--out", c.busy(), "--quick", "--no-progress"],
     "another reproduction (pid"),
    ("reproduce-out-under-a-file", lambda c: ["reproduce", "--out", c.under_a_file()], "--out"),
    ("sweep-out-under-a-file", lambda c: ["sweep", "1d-l1-vs-l2", "--out", c.under_a_file()], "--out"),
    ("recover-a-folder", lambda c: ["recover", str(c.tmp)], "is a folder"),
    ("inspect-not-mcap", lambda c: ["inspect", _gains(c)], "not an MCAP file"),
    ("factory-returns-str", lambda c: ["run", "--model", "os:getcwd", "--no-record"], "returned str"),
    ("dynamics-raises", lambda c: ["run", *_model("Raises")], "Raises.dynamics(s (3, 3), u (3, 1)) raised IndexError"),
    ("observe-shape", lambda c: ["run", *_model("WrongObs")], "WrongObs.observe(s (3, 3), u (3, 1)) returned"),
    ("demo-out-under-a-file", lambda c: ["demo", "--out", c.under_a_file()], "--out"),
    ("recover-out-under-a-file", lambda c: ["recover", str(next(Path(c.logs()).glob("*.mcap"))), "--out",
                                            c.under_a_file("x.mcap")], "could not write the recovered file"),
]


@pytest.mark.parametrize("case", CLI_CASES, ids=[c[0] for c in CLI_CASES])
def test_bad_cli_input_exits_2_with_one_line_naming_the_option(case, ctx, capsys):
    _, argv, needle = case
    args = argv(ctx)
    capsys.readouterr()
    try:
        code = main(args)
    except SystemExit as e:  # argparse's own checks
        code = e.code
    err = capsys.readouterr().err
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("torchbamdp:")]
    assert code == 2, err
    assert "Traceback" not in err and len(lines) == 1, err
    assert lines[0].startswith("torchbamdp: error: ") and needle.format(tmp=ctx.tmp) in lines[0], lines[0]


def test_checks_before_any_work_write_nothing(ctx, tmp_path, capsys):
    """An unwritable --out of tune is refused before tuning: no /tuning log appears."""
    runs = tmp_path / "tl"
    assert main(["tune", "--out", ctx.under_a_file("g.json"), "--runs-out", str(runs), "--no-progress"]) == 2
    assert not runs.exists() or not any(runs.rglob("*.mcap"))


# ----- a user's model: its defaults, its own noise, checks once --------------------------------------------------


def test_scenario_of_a_model_class_takes_its_scenario_defaults():
    sc = tb.Scenario(model=Pendulum)
    d = Pendulum.scenario_defaults
    assert (sc.param_mean, sc.param_std, sc.x0, sc.steps, sc.filter) == (d["param_mean"], d["param_std"], d["x0"],
                                                                         40, "ukf")
    assert sc.process_noise_std == d["process_noise_std"] and sc == tb.default_scenario(Pendulum)
    assert tb.Scenario(model=Pendulum, steps=7).steps == 7  # a given field wins
    assert tb.Scenario() == tb.Scenario(model="double-integrator")  # built-ins as before (no scenario_defaults)
    assert tb.Scenario().param_mean == (5.0,) and tb.Scenario().steps == 100


def test_a_model_without_noise_keywords_shows_the_noise_it_runs_at(tmp_path, capsys):
    sc = tb.Scenario(model=NoNoiseKw)
    assert sc.process_noise_std == pytest.approx(0.02) and float(sc.make_model().process_noise_std[0]) == 0.02
    assert main(["run", "--model", "test_bad_input:NoNoiseKw", "--planner", "rollout", "--trials", "1", "--steps",
                 "2", "--out", str(tmp_path), "--no-progress", "--json"]) == 0
    f = json.loads(capsys.readouterr().out)["files"][0]
    assert read_run(f).config["scenario"]["process_noise_std"] == pytest.approx(0.02)
    assert main(["inspect", f]) == 0 and " 0.02 " in capsys.readouterr().out


def test_cli_run_takes_the_models_steps_and_logs_what_ran(tmp_path, capsys):
    assert main(["run", "--model", "torchbamdp.examples.pendulum:Pendulum", "--planner", "rollout", "--trials", "1",
                 "--out", str(tmp_path), "--no-progress", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    log = read_run(out["files"][0])
    assert log.steps == 40 and log.config["scenario"]["steps"] == 40 and log.config["steps"] == 40
    assert log.config["filter"]["class"] == "UKF"


def test_run_start_check_runs_once_per_model_instance(monkeypatch):
    from torchbamdp.models import check as chk

    sc = tb.default_scenario()
    model = sc.make_model()
    pol = PositionController(model)
    calls = []
    real = chk._probe_rows
    monkeypatch.setattr(chk, "_probe_rows", lambda *a: calls.append(1) or real(*a))
    monkeypatch.setattr(tb.Scenario, "make_model", lambda self, **kw: model if kw.get("for_filter", True) else
                        model)
    a = tb.simulate(sc, pol, trials=2, steps=3, record=False)
    b = tb.simulate(sc, pol, trials=2, steps=3, record=False)
    assert len(calls) == 1 and torch.equal(a.states, b.states)


# ----- failed trials keep their steps ------------------------------------------------------------------------


def test_a_trial_that_turns_nan_stops_failed_and_keeps_its_earlier_steps(tmp_path):
    sc = tb.default_scenario(NaNMid)
    tr = tb.simulate(sc, PositionController(sc.make_model()), trials=2, steps=20, record=tmp_path / "r")
    assert bool(tr.failed.all()) and all(re.fullmatch(r"failed: NaNMid\.dynamics returned a non-finite value at "
                                                      r"step \d+", s) for s in tr.status)
    for i, path in enumerate(tr.log_paths):
        log = read_run(path)
        k = log.outcome["failed_step"]
        assert log.complete and log.outcome["failed_method"] == "dynamics" and log.steps == k >= 1
        assert log.outcome["status"] == tr.status[i]
        assert torch.isnan(tr.rewards[i, k:]).all() and torch.isfinite(tr.rewards[i, :k]).all()
        assert log.rewards.tolist() == tr.rewards[i, :k].tolist()  # every earlier step, as it ran
        assert torch.isfinite(tr.means[i]).all()  # the planner never saw a NaN belief


def test_cli_summary_says_which_trials_failed(capsys, tmp_path):
    code = main(["run", "--model", "test_bad_input:NaNMid", "--planner", "rollout", "--trials", "2", "--steps", "20",
                 "--no-progress", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 1 and "Traceback" not in err
    assert "trial 0 failed: NaNMid.dynamics returned a non-finite value at step" in err
    assert "2 of 2 trials failed" in err


# ----- the Pendulum example is consistent under its defaults -------------------------------------------------


def test_pendulum_default_filter_is_consistent_and_its_ekf_is_not():
    """Closed loop under the position controller, 300 trials x 15 steps: the default (UKF) keeps the share of
    length errors beyond 3 std near the Gaussian 0.27% and the mean NEES inside a wide band around its dof 1;
    the EKF is far outside both (at 2000 x 40: errors beyond 3 std 13-30% from step 5, NEES up to 236)."""
    from torchbamdp.filters import consistency

    sc = tb.default_scenario(Pendulum)
    assert sc.filter == "ukf"
    df = consistency(sc, trials=300, steps=15, seed=1)
    assert df.err3.max() <= 0.03 and df.invalid.sum() == 0 and df.nees_mean.between(0.6, 1.6).all()
    ekf = consistency(sc, "ekf", trials=300, steps=15, seed=1)
    assert ekf.err3.iloc[4:].min() > 0.08 and ekf.nees_mean.max() > 10


# ----- nothing lost ------------------------------------------------------------------------------------------


def test_a_full_disk_leaves_the_old_gains_file_valid_and_no_temporary_file(tmp_path, monkeypatch):
    from torchbamdp import atomic

    g = tmp_path / "gains.json"
    _save_policy(g)
    before = g.read_text()

    def full(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(atomic.os, "fsync", full)
    with pytest.raises(OutputError, match=re.escape(f"{g}: cannot write (No space left on device)")):
        _save_policy(g)
    assert g.read_text() == before and json.loads(before)["class"] == "PositionController"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gains.json"]


def test_reproduce_on_a_full_disk_names_the_file(tmp_path, monkeypatch, capsys):
    from torchbamdp import atomic

    monkeypatch.setattr(atomic.os, "fsync", lambda fd: (_ for _ in ()).throw(OSError(28, "No space left on device")))
    code = main(["reproduce", "--out", str(tmp_path / "r"), "--quick", "--only", "ablations", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err == [f"torchbamdp: error: {tmp_path / 'r' / 'manifest.json'}: cannot write (No space "
                                 f"left on device); nothing was replaced"]
    assert not (tmp_path / "r" / "reproduce.lock").exists()  # released


def test_every_output_goes_through_the_atomic_helper():
    """No module writes a file but torchbamdp/atomic.py; the MCAP logs stream through their writers (flushed
    every step, `recover` rewrites a cut one atomically)."""
    root = Path(tb.__file__).parent
    pat = re.compile(r"\.write_text\(|\.write_bytes\(|\.to_csv\(|\.savefig\((?!fh)|(?<!\w)open\([^)]*[\"']w[b]?[\"']")
    hits = [str(p.relative_to(root)) for p in root.rglob("*.py") if p.name != "atomic.py"
            for line in p.read_text().splitlines() if pat.search(line)]
    assert hits == ["tuning/log.py"]  # the /tuning MCAP stream


def test_recover_keeps_every_tuning_row_of_a_killed_tune(tmp_path):
    from torchbamdp.recording import recover
    from torchbamdp.tuning import Objective, ObjectiveConfig, make_policy, read_tuning, tune

    obj = Objective.for_scenario(tb.default_scenario(), ObjectiveConfig(horizon=2))
    res = tune(make_policy("position", obj.model), obj, steps=4, batch=2, log=tmp_path / "tuning.mcap",
               progress=False)
    data = (tmp_path / "tuning.mcap").read_bytes()
    full = read_tuning(res.log_path)
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(data[: data.rindex(b'"step":4') - 40])  # SIGKILL inside step 4's message
    assert len(read_run(cut).tuning) == 3 and not read_run(cut).complete
    back = read_run(recover(cut))
    assert back.complete and back.outcome["status"] == "recovered" and len(back.tuning) == 3
    assert [m["loss"] for m in back.tuning] == list(full["loss"][:3])
    assert back.config["tuning"]["steps"] == 4


def test_an_interrupted_tune_writes_the_best_validated_gains_marked_interrupted(tmp_path, monkeypatch, capsys):
    from torchbamdp.tuning import objective as obj_mod

    real, n = obj_mod.Objective.loss, [0]

    def loss(self, *a, **kw):
        n[0] += 1
        if n[0] == 4:
            raise KeyboardInterrupt
        return real(self, *a, **kw)

    monkeypatch.setattr(obj_mod.Objective, "loss", loss)
    g = tmp_path / "g.json"
    code = main(["tune", "--steps", "10", "--batch", "4", "--horizon", "3", "--out", str(g), "--no-record",
                 "--no-progress"])
    err = capsys.readouterr().err
    assert code == 130 and "tuning interrupted after 3 of 10 steps" in err and str(g) in err
    saved = json.loads(g.read_text())
    assert saved["tuned"]["interrupted"] is True and saved["tuned"]["status"] == "interrupted"
    assert saved["tuned"]["steps_done"] == 3 and saved["class"] == "PositionController"


def test_a_stale_reproduce_lock_is_taken_over_and_released(tmp_path):
    from torchbamdp.reproduce import LOCK, out_lock

    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()  # a pid that no longer runs
    (tmp_path / LOCK).write_text(f"{p.pid}\n")
    with out_lock(tmp_path) as f:
        assert f.read_text().strip() == str(os.getpid())
        with pytest.raises(ValueError, match="lock file"):  # a live holder: refused
            (tmp_path / "other").mkdir()
            (tmp_path / "other" / LOCK).write_text(f"{os.getppid()}\n")
            with out_lock(tmp_path / "other"):
                pass
    assert not (tmp_path / LOCK).exists()
