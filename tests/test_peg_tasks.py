"""Tests of the MuJoCo peg-insertion tasks, their gymnasium wrapper and the task registry."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

from gpskit.sampling import rollout
from gpskit.tasks.base import SimulationError
from gpskit.tasks.task_env import TaskEnv
from gpskit.tasks.mujoco_task import mujoco  # imported through gpskit, so MUJOCO_GL is set first
from gpskit.tasks.peg import Peg2D, Peg3D
from gpskit.tasks.registry import TASKS, make_task
from gpskit.types import LinearGaussianController

PEGS = {"peg2d": Peg2D, "peg3d": Peg3D}
# (dX, dU, start distance, a tip position inside the floor/table right below the start tip)
SPEC = {"peg2d": (14, 3, 1.6706, (1.4, -0.3)), "peg3d": (26, 7, 1.7042, (0.8, 1.0, -0.3))}


@pytest.fixture(params=sorted(PEGS))
def task(request):
    t = PEGS[request.param]()
    yield t
    t.close()


def zero_controller(task, var=1.0):
    T, dU, dX = task.T, task.dU, task.dX
    return LinearGaussianController(np.zeros((T, dU, dX)), np.zeros((T, dU)), np.tile(var * np.eye(dU), (T, 1, 1)))


def pd_controller(task, q_ref, kp, kd):
    """u_t = kp (q_ref[t] - q) - kd qdot, without noise."""
    T, dU, dX = task.T, task.dU, task.dX
    q_ref = np.broadcast_to(q_ref, (T, dU))
    K = np.zeros((T, dU, dX))
    K[:, :, task.q_index] = -kp * np.eye(dU)
    K[:, :, task.qdot_index] = -kd * np.eye(dU)
    return LinearGaussianController(K, kp * q_ref, np.tile(np.eye(dU), (T, 1, 1)))


def shaped_pd(task, q_ref, w):
    """u_t = M (w^2 (q_ref - q) + 2 w (qdot_ref - qdot)) + qdot_ref (damping), with M the inertia at
    the end of the path: gains shaped by the inertia keep the light wrist stable at dt = 0.05."""
    T, dU, dX = task.T, task.dU, task.dX
    M = task.mass_matrix(q_ref[-1])
    Kp, Kd = w * w * M, 2 * w * M
    qd_ref = np.gradient(q_ref, task.dt, axis=0)
    K = np.zeros((T, dU, dX))
    K[:, :, task.q_index] = -Kp
    K[:, :, task.qdot_index] = -Kd
    k = q_ref @ Kp.T + qd_ref @ (Kd + np.diag(task.model.dof_damping)).T
    return LinearGaussianController(K, k, np.tile(np.eye(dU), (T, 1, 1)))


def vertical_pose(task, tip, seed):
    """Joint positions with the tip at ``tip`` and the peg vertical."""
    up = np.zeros(len(task.axes))
    up[-1] = 0.2
    q, err = task.inverse_kinematics({"tip": np.asarray(tip, float), "peg_point": np.asarray(tip, float) + up}, seed)
    assert err < 1e-6
    return q


# ---------------------------------------------------------------------------- layout
def test_shapes_and_layout(task):
    dX, dU, d0, _ = SPEC[task.name]
    assert (task.dX, task.dU, task.dO, task.T, task.n_conditions) == (dX, dU, dX, 100, 1)
    assert task.dt == pytest.approx(0.05) and task.substeps == 5
    nj = dU
    np.testing.assert_array_equal(task.q_index, np.arange(nj))
    np.testing.assert_array_equal(task.qdot_index, nj + np.arange(nj))
    nax = len(task.axes)
    np.testing.assert_array_equal(task.tip_index, 2 * nj + np.arange(nax))
    np.testing.assert_array_equal(task.point_index, 2 * nj + nax + np.arange(nax))
    np.testing.assert_array_equal(task.site_vel_index.ravel(), 2 * nj + 2 * nax + np.arange(2 * nax))
    np.testing.assert_array_equal(task.action_low, -10.0)
    np.testing.assert_array_equal(task.action_high, 10.0)
    x, o = task.reset(0)
    assert x.shape == (dX,) and o.shape == (task.dO,)
    np.testing.assert_array_equal(x[task.q_index], task.q0(0))
    np.testing.assert_array_equal(x[task.qdot_index], 0.0)
    np.testing.assert_array_equal(x[task.site_vel_index.ravel()], 0.0)
    # The second point is 0.2 up the peg from the tip.
    assert np.linalg.norm(x[task.point_index] - x[task.tip_index]) == pytest.approx(0.2, abs=1e-9)
    # Targets: tip at the bottom of the hole, the second point straight above it.
    b = task.targets[0, 0]
    assert b[-1] == pytest.approx(-0.5)
    np.testing.assert_allclose(task.targets[0, 1] - b, np.eye(nax)[-1] * 0.2)
    assert task.distance(x[None]) == pytest.approx(d0, abs=1e-3)


def test_site_velocities_match_finite_differences(task):
    x, _ = task.reset(0)
    rng = np.random.default_rng(0)
    for _ in range(8):
        x, _ = task.step(rng.uniform(-5, 5, task.dU))
    q, v = x[task.q_index], x[task.qdot_index]
    eps = 1e-6
    xp, xm = task.forward_kinematics(q + eps * v), task.forward_kinematics(q - eps * v)
    pos = task.site_pos_index.ravel()
    fd = (xp[pos] - xm[pos]) / (2 * eps)
    assert np.abs(x[task.site_vel_index.ravel()]).max() > 0.1
    np.testing.assert_allclose(x[task.site_vel_index.ravel()], fd, atol=1e-7)


# ---------------------------------------------------------------------------- gymnasium
def test_gym_env_passes_check_env(task):
    from gymnasium.utils.env_checker import check_env

    env = TaskEnv(task)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # advice about unbounded / unnormalised Box spaces
        check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (task.dO,)
    np.testing.assert_array_equal(env.action_space.low, task.action_low)


def test_gym_return_is_minus_trajectory_cost(task):
    rng = np.random.default_rng(1)
    U = rng.uniform(-3, 3, (task.T, task.dU))
    env = TaskEnv(task, condition=0)
    obs, info = env.reset(seed=0)
    rewards, X = [], [info["x"]]
    for t in range(task.T):
        obs, r, term, trunc, info = env.step(U[t])
        rewards.append(r)
        assert term is False and trunc is (t == task.T - 1)
        if t < task.T - 1:
            X.append(info["x"])
    X = np.array(X)
    # The same actions through gpskit's rollout give the same states and cost.
    class Replay:
        def act(self, t, x, noise=None):
            return U[t]

    traj = rollout(task, Replay(), 0, None)
    np.testing.assert_array_equal(traj.X, X)
    assert sum(rewards) == pytest.approx(-task.cost.evaluate(traj.X, traj.U).sum(), rel=1e-12)
    assert info["distance"] == pytest.approx(traj.distance)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(U[0])


def test_gym_env_conditions():
    task = Peg2D(hole_x=[1.0, 0.8, 1.2])
    env = TaskEnv(task)
    _, info = env.reset(seed=0, options={"condition": 2})
    assert info["condition"] == 2 and task.condition == 2
    drawn = {env.reset(seed=s)[1]["condition"] for s in range(30)}
    assert drawn == {0, 1, 2}
    assert env.reset(seed=5)[1]["condition"] == env.reset(seed=5)[1]["condition"]
    assert TaskEnv(task, condition=1).reset(seed=3)[1]["condition"] == 1
    with pytest.raises(ValueError, match="condition"):
        env.reset(options={"condition": 3})
    with pytest.raises(ValueError, match="unknown keys"):
        env.reset(options={"hole": 1})


# ---------------------------------------------------------------------------- rollouts
def test_rollout_is_deterministic_per_seed(task):
    ctrl = zero_controller(task)
    a = rollout(task, ctrl, 0, seed=7)
    rollout(task, ctrl, 0, seed=8)  # something in between must not leak into the next rollout
    b = rollout(task, ctrl, 0, seed=7)
    c = rollout(task, ctrl, 0, seed=8)
    np.testing.assert_array_equal(a.X, b.X)
    np.testing.assert_array_equal(a.U, b.U)
    assert a.distance == b.distance
    assert np.abs(a.X - c.X).max() > 1e-3
    # A fresh task gives the same trajectory too.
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
    x_restored, _ = task.set_physics_state(saved)
    np.testing.assert_array_equal(x_restored[task.q_index], saved[1:1 + len(task.q_index)])
    second = [task.step(u)[0] for u in U[10:]]
    np.testing.assert_array_equal(np.array(first), np.array(second))
    with pytest.raises(ValueError, match="state"):
        task.set_physics_state(saved[:-1])


# ---------------------------------------------------------------------------- contacts
def test_peg_cannot_pass_through_the_floor(task):
    """PD-drive the tip to a point 0.3 inside the floor (beside the hole): it stops on the surface.
    With contacts disabled the same controller takes the tip there, so the check has teeth."""
    _, _, _, wall_tip = SPEC[task.name]
    q_wall = vertical_pose(task, wall_tip, task.q0(0))
    ctrl = pd_controller(task, q_wall, kp=20.0, kd=2.0)
    tr = rollout(task, ctrl, 0, seed=None)
    tip = tr.X[:, task.tip_index]
    hole = task.hole_position(0)[task.axes][:-1]
    # The tip stays away from the hole's mouth, and above the surface (soft contact: < 3 mm in).
    assert np.min(np.linalg.norm(tip[:, :-1] - hole, axis=1)) > 0.3
    assert tip[:, -1].min() > -0.003
    assert np.abs(tr.U).max() >= 10.0  # the controller was pushing as hard as it could
    task.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    try:
        tr_free = rollout(task, ctrl, 0, seed=None)
    finally:
        task.model.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    assert tr_free.X[:, task.tip_index[-1]].min() < -0.25


def test_distance_is_zero_at_the_inserted_pose(task):
    q_in = task.inserted_pose(0)
    x_in = task.forward_kinematics(q_in)
    assert task.distance(x_in[None]) < 1e-6
    np.testing.assert_allclose(x_in[task.point_index], task.targets[0, 1], atol=1e-6)
    x0, _ = task.reset(0)
    assert task.distance(x0[None]) > 0.5
    # Both batch layouts: [T, dX] -> scalar, [N, T, dX] -> [N].
    X = np.stack([np.tile(x0, (task.T, 1)), np.tile(x_in, (task.T, 1))])
    assert np.ndim(task.distance(X[0])) == 0
    np.testing.assert_allclose(task.distance(X), [task.distance(x0[None]), 0.0], atol=1e-6)
    # The cost prefers the inserted pose, and counts the last step 10x.
    l = task.cost.evaluate(X, np.zeros((2, task.T, task.dU)))
    assert l[1].sum() < l[0].sum() - 100
    assert l[0, -1] == pytest.approx(10 * l[0, 0])
    with pytest.raises(ValueError, match="X"):
        task.distance(np.zeros((3, task.dX + 1)))


def test_success_is_the_tip_within_the_inserted_distance_of_the_bottom(task):
    """The pegs' success test: the final tip within ``inserted_distance`` (0.1) of the hole's
    bottom, on either side of the level, whatever happened before the last step."""
    x_in = task.forward_kinematics(task.inserted_pose(0))
    x0, _ = task.reset(0)
    X = np.tile(x_in, (4, task.T, 1))
    up = np.zeros(len(task.tip_index))
    up[-1] = 1.0
    for i, lift in enumerate((0.0, 0.099, 0.101)):
        X[i, -1, task.tip_index] = task.targets[0, 0] + lift * up
    X[3, :-1] = x0                          # out of the hole until the last step
    np.testing.assert_array_equal(task.success(X), [True, True, False, True])
    assert not task.success(np.tile(x0, (task.T, 1)))
    assert task.success_label == "inserted" and (task.inserted_distance, "inserted") in task.distance_levels
    from gpskit.experiment.policy_eval import INSERTED
    assert INSERTED == task.inserted_distance      # the policies' held-out holes count the same way


def test_inserted_pose_is_free_of_collisions_and_stays(task):
    """Starting fully inserted, the peg stays at the bottom: the hole fits the peg."""
    q_in = task.inserted_pose(0)
    inserted = type(task)(q0=q_in)
    x, _ = inserted.reset(0)
    d = inserted.data
    assert all(d.contact[i].dist > -1e-3 for i in range(d.ncon))
    tr = rollout(inserted, zero_controller(inserted), 0, seed=None)  # no torque: nothing moves it
    assert tr.distance < 1e-4
    # Exploration noise (unit variance) shakes it but the walls keep it in.
    tr = rollout(inserted, zero_controller(inserted), 0, seed=0)
    assert np.all(tr.X[:, inserted.tip_index[-1]] < -0.3)


def test_peg_can_be_pushed_into_the_hole(task):
    """Track a straight-down path over the hole with an inertia-shaped PD controller: the peg goes
    in, so the 0.01 clearance is not blocked by contact softness or geometry. With the hole moved
    0.3 aside the same controller is stopped by the floor."""
    q_in = task.inserted_pose(0)
    b = task.targets[0, 0]
    q, keys = q_in, []
    for z in np.linspace(-0.5, 0.4, 10):  # IK from the bottom up, each seeded by the last
        tip = b.copy()
        tip[-1] = z
        q = vertical_pose(task, tip, q)
        keys.append(q)
    keys = np.array(keys[::-1])
    s = np.linspace(0, len(keys) - 1, 60)
    path = np.array([np.interp(s, np.arange(len(keys)), keys[:, j]) for j in range(task.dU)]).T
    q_ref = np.concatenate([path, np.tile(q_in, (task.T - len(path), 1))])
    hole = task.hole_position(0)[task.axes][:-1]
    moved = hole + 0.3
    kw = "hole_x" if task.name == "peg2d" else "hole_xy"
    start = type(task)(q0=keys[0], **{kw: [hole, moved]})
    ctrl = shaped_pd(start, q_ref, w=6.0)
    tr = rollout(start, ctrl, 0, seed=None)
    assert tr.distance < 0.01
    blocked = rollout(start, ctrl, 1, seed=None)
    assert blocked.X[:, start.tip_index[-1]].min() > -0.003
    assert blocked.distance > 0.5


# ---------------------------------------------------------------------------- holes
def test_hole_position_moves_geometry_targets_and_cost():
    task = Peg2D(hole_x=[1.0, 0.8])
    assert task.n_conditions == 2
    np.testing.assert_allclose(task.targets[:, 0], [[1.0, -0.5], [0.8, -0.5]])
    with pytest.raises(ValueError, match="cost_for"):
        task.cost  # noqa: B018
    q_in = task.inserted_pose(1)
    np.testing.assert_allclose(task.forward_kinematics(q_in)[task.tip_index], [0.8, -0.5], atol=1e-6)
    shifted = Peg2D(q0=q_in, hole_x=[1.0, 0.8])
    shifted.reset(1)
    assert all(shifted.data.contact[i].dist > -1e-3 for i in range(shifted.data.ncon))
    x, _ = shifted.reset(0)  # the same pose with the hole back at 1.0 is deep in the floor
    assert min(shifted.data.contact[i].dist for i in range(shifted.data.ncon)) < -0.05
    assert shifted.distance(x[None], condition=1) < 1e-6
    assert shifted.distance(x[None]) == pytest.approx(0.2, abs=1e-6)  # condition of the last reset
    X, U = np.tile(x, (task.T, 1)), np.zeros((task.T, task.dU))
    assert task.cost_for(1).evaluate(X, U).sum() < task.cost_for(0).evaluate(X, U).sum() - 100
    with pytest.raises(ValueError, match="q0, hole position"):
        Peg2D(q0=[Peg2D.DEFAULT_Q0] * 3, hole_x=[1.0, 0.8])
    p3 = Peg3D(hole_xy=[(1.2, 0.0), (1.0, 0.4)])
    np.testing.assert_allclose(p3.targets[1, 0], [1.0, 0.4, -0.5])
    np.testing.assert_allclose(p3.forward_kinematics(p3.inserted_pose(1))[p3.tip_index], [1.0, 0.4, -0.5], atol=1e-6)


# ---------------------------------------------------------------------------- instability
def test_instability_raises_simulation_error(task):
    zero = np.zeros(task.dU)
    task.reset(0)
    task.data.qvel[:] = 1e30
    with pytest.raises(SimulationError, match="BADQVEL"):
        task.step(zero)
    task.reset(0)
    task.data.qpos[0] = np.nan
    with pytest.raises(SimulationError, match="BADQPOS"):
        task.step(zero)
    task.reset(0)
    state = task.get_physics_state()
    state[2] = np.nan
    with pytest.raises(SimulationError, match="non-finite"):
        task.set_physics_state(state)
    for bad in (np.nan, np.inf, 1e11):
        task.reset(0)
        u = zero.copy()
        u[0] = bad
        with pytest.raises(SimulationError, match="absurd action"):
            task.step(u)
    # After an error a reset gives the exact start again.
    x, _ = task.reset(0)
    np.testing.assert_array_equal(x[task.q_index], task.q0(0))


_BAD_STATE_SCRIPT = """
import numpy as np
from gpskit.tasks.base import SimulationError
from gpskit.tasks.peg import {cls}
t = {cls}()
t.reset(0)
nq = t.model.nq
caught = 0
for index in (1, 2, 1 + nq):          # a joint position (two of them) and a velocity
    for bad in (np.nan, np.inf, 1e300):
        s = t.get_physics_state()
        s[index] = bad
        try:
            t.set_physics_state(s)
        except SimulationError:
            caught += 1
for call in (lambda q: t.forward_kinematics(q), lambda q: t.mass_matrix(q)):
    q = t.q0(0)
    q[0] = np.nan
    try:
        call(q)
    except SimulationError:
        caught += 1
x, _ = t.reset(0)
assert np.array_equal(x[t.q_index], t.q0(0))
print("caught", caught)
"""


@pytest.mark.parametrize("cls", ["Peg2D", "Peg3D"])
def test_bad_states_are_refused_before_mujoco(cls):
    """A NaN, inf or huge joint state handed to MuJoCo's mj_forward crashes the process on some
    models (peg3d with mujoco 4.1.0: a segmentation fault), so the task must refuse it first.
    Run in a subprocess so that a crash fails this test instead of killing the suite."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _BAD_STATE_SCRIPT.format(cls=cls)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, f"exit {out.returncode}: {out.stderr[-2000:]}"
    assert "caught 11" in out.stdout, out.stdout


def test_large_actions_are_clipped_not_errors(task):
    task.reset(0)
    a, _ = task.step(np.full(task.dU, 1e3))
    task.reset(0)
    b, _ = task.step(np.full(task.dU, 10.0))
    np.testing.assert_array_equal(a, b)
    task.reset(0)
    c, _ = task.step(np.full(task.dU, 5.0))
    assert not np.array_equal(b, c)


def test_rollout_with_corrupted_controller_raises(task):
    ctrl = zero_controller(task)
    bad = LinearGaussianController(ctrl.K, np.full_like(ctrl.k, 1e12), ctrl.covar)
    with pytest.raises(SimulationError):
        rollout(task, bad, 0, seed=0)


# ---------------------------------------------------------------------------- registry, rendering
def test_make_task():
    assert {"peg2d", "peg3d"} <= set(TASKS)
    t = make_task("peg2d", hole_x=0.8)
    assert isinstance(t, Peg2D) and t.targets[0, 0, 0] == pytest.approx(0.8)
    assert isinstance(make_task("peg3d"), Peg3D)
    with pytest.raises(ValueError, match="peg2d.*peg3d"):
        make_task("peg4d")
    with pytest.raises(TypeError):
        make_task("peg2d", hole_y=0.3)


def test_render(task):
    task.reset(0)
    try:
        img = task.render(64, 48)
    except Exception as err:  # no OpenGL on this machine
        pytest.skip(f"rendering unavailable: {err}")
    assert img.shape == (48, 64, 3) and img.dtype == np.uint8
    assert img.std() > 1.0
    cam = task.model.cam(0).name
    assert task.render(64, 48, camera=cam).shape == (48, 64, 3)
    env = TaskEnv(task, render_mode="rgb_array", render_size=(32, 24))
    env.reset(seed=0)
    assert env.render().shape == (24, 32, 3)


def test_process_pool_sampling_matches_serial():
    from functools import partial

    from gpskit.sampling import Sampler

    factory = partial(make_task, "peg3d")
    task = factory()
    ctrl = zero_controller(task)
    serial = Sampler(factory).sample(ctrl, 0, [0, 1, 2, 3])
    pool = Sampler(factory, workers=2)
    try:
        parallel = pool.sample(ctrl, 0, [0, 1, 2, 3])
    finally:
        pool.close()
    np.testing.assert_array_equal(serial.X, parallel.X)
    np.testing.assert_array_equal(serial.distance, parallel.distance)
    assert serial.failed_seeds == ()


@pytest.mark.parametrize("name", sorted(n for n in TASKS if n != "pointmass"))    # pointmass: numpy, no MuJoCo
def test_task_module_loaded_first_leaves_mujoco_headless(name):
    """Whichever task module a process loads first, gpskit's MUJOCO_GL default is set before MuJoCo
    is imported (task modules get mujoco through gpskit.tasks.physics), so a headless machine renders."""
    module = TASKS[name].split(":")[0]
    code = f"import importlib; importlib.import_module({module!r}); import mujoco; print(mujoco.GLContext.__module__)"
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "mujoco.egl"
