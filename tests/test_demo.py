"""`torchbamdp demo` (torchbamdp/demo.py): the quick start's paired, logged closed loop of MCTS-DPW and MPC."""

import re

import numpy as np
import pytest

from torchbamdp.cli import main

_ROW = re.compile(r"^\s*(\d+)\s+([-\d.]+)\s+([-\d.]+)\s+([-\d.]+)\s+([-\d.]+) \+- ([\d.]+)\s*([-\d.]+) \+- ([\d.]+)"
                  r"\s+(MCTS|MPC|tie)$")


def _demo(tmp_path, capsys, *extra):
    code = main(["demo", "--trials", "3", "--steps", "4", "--iterations", "20", "--seed", "5", "--out",
                 str(tmp_path), "--no-progress", *extra])
    assert code == 0
    return capsys.readouterr().out


def test_demo_prints_what_its_logs_hold(tmp_path, capsys, monkeypatch):
    from torchbamdp.recording import load_runs, read_run

    monkeypatch.setenv("TORCHBAMDP_COMPILE", "0")
    out = _demo(tmp_path, capsys)
    rows = [m.groups() for m in map(_ROW.match, out.splitlines()) if m]
    assert [int(r[0]) for r in rows] == [0, 1, 2]
    (folder,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    assert f"logs:   {folder}/" in out
    table = load_runs(folder)
    assert len(table) == 6 and set(table["status"]) == {"complete"} and set(table["steps"]) == {4}
    assert set(table["demo.iterations"]) == {20}
    logged = {name: table[table["planner.class"] == cls].sort_values("trial")
              for name, cls in (("mpc", "MPC"), ("mcts", "MCTSDPW"))}
    for name, col in (("mpc", 2), ("mcts", 3)):
        assert list(logged[name]["trial"]) == [0, 1, 2]
        np.testing.assert_allclose([float(r[col]) for r in rows], logged[name]["total_reward"], atol=0.051)
    # paired: trial i of both planners starts from the same true state (mass included)
    for i in range(3):
        a, b = (read_run(logged[k]["path"].iloc[i]) for k in ("mpc", "mcts"))
        np.testing.assert_array_equal(a.states[0], b.states[0])
        assert float(rows[i][1]) == pytest.approx(a.physical["true"][0, 0], abs=5e-4)
        assert float(rows[i][4]) == pytest.approx(a.physical["mean"][-1, 0], abs=5e-4)
        assert float(rows[i][6]) == pytest.approx(b.physical["mean"][-1, 0], abs=5e-4)
    d = logged["mcts"]["total_reward"].to_numpy() - logged["mpc"]["total_reward"].to_numpy()
    m = re.search(r"MCTS-DPW - MPC: ([-+\d.]+) \+- ([\d.]+) per trial", out)
    assert float(m.group(1)) == pytest.approx(d.mean(), abs=0.051)
    assert float(m.group(2)) == pytest.approx(d.std(ddof=1) / np.sqrt(3), abs=0.051)
    wins = re.search(r"MCTS-DPW collected more reward in (\d+) of 3 trials, MPC in (\d+)", out)
    assert (int(wins.group(1)), int(wins.group(2))) == (int((d > 0).sum()), int((d < 0).sum()))
    assert [r[8] for r in rows] == ["MCTS" if x > 0 else "MPC" if x < 0 else "tie" for x in d]
    png = folder / "trial0.png"
    assert f"figure: {png}" in out and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["inspect", str(folder)]) == 0  # the next command the demo suggests reads the logs
    assert capsys.readouterr().out.count("complete") == 6


@pytest.mark.slow
def test_demo_no_record_writes_nothing_and_same_seed_same_run(tmp_path, capsys, monkeypatch):
    from torchbamdp.demo import DemoConfig, run_demo

    monkeypatch.setenv("TORCHBAMDP_COMPILE", "0")
    out = _demo(tmp_path, capsys, "--no-record")
    assert "nothing written (--no-record)" in out and list(tmp_path.iterdir()) == []
    res = run_demo(DemoConfig(trials=3, steps=4, iterations=20, seed=5), record=False)
    assert res.folder is None and res.figure is None
    rows = [m.groups() for m in map(_ROW.match, out.splitlines()) if m]
    # same seed, same run: the library call repeats the command's trials
    np.testing.assert_allclose([float(r[2]) for r in rows], res.totals["mpc"], atol=0.051)
    np.testing.assert_allclose([float(r[3]) for r in rows], res.totals["mcts"], atol=0.051)
    assert res.report().splitlines()[1:4] == [ln for ln in out.splitlines() if _ROW.match(ln)]


@pytest.mark.parametrize("field,value", [("trials", 0), ("steps", 1.5), ("iterations", True),
                                         ("process_noise", -1.0), ("seed", -1)])
def test_demo_config_names_the_bad_field(field, value):
    from torchbamdp.demo import DemoConfig

    with pytest.raises(ValueError, match=f"DemoConfig.{field}: expected"):
        DemoConfig(**{field: value})


def test_demo_bad_option_exits_2(capsys):
    with pytest.raises(SystemExit) as e:
        main(["demo", "--iterations", "0"])
    assert e.value.code == 2 and "--iterations" in capsys.readouterr().err
