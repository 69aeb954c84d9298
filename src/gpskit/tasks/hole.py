"""Peg insertion with the hole at an unknown position: :class:`Hole2D` and :class:`Hole3D`.

The peg tasks of :mod:`gpskit.tasks.peg`, with one condition per hole position and the policy
kept blind to where the hole is (Levine & Abbeel 2014, Section 6, Figure 2 bottom):

* Hole2D: the hole's centre lies within ``RADIUS`` = 0.2 of the nominal x = 1.0 along the floor.
* Hole3D: the hole's centre lies in a disc of radius ``RADIUS`` = 0.1 around the nominal
  (x, y) = (1.2, 0) on the table.

State and observation
---------------------
The *state* is the peg task's state with the hole's position in the plane of the floor appended
(2D: ``hole_x``, one entry; 3D: ``hole_x, hole_y``, two), at ``hole_index``. Within a condition
these entries are constant; they are there so that the trajectory optimiser's state, and every
saved sample, says which hole it belongs to (the local controllers know their hole; their
feedforward terms absorb it). The *observation* the policy gets (``reset``/``step`` return it,
``rollout(..., observe=True)`` passes it) is the state without those entries: joint positions and
velocities, the two peg points and their velocities. ``observation_index`` maps observation
entries to state entries (``o = x[observation_index]``) and ``observation_names`` names them.

Friction
--------
The peg and the surface it slides on have a sliding friction coefficient of ``FRICTION`` = 0.05
(the plain peg tasks: 0.5). The search the policy must learn presses the peg down while it slides
along the surface until it drops into the hole. With gravity off and friction 0.5 pressing costs
effort for nothing until the hole is under the peg, so the local controllers skim just above the
surface instead, and most blind policies learned to press near the middle of the region: on
hole2d they inserted into about a quarter of the held-out holes at friction 0.5 (BENCHMARKS.md),
and most seeds learned the slide-and-drop search at 0.05. ``friction`` sets the coefficient (peg,
floor or table, and the hole's walls alike). A run's config does not record it: a hole run
trained before the change continues at 0.05 when resumed.

Training holes (``TRAIN_HOLES``, 4 conditions as in the paper) cover the region evenly: in 2D
the centres of four equal bins of [nominal - 0.2, nominal + 0.2]; in 3D the optimal 4-point
covering of the disc, (±0.05, ±0.05) around the nominal. :meth:`sample_holes` draws held-out
positions uniformly from the region, and :meth:`with_holes` builds the same task with other holes.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from gpskit.tasks.peg import Peg2D, Peg3D, PegTask


def peg_state_names(task: PegTask) -> list[str]:
    """Names of a peg task's state entries (before any hole entries), in state order."""
    nq, nv = len(task.q_index), len(task.qdot_index)
    ax = ["x", "y", "z"]
    axes = [ax[a] for a in task.axes]
    names = [f"q{i}" for i in range(nq)] + [f"qdot{i}" for i in range(nv)]
    for kind in ("", "v"):
        for site in ("tip", "point"):
            names += [f"{site}_{kind}{a}" for a in axes]
    return names


class _HoleMixin:
    """Hole entries in the state, the observation map and held-out holes (mixed into a PegTask)."""

    #: Number of hole coordinates appended to the state.
    n_hole: int
    #: Sliding friction of the peg and the surface (see the module docstring).
    FRICTION = 0.05
    NOMINAL: tuple[float, ...]
    RADIUS: float
    TRAIN_HOLES: tuple[tuple[float, ...], ...]

    # MujocoTask.__init__ assigns dX = (its own state size); the hole entries are added on top, so
    # the base class allocates the full state and fills its part, and _state fills the rest.
    @property
    def dX(self) -> int:
        return self._base_dX + self.n_hole

    @dX.setter
    def dX(self, value: int) -> None:
        self._base_dX = int(value)

    @property
    def hole_index(self) -> np.ndarray:
        """State indices of the hole's plane coordinates."""
        return self._base_dX + np.arange(self.n_hole)

    @property
    def observation_index(self) -> np.ndarray:
        """State indices the observation consists of (``o = x[observation_index]``)."""
        return np.arange(self._base_dX)

    @property
    def observation_names(self) -> list[str]:
        return peg_state_names(self)

    @property
    def state_names(self) -> list[str]:
        return peg_state_names(self) + [f"hole_{a}" for a in "xy"[:self.n_hole]]

    @property
    def holes(self) -> np.ndarray:
        """Hole positions of the conditions, [n_conditions, n_hole] (a copy)."""
        return self._hole_plane.copy()

    @property
    def friction(self) -> float:
        """Sliding friction coefficient of the colliding geoms (peg, surface, hole walls)."""
        return self._friction

    def _set_friction(self, friction) -> None:
        if isinstance(friction, bool) or not isinstance(friction, (int, float, np.integer, np.floating)) \
                or not np.isfinite(friction) or not 0.0 < friction <= 2.0:
            raise ValueError(f"friction: expected a number in (0, 2], got {friction!r}")
        self._friction = float(friction)
        colliding = (self.model.geom_contype != 0) | (self.model.geom_conaffinity != 0)
        self.model.geom_friction[colliding, 0] = self._friction

    def _state(self, data=None) -> np.ndarray:
        x = super()._state(data)
        c = self._condition if self._condition is not None else 0
        x[self._base_dX:] = self._hole_plane[c]
        return x

    def _observe(self, x: np.ndarray) -> np.ndarray:
        return x[:self._base_dX].copy()

    def forward_kinematics(self, q: np.ndarray, condition: int | None = None) -> np.ndarray:
        x = super().forward_kinematics(q, condition)
        c = condition if condition is not None else (self._condition or 0)
        x[self._base_dX:] = self._hole_plane[c]
        return x

    # -- hole positions ------------------------------------------------------------
    def sample_holes(self, K: int, rng: np.random.Generator | int | None = None) -> np.ndarray:
        """K hole positions drawn uniformly from the region, [K, n_hole]."""
        if not isinstance(K, (int, np.integer)) or K < 1:
            raise ValueError(f"K: expected an integer >= 1, got {K!r}")
        rng = np.random.default_rng(rng)
        return self._sample_offsets(int(K), rng) + np.asarray(self.NOMINAL)

    def in_region(self, holes) -> np.ndarray:
        """Whether each hole position [K, n_hole] lies in the region (boundary included)."""
        holes = np.asarray(holes, dtype=float).reshape(-1, self.n_hole)
        return np.linalg.norm(holes - np.asarray(self.NOMINAL), axis=1) <= self.RADIUS + 1e-12

    def with_holes(self, holes) -> "_HoleMixin":
        """The same task (start pose, horizon) with one condition per given hole position."""
        holes = np.asarray(holes, dtype=float).reshape(-1, self.n_hole)
        return type(self)(holes=holes, q0=self.q0(0), T=self.T, friction=self.friction)


def _check_holes(holes, n_hole: int, name: str) -> np.ndarray:
    holes = np.asarray(holes, dtype=float)
    if holes.ndim == 1 and n_hole == 1:
        holes = holes[:, None]
    if holes.ndim != 2 or holes.shape[1] != n_hole or len(holes) < 1:
        raise ValueError(f"holes: expected shape [n, {n_hole}] for {name}, got {list(holes.shape)}")
    if not np.all(np.isfinite(holes)):
        raise ValueError("holes: contain NaN or inf")
    return holes


class Hole2D(_HoleMixin, Peg2D):
    """Planar peg insertion into a hole at an unknown x within 0.2 of x = 1.0.

    State (15): the Peg2D state (14) then ``hole_x``. Observation (14): the Peg2D state.
    ``holes``: one x per condition (default: ``TRAIN_HOLES``); ``q0``: the start pose shared by
    all conditions (default Peg2D's); ``T``: steps; ``friction``: sliding friction of the peg and
    the floor (default ``FRICTION``).
    """

    name = "hole2d"
    n_hole = 1
    NOMINAL = (1.0,)
    RADIUS = 0.2
    TRAIN_HOLES = ((0.85,), (0.95,), (1.05,), (1.15,))

    def __init__(self, holes: Sequence[float] | Sequence[Sequence[float]] | None = None,
                 q0: Sequence[float] = Peg2D.DEFAULT_Q0, T: int = 100, friction: float = _HoleMixin.FRICTION):
        holes = _check_holes(self.TRAIN_HOLES if holes is None else holes, 1, self.name)
        super().__init__(q0=q0, hole_x=holes[:, 0], T=T)
        self._set_friction(friction)

    def _sample_offsets(self, K: int, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(-self.RADIUS, self.RADIUS, size=(K, 1))


class Hole3D(_HoleMixin, Peg3D):
    """Peg insertion with the 7-joint arm into a hole within a disc of radius 0.1 around
    (x, y) = (1.2, 0).

    State (28): the Peg3D state (26) then ``hole_x, hole_y``. Observation (26): the Peg3D state.
    ``holes``: one (x, y) per condition (default: ``TRAIN_HOLES``); ``friction``: sliding friction
    of the peg and the table (default ``FRICTION``).
    """

    name = "hole3d"
    n_hole = 2
    NOMINAL = (1.2, 0.0)
    RADIUS = 0.1
    TRAIN_HOLES = ((1.15, -0.05), (1.15, 0.05), (1.25, -0.05), (1.25, 0.05))

    def __init__(self, holes: Sequence[Sequence[float]] | None = None,
                 q0: Sequence[float] = Peg3D.DEFAULT_Q0, T: int = 100, friction: float = _HoleMixin.FRICTION):
        holes = _check_holes(self.TRAIN_HOLES if holes is None else holes, 2, self.name)
        super().__init__(q0=q0, hole_xy=holes, T=T)
        self._set_friction(friction)

    def _sample_offsets(self, K: int, rng: np.random.Generator) -> np.ndarray:
        r = self.RADIUS * np.sqrt(rng.uniform(0.0, 1.0, size=K))
        a = rng.uniform(0.0, 2 * np.pi, size=K)
        return np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
