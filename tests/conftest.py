import os

import pytest
import torch

torch.set_num_threads(1)
# The CLI's long-running commands compile the planner's steps by default; tests stay eager (a cold compile per
# test would cost 10-90 s). Tests of the compiled path set TORCHBAMDP_COMPILE=1 themselves.
os.environ.setdefault("TORCHBAMDP_COMPILE", "0")


@pytest.fixture(autouse=True)
def _runs_dir(tmp_path, monkeypatch):
    """Recording is on by default: keep every test's logs in its own temporary folder."""
    monkeypatch.setenv("TORCHBAMDP_RUNS_DIR", str(tmp_path / "runs"))


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(1234)
