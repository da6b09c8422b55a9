"""The notebooks execute top to bottom on small sizes and show their figures (slow: a kernel per notebook)."""

from pathlib import Path

import pytest

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"


def _execute(name: str, tmp_path: Path):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}}).execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    text = "".join(o.get("text", "") + str(o.get("data", {}).get("text/plain", "")) for o in outputs)
    images = sum("image/png" in o.get("data", {}) for o in outputs)
    return nb, text, images


@pytest.mark.slow
def test_log_analysis_notebook_shows_its_figures(tmp_path, monkeypatch):
    for k, v in (("NB_TRIALS", "2"), ("NB_STEPS", "5"), ("NB_OUT", str(tmp_path / "nb"))):
        monkeypatch.setenv(k, v)
    nb, text, images = _execute("log_analysis.ipynb", tmp_path)
    assert "cases written" in text and "complete" in text
    assert images == 2  # the sweep figure and the profile figure
    assert "Agg" not in "".join(c.source for c in nb.cells)  # figures are not switched off
    assert "5 steps per trial, the paper's values are for 100" in "".join(
        o.get("text", "") for c in nb.cells for o in c.get("outputs", []) if o.get("name") == "stderr")


@pytest.mark.slow
def test_getting_started_notebook_runs_own_model_mpc_and_mcts(tmp_path, monkeypatch):
    for k, v in (("NB_TRIALS", "2"), ("NB_STEPS", "4"), ("NB_ITERATIONS", "20"), ("NB_OUT", str(tmp_path / "nb"))):
        monkeypatch.setenv(k, v)
    nb, text, images = _execute("getting_started.ipynb", tmp_path)
    assert "length estimate" in text and "paired difference MCTS - MPC" in text
    assert "mpc " in text and "mcts " in text and images == 1
