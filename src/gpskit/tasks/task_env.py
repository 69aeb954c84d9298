"""Any gpskit :class:`~gpskit.tasks.base.Task` as a ``gymnasium.Env`` (the other direction:
:mod:`gpskit.tasks.gym_task`), following gpskit's rollout: reward ``-l_t(x_t, u_t)``, the last
action scored but not applied, so an episode's return is minus the trajectory's cost."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from gpskit.tasks.base import Task


class TaskEnv(gym.Env):
    """A gpskit task as a gymnasium env. ``condition``: the one every reset starts from (``None``: drawn
    with the env's seeded generator; ``reset(options={"condition": i})`` overrides either). ``info``
    holds the state ``"x"``, the condition, the step and, at the end, ``"distance"`` and, for a task
    that defines success, ``"success"``."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, task: Task, condition: int | None = None, render_mode: str | None = None,
                 render_size: tuple[int, int] = (320, 240)):
        if condition is not None:
            task.check_condition(condition)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode: expected None or 'rgb_array', got {render_mode!r}")
        self.task = task
        self.condition = condition
        self.render_mode = render_mode
        self.render_size = render_size
        self.metadata = {**self.metadata, "render_fps": max(1, int(round(1.0 / task.dt)))}
        self.action_space = spaces.Box(np.asarray(task.action_low, dtype=np.float64),
                                       np.asarray(task.action_high, dtype=np.float64), dtype=np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(task.dO,), dtype=np.float64)
        self._X = np.zeros((task.T, task.dX))
        self._U = np.zeros((task.T, task.dU))
        self._t: int | None = None
        self._cond: int | None = None
        self._cost = None
        self._last_obs = np.zeros(task.dO)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - {"condition"}
        if unknown:
            raise ValueError(f"options: unknown keys {sorted(unknown)}; allowed: ['condition']")
        if options.get("condition") is not None:
            cond = self.task.check_condition(options["condition"])
        elif self.condition is not None:
            cond = self.condition
        else:
            cond = int(self.np_random.integers(self.task.n_conditions))
        x, o = self.task.reset(cond)
        self._cond, self._t = cond, 0
        self._cost = self.task.cost_for(cond)
        self._X[:] = 0.0
        self._U[:] = 0.0
        self._X[0] = x
        self._last_obs = np.array(o, dtype=np.float64)
        return self._last_obs.copy(), {"x": x.copy(), "condition": cond, "t": 0}

    def step(self, action):
        if self._t is None:
            raise RuntimeError("step() called before reset()")
        if self._t >= self.task.T:
            raise RuntimeError("step() called after the episode was truncated; call reset()")
        t = self._t
        u = np.asarray(action, dtype=np.float64).reshape(self.task.dU)
        self._U[t] = u
        # Score (x_t, u_t) with the step-t weights: the cost is defined on whole trajectories.
        reward = -float(self._cost.evaluate(self._X, self._U)[t])
        truncated = t == self.task.T - 1
        if truncated:
            x, o = self._X[t].copy(), self._last_obs
        else:
            x, o = self.task.step(u)
            self._X[t + 1] = x
        self._t = t + 1
        self._last_obs = np.array(o, dtype=np.float64)
        info = {"x": x.copy(), "condition": self._cond, "t": t + 1}
        if truncated:
            info["distance"] = float(self.task.distance(self._X))
            ok = self.task.success(self._X)
            if ok is not None:
                info["success"] = bool(ok)
        return self._last_obs.copy(), reward, False, truncated, info

    def render(self):
        if self.render_mode is None:
            return None
        w, h = self.render_size
        return self.task.render(width=w, height=h)

    def close(self):
        self.task.close()
