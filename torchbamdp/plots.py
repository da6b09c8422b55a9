"""Figures from logs alone: reward against the swept variable (with the paper's values) and run profiles."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Iterable, Sequence

from .paper import PAPER_STEPS  # the paper's figures are 100-step trials

__all__ = ["plot_sweep", "plot_profiles", "sweep_figures", "profile_figure", "profile_labels", "paper_results",
           "paper_points", "summarize", "data_file", "PAPER_STEPS", "experiment_figure", "heatmap_figure",
           "save_figure", "format_p"]

_SWEPT_TO_PAPER = {"process_noise_std": "process_noise_std", "initial_mass_std": "initial_mass_std",
                   "reward_function": "reward_function"}
_MODEL_TO_PAPER = {"double-integrator": "double_integrator", "planar-manipulation": "planar_manipulation"}


def data_file(name: str):
    """A file shipped inside the package (``torchbamdp/data/<name>``: ``paper_results.csv``,
    ``foxglove_layout.json``) as an ``importlib.resources`` Traversable (``.read_text()``, ``.open()``)."""
    from importlib.resources import files

    f = files("torchbamdp").joinpath("data", name)
    if not f.is_file():
        raise FileNotFoundError(f"torchbamdp/data/{name}: not in the installed package (a broken install?)")
    return f


def paper_results():
    """The paper's figure values (``torchbamdp/data/paper_results.csv``, shipped in the package) as a
    DataFrame."""
    import pandas as pd

    with data_file("paper_results.csv").open("r") as fh:
        return pd.read_csv(fh)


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


def sweep_figures(table) -> dict:
    """Figures (``matplotlib.figure.Figure``, no pyplot state; display them in a notebook with
    ``display(fig)`` or save them) of total reward against the swept variable, one per (model, swept),
    one line per planner with standard-error bars, the paper's values overlaid (dashed) where they exist.

    When the runs' steps differ from the paper's 100 the overlay is labelled so and a ``UserWarning`` says
    that the curves are not comparable."""
    import warnings

    from matplotlib.figure import Figure

    summ = summarize(table)
    t = table[table["status"] == "complete"]
    figs = {}
    for (swept, model), part in summ.groupby(["sweep.swept", "scenario.model"]):
        fig = Figure(figsize=(5, 3.5))
        ax = fig.add_subplot()
        for planner, rows in part.groupby("sweep.planner"):
            rows = rows.sort_values("sweep.x")
            ax.errorbar(rows["sweep.x"], rows["mean"], yerr=rows["sem"], marker="o", capsize=3, label=planner)
        pp = paper_points(model, swept)
        if pp is not None and len(pp):
            sel = t[(t["sweep.swept"] == swept) & (t["scenario.model"] == model)]
            steps = sorted({int(v) for v in sel["steps"].dropna()}) if "steps" in sel else []
            differs = bool(steps) and steps != [PAPER_STEPS]
            if differs:
                warnings.warn(f"{model} {swept}: these runs have {', '.join(map(str, steps))} steps per trial, the "
                              f"paper's values are for {PAPER_STEPS}; the dashed paper curves are not comparable",
                              UserWarning, stacklevel=2)
            tag = f" ({PAPER_STEPS} steps)" if differs else ""
            for planner, rows in pp.groupby("planner"):
                rows = rows.sort_values("x")
                ax.errorbar(rows["x"], rows["mean_total_reward"], yerr=rows["sem"], ls="--", alpha=0.6,
                            capsize=2, label=f"paper {planner}{tag}")
        if swept in ("process_noise_std", "initial_mass_std"):
            ax.set_xscale("log")
        ax.set_xlabel(swept)
        ax.set_ylabel("total reward")
        ax.set_title(f"{model}: {swept}")
        ax.legend(fontsize=7)
        fig.tight_layout()
        figs[f"{model}_{swept}"] = fig
    return figs


def plot_sweep(table, out_dir: str | Path, *, name: str = "sweep") -> list[Path]:
    """:func:`sweep_figures`, written as ``<name>_<model>_<swept>.png`` and ``.pdf`` under ``out_dir``."""
    paths = []
    for stem, fig in sweep_figures(table).items():
        paths += save_figure(fig, Path(out_dir), f"{name}_{stem}")
    return paths


def profile_labels(model_config: dict) -> dict:
    """Axis labels and indices of a profile figure from a logged model configuration (``RunLog.config
    ["model"]``): the first action's position and velocity states (``position_index``/``velocity_index``),
    the action and the first parameter, by the model's own names."""
    states = list(model_config.get("state_names", []))
    params = list(model_config.get("param_names", []))
    actions = list(model_config.get("action_names", [])) or ["u"]
    pos = model_config.get("position_index")
    vel = model_config.get("velocity_index")
    if pos is None:  # logs written before the indices were recorded
        pos = [states.index("p") if "p" in states else 0]
        vel = [states.index("v") if "v" in states else (3 if len(states) > 3 else min(1, len(states) - 1))]
    pi, vi = int(pos[0]), int(vel[0])
    name = lambda i: states[i] if i < len(states) else str(i)  # noqa: E731
    return {"position": pi, "velocity": vi, "param": len(states),
            "labels": [f"{name(pi)} (position)", f"{name(vi)} (velocity)", f"{actions[0]} (action)",
                       f"{params[0] if params else 'parameter'} estimate"]}


def profile_figure(logs: Iterable):
    """One figure (``matplotlib.figure.Figure``) of position, velocity, action and parameter-estimate
    profiles (the paper's Fig. profile) of runs read with :func:`~torchbamdp.recording.read_run`; one line
    per run, the first action's axis, labelled with the model's own state, action and parameter names."""
    from matplotlib.figure import Figure

    logs = list(logs)
    fig = Figure(figsize=(6, 8))
    axes = fig.subplots(4, 1, sharex=True)
    labels = None
    for log in logs:
        model = log.config.get("model", {})
        lab = profile_labels(model)
        labels = labels or list(lab["labels"])
        dt = float(model.get("dt", 1.0))
        t = [i * dt for i in range(log.states.shape[0])]
        pos, vel, par = lab["position"], lab["velocity"], lab["param"]
        label = f"{log.config.get('planner', {}).get('class', '')} trial {log.run.get('trial')}"
        axes[0].plot(t, log.states[:, pos], label=label)
        axes[1].plot(t, log.states[:, vel])
        axes[2].step(t[:-1], log.actions[:, 0], where="post")
        if par >= log.states.shape[1]:
            continue
        if log.physical:  # the physical mass whatever the filter's coordinates (param_form)
            pm, sd, truth = log.physical["mean"][:, 0], log.physical["std"][:, 0], log.physical["true"][0, 0]
            tp = t[len(t) - len(pm):]  # k = 0 too (the prior) where the log records it
            labels[3] = f"{log.physical['names'][0]} estimate"  # the physical name, not the filter's coordinate
        else:
            pm, truth, tp = log.means[:, par], log.states[0, par], t
            sd = [math.sqrt(max(c[par, par], 0.0)) for c in log.covs]
        line, = axes[3].plot(tp, pm)
        axes[3].axhline(truth, color=line.get_color(), ls=":", lw=0.8)
        axes[3].fill_between(tp, pm - sd, pm + sd, color=line.get_color(), alpha=0.15)
    for ax, text in zip(axes, labels or ["position", "velocity", "action", "parameter estimate"]):
        ax.set_ylabel(text)
    axes[3].set_xlabel("time [s]")
    if logs:
        axes[0].legend(fontsize=6)
    fig.tight_layout()
    return fig


def plot_profiles(logs: Iterable, out_dir: str | Path, *, name: str = "profile") -> list[Path]:
    """:func:`profile_figure`, written as ``<name>.png`` and ``<name>.pdf`` under ``out_dir``."""
    return save_figure(profile_figure(logs), Path(out_dir), name)


def save_figure(fig, out_dir: str | Path, stem: str) -> list[Path]:
    """Write ``fig`` as ``<stem>.png`` and ``<stem>.pdf`` under ``out_dir`` (created); returns both paths. A
    figure made through pyplot is closed after (the figures of this module are plain ``Figure`` objects)."""
    import sys

    from .atomic import atomic_savefig

    out_dir = Path(out_dir)
    paths = [atomic_savefig(fig, out_dir / f"{stem}.{ext}") for ext in ("png", "pdf")]
    if "matplotlib.pyplot" in sys.modules:  # figures made through pyplot (callers elsewhere) are released
        sys.modules["matplotlib.pyplot"].close(fig)
    return paths


def format_p(v: float | None) -> str:
    """A p-value as the reports and figures print it: two significant digits, scientific below 1e-4, "-" if
    missing."""
    if v is None or not math.isfinite(v):
        return "-"
    return f"{v:.2g}" if v >= 1e-4 else f"{v:.1e}"


def experiment_figure(exp, summary: Sequence[dict], paired: Sequence[dict]):
    """The figure of one :class:`~torchbamdp.reproduce.Experiment` (a ``matplotlib.figure.Figure``).

    ``kind="line"``: total reward against the (log-scaled) swept value, ours solid with standard-error bars,
    the paper's values dashed; ``"bar"``: one group per case, ours solid, the paper's as dashed outlines;
    ``"heatmap"``: :func:`heatmap_figure` of the paired differences.

    Args:
        exp: the experiment (its cases, planner labels, kind and labels).
        summary: rows with ``planner``, ``case``, ``x``, ``mean_total_reward``, ``sem``, ``paper_mean``,
            ``paper_sem`` (:func:`torchbamdp.reproduce.write_outputs`'s summary).
        paired: rows of paired differences (``diff``, ``p_value`` and the grid's coordinates), for heat maps.
    """
    from matplotlib.figure import Figure

    if exp.kind == "heatmap":
        return heatmap_figure(exp, paired)
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    planners = [s.label for s in exp.planners]
    if exp.kind == "line":
        for k, lab in enumerate(planners):
            rs = sorted((r for r in summary if r["planner"] == lab), key=lambda r: r["x"])
            if not rs:
                continue
            line = ax.errorbar([r["x"] for r in rs], [r["mean_total_reward"] for r in rs],
                               yerr=[0 if not math.isfinite(r["sem"]) else r["sem"] for r in rs], marker="o",
                               capsize=3, label=f"ours {lab}")
            pr = [r for r in rs if math.isfinite(r["paper_mean"])]
            if pr:
                ax.errorbar([r["x"] for r in pr], [r["paper_mean"] for r in pr], yerr=[r["paper_sem"] for r in pr],
                            ls="--", marker="x", capsize=2, alpha=0.7, color=line[0].get_color(),
                            label=f"paper {next(s.paper_label for s in exp.planners if s.label == lab)}")
        ax.set_xscale("log")
    else:  # bars: one group per case, ours solid, the paper's dashed outline
        n = len(planners)
        width = 0.8 / max(1, n)
        labels = [c.label or f"{c.x:g}" for c in exp.cases]
        for k, lab in enumerate(planners):
            for ci in range(len(exp.cases)):
                rs = [r for r in summary if r["planner"] == lab and r["case"] == ci]
                if not rs:
                    continue
                r = rs[0]
                xpos = ci + (k - (n - 1) / 2) * width
                ax.bar(xpos, r["mean_total_reward"], width * 0.9, yerr=0 if not math.isfinite(r["sem"]) else r["sem"],
                       color=f"C{k}", capsize=2, label=f"ours {lab}" if ci == 0 else None)
                if math.isfinite(r["paper_mean"]):
                    ax.bar(xpos, r["paper_mean"], width * 0.9, fill=False, ls="--", edgecolor=f"C{k}",
                           label=f"paper {lab}" if ci == 0 else None)
        import textwrap

        ax.set_xticks(range(len(exp.cases)))
        ax.set_xticklabels(["\n".join(textwrap.wrap(t, 18)) for t in labels], fontsize=7)
        fig.set_size_inches(max(6.0, 2.2 * len(exp.cases)), 4.5)
    ax.set_xlabel(exp.xlabel)
    ax.set_ylabel("total reward")
    ax.set_title(exp.name + (f" (Fig. {exp.figure})" if exp.figure else ""))
    ax.legend(fontsize=6)
    fig.tight_layout()
    return fig


def heatmap_figure(exp, paired: Sequence[dict]):
    """Heat maps of the paired difference (``exp.comparisons[0]``) laid out by ``exp.grid`` = (panel row key,
    panel column key, y key, x key) over the cells' ``Case.extra`` values (a panel key may be None); each cell
    shows the difference, its SE and p, significant cells (p < 0.01) starred."""
    import numpy as np
    from matplotlib.colors import TwoSlopeNorm
    from matplotlib.figure import Figure

    prow, pcol, ykey, xkey = exp.grid
    rs = [r for r in paired if ykey in r and xkey in r]
    levels = lambda key: sorted({r[key] for r in rs}) if key is not None else [None]  # noqa: E731
    rows_, cols_, ys, xs = levels(prow), levels(pcol), levels(ykey), levels(xkey)
    vmax = max([abs(r["diff"]) for r in rs] + [1.0])
    fig = Figure(figsize=(3.2 * len(cols_) + 0.8, 2.9 * len(rows_) + 0.5))
    axes = fig.subplots(len(rows_), len(cols_) + 1, squeeze=False,
                        gridspec_kw={"width_ratios": [1.0] * len(cols_) + [0.06]})
    im = None
    for a, rv in enumerate(rows_):
        for b, cv in enumerate(cols_):
            ax = axes[a][b]
            grid = np.full((len(ys), len(xs)), np.nan)
            for r in rs:
                if (prow is not None and r[prow] != rv) or (pcol is not None and r[pcol] != cv):
                    continue
                i, j = ys.index(r[ykey]), xs.index(r[xkey])
                grid[i, j] = r["diff"]
                sig = math.isfinite(r["p_value"]) and r["p_value"] < 0.01
                se = f"+-{r['se']:.0f}" if math.isfinite(r.get("se", math.nan)) else ""
                ax.text(j, i, f"{r['diff']:.0f}{'*' if sig else ''}\n{se}\np={format_p(r['p_value'])}", ha="center",
                        va="center", fontsize=6, fontweight="bold" if sig else "normal")
            im = ax.imshow(grid, cmap="RdBu", norm=TwoSlopeNorm(0.0, -vmax, vmax), origin="lower", aspect="auto")
            ax.set_xticks(range(len(xs)))
            ax.set_xticklabels([f"{v:.3g}" for v in xs])
            ax.set_yticks(range(len(ys)))
            ax.set_yticklabels([f"{v:.3g}" for v in ys])
            ax.set_xlabel(xkey.replace("_", " "), fontsize=8)
            ax.set_ylabel(ykey.replace("_", " "), fontsize=8)
            title = ", ".join(f"{k.replace('_', ' ')} {v:.3g}" for k, v in ((prow, rv), (pcol, cv)) if k is not None)
            ax.set_title(title, fontsize=8)
        if a:
            axes[a][-1].axis("off")
    if im is not None:
        fig.colorbar(im, cax=axes[0][-1], label=f"{exp.comparisons[0][0]} - {exp.comparisons[0][1]}")
    fig.suptitle(f"paired difference {exp.comparisons[0][0]} - {exp.comparisons[0][1]} (blue: the first "
                 "collects more; * p < 0.01)", fontsize=9)
    fig.tight_layout()
    return fig
