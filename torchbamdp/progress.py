"""Progress reports of the CLI's long commands (``run``, ``sweep``, ``reproduce``): a tqdm bar on a terminal,
plain lines elsewhere, and rates that leave out the first step (which compiles, builds or loads).

* :class:`Progress` - the bar, or lines on a stream that is not a terminal (or a zero-width one).
* :func:`compile_note` - what the first MCTS step costs under ``TORCHBAMDP_COMPILE=1`` (a cold or a warm
  inductor cache), shown while it runs.

No heavy import at module level (``torchbamdp --help`` imports the CLI without torch).
"""

from __future__ import annotations

import hashlib
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Callable

__all__ = ["Progress", "CompileNote", "compile_note", "terminal_columns", "LINE_FRACTION", "LINE_SECONDS"]

#: In line mode, a line each time another LINE_FRACTION of the total is done ...
LINE_FRACTION = 0.1
#: ... and at an update at least LINE_SECONDS after the previous line (a clock read, never a sleep).
LINE_SECONDS = 30.0

# what the compiled roll-out costs before the first step (docs/design.md, "Known gaps": cold ~2-5 min once per
# inductor cache, 1D and planar; warm 13-30 s per process; 73 s warm at load 7 on 2 cores, 1D)
_COLD = "up to about 5 min on an idle machine, once per machine and torchbamdp version"
_WARM = "inductor's cache holds it: about 15-30 s on an idle machine, ~1 min on a busy one"
# the files whose code the compiled graphs are built from: a change to one of them means a cold compile
_COMPILED_SOURCES = ("planners/_compiled_rollout.py", "planners/_entries.py", "planners/_select_pushdown.py",
                     "planners/_inductor_fixes.py", "planners/mcts_dpw.py")


def terminal_columns(stream: IO) -> int | None:
    """The width the terminal behind ``stream`` reports, 0 when it reports none (a pseudo-terminal without a
    size: a CI runner, ``script``; tqdm draws nothing there), None when ``stream`` is not a terminal."""
    try:
        if not stream.isatty():
            return None
        fd = stream.fileno()
    except (AttributeError, ValueError, OSError):
        return None
    try:
        return os.get_terminal_size(fd).columns
    except OSError:
        return 0


@dataclass(frozen=True)
class CompileNote:
    """The message shown while the first step compiles, and where a warm cache is remembered.

    Attributes:
        text: the message (``"compiling the roll-out step, ..."``).
        marker: a file whose presence says this torchbamdp code compiled on this machine before (in inductor's
            cache folder, so clearing the cache clears it too), or None when unknown.
        warm: whether the marker was there when the note was made.
    """

    text: str
    marker: Path | None = None
    warm: bool = False

    def mark_warm(self) -> None:
        """Remember that the graphs are now in inductor's cache (called after the first step); best effort."""
        if self.marker is None or self.warm:
            return
        try:
            self.marker.parent.mkdir(parents=True, exist_ok=True)
            self.marker.touch()
        except OSError:
            pass


def _marker(model: str) -> Path | None:
    """``<inductor cache>/torchbamdp/compiled-<hash>``: the hash of torch's version, the model's label and the
    compiled steps' source files."""
    try:
        import torch
        from torch._inductor.runtime.cache_dir_utils import default_cache_dir
    except Exception:  # pragma: no cover - a torch without inductor: no compiled steps either
        return None
    h = hashlib.sha256(f"{torch.__version__}|{model}".encode())
    here = Path(__file__).resolve().parent
    for rel in _COMPILED_SOURCES:
        try:
            h.update((here / rel).read_bytes())
        except OSError:
            return None
    try:  # inductor's own rule (cache_dir_utils.cache_dir), without its side effects (it sets the variable)
        root = os.environ.get("TORCHINDUCTOR_CACHE_DIR") or default_cache_dir()
    except Exception:  # pragma: no cover
        return None
    return Path(root).absolute() / "torchbamdp" / f"compiled-{h.hexdigest()[:20]}"


def compile_note(planner: str, model: str) -> CompileNote | None:
    """The note for a run of ``planner`` on ``model`` (its label) when its first step compiles: MCTS under
    ``TORCHBAMDP_COMPILE=1`` (``compile_requested``), else None. Warm when this code compiled on this machine
    before (:attr:`CompileNote.marker`), else the cold estimate."""
    if planner != "mcts":
        return None
    from .planners._compiled_rollout import compile_requested

    if not compile_requested():
        return None
    marker = _marker(model)
    warm = marker is not None and marker.exists()
    return CompileNote(f"compiling the roll-out step ({'first time on this machine: ' if not warm else ''}"
                       f"{_WARM if warm else _COLD})", marker, warm)


def _interval(s: float) -> str:
    s = max(0.0, s)
    if not math.isfinite(s):
        return "?"
    m, sec = divmod(int(round(s)), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m:02d}:{sec:02d}"


class Progress:
    """Progress over ``total`` units on ``file`` (default stderr): a tqdm bar when ``file`` is a terminal of
    non-zero width, else plain lines (every :data:`LINE_FRACTION` of the total, and at an update
    :data:`LINE_SECONDS` or more after the previous line).

    The first update (the first step: compiling, building the MPC problem, loading kernels) is timed apart:
    after it the bar's clock restarts (tqdm's ``reset`` with ``n`` and ``initial`` put back), so its rate and
    ETA are those of the later steps, and its postfix says how long the first step took. ``note``
    (:func:`compile_note`) is written as a line before the first step and shown in the bar's postfix until
    it ends.

    Args:
        total: units to do. desc: the label. unit: the unit's name.
        file: the stream (default ``sys.stderr``). position, leave: tqdm's.
        note: a :class:`CompileNote` for a first step that compiles, or None.
        mode: ``"auto"`` (bar on a terminal, else lines), ``"bar"`` or ``"lines"``.
        clock: seconds, monotone (default ``time.time``, tqdm's clock; the bar reads it too).
        first_apart: time the first update apart (default True); False for a bar made after the slow first
            unit (``reproduce``'s task bar, made when the first task ends).
    """

    def __init__(self, total: int, desc: str, *, unit: str = "step", file: IO | None = None, position: int = 0,
                 leave: bool = True, note: CompileNote | None = None, mode: str = "auto",
                 clock: Callable[[], float] | None = None, first_apart: bool = True) -> None:
        if mode not in ("auto", "bar", "lines"):
            raise ValueError(f"mode: expected 'auto', 'bar' or 'lines', got {mode!r}")
        self.total, self.desc, self.unit = int(total), desc, unit
        self.file = file if file is not None else sys.stderr
        self.note = note
        self.first_apart = bool(first_apart)
        self.clock = clock or time.time
        if mode == "auto":
            cols = terminal_columns(self.file)
            mode = "bar" if cols else "lines"
        self.mode = mode
        self._n = 0
        self.postfix = ""
        self.first_step_s: float | None = None
        self._t0 = self.clock()
        # the clock and count the rate starts from: after the first step (from the start without first_apart)
        self._rate_t0, self._rate_n0 = (None, None) if self.first_apart else (self._t0, 0)
        self._last_line_t, self._last_decile = self._t0, 0
        self._last_line_n = -1
        self.bar = None
        if mode == "bar":
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, desc=desc, unit=unit, file=self.file, position=position, leave=leave,
                            dynamic_ncols=True, mininterval=0.2)
            if clock is not None:  # tqdm reads its clock through _time; restamp its start with ours
                self.bar._time = clock
                self.bar.start_t = self.bar.last_print_t = clock()
            if note is not None:
                self.bar.write(f"{desc.strip()}: {note.text}", file=self.file)
                self.bar.set_postfix_str("compiling", refresh=True)
        elif note is not None:
            self._line(f"{note.text}")

    # ----- the tqdm-like surface the CLI uses -----------------------------------------------------------------
    @property
    def n(self) -> int:
        return self._n

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        self.postfix = s
        if self.bar is not None:
            self.bar.set_postfix_str(self._postfix(), refresh=refresh)

    def update(self, k: int = 1) -> None:
        if k <= 0:
            return
        first = self._n == 0 and self.first_apart
        self._n += k
        now = self.clock()
        if first:
            self.first_step_s = now - self._t0
            self._rate_t0, self._rate_n0 = now, self._n
            if self.note is not None:
                self.note.mark_warm()
        if self.bar is not None:
            self.bar.update(k)
            if first:  # the ETA and rate from here on leave the first step out
                n = self.bar.n
                self.bar.reset()
                self.bar.n = self.bar.last_print_n = self.bar.initial = n
                self.bar.set_postfix_str(self._postfix(), refresh=True)
            return
        decile = int(self._n * (1 / LINE_FRACTION) // max(self.total, 1))
        due = first or self._last_line_n < 0 or self._n >= self.total or decile > self._last_decile
        if due or now - self._last_line_t >= LINE_SECONDS:
            self._last_decile = max(decile, self._last_decile)
            self._progress_line(now)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        elif self._n != self._last_line_n and self._n > 0:
            self._progress_line(self.clock())

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ----- rates and lines ----------------------------------------------------------------------------------
    def rate(self, now: float | None = None) -> float | None:
        """Units per second after the first step (None before two steps)."""
        if self._rate_t0 is None or self._n <= self._rate_n0:
            return None
        now = self.clock() if now is None else now
        dt = now - self._rate_t0
        return (self._n - self._rate_n0) / dt if dt > 0 else None

    def _postfix(self) -> str:
        parts = []
        if self.first_step_s is not None:
            parts.append(f"first {self.unit} {self.first_step_s:.0f} s" + (" (compiling)" if self.note else ""))
        if self.postfix:
            parts.append(self.postfix)
        return ", ".join(parts)

    def _line(self, text: str) -> None:
        self.file.write(f"{self.desc.strip()}: {text}\n")
        self.file.flush()

    def _progress_line(self, now: float) -> None:
        self._last_line_t, self._last_line_n = now, self._n
        pct = 100.0 * self._n / self.total if self.total else 100.0
        text = f"{self._n}/{self.total} {self.unit}s ({pct:.0f}%), elapsed {_interval(now - self._t0)}"
        r = self.rate(now)
        if r:
            text += f", {r:.3g} {self.unit}/s, ETA {_interval((self.total - self._n) / r)}"
        post = self._postfix()
        self._line(text + (f" [{post}]" if post else ""))
