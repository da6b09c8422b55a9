"""The built wheel carries the package data: installed into a fresh venv outside the clone, the paper's
values and the Foxglove layout are found (slow: builds a wheel and a venv)."""

import os
import shutil
import subprocess
import sys
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_wheel_installed_outside_the_clone_finds_its_data(tmp_path):
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", "runs", "*.mcap", "__pycache__", "build",
                                                             "dist", "*.egg-info", ".pytest_cache", "plots"))
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(tmp_path / "dist"), str(src)], check=True, env=env, cwd=tmp_path, timeout=600)
    (wheel,) = (tmp_path / "dist").glob("torchbamdp-*.whl")
    import zipfile

    names = zipfile.ZipFile(wheel).namelist()
    assert "torchbamdp/data/paper_results.csv" in names and "torchbamdp/data/foxglove_layout.json" in names
    # torch and the other dependencies come from this interpreter's site-packages; nothing is downloaded
    venv.create(tmp_path / "venv", system_site_packages=True, with_pip=True)
    py = tmp_path / "venv" / "bin" / "python"
    subprocess.run([str(py), "-m", "pip", "install", "--no-deps", "--no-index", "-q", str(wheel)], check=True,
                   env=env, cwd=tmp_path, timeout=600)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    code = ("import json, torchbamdp; from torchbamdp.plots import data_file, paper_points; "
            "print(torchbamdp.__file__); "
            "print(len(paper_points('double-integrator', 'process_noise_std'))); "
            "print(len(json.loads(data_file('foxglove_layout.json').read_text())['configById']) > 0)")
    p = subprocess.run([str(py), "-c", code], capture_output=True, text=True, env=env, cwd=elsewhere, timeout=300)
    assert p.returncode == 0, p.stderr
    where, n, layout = p.stdout.split()
    assert Path(where).is_relative_to(tmp_path / "venv") and n == "10" and layout == "True"
    v = subprocess.run([str(tmp_path / "venv" / "bin" / "torchbamdp"), "--version"], capture_output=True, text=True,
                       env=env, cwd=elsewhere, timeout=300)
    assert v.returncode == 0 and v.stdout.startswith("torchbamdp ")
