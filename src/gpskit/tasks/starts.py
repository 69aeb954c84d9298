"""The plain peg tasks with four arm starts around the default one (the hole where it always is):
:class:`Peg2DStarts` ("peg2d-starts") and :class:`Peg3DStarts` ("peg3d-starts")."""

from __future__ import annotations

from typing import Sequence

from gpskit.tasks.peg import Peg2D, Peg3D


class Peg2DStarts(Peg2D):
    """Peg2D with the four start poses ``STARTS`` (joint angles; tip 1.55-1.78 from the hole bottom)."""

    name = "peg2d-starts"
    STARTS = ((-0.45, 0.3, 1.3), (-0.75, 0.5, 1.3), (-0.6, 0.55, 1.1), (-0.6, 0.25, 1.5))

    def __init__(self, q0: Sequence[Sequence[float]] = STARTS, hole_x: float = 1.0, T: int = 100):
        super().__init__(q0=q0, hole_x=hole_x, T=T)


class Peg3DStarts(Peg3D):
    """Peg3D with the four start poses ``STARTS`` (shoulder pan / lift moved by ±0.15 from the
    default; tip 1.57-1.85 from the hole bottom)."""

    name = "peg3d-starts"
    STARTS = ((0.35, -0.8, 0.5, 1.4, 0.0, 0.6, 0.0), (0.65, -0.8, 0.5, 1.4, 0.0, 0.6, 0.0),
              (0.5, -0.65, 0.5, 1.4, 0.0, 0.6, 0.0), (0.5, -0.95, 0.5, 1.4, 0.0, 0.6, 0.0))

    def __init__(self, q0: Sequence[Sequence[float]] = STARTS, hole_xy: Sequence[float] = (1.2, 0.0), T: int = 100):
        super().__init__(q0=q0, hole_xy=hole_xy, T=T)
