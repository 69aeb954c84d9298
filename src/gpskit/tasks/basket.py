"""A ball into a basket and out of it, in MuJoCo (planar: a three-link arm with a two-finger
gripper): :class:`BasketIn` ("basket-in"), :class:`BasketOut` ("basket-out") and their variants
with a via-point over the rim; docs/tasks.md gives the model, the state, the starts, the cost and
the success tests."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from gpskit.tasks.base import Recommended
from gpskit.tasks.mujoco_task import MujocoTask
from gpskit.tasks.physics import load_asset, mujoco

BALL_RADIUS = 0.04
#: Top of the basket's floor above the table, half the inner width, top of the walls.
FLOOR_TOP = 0.02
INNER_HALF_WIDTH = 0.10
WALL_THICKNESS = 0.02
RIM = 0.17
#: basket-out: the target spot's offset (in x) from the basket's centre, and the success radius.
TARGET_OFFSET = -0.45
SUCCESS_RADIUS = 0.05
#: The grip point is this far below the wrist point when the hand points down.
WRIST_OFFSET = 0.125
#: Finger opening that touches the held ball (the fingers' inner faces at the ball's surface).
HELD = BALL_RADIUS
#: Default basket positions (one condition each).
BASKETS = (0.9, 1.05, 1.2)


class BasketTask(MujocoTask):
    """Common part of the basket tasks: the basket's placement, targets, cost, metric, success
    and plots. Subclasses give the starts (:meth:`_starts`), the targets and the success test."""

    xml = "basket2d.xml"
    render_camera = "side"
    distance_label = "ball to target at the last step"
    #: LQR-FLM with the GMM prior and its sampled line search, whose noiseless trials judge larger
    #: steps on the simulator: 18 iterations of 5 + 6 rollouts, at most 198 samples per condition
    #: (BENCHMARKS.md, "Ball into and out of a basket"). The iterations apply to any --algo, as
    #: every task's do.
    recommended = Recommended(algo="lqr-flm", iterations=18, settings=(("line_search", "4,16,64,256,1024"),))
    basket_body = "basket"

    def __init__(self, basket_x: float | Sequence[float] = BASKETS, T: int = 50, name: str | None = None):
        bx = np.atleast_1d(np.asarray(basket_x, dtype=float))
        if bx.ndim != 1 or bx.size < 1 or not np.all(np.isfinite(bx)):
            raise ValueError(f"basket_x: expected a finite number or a sequence of them, got {basket_x!r}")
        self._basket_x = bx
        model = load_asset(self.xml)
        qpos0 = self._starts(model, bx)
        super().__init__(model, T=T, substeps=10, sites=("grip", "wrist"), axes=(0, 2), qpos0=qpos0, name=name)
        m = self.model
        self._basket_bid = m.body(self.basket_body).id
        self.finger_index = np.array([m.joint("finger_r").qposadr[0], m.joint("finger_l").qposadr[0]])
        self.ball_index = np.array([m.joint("ball_x").qposadr[0], m.joint("ball_z").qposadr[0]])
        self.ball_vel_index = m.nq + np.array([m.joint("ball_x").dofadr[0], m.joint("ball_z").dofadr[0]])
        self.grip_index = self.site_pos_index[0]
        self.wrist_index = self.site_pos_index[1]
        self.targets = np.array([self._target(c) for c in range(self.n_conditions)])
        self.targets.setflags(write=False)
        self._costs: dict[int, object] = {}
        self._configure(0)

    def _starts(self, model, basket_x: np.ndarray) -> np.ndarray:
        """Initial qpos per condition [n_conditions, nq]."""
        raise NotImplementedError

    @staticmethod
    def grasp_pose(model, ball: Sequence[float], opening: float = HELD,
                   seed: Sequence[float] = (-0.5, 1.5, 0.6)) -> np.ndarray:
        """qpos with the ball at ``ball`` (x, z), the hand pointing straight down with the grip
        point at the ball and the fingers at ``opening``, by inverse kinematics on ``model``
        (raises if none is found to 1e-6)."""
        from scipy.optimize import least_squares

        ball = np.asarray(ball, dtype=float)
        d = mujoco.MjData(model)
        grip, wrist = model.site("grip").id, model.site("wrist").id
        want = np.array([ball[0], ball[1], ball[0], ball[1] + WRIST_OFFSET])

        def residual(q):
            d.qpos[:3] = q
            mujoco.mj_kinematics(model, d)
            return np.concatenate([d.site_xpos[grip][[0, 2]], d.site_xpos[wrist][[0, 2]]]) - want

        sol = least_squares(residual, np.asarray(seed, dtype=float), xtol=1e-12, ftol=1e-12, gtol=1e-12)
        err = float(np.abs(residual(sol.x)).max())
        if err > 1e-6:
            raise RuntimeError(f"basket: no arm pose puts the grip point at {ball.tolist()} (site error {err:.2g})")
        qpos = np.zeros(model.nq)
        qpos[:3] = sol.x
        for joint, value in (("finger_r", opening), ("finger_l", opening), ("ball_x", ball[0]), ("ball_z", ball[1])):
            qpos[model.joint(joint).qposadr[0]] = value
        return qpos

    def basket_x(self, condition: int) -> float:
        """The x of the basket's centre for ``condition``."""
        return float(self._basket_x[self.check_condition(condition)])

    def _target(self, condition: int) -> np.ndarray:
        raise NotImplementedError

    def _configure(self, condition: int) -> None:
        self.model.body_pos[self._basket_bid] = (self.basket_x(condition), 0.0, 0.0)

    def describe(self) -> dict:
        return {**super().describe(), "basket_x": self._basket_x.tolist(), "targets": np.asarray(self.targets).tolist(),
                "ball_radius": float(self.model.geom("ball").size[0]), "rim": float(RIM),
                "inner_half_width": float(INNER_HALF_WIDTH)}

    def cost_for(self, condition: int):
        """Action cost, grip point to ball early, ball to this condition's target late."""
        from gpskit.costs import ActionCost, StateQuadraticCost, StateTargetCost, time_ramp

        c = self.check_condition(condition)
        if c not in self._costs:
            D = np.zeros((2, self.dX))
            D[np.arange(2), self.grip_index] = 1.0
            D[np.arange(2), self.ball_index] = -1.0
            early = 1.0 - np.arange(1, self.T + 1) / self.T
            reach = StateQuadraticCost(10.0 * D.T @ D, np.zeros(self.dX), ramp=early)
            place = StateTargetCost([self.ball_index], [self.targets[c]], w_l2=10.0, w_log=1.0, alpha=1e-5,
                                    ramp=time_ramp("quadratic", self.T, final_weight=10.0), dX=self.dX)
            self._costs[c] = sum(self._extra_cost_terms(c), ActionCost(np.full(self.dU, 1e-3)) + reach + place)
        return self._costs[c]

    def _extra_cost_terms(self, condition: int) -> list:
        """Cost terms a variant adds to the common ones (none here)."""
        return []

    @property
    def cost(self):
        """The cost shared by all conditions; raises when the conditions' targets differ (use :meth:`cost_for`)."""
        return self._shared_cost(self.targets, "targets")

    def distance(self, X: np.ndarray, condition: int | None = None) -> np.ndarray:
        """The ball's distance to the target at the last step of X [..., T, dX] (default: the last reset's)."""
        ball, c = self._final_points(X, self.ball_index, condition)
        return np.linalg.norm(ball - self.targets[c], axis=-1)

    def ball_inside(self, ball: np.ndarray, condition: int) -> np.ndarray:
        """Whether ball positions (x, z) [..., 2] are inside the basket of ``condition``: the
        centre between the inner wall faces and below the top of the walls."""
        ball = np.asarray(ball, dtype=float)
        bx = self.basket_x(condition)
        return (np.abs(ball[..., 0] - bx) < INNER_HALF_WIDTH) & (ball[..., 1] < RIM)

    def trace_index(self) -> np.ndarray:
        """The grip point's x and z."""
        return self.grip_index.copy()

    def object_trace_index(self) -> np.ndarray:
        """The ball's x and z."""
        return self.ball_index.copy()

    def outline(self, condition: int = 0) -> list[np.ndarray]:
        """The table's top around the basket and its target spot, and the basket (floor and
        walls), in (x, z)."""
        bx = self.basket_x(condition)
        w, t = INNER_HALF_WIDTH, WALL_THICKNESS
        table = np.array([[bx - 0.75, 0.0], [bx + 0.35, 0.0]])
        basket = np.array([[bx - w - t, 0.0], [bx - w - t, RIM], [bx - w, RIM], [bx - w, FLOOR_TOP],
                           [bx + w, FLOOR_TOP], [bx + w, RIM], [bx + w + t, RIM], [bx + w + t, 0.0]])
        return [table, basket]


class BasketIn(BasketTask):
    """The ball into the basket. ``start``: ``"gripper"`` (default; the ball held at
    ``BALL_START``) or ``"table"`` (the ball on the table below the open gripper)."""

    name = "basket-in"
    BALL_START = (0.6, 0.4)
    STARTS = ("gripper", "table")

    def __init__(self, basket_x: float | Sequence[float] = BASKETS, T: int = 50, start: str = "gripper"):
        if start not in self.STARTS:
            raise ValueError(f"start: expected one of {', '.join(self.STARTS)}, got {start!r}")
        self.start = start
        super().__init__(basket_x=basket_x, T=T)

    def _starts(self, model, basket_x):
        if self.start == "gripper":
            q_ball = self.grasp_pose(model, self.BALL_START)
        else:
            # The gripper open, 0.1 above the ball, which rests on the table.
            q_ball = self.grasp_pose(model, (self.BALL_START[0], BALL_RADIUS + 0.1), opening=0.08)
            q_ball[model.joint("ball_z").qposadr[0]] = BALL_RADIUS
        return np.tile(q_ball, (len(basket_x), 1))

    def _target(self, condition):
        return np.array([self.basket_x(condition), FLOOR_TOP + BALL_RADIUS])

    def describe(self) -> dict:
        return {**super().describe(), "start": self.start}

    def success(self, X: np.ndarray, condition: int | None = None) -> np.ndarray:
        """Whether the ball lies inside the basket at the last step of X [..., T, dX]."""
        ball, c = self._final_points(X, self.ball_index, condition)
        return self.ball_inside(ball, c)


class BasketOut(BasketTask):
    """The ball out of the basket onto the table, ``TARGET_OFFSET`` left of the basket's centre;
    it starts on the basket's floor in the closed gripper."""

    name = "basket-out"

    def _starts(self, model, basket_x):
        seed = (-0.2, 1.2, 0.5)
        out = []
        for bx in basket_x:
            q = self.grasp_pose(model, (bx, FLOOR_TOP + BALL_RADIUS), seed=seed)
            seed = q[:3]
            out.append(q)
        return np.array(out)

    def _target(self, condition):
        return np.array([self.basket_x(condition) + TARGET_OFFSET, BALL_RADIUS])

    def success(self, X: np.ndarray, condition: int | None = None) -> np.ndarray:
        """Whether the ball lies within ``SUCCESS_RADIUS`` of the target at the last step."""
        ball, c = self._final_points(X, self.ball_index, condition)
        return np.linalg.norm(ball - self.targets[c], axis=-1) < SUCCESS_RADIUS


class ViaPointMixin:
    """The "-via" variants: the cost adds ``VIA_WEIGHT d^2 / 2`` of the ball to :meth:`via_point`,
    weighted by :meth:`via_ramp`, so that the ball clears the near wall that the straight line to
    its target passes through (docs/tasks.md)."""

    #: Height of the via-point above the walls' top: the line on to basket-out's target passes
    #: the near wall's top corner with the ball's surface 0.05 from it.
    VIA_CLEARANCE = 0.2
    #: The via-point's time window, fractions of T: its peak at 0.4 T, while the place term,
    #: weighted (t/T)^2, is still small.
    VIA_WINDOW = (0.15, 0.65)
    #: 3x the place term's L2 weight, so that the via-point wins inside its window.
    VIA_WEIGHT = 30.0
    #: Plain LQR-FLM with the GMM prior, 40 iterations of 5: 200 samples per condition (the
    #: via-point takes the ball over the wall without a line search).
    recommended = Recommended(algo="lqr-flm", iterations=40)

    def via_point(self, condition: int) -> np.ndarray:
        """The ball's via-point (x, z) for ``condition``: above the basket's centre."""
        return np.array([self.basket_x(condition), RIM + self.VIA_CLEARANCE])

    def via_ramp(self) -> np.ndarray:
        """Per-step weight [T] of the via-point term: sin^2 over the window, 0 outside it."""
        frac = np.arange(1, self.T + 1) / self.T
        lo, hi = self.VIA_WINDOW
        s = (frac - lo) / (hi - lo)
        # Exactly zero outside the window (sin(pi)^2 is 1.5e-32, not 0).
        return np.where((s > 0) & (s < 1), np.sin(np.pi * s) ** 2, 0.0)

    def _extra_cost_terms(self, condition):
        from gpskit.costs import StateTargetCost

        return [StateTargetCost([self.ball_index], [self.via_point(condition)], w_l2=self.VIA_WEIGHT, w_log=0.0,
                                ramp=self.via_ramp(), dX=self.dX)]

    def describe(self) -> dict:
        return {**super().describe(), "via_points": [self.via_point(c).tolist() for c in range(self.n_conditions)],
                "via_window": list(self.VIA_WINDOW), "via_weight": float(self.VIA_WEIGHT)}


class BasketInVia(ViaPointMixin, BasketIn):
    """basket-in with the ball's via-point above the basket's opening ("basket-in-via")."""

    name = "basket-in-via"


class BasketOutVia(ViaPointMixin, BasketOut):
    """basket-out with the ball's via-point above the basket's opening ("basket-out-via")."""

    name = "basket-out-via"
