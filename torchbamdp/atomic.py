"""Atomic output files: every file the package writes (CSV, JSON, gains, figures, report.md) goes through here.

A file is written as a temporary file in its own folder (``.<name>.<pid>.<random>.partial``, which log scans
ignore), flushed and fsynced, then renamed over the destination with ``os.replace``: a reader sees the old
file or the new one, never a half-written one, and a failed write (a full disk) leaves the old file as it was
and no temporary file behind. Errors name the path (:class:`OutputError`).
"""

from __future__ import annotations

import contextlib
import os
import secrets
from pathlib import Path
from typing import IO, Iterator

__all__ = ["OutputError", "atomic_open", "atomic_write", "atomic_savefig", "check_writable"]


class OutputError(OSError):
    """An output file could not be written; the message names the path and the reason."""

    def __str__(self) -> str:
        return str(self.strerror)


def _temp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(3)}.partial")


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory handles
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - file systems that refuse it
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "w", *, newline: str | None = None) -> Iterator[IO]:
    """``with atomic_open(path) as fh: fh.write(...)``: the file appears at ``path`` complete (fsynced and
    ``os.replace``\\ d) when the block ends without an exception, else not at all (an earlier file stays).
    ``mode``: ``"w"`` (text, UTF-8) or ``"wb"``; the folder is created.

    Raises:
        OutputError: naming ``path``, when the folder cannot be created or the file cannot be written.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode: expected 'w' or 'wb', got {mode!r}")
    path = Path(path)
    tmp = _temp_name(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, mode, **({} if mode == "wb" else {"encoding": "utf-8", "newline": newline})) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except OSError as e:
        if isinstance(e, OutputError):
            raise
        raise OutputError(e.errno, f"{path}: cannot write ({e.strerror or e}); nothing was replaced") from None
    finally:
        with contextlib.suppress(OSError):
            if tmp.exists():
                tmp.unlink()


def atomic_write(path: str | Path, data: str | bytes) -> Path:
    """Write ``data`` (text as UTF-8, or bytes) to ``path`` atomically (:func:`atomic_open`); returns the path."""
    with atomic_open(path, "wb" if isinstance(data, bytes) else "w") as fh:
        fh.write(data)
    return Path(path)


def atomic_savefig(fig, path: str | Path, **kwargs) -> Path:
    """``fig.savefig`` to ``path`` atomically (the format from the path's suffix); returns the path."""
    path = Path(path)
    with atomic_open(path, "wb") as fh:
        fig.savefig(fh, format=path.suffix.lstrip(".") or "png", **kwargs)
    return path


def check_writable(path: str | Path, *, what: str, folder: bool = False) -> Path:
    """Check, before any work, that ``path`` can be written: a file whose folder exists (or can be created)
    and is writable and that is not a folder itself, or (``folder=True``) a writable folder (created).

    Raises:
        ValueError: ``"<what> <path>: ..."`` with the reason.
    """
    path = Path(path)
    target = path if folder else path.parent
    if not folder and path.is_dir():
        raise ValueError(f"{what} {path}: is a folder, expected a file path")
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"{what} {path}: cannot create the folder {target} ({e.strerror or e})") from None
    if not target.is_dir():
        raise ValueError(f"{what} {path}: {target} is not a folder")
    if not os.access(target, os.W_OK | os.X_OK):
        raise ValueError(f"{what} {path}: the folder {target} is not writable")
    if not folder and path.exists() and not os.access(path, os.W_OK) and not os.access(target, os.W_OK):
        raise ValueError(f"{what} {path}: not writable")  # pragma: no cover - replaced by rename anyway
    return path
