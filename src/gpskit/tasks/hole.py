"""Peg insertion with the hole at an unknown position, :class:`Hole2D` and :class:`Hole3D` (Levine &
Abbeel 2014, Figure 2 bottom; docs/tasks.md): one condition per hole, the hole's plane coordinates
appended to the state at ``hole_index`` and left out of the policy's observation."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from gpskit._checks import as_array, check_integer
from gpskit.tasks.base import Recommended
from gpskit.tasks.peg import HOLE_DEPTH, HOLE_HALF_WIDTH, Peg2D, Peg3D, PegTask
from gpskit.tasks.physics import load_spec, mujoco


class _HoleMixin:
    """Hole entries in the state, the observation map and held-out holes (mixed into a PegTask)."""

    #: Number of hole coordinates appended to the state.
    n_hole: int
    #: Sliding friction of the peg and the surface (docs/tasks.md says why it is low).
    FRICTION = 0.05
    #: Bevel of the hole's mouth edges (:func:`bevelled_model`).
    CHAMFER = 0.03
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
    def holes(self) -> np.ndarray:
        """Hole positions of the conditions, [n_conditions, n_hole] (a copy)."""
        return self._hole_plane.copy()

    @property
    def chamfer(self) -> float:
        """Size of the 45-degree bevel on the edges of the hole's mouth (0: sharp edges)."""
        return self._chamfer

    def _model(self):
        return bevelled_model(self.xml, self._chamfer) if self._chamfer > 0 else self.xml

    def describe(self) -> dict:
        return {**super().describe(), "friction": self.friction, "chamfer": self.chamfer}

    @property
    def friction(self) -> float:
        """Sliding friction coefficient of the colliding geoms (peg, surface, hole walls)."""
        return self._friction

    def _set_friction(self, friction) -> None:
        self._friction = _check_number("friction", friction, 0.0, 2.0, low_open=True)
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

    def sample_holes(self, K: int, rng: np.random.Generator | int | None = None) -> np.ndarray:
        """K hole positions drawn uniformly from the region, [K, n_hole]."""
        K = check_integer("K", K, 1)
        return self._sample_offsets(K, np.random.default_rng(rng)) + np.asarray(self.NOMINAL)

    def in_region(self, holes) -> np.ndarray:
        """Whether each hole position [K, n_hole] lies in the region (boundary included)."""
        holes = np.asarray(holes, dtype=float).reshape(-1, self.n_hole)
        return np.linalg.norm(holes - np.asarray(self.NOMINAL), axis=1) <= self.RADIUS + 1e-12

    def with_holes(self, holes) -> "_HoleMixin":
        """The same task (start pose, horizon) with one condition per given hole position."""
        holes = np.asarray(holes, dtype=float).reshape(-1, self.n_hole)
        return type(self)(holes=holes, q0=self.q0(0), T=self.T, friction=self.friction, chamfer=self.chamfer)


#: Most bevel the hole's mouth may have (its walls stay at least 0.45 deep).
MAX_CHAMFER = 0.05


def _cut_back(geom, axis: int, sgn: int, c: float) -> None:
    """Move a box's face towards the hole (on the ``sgn`` side, along ``axis``) back by ``c``."""
    size, pos = list(geom.size), list(geom.pos)
    size[axis] -= c / 2
    pos[axis] += sgn * c / 2
    geom.size, geom.pos = size, pos


def bevelled_model(xml: str, chamfer: float):
    """The peg task's model ``xml`` with each edge of the hole's mouth bevelled at 45 degrees by
    ``chamfer``: the surface boxes next to the hole are cut back, and per wall one box fills the wall
    below the bevel and one turned 45 degrees makes the slope (copying the surface's collision
    settings and material)."""
    spec = load_spec(xml)
    w, c, d = HOLE_HALF_WIDTH, float(chamfer), HOLE_DEPTH
    r = c / np.sqrt(2.0)                       # half side of the 45-degree box
    about_y = [np.cos(np.pi / 8), 0.0, np.sin(np.pi / 8), 0.0]
    about_x = [np.cos(np.pi / 8), np.sin(np.pi / 8), 0.0, 0.0]
    body = spec.body(PegTask.hole_body)
    boxes = []
    if xml == "peg2d.xml":
        template = spec.geom("floor_left")
        depth_y = float(template.size[1])
        for side, sgn, name in (("left", -1, "floor_left"), ("right", 1, "floor_right")):
            _cut_back(spec.geom(name), 0, sgn, c)
            boxes.append((f"wall_{side}", [c / 2, depth_y, (d - c) / 2], [sgn * (w + c / 2), 0, -(d + c) / 2], None))
            boxes.append((f"bevel_{side}", [r, depth_y, r], [sgn * (w + c), 0, -c], about_y))
    elif xml == "peg3d.xml":
        template = spec.geom("table_px")
        e = w + c
        for name, sgn in (("table_px", 1), ("table_nx", -1)):
            _cut_back(spec.geom(name), 0, sgn, c)
        for name, sgn in (("table_py", 1), ("table_ny", -1)):
            g = spec.geom(name)
            _cut_back(g, 1, sgn, c)
            g.size = [e, g.size[1], g.size[2]]     # and as wide as the bevelled mouth in x
        for side, sgn in (("p", 1), ("n", -1)):
            boxes.append((f"wall_{side}x", [c / 2, e, (d - c) / 2], [sgn * (w + c / 2), 0, -(d + c) / 2], None))
            boxes.append((f"wall_{side}y", [w, c / 2, (d - c) / 2], [0, sgn * (w + c / 2), -(d + c) / 2], None))
            boxes.append((f"bevel_{side}x", [r, e, r], [sgn * e, 0, -c], about_y))
            boxes.append((f"bevel_{side}y", [e, r, r], [0, sgn * e, -c], about_x))
    else:
        raise ValueError(f"xml: no bevel for {xml!r}; expected 'peg2d.xml' or 'peg3d.xml'")
    for name, size, pos, quat in boxes:
        g = body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=size, pos=pos, contype=template.contype,
                          conaffinity=template.conaffinity, friction=template.friction, material=template.material)
        if quat is not None:
            g.quat = quat
    return spec.compile()


def _check_number(name: str, value, low: float, high: float, low_open: bool = False) -> float:
    """``value`` as a float if it is a number in [low, high] (``low_open``: (low, high]), else ValueError."""
    ok = not isinstance(value, bool) and isinstance(value, (int, float, np.integer, np.floating)) \
        and bool(np.isfinite(value)) and (low < value if low_open else low <= value) and value <= high
    if not ok:
        raise ValueError(f"{name}: expected a number in {'(' if low_open else '['}{low:g}, {high:g}], got {value!r}")
    return float(value)


def _check_holes(holes, n_hole: int, name: str) -> np.ndarray:
    holes = as_array("holes", holes)
    if holes.ndim == 1 and n_hole == 1:
        holes = holes[:, None]
    if holes.ndim != 2 or holes.shape[1] != n_hole or len(holes) < 1:
        raise ValueError(f"holes: expected shape [n, {n_hole}] for {name}, got {list(holes.shape)}")
    return holes


class Hole2D(_HoleMixin, Peg2D):
    """Planar peg insertion into a hole at an unknown x within 0.2 of x = 1.0: the Peg2D state then
    ``hole_x``, observed without it. ``holes``: one x per condition; ``q0``: the start shared by all
    conditions; ``friction``: of the peg and the floor; ``chamfer``: the bevel of the hole's mouth."""

    name = "hole2d"
    #: MDGPS, 1600 samples (docs/results.md, "Guided policy search on the hole search").
    recommended = Recommended(algo="mdgps", iterations=80)
    n_hole = 1
    NOMINAL = (1.0,)
    RADIUS = 0.2
    TRAIN_HOLES = ((0.85,), (0.95,), (1.05,), (1.15,))
    #: The peg upright, its tip at (0.50, 0.30): 0.3 above the floor and 0.3 left of the region.
    DEFAULT_Q0 = (-1.253, 2.5059, 0.3178)

    def __init__(self, holes: Sequence[float] | Sequence[Sequence[float]] | None = None,
                 q0: Sequence[float] = DEFAULT_Q0, T: int = 100, friction: float = _HoleMixin.FRICTION,
                 chamfer: float = _HoleMixin.CHAMFER):
        holes = _check_holes(self.TRAIN_HOLES if holes is None else holes, 1, self.name)
        self._chamfer = _check_number("chamfer", chamfer, 0.0, MAX_CHAMFER)
        super().__init__(q0=q0, hole_x=holes[:, 0], T=T)
        self._set_friction(friction)

    def _sample_offsets(self, K: int, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(-self.RADIUS, self.RADIUS, size=(K, 1))


class Hole3D(_HoleMixin, Peg3D):
    """Peg insertion with the 7-joint arm into a hole within 0.1 of (x, y) = (1.2, 0): the Peg3D
    state then ``hole_x, hole_y``, observed without them; arguments as :class:`Hole2D`'s."""

    name = "hole3d"
    #: GPS, 1600 samples (docs/results.md, "Guided policy search on the hole search").
    recommended = Recommended(algo="gps", iterations=80)
    n_hole = 2
    NOMINAL = (1.2, 0.0)
    RADIUS = 0.1
    TRAIN_HOLES = ((1.15, -0.05), (1.15, 0.05), (1.25, -0.05), (1.25, 0.05))

    def __init__(self, holes: Sequence[Sequence[float]] | None = None, q0: Sequence[float] = Peg3D.DEFAULT_Q0,
                 T: int = 100, friction: float = _HoleMixin.FRICTION, chamfer: float = _HoleMixin.CHAMFER):
        holes = _check_holes(self.TRAIN_HOLES if holes is None else holes, 2, self.name)
        self._chamfer = _check_number("chamfer", chamfer, 0.0, MAX_CHAMFER)
        super().__init__(q0=q0, hole_xy=holes, T=T)
        self._set_friction(friction)

    def _sample_offsets(self, K: int, rng: np.random.Generator) -> np.ndarray:
        r = self.RADIUS * np.sqrt(rng.uniform(0.0, 1.0, size=K))
        a = rng.uniform(0.0, 2 * np.pi, size=K)
        return np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
