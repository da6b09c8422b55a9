import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import torchbamdp as tb
from torchbamdp.planners import DPWConfig, MCTSDPW, MPC, PositionController
from torchbamdp.recording import (TOPICS, LogError, inspect_log, load_runs, read_run, recover)


def _strict_messages(path):
    from mcap.reader import make_reader

    def no_constants(c):
        raise ValueError(f"non-standard JSON constant {c}")

    out = []
    with open(path, "rb") as fh:
        for schema, channel, msg in make_reader(fh).iter_messages():
            out.append((channel.topic, schema.name, json.loads(msg.data, parse_constant=no_constants), msg))
    return out


def test_round_trip_equals_the_trajectory(tmp_path):
    sc = tb.default_scenario().replace(process_noise_std=0.5)
    model = sc.make_model()
    tr = tb.simulate(sc, MCTSDPW(model, DPWConfig.paper_1d(n_iterations=20, simulations_in_flight=5)), trials=3,
                     steps=6, generator=torch.Generator().manual_seed(2), record=tmp_path / "run", seed=2)
    assert [p.name for p in tr.log_paths] == ["trial_000.mcap", "trial_001.mcap", "trial_002.mcap"]
    for i, p in enumerate(tr.log_paths):
        log = read_run(p)
        assert log.complete and log.outcome["status"] == "complete" and log.outcome["steps"] == 6
        np.testing.assert_allclose(log.states, tr.states[i].numpy(), rtol=1e-15, atol=0)
        np.testing.assert_allclose(log.means, tr.means[i].numpy(), rtol=1e-15, atol=0)
        np.testing.assert_allclose(log.covs, tr.covs[i].numpy(), rtol=1e-15, atol=0)
        np.testing.assert_allclose(log.actions, tr.actions[i].numpy(), rtol=1e-15)
        np.testing.assert_allclose(log.observations, tr.observations[i].numpy(), rtol=1e-15)
        np.testing.assert_allclose(log.rewards, tr.rewards[i].numpy(), rtol=1e-15)
        assert log.outcome["total_reward"] == pytest.approx(float(tr.total_reward[i]))
        assert log.run["seed"] == 2 and log.run["trial"] == i
        assert log.config["planner"]["n_iterations"] == 20 and log.config["scenario"]["process_noise_std"] == 0.5
        assert log.config["filter"]["bound_mode"] == "project" and "versions" in log.run
        assert log.run["versions"]["malloc"] in ("system", "tcmalloc", "jemalloc", "mimalloc", "unknown")
        q = log.planner[0]
        assert len(q["root_q"]) == DPWConfig.paper_1d(n_iterations=20).action_slots and q["tree_size"] == 21
        df = read_run(p, dataframe=True)
        # t = 0 .. 6; the default filters 1/m (param_form="inverse"), the physical mass is reported beside it
        assert len(df) == 7 and "mean.inv_m" in df.columns and "u.f" in df.columns
        np.testing.assert_array_equal(df["true.inv_m"].to_numpy(), tr.states[i, :, 2].numpy())
        np.testing.assert_allclose(df["physical_true.m"].to_numpy()[1:], 1.0 / tr.states[i, 1:, 2].numpy(),
                                   rtol=1e-12)
        assert np.isfinite(df["physical_mean.m"]).all()  # k = 0 too: the prior, from the run metadata
        assert df["time_s"].iloc[0] == 0.0 and df["step"].iloc[0] == 0 and np.isnan(df["u.f"].iloc[-1])
        np.testing.assert_array_equal(df["u.f"].to_numpy()[:-1], tr.actions[i, :, 0].numpy())


def test_every_message_is_strict_json_with_step_and_sim_time(tmp_path):
    sc = tb.default_scenario("planar-manipulation")
    tr = tb.simulate(sc, MPC(sc.make_model()), trials=1, steps=3, record=tmp_path / "r")
    msgs = _strict_messages(tr.log_paths[0])
    topics = {t for t, *_ in msgs}
    assert set(TOPICS) <= topics and {"/scene", "/tf"} <= topics
    assert {s for t, s, *_ in msgs if t == "/scene"} == {"foxglove.SceneUpdate"}
    for topic, _, data, msg in msgs:
        assert msg.log_time == msg.publish_time
        if topic in TOPICS:
            assert msg.log_time == round(data["time_s"] * 1e9) and data["time_s"] == pytest.approx((data["step"] + 1)
                                                                                                   * 0.1)
    planner = [d for t, _, d, _ in msgs if t == "/planner"]
    assert all("objective" in d and "status" in d for d in planner)
    belief = [d for t, _, d, _ in msgs if t == "/belief"][0]
    assert belief["cov_dim"] == 11 and len(belief["cov"]) == 121 and len(belief["cov_diagonal"]) == 11


def test_non_finite_values_are_written_as_null(tmp_path):
    from torchbamdp.recording import TrialWriter

    w = TrialWriter(tmp_path / "x.mcap", config={"a": 1}, run_info={"trial": 0},
                    names={"state": ["v", "p", "m"], "action": ["f"], "observation": ["v", "p"]}, dt=0.1)
    w.write_step(0, {"state": [math.nan, 1.0, 2.0], "mean": [0.0, math.inf, 1.0], "cov": [0.0] * 9,
                     "action": [1.0], "observation": [0.0, 0.0], "reward": -1.0, "belief_reward": math.nan,
                     "planner": {"value": math.nan}, "timing": {"plan_s": 0.0}})
    w.close(status="complete")
    msgs = {t: d for t, _, d, _ in _strict_messages(tmp_path / "x.mcap")}
    assert msgs["/true_state"]["values"][0] is None and msgs["/belief"]["mean"][1] is None
    assert msgs["/reward"]["belief_reward"] is None and msgs["/planner"]["value"] is None


_CHILD = r"""
import sys, time, torch, torchbamdp as tb
from torchbamdp.planners import PositionController
sc = tb.default_scenario()
def slow(t, rec):
    print("step", t, flush=True)
    time.sleep(0.05)
tb.simulate(sc, PositionController(sc.make_model()), trials=2, steps=1000, record=sys.argv[1], on_step=slow)
"""


def _run_child(folder: Path, sig: int, wait_steps: int = 6) -> None:
    p = subprocess.Popen([sys.executable, "-c", _CHILD, str(folder)], stdout=subprocess.PIPE, text=True)
    seen = 0
    deadline = time.time() + 60
    while seen < wait_steps and time.time() < deadline:
        line = p.stdout.readline()
        if line.startswith("step"):
            seen += 1
    os.kill(p.pid, sig)
    p.wait(timeout=30)
    assert seen >= wait_steps


@pytest.mark.slow
def test_sigkill_keeps_every_completed_step_and_recover_rewrites_them(tmp_path, capsys):
    _run_child(tmp_path / "killed", signal.SIGKILL)
    path = tmp_path / "killed" / "trial_001.mcap"
    log = read_run(path)
    assert not log.complete and log.outcome["status"] == "unfinished"
    assert log.steps >= 5  # every step reported before the kill is readable
    table = load_runs(tmp_path / "killed")
    assert set(table["status"]) == {"unfinished"}
    from torchbamdp.cli import main

    assert main(["inspect", str(path)]) == 0  # one row: unfinished, the complete steps on disk, no reward
    row = capsys.readouterr().out.strip().splitlines()[1].split()
    assert row[1] == "unfinished" and int(row[2]) >= log.steps and row[3] == "-"
    fixed = recover(path)
    back = read_run(fixed)
    assert back.complete and back.outcome["status"] == "recovered" and back.steps == log.steps
    np.testing.assert_array_equal(back.states, log.states)
    np.testing.assert_array_equal(back.covs, log.covs)
    assert inspect_log(fixed)["complete"]
    assert back.timing == log.timing  # timings are copied as written
    again = load_runs(tmp_path / "killed")
    assert len(again) == 2 and (again["path"] == str(fixed)).sum() == 1 and str(path) not in set(again["path"])


def _wait_for_a_step_on_disk(folder: Path, proc, deadline_s: float = 300.0) -> None:
    """Poll until some trial file in ``folder`` holds at least one complete step (a condition, not a sleep;
    the deadline only guards against a hung child)."""
    deadline = time.monotonic() + deadline_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, "the run ended before it was signalled"
        for f in folder.rglob("*.mcap"):
            try:
                if read_run(f).steps >= 1:
                    return
            except LogError:  # the file's header is still being written
                pass
        time.sleep(0.05)
    raise AssertionError("no step reached the disk")


@pytest.mark.slow
def test_sigterm_in_the_cli_marks_the_run_interrupted(tmp_path):
    code = ("import sys; from torchbamdp.cli import main; "
            "sys.exit(main(['run', '--planner', 'rollout', '--trials', '2', '--steps', '1000000', "
            f"'--no-progress', '--out', {str(tmp_path)!r}]))")
    p = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE, text=True)
    _wait_for_a_step_on_disk(tmp_path, p)
    p.send_signal(signal.SIGTERM)
    err = p.communicate(timeout=120)[1]
    assert p.returncode == 130, err
    assert err.strip().splitlines()[-1].startswith("torchbamdp: interrupted")
    files = sorted(tmp_path.rglob("*.mcap"))
    assert len(files) == 2
    for f in files:
        log = read_run(f)
        assert log.complete and log.outcome["status"] == "interrupted" and log.steps >= 1


def test_load_runs_table_and_bad_files(tmp_path):
    sc = tb.default_scenario()
    for noise in (0.1, 1.0):
        tb.simulate(sc.replace(process_noise_std=noise), PositionController(sc.make_model()), trials=2, steps=4,
                    record=tmp_path / f"n{noise}")
    t = load_runs(str(tmp_path / "*" / "*.mcap"))
    assert len(t) == 4 and set(t["scenario.process_noise_std"]) == {0.1, 1.0}
    assert set(t["status"]) == {"complete"} and (t["steps"] == 4).all()
    (tmp_path / "junk.mcap").write_bytes(b"hello")
    with pytest.raises(LogError, match="not an MCAP file"):
        read_run(tmp_path / "junk.mcap")
    with pytest.raises(LogError, match="no such file"):
        read_run(tmp_path / "missing.mcap")
    (tmp_path / "empty").mkdir()
    with pytest.raises(LogError, match="holds no .mcap"):
        load_runs(tmp_path / "empty")


def test_recording_is_on_by_default(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHBAMDP_RUNS_DIR", str(tmp_path / "default"))
    sc = tb.default_scenario()
    tr = tb.simulate(sc, PositionController(sc.make_model()), trials=1, steps=2)
    assert tr.log_paths and tr.log_paths[0].is_relative_to(tmp_path / "default")
    assert "_double-integrator_PositionController_seed0_" in tr.log_paths[0].parent.name
    off = tb.simulate(sc, PositionController(sc.make_model()), trials=1, steps=2, record=False)
    assert off.log_paths == []


def test_foxglove_layout_paths_name_real_topics_and_fields():
    from torchbamdp.recording.schemas import SCHEMAS

    from torchbamdp.plots import data_file

    layout = json.loads(data_file("foxglove_layout.json").read_text())
    for key, panel in layout["configById"].items():
        for p in panel.get("paths", []):
            topic, field = p["value"].split(".", 1)
            assert topic in TOPICS, key
            assert field.split(".")[0].split("[")[0] in SCHEMAS[TOPICS[topic]]["properties"], p["value"]
        for topic in panel.get("topics", {}):
            assert topic in ("/scene", "/tf")


def test_a_diverged_filter_update_does_not_crash_the_run(tmp_path):
    # An EKF whose update returns NaN for trial 1 at every step: the run goes on from that trial's predicted
    # belief (the true state moves on, so does the belief), and says so in the Trajectory and the log.
    from torchbamdp.filters import EKF

    class Flaky(EKF):
        def _update(self, mean, cov, u, o, *, innovation=False):
            m, c, inn = super()._update(mean, cov, u, o, innovation=innovation)
            m = m.clone()
            m[1] = float("nan")
            return m, c, inn

    sc = tb.default_scenario().replace(model_options={"param_form": "inverse"})  # consistent: no NIS outliers
    model = sc.make_model()
    tr = tb.simulate(sc, PositionController(model), trials=3, steps=4, filter=Flaky(model), record=tmp_path / "r")
    assert tr.update_ok[1].tolist() == [False] * 4 and bool(tr.update_ok[[0, 2]].all())
    assert bool(torch.isfinite(tr.means).all())
    ekf = EKF(model)
    for t in range(4):  # trial 1 follows its predictions
        pb = ekf.predict(tb.Belief(tr.means[1:2, t], tr.covs[1:2, t]), tr.actions[1:2, t])
        torch.testing.assert_close(tr.means[1:2, t + 1], pb.mean, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(tr.covs[1:2, t + 1], pb.cov, rtol=1e-12, atol=1e-12)
    assert read_run(tr.log_paths[1]).update_ok.tolist() == [False] * 4
    assert read_run(tr.log_paths[0]).update_ok.all()


def test_innovation_log_likelihood_is_nan_not_an_exception_for_a_singular_s():
    from torchbamdp.filters import EKF
    from torchbamdp.models import DoubleIntegrator1D

    ekf = EKF(DoubleIntegrator1D())
    mean = torch.tensor([[0.0, 0.0, 2.0]], dtype=torch.float64)
    _, _, inn = ekf._update(mean, torch.full((1, 3, 3), float("nan"), dtype=torch.float64),
                            torch.zeros(1, 1, dtype=torch.float64), torch.zeros(1, 2, dtype=torch.float64),
                            innovation=True)
    assert torch.isnan(inn.log_likelihood).all()


def _foxglove_json_schema(descriptor, defs=None):
    """A JSON Schema built from Foxglove's published protobuf definition (foxglove-schemas-protobuf), following
    Foxglove's JSON conventions: every field required, time as {sec, nsec}, enums as integers, bytes as
    base64 strings. Nothing about the message is written by hand here."""
    from google.protobuf.descriptor import FieldDescriptor as F

    scalar = {F.TYPE_DOUBLE: {"type": "number"}, F.TYPE_FLOAT: {"type": "number"},
              F.TYPE_BOOL: {"type": "boolean"}, F.TYPE_STRING: {"type": "string"},
              F.TYPE_BYTES: {"type": "string", "contentEncoding": "base64"}, F.TYPE_ENUM: {"type": "integer"}}
    for t in (F.TYPE_INT32, F.TYPE_INT64, F.TYPE_SINT32, F.TYPE_SINT64, F.TYPE_SFIXED32, F.TYPE_SFIXED64):
        scalar[t] = {"type": "integer"}
    for t in (F.TYPE_UINT32, F.TYPE_UINT64, F.TYPE_FIXED32, F.TYPE_FIXED64):
        scalar[t] = {"type": "integer", "minimum": 0}
    time = {"type": "object", "required": ["sec", "nsec"], "additionalProperties": False,
            "properties": {"sec": {"type": "integer", "minimum": 0},
                           "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}

    def field(f):
        if f.type == F.TYPE_MESSAGE:
            name = f.message_type.full_name
            item = time if name in ("google.protobuf.Timestamp", "google.protobuf.Duration") else \
                _foxglove_json_schema(f.message_type)
        else:
            item = scalar[f.type]
        repeated = f.is_repeated if hasattr(f, "is_repeated") else f.label == F.LABEL_REPEATED
        return {"type": "array", "items": item} if repeated else item

    return {"type": "object", "title": descriptor.full_name, "required": [f.name for f in descriptor.fields],
            "properties": {f.name: field(f) for f in descriptor.fields}}


def test_scene_and_tf_validate_against_foxglove_published_schemas(tmp_path):
    pytest.importorskip("foxglove_schemas_protobuf")
    jsonschema = pytest.importorskip("jsonschema")
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    validators = {"foxglove.SceneUpdate": jsonschema.Draft7Validator(_foxglove_json_schema(SceneUpdate.DESCRIPTOR)),
                  "foxglove.FrameTransform": jsonschema.Draft7Validator(
                      _foxglove_json_schema(FrameTransform.DESCRIPTOR))}
    assert "models" in validators["foxglove.SceneUpdate"].schema["properties"]["entities"]["items"]["required"]
    sc = tb.default_scenario("planar-manipulation")
    tr = tb.simulate(sc, PositionController(sc.make_model(), 8.0), trials=1, steps=3, record=tmp_path / "r")
    checked = 0
    for topic, schema, data, _ in _strict_messages(tr.log_paths[0]):
        if topic in ("/scene", "/tf"):
            errors = [e.message for e in validators[schema].iter_errors(data)]
            assert not errors, (topic, errors[:3])
            checked += 1
    assert checked == 6
    # the check can fail: an entity without one of Foxglove's required fields is rejected
    bad = next(d for t, _, d, _ in _strict_messages(tr.log_paths[0]) if t == "/scene")
    del bad["entities"][0]["texts"]
    assert not validators["foxglove.SceneUpdate"].is_valid(bad)
