"""Planner config fields from the command line (--planner-option, --planner-config; planners/options.py)."""

import json

import pytest

from torchbamdp.cli import main
from torchbamdp.planners.options import parse_planner_options, planner_changes


def test_values_are_converted_by_the_fields_type_and_checked_by_the_config():
    got = planner_changes("mcts", {"reward_at": "sample", "learn_in_search": "false", "exploration": "30",
                                   "depth": "5", "rollout_kp": "4,1", "rollout_depth": "3", "wave_growth": "none"})
    assert got == {"reward_at": "sample", "learn_in_search": False, "exploration": 30.0, "depth": 5,
                   "rollout_kp": (4.0, 1.0), "rollout_depth": 3, "wave_growth": None}
    assert planner_changes("mpc", {"horizon": "10", "solver": "CLARABEL"}) == {"horizon": 10, "solver": "CLARABEL"}
    assert planner_changes("mcts", {"exploration": 30, "rollout_kp": [4, 1]}) == {  # TOML's typed values
        "exploration": 30.0, "rollout_kp": (4.0, 1.0)}
    assert parse_planner_options(["a=1", "b=x=y", "a=2"]) == {"a": "2", "b": "x=y"}


@pytest.mark.parametrize("planner,options,needle", [
    ("mcts", {"no_such": "1"}, "no_such: not a DPWConfig field"),
    ("mcts", {"depth": "1.5"}, "depth: expected an integer"),
    ("mcts", {"depth": "0"}, "DPWConfig.depth: expected an integer >= 1"),
    ("mcts", {"learn_in_search": "maybe"}, "learn_in_search: expected true or false"),
    ("mcts", {"exploration": "inf"}, "exploration: expected a finite number"),
    ("mcts", {"n_iterations": "5"}, "set it with --iterations"),
    ("mcts", {"reward_at": "mode"}, "DPWConfig.reward_at"),
    ("mpc", {"depth": "3"}, "depth: not a MPCConfig field"),
    ("rollout", {"depth": "3"}, "has no settable options"),
])
def test_bad_options_name_the_field(planner, options, needle):
    with pytest.raises(ValueError, match=needle):
        planner_changes(planner, options)


def test_run_records_the_options_and_bad_ones_exit_2(tmp_path, capsys):
    cfg = tmp_path / "p.toml"
    cfg.write_text('exploration = 30\n[planner]\nreward_at = "sample"\n')
    assert main(["run", "--planner", "mcts", "--iterations", "10", "--trials", "2", "--steps", "2", "--json",
                 "--planner-config", str(cfg), "--planner-option", "learn_in_search=false",
                 "--planner-option", "exploration=40", "--out", str(tmp_path)]) == 0
    planner = json.loads(capsys.readouterr().out)["config"]["planner"]
    assert (planner["reward_at"], planner["learn_in_search"], planner["exploration"]) == ("sample", False, 40.0)
    from torchbamdp.recording import load_runs

    table = load_runs(tmp_path)
    assert set(table["planner.reward_at"]) == {"sample"} and set(table["planner.exploration"]) == {40.0}
    for argv, needle in ((["--planner", "mpc", "--planner-option", "depth=3"], "--planner-option depth=3"),
                         (["--planner", "mcts", "--planner-option", "depth"], "expected NAME=VALUE"),
                         (["--planner", "mpc", "--rollout-gains", "g.json"], "--rollout-gains: the MPC planner"),
                         (["--planner", "mpc", "--iterations", "5"], "--iterations: only --planner mcts"),
                         (["--planner", "mcts", "--planner-config", str(tmp_path / "none.toml")], "--planner-config"),
                         (["--planner", "rollout", "--planner-option", "horizon=3"], "no settable options")):
        assert main(["run", "--trials", "1", "--steps", "1", "--no-record", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err


def test_sweep_routes_each_option_to_the_planner_that_has_the_field(tmp_path, capsys):
    spec = tmp_path / "s.json"
    spec.write_text(json.dumps({"name": "t", "swept": "process_noise_std", "values": [0.1],
                                "planners": ["mpc", "mcts"]}))
    assert main(["sweep", str(spec), "--trials", "1", "--steps", "2", "--iterations", "8", "--out", str(tmp_path),
                 "--planner-option", "horizon=5", "--planner-option", "reward_at=sample", "--no-progress"]) == 0
    from torchbamdp.recording import load_runs

    table = load_runs(tmp_path)
    mpc, mcts = table[table["planner.class"] == "MPC"], table[table["planner.class"] == "MCTSDPW"]
    assert set(mpc["planner.horizon"]) == {5} and set(mcts["planner.reward_at"]) == {"sample"}
    assert "oracle_params" not in table.columns
    assert main(["sweep", str(spec), "--trials", "1", "--steps", "2", "--iterations", "8", "--out",
                 str(tmp_path / "o"), "--oracle-params", "--no-progress"]) == 0
    assert set(load_runs(tmp_path / "o")["oracle_params"]) == {True}
    assert main(["sweep", str(spec), "--trials", "1", "--steps", "1", "--no-record",
                 "--planner-option", "no_such=1"]) == 2
    assert "no planner of this run (mpc, mcts) takes it" in capsys.readouterr().err


@pytest.mark.parametrize("options,needle", [
    ({"rollout_kp": [[1]]}, "rollout_kp: expected a number or numbers separated by commas"),
    ({"exploration": True}, "exploration: expected a number"),
    ({"rollout_depth": True}, "rollout_depth: expected an integer or none"),
    ({"root_action": "none"}, "DPWConfig.root_action"),
])
def test_typed_toml_values_are_checked_too(options, needle):
    with pytest.raises(ValueError, match=needle):
        planner_changes("mcts", options)


def test_the_field_owners_message_wins_and_rollout_gains_conflict(tmp_path, capsys):
    spec = tmp_path / "s.json"
    spec.write_text(json.dumps({"name": "t", "swept": "process_noise_std", "values": [0.1],
                                "planners": ["mpc", "mcts"]}))
    assert main(["sweep", str(spec), "--trials", "1", "--steps", "1", "--no-record",
                 "--planner-option", "exploration=-1"]) == 2
    assert "DPWConfig.exploration: expected a finite number >= 0" in capsys.readouterr().err
    g = tmp_path / "g.json"
    g.write_text("{}")
    assert main(["run", "--planner", "mcts", "--trials", "1", "--steps", "1", "--no-record", "--rollout-gains",
                 str(g), "--planner-option", "rollout_kp=2"]) == 2
    assert "--rollout-gains already sets the roll-out policy" in capsys.readouterr().err


def test_sweep_through_an_executor_takes_mpc_options(tmp_path):
    from torchbamdp.executors import LocalExecutor
    from torchbamdp.experiments import load_sweep, run_sweep

    spec = tmp_path / "s.json"
    spec.write_text(json.dumps({"name": "t", "swept": "process_noise_std", "values": [0.1], "planners": ["mpc"]}))
    rows = run_sweep(load_sweep(str(spec)), trials=1, steps=2, out=tmp_path, executor=LocalExecutor(),
                     planner_options={"mpc": {"fallback_gain": 2.0}}, oracle_params=True)
    from torchbamdp.recording import load_runs

    table = load_runs(tmp_path)
    assert set(table["planner.fallback_gain"]) == {2.0} and set(table["oracle_params"]) == {True}
    assert rows[0]["oracle_params"] is True


def test_reproduce_takes_planner_options_and_refuses_bad_ones(tmp_path, capsys):
    for opt, needle in (("no_such=1", "--planner-option no_such=1"), ("root_alpha=0", "root_alpha")):
        assert main(["reproduce", "--quick", "--only", "1d-process-noise", "--out", str(tmp_path / "r"),
                     "--no-figures", "--no-progress", "--planner-option", opt]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "r").exists()  # refused before any work
