"""A :class:`~gpskit.tasks.base.Task` on the official ``mujoco`` bindings. Its state is
``[q (nq), qdot (nv), site positions (n_sites * n_axes), site velocities (n_sites * n_axes)]`` with
the sites given by name and ``axes`` the world coordinates kept of each (``(0, 2)``: x, z);
:class:`~gpskit.tasks.physics.Physics` does the simulating, checking and rendering."""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from gpskit._checks import as_array, check_integer
from gpskit.tasks.base import Task
from gpskit.tasks.physics import Physics, check_sane, load_asset, mujoco


class MujocoTask(Task):
    """Base class for MuJoCo tasks with torque actuators. ``model``: an ``MjModel`` or the name of an
    XML in ``gpskit/tasks/assets``; ``T``: steps per episode; ``substeps``: simulator steps per control
    step, which hold the action (the simulator clips it to ``ctrlrange``); ``sites``, ``axes``: the
    state's sites and world coordinates (0 = x, 1 = y, 2 = z); ``qpos0``, ``qvel0``: initial joint
    positions / velocities per condition (``qvel0`` defaults to rest). Subclasses may override
    :meth:`_configure` (the model for a condition, e.g. where the hole is) and :meth:`_observe`."""

    def __init__(self, model: mujoco.MjModel | str, *, T: int, substeps: int, sites: Sequence[str],
                 axes: Sequence[int], qpos0: Sequence[Sequence[float]],
                 qvel0: Sequence[Sequence[float]] | None = None, name: str | None = None):
        m = load_asset(model) if isinstance(model, str) else model
        self.T = check_integer("T", T, 2)
        self.substeps = check_integer("substeps", substeps, 1)
        self.dt = self.substeps * float(m.opt.timestep)
        self.name = name or getattr(self, "name", m.names.split(b"\0", 1)[0].decode() or "mujoco")
        self.physics = Physics(m, name=self.name)
        self.model, self.data = m, self.physics.data

        self.site_names = tuple(sites)
        self._site_ids = [self._id(mujoco.mjtObj.mjOBJ_SITE, s, "site") for s in self.site_names]
        self.axes = np.asarray(axes, dtype=int)
        if self.axes.ndim != 1 or not np.all((self.axes >= 0) & (self.axes <= 2)):
            raise ValueError(f"axes: expected a sequence of 0, 1, 2, got {list(axes)!r}")

        qpos0 = np.atleast_2d(as_array("qpos0", qpos0))
        if qpos0.shape[1] != m.nq or len(qpos0) < 1:
            raise ValueError(f"qpos0: expected shape [n_conditions, {m.nq}], got {list(qpos0.shape)}")
        qvel0 = np.zeros((len(qpos0), m.nv)) if qvel0 is None else np.atleast_2d(as_array("qvel0", qvel0))
        if qvel0.shape != (len(qpos0), m.nv):
            raise ValueError(f"qvel0: expected shape [{len(qpos0)}, {m.nv}], got {list(qvel0.shape)}")
        self._qpos0, self._qvel0 = qpos0, qvel0
        self.n_conditions = len(qpos0)

        nq, nv, ns, na = m.nq, m.nv, len(self.site_names), len(self.axes)
        self.q_index = np.arange(nq)
        self.qdot_index = nq + np.arange(nv)
        self.site_pos_index = (nq + nv + np.arange(ns * na)).reshape(ns, na)
        self.site_vel_index = (nq + nv + ns * na + np.arange(ns * na)).reshape(ns, na)
        self.dX = nq + nv + 2 * ns * na
        self.dU = m.nu
        if np.any(m.actuator_ctrllimited == 0):
            raise ValueError("model: every actuator needs ctrllimited with a ctrlrange")
        self.action_low = m.actuator_ctrlrange[:, 0].copy()
        self.action_high = m.actuator_ctrlrange[:, 1].copy()
        self._jacp = np.zeros((ns, 3, nv))
        self.dO = len(self._observe(self._state()))

    def _id(self, objtype, name: str, kind: str) -> int:
        i = mujoco.mj_name2id(self.model, objtype, name)
        if i < 0:
            raise ValueError(f"model has no {kind} named {name!r}")
        return i

    def _state(self, data: mujoco.MjData | None = None) -> np.ndarray:
        """State vector of ``data`` (default: the task's own); derived quantities must be current."""
        m, d = self.model, self.data if data is None else data
        x = np.empty(self.dX)
        nq, nv = m.nq, m.nv
        x[:nq] = d.qpos
        x[nq:nq + nv] = d.qvel
        x[self.site_pos_index] = d.site_xpos[self._site_ids][:, self.axes]
        jac = self._jacp
        for i, sid in enumerate(self._site_ids):
            mujoco.mj_jacSite(m, d, jac[i], None, sid)
        x[self.site_vel_index] = (jac @ d.qvel)[:, self.axes]
        return x

    def _observe(self, x: np.ndarray) -> np.ndarray:
        """Observation for state ``x``; the state itself unless a subclass says otherwise."""
        return x.copy()

    def _shared_cost(self, varies: np.ndarray, what: str):
        """The cost of condition 0 as every condition's; refused where ``varies`` (one row per condition) differs."""
        if not np.allclose(varies, varies[0]):
            raise ValueError(f"{self.name}: the conditions have different {what}, so no single cost fits them all; "
                             "use task.cost_for(condition)")
        return self.cost_for(0)

    def _final_points(self, X: np.ndarray, index, condition: int | None) -> tuple[np.ndarray, int]:
        """``X[..., -1, index]`` of state trajectories X [..., T, dX], and ``condition`` (default:
        the one of the last :meth:`reset`), for metrics and success tests."""
        X = np.asarray(X, dtype=float)
        if X.ndim < 2 or X.shape[-1] != self.dX:
            raise ValueError(f"X: expected shape [..., T, {self.dX}], got {list(X.shape)}")
        c = (self._condition or 0) if condition is None else self.check_condition(condition)
        return X[..., -1, index], c

    def _configure(self, condition: int) -> None:
        """Change the model for ``condition`` (called by :meth:`reset` before the state is set)."""

    def q0(self, condition: int) -> np.ndarray:
        """Initial joint positions of ``condition``."""
        return self._qpos0[self.check_condition(condition)].copy()

    def reset(self, condition: int) -> tuple[np.ndarray, np.ndarray]:
        condition = self.check_condition(condition)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self._condition = condition
        self._configure(condition)
        d.qpos[:] = self._qpos0[condition]
        d.qvel[:] = self._qvel0[condition]
        self.physics.forward()
        self.physics.mark()
        return self.state()

    def step(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = np.asarray(u, dtype=float).reshape(-1)
        if u.shape != (self.dU,):
            raise ValueError(f"u: expected shape [{self.dU}], got {list(np.shape(u))}")
        self.physics.step(u, self.substeps, f"the step from time {self.data.time:.3f}", self._condition)
        return self.state()

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """Current (state, observation) of the simulation."""
        x = self._state()
        return x, self._observe(x)

    def get_physics_state(self) -> np.ndarray:
        """The simulator's full integration state, a copy (:meth:`Physics.get_state`); the model
        (e.g. the hole position) belongs to the condition and is set by :meth:`reset`."""
        return self.physics.get_state()

    def set_physics_state(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Restore a state of :meth:`get_physics_state`; returns (state, observation). Raises
        :class:`SimulationError` on a non-finite state or one beyond MuJoCo's bound."""
        self.physics.set_state(state)
        self.physics.mark()
        self.physics.check(f"set_physics_state (time {self.data.time:.3f})", self._condition)
        return self.state()

    def forward_kinematics(self, q: np.ndarray, condition: int | None = None) -> np.ndarray:
        """State at joint positions ``q`` and zero velocity, on scratch data (the simulation is untouched)."""
        if condition is not None:
            self._configure(self.check_condition(condition))
        q = np.asarray(q, dtype=float)
        check_sane(q, f"{self.name}: forward_kinematics: q")
        d = mujoco.MjData(self.model)
        d.qpos[:] = q
        mujoco.mj_forward(self.model, d)
        x = self._state(d)
        if condition is not None:
            self._configure(0 if self._condition is None else self._condition)
        return x

    def inverse_kinematics(self, targets: Mapping[str, np.ndarray], q_init: np.ndarray,
                           reg: float = 1e-3, tol: float = 1e-10) -> tuple[np.ndarray, float]:
        """(q, largest site error): joint positions putting each named site at its target (3-vectors or
        the task's coordinates), by least squares from ``q_init``, first with a pull ``reg`` towards
        it (to choose among redundant solutions), then without."""
        from scipy.optimize import least_squares

        m = self.model
        d = mujoco.MjData(m)
        ids, tgts, dims = [], [], []
        for name, tgt in targets.items():
            tgt = np.asarray(tgt, dtype=float)
            ids.append(self._id(mujoco.mjtObj.mjOBJ_SITE, name, "site"))
            dims.append(self.axes if tgt.shape == (len(self.axes),) else np.arange(3))
            if tgt.shape != (len(dims[-1]),):
                raise ValueError(f"targets[{name!r}]: expected {len(self.axes)} or 3 coordinates, got {tgt.shape}")
            tgts.append(tgt)
        q_init = np.asarray(q_init, dtype=float)
        check_sane(q_init, f"{self.name}: inverse_kinematics: q_init")

        def residual(q, w):
            d.qpos[:] = q
            mujoco.mj_kinematics(m, d)
            err = [d.site_xpos[i][dim] - t for i, dim, t in zip(ids, dims, tgts)]
            return np.concatenate(err + [w * (q - q_init)])

        q = least_squares(residual, q_init, args=(reg,), xtol=tol, ftol=tol, gtol=tol).x
        q = least_squares(residual, q, args=(0.0,), xtol=tol, ftol=tol, gtol=tol).x
        err = residual(q, 0.0)
        return q, float(np.abs(err).max()) if err.size else 0.0

    def mass_matrix(self, q: np.ndarray | None = None) -> np.ndarray:
        """Joint-space inertia matrix [nv, nv] (armature included) at ``q`` (default: the current
        configuration); e.g. to shape PD gains, ``Kp = w**2 M``, ``Kd = 2 w M``."""
        m = self.model
        d = self.data
        if q is not None:
            check_sane(q, f"{self.name}: mass_matrix: q")
            d = mujoco.MjData(m)
            d.qpos[:] = q
            mujoco.mj_forward(m, d)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        return M

    def linearize_step(self, u: np.ndarray, eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(Fx [dX, dX], Fu [dX, dU], x_next [dX])`` of one control step from the current state under
        ``u``: the next state is ``x_next + Fx dx + Fu du`` to first order (the site columns of ``Fx``
        are zero: sites follow the joints). The substeps' ``mujoco.mjd_transitionFD`` Jacobians (step
        ``eps``) are chained, and the map from (qpos, qvel) to the task state differenced centrally;
        the simulation is left as it was. Needs nq == nv and no actuator activations."""
        m, d = self.model, self.data
        if m.nq != m.nv or m.na:
            raise ValueError(f"{self.name}: linearize_step needs nq == nv and no activations "
                             f"(got nq={m.nq}, nv={m.nv}, na={m.na})")
        u = np.asarray(u, dtype=float).reshape(-1)
        if u.shape != (self.dU,) or not np.all(np.isfinite(u)):
            raise ValueError(f"u: expected {self.dU} finite numbers, got {u!r}")
        saved, warn0 = self.get_physics_state(), self.physics.warning_mark.copy()
        nv, n = m.nv, 2 * m.nv
        A_tot, B_tot = np.eye(n), np.zeros((n, self.dU))
        A, B = np.zeros((n, n)), np.zeros((n, self.dU))
        try:
            d.ctrl[:] = u
            for _ in range(self.substeps):
                mujoco.mjd_transitionFD(m, d, eps, True, A, B, None, None)
                A_tot = A @ A_tot
                B_tot = A @ B_tot + B
                mujoco.mj_step(m, d)
            self.physics.forward()
            self.physics.check("linearize_step", self._condition)
            x_next = self._state()
            qpos, qvel = d.qpos.copy(), d.qvel.copy()
        finally:
            self.set_physics_state(saved)
            self.physics.warning_mark = warn0
        scratch = mujoco.MjData(m)
        G = np.empty((self.dX, n))
        h = 1e-6
        for j in range(n):
            cols = []
            for sign in (1.0, -1.0):
                scratch.qpos[:], scratch.qvel[:] = qpos, qvel
                (scratch.qpos if j < nv else scratch.qvel)[j % nv] += sign * h
                mujoco.mj_forward(m, scratch)
                cols.append(self._state(scratch))
            G[:, j] = (cols[0] - cols[1]) / (2 * h)
        Fx = np.zeros((self.dX, self.dX))
        Fx[:, np.concatenate([self.q_index, self.qdot_index])] = G @ A_tot
        return Fx, G @ B_tot, x_next

    def render(self, width: int = 640, height: int = 480, camera: str | int | None = None,
               trace: np.ndarray | None = None) -> np.ndarray:
        return self.physics.render(width, height, camera, markers=trace)

    def end_effector_position(self) -> np.ndarray:
        """World position [3] of the first of :attr:`site_names` (the tip or gripper site)."""
        return self.data.site_xpos[self._site_ids[0]].copy()

    def close(self) -> None:
        self.physics.close()
