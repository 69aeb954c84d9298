"""The task interface the samplers and algorithms see: an episodic environment with a fixed
horizon ``T`` and *conditions* (initial states, hole positions, reset seeds)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from gpskit.costs.base import Cost


class SimulationError(RuntimeError):
    """The simulation became unstable (NaN/inf state, simulator warnings) during a rollout."""


class RenderError(RuntimeError):
    """No usable OpenGL context for offscreen rendering (MUJOCO_GL unset, wrong or unavailable)."""


@dataclass(frozen=True)
class Recommended:
    """The settings a task is trained with by default (``gpskit train TASK``); every option
    given on the command line overrides its own."""

    algo: str = "lqr-flm"
    """Algorithm (a name of :data:`gpskit.algorithms.ALGORITHMS`)."""
    iterations: int = 20
    """Iterations."""
    samples: int = 0
    """Rollouts per condition per iteration; 0: the algorithm's choice (5 with the GMM prior)."""
    settings: tuple[tuple[str, object], ...] = ()
    """Settings of ``algo``, as (field, value) pairs of its config section (e.g.
    ``(("line_search", "4,16,64,256,1024"),)`` for LQR-FLM); they apply only to that algorithm."""


class Task(ABC):
    """Episodic task with conditions. Subclasses set the attributes below without a default; all
    else the runner, the algorithms, evaluation and the plots read of a task is declared here with
    a default that a task overrides where it has more to say (docs/architecture.md, "Tasks")."""

    name: str
    T: int
    dX: int
    dU: int
    dO: int
    n_conditions: int
    action_low: np.ndarray
    action_high: np.ndarray
    cost: "Cost"
    #: Seconds per control step: the frame rate of videos, the time step of the LQR initial
    #: controller's double-integrator model.
    dt: float = 0.05
    #: State indices of the actuated joints' positions and velocities (at least dU each), for
    #: the PD and LQR initial controllers; ``None``: the state does not hold them.
    q_index: np.ndarray | None = None
    qdot_index: np.ndarray | None = None
    #: Why ``q_index`` is ``None``, for the message that refuses ``--init pd`` / ``lqr``.
    joints_missing: str | None = None
    #: Hole positions of the conditions, [n_conditions, n] (a copy), for tasks with a hole region
    #: that :meth:`sample_holes` draws from; ``None`` for the others.
    holes: np.ndarray | None = None
    #: What :meth:`distance` measures, and levels worth marking on its plots as (value, meaning),
    #: for figures that compare runs of the task.
    distance_label: str = "final distance"
    distance_levels: tuple[tuple[float, str], ...] = ()
    #: What a rollout that passes :meth:`success` is called in eval's report.
    success_label: str = "success"
    #: A camera of the model that frames the scene, used by videos (``None``: the free camera).
    render_camera: str | None = None
    #: What ``gpskit train TASK`` runs when no option says otherwise: the settings docs/results.md
    #: and BENCHMARKS.md report for the task.
    recommended: Recommended = Recommended()
    #: The condition of the last :meth:`reset`, for tasks that keep it (``None`` before the first).
    _condition: int | None = None

    @abstractmethod
    def reset(self, condition: int) -> tuple[np.ndarray, np.ndarray]:
        """Put the system exactly at the start of ``condition``; return (state, observation)."""

    @abstractmethod
    def step(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Apply action ``u`` (clipped to the action limits by the simulator) for one control
        step; return (state, observation). Raise :class:`SimulationError` if unstable."""

    @abstractmethod
    def distance(self, X: np.ndarray) -> np.ndarray:
        """The task's metric on state trajectories X [..., T, dX]; returns [...]."""

    @property
    def condition(self) -> int | None:
        """The condition of the last :meth:`reset` (``None`` before the first)."""
        return self._condition

    def success(self, X: np.ndarray) -> np.ndarray | None:
        """Whether each state trajectory X [..., T, dX] ends in success (a bool array [...]; the
        ``success`` column of metrics.csv, eval's ``success_rate``), or ``None`` (the default) for
        tasks that define no success."""
        return None

    def episode_return(self) -> float | None:
        """The episode's return since the last :meth:`reset` by a wrapped environment's own reward
        (None otherwise): reported beside the metric, never optimised."""
        return None

    @property
    def observation_index(self) -> np.ndarray:
        """State indices the observation consists of (``o = x[observation_index]``), by which the
        policy algorithms read observations from saved states (default: the whole state)."""
        if self.dO != self.dX:
            raise ValueError(f"{self.name}: the policy's observation must be a selection of the state; the task "
                             f"gives no observation_index and its observation (size {self.dO}) is not its state "
                             f"(size {self.dX})")
        return np.arange(self.dX)

    @property
    def observation_names(self) -> list[str]:
        """Names of the observation's entries, the layout a saved policy is checked against (``o0, o1, ...``)."""
        return [f"o{i}" for i in range(self.dO)]

    def cost_for(self, condition: int) -> "Cost":
        """The cost of ``condition`` (tasks whose target moves per condition override this)."""
        return self.cost

    def x0(self, condition: int) -> np.ndarray:
        """Initial state of ``condition``."""
        return self.reset(condition)[0]

    def describe(self) -> dict:
        """What defines the task, JSON-ready (name, horizon, sizes, each condition's initial state;
        subclasses add physical settings): a run is refused on a task that differs from its record."""
        return {"name": self.name, "T": int(self.T), "dX": int(self.dX), "dU": int(self.dU),
                "x0": [np.asarray(self.x0(c), dtype=float).tolist() for c in range(self.n_conditions)]}

    def check_condition(self, condition: int) -> int:
        if not isinstance(condition, (int, np.integer)) or not 0 <= condition < self.n_conditions:
            raise ValueError(f"condition: expected an integer in [0, {self.n_conditions - 1}], got {condition!r}")
        return int(condition)

    def trace_index(self) -> np.ndarray:
        """Two state indices of the point to draw in plots (e.g. the peg tip's x and z)."""
        return np.arange(2)

    def object_trace_index(self) -> np.ndarray | None:
        """Two state indices of a manipulated object's position to draw beside the trace point
        (e.g. a ball's x and z), or ``None`` (the default) for a task without such an object."""
        return None

    def outline(self, condition: int = 0) -> list[np.ndarray]:
        """Polylines [n, 2] of ``condition``'s scene in the plotting plane (walls, hole), for trace
        plots (which draw every condition's)."""
        return []

    def sample_holes(self, K: int, rng: np.random.Generator | int | None = None) -> np.ndarray:
        """K hole positions drawn uniformly from the task's hole region, [K, n] (tasks with :attr:`holes` only)."""
        raise ValueError(f"task {self.name!r} has no hole region to draw from (use hole2d or hole3d)")

    def with_holes(self, holes) -> "Task":
        """The same task with one condition per given hole position (tasks with :attr:`holes` only)."""
        raise ValueError(f"task {self.name!r} has no hole to move (use hole2d or hole3d)")

    def render(self, width: int = 640, height: int = 480, camera: str | int | None = None,
               trace: np.ndarray | None = None) -> np.ndarray:
        """An RGB image [height, width, 3] (uint8) of the current state (tasks with a simulator
        view); ``camera``: a camera of the model by name or index, None for the default free view;
        ``trace``: world points [N, 3] drawn into the scene as small spheres."""
        raise ValueError(f"task {self.name!r} cannot render (it has no simulator view)")

    def end_effector_position(self) -> np.ndarray | None:
        """The end effector's world position [3] now, which a video's trace follows (None: no end effector)."""
        return None

    def linearize_step(self, u: np.ndarray, eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Jacobians ``(Fx, Fu, x_next)`` of one control step of the true dynamics from the
        current state (for reference methods that may use them, e.g. iLQG)."""
        raise ValueError(f"task {self.name!r} cannot linearise its dynamics (it needs a linearize_step method, "
                         "as MujocoTask has)")

    def close(self) -> None:
        """Release resources (renderers, simulators)."""
