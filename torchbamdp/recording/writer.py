"""Crash-safe MCAP recording of closed-loop runs: one file per trial, written while the run goes on."""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import platform
import re
import secrets
import subprocess
from pathlib import Path
from typing import Any, Sequence

from .schemas import FOXGLOVE_SCHEMAS, FORMAT_VERSION, SCHEMAS, TOPICS, schema_bytes

__all__ = ["RunRecorder", "TrialWriter", "RecordingError", "default_runs_dir", "run_folder_name", "to_json"]

PROFILE = "torchbamdp"


def default_runs_dir() -> Path:
    """Where runs are recorded unless told otherwise: ``$TORCHBAMDP_RUNS_DIR`` or ``./runs``."""
    return Path(os.environ.get("TORCHBAMDP_RUNS_DIR", "runs"))


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.=+-]+", "-", text).strip("-")


def run_folder_name(model: str, planner: str, *, seed: int | None = None, when: _dt.datetime | None = None) -> str:
    """``YYYYmmdd-HHMMSS-mmm_<model>_<planner>[_seed<S>]_<6 random hex>``: sorts by time, says what the run
    is, and is unique across processes (the random tag; folders are also created exclusively)."""
    when = when or _dt.datetime.now()
    parts = [when.strftime("%Y%m%d-%H%M%S-%f")[:-3], _slug(model) or "model", _slug(planner) or "planner"]
    if seed is not None:
        parts.append(f"seed{seed}")
    parts.append(secrets.token_hex(3))
    return "_".join(parts)


class RecordingError(ValueError):
    """A run that cannot be recorded as asked (folder taken, too many files), raised before any step."""


def _ensure_open_files(n: int, folder: Path) -> None:
    """Raise RecordingError before anything is written if ``n`` more files cannot be open at once (after
    raising the soft limit towards the hard one)."""
    try:
        import resource
    except ImportError:  # pragma: no cover
        return
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY:
        return
    in_use = len(os.listdir("/proc/self/fd")) if os.path.isdir("/proc/self/fd") else 16
    need = in_use + n + 16
    if need <= soft:
        return
    if hard == resource.RLIM_INFINITY or need <= hard:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (need if hard == resource.RLIM_INFINITY else hard, hard))
            return
        except (ValueError, OSError):
            pass
    raise RecordingError(f"trials: recording {n} trials keeps {n} files open, more than the open-file limit "
                         f"allows ({soft}, {in_use} in use; `ulimit -n`); record fewer trials per run, raise "
                         f"the limit, or pass record=False / --no-record (nothing was written to {folder})")


def _clean(x: Any) -> Any:
    """Replace NaN and infinities by None, recursively (JSON has no NaN; Foxglove rejects it)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def to_json(obj: Any) -> bytes:
    """Strict JSON bytes: non-finite numbers become null, and any that slips through raises."""
    return json.dumps(_clean(obj), allow_nan=False, separators=(",", ":")).encode()


def _versions() -> dict:
    import numpy

    import torch

    from ..runtime import malloc_library

    out = {"torchbamdp": _pkg_version(), "torch": torch.__version__, "numpy": numpy.__version__,
           "python": platform.python_version(), "malloc": malloc_library()}
    try:
        import mcap

        out["mcap"] = getattr(mcap, "__version__", "")
    except ImportError:  # pragma: no cover
        pass
    return out


def _pkg_version() -> str:
    from .. import __version__

    return __version__


def _git_revision() -> str:
    try:
        here = Path(__file__).resolve().parent
        r = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        return r.stdout.strip() if r.returncode == 0 else ""
    except (OSError, subprocess.SubprocessError):
        return ""


class TrialWriter:
    """One MCAP file for one trial. Flushes (closes the chunk) after every step, so a killed process keeps
    every completed step readable; :meth:`close` writes the outcome metadata and the summary.

    Args:
        path: the file to write.
        config: the run's configuration (written as metadata ``config``).
        run_info: seed, trial index, versions, revision (metadata ``run``).
        names: dict with ``state``, ``action``, ``observation`` name lists.
        dt: time step; log time is simulated time t * dt from zero, in nanoseconds.
        scene: also publish a Foxglove 3D scene (``/scene``, ``/tf``) of the true and the estimated box.
    """

    def __init__(self, path: Path, *, config: dict, run_info: dict, names: dict, dt: float,
                 scene: bool = False) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        try:
            self._fh = open(self.path, "xb")  # exclusive: never write over (or into) another run's file
        except FileExistsError:
            raise RecordingError(f"{self.path}: already exists (another run recording into the same folder?); "
                                 f"record into a new folder") from None
        # Unchunked: every record goes straight to the file, so a flush per step is cheap and a killed writer
        # loses nothing already flushed; the summary still indexes channels, statistics and metadata.
        self._w = Writer(self._fh, use_chunking=False, compression=CompressionType.NONE)
        self._w.start(profile=PROFILE, library=f"torchbamdp {_pkg_version()}")
        self._ch: dict[str, int] = {}
        for topic, sname in TOPICS.items():
            sid = self._w.register_schema(sname, "jsonschema", schema_bytes(SCHEMAS[sname]))
            self._ch[topic] = self._w.register_channel(topic, "json", sid)
        self.scene = scene
        if scene:
            for topic, sname in (("/scene", "foxglove.SceneUpdate"), ("/tf", "foxglove.FrameTransform")):
                sid = self._w.register_schema(sname, "jsonschema", schema_bytes(FOXGLOVE_SCHEMAS[sname]))
                self._ch[topic] = self._w.register_channel(topic, "json", sid)
        self._w.add_metadata("config", {k: to_json(v).decode() for k, v in config.items()})
        self._w.add_metadata("run", {"format_version": FORMAT_VERSION,
                                     **{k: (v if isinstance(v, str) else to_json(v).decode())
                                        for k, v in run_info.items()}})
        self._w.flush()
        self.names = names
        self.dt = float(dt)
        self.steps = 0
        self.cumulative = 0.0
        self.update_failures = 0
        self._closed = False

    def _add(self, topic: str, t_ns: int, msg: dict) -> None:
        self._w.add_message(self._ch[topic], log_time=t_ns, data=to_json(msg), publish_time=t_ns,
                            sequence=self.steps)

    def write_step(self, step: int, rec: dict) -> None:
        """Write one step; ``rec`` holds plain lists/floats for this trial (see :class:`RunRecorder`)."""
        t_s = (step + 1) * self.dt
        t_ns = int(round(t_s * 1e9))
        head = {"step": step, "time_s": t_s}
        sn, an, on = self.names["state"], self.names["action"], self.names["observation"]
        s, mean, cov = rec["state"], rec["mean"], rec["cov"]
        d = len(mean)
        diag = [cov[i * d + i] for i in range(d)]
        self.cumulative += rec["reward"]
        self.update_failures += not rec.get("update_ok", True)
        phys = rec.get("physical")  # {"names", "mean", "std", "true"} of the physical parameters
        self._add("/true_state", t_ns, {**head, "values": s, "names": sn, "named": dict(zip(sn, s)),
                                        **({"physical": dict(zip(phys["names"], phys["true"]))} if phys else {})})
        self._add("/belief", t_ns, {**head, "mean": mean, "cov": cov, "cov_dim": d, "cov_diagonal": diag,
                                    "std": [math.sqrt(max(v, 0.0)) if math.isfinite(v) else None for v in diag],
                                    "names": sn, "named_mean": dict(zip(sn, mean)),
                                    "update_ok": bool(rec.get("update_ok", True)),
                                    **({"physical": {k: phys[k] for k in ("names", "mean", "std")}} if phys else {})})
        self._add("/action", t_ns, {**head, "values": rec["action"], "named": dict(zip(an, rec["action"]))})
        self._add("/observation", t_ns, {**head, "values": rec["observation"],
                                         "named": dict(zip(on, rec["observation"]))})
        self._add("/reward", t_ns, {**head, "reward": rec["reward"], "belief_reward": rec["belief_reward"],
                                    "cumulative": self.cumulative})
        self._add("/planner", t_ns, {**head, **rec["planner"]})
        self._add("/timing", t_ns, {**head, **rec["timing"]})
        if self.scene:
            self._scene(t_ns, s, mean)
        self.steps += 1
        self._w.flush()
        self._fh.flush()

    def _scene(self, t_ns: int, s: Sequence[float], mean: Sequence[float]) -> None:
        ts = {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}

        def quat(theta):
            return {"x": 0.0, "y": 0.0, "z": math.sin(theta / 2), "w": math.cos(theta / 2)}

        def box(ident, st, color):
            return {"timestamp": ts, "frame_id": "world", "id": ident, "lifetime": {"sec": 0, "nsec": 0},
                    "frame_locked": False,
                    "cubes": [{"pose": {"position": {"x": st[0], "y": st[1], "z": 0.25}, "orientation": quat(st[2])},
                               "size": {"x": 1.0, "y": 1.0, "z": 0.5}, "color": color}],
                    # every other field of foxglove.SceneEntity, empty (Foxglove's JSON schema requires them)
                    "metadata": [], "arrows": [], "spheres": [], "cylinders": [], "lines": [], "triangles": [],
                    "texts": [], "models": []}

        self._add("/scene", t_ns, {"deletions": [], "entities": [
            box("true_box", s, {"r": 0.2, "g": 0.5, "b": 1.0, "a": 0.9}),
            box("belief_box", mean, {"r": 1.0, "g": 0.5, "b": 0.1, "a": 0.4})]})
        self._add("/tf", t_ns, {"timestamp": ts, "parent_frame_id": "world", "child_frame_id": "box",
                                "translation": {"x": s[0], "y": s[1], "z": 0.0}, "rotation": quat(s[2])})

    def close(self, *, status: str, total_reward: float | None = None, sync: bool = False, **extra) -> None:
        """Write the outcome (metadata ``outcome``, last; ``extra`` entries too) and the summary, then close
        the file (``sync``: fsync it first, for atomic replacement)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._w.add_metadata("outcome", {"status": status, "steps": str(self.steps),
                                             "update_failures": str(self.update_failures),
                                             "total_reward": to_json(self.cumulative if total_reward is None
                                                                     else total_reward).decode(),
                                             **{k: to_json(v).decode() for k, v in extra.items()}})
            self._w.finish()
            if sync:
                self._fh.flush()
                os.fsync(self._fh.fileno())
        finally:
            self._fh.close()


class RunRecorder:
    """Records the B trials of one :func:`~torchbamdp.simulate` run into a folder, one file per trial
    (``trial_000.mcap``, ...). Use as ``on_step`` sink; :meth:`close` marks the outcome.

    Args:
        folder: the run's folder (created).
        config: the run configuration (scenario, planner, filter, ...), written into every file.
        trials: B. names: state/action/observation names. dt: the model's time step.
        trial_ids: ids of the trials (file names and metadata). seed: the environment seed when known.
        scene: publish the Foxglove scene (planar runs).
        initial: ``state`` (B, S), ``mean`` (B, S), ``cov`` (B, S, S) at t = 0 (metadata ``run``).
    """

    def __init__(self, folder: Path, *, config: dict, trials: int, names: dict, dt: float,
                 trial_ids: Sequence[int] | None = None, seed: int | None = None, scene: bool = False,
                 initial: dict | None = None, planner_seed: int | None = None,
                 exclusive_folder: bool = False) -> None:
        self.folder = Path(folder)
        ids = list(range(trials)) if trial_ids is None else [int(i) for i in trial_ids]
        _ensure_open_files(len(ids), self.folder)
        try:
            self.folder.mkdir(parents=True, exist_ok=not exclusive_folder)
        except FileExistsError:
            raise RecordingError(f"{self.folder}: run folder already exists; record into a new folder") from None
        except OSError as e:
            raise RecordingError(f"{self.folder}: cannot create the record folder ({e.strerror or e})") from None
        versions, rev = _versions(), _git_revision()
        self.writers = []
        for row, i in enumerate(ids):
            info = {"trial": i, "trials": trials, "seed": seed, "planner_seed": planner_seed, "versions": versions,
                    "git_revision": rev, "created": _dt.datetime.now().isoformat(timespec="seconds")}
            if initial is not None:
                info["initial_state"] = initial["state"][row].tolist()
                info["initial_mean"] = initial["mean"][row].tolist()
                info["initial_cov"] = initial["cov"][row].flatten().tolist()
                if initial.get("physical") is not None:  # k = 0 of the physical parameters (the prior)
                    (pm0, ps0), pt0 = initial["physical"]
                    info["initial_physical"] = {"mean": pm0[row].tolist(), "std": ps0[row].tolist(),
                                                "true": pt0[row].tolist()}
            try:
                self.writers.append(TrialWriter(self.folder / f"trial_{i:03d}.mcap", config=config,
                                                run_info=info, names=names, dt=dt, scene=scene))
            except BaseException:
                self.close("error: could not open every trial file")
                raise

    @property
    def paths(self) -> list[Path]:
        return [w.path for w in self.writers]

    def write_step(self, t: int, rec: dict) -> None:
        """``rec``: the step record of :func:`~torchbamdp.simulate` (batched tensors)."""
        b = rec["belief"]
        means = b.mean.tolist()
        covs = b.cov.flatten(1).tolist()
        states = rec["state"].tolist()
        acts = rec["action"].tolist()
        obs = rec["observation"].tolist()
        rew = rec["reward"].tolist()
        brew = rec["belief_reward"].tolist()
        info = rec["info"]
        B = len(self.writers)
        ok = rec["update_ok"].tolist() if "update_ok" in rec else [True] * B
        stats = _planner_stats(info, B, rec.get("planner_name", ""), rec.get("value"))
        phys = rec.get("physical")
        phys = [{"names": phys["names"], **{k: phys[k][i] for k in ("mean", "std", "true")}} for i in range(B)] \
            if phys else [None] * B
        timing = {"plan_s": rec["plan_time_s"], "plan_s_per_trial": rec["plan_time_s"] / B,
                  "step_wall_s": rec.get("step_wall_s", rec["plan_time_s"])}
        for i, w in enumerate(self.writers):
            if w._closed:  # a trial stopped early (fail_trial)
                continue
            try:
                w.write_step(t, {"state": states[i], "mean": means[i], "cov": covs[i], "action": acts[i],
                                 "observation": obs[i], "reward": rew[i], "belief_reward": brew[i],
                                 "planner": stats[i], "timing": timing, "update_ok": ok[i], "physical": phys[i]})
            except OSError as e:  # a full disk, a quota, a vanished folder: name the file, keep what is on disk
                raise RecordingError(f"{w.path}: cannot write step {t} ({e.strerror or e}); the steps before it "
                                     f"are on disk (`torchbamdp recover {w.path}` rewrites them)") from e

    def fail_trial(self, row: int, status: str, **extra) -> None:
        """Close trial ``row``'s file now with ``status`` (and ``extra`` outcome entries: the failed step and
        method); its earlier steps stay, later steps are not written."""
        self.writers[row].close(status=status, **extra)

    def close(self, status: str) -> None:
        """Close every trial file with ``status``, even if closing one of them fails (that error is raised
        after the others are closed)."""
        first: BaseException | None = None
        for w in self.writers:
            try:
                w.close(status=status)
            except BaseException as e:  # keep closing the others
                first = first or e
        if first is not None:
            raise first


def _row(x, i):
    if hasattr(x, "ndim") and hasattr(x, "tolist") and not isinstance(x, (list, tuple)):  # a tensor
        return x[i].tolist() if x.ndim > 0 else x.item()
    if isinstance(x, (list, tuple)) and len(x) > i:
        return x[i]
    return None


def _planner_stats(info: dict, B: int, name: str, value) -> list[dict]:
    out = []
    for i in range(B):
        d: dict[str, Any] = {"planner": name, "value": _row(value, i) if value is not None else None}
        ra = info.get("root_actions")
        if ra is not None:
            acts = ra[i]
            d["root_action_dim"] = int(acts.shape[-1])
            d["root_actions"] = acts.flatten().tolist()
            d["root_q"] = _row(info["root_q"], i)
            d["root_n"] = _row(info["root_n"], i)
            d["tree_size"] = int(info["tree_size"][i])
            d["max_depth"] = int(info["max_depth"][i])
        for key in ("objective", "status", "fallback"):
            if key in info:
                v = _row(info[key], i)
                d[key] = bool(v) if key == "fallback" and v is not None else v
        out.append(d)
    return out
