"""Tuning progress as an MCAP file: one ``/tuning`` message per optimiser step (JSON, Foxglove plots it)."""

from __future__ import annotations

import datetime as _dt
from pathlib import Path

__all__ = ["TuningWriter", "TUNING_TOPIC", "read_tuning"]

from ..recording.schemas import TUNING_SCHEMA, TUNING_TOPIC


class TuningWriter:
    """One unchunked MCAP file with the ``/tuning`` topic, flushed every step (a killed run keeps its steps).

    Log time = publish time = (step + 1) seconds, so Foxglove's plot panel shows the learning curve over
    optimiser steps. Metadata ``config`` (policy, objective, model, tuning settings), ``run`` (seed, versions,
    git revision) and, last, ``outcome`` (status, steps, best step and return): :func:`~torchbamdp.recording.
    read_run` reads the file (``RunLog.tuning`` holds the step messages).

    Args:
        path: the file.
        config: plain-data configuration.
        run_info: seed and other run facts.
    """

    def __init__(self, path: str | Path, *, config: dict, run_info: dict) -> None:
        from mcap.writer import CompressionType, Writer

        from ..recording.schemas import FORMAT_VERSION, schema_bytes
        from ..recording.writer import PROFILE, _git_revision, _pkg_version, _versions, to_json

        self._json = to_json
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "wb")
        self._w = Writer(self._fh, use_chunking=False, compression=CompressionType.NONE)
        self._w.start(profile=PROFILE, library=f"torchbamdp {_pkg_version()}")
        sid = self._w.register_schema(TUNING_SCHEMA["title"], "jsonschema", schema_bytes(TUNING_SCHEMA))
        self._ch = self._w.register_channel(TUNING_TOPIC, "json", sid)
        self._w.add_metadata("config", {k: to_json(v).decode() for k, v in config.items()})
        info = {"format_version": FORMAT_VERSION, "versions": _versions(), "git_revision": _git_revision(),
                "created": _dt.datetime.now().isoformat(timespec="seconds"), **run_info}
        self._w.add_metadata("run", {k: (v if isinstance(v, str) else to_json(v).decode()) for k, v in info.items()})
        self._w.flush()
        self._fh.flush()
        self.steps = 0
        self._closed = False

    def write_step(self, msg: dict) -> None:
        """``msg``: step, loss, grad_norm, params, ... (plain data; non-finite numbers become null)."""
        t_ns = (int(msg["step"]) + 1) * 1_000_000_000
        self._w.add_message(self._ch, log_time=t_ns, publish_time=t_ns, sequence=self.steps,
                            data=self._json({"time_s": float(msg["step"] + 1), **msg}))
        self.steps += 1
        self._w.flush()
        self._fh.flush()

    def close(self, *, status: str, sync: bool = False, **outcome) -> None:
        """Write the outcome (metadata ``outcome``, last) and the summary; ``sync``: fsync the file first."""
        if self._closed:
            return
        self._closed = True
        try:
            self._w.add_metadata("outcome", {"status": status, "steps": str(self.steps),
                                             **{k: self._json(v).decode() for k, v in outcome.items()}})
            self._w.finish()
            if sync:
                import os

                self._fh.flush()
                os.fsync(self._fh.fileno())
        finally:
            self._fh.close()


def read_tuning(path: str | Path):
    """The ``/tuning`` messages of a tuning log as a pandas DataFrame (one row per optimiser step; the
    parameters flattened into ``param.<name>[i]`` columns)."""
    import pandas as pd

    from ..recording.reader import read_run

    log = read_run(path)
    rows = []
    for m in log.tuning:
        row = {k: v for k, v in m.items() if k != "params"}
        for name, vals in (m.get("params") or {}).items():
            for i, v in enumerate(vals):
                row[f"param.{name}[{i}]"] = v
        rows.append(row)
    return pd.DataFrame(rows)
