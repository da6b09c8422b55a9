"""Figures from logs alone: reward against the swept variable (with the paper's values) and run profiles."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Iterable

__all__ = ["plot_sweep", "plot_profiles", "paper_results", "paper_points", "summarize"]

_SWEPT_TO_PAPER = {"process_noise_std": "process_noise_std", "initial_mass_std": "initial_mass_std",
                   "reward_function": "reward_function"}
_MODEL_TO_PAPER = {"double-integrator": "double_integrator", "planar-manipulation": "planar_manipulation"}


def paper_results():
    """The paper's figure values (``data/paper_results.csv``) as a DataFrame, or None if not found."""
    import pandas as pd

    for base in (Path(__file__).resolve().parents[1] / "data", Path.cwd() / "data"):
        f = base / "paper_results.csv"
        if f.is_file():
            return pd.read_csv(f)
    return None


def paper_points(model: str, swept: str):
    """The paper's points for one of our models ("double-integrator", ...) and swept variable, with a numeric
    ``x`` (the CSV's x column mixes numbers with reward names, so it reads as text); None without the CSV."""
    import pandas as pd

    paper = paper_results()
    if paper is None:
        return None
    pp = paper[(paper["model"] == _MODEL_TO_PAPER.get(model)) & (paper["swept"] == _SWEPT_TO_PAPER.get(swept))]
    return pp.assign(x=pd.to_numeric(pp["x"], errors="coerce")).dropna(subset=["x"])


def summarize(table):
    """Group a :func:`~torchbamdp.recording.load_runs` table of sweep logs by (swept, x, planner):
    mean total reward, its standard error and the number of trials."""
    t = table[table["status"] == "complete"].copy()
    t["total_reward"] = t["total_reward"].astype(float)
    g = t.groupby(["sweep.swept", "sweep.x", "sweep.planner", "scenario.model"])["total_reward"]
    out = g.agg(["mean", "std", "count"]).reset_index()
    out["sem"] = out["std"] / out["count"].pow(0.5)
    return out


def plot_sweep(table, out_dir: str | Path, *, name: str = "sweep") -> list[Path]:
    """Total reward against the swept variable, one line per planner, standard-error bars, the paper's
    values overlaid (dashed) where they exist. Writes ``<name>.png`` and ``<name>.pdf``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    summ = summarize(table)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for (swept, model), part in summ.groupby(["sweep.swept", "scenario.model"]):
        fig, ax = plt.subplots(figsize=(5, 3.5))
        for planner, rows in part.groupby("sweep.planner"):
            rows = rows.sort_values("sweep.x")
            ax.errorbar(rows["sweep.x"], rows["mean"], yerr=rows["sem"], marker="o", capsize=3, label=planner)
        pp = paper_points(model, swept)
        if pp is not None:
            for planner, rows in pp.groupby("planner"):
                rows = rows.sort_values("x")
                ax.errorbar(rows["x"], rows["mean_total_reward"], yerr=rows["sem"], ls="--", alpha=0.6,
                            capsize=2, label=f"paper {planner}")
        if swept in ("process_noise_std", "initial_mass_std"):
            ax.set_xscale("log")
        ax.set_xlabel(swept)
        ax.set_ylabel("total reward")
        ax.set_title(f"{model}: {swept}")
        ax.legend(fontsize=7)
        paths += _save(fig, out_dir, f"{name}_{model}_{swept}")
    return paths


def plot_profiles(logs: Iterable, out_dir: str | Path, *, name: str = "profile") -> list[Path]:
    """Position, velocity, force and parameter-estimate profiles (the paper's Fig. profile) of runs
    read with :func:`~torchbamdp.recording.read_run`; one line per run, the first actuated axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    logs = list(logs)
    fig, axes = plt.subplots(4, 1, figsize=(6, 8), sharex=True)
    for log in logs:
        model = log.config.get("model", {})
        names = list(model.get("state_names", [])) + list(model.get("param_names", []))
        dt = float(model.get("dt", 1.0))
        t = [i * dt for i in range(log.states.shape[0])]
        pos = names.index("p") if "p" in names else 0
        vel = names.index("v") if "v" in names else (3 if len(model.get("state_names", [])) > 3 else 1)
        par = len(model.get("state_names", []))
        label = f"{log.config.get('planner', {}).get('class', '')} trial {log.run.get('trial')}"
        axes[0].plot(t, log.states[:, pos], label=label)
        axes[1].plot(t, log.states[:, vel])
        axes[2].step(t[:-1], log.actions[:, 0], where="post")
        if log.physical:  # the physical mass whatever the filter's coordinates (param_form)
            pm, sd, truth = log.physical["mean"][:, 0], log.physical["std"][:, 0], log.physical["true"][0, 0]
            tp = t[1:]
        else:
            pm, truth, tp = log.means[:, par], log.states[0, par], t
            sd = [math.sqrt(max(c[par, par], 0.0)) for c in log.covs]
        line, = axes[3].plot(tp, pm)
        axes[3].axhline(truth, color=line.get_color(), ls=":", lw=0.8)
        axes[3].fill_between(tp, pm - sd, pm + sd, color=line.get_color(), alpha=0.15)
    axes[0].set_ylabel("position")
    axes[1].set_ylabel("velocity")
    axes[2].set_ylabel("force")
    axes[3].set_ylabel("mass estimate")
    axes[3].set_xlabel("time [s]")
    axes[0].legend(fontsize=6)
    return _save(fig, Path(out_dir), name)


def _save(fig, out_dir: Path, stem: str) -> list[Path]:
    """Write ``fig`` as <stem>.png and <stem>.pdf under ``out_dir`` and close it."""
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    paths = []
    for ext in ("png", "pdf"):
        p = out_dir / f"{stem}.{ext}"
        fig.savefig(p)
        paths.append(p)
    plt.close(fig)
    return paths
