"""One MuJoCo simulation, model and data, with its checks, its state and its pictures: what
:class:`~gpskit.tasks.mujoco_task.MujocoTask` and :class:`~gpskit.tasks.gym_task.GymTask` share (as
dm_control separates ``Physics`` from ``Task``). Importing it sets ``MUJOCO_GL=egl`` unless the user
chose a backend."""

from __future__ import annotations

import math
import os

# Headless rendering by default; set MUJOCO_GL yourself (before importing gpskit) to override.
os.environ.setdefault("MUJOCO_GL", "egl")

from importlib import resources  # noqa: E402

import numpy as np  # noqa: E402

from gpskit.tasks.base import RenderError, SimulationError  # noqa: E402

try:
    import mujoco  # noqa: E402
except RuntimeError as _err:  # mujoco refuses an unknown MUJOCO_GL when it is imported
    raise RenderError(f"MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}: mujoco does not accept it ({_err}); "
                      "use egl (headless), osmesa, glfw, or disable") from None

#: Largest action magnitude passed to the simulator (MuJoCo calls larger controls bad).
MAX_ACTION = 1e10
#: Largest joint position or velocity handed to MuJoCo (its own bound for a sane state, mjMAXVAL).
MAX_STATE = 1e10

#: Warnings that mean the simulation can no longer be trusted (all of MuJoCo's kinds).
WARNINGS = {int(getattr(mujoco.mjtWarning, n)): n for n in dir(mujoco.mjtWarning) if n.startswith("mjWARN_")}

STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


def _check_gl_backend() -> None:
    """Refuse (instead of letting GLFW abort the process) to render headless with GLFW, which
    happens when ``mujoco`` was imported before gpskit with ``MUJOCO_GL`` unset."""
    import platform

    from mujoco.rendering.classic import gl_context

    cls = getattr(gl_context, "GLContext", None)
    headless = not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if platform.system() == "Linux" and headless and cls is not None and cls.__module__.startswith("mujoco.glfw"):
        raise RuntimeError("rendering: MuJoCo picked its GLFW backend but there is no display; set MUJOCO_GL=egl "
                           "(or osmesa) before mujoco is first imported (gpskit sets it only if mujoco is imported "
                           "after gpskit.tasks.physics)")


def make_renderer(model: mujoco.MjModel, width: int, height: int) -> mujoco.Renderer:
    """An offscreen ``mujoco.Renderer``; :class:`RenderError` with the remedy when no OpenGL
    backend works (MUJOCO_GL=osmesa without OSMesa, glfw without a display, EGL missing, a
    misspelt value), instead of the backend's own exception or an abort."""
    try:
        _check_gl_backend()
        return mujoco.Renderer(model, height=height, width=width)
    except ValueError as err:   # mujoco's refusal of a size beyond the model's offscreen framebuffer
        raise RenderError(f"rendering: {str(err).strip().split('.')[0]}; choose a smaller width or height") from None
    except Exception as err:  # the GL backends raise RuntimeError, ImportError, OpenGL.error...
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise RenderError(f"rendering: no usable OpenGL with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r} "
                          f"({type(err).__name__}: {first[:200]}); on a machine without a display use "
                          "MUJOCO_GL=egl") from None


def _read_asset(name: str, reader):
    """``reader(path)`` on ``gpskit/tasks/assets/<name>`` (shipped as package data)."""
    ref = resources.files("gpskit.tasks").joinpath("assets", name)
    if not ref.is_file():
        raise FileNotFoundError(f"no MuJoCo asset named {name!r} in gpskit/tasks/assets")
    with resources.as_file(ref) as path:
        return reader(str(path))


def load_asset(name: str) -> mujoco.MjModel:
    """Load ``gpskit/tasks/assets/<name>`` (shipped as package data) into an ``MjModel``."""
    return _read_asset(name, mujoco.MjModel.from_xml_path)


def load_spec(name: str) -> mujoco.MjSpec:
    """Parse ``gpskit/tasks/assets/<name>`` into an editable ``MjSpec`` (compile it with ``.compile()``)."""
    return _read_asset(name, mujoco.MjSpec.from_file)


def check_sane(values: np.ndarray, what: str, bound: float = MAX_STATE) -> None:
    """Raise :class:`SimulationError` unless every entry is finite and at most ``bound`` in size
    (before MuJoCo sees a state: ``mj_forward`` on a NaN or huge state can crash the process)."""
    values = np.asarray(values, dtype=float)
    if not np.abs(values).max(initial=0.0) <= bound:  # also false for NaN
        bad = np.flatnonzero(~(np.abs(values) <= bound))
        raise SimulationError(f"{what}: non-finite or beyond {bound:g} at index {int(bad[0])} "
                              f"({values.reshape(-1)[bad[0]]!r})")


class Physics:
    """A MuJoCo model and its data (``data`` defaults to a fresh ``MjData``; the gymnasium
    adapter passes the env's own). ``name`` starts the messages of its errors.
    ``warning_mark`` holds the warning counts that :meth:`check` compares against."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData | None = None, name: str = "mujoco"):
        self.model = model
        self.data = mujoco.MjData(model) if data is None else data
        self.name = name
        self.state_size = mujoco.mj_stateSize(model, STATE_SPEC)
        self.warning_mark = self._warning_counts()
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}

    def _warning_counts(self) -> np.ndarray:
        return np.array(self.data.warning.number, dtype=np.int64)  # indexed by mjtWarning

    def mark(self) -> None:
        """Count MuJoCo's warnings from now on (:meth:`check` reports those after this call)."""
        self.warning_mark = self._warning_counts()

    def check(self, what: str, condition: int | None = None) -> None:
        """Raise :class:`SimulationError` if MuJoCo warned since :meth:`mark`, or if qpos, qvel or
        qacc hold a NaN or inf; ``what`` and ``condition`` say where, in the message. A warning counts
        as a failure because MuJoCo resets an unstable simulation silently and only counts it."""
        d = self.data
        new = np.flatnonzero(self._warning_counts() > self.warning_mark)
        if new.size:
            raise SimulationError(
                f"{self.name}: MuJoCo warned "
                + ", ".join(f"{WARNINGS.get(int(k), k)} (index {int(d.warning[int(k)].lastinfo)})" for k in new)
                + f" during {what} (condition {condition}); the simulation is unstable")
        # A sum is finite unless an entry is NaN/inf (entries beyond 1e10 are warned above).
        if not math.isfinite(d.qpos.sum() + d.qvel.sum() + d.qacc.sum()):
            bad = [f for f in ("qpos", "qvel", "qacc") if not np.all(np.isfinite(getattr(d, f)))]
            raise SimulationError(f"{self.name}: non-finite {', '.join(bad) or 'state'} during {what} "
                                  f"(condition {condition})")

    def forward(self) -> None:
        """Recompute the derived quantities (positions of bodies and sites, qacc) of the state."""
        mujoco.mj_forward(self.model, self.data)

    def step(self, ctrl: np.ndarray, nstep: int, what: str, condition: int | None = None) -> None:
        """Hold ``ctrl`` for ``nstep`` simulator steps, then bring the derived quantities to the
        new state; :meth:`check` after the steps and again after that."""
        if not np.abs(ctrl).max() <= MAX_ACTION:  # also false for NaN
            raise SimulationError(f"{self.name}: absurd action {ctrl} (non-finite or beyond {MAX_ACTION:g}) "
                                  f"at time {self.data.time:.3f} (condition {condition})")
        self.data.ctrl[:] = ctrl
        mujoco.mj_step(self.model, self.data, nstep)
        # mj_step leaves positions/velocities of bodies and sites at the start of the last
        # step; recompute them (and qacc) at the new state, once it is known to be sane.
        self.check(what, condition)
        self.forward()
        self.check(what, condition)

    def get_state(self) -> np.ndarray:
        """The full integration state (``mjSTATE_INTEGRATION``: time, qpos, qvel, act, actuator
        history, warm start, controls, applied forces, mocap poses, equality flags, userdata,
        plugin state), a copy; the model itself (e.g. where a hole is) is not part of it."""
        s = np.empty(self.state_size)
        mujoco.mj_getState(self.model, self.data, s, STATE_SPEC)
        return s

    def set_state(self, state: np.ndarray) -> None:
        """Restore a state of :meth:`get_state` and recompute what derives from it. Raises
        :class:`SimulationError` if it is not finite or beyond MuJoCo's bound (checked before it
        reaches the simulator)."""
        state = np.asarray(state, dtype=float)
        if state.shape != (self.state_size,):
            raise ValueError(f"state: expected shape [{self.state_size}], got {list(state.shape)}")
        check_sane(state, f"{self.name}: set_physics_state: state")
        mujoco.mj_setState(self.model, self.data, state, STATE_SPEC)
        self.forward()

    def render(self, width: int, height: int, camera: str | int | None = None,
               markers: np.ndarray | None = None, marker_radius: float = 0.015,
               marker_rgba: tuple[float, float, float, float] = (1.0, 0.55, 0.0, 1.0)) -> np.ndarray:
        """An RGB image [height, width, 3] (uint8) of the current state. ``camera``: a camera
        name or id from the XML, or ``None`` for the default free camera. ``markers``: world
        points [N, 3] drawn as small spheres (e.g. a trace of the end effector); they cast no
        shadow and do not reflect, so the image changes only where they are seen."""
        key = (int(width), int(height))
        if key not in self._renderers:
            self._renderers[key] = make_renderer(self.model, key[0], key[1])
        r = self._renderers[key]
        r.update_scene(self.data, camera=-1 if camera is None else camera)
        if markers is not None:
            _add_spheres(r.scene, np.asarray(markers, dtype=float).reshape(-1, 3), marker_radius, marker_rgba)
        return r.render().copy()

    def close(self) -> None:
        """Release the renderers."""
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()


def _add_spheres(scene: mujoco.MjvScene, points: np.ndarray, radius: float, rgba) -> None:
    """Append one decorative sphere per point to ``scene``'s geoms, as many as it has room for
    (``scene.maxgeom``; the model's own geoms come first)."""
    size = np.array([radius, 0.0, 0.0])
    mat = np.eye(3).ravel()
    color = np.asarray(rgba, dtype=np.float32)
    for p in points[:max(0, scene.maxgeom - scene.ngeom)]:
        g = scene.geoms[scene.ngeom]
        mujoco.mjv_initGeom(g, int(mujoco.mjtGeom.mjGEOM_SPHERE), size, p, mat, color)
        g.category = int(mujoco.mjtCatBit.mjCAT_DECOR)
        g.castshadow = 0
        g.reflectance = 0.0
        scene.ngeom += 1
