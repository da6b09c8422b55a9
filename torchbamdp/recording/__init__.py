"""MCAP recording of closed-loop runs and their analysis (``mcap`` is imported only when used).

* :class:`RunRecorder` / :class:`TrialWriter` - one crash-safe file per trial, flushed every step.
* :func:`read_run` - one file back into arrays shaped like a Trajectory row (or a DataFrame).
* :func:`load_runs` - many files into one table from their metadata, without decoding messages.
* :func:`recover` - rewrite the complete steps of an unfinished file; :func:`inspect_log` - a summary.

Topics and schemas: :mod:`torchbamdp.recording.schemas`.
"""

from .reader import LogError, RunLog, find_logs, inspect_log, load_runs, read_run, recover
from .schemas import TOPICS
from .writer import RecordingError, RunRecorder, TrialWriter, default_runs_dir, run_folder_name

__all__ = ["RunRecorder", "TrialWriter", "RunLog", "LogError", "read_run", "load_runs", "find_logs", "recover",
           "inspect_log", "RecordingError", "default_runs_dir", "run_folder_name", "TOPICS"]
