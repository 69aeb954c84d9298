"""Tests of the basket tasks (a ball into a basket and out of it), their success test and the
``success`` column and rate they give the runner and the evaluation."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from gpskit.sampling import rollout
from gpskit.tasks.base import SimulationError
from gpskit.tasks.basket import (BALL_RADIUS, FLOOR_TOP, INNER_HALF_WIDTH, RIM, SUCCESS_RADIUS, TARGET_OFFSET,
                                 WALL_THICKNESS, BasketIn, BasketInVia, BasketOut, BasketOutVia)
from gpskit.tasks.task_env import TaskEnv
from gpskit.tasks.mujoco_task import mujoco  # imported through gpskit, so MUJOCO_GL is set first
from gpskit.tasks.registry import make_task
from gpskit.types import LinearGaussianController

BASKETS = {"basket-in": BasketIn, "basket-out": BasketOut, "basket-in-via": BasketInVia,
           "basket-out-via": BasketOutVia}
#: Each via-point variant and the task whose start, target and success test it keeps.
VIA_VARIANTS = {BasketInVia: BasketIn, BasketOutVia: BasketOut}
#: The arm pointing straight up, out of the way of the ball (fingers closed).
ARM_UP = (-np.pi / 2, 0.0, 0.0)


@pytest.fixture(params=sorted(BASKETS))
def task(request):
    t = BASKETS[request.param]()
    yield t
    t.close()


def zero_controller(task, var=1.0):
    T, dU, dX = task.T, task.dU, task.dX
    return LinearGaussianController(np.zeros((T, dU, dX)), np.zeros((T, dU)), np.tile(var * np.eye(dU), (T, 1, 1)))


def arm_pd(task, q_ref, w=6.0, grip=0.0):
    """PD on the arm towards q_ref [T, 3] (or [3]) with gains shaped by the arm's inertia at the
    path's end (Kp = w^2 M, Kd = 2 w M: stable on the light hand at dt = 0.05), a constant
    gripper action, unit action covariance."""
    T, dU, dX = task.T, task.dU, task.dX
    q_ref = np.array(np.broadcast_to(q_ref, (T, 3)))
    q_full = task.x0(0)[task.q_index].copy()
    q_full[:3] = q_ref[-1]
    M = task.mass_matrix(q_full)[:3, :3]
    Kp, Kd = w * w * M, 2 * w * M
    K = np.zeros((T, dU, dX))
    K[:, :3, task.q_index[:3]] = -Kp
    K[:, :3, task.qdot_index[:3]] = -Kd
    k = np.zeros((T, dU))
    k[:, :3] = q_ref @ Kp.T
    k[:, 3] = grip
    return LinearGaussianController(K, k, np.tile(np.eye(dU), (T, 1, 1)))


def place_ball(task, condition, ball, ball_vel=(0.0, 0.0), arm=ARM_UP):
    """Reset ``condition``, then put the ball at ``ball`` (x, z) with velocity ``ball_vel`` and
    the arm at ``arm`` (fingers closed); returns the state."""
    task.reset(condition)
    m = task.model
    s = task.get_physics_state()
    qpos, qvel = s[1:1 + m.nq], s[1 + m.nq:1 + m.nq + m.nv]
    qpos[:3] = arm
    qpos[task.finger_index] = 0.0
    qvel[:] = 0.0
    qpos[task.ball_index] = ball
    qvel[task.ball_vel_index - m.nq] = ball_vel
    return task.set_physics_state(s)[0]


def free_fall(task, steps):
    """States of ``steps`` control steps with zero action (the arm holds still: no gravity on it)."""
    return np.array([task.step(np.zeros(task.dU))[0] for _ in range(steps)])


# ---------------------------------------------------------------------------- layout
def test_shapes_and_layout(task):
    assert (task.dX, task.dU, task.dO, task.T, task.n_conditions) == (24, 4, 24, 50, 3)
    assert task.dt == pytest.approx(0.05) and task.substeps == 10
    np.testing.assert_array_equal(task.finger_index, [3, 4])
    np.testing.assert_array_equal(task.ball_index, [5, 6])
    np.testing.assert_array_equal(task.ball_vel_index, [13, 14])
    np.testing.assert_array_equal(task.grip_index, [16, 17])
    np.testing.assert_array_equal(task.wrist_index, [18, 19])
    np.testing.assert_array_equal(task.site_vel_index.ravel(), 20 + np.arange(4))
    np.testing.assert_array_equal(task.action_low, -10.0)
    np.testing.assert_array_equal(task.action_high, 10.0)
    assert task.model.opt.gravity[2] == pytest.approx(-9.81)
    for c in range(task.n_conditions):
        x, o = task.reset(c)
        np.testing.assert_array_equal(o, x)
        # The ball starts in the gripper, the hand pointing down, the fingers at the ball.
        np.testing.assert_allclose(x[task.grip_index], x[task.ball_index], atol=1e-6)
        np.testing.assert_allclose(x[task.wrist_index] - x[task.grip_index], [0, 0.125], atol=1e-6)
        np.testing.assert_allclose(x[task.finger_index], BALL_RADIUS)
        # Nothing starts inside anything (soft contact: within 1 mm).
        assert all(task.data.contact[i].dist > -1e-3 for i in range(task.data.ncon))
        assert not task.success(x[None])
    np.testing.assert_allclose(task.object_trace_index(), task.ball_index)
    np.testing.assert_allclose(task.trace_index(), task.grip_index)


def test_targets_and_conditions():
    tin, tout = BasketIn(), BasketOut()
    np.testing.assert_allclose(tin.targets, [[bx, FLOOR_TOP + BALL_RADIUS] for bx in (0.9, 1.05, 1.2)])
    np.testing.assert_allclose(tout.targets, [[bx + TARGET_OFFSET, BALL_RADIUS] for bx in (0.9, 1.05, 1.2)])
    for c in range(3):  # basket-out: the ball starts on the floor of its condition's basket
        np.testing.assert_allclose(tout.x0(c)[tout.ball_index], [tout.basket_x(c), FLOOR_TOP + BALL_RADIUS])
        tout.reset(c)
        assert tout.data.body("basket").xpos[0] == pytest.approx(tout.basket_x(c))
    with pytest.raises(ValueError, match="cost_for"):
        tin.cost  # noqa: B018
    one = BasketIn(basket_x=1.0)
    assert one.n_conditions == 1 and one.cost is one.cost_for(0)
    with pytest.raises(ValueError, match="basket_x"):
        BasketIn(basket_x=[1.0, np.nan])
    with pytest.raises(ValueError, match="start"):
        BasketIn(start="air")
    table = BasketIn(start="table")
    x, _ = table.reset(0)
    np.testing.assert_allclose(x[table.ball_index], [0.6, BALL_RADIUS])
    np.testing.assert_allclose(x[table.finger_index], 0.08)
    assert table.describe()["start"] == "table" and tin.describe()["start"] == "gripper"
    assert tin.describe()["basket_x"] == [0.9, 1.05, 1.2]


def test_site_velocities_match_finite_differences(task):
    x, _ = task.reset(0)
    rng = np.random.default_rng(0)
    for _ in range(8):  # random torques on a lift (negative joint1 torque raises the arm)
        x, _ = task.step(rng.uniform(-5, 5, task.dU) + [-5, 0, 0, 0])
    q, v = x[task.q_index], x[task.qdot_index]
    eps = 1e-6
    xp, xm = task.forward_kinematics(q + eps * v), task.forward_kinematics(q - eps * v)
    pos = task.site_pos_index.ravel()
    fd = (xp[pos] - xm[pos]) / (2 * eps)
    assert np.abs(x[task.site_vel_index.ravel()]).max() > 0.1
    np.testing.assert_allclose(x[task.site_vel_index.ravel()], fd, atol=1e-6)


# ---------------------------------------------------------------------------- contacts
@pytest.mark.parametrize("side", ["outside", "inside"])
def test_ball_cannot_pass_through_a_wall(side):
    """Throw the ball at 1.5 m/s (faster than the arm moves it) into a wall, from outside the
    basket (left wall) and from inside it (right wall): it stops there. With contacts disabled
    the same throw goes through."""
    task = BasketIn(basket_x=1.05)
    bx, w, t, r = 1.05, INNER_HALF_WIDTH, WALL_THICKNESS, BALL_RADIUS
    if side == "outside":
        start, limit = (bx - 0.35, 0.06), bx - w - t - r    # the left wall's outer face
    else:
        start, limit = (bx - 0.03, FLOOR_TOP + r + 0.01), bx + w - r    # the right wall's inner face
    place_ball(task, 0, start, ball_vel=(1.5, 0.0))
    X = free_fall(task, 20)
    ball_x = X[:, task.ball_index[0]]
    assert ball_x.max() > limit - 0.01          # it reached the wall
    assert ball_x.max() < limit + 0.008         # and did not go into it (soft contact: < 8 mm)
    assert ball_x[-1] < limit + 0.002           # it ends against the wall or back from it
    assert X[:, task.ball_index[1]].max() < RIM  # below the top of the wall all the time
    task.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    try:
        place_ball(task, 0, start, ball_vel=(1.5, 0.0))
        X_free = free_fall(task, 20)
    finally:
        task.model.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    assert X_free[:, task.ball_index[0]].max() > limit + 0.2


def test_ball_rests_on_the_floor_of_the_basket_and_the_table():
    task = BasketIn(basket_x=1.05)
    place_ball(task, 0, (1.05, 0.15))
    X = free_fall(task, 20)
    np.testing.assert_allclose(X[-1, task.ball_index], [1.05, FLOOR_TOP + BALL_RADIUS], atol=2e-3)
    assert task.success(X) and task.distance(X[None]) < 2e-3
    place_ball(task, 0, (0.5, 0.15))
    X = free_fall(task, 20)
    np.testing.assert_allclose(X[-1, task.ball_index], [0.5, BALL_RADIUS], atol=2e-3)
    assert not task.success(X)


def _lift_path(task, condition, height, steps):
    """Joint positions [T, 3] that lift the grip point straight up by ``height`` over ``steps``
    steps from the start of ``condition``, then hold."""
    x0 = task.x0(condition)
    start = x0[task.grip_index]
    seed, path = x0[:3], []
    for s in np.linspace(0, 1, steps):
        q = task.grasp_pose(task.model, start + [0, height * s], seed=seed)[:3]
        path.append(q)
        seed = q
    path = np.array(path)
    return np.concatenate([path, np.tile(path[-1], (task.T - steps, 1))])


def test_closed_gripper_holds_the_ball_during_a_lift():
    """From the basket's floor, lift the closed gripper 0.4 in one second: the ball comes along
    (against gravity), out over the walls. With the fingers opened the ball stays in the basket."""
    task = BasketOut(basket_x=1.05)
    q_ref = _lift_path(task, 0, 0.4, 20)
    tr = rollout(task, arm_pd(task, q_ref), 0, seed=None)
    gap = np.linalg.norm(tr.X[:, task.ball_index] - tr.X[:, task.grip_index], axis=1)
    assert gap.max() < 0.01
    assert tr.X[-1, task.ball_index[1]] > RIM + 0.2
    assert tr.X[-1, task.grip_index[1]] > FLOOR_TOP + BALL_RADIUS + 0.35  # the lift happened
    opened = rollout(task, arm_pd(task, q_ref, grip=10.0), 0, seed=None)
    assert opened.X[-1, task.finger_index].min() > 0.07
    assert opened.X[-1, task.ball_index[1]] < FLOOR_TOP + BALL_RADIUS + 0.005
    assert opened.success is False and tr.success is False


def test_held_ball_stays_with_exploration_noise():
    """basket-in's start under the initial controller's kind of noise (unit variance on every
    action, the gripper's included): the ball stays in the closed gripper all episode."""
    task = BasketIn()
    q0 = task.x0(0)[:3]
    for seed in range(3):
        tr = rollout(task, arm_pd(task, q0), 0, seed=seed)
        gap = np.linalg.norm(tr.X[:, task.ball_index] - tr.X[:, task.grip_index], axis=1)
        assert gap.max() < 0.01


# ---------------------------------------------------------------------------- success
def test_success_inside_outside_and_on_the_rim():
    task = BasketIn(basket_x=[0.9, 1.2])
    x = task.x0(0)

    def with_ball(ball):
        X = np.tile(x, (task.T, 1))
        X[-1, task.ball_index] = ball
        return X

    for c in (0, 1):
        bx = task.basket_x(c)
        rim_left, rim_right = bx - INNER_HALF_WIDTH - WALL_THICKNESS / 2, bx + INNER_HALF_WIDTH + WALL_THICKNESS / 2
        cases = {
            "inside, on the floor": ((bx, FLOOR_TOP + BALL_RADIUS), True),
            "inside, against a wall": ((bx + INNER_HALF_WIDTH - BALL_RADIUS, FLOOR_TOP + BALL_RADIUS), True),
            "inside, held below the rim": ((bx - 0.05, 0.15), True),
            "outside, on the table": ((bx - 0.3, BALL_RADIUS), False),
            "outside, against the outer wall": ((bx + INNER_HALF_WIDTH + WALL_THICKNESS + BALL_RADIUS, BALL_RADIUS), False),
            "on the left rim": ((rim_left, RIM + BALL_RADIUS), False),
            "on the right rim": ((rim_right, RIM + BALL_RADIUS), False),
            "above the opening": ((bx, RIM + 0.1), False),
        }
        X = np.array([with_ball(b) for b, _ in cases.values()])
        got = task.success(X, condition=c)
        assert got.shape == (len(cases),) and got.dtype == bool
        for (name, (_, want)), ok in zip(cases.items(), got):
            assert ok == want, f"condition {c}: {name}"
    # The basket of the other condition is elsewhere: inside basket 0 is outside basket 1.
    X = with_ball((0.9, FLOOR_TOP + BALL_RADIUS))
    assert task.success(X, condition=0) and not task.success(X, condition=1)
    task.reset(1)
    assert not task.success(X)  # condition of the last reset


def test_ball_balanced_on_the_rim_is_not_a_success():
    """A ball physically resting on top of a wall (balanced) is neither inside nor a success."""
    task = BasketIn(basket_x=1.05)
    rim = 1.05 - INNER_HALF_WIDTH - WALL_THICKNESS / 2
    place_ball(task, 0, (rim, RIM + BALL_RADIUS + 0.002))
    X = free_fall(task, 10)
    assert X[-1, task.ball_index[1]] > RIM + BALL_RADIUS - 0.003
    assert not task.success(X)


def test_basket_out_success_radius():
    task = BasketOut(basket_x=1.05)
    tgt = task.targets[0]
    X = np.tile(task.x0(0), (4, task.T, 1))
    X[0, -1, task.ball_index] = tgt
    X[1, -1, task.ball_index] = tgt + [SUCCESS_RADIUS - 0.005, 0]
    X[2, -1, task.ball_index] = tgt + [SUCCESS_RADIUS + 0.005, 0]
    X[3, -1, task.ball_index] = [1.05, FLOOR_TOP + BALL_RADIUS]  # still in the basket
    np.testing.assert_array_equal(task.success(X, condition=0), [True, True, False, False])
    np.testing.assert_allclose(task.distance(X, condition=0)[:3], [0, SUCCESS_RADIUS - 0.005, SUCCESS_RADIUS + 0.005])


def test_cost_prefers_the_target_and_counts_the_last_step_most(task):
    x0 = task.x0(0)
    at = x0.copy()
    at[task.ball_index] = task.targets[0]
    at[task.grip_index] = task.targets[0]
    X = np.stack([np.tile(x0, (task.T, 1)), np.tile(at, (task.T, 1))])
    l = task.cost_for(0).evaluate(X, np.zeros((2, task.T, task.dU)))
    assert l[1].sum() < l[0].sum() - 10
    assert l[0, -1] > 5 * l[0, -2]  # 10x at the last step (the ramp also rises)
    assert l[0, 0] < l[0, -2]  # the ball's target counts late
    # Reaching: with the grip point away from the ball the early steps cost more.
    away = x0.copy()
    away[task.grip_index] += 0.3
    l_away = task.cost_for(0).evaluate(np.tile(away, (1, task.T, 1)), np.zeros((1, task.T, task.dU)))
    assert l_away[0, 0] > l[0, 0] + 0.3
    with pytest.raises(ValueError, match="X"):
        task.distance(np.zeros((3, task.dX + 1)))


# ---------------------------------------------------------------------------- gymnasium, rollouts
def test_gym_env_passes_check_env(task):
    from gymnasium.utils.env_checker import check_env

    env = TaskEnv(task)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # advice about unbounded / unnormalised Box spaces
        check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (task.dO,)
    np.testing.assert_array_equal(env.action_space.low, task.action_low)


def test_gym_episode_reports_distance_and_success(task):
    env = TaskEnv(task, condition=1)
    env.reset(seed=0)
    rewards = []
    for t in range(task.T):
        _, r, _, trunc, info = env.step(np.zeros(task.dU))
        rewards.append(r)
    assert trunc and isinstance(info["success"], bool) and info["success"] is False
    traj = rollout(task, zero_controller(task), 1, seed=None)
    assert info["distance"] == pytest.approx(traj.distance)
    assert sum(rewards) == pytest.approx(-task.cost_for(1).evaluate(traj.X, traj.U).sum(), rel=1e-12)


def test_rollout_is_deterministic_per_seed(task):
    ctrl = zero_controller(task)
    a = rollout(task, ctrl, 0, seed=7)
    rollout(task, ctrl, 2, seed=8)  # something in between must not leak into the next rollout
    b = rollout(task, ctrl, 0, seed=7)
    c = rollout(task, ctrl, 0, seed=8)
    np.testing.assert_array_equal(a.X, b.X)
    np.testing.assert_array_equal(a.U, b.U)
    assert a.distance == b.distance and a.success is b.success is False
    assert np.abs(a.X - c.X).max() > 1e-3
    fresh = type(task)()
    np.testing.assert_array_equal(rollout(fresh, ctrl, 0, seed=7).X, a.X)
    assert np.all(np.isfinite(a.X)) and a.X.shape == (task.T, task.dX)


def test_physics_state_round_trip(task):
    task.reset(0)
    rng = np.random.default_rng(2)
    U = rng.uniform(-10, 10, (20, task.dU))
    for u in U[:10]:
        task.step(u)
    saved = task.get_physics_state()
    first = [task.step(u)[0] for u in U[10:]]
    task.set_physics_state(saved)
    second = [task.step(u)[0] for u in U[10:]]
    np.testing.assert_array_equal(np.array(first), np.array(second))


def test_process_pool_sampling_matches_serial():
    from functools import partial

    from gpskit.sampling import Sampler

    factory = partial(make_task, "basket-out")
    task = factory()
    ctrl = zero_controller(task)
    serial = Sampler(factory).sample(ctrl, 1, [0, 1, 2, 3])
    pool = Sampler(factory, workers=2)
    try:
        parallel = pool.sample(ctrl, 1, [0, 1, 2, 3])
    finally:
        pool.close()
    np.testing.assert_array_equal(serial.X, parallel.X)
    np.testing.assert_array_equal(serial.success, parallel.success)
    assert serial.success.dtype == bool and serial.success.shape == (4,)


def test_instability_raises_and_large_actions_are_clipped(task):
    zero = np.zeros(task.dU)
    task.reset(0)
    task.data.qvel[:] = 1e30
    with pytest.raises(SimulationError, match="BADQVEL"):
        task.step(zero)
    task.reset(0)
    u = zero.copy()
    u[3] = np.nan
    with pytest.raises(SimulationError, match="absurd action"):
        task.step(u)
    task.reset(0)
    a, _ = task.step(np.full(task.dU, 1e3))
    task.reset(0)
    b, _ = task.step(np.full(task.dU, 10.0))
    np.testing.assert_array_equal(a, b)


def test_tasks_without_success_keep_none():
    """A task without a success test (the toy) gives None, and so do its rollouts; the pegs have
    one (inserted), and no object to trace."""
    from gpskit.tasks.peg import Peg2D
    from gpskit.tasks.toy import PointMass

    t = PointMass()
    assert t.success(np.zeros((2, t.T, t.dX))) is None and t.object_trace_index() is None
    assert rollout(t, zero_controller(t), 0, seed=0).success is None
    peg = Peg2D()
    assert peg.object_trace_index() is None
    assert rollout(peg, zero_controller(peg), 0, seed=0).success is False


# ---------------------------------------------------------------------------- registry, rendering
def test_make_task():
    assert isinstance(make_task("basket-in"), BasketIn)
    assert isinstance(make_task("basket-out", basket_x=[1.0]), BasketOut)
    assert make_task("basket-in", start="table").start == "table"


def test_render_with_the_named_camera(task):
    task.reset(0)
    try:
        img = task.render(64, 48, camera="side")
    except Exception as err:  # no OpenGL on this machine
        pytest.skip(f"rendering unavailable: {err}")
    assert img.shape == (48, 64, 3) and img.dtype == np.uint8 and img.std() > 1.0


# ---------------------------------------------------------------------------- the command line
def test_cli_smoke_run_writes_success(tmp_path):
    """A tiny training run through the CLI: metrics.csv has a success column, eval.json a
    success_rate from the task's test, and `gpskit plot` draws the success figure."""
    from gpskit.cli import main
    from gpskit.experiment.storage import read_csv

    out = tmp_path / "run"
    assert main(["--quiet", "train", "basket-in", "--iterations", "2", "--samples", "2", "--out", str(out)]) == 0
    rows = read_csv(out / "metrics.csv")
    assert len(rows) == 2 and all(0.0 <= r["success"] <= 1.0 for r in rows)
    assert list(rows[0]).index("success") == list(rows[0]).index("distance") + 1
    from gpskit.experiment.storage import load_npz

    arrays, _ = load_npz(out / "samples" / "iter_0001.npz")
    assert np.asarray(arrays["cond0"]["success"]).dtype == bool
    assert main(["--quiet", "eval", str(out), "--samples", "2"]) == 0
    result = json.loads((out / "eval.json").read_text())
    assert result["success_test"] == "task" and 0.0 <= result["success_rate"] <= 1.0
    assert "inserted_threshold" not in result
    assert all(len(c["successes"]) == 2 for c in result["conditions"])
    assert main(["--quiet", "plot", str(out)]) == 0
    assert (out / "plots" / "success.png").is_file() and (out / "plots" / "traces.png").is_file()


# ---------------------------------------------------------------------------- the via-point variants
@pytest.mark.parametrize("variant", sorted(VIA_VARIANTS, key=lambda c: c.name), ids=lambda c: c.name)
def test_via_variant_keeps_start_target_and_success(variant):
    base, via = VIA_VARIANTS[variant](), variant()
    assert make_task(via.name).name == via.name and isinstance(via, type(base))
    np.testing.assert_array_equal(via.targets, base.targets)
    rng = np.random.default_rng(0)
    X = np.tile(base.x0(0), (64, base.T, 1))
    for c in range(3):
        np.testing.assert_array_equal(via.x0(c), base.x0(c))
        # Final ball positions around the basket and the target: the same verdicts.
        X[:, -1, base.ball_index] = rng.uniform([base.basket_x(c) - 0.6, 0.0], [base.basket_x(c) + 0.2, 0.3], (64, 2))
        np.testing.assert_array_equal(via.success(X, condition=c), base.success(X, condition=c))
        assert 0 < base.success(X, condition=c).sum() < 64 or base.name == "basket-out"
    assert via.describe()["via_points"] == [[bx, RIM + via.VIA_CLEARANCE] for bx in (0.9, 1.05, 1.2)]


@pytest.mark.parametrize("variant", sorted(VIA_VARIANTS, key=lambda c: c.name), ids=lambda c: c.name)
def test_via_point_term_is_active_in_its_window_only(variant):
    """The variant's cost minus the plain task's is the via-point term: zero before and after
    its window and at the via-point itself, positive inside the window away from it, and its
    gradient pulls the ball towards the via-point."""
    base, via = VIA_VARIANTS[variant](), variant()
    T = via.T
    ramp = via.via_ramp()
    frac = np.arange(1, T + 1) / T
    lo, hi = via.VIA_WINDOW
    assert np.all(ramp[(frac <= lo) | (frac >= hi)] == 0) and ramp.max() == pytest.approx(1.0, abs=0.02)
    assert frac[np.argmax(ramp)] == pytest.approx((lo + hi) / 2, abs=1 / T)
    assert ramp[-1] == 0 and ramp[0] == 0
    for c in range(3):
        X = np.tile(via.x0(c), (2, T, 1))
        X[1, :, via.ball_index] = via.via_point(c)[:, None]
        U = np.zeros((2, T, via.dU))
        extra = via.cost_for(c).evaluate(X, U) - base.cost_for(c).evaluate(X, U)
        d2 = np.sum((via.x0(c)[via.ball_index] - via.via_point(c)) ** 2)
        np.testing.assert_allclose(extra[0], ramp * via.VIA_WEIGHT * d2 / 2, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(extra[1], 0.0, atol=1e-12)
        assert extra[0, :5].max() == 0 and extra[0, -10:].max() == 0 and extra[0].max() > 0.1
        # The gradient in the ball's position at the window's middle points at the via-point.
        t = int(np.argmax(ramp))
        g = via.cost_for(c).derivatives(X[:1], U[:1]).lx[0, t, via.ball_index] \
            - base.cost_for(c).derivatives(X[:1], U[:1]).lx[0, t, via.ball_index]
        toward = via.via_point(c) - via.x0(c)[via.ball_index]
        assert np.dot(-g, toward) > 0.9 * np.linalg.norm(g) * np.linalg.norm(toward)


def test_via_point_clears_the_walls():
    """The straight lines start -> via-point (basket-in) and via-point -> target (basket-out)
    keep the ball's surface above the walls, while the plain tasks' straight lines from start to
    target pass through a wall for every basket (the plain cost's local optimum)."""
    def clears(task, a, b, c):
        bx = task.basket_x(c)
        s = np.linspace(0, 1, 2001)[:, None]
        p = a + s * (b - a)
        for wall in (bx - INNER_HALF_WIDTH - WALL_THICKNESS / 2, bx + INNER_HALF_WIDTH + WALL_THICKNESS / 2):
            dx = np.maximum(np.abs(p[:, 0] - wall) - WALL_THICKNESS / 2, 0)
            dz = np.maximum(p[:, 1] - RIM, 0)
            if (np.hypot(dx, dz) < BALL_RADIUS).any():
                return False
        return True

    tin, tout = BasketInVia(), BasketOutVia()
    for c in range(3):
        start_in, start_out = tin.x0(c)[tin.ball_index], tout.x0(c)[tout.ball_index]
        assert clears(tin, start_in, tin.via_point(c), c)
        assert clears(tout, tout.via_point(c), tout.targets[c], c)
        # Straight down from the via-point into the basket, straight up out of it.
        assert clears(tin, tin.via_point(c), tin.targets[c], c)
        assert clears(tout, start_out, tout.via_point(c), c)
    assert not any(clears(tin, tin.x0(c)[tin.ball_index], tin.targets[c], c) for c in range(3))
    assert not any(clears(tout, tout.x0(c)[tout.ball_index], tout.targets[c], c) for c in range(3))


@pytest.mark.parametrize("name", ["basket-in-via", "basket-out-via"])
def test_via_variant_cli_smoke_run(tmp_path, name):
    from gpskit.cli import main
    from gpskit.experiment.storage import read_csv

    out = tmp_path / "run"
    assert main(["--quiet", "train", name, "--iterations", "2", "--samples", "2", "--out", str(out)]) == 0
    rows = read_csv(out / "metrics.csv")
    assert len(rows) == 2 and all(0.0 <= r["success"] <= 1.0 for r in rows)
    assert json.loads((out / "task.json").read_text())["name"] == name


def test_the_trace_figure_draws_every_basket_and_is_not_a_sliver(monkeypatch, tmp_path):
    """The rollouts of all three conditions share a panel, so all three baskets are drawn; a ball
    that never leaves the basket still gets a panel at least a third as high as it is wide."""
    import gpskit.plots as plots

    task = make_task("basket-out")
    figures = []
    monkeypatch.setattr(plots, "save_figure", lambda fig, path: figures.append(fig) or path)
    X = np.stack([np.tile(task.x0(c), (task.T, 1)) for c in range(task.n_conditions)])     # nothing moves
    plots.plot_traces(task, [("still", X)], tmp_path / "t.png")
    ax = figures[0].axes[0]
    walls = [line.get_xdata() for line in ax.lines if len(line.get_xdata()) == 8]
    assert sorted(round(float(np.mean(w)), 3) for w in walls) == [0.9, 1.05, 1.2]
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    assert y1 - y0 >= (x1 - x0) / 3 - 1e-9
