"""Render a rollout of a run's final controller to a GIF or MP4, or a filmstrip PNG of a few of
its frames side by side (offscreen, MUJOCO_GL=egl)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def render_frames(task, actor, condition: int, noisy: bool = False, width: int = 640, height: int = 480,
                  trace: bool = False):
    """Frames [T, H, W, 3] of one rollout through the task's ``render_camera``; with ``trace`` each
    frame also shows the end effector's path so far as small spheres."""
    condition = task.check_condition(condition)
    noise = np.random.default_rng(0).standard_normal((task.T, task.dU)) if noisy else None
    camera = task.render_camera
    x, _ = task.reset(condition)
    path: list[np.ndarray] = []

    def frame():
        if not trace:
            return task.render(width, height, camera=camera)
        p = task.end_effector_position()
        if p is None:
            raise ValueError(f"--trace: task {task.name!r} has no end effector to trace")
        path.append(np.asarray(p, dtype=float))
        return task.render(width, height, camera=camera, trace=np.array(path))

    frames = [frame()]
    for t in range(task.T - 1):
        x, _ = task.step(actor.act(t, x, None if noise is None else noise[t]))
        frames.append(frame())
    return np.stack(frames)


def filmstrip_indices(n_frames: int, n: int) -> np.ndarray:
    """``n`` frame indices spread evenly over ``n_frames``, the first and the last included."""
    if n < 1:
        raise ValueError(f"filmstrip: expected at least 1 frame, got {n}")
    if n > n_frames:
        raise ValueError(f"filmstrip: {n} frames asked for, the rollout has {n_frames}")
    return np.unique(np.round(np.linspace(0, n_frames - 1, n)).astype(int))


def filmstrip(frames: np.ndarray, n: int, gap: int = 4) -> np.ndarray:
    """``n`` of ``frames`` [T, H, W, 3] side by side in one image [H, n W + (n - 1) gap, 3], in
    time order, separated by white columns ``gap`` pixels wide (the paper's figure style)."""
    picked = frames[filmstrip_indices(len(frames), n)]
    _, h, w, c = picked.shape
    strip = np.full((h, n * w + (n - 1) * gap, c), 255, dtype=frames.dtype)
    for i, frame in enumerate(picked):
        strip[:, i * (w + gap):i * (w + gap) + w] = frame
    return strip


def render_run(path: Path, out: Path | None = None, condition: int = 0, noisy: bool = False,
               width: int = 640, height: int = 480, stride: int = 1, filmstrip_frames: int = 0,
               trace: bool = False) -> Path:
    """Render ``path``'s final controller on ``condition`` (the options of ``gpskit video``): every
    ``stride``-th frame, shown as long, or ``filmstrip_frames`` frames side by side as one PNG."""
    import imageio.v2 as imageio

    from gpskit.experiment.runner import Run

    if stride < 1:
        raise ValueError(f"--stride: expected at least 1, got {stride}")
    if width < 16 or height < 16:
        raise ValueError(f"--width/--height: expected at least 16 pixels, got {width}x{height}")
    run = Run.load(path)
    actor = run.algo.actors(run.state)[run.task.check_condition(condition)]
    frames = render_frames(run.task, actor, condition, noisy=noisy, width=width, height=height, trace=trace)
    default = "filmstrip.png" if filmstrip_frames else "final.gif"
    out = Path(out) if out is not None else Path(path) / "plots" / default
    out.parent.mkdir(parents=True, exist_ok=True)
    if filmstrip_frames:
        if out.suffix.lower() != ".png":
            raise ValueError(f"--out: a filmstrip is written as .png, got {out.suffix or 'no suffix'}")
        imageio.imwrite(out, filmstrip(frames, filmstrip_frames), optimize=True)
        return out
    frames = frames[::stride]
    fps = 1.0 / (run.task.dt * stride)
    if out.suffix.lower() == ".gif":
        imageio.mimsave(out, list(frames), duration=1000.0 / fps, loop=0)
    else:
        try:
            imageio.mimsave(out, list(frames), fps=fps)
        except OSError as err:   # the file itself (permissions, disk), not the backend
            raise ValueError(f"--out: cannot write {out}: {err}") from None
        except Exception:  # imageio raises plain exceptions for missing backends
            raise ValueError(f"--out: writing {out.suffix} needs imageio's ffmpeg backend: pip install "
                             "\"imageio[ffmpeg]\"; .gif works without it") from None
    return out
