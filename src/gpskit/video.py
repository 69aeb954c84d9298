"""Render a rollout of a run's final controller to a GIF or MP4 (offscreen, MUJOCO_GL=egl)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def render_frames(task, actor, condition: int, noisy: bool = False, width: int = 640, height: int = 480):
    """Frames [T, H, W, 3] of one rollout, seen by the task's ``render_camera`` (a named camera of
    its model that frames the scene) where it has one; the task must implement ``render``."""
    condition = task.check_condition(condition)
    noise = np.random.default_rng(0).standard_normal((task.T, task.dU)) if noisy else None
    camera = task.render_camera
    x, _ = task.reset(condition)
    frames = [task.render(width, height, camera=camera)]
    for t in range(task.T - 1):
        x, _ = task.step(actor.act(t, x, None if noise is None else noise[t]))
        frames.append(task.render(width, height, camera=camera))
    return np.stack(frames)


def render_run(path: Path, out: Path | None = None, condition: int = 0, noisy: bool = False) -> Path:
    import imageio.v2 as imageio

    from gpskit.experiment.runner import Run

    run = Run.load(path)
    actor = run.algo.actors(run.state)[run.task.check_condition(condition)]
    frames = render_frames(run.task, actor, condition, noisy=noisy)
    out = Path(out) if out is not None else Path(path) / "plots" / "final.gif"
    out.parent.mkdir(parents=True, exist_ok=True)
    fps = int(round(1.0 / run.task.dt))
    if out.suffix.lower() == ".gif":
        imageio.mimsave(out, list(frames), duration=1000.0 / fps, loop=0)
    else:
        try:
            imageio.mimsave(out, list(frames), fps=fps)
        except Exception as err:  # imageio raises plain exceptions for missing backends
            raise ValueError(f"--out: cannot write {out.suffix} ({err}); use a .gif") from None
    return out
