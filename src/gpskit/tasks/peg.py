"""Peg insertion in MuJoCo: a planar three-link arm (:class:`Peg2D`) and a seven-joint arm with
PR2-like kinematics (:class:`Peg3D`) holding a peg over a hole with 0.01 clearance per side;
docs/tasks.md gives the models, the state layout, the cost, the metric and the conditions."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from gpskit._checks import as_array
from gpskit.tasks.base import Recommended
from gpskit.tasks.mujoco_task import MujocoTask

HOLE_DEPTH = 0.5
#: Half the width of the hole's opening (0.12 wide in both tasks).
HOLE_HALF_WIDTH = 0.06
#: Distance from the tip up the peg to the second tracked point.
POINT_OFFSET = 0.2


def _broadcast_conditions(name_a: str, a: np.ndarray, name_b: str, b: np.ndarray):
    if len(a) != len(b):
        if len(a) == 1:
            a = np.repeat(a, len(b), axis=0)
        elif len(b) == 1:
            b = np.repeat(b, len(a), axis=0)
        else:
            raise ValueError(f"{name_a}, {name_b}: expected the same number of conditions (or one of "
                             f"them single), got {len(a)} and {len(b)}")
    return a, b


class PegTask(MujocoTask):
    """Common part of the peg tasks: hole placement, targets, cost and metric. Subclasses give the
    XML, the start pose, the hole's coordinates in the floor's plane (``hole_plane``:
    [n_conditions, n_axes - 1]) and an IK seed for the inserted pose."""

    xml: str
    tip_site = "tip"
    distance_label = "distance to hole bottom"
    #: Final distance below which the peg counts as inserted: the task's success test.
    inserted_distance = 0.1
    distance_levels = ((0.5, "peg in hole"), (inserted_distance, "inserted"))
    success_label = "inserted"
    point_site = "peg_point"
    hole_body = "hole"
    #: Size of the 45-degree bevel on the edges of the hole's mouth (the plain peg tasks: sharp
    #: edges; the hole tasks bevel them, :func:`gpskit.tasks.hole.bevelled_model`).
    chamfer = 0.0

    def __init__(self, *, q0: np.ndarray, hole_plane: np.ndarray, axes: Sequence[int], T: int,
                 substeps: int = 5, name: str | None = None):
        q0 = np.atleast_2d(np.asarray(q0, dtype=float))
        hole_plane = as_array("hole position", hole_plane).reshape(-1, len(axes) - 1)
        q0, hole_plane = _broadcast_conditions("q0", q0, "hole position", hole_plane)
        self._hole_plane = hole_plane
        super().__init__(self._model(), T=T, substeps=substeps, sites=(self.tip_site, self.point_site),
                         axes=axes, qpos0=q0, name=name)
        self._hole_bid = self.model.body(self.hole_body).id
        # Targets per condition: the points' positions when fully inserted.
        bottoms = np.array([self.hole_bottom(c) for c in range(self.n_conditions)])
        up = np.zeros(len(self.axes))
        up[-1] = POINT_OFFSET
        self.targets = np.stack([bottoms, bottoms + up], axis=1)  # [n_conditions, 2, n_axes]
        self.targets.setflags(write=False)
        self.tip_index = self.site_pos_index[0]
        self.point_index = self.site_pos_index[1]
        self._costs: dict[int, object] = {}
        self._configure(0)

    def _model(self):
        """The model to simulate: the XML's name (subclasses may build a variant of it)."""
        return self.xml

    def hole_position(self, condition: int) -> np.ndarray:
        """World position (3-vector) of the centre of the hole's mouth for ``condition``."""
        pos = np.zeros(3)
        pos[self.axes[:-1]] = self._hole_plane[self.check_condition(condition)]
        return pos

    def hole_bottom(self, condition: int) -> np.ndarray:
        """Bottom centre of the hole in the task's coordinates (x, z or x, y, z)."""
        pos = self.hole_position(condition)
        pos[2] -= HOLE_DEPTH
        return pos[self.axes]

    def _configure(self, condition: int) -> None:
        self.model.body_pos[self._hole_bid] = self.hole_position(condition)

    @property
    def observation_names(self) -> list[str]:
        """``q0 ... qdot0 ... tip_x, tip_z, point_x, point_z, tip_vx, ...`` (x, y, z in 3D): the
        peg task's state, which the hole tasks observe without the hole."""
        axes = ["xyz"[a] for a in self.axes]
        names = [f"q{i}" for i in range(len(self.q_index))] + [f"qdot{i}" for i in range(len(self.qdot_index))]
        return names + [f"{site}_{kind}{a}" for kind in ("", "v") for site in ("tip", "point") for a in axes]

    def trace_index(self) -> np.ndarray:
        """The tip's x and z (a side view in 3D)."""
        return self.tip_index[[0, -1]]

    def outline(self, condition: int = 0) -> list[np.ndarray]:
        """The floor (table top in side view) with the hole, in (x, z)."""
        x = self.hole_position(condition)[0]
        w, d, c = HOLE_HALF_WIDTH, HOLE_DEPTH, self.chamfer
        left = [[x - 1.5, 0], [x - w - c, 0]] + ([[x - w, -c]] if c > 0 else []) + [[x - w, -d]]
        right = [[x + w, -d]] + ([[x + w, -c]] if c > 0 else []) + [[x + w + c, 0], [x + 1.5, 0]]
        return [np.array(left + right)]

    def cost_for(self, condition: int):
        """The cost of ``condition`` (targets at its hole)."""
        from gpskit.costs import ActionCost, StateTargetCost, time_ramp

        c = self.check_condition(condition)
        if c not in self._costs:
            ramp = time_ramp("constant", self.T, final_weight=10.0)
            state_cost = StateTargetCost([self.tip_index, self.point_index], list(self.targets[c]),
                                         w_l2=10.0, w_log=1.0, alpha=1e-5, ramp=ramp, dX=self.dX)
            self._costs[c] = ActionCost(np.full(self.dU, 1e-3)) + state_cost
        return self._costs[c]

    @property
    def cost(self):
        """The cost shared by all conditions; raises where the holes differ (use :meth:`cost_for`)."""
        return self._shared_cost(self._hole_plane, "hole positions")

    def distance(self, X: np.ndarray, condition: int | None = None) -> np.ndarray:
        """Distance from the peg tip to the bottom of the hole at the last step of X [..., T, dX]
        (0 fully inserted; above 0.5 with the tip outside the hole). ``condition`` defaults to
        the one of the last :meth:`reset` (they only differ when the hole moves)."""
        tip, c = self._final_points(X, self.tip_index, condition)
        return np.linalg.norm(tip - self.targets[c, 0], axis=-1)

    def success(self, X: np.ndarray, condition: int | None = None) -> np.ndarray:
        """Whether the peg is inserted at the last step of X [..., T, dX] (final distance < ``inserted_distance``)."""
        return self.distance(X, condition) < self.inserted_distance

    def inserted_pose(self, condition: int = 0) -> np.ndarray:
        """Joint positions with the peg fully inserted, by inverse kinematics (raises if none is found to 1e-6)."""
        c = self.check_condition(condition)
        q, err = self.inverse_kinematics({self.tip_site: self.targets[c, 0], self.point_site: self.targets[c, 1]},
                                         self._inserted_seed(c))
        if err > 1e-6:
            raise RuntimeError(f"{self.name}: no inserted pose found for condition {c} (site error {err:.2g})")
        return q

    def _inserted_seed(self, condition: int) -> np.ndarray:
        raise NotImplementedError


class Peg2D(PegTask):
    """Planar peg insertion: 3 hinge joints, 14-d state, 3 torques (docs/tasks.md, "peg2d"). ``q0``:
    one start [3] or one per condition [n, 3]; ``hole_x``: the hole centre's x, one or one per
    condition; ``T``: steps."""

    name = "peg2d"
    xml = "peg2d.xml"
    render_camera = "side"
    #: LQR-FLM with the GMM prior, 100 samples (BENCHMARKS.md, "Peg insertion").
    recommended = Recommended(algo="lqr-flm", iterations=20)
    DEFAULT_Q0 = (-0.6, 0.4, 1.3)

    def __init__(self, q0: Sequence[float] | Sequence[Sequence[float]] = DEFAULT_Q0,
                 hole_x: float | Sequence[float] = 1.0, T: int = 100):
        super().__init__(q0=q0, hole_plane=np.reshape(np.asarray(hole_x, dtype=float), (-1, 1)), axes=(0, 2), T=T)

    def _inserted_seed(self, condition: int) -> np.ndarray:
        return np.array([0.03, 1.29, 0.25])


class Peg3D(PegTask):
    """Peg insertion with a 7-joint arm: 26-d state, 7 torques (docs/tasks.md, "peg3d"). ``q0``: [7]
    or [n, 7]; ``hole_xy``: the hole centre's (x, y), one pair or one per condition [n, 2]; ``T``: steps."""

    name = "peg3d"
    xml = "peg3d.xml"
    render_camera = "front"
    #: LQR-FLM with the GMM prior, 200 samples (BENCHMARKS.md, "Peg insertion").
    recommended = Recommended(algo="lqr-flm", iterations=40)
    DEFAULT_Q0 = (0.5, -0.8, 0.5, 1.4, 0.0, 0.6, 0.0)

    def __init__(self, q0: Sequence[float] | Sequence[Sequence[float]] = DEFAULT_Q0,
                 hole_xy: Sequence[float] | Sequence[Sequence[float]] = (1.2, 0.0), T: int = 100):
        super().__init__(q0=q0, hole_plane=np.reshape(np.asarray(hole_xy, dtype=float), (-1, 2)), axes=(0, 1, 2), T=T)

    def _inserted_seed(self, condition: int) -> np.ndarray:
        # Straight-down insertion in the vertical plane through the hole.
        hx, hy = self._hole_plane[condition]
        return np.array([np.arctan2(hy, hx), 0.26, 0.0, 0.95, 0.0, 0.37, 0.0])
