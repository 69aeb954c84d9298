"""Figures: distance against samples (the paper's Figure 1 axes) and peg-tip traces (Figure 2)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_distance(curves: Sequence[tuple[str, np.ndarray, np.ndarray]], path: Path, title: str = "") -> Path:
    """curves: (label, samples [n], distance [n]) or (label, samples [n], distance [seeds, n]).

    Several seeds are drawn as their mean with a min-max band. The 0.5 line marks "peg in the
    hole at all", the 0.1 line "fully inserted".
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, samples, dist in curves:
        dist = np.atleast_2d(dist)
        line, = ax.plot(samples, dist.mean(0), marker="o", ms=3, label=label)
        if dist.shape[0] > 1:
            ax.fill_between(samples, dist.min(0), dist.max(0), color=line.get_color(), alpha=0.2)
    ax.axhline(0.5, color="k", ls="--", lw=1, label="peg in hole (0.5)")
    ax.axhline(0.1, color="k", ls=":", lw=1, label="inserted (0.1)")
    ax.set_xlabel("samples (real rollouts)")
    ax.set_ylabel("distance to hole bottom")
    ax.set_ylim(bottom=0)
    if title:
        ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_traces(task, traces: Sequence[tuple[str, np.ndarray]], path: Path, title: str = "") -> Path:
    """traces: (label, X [N, T, dX]) per panel; draws the task's trace point over its outline."""
    plt = _pyplot()
    idx = task.trace_index()
    fig, axes = plt.subplots(1, len(traces), figsize=(3.2 * len(traces), 3.4), squeeze=False,
                             sharex=True, sharey=True)
    for ax, (label, X) in zip(axes[0], traces):
        for line in task.outline():
            ax.plot(line[:, 0], line[:, 1], color="0.3", lw=1.5)
        for x in X:
            ax.plot(x[:, idx[0]], x[:, idx[1]], lw=0.8, alpha=0.8)
            ax.plot(x[-1, idx[0]], x[-1, idx[1]], "k.", ms=3)
        ax.set_title(label, fontsize=9)
        ax.set_aspect("equal")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_runs(runs: Sequence[Path], out: Path | None = None) -> list[Path]:
    """`gpskit plot`: one distance figure over all runs, and each run's trace figure."""
    from gpskit.experiment.runner import Run
    from gpskit.experiment.storage import RunDirError, load_npz, read_csv

    loaded = []
    for r in runs:
        rows = read_csv(Path(r) / "metrics.csv")
        if not rows:
            raise RunDirError(f"{r}: metrics.csv has no rows yet")
        loaded.append((Path(r), rows))
    first = loaded[0][0]
    curves = [(f"{p.name}", np.array([row["samples"] for row in rows]),
               np.array([row["distance"] for row in rows])) for p, rows in loaded]
    written = [plot_distance(curves, out or first / "plots" / "distance.png")]
    for p, rows in loaded:
        run = Run.load(p)
        n = len(rows)
        picks = sorted(set(np.linspace(0, n - 1, min(4, n)).round().astype(int)))
        traces = []
        for it in picks:
            arrays, _ = load_npz(p / "samples" / f"iter_{it:04d}.npz")
            X = np.concatenate([arrays[k]["X"] for k in sorted(arrays)])
            traces.append((f"iteration {it} ({rows[it]['samples']} samples)", X))
        written.append(plot_traces(run.task, traces, p / "plots" / "traces.png", title=p.name))
    return written
