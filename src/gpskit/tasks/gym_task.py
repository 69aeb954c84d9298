"""Any gymnasium MuJoCo environment as a gpskit :class:`~gpskit.tasks.base.Task` (the other
direction: :mod:`gpskit.tasks.task_env`): the state is the observation, the cost the caller's, each
condition a reset seed whose start is restored exactly; docs/gym.md describes it in full."""

from __future__ import annotations

from typing import Any, Callable, Mapping, Sequence

import numpy as np

from gpskit._checks import check_integer
from gpskit.costs import Cost, FunctionCost
from gpskit.tasks.base import SimulationError, Task
# mujoco through the physics module: it sets MUJOCO_GL=egl unless the user chose, and turns a
# value that mujoco refuses into a RenderError.
from gpskit.tasks.physics import Physics, mujoco

#: What happens after the env says ``terminated`` (docs/gym.md, "Termination").
TERMINATE = ("restart", "hold", "continue")


def _env_name(env) -> str:
    return getattr(getattr(env, "spec", None), "id", None) or type(env.unwrapped).__name__


def _make_env(env_or_id, env_kwargs):
    import gymnasium as gym

    if isinstance(env_or_id, str):
        try:
            return gym.make(env_or_id, **(env_kwargs or {}))
        except gym.error.Error as err:  # NameNotFound, VersionNotFound, DependencyNotInstalled, ...
            raise ValueError(f"env_or_id: cannot make gymnasium environment {env_or_id!r}: {err}") from err
    if isinstance(env_or_id, gym.Env):
        if env_kwargs:
            raise ValueError("env_kwargs: only used with an environment id; this env is already made")
        return env_or_id
    raise ValueError(f"env_or_id: expected a gymnasium environment id or a gymnasium.Env, "
                     f"got {type(env_or_id).__name__}")


def _box_size(space, what: str, env_name: str) -> int:
    from gymnasium import spaces

    if not isinstance(space, spaces.Box) or len(space.shape) != 1:
        raise ValueError(f"env_or_id: {env_name} has a {type(space).__name__} {what} space "
                         f"{space}; GymTask needs a 1-d Box")
    return int(space.shape[0])


class GymTask(Task):
    """A gymnasium MuJoCo environment as a gpskit task; the arguments are those of docs/gym.md,
    "Signature" (``name``: default the env id)."""

    def __init__(self, env_or_id, cost: Cost | Callable, seeds: Sequence[int] = (0,), T: int | None = None,
                 env_kwargs: Mapping[str, Any] | None = None, *, metric: Callable[[np.ndarray], float] | None = None,
                 q_index: Sequence[int] | None = None, qdot_index: Sequence[int] | None = None,
                 trace_index: Sequence[int] | None = None, name: str | None = None, terminate: str = "restart"):
        if terminate not in TERMINATE:
            raise ValueError(f"terminate: expected one of {', '.join(TERMINATE)}, got {terminate!r}")
        self.terminate = terminate
        self.env_kwargs = dict(env_kwargs or {})
        env = _make_env(env_or_id, env_kwargs)
        try:
            self._setup(env, cost, seeds, T, metric, q_index, qdot_index, trace_index, name)
        except BaseException:
            if isinstance(env_or_id, str):  # ours to close; an env passed in stays the caller's
                env.close()
            raise

    def _setup(self, env, cost, seeds, T, metric, q_index, qdot_index, trace_index, name):
        self.env = env
        env_name = _env_name(env)
        self.name = env_name if name is None else str(name)
        base = env.unwrapped
        if not (isinstance(getattr(base, "model", None), mujoco.MjModel)
                and isinstance(getattr(base, "data", None), mujoco.MjData)):
            raise ValueError(f"env_or_id: {env_name} is not a MuJoCo environment (its unwrapped env has no "
                             "mujoco.MjModel `model` and MjData `data`); GymTask saves and restores MuJoCo "
                             "physics states")
        self.physics = Physics(base.model, base.data, name=self.name)
        self.model, self.data = base.model, base.data
        self.dU = _box_size(env.action_space, "action", env_name)
        self.dO = self.dX = _box_size(env.observation_space, "observation", env_name)
        self.action_low = np.asarray(env.action_space.low, dtype=np.float64).copy()
        self.action_high = np.asarray(env.action_space.high, dtype=np.float64).copy()
        self.dt = float(getattr(base, "dt", self.model.opt.timestep))

        if T is None:
            T = getattr(getattr(env, "spec", None), "max_episode_steps", None)
            if T is None:
                raise ValueError(f"T: {env_name} has no max_episode_steps; pass the horizon T (states "
                                 "per episode) yourself")
            T = int(T) + 1      # max_episode_steps actions applied: one gymnasium episode
        self.T = check_integer("T", T, 2)

        seeds = [seeds] if isinstance(seeds, (int, np.integer)) else list(seeds)
        if not seeds:
            raise ValueError("seeds: expected at least one reset seed (one per condition)")
        for s in seeds:
            if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < 0:
                raise ValueError(f"seeds: expected integers >= 0, got {s!r}")
        self.seeds = tuple(int(s) for s in seeds)
        self.n_conditions = len(self.seeds)

        # Save each condition's start: the observation and the full integration state.
        self._obs0, self._phys0 = [], []
        for s in self.seeds:
            self._obs0.append(self._as_obs(env.reset(seed=s)[0], f"reset(seed={s})"))
            self._phys0.append(self.get_physics_state())
        for a in self._obs0 + self._phys0:
            a.setflags(write=False)

        self.cost = self._check_cost(cost, env_name)
        if metric is not None and not callable(metric):
            raise ValueError(f"metric: expected a function of the final observation, got {type(metric).__name__}")
        self.metric = metric
        if (q_index is None) != (qdot_index is None):
            raise ValueError("q_index, qdot_index: give both or neither")
        if q_index is not None:
            self.q_index = self._check_index("q_index", q_index, self.dU)
            self.qdot_index = self._check_index("qdot_index", qdot_index, self.dU)
        self._trace_index = (np.arange(min(2, self.dX)) if trace_index is None
                             else self._check_index("trace_index", trace_index, 2))
        self._begin_episode(None)

    def _check_index(self, name: str, idx, n: int) -> np.ndarray:
        arr = np.asarray(idx)
        if (arr.shape != (n,) or not np.issubdtype(arr.dtype, np.integer) or arr.dtype == bool
                or np.any(arr < 0) or np.any(arr >= self.dX)):
            raise ValueError(f"{name}: expected {n} integer observation indices in [0, {self.dX - 1}], "
                             f"got {np.asarray(idx).tolist()!r}")
        return arr.astype(np.intp)

    def _check_cost(self, cost, env_name: str) -> Cost:
        if not isinstance(cost, Cost):
            if not callable(cost):
                raise ValueError(f"cost: expected a gpskit.costs.Cost or a torch function fn(x, u), "
                                 f"got {type(cost).__name__}")
            cost = FunctionCost(cost, self.dX, self.dU)
        for attr, size, what in (("dX", self.dX, "observations"), ("dU", self.dU, "actions")):
            have = getattr(cost, attr, None)
            if have is not None and int(have) != size:
                raise ValueError(f"cost: is for {attr}={have} but {env_name} has {what} of size {size}")
        X = np.repeat(np.asarray(self._obs0[0])[None], self.T, axis=0)
        U = np.zeros((self.T, self.dU))
        try:
            l = np.asarray(cost.evaluate(X, U))
        except ValueError as err:
            raise ValueError(f"cost: cannot be evaluated on {env_name}'s observations [T={self.T}, "
                             f"dO={self.dX}] and actions [T, dU={self.dU}]: {err}") from err
        if l.shape != (self.T,) or not np.all(np.isfinite(l)):
            raise ValueError(f"cost: expected finite per-step values [T={self.T}] on {env_name}'s start, "
                             f"got shape {list(l.shape)}")
        return cost

    def _as_obs(self, obs, what: str) -> np.ndarray:
        o = np.array(obs, dtype=np.float64).reshape(-1)
        if o.shape != (self.dO,):
            raise SimulationError(f"{self.name}: {what} gave an observation of shape {list(np.shape(obs))}, "
                                  f"expected [{self.dO}]")
        if not np.all(np.isfinite(o)):
            raise SimulationError(f"{self.name}: non-finite observation after {what} (condition {self._condition})")
        return o

    def reset(self, condition: int) -> tuple[np.ndarray, np.ndarray]:
        condition = self.check_condition(condition)
        s = self.seeds[condition]
        obs, _ = self.env.reset(seed=s)
        obs = np.array(obs, dtype=np.float64).reshape(-1)
        if not np.array_equal(obs, self._obs0[condition]):
            raise RuntimeError(f"{self.name}: reset(seed={s}) gave an observation that differs from the one at "
                               f"construction (largest difference {np.max(np.abs(obs - self._obs0[condition])):.3g}); "
                               "the env's reset is not reproducible from its seed, so condition starts cannot be exact")
        self.physics.set_state(self._phys0[condition])
        self._begin_episode(condition)
        x = self._obs0[condition].copy()
        return x, x.copy()

    def _begin_episode(self, condition: int | None) -> None:
        """Reset the episode's bookkeeping (step, termination, return, restarts) for ``condition``
        (None: before the first reset), and count MuJoCo's warnings from now on."""
        self._condition = condition
        self._t = 0
        self.terminated_at: int | None = None
        self._return = 0.0
        self._held: np.ndarray | None = None
        self.restarts = 0
        self._restart_next = False
        self.physics.mark()

    def step(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._condition is None:
            raise RuntimeError(f"{self.name}: step() called before reset()")
        u = np.asarray(u, dtype=np.float64).reshape(-1)
        if u.shape != (self.dU,):
            raise ValueError(f"u: expected shape [{self.dU}], got {list(u.shape)}")
        if not np.all(np.isfinite(u)):
            raise SimulationError(f"{self.name}: non-finite action {u} at step {self._t} "
                                  f"(condition {self._condition})")
        u = np.clip(u, self.action_low, self.action_high)
        if self._held is not None:      # terminated, terminate="hold": the episode is over
            self._t += 1
            return self._held.copy(), self._held.copy()
        if self._restart_next:          # the step after a termination, terminate="restart"
            x = self._restart()
            self._t += 1
            return x, x.copy()
        obs, reward, terminated, _, _ = self.env.step(u)
        what = f"step {self._t}"
        self.physics.check(what, self._condition)
        x = self._as_obs(obs, what)
        if self.terminated_at is None:
            self._return += float(reward)
            if terminated:
                self.terminated_at = self._t
                if self.terminate == "hold":
                    self._held = x.copy()
        if terminated and self.terminate == "restart":
            self._restart_next = True
        self._t += 1
        return x, x.copy()

    def _restart(self) -> np.ndarray:
        """terminate="restart": put the env back at the condition's start and return that
        observation. The step count, ``terminated_at`` and the return are kept."""
        c = self._condition
        self.env.reset(seed=self.seeds[c])
        self.physics.set_state(self._phys0[c])
        self.physics.mark()
        self._restart_next = False
        self.restarts += 1
        return self._obs0[c].copy()

    def episode_return(self) -> float:
        """The sum of the env's rewards since the last :meth:`reset`, up to and including the step
        at which the env first said ``terminated``: the episode return gymnasium reports."""
        return self._return

    def describe(self) -> dict:
        """The task record plus the env's id, ``gymnasium.make`` keywords, reset seeds and termination rule."""
        return {**super().describe(), "env": _env_name(self.env), "env_kwargs": self.env_kwargs,
                "seeds": list(self.seeds), "terminate": self.terminate, "dO": int(self.dO)}

    def find_joints(self, joints: Sequence[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Observation indices (q_index, qdot_index) of hinge or slide joints (default: those the
        actuators drive, in order), found by moving each in the MuJoCo data and seeing which entry of
        the env's ``_get_obs`` moves by as much; ValueError names the first joint it does not hold."""
        m, base = self.model, self.env.unwrapped
        get_obs = getattr(base, "_get_obs", None)
        if get_obs is None:
            raise ValueError(f"{self.name}: the env has no _get_obs, so the joints cannot be found in its observation")
        ids = []
        if joints is None:
            for a in range(m.nu):
                if int(m.actuator_trntype[a]) != int(mujoco.mjtTrn.mjTRN_JOINT):
                    raise ValueError(f"{self.name}: actuator {a} does not drive a joint directly")
                ids.append(int(m.actuator_trnid[a, 0]))
        else:
            for name in joints:
                j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, str(name))
                if j < 0:
                    raise ValueError(f"joints: {self.name} has no joint named {name!r}")
                ids.append(int(j))
        saved = self.get_physics_state()
        q_index, qdot_index = [], []
        try:
            for j in ids:
                name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) or f"#{j}"
                if int(m.jnt_type[j]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
                    raise ValueError(f"{self.name}: joint {name!r} is not a hinge or slide joint")
                found = []
                for field, adr in (("qpos", m.jnt_qposadr[j]), ("qvel", m.jnt_dofadr[j])):
                    self.physics.set_state(saved)
                    before = np.array(get_obs(), dtype=np.float64).reshape(-1)
                    getattr(self.data, field)[adr] += 0.125
                    mujoco.mj_forward(m, self.data)
                    moved = np.array(get_obs(), dtype=np.float64).reshape(-1) - before
                    hit = np.flatnonzero(np.abs(moved - 0.125) < 1e-9)
                    if hit.size != 1:
                        raise ValueError(f"{self.name}: the observation does not hold joint {name!r}'s "
                                         f"{'position' if field == 'qpos' else 'velocity'}")
                    found.append(int(hit[0]))
                q_index.append(found[0])
                qdot_index.append(found[1])
        finally:
            self.physics.set_state(saved)
        return np.array(q_index, dtype=np.intp), np.array(qdot_index, dtype=np.intp)

    def distance(self, X: np.ndarray) -> np.ndarray:
        """``metric`` of the final observations of X [..., T, dX] (default: the last step's cost at u = 0)."""
        X = np.asarray(X, dtype=np.float64)
        if X.ndim < 2 or X.shape[-1] != self.dX:
            raise ValueError(f"X: expected shape [..., T, {self.dX}], got {list(X.shape)}")
        if self.metric is None:
            U = np.zeros(X.shape[:-1] + (self.dU,))
            return np.asarray(self.cost.evaluate(X, U))[..., -1]
        final = X[..., -1, :]
        vals = [float(self.metric(o)) for o in final.reshape(-1, self.dX)]
        return np.asarray(vals).reshape(final.shape[:-1])

    def trace_index(self) -> np.ndarray:
        return self._trace_index.copy()

    def start_observation(self, condition: int) -> np.ndarray:
        """The saved start observation of ``condition`` (no reset)."""
        return self._obs0[self.check_condition(condition)].copy()

    def get_physics_state(self) -> np.ndarray:
        """The current full integration state of the env's MuJoCo data (``mjSTATE_INTEGRATION``)."""
        return self.physics.get_state()

    def render(self, width: int = 320, height: int = 240, camera: str | int | None = None,
               trace: np.ndarray | None = None) -> np.ndarray:
        return self.physics.render(width, height, camera, markers=trace)

    def close(self) -> None:
        self.physics.close()
        self.env.close()
