"""The gymnasium adapter: exact condition starts, deterministic rollouts, bad input, and LQR-FLM
lowering the cost of gymnasium's Reacher-v5."""

import gymnasium as gym
import numpy as np
import pytest

from gpskit.algorithms.lqr_flm import LQRFLMConfig, init_state, iteration
from gpskit.costs import ActionCost, FunctionCost, QuadraticObsCost, StateTargetCost
from gpskit.dynamics import DynamicsConfig
from gpskit.experiment.runner import sample_seeds
from gpskit.sampling import Sampler, rollout
from gpskit.tasks.base import SimulationError
from gpskit.tasks.gym_task import GymTask
from gpskit.trajopt import TrajectoryStepConfig
from gpskit.types import LinearGaussianController

# Reacher-v5: obs = [cos q (2), sin q (2), target xy (2), qdot (2), fingertip - target (2)].
VEC = slice(8, 10)


def reacher_cost(w=100.0, r=0.01):
    Q = np.zeros(10)
    Q[VEC] = w
    return QuadraticObsCost(Q, np.zeros(10), R=r)


def fingertip_distance(o):
    return float(np.linalg.norm(o[VEC]))


def make_reacher(seeds=(0, 1, 2)):
    return GymTask("Reacher-v5", reacher_cost(), seeds=seeds, metric=fingertip_distance)


def zero_controller(task, var=0.1):
    T, dU, dX = task.T, task.dU, task.dX
    return LinearGaussianController(np.zeros((T, dU, dX)), np.zeros((T, dU)), np.tile(var * np.eye(dU), (T, 1, 1)))


def test_shapes_and_defaults_come_from_the_env():
    task = make_reacher()
    # T = max_episode_steps + 1 states: the rollout applies the 50 actions of one gymnasium episode.
    assert (task.T, task.dX, task.dO, task.dU, task.n_conditions) == (51, 10, 10, 2, 3)
    assert np.array_equal(task.action_low, [-1, -1]) and np.array_equal(task.action_high, [1, 1])
    assert task.dt == pytest.approx(0.02)
    assert task.q_index is None and task.qdot_index is None  # only set when given
    # Different seeds are different conditions (the target moves).
    starts = [task.start_observation(c) for c in range(3)]
    assert not np.array_equal(starts[0][4:6], starts[1][4:6])
    task.close()


def test_restoring_a_condition_is_bit_exact_with_others_in_between():
    task = make_reacher()
    ctrl = zero_controller(task)
    x0, o0 = task.reset(0)
    assert np.array_equal(x0, o0) and np.array_equal(x0, task.start_observation(0))
    phys0 = task.get_physics_state()
    first = rollout(task, ctrl, 0, seed=7)
    rollout(task, ctrl, 2, seed=1)
    rollout(task, ctrl, 1, seed=3)
    x, _ = task.reset(0)
    assert np.array_equal(x, x0)
    assert np.array_equal(task.get_physics_state(), phys0)
    again = rollout(task, ctrl, 0, seed=7)
    assert np.array_equal(first.X, again.X) and np.array_equal(first.U, again.U)
    # A fresh task (new env) starts condition 0 at the same full physics state.
    other = make_reacher(seeds=(0,))
    other.reset(0)
    assert np.array_equal(other.get_physics_state(), phys0)
    task.close()
    other.close()


class _PerturbAfterFirstReset(gym.Wrapper):
    """Changes physics-state entries no observation shows (time, warm start, applied force) on
    every reset after the first, as an env with a sloppy reset would."""

    def __init__(self, env):
        super().__init__(env)
        self.resets = 0

    def reset(self, **kwargs):
        out = self.env.reset(**kwargs)
        self.resets += 1
        if self.resets > 1:
            d = self.env.unwrapped.data
            d.time = 123.0
            d.qacc_warmstart[:] = 5.0
            d.qfrc_applied[0] = 0.3
        return out


def test_full_physics_state_is_restored_not_just_the_observation():
    clean = make_reacher(seeds=(0,))
    sloppy = GymTask(_PerturbAfterFirstReset(gym.make("Reacher-v5")), reacher_cost(), seeds=(0,),
                     metric=fingertip_distance)
    ctrl = zero_controller(clean)
    a = rollout(clean, ctrl, 0, seed=4)
    b = rollout(sloppy, ctrl, 0, seed=4)  # its second reset: perturbed, then restored
    assert sloppy.env.resets == 2
    assert np.array_equal(a.X, b.X)
    assert sloppy.data.time == pytest.approx(clean.data.time) and sloppy.data.qfrc_applied[0] == 0.0
    clean.close()
    sloppy.close()


def test_same_seed_same_rollout_other_seed_differs():
    task = make_reacher(seeds=(5,))
    ctrl = zero_controller(task)
    a, b, c = (rollout(task, ctrl, 0, seed=s) for s in (11, 11, 12))
    assert np.array_equal(a.X, b.X) and np.array_equal(a.U, b.U) and a.distance == b.distance
    assert not np.array_equal(a.X, c.X)
    assert a.distance == pytest.approx(fingertip_distance(a.X[-1]))
    task.close()


def test_terminate_continue_steps_on_and_episodes_have_length_T():
    task = GymTask("InvertedPendulum-v5", QuadraticObsCost(np.ones(4), np.zeros(4), R=0.1), seeds=(0,), T=40,
                   q_index=[0], qdot_index=[2], terminate="continue")
    assert task.T == 40 and np.array_equal(task.q_index, [0]) and np.array_equal(task.qdot_index, [2])
    task.reset(0)
    X = [task.step(np.array([3.0]))[0] for _ in range(task.T - 1)]  # pushes the pole over
    assert task.terminated_at is not None and task.terminated_at < 10
    assert abs(X[-1][1]) > 0.2  # fallen, and still simulated to the end
    task.reset(0)
    assert task.terminated_at is None
    # The default metric is the final step's cost (zero action).
    Xa = np.stack([task.start_observation(0)] * task.T)
    assert task.distance(Xa) == pytest.approx(0.5 * np.sum(task.start_observation(0) ** 2))
    task.close()


def test_unstable_simulation_raises_simulation_error():
    task = make_reacher(seeds=(0,))
    task.reset(0)
    task.data.qvel[0] = np.nan
    with pytest.raises(SimulationError, match="Reacher-v5"):
        task.step(np.zeros(2))
    task.reset(0)
    with pytest.raises(SimulationError, match="non-finite action"):
        task.step(np.array([np.nan, 0.0]))
    task.close()


def test_torch_function_cost_matches_the_quadratic_form():
    import torch

    def fn(x, u):
        return 50.0 * (x[:, 8:10] ** 2).sum(-1) + 0.005 * (u ** 2).sum(-1)

    task = GymTask("Reacher-v5", fn, seeds=(0,), T=10)
    assert isinstance(task.cost, FunctionCost)
    traj = rollout(task, zero_controller(task), 0, seed=0)
    got = task.cost.derivatives(traj.X, traj.U)
    want = reacher_cost().derivatives(traj.X, traj.U)
    for f in ("l", "lx", "lu", "lxx", "luu", "lux"):
        np.testing.assert_allclose(getattr(got, f), getattr(want, f), atol=1e-10, err_msg=f)
    assert torch.is_tensor(fn(torch.zeros(1, 10), torch.zeros(1, 2)))
    task.close()


def test_bad_input_is_refused_with_the_argument_named():
    with pytest.raises(ValueError, match="env_or_id: cannot make gymnasium environment 'NoSuchEnv-v0'"):
        GymTask("NoSuchEnv-v0", reacher_cost())
    with pytest.raises(ValueError, match="env_or_id: CartPole-v1 is not a MuJoCo environment"):
        GymTask("CartPole-v1", reacher_cost())

    class Discrete(gym.ActionWrapper):
        def __init__(self, env):
            super().__init__(env)
            self.action_space = gym.spaces.Discrete(3)

        def action(self, a):
            return np.zeros(2)

    with pytest.raises(ValueError, match="env_or_id: Reacher-v5 has a Discrete action space"):
        GymTask(Discrete(gym.make("Reacher-v5")), reacher_cost())
    with pytest.raises(ValueError, match="cost: is for dX=9 but Reacher-v5 has observations of size 10"):
        GymTask("Reacher-v5", QuadraticObsCost(np.ones(9), np.zeros(9)))
    with pytest.raises(ValueError, match=r"cost: cannot be evaluated .*expected last axis dU=3"):
        GymTask("Reacher-v5", StateTargetCost([[8, 9]], [np.zeros(2)]) + ActionCost(np.ones(3)))
    with pytest.raises(ValueError, match="cost: cannot be evaluated"):
        GymTask("Reacher-v5", StateTargetCost([[10, 11]], [np.zeros(2)]))
    with pytest.raises(ValueError, match="cost: expected a gpskit.costs.Cost"):
        GymTask("Reacher-v5", "quadratic")
    from gymnasium.envs.mujoco.reacher_v5 import ReacherEnv

    with pytest.raises(ValueError, match="T: ReacherEnv has no max_episode_steps"):
        GymTask(ReacherEnv(), reacher_cost())
    with pytest.raises(ValueError, match="seeds: expected integers >= 0"):
        GymTask("Reacher-v5", reacher_cost(), seeds=(0, -1))
    with pytest.raises(ValueError, match="q_index, qdot_index: give both"):
        GymTask("Reacher-v5", reacher_cost(), q_index=[6, 7])
    with pytest.raises(ValueError, match="q_index: expected 2 integer observation indices"):
        GymTask("Reacher-v5", reacher_cost(), q_index=[6, 17], qdot_index=[6, 7])
    with pytest.raises(ValueError, match="condition"):
        make_reacher(seeds=(0,)).reset(1)


def run_lqr_flm(prior: str, samples: int, iterations: int, seed: int = 0):
    factory = lambda: GymTask("Reacher-v5", reacher_cost(), seeds=(0, 1), metric=fingertip_distance)  # noqa: E731
    task = factory()
    # Reacher's settings (benchmarks/bench_gym.py): a faster decay and a gentler fallback shrink
    # than the peg-tuned defaults, for runs of 10-15 iterations.
    cfg = LQRFLMConfig(step=TrajectoryStepConfig(exploration_decay=0.94), dynamics=DynamicsConfig(prior=prior),
                       fallback_shrink=0.5)
    state = init_state(cfg, [zero_controller(task)] * task.n_conditions, seed)
    sampler = Sampler(factory)
    rows = []
    for it in range(iterations):
        batches = [sampler.sample(cs.controller, c, sample_seeds(seed, it, c, samples))
                   for c, cs in enumerate(state.conditions)]
        state, row = iteration(cfg, state, batches, [task.cost_for(c) for c in range(task.n_conditions)])
        rows.append(row)
    sampler.close()
    task.close()
    return rows


@pytest.mark.parametrize("prior, samples", [("none", 10), ("gmm", 5)])
def test_lqr_flm_lowers_reacher_cost(prior, samples):
    # Two conditions (reset seeds 0 and 1), starting from a zero-mean controller with variance 0.1,
    # 10 iterations, Reacher's settings. Measured over algorithm seeds 0-5 (seed 0 is the one run
    # here): last/first mean trajectory cost 0.19-0.45 (gmm) and 0.17-0.26 on five seeds (none;
    # seed 5: 0.97, one condition stalls after fallbacks); the fingertip's mean final distance
    # ratio 0.04-0.82 (gmm; 0.19 on seed 0) and 0.03-0.26 on five (none; 0.26 on seed 0).
    rows = run_lqr_flm(prior, samples, iterations=10)
    first, last = rows[0], rows[-1]
    assert first["cost"] > 80 and first["distance"] > 0.08
    assert last["cost"] < 0.4 * first["cost"]
    assert last["distance"] < 0.5 * first["distance"]
    assert last["samples"] == 10 * 2 * samples


def test_the_import_path_of_the_0_1_docs_still_works():
    from gpskit.tasks import gym_adapter

    assert gym_adapter.GymTask is GymTask and gym_adapter.QuadraticObsCost is QuadraticObsCost
