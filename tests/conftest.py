import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _runs_dir(tmp_path, monkeypatch):
    """Recording is on by default: keep every test's logs in its own temporary folder."""
    monkeypatch.setenv("TORCHBAMDP_RUNS_DIR", str(tmp_path / "runs"))


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(1234)
