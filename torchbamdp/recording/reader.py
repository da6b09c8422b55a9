"""Reading torchbamdp MCAP logs: one run back into arrays, many runs into a table, and recovery."""

from __future__ import annotations

import glob as _glob
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from .schemas import TOPICS, TUNING_TOPIC

__all__ = ["RunLog", "LogError", "read_run", "load_runs", "find_logs", "recover", "inspect_log"]


class LogError(ValueError):
    """A file that is missing, not MCAP, not a torchbamdp log, or damaged beyond reading."""


@dataclass(frozen=True)
class RunLog:
    """One trial read back from its MCAP file, shaped like a :class:`~torchbamdp.Trajectory` row.

    Attributes:
        states: np.ndarray        # (T+1, S) true augmented states (row 0 from the metadata)
        means: np.ndarray         # (T+1, S)
        covs: np.ndarray          # (T+1, S, S)
        actions: np.ndarray       # (T, U)
        observations: np.ndarray  # (T, Z)
        rewards: np.ndarray       # (T,)
        belief_rewards: np.ndarray  # (T,)
        plan_time_s: np.ndarray   # (T,) planning time per trial (the batch's time / B)
        update_ok: np.ndarray     # (T,) bool, False where the update failed (the predicted belief was kept) or
            its innovation was an outlier (NIS above the chi-square 99.9% point)
        planner: list of per-step planner statistics dicts
        timing: list of per-step timing dicts as written (``plan_s`` for the batch, ``step_wall_s``)
        config: the run configuration (scenario, model, planner, filter, ...)
        run: seed, trial, versions, git revision
        outcome: status, steps, total_reward; ``{"status": "unfinished"}`` for a file cut short
        complete: False when the file has no summary (the writer was killed) or is unfinished
        path: the file
        physical: the physical parameters (``Model.physical_params``; under ``param_form="inverse"`` the state
            holds 1/m): {"names": [...], "mean": (T+1, P), "std": (T+1, P), "true": (T+1, P)} for k = 0..T
            (T rows, after each step, in logs written before k = 0 was recorded), or None for logs without them
        tuning: the ``/tuning`` messages of a tuning log (:func:`torchbamdp.tuning.tune`), one dict per optimiser
            step; empty for closed-loop runs (a tuning log has no closed-loop steps)
    """

    states: np.ndarray
    means: np.ndarray
    covs: np.ndarray
    actions: np.ndarray
    observations: np.ndarray
    rewards: np.ndarray
    belief_rewards: np.ndarray
    plan_time_s: np.ndarray
    update_ok: np.ndarray
    planner: list = field(default_factory=list)
    timing: list = field(default_factory=list)
    config: dict = field(default_factory=dict)
    run: dict = field(default_factory=dict)
    outcome: dict = field(default_factory=dict)
    complete: bool = True
    path: str = ""
    physical: dict | None = None
    tuning: list = field(default_factory=list)

    @property
    def steps(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def total_reward(self) -> float:
        return float(self.rewards.sum())

    def to_dataframe(self):
        """One row per time index k = 0..T (t = 0 included): ``step`` k, ``time_s`` k dt, the true state,
        belief mean and std at k by name (``true.<name>``, ``mean.<name>``, ``std.<name>``), and the action
        taken at k with its rewards (``u.<name>``, ``reward``, ``belief_reward``, ``plan_time_s``; NaN in the
        last row, after the final step); with ``physical`` also ``physical_true.<name>``, ``physical_mean.<name>``
        and ``physical_std.<name>`` (k = 0 from the run metadata; NaN there in logs written before it was)."""
        import pandas as pd

        model = self.config.get("model", {})
        names = list(model.get("state_names", [])) + list(model.get("param_names", []))
        act_names = model.get("action_names", [])
        dt = model.get("dt", 1.0)
        T = self.steps

        def pad(a: np.ndarray) -> np.ndarray:  # (T, ...) -> (T+1, ...), NaN after the last step
            return np.concatenate([a.astype(np.float64), np.full((1,) + a.shape[1:], np.nan)])

        d: dict[str, Any] = {"step": np.arange(T + 1), "time_s": np.arange(T + 1) * dt,
                             "reward": pad(self.rewards), "belief_reward": pad(self.belief_rewards),
                             "plan_time_s": pad(self.plan_time_s)}
        for j in range(self.actions.shape[1]):
            d[f"u.{act_names[j] if j < len(act_names) else j}"] = pad(self.actions[:, j])
        std = np.sqrt(np.clip(np.diagonal(self.covs, axis1=1, axis2=2), 0, None))
        for j in range(self.states.shape[1]):
            n = names[j] if j < len(names) else str(j)
            d[f"true.{n}"] = self.states[:, j]
            d[f"mean.{n}"] = self.means[:, j]
            d[f"std.{n}"] = std[:, j]
        if self.physical:  # k = 0 from the run metadata (NaN in logs written before it was recorded)
            for j, n in enumerate(self.physical["names"]):
                for k in ("true", "mean", "std"):
                    col = self.physical[k][:, j].astype(np.float64)
                    d[f"physical_{k}.{n}"] = np.concatenate([np.full(T + 1 - col.shape[0], np.nan), col])
        return pd.DataFrame(d)


def _check_path(path: Path) -> Path:
    path = Path(path)
    if not path.exists():
        raise LogError(f"{path}: no such file")
    if path.is_dir():
        raise LogError(f"{path}: is a folder (expected an .mcap file)")
    with path.open("rb") as fh:
        if fh.read(8) != b"\x89MCAP0\r\n":
            raise LogError(f"{path}: not an MCAP file (bad magic bytes)")
    return path


def _decode_meta(rec) -> dict:
    out = {}
    for k, v in rec.metadata.items():
        try:
            out[k] = json.loads(v)
        except ValueError:
            out[k] = v
    return out


def _stream(path: Path):
    """Yield (kind, record) for every record up to the first damaged one, in file order."""
    from mcap.records import Channel, Footer, Message, Metadata
    from mcap.stream_reader import StreamReader

    channels: dict[int, str] = {}
    with path.open("rb") as fh:
        try:
            for rec in StreamReader(fh, validate_crcs=False).records:
                if isinstance(rec, Message):
                    yield "message", (channels.get(rec.channel_id, ""), rec)
                elif isinstance(rec, Metadata):
                    yield "metadata", rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Footer):
                    yield "footer", rec
        except Exception:  # a truncated file ends in a partial record
            yield "truncated", None


def _collect(path: Path) -> tuple[dict, dict[str, dict[int, dict]], bool]:
    meta: dict[str, dict] = {}
    per_topic: dict[str, dict[int, dict]] = {t: {} for t in (*TOPICS, TUNING_TOPIC)}
    footer = False
    for kind, rec in _stream(path):
        if kind == "metadata":
            meta[rec.name] = _decode_meta(rec)
        elif kind == "message":
            topic, msg = rec
            if topic in per_topic:
                m = json.loads(msg.data)
                per_topic[topic][m["step"]] = m
        elif kind == "footer":
            footer = True
    return meta, per_topic, footer


def _arr(x) -> np.ndarray:
    return np.array([[math.nan if v is None else v for v in row] for row in x], dtype=np.float64)


def _physical(per_topic, steps, run: dict | None = None) -> dict | None:
    bel = [per_topic["/belief"][s].get("physical") for s in steps]
    tru = [per_topic["/true_state"][s].get("physical") for s in steps]
    if not steps or any(b is None for b in bel) or any(t is None for t in tru):
        return None
    names = bel[0]["names"]
    mean, std = [b["mean"] for b in bel], [b["std"] for b in bel]
    true = [[t[n] for n in names] for t in tru]
    first = (run or {}).get("initial_physical")  # k = 0 (the prior), in the run metadata of newer logs
    if first is not None:
        mean, std, true = [first["mean"]] + mean, [first["std"]] + std, [first["true"]] + true
    return {"names": names, "mean": _arr(mean), "std": _arr(std), "true": _arr(true)}


def read_run(path: str | Path, *, dataframe: bool = False):
    """Read one trial's file into a :class:`RunLog` (or, with ``dataframe=True``, a pandas DataFrame).

    Files cut short (a killed writer) are read up to their last complete step and returned with
    ``complete=False`` and ``outcome["status"] == "unfinished"``; :func:`recover` rewrites them.

    Raises:
        LogError: missing file, not MCAP, or not a torchbamdp log.
    """
    path = _check_path(Path(path))
    meta, per_topic, footer = _collect(path)
    if "config" not in meta or "run" not in meta:
        raise LogError(f"{path}: not a torchbamdp log (no config/run metadata)")
    tuning_msgs = per_topic.pop(TUNING_TOPIC)
    tuning = [tuning_msgs[k] for k in sorted(tuning_msgs)]
    steps = sorted(set.intersection(*(set(v) for v in per_topic.values())))
    steps = [s for i, s in enumerate(steps) if s == i]  # the complete prefix 0..T-1
    run = meta["run"]
    S = len(run.get("initial_state", [])) or (len(per_topic["/belief"][steps[0]]["mean"]) if steps else 0)

    def col(topic, key):
        return [per_topic[topic][s][key] for s in steps]

    states = _arr([run.get("initial_state", [math.nan] * S)] + col("/true_state", "values"))
    means = _arr([run.get("initial_mean", [math.nan] * S)] + col("/belief", "mean"))
    covs = _arr([run.get("initial_cov", [math.nan] * S * S)] + col("/belief", "cov")).reshape(-1, S, S) if S else np.zeros((1, 0, 0))
    U = len(meta["config"].get("model", {}).get("action_names", [])) or 1
    Z = len(meta["config"].get("model", {}).get("observation_names", [])) or 1
    outcome = meta.get("outcome", {"status": "unfinished", "steps": len(steps)})
    log = RunLog(
        states=states, means=means, covs=covs,
        actions=_arr(col("/action", "values")).reshape(-1, U),
        observations=_arr(col("/observation", "values")).reshape(-1, Z),
        rewards=np.array([math.nan if v is None else v for v in col("/reward", "reward")], dtype=np.float64),
        belief_rewards=np.array([math.nan if v is None else v for v in col("/reward", "belief_reward")],
                                dtype=np.float64),
        plan_time_s=np.array(col("/timing", "plan_s_per_trial"), dtype=np.float64),
        update_ok=np.array([per_topic["/belief"][s].get("update_ok", True) for s in steps], dtype=bool),
        planner=[per_topic["/planner"][s] for s in steps],
        timing=[{k: v for k, v in per_topic["/timing"][s].items() if k not in ("step", "time_s")} for s in steps],
        config=meta["config"], run=run, outcome=outcome, complete=footer and "outcome" in meta, path=str(path),
        physical=_physical(per_topic, steps, run),
        tuning=tuning)
    return log.to_dataframe() if dataframe else log


def find_logs(paths_or_glob: str | Path | Iterable[str | Path]) -> list[Path]:
    """Expand files, folders (searched recursively for ``*.mcap``) and glob patterns, sorted.

    A file ``X.mcap`` is left out when ``X.recovered.mcap`` (written by :func:`recover`) is found beside it,
    so that a recovered trial is counted once.
    """
    items = [paths_or_glob] if isinstance(paths_or_glob, (str, Path)) else list(paths_or_glob)
    out: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            found = sorted(p.rglob("*.mcap"))
            if not found:
                raise LogError(f"{p}: folder holds no .mcap files")
            out.extend(found)
        elif p.exists():
            out.append(p)
        else:
            hits = sorted(Path(h) for h in _glob.glob(str(item), recursive=True))
            if not hits:
                raise LogError(f"{item}: no such file, folder or matching pattern")
            out.extend(h for h in hits if h.is_file())
    found_set = set(out)
    return [p for p in out if p.with_suffix(".recovered.mcap") not in found_set or p.name.endswith(".recovered.mcap")]


def _summary_meta(path: Path) -> tuple[dict, bool, dict]:
    """Metadata records via the summary's index (no message decoding); (meta, complete, stats)."""
    from mcap.reader import SeekingReader

    with path.open("rb") as fh:
        try:
            reader = SeekingReader(fh, validate_crcs=False)
            summary = reader.get_summary()
            meta = {m.name: _decode_meta(m) for m in reader.iter_metadata()}
            stats = {}
            if summary is not None and summary.statistics is not None:
                st = summary.statistics
                counts = {summary.channels[c].topic: n for c, n in st.channel_message_counts.items()}
                stats = {"message_count": st.message_count, "start_ns": st.message_start_time,
                         "end_ns": st.message_end_time, "topic_counts": counts}
            return meta, summary is not None, stats
        except Exception:
            pass
    meta = {}
    counts: dict[str, int] = {}
    for kind, rec in _stream(path):
        if kind == "metadata":
            meta[rec.name] = _decode_meta(rec)
        elif kind == "message":
            counts[rec[0]] = counts.get(rec[0], 0) + 1
    return meta, False, {"message_count": sum(counts.values()), "topic_counts": counts}


def _flatten(prefix: str, d: Any, out: dict) -> None:
    if isinstance(d, dict):
        for k, v in d.items():
            _flatten(f"{prefix}.{k}" if prefix else k, v, out)
    elif isinstance(d, list) and len(d) == 1:
        out[prefix] = d[0]
    elif isinstance(d, list):
        out[prefix] = json.dumps(d)
    else:
        out[prefix] = d


def load_runs(paths_or_glob: str | Path | Iterable[str | Path], *, skip_unreadable: bool = True):
    """A pandas DataFrame with one row per trial file: configuration fields and outcome as columns.

    Reads only the metadata records through the summary index, never the step messages, so it is fast
    over thousands of files. Unfinished files appear with ``status == "unfinished"``.

    Args:
        skip_unreadable: a file that is not a readable torchbamdp log (a stray file, a header cut by a full
            disk) is skipped with a ``UserWarning`` naming it, so one bad file does not hide a folder's good
            logs; a :class:`LogError` is still raised when no file at all is readable. False: raise at the
            first unreadable file.
    """
    import warnings

    import pandas as pd

    rows, bad = [], []
    for p in find_logs(paths_or_glob):
        try:
            _check_path(p)
            meta, complete, _ = _summary_meta(p)
            if "config" not in meta:
                raise LogError(f"{p}: not a torchbamdp log (no config metadata)")
        except LogError as e:
            if not skip_unreadable:
                raise
            bad.append(e)
            continue
        row: dict[str, Any] = {"path": str(p)}
        _flatten("", {k: v for k, v in meta["config"].items() if k != "model"}, row)
        run = meta.get("run", {})
        for k in ("trial", "trials", "seed", "git_revision", "created"):
            row[k] = run.get(k)
        out = meta.get("outcome", {"status": "unfinished"})
        row["status"] = out.get("status", "unfinished") if complete or "outcome" in meta else "unfinished"
        row["steps"] = out.get("steps")
        row["total_reward"] = out.get("total_reward")
        uf = out.get("update_failures")  # steps whose update failed or was an NIS outlier (update_ok False)
        row["update_failures"] = int(uf) if uf is not None else None
        rows.append(row)
    if bad and not rows:
        raise bad[0]
    for e in bad:
        warnings.warn(f"skipped {e}", UserWarning, stacklevel=2)
    return pd.DataFrame(rows)


def inspect_log(path: str | Path) -> dict:
    """Topics, message counts, duration, configuration and outcome of one file (plain data)."""
    path = _check_path(Path(path))
    meta, complete, stats = _summary_meta(path)
    if "config" not in meta:
        raise LogError(f"{path}: not a torchbamdp log (no config metadata)")
    dur = None
    if stats.get("end_ns") is not None:
        dur = (stats["end_ns"] - 0) / 1e9
    return {"path": str(path), "complete": complete and "outcome" in meta, "topics": stats.get("topic_counts", {}),
            "messages": stats.get("message_count"), "duration_s": dur, "config": meta["config"],
            "run": {k: v for k, v in meta.get("run", {}).items() if not k.startswith("initial_")},
            "outcome": meta.get("outcome", {"status": "unfinished"})}


def _recover_tuning(log: RunLog, tmp: Path, src: Path) -> None:
    """The ``/tuning`` messages of ``log`` rewritten into ``tmp`` (outcome: ``recovered``, or the old one)."""
    from ..tuning.log import TuningWriter

    run = {k: v for k, v in log.run.items() if k not in ("format_version", "versions", "git_revision", "created")}
    w = TuningWriter(tmp, config=log.config, run_info={**run, "recovered_from": str(src)})
    try:
        for m in log.tuning:
            w.write_step({k: v for k, v in m.items() if k != "time_s"})
    finally:
        old = {k: v for k, v in log.outcome.items() if k not in ("status", "steps")} if log.complete else {}
        w.close(status="recovered" if not log.complete else log.outcome.get("status", "complete"), sync=True, **old)


def recover(path: str | Path, out: str | Path | None = None, *, force: bool = False) -> Path:
    """Rewrite every complete step of a (possibly unfinished) log into a valid, finished file.

    The outcome is ``recovered`` with the number of steps kept (a tuning log: every complete ``/tuning``
    message, :class:`~torchbamdp.tuning.TuningWriter`). Returns the new file's path
    (default: ``<name>.recovered.mcap`` beside the input). Atomic: the file is written beside its
    destination under a temporary name that scans ignore (``.<name>.<pid>.partial``), fsynced, then
    renamed with ``os.replace``; on any failure (a full disk) the temporary file is removed and nothing is
    left that :func:`find_logs` would pick up.

    Raises:
        LogError: unreadable source, an existing destination without ``force``, or a failed write.
    """
    import os
    import secrets

    from .writer import TrialWriter

    src = _check_path(Path(path))
    dst = Path(out) if out is not None else src.with_suffix(".recovered.mcap")
    if dst.exists() and not force:
        raise LogError(f"{dst}: already exists; pass force=True (--force) to replace it")
    if dst.resolve() == src.resolve():
        raise LogError(f"{dst}: the output would replace its own source; choose another --out")
    log = read_run(src)
    model = log.config.get("model", {})
    names = {"state": list(model.get("state_names", [])) + list(model.get("param_names", [])),
             "action": list(model.get("action_names", [])), "observation": list(model.get("observation_names", []))}
    tmp = dst.parent / f".{dst.name}.{os.getpid()}.{secrets.token_hex(3)}.partial"
    scene = model.get("class") == "PlanarManipulation" or \
        log.config.get("scenario", {}).get("model") == "planar-manipulation"
    try:
        if log.tuning and not log.steps:  # a tuning log: every complete /tuning message
            _recover_tuning(log, tmp, src)
            os.replace(tmp, dst)
            return dst
        w = TrialWriter(tmp, config=log.config, run_info={**log.run, "recovered_from": str(src)}, names=names,
                        dt=float(model.get("dt", 1.0)), scene=scene)
        try:
            ph = log.physical
            k0 = 0 if ph is None else len(ph["mean"]) - log.steps  # 1 where k = 0 (the prior) is recorded
            for t in range(log.steps):
                p = {k: v for k, v in log.planner[t].items() if k not in ("step", "time_s")}
                phys = None if ph is None else {"names": ph["names"], **{k: ph[k][k0 + t].tolist()
                                                                         for k in ("mean", "std", "true")}}
                w.write_step(t, {"state": log.states[t + 1].tolist(), "mean": log.means[t + 1].tolist(),
                                 "cov": log.covs[t + 1].flatten().tolist(), "action": log.actions[t].tolist(),
                                 "observation": log.observations[t].tolist(), "reward": float(log.rewards[t]),
                                 "belief_reward": float(log.belief_rewards[t]), "planner": p,
                                 "timing": log.timing[t],
                                 "update_ok": bool(log.update_ok[t]), "physical": phys})
        finally:
            w.close(status="recovered" if not log.complete else log.outcome.get("status", "complete"), sync=True)
        os.replace(tmp, dst)
    except OSError as e:
        raise LogError(f"{dst}: could not write the recovered file ({e.strerror or e}); nothing was "
                       f"replaced") from None
    finally:
        if tmp.exists():
            tmp.unlink()
    return dst
