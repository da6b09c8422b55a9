import json
import subprocess
import sys

import pytest

from torchbamdp.cli import main


def test_run_json_reports_paired_rewards_and_logs(capsys, tmp_path):
    from torchbamdp.recording import read_run

    assert main(["run", "--planner", "rollout", "--trials", "3", "--steps", "5", "--json", "--out",
                 str(tmp_path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["total_rewards"]) == 3 and out["config"]["trials"] == 3
    assert len(out["files"]) == 3
    assert [read_run(f).total_reward for f in out["files"]] == pytest.approx(out["total_rewards"])
    assert main(["run", "--planner", "rollout", "--trials", "1", "--steps", "2", "--json", "--no-record"]) == 0
    assert json.loads(capsys.readouterr().out)["files"] == []


def test_run_mcts_table(capsys):
    assert main(["run", "--planner", "mcts", "--iterations", "20", "--in-flight", "10", "--trials", "2", "--steps", "2"]) == 0
    assert "mean total reward" in capsys.readouterr().out


@pytest.mark.parametrize("argv,needle", [
    (["run", "--model", "foo"], "--model"),
    (["run", "--trials", "0"], "--trials"),
    (["run", "--process-noise", "-1"], "--process-noise"),
    (["run", "--reward", "l3"], "--reward"),
    (["sweep", "no-such-sweep"], "sweep"),
    (["inspect", "/no/such/file.mcap"], "no such file"),
    (["plot", "/no/such/dir"], "no such file"),
    (["recover", "/no/such/file.mcap"], "no such file"),
])
def test_bad_input_exits_2_with_one_line(argv, needle, capsys):
    try:  # in process (main is what the console script calls); one real process below
        code = main(argv)
    except SystemExit as e:  # argparse's own checks
        code = e.code
    err = capsys.readouterr().err
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in err


def test_bad_input_in_a_real_process_exits_2_with_one_line():
    p = subprocess.run([sys.executable, "-m", "torchbamdp", "run", "--trials", "0"], capture_output=True, text=True)
    assert p.returncode == 2 and p.stderr.strip().splitlines() == [
        "torchbamdp: error: argument --trials: --trials expects an integer >= 1, got 0"]


def test_sweep_file_writes_csv(tmp_path, capsys):
    spec = tmp_path / "s.json"
    spec.write_text(json.dumps({"name": "tiny", "base": {"model": "double-integrator"}, "swept": "process_noise_std",
                                "values": [0.1, 1.0], "planners": ["mpc", "rollout"]}))
    assert main(["sweep", str(spec), "--trials", "2", "--steps", "3", "--out", str(tmp_path), "--seed", "7"]) == 0
    (csv,) = tmp_path.glob("*sweep-tiny*seed7*.csv")
    rows = csv.read_text().strip().splitlines()
    assert len(rows) == 5 and rows[0].startswith("sweep,model,swept,x,planner")
    assert rows[0].split(",").index("seed") and all(r.split(",")[rows[0].split(",").index("seed")] == "7"
                                                    for r in rows[1:])
    capsys.readouterr()
    assert main(["plot", str(tmp_path), "--out", str(tmp_path / "fig")]) == 0
    made = capsys.readouterr().out.split()
    assert any(p.endswith("process_noise_std.png") for p in made) and any(p.endswith(".pdf") for p in made)


def test_foreign_and_empty_inputs_exit_2(tmp_path, capsys):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap file at all")
    (tmp_path / "empty").mkdir()
    for argv, needle in ((["inspect", str(bad)], "not an MCAP file"), (["plot", str(tmp_path / "empty")], "holds no")):
        assert main(argv) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0], lines


def test_sweep_iterations_override_the_sweeps_mcts_counts(tmp_path, capsys):
    spec = tmp_path / "s.json"
    spec.write_text(json.dumps({"name": "it", "swept": "process_noise_std", "values": [0.1], "planners": ["mcts"]}))
    assert main(["sweep", str(spec), "--iterations", "3", "5", "--trials", "1", "--steps", "1", "--no-record",
                 "--no-progress", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "mcts n=3" in out and "mcts n=5" in out


def test_paper_points_are_numeric_and_match_the_csv():
    from torchbamdp.plots import paper_points

    pp = paper_points("double-integrator", "process_noise_std")
    assert pp["x"].dtype.kind == "f" and len(pp) == 10
    mpc = pp[pp["planner"] == "MPC"].sort_values("x")
    assert mpc["x"].tolist()[0] == pytest.approx(0.1 ** 1.5) and mpc["mean_total_reward"].iloc[1] == pytest.approx(
        -19007.11246279398)
