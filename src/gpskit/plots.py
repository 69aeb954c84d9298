"""Figures: distance against samples (the paper's Figure 1 axes) and peg-tip traces (Figure 2)."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Sequence

import numpy as np

from gpskit._files import atomic_write_bytes


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def display_name(path: Path) -> str:
    """A path's last part as text a figure can draw: bytes that are not UTF-8 (kept by Python as
    surrogates) become U+FFFD instead of crashing the font renderer."""
    return Path(path).name.encode("utf-8", "surrogateescape").decode("utf-8", "replace")


def save_figure(fig, path: Path) -> Path:
    """Lay out, write (creating the folder) and close ``fig``; returns the path."""
    plt = _pyplot()
    fig.tight_layout()
    path = Path(path)
    buf = io.BytesIO()
    fig.savefig(buf, dpi=120, format=path.suffix.lstrip(".") or "png")
    plt.close(fig)
    # Written atomically: a symbolic link at ``path`` is replaced, never followed.
    atomic_write_bytes(path, buf.getvalue())
    return path


def _label_axes(ax, xlabel: str, ylabel: str, title: str, **legend) -> None:
    """Axis labels, the title (if any), the legend and a light grid: the curve figures' frame."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.legend(**legend)
    ax.grid(alpha=0.3)


def plot_distance(curves: Sequence[tuple[str, np.ndarray, np.ndarray]], path: Path, title: str = "") -> Path:
    """curves: (label, samples [n], distance [n] or [seeds, n]; seeds drawn as their mean with a
    min-max band), with the levels 0.5 (peg in hole) and 0.1 (inserted)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, samples, dist in curves:
        dist = np.atleast_2d(dist)
        line, = ax.plot(samples, dist.mean(0), marker="o", ms=3, label=label)
        if dist.shape[0] > 1:
            ax.fill_between(samples, dist.min(0), dist.max(0), color=line.get_color(), alpha=0.2)
    ax.axhline(0.5, color="k", ls="--", lw=1, label="peg in hole (0.5)")
    ax.axhline(0.1, color="k", ls=":", lw=1, label="inserted (0.1)")
    ax.set_ylim(bottom=0)
    _label_axes(ax, "samples (real rollouts)", "distance to hole bottom", title, fontsize=8)
    return save_figure(fig, path)


def plot_success(curves: Sequence[tuple[str, np.ndarray, np.ndarray]], path: Path, title: str = "") -> Path:
    """curves: (label, samples [n], share of the iteration's rollouts that succeed [n]), for
    tasks that define success (the ``success`` column of metrics.csv)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, samples, share in curves:
        ax.plot(samples, 100 * np.asarray(share), marker="o", ms=3, label=label)
    ax.set_ylim(-3, 103)
    _label_axes(ax, "samples (real rollouts)", "rollouts that succeed (%)", title, fontsize=8)
    return save_figure(fig, path)


def plot_traces(task, traces: Sequence[tuple[str, np.ndarray]], path: Path, title: str = "") -> Path:
    """traces: (label, X [N, T, dX]) per panel; draws the task's trace point over its outline."""
    plt = _pyplot()
    idx = task.trace_index()
    obj = task.object_trace_index()    # a manipulated object (the ball), drawn dashed in the same colour
    fig, axes = plt.subplots(1, len(traces), figsize=(3.2 * len(traces), 3.4), squeeze=False, sharex=True, sharey=True)
    for ax, (label, X) in zip(axes[0], traces):
        for c in range(task.n_conditions):     # the rows of X are every condition's rollouts
            for line in task.outline(c):
                ax.plot(line[:, 0], line[:, 1], color="0.3", lw=1.5)
        for x in X:
            line, = ax.plot(x[:, idx[0]], x[:, idx[1]], lw=0.8, alpha=0.8)
            ax.plot(x[-1, idx[0]], x[-1, idx[1]], "k.", ms=3)
            if obj is not None:
                ax.plot(x[:, obj[0]], x[:, obj[1]], lw=0.8, ls="--", alpha=0.8, color=line.get_color())
                ax.plot(x[-1, obj[0]], x[-1, obj[1]], "o", mfc="none", mec="k", ms=4)
        ax.set_title(label, fontsize=9)
        ax.set_aspect("equal")
    # At equal aspect a flat scene (a ball that stays near the table) would draw as a sliver:
    # the shared height is at least a third of the width.
    (x0, x1), (y0, y1) = axes[0, 0].get_xlim(), axes[0, 0].get_ylim()
    if y1 - y0 < (x1 - x0) / 3:
        axes[0, 0].set_ylim(y0, y0 + (x1 - x0) / 3)
    if title:
        fig.suptitle(title, fontsize=10)
    return save_figure(fig, path)


def plot_policy_holes(task, mean_X: np.ndarray, noisy_X: Sequence[np.ndarray], distances: np.ndarray,
                      path: Path, title: str = "", max_panels: int = 8, threshold: float = 0.1) -> Path:
    """Peg-tip traces of a policy on several holes (the paper's Figure 2, bottom): ``task`` has one
    condition per hole, mean_X [K, T, dX] the noiseless rollouts (bold), noisy_X one [n, T, dX] per
    hole (thin). Up to ``max_panels`` holes, spread over the region, get a side view, and in 3D also
    a top view near the table."""
    plt = _pyplot()
    K = len(mean_X)
    holes = np.zeros((K, 1)) if task.holes is None else np.asarray(task.holes)
    order = np.lexsort(holes.T[::-1])
    picks = order[np.unique(np.linspace(0, K - 1, min(K, max_panels)).round().astype(int))]
    top = holes.shape[1] > 1
    idx = task.trace_index()
    cols = min(4, len(picks))
    rows = -(-len(picks) // cols)
    per = 2 if top else 1
    fig, axes = plt.subplots(per * rows, cols, figsize=(3.0 * cols, (5.6 if top else 3.0) * rows), squeeze=False)
    for (r, col), ax in np.ndenumerate(axes):        # the panels of hole j are in row per * (j // cols)
        ax.set_visible((r // per) * cols + col < len(picks))
    for j, c in enumerate(picks):
        r0, col = per * (j // cols), j % cols
        ax = axes[r0, col]
        for line in task.outline(int(c)):
            ax.plot(line[:, 0], line[:, 1], color="0.3", lw=1.2)
        for x in noisy_X[c]:
            ax.plot(x[:, idx[0]], x[:, idx[1]], color="tab:blue", lw=0.5, alpha=0.35)
        ok = distances[c] < threshold
        ax.plot(mean_X[c, :, idx[0]], mean_X[c, :, idx[1]], color="tab:green" if ok else "tab:red", lw=1.4)
        hx = holes[c, 0]
        ax.set_xlim(hx - 0.5, hx + 0.9)
        ax.set_ylim(-0.6, 1.1)
        ax.set_aspect("equal")
        ax.set_title(f"hole {', '.join(f'{h:.2f}' for h in holes[c])}\n"
                     f"{'in' if ok else 'out'} (d={distances[c]:.2f})", fontsize=8)
        ax.tick_params(labelsize=7)
        if top:
            ax = axes[r0 + 1, col]
            tip = np.asarray(task.tip_index)
            w = 0.06
            ax.plot(holes[c, 0] + np.array([-w, w, w, -w, -w]), holes[c, 1] + np.array([-w, -w, w, w, -w]),
                    color="0.3", lw=1.2)
            near = lambda X: X[..., tip[2]] < 0.05  # noqa: E731  (on or below the table top)
            for x in noisy_X[c]:
                ax.plot(np.where(near(x), x[:, tip[0]], np.nan), x[:, tip[1]], color="tab:blue", lw=0.5, alpha=0.35)
            xm = mean_X[c]
            ax.plot(np.where(near(xm), xm[:, tip[0]], np.nan), xm[:, tip[1]], color="tab:green" if ok else "tab:red",
                    lw=1.4)
            ax.set_xlim(holes[c, 0] - 0.25, holes[c, 0] + 0.25)
            ax.set_ylim(holes[c, 1] - 0.25, holes[c, 1] + 0.25)
            ax.set_aspect("equal")
            ax.set_title("top view (tip at the table)", fontsize=7)
            ax.tick_params(labelsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    return save_figure(fig, path)


def draw_evaluation(ev, run_path: Path) -> list[Path]:
    """The figures of an evaluation: with held-out holes ``RUN/plots/policy_holes.png``, its path
    recorded in the ``holes`` section as ``figure``. Returns the files."""
    if ev.held_out is None:
        return []
    h = ev.held_out
    task = ev.task.with_holes(h.positions)
    try:
        figure = plot_policy_holes(task, h.mean_X, h.noisy_X, h.distances, Path(run_path) / "plots" / "policy_holes.png",
                                   title=f"{display_name(Path(run_path))}: policy on held-out holes")
    finally:
        task.close()
    ev.result["holes"]["figure"] = str(figure)
    return [figure]


def check_figure_path(path: Path) -> None:
    """Refuse, before any drawing, a figure file whose suffix matplotlib cannot write."""
    plt = _pyplot()
    fig = plt.figure()
    formats = fig.canvas.get_supported_filetypes()
    plt.close(fig)
    suffix = Path(path).suffix.lower().lstrip(".")
    if suffix not in formats:
        raise ValueError(f"{path}: not a figure format matplotlib writes ({'.' + suffix if suffix else 'no suffix'}; "
                         f"use one of {', '.join('.' + f for f in sorted(formats))})")


def plot_runs(runs: Sequence[Path], out: Path | None = None) -> list[Path]:
    """`gpskit plot`: one distance figure over all runs, and each run's trace figure."""
    from gpskit.experiment.runner import Run
    from gpskit.experiment.storage import RunDirError, inside, load_npz, read_csv, require_run_dir

    if out is not None:
        check_figure_path(out)
    loaded = []
    for r in runs:
        require_run_dir(r)
        rows = read_csv(Path(r) / "metrics.csv")
        if not rows:
            # A checkpoint holds the rows too (metrics.csv emptied, or lost to a full disk).
            hint = (f"; `gpskit resume {r}` writes them back from checkpoint.npz"
                    if (Path(r) / "checkpoint.npz").is_file() else "")
            raise RunDirError(f"{r}: metrics.csv has no rows yet{hint}")
        for i, row in enumerate(rows):
            for key in ("samples", "distance"):
                v = row.get(key)
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                    raise RunDirError(f"{Path(r) / 'metrics.csv'}: row {i + 1}: {key} is not a finite number ({v!r}); "
                                      f"`gpskit resume {r}` rewrites the file from the checkpoint")
        loaded.append((Path(r), rows))
    first = loaded[0][0]
    curves = [(display_name(p), np.array([row["samples"] for row in rows]),
               np.array([row["distance"] for row in rows])) for p, rows in loaded]
    written = [plot_distance(curves, out or inside(first, first / "plots" / "distance.png"))]
    if all(isinstance(row.get("success"), (int, float)) for _, rows in loaded for row in rows):
        # Tasks that define success: the share of each iteration's rollouts that succeed.
        where = (inside(first, first / "plots" / "success.png") if out is None
                 else Path(out).with_name(Path(out).stem + "_success" + Path(out).suffix))
        written.append(plot_success([(display_name(p), np.array([row["samples"] for row in rows]),
                                      np.array([row["success"] for row in rows])) for p, rows in loaded], where))
    for p, rows in loaded:
        run = Run.load(p)
        n = len(rows)
        picks = sorted(set(np.linspace(0, n - 1, min(4, n)).round().astype(int)))
        traces = []
        for it in picks:
            sample_file = p / "samples" / f"iter_{it:04d}.npz"
            arrays, _ = load_npz(sample_file)
            try:
                X = np.concatenate([np.asarray(arrays[k]["X"], dtype=float) for k in sorted(arrays)
                                    if k.startswith("cond")])
            except (KeyError, TypeError, ValueError) as err:
                raise RunDirError(f"{sample_file}: not a sample file of this run ({type(err).__name__}: {err})") from None
            if X.ndim != 3 or X.shape[2] != run.task.dX:
                raise RunDirError(f"{sample_file}: X has shape {list(X.shape)}, expected [N, T, {run.task.dX}]")
            traces.append((f"iteration {it} ({rows[it]['samples']} samples)", X))
        written.append(plot_traces(run.task, traces, inside(p, p / "plots" / "traces.png"), title=display_name(p)))
    return written


def plot_comparison(rows: list[dict], path: Path, title: str = "", ylabel: str = "distance to hole bottom",
                    levels: Sequence[tuple[float, str]] = ((0.5, "peg in hole"), (0.1, "inserted"))) -> Path:
    """Per method the mean (line) and min-max over seeds (band) of distance against real samples,
    iLQG as a horizontal line at its final distance, and a line per ``levels`` (value, meaning)."""
    from gpskit.experiment.summary import curves, final_distances, seed_mean

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9.5, 4.8))
    xmax = 1
    data = curves(rows)
    for algo, (samples, dist) in data.items():
        if algo.startswith("ilqg"):
            continue
        xmax = max(xmax, int(samples[-1]))
        line, = ax.plot(samples, seed_mean(dist), marker="o", ms=2.5, lw=1.4, label=algo)
        if dist.shape[0] > 1:
            ax.fill_between(samples, np.nanmin(dist, 0), np.nanmax(dist, 0), color=line.get_color(), alpha=0.15)
    for algo, (samples, dist) in data.items():
        if algo.startswith("ilqg"):
            level = float(final_distances(dist).mean())
            ax.axhline(level, color="tab:gray", lw=2, alpha=0.8, label=f"iLQG, true model ({level:.2f})")
    for (level, meaning), ls in zip(levels, ("--", ":", "-.")):
        ax.axhline(level, color="k", ls=ls, lw=1, label=f"{meaning} ({level:g})")
    ax.set_xlim(0, xmax)
    ax.set_ylim(bottom=0)
    _label_axes(ax, "samples (real rollouts, all conditions)", ylabel, title,
                fontsize=7.5, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    return save_figure(fig, path)
