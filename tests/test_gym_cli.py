"""`gpskit train gym:ENV_ID`: the reward-derived costs, the horizon, the env's return, the
termination rule, and run directories (resume, eval) of gymnasium tasks."""

import json

import gymnasium as gym
import numpy as np
import pytest

from gpskit.cli import main
from gpskit.costs import DistanceCost
from gpskit.experiment.config import RunConfig
from gpskit.experiment.storage import read_csv
from gpskit.experiment.runner import zero_controller
from gpskit.sampling import rollout
from gpskit.tasks.gym_rewards import make_gym_task, reward_cost

TIMING = ("time_sampling", "time_update")


def strip(rows):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def fd_check(cost, X, U, eps=1e-6, rtol=1e-5, atol=1e-6):
    """The cost's first and second derivatives against central differences of its value and gradient."""
    d = cost.derivatives(X, U)
    np.testing.assert_allclose(d.l, cost.evaluate(X, U), rtol=0, atol=1e-12)
    T, dX = X.shape
    dU = U.shape[1]
    for i in range(dX):
        e = np.zeros_like(X)
        e[:, i] = eps
        lp, lm = cost.derivatives(X + e, U), cost.derivatives(X - e, U)
        np.testing.assert_allclose(d.lx[:, i], (lp.l - lm.l) / (2 * eps), rtol=rtol, atol=atol)
        np.testing.assert_allclose(d.lxx[:, :, i], (lp.lx - lm.lx) / (2 * eps), rtol=rtol, atol=atol)
        np.testing.assert_allclose(d.lux[:, :, i], (lp.lu - lm.lu) / (2 * eps), rtol=rtol, atol=atol)
    for i in range(dU):
        e = np.zeros_like(U)
        e[:, i] = eps
        lp, lm = cost.derivatives(X, U + e), cost.derivatives(X, U - e)
        np.testing.assert_allclose(d.lu[:, i], (lp.l - lm.l) / (2 * eps), rtol=rtol, atol=atol)
        np.testing.assert_allclose(d.luu[:, :, i], (lp.lu - lm.lu) / (2 * eps), rtol=rtol, atol=atol)


def test_distance_cost_derivatives_match_finite_differences():
    rng = np.random.default_rng(0)
    X, U = rng.normal(size=(6, 7)), rng.normal(size=(6, 2))
    for cost in (DistanceCost([0, 1, 2], b=[4, 5, 6], weight=0.7, ramp=rng.uniform(size=6)),
                 DistanceCost([3, 1], target=np.array([0.2, -0.1]), weight=2.0, smooth=0.05)):
        fd_check(cost, X, U)
    d = DistanceCost([0, 1], target=np.zeros(2)).evaluate(X, U)
    np.testing.assert_allclose(d, np.linalg.norm(X[:, :2], axis=1), rtol=1e-15)
    with pytest.raises(ValueError, match="b, target: give exactly one"):
        DistanceCost([0, 1])


@pytest.mark.parametrize("env_id", ["Reacher-v5", "Pusher-v5"])
def test_reward_cost_is_minus_the_env_reward_with_exact_derivatives(env_id):
    """On random states (qpos, qvel) and random actions in the limits, one env step: the
    reward-derived cost of (x_t, u_t) and (x_{t+1}, ·) is minus the reward, to round-off."""
    rng = np.random.default_rng(1)
    env = gym.make(env_id, reward_control_weight=0.3)   # weights are read from the env
    env.reset(seed=0)
    base = env.unwrapped
    cost, _, exact = reward_cost(env, T=2)
    assert exact
    for _ in range(40):
        base.set_state(base.init_qpos + rng.uniform(-0.5, 0.5, base.model.nq), rng.normal(size=base.model.nv))
        o0 = base._get_obs().copy()
        u = rng.uniform(env.action_space.low, env.action_space.high)
        o1, r, *_ = env.step(u)
        X, U = np.stack([o0, o1]), np.stack([u, np.zeros_like(u)])
        assert cost.evaluate(X, U).sum() == pytest.approx(-r, abs=1e-12)
    X = np.stack([o0, o1, o1 + rng.normal(scale=0.1, size=o1.shape)])
    fd_check(reward_cost(env, T=3)[0], X, rng.uniform(-1, 1, (3, env.action_space.shape[0])))
    env.close()


def test_a_rollout_is_one_gymnasium_episode_and_its_return_is_the_env_return():
    task = make_gym_task("Reacher-v5", seeds=(3,))
    assert task.T == 51                       # 50 actions applied, one gymnasium episode
    ctrl = zero_controller(task.T, task.dU, task.dX, 0.2)
    traj = rollout(task, ctrl, 0, seed=5)
    # The same actions in a fresh env, stepped by hand, give the same return; the 50th step truncates.
    env = gym.make("Reacher-v5")
    env.reset(seed=3)
    rewards, truncated = [], False
    for t in range(50):
        _, r, _, truncated, _ = env.step(np.clip(traj.U[t], -1, 1))
        rewards.append(r)
    assert truncated
    assert traj.ret == pytest.approx(sum(rewards), abs=1e-12)
    # With actions inside the limits the trajectory cost is minus the return.
    inside = np.clip(traj.U, -1, 1)
    assert task.cost.evaluate(traj.X, inside).sum() == pytest.approx(-traj.ret, abs=1e-10)
    env.close()
    task.close()


def test_terminated_episodes_hold_the_terminal_state_with_its_cost():
    """InvertedPendulum-v5 terminates once |angle| > 0.2: with terminate="hold" the terminal
    observation is held for the rest of the horizon, the env is not stepped again, the return is
    gymnasium's (steps survived), and each held step costs at least 1 (the surrogate cost)."""
    task = make_gym_task("InvertedPendulum-v5", seeds=(0,), steps=60, terminate="hold")
    assert task.T == 61 and task.describe()["terminate"] == "hold"
    assert np.array_equal(task.q_index, [0]) and np.array_equal(task.qdot_index, [2])
    task.reset(0)
    X = [task.step(np.array([3.0]))[0] for _ in range(task.T - 1)]   # pushes the pole over
    k = task.terminated_at
    assert k is not None and k < 20
    assert abs(X[k][1]) > 0.2 and all(np.array_equal(x, X[k]) for x in X[k:])
    assert task.episode_return() == k            # rewards of 1 before the terminating step, 0 at it
    steps_before = task.data.time
    task.step(np.array([-3.0]))
    assert task.data.time == steps_before        # not simulated further
    Xa = np.stack([task.start_observation(0)] + X)
    l = task.cost.evaluate(Xa, np.zeros((task.T, 1)))
    assert np.all(l[k + 1:] > 1.0) and np.all(l[k + 1:-1] == l[k + 1])   # each held step: the same cost
    task.close()
    cont = make_gym_task("InvertedPendulum-v5", seeds=(0,), steps=60, terminate="continue")
    cont.reset(0)
    Y = [cont.step(np.array([3.0]))[0] for _ in range(cont.T - 1)]
    assert cont.terminated_at == k and not np.array_equal(Y[-1], Y[k])
    assert cont.episode_return() == k            # gymnasium's return ends at termination either way
    cont.close()


def test_pendulum_surrogate_prices_the_cart_at_the_end_of_its_rail_as_a_fall():
    """The surrogate cost of InvertedPendulum-v5: (cart/rail)² + (angle/0.2)² + 0.01 |velocities|²
    + 0.01 u² on the steps the reward is paid for; the cart at the end of its rail (the slider's
    range, ±1) costs as much as the pole at the termination angle, since running into the end
    knocks the pole over."""
    task = make_gym_task("InvertedPendulum-v5", seeds=(0,), steps=10)
    U = np.zeros((task.T, 1))
    at_end = np.tile([1.0, 0.0, 0.0, 0.0], (task.T, 1))
    at_limit = np.tile([0.0, 0.2, 0.0, 0.0], (task.T, 1))
    np.testing.assert_allclose(task.cost.evaluate(at_end, U)[1:], 1.0, rtol=1e-12)
    np.testing.assert_allclose(task.cost.evaluate(at_limit, U)[1:], 1.0, rtol=1e-12)
    assert task.cost.evaluate(at_end, U)[0] == 0.0          # x_0: no reward is paid for it
    x = np.tile([0.3, -0.1, 0.5, 2.0], (task.T, 1))
    u = np.full((task.T, 1), 1.5)
    want = 0.3 ** 2 + (0.1 / 0.2) ** 2 + 0.01 * (0.5 ** 2 + 2.0 ** 2) + 0.01 * 1.5 ** 2
    np.testing.assert_allclose(task.cost.evaluate(x, u)[1:-1], want, rtol=1e-12)
    task.close()


def test_terminate_restart_shows_the_fall_then_starts_the_condition_again():
    """terminate="restart": the terminating step returns the terminal observation, the next
    step (its action not applied) the condition's start, exactly, and stepping goes on from
    there; every later fall restarts again; the return is still gymnasium's (up to the first
    termination)."""
    task = make_gym_task("InvertedPendulum-v5", seeds=(3,), steps=60)
    assert task.describe()["terminate"] == "restart"                  # the default
    assert RunConfig().gym.terminate == "restart"
    x0 = task.start_observation(0)
    task.reset(0)
    X = [task.step(np.array([3.0]))[0] for _ in range(task.T - 1)]   # pushes the pole over, again and again
    k = task.terminated_at
    assert k is not None and k < 20 and abs(X[k][1]) > 0.2
    assert np.array_equal(X[k + 1], x0)                               # the start again, bit for bit
    assert not np.array_equal(X[k + 2], x0)                           # and simulated on from there
    assert task.restarts >= 2                                         # it fell again within 60 steps
    assert task.episode_return() == k
    assert all(abs(x[1]) <= 0.2 or np.array_equal(X[i + 1], x0) for i, x in enumerate(X[:-1]))
    # The restart puts the whole physics state back, not only the observation.
    task.reset(0)
    first = task.get_physics_state()
    for _ in range(k + 1):
        task.step(np.array([3.0]))
    task.step(np.array([-3.0]))                                       # the restart: this action is not applied
    assert np.array_equal(task.get_physics_state(), first)
    task.reset(0)
    assert task.restarts == 0 and task.terminated_at is None
    task.close()


@pytest.mark.slow
def test_lqr_flm_keeps_the_pendulum_up_with_restart_and_not_with_hold_or_continue():
    """Why restart exists: on a 150-step InvertedPendulum-v5 episode, LQR-FLM from a zero-mean
    controller balances the whole episode within 6 iterations of 5 rollouts when each fall
    restarts the condition. With the terminal state held, the steps after a fall carry dynamics
    that no action changes; with the fallen pendulum simulated on, those of a pendulum lying
    down; the controller at those steps is fitted to them, so each iteration gains only the few
    steps past the latest fall (reset seeds 0, 1, 2: hold 72, 27, 89 steps, continue 19, 74, 22,
    restart 150 each; docs/notes/2026-12-19-gym-balance-and-push.md)."""
    from gpskit.algorithms.lqr_flm import LQRFLMConfig, init_state, update_condition
    from gpskit.sampling import SampleBatch

    survived = {}
    for rule in ("restart", "hold", "continue"):
        task = make_gym_task("InvertedPendulum-v5", seeds=(0,), steps=150, terminate=rule)
        cfg = LQRFLMConfig()
        ctrl = zero_controller(task.T, task.dU, task.dX, 0.1)
        state = init_state(cfg, [ctrl])
        cs, prior = state.conditions[0], state.priors[0]
        for it in range(6):
            batch = SampleBatch.stack([rollout(task, cs.controller, 0, seed=10 * it + i) for i in range(5)])
            cs, _ = update_condition(cfg, cs, batch, task.cost, prior)
        rollout(task, cs.controller, 0, seed=None)          # the mean, noiseless
        survived[rule] = task.episode_return()
        task.close()
    assert survived["restart"] == 150
    assert survived["hold"] < 100 and survived["continue"] < 100


def test_train_resume_and_eval_a_gym_task(tmp_path, capsys):
    part, full = tmp_path / "part", tmp_path / "full"
    args = ["--gym.seeds", "7,8", "--init", "zero", "--init-var", "0.1", "--samples", "3", "--seed", "2"]
    assert main(["--quiet", "train", "gym:Reacher-v5", "--iterations", "1", "--out", str(part), *args]) == 0
    assert main(["--quiet", "resume", str(part), "--iterations", "3"]) == 0
    assert main(["--quiet", "train", "gym:Reacher-v5", "--iterations", "3", "--out", str(full), *args]) == 0
    rows = read_csv(part / "metrics.csv")
    assert strip(rows) == strip(read_csv(full / "metrics.csv"))
    assert all(np.isfinite(r["return"]) and r["return"] < 0 for r in rows)
    config = json.loads((part / "config.json").read_text())
    assert config["task"] == "gym:Reacher-v5" and config["gym"]["seeds"] == "7,8"
    record = json.loads((part / "task.json").read_text())
    assert record["env"] == "Reacher-v5" and record["seeds"] == [7, 8] and record["T"] == 51
    assert main(["--quiet", "eval", str(part), "--samples", "2"]) == 0
    result = json.loads((part / "eval.json").read_text())
    assert len(result["conditions"][0]["returns"]) == 2 and result["median_return"] < 0
    assert "env return" in capsys.readouterr().out
    # Another env behind the same run directory is refused when loaded.
    config["gym"]["seeds"] = "7,9"
    (part / "config.json").write_text(json.dumps(config))
    assert main(["--quiet", "resume", str(part), "--iterations", "4"]) == 2
    assert "error" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["gym:NoSuchEnv-v0", "--init", "zero"], "task: gymnasium cannot make 'NoSuchEnv-v0'"),
    (["gym:Reacher-v5", "--gym.seeds", "1,x"], "gym.seeds: expected comma-separated integers"),
    (["gym:Reacher-v5", "--gym.seeds", "-1"], "gym.seeds: expected distinct integers >= 0"),
    (["gym:Reacher-v5", "--gym.kwargs", "{not json"], "gym.kwargs: expected a JSON object"),
    (["gym:Reacher-v5", "--gym.kwargs", '{"no_such_option": 1}', "--init", "zero"], "gym.kwargs: Reacher-v5 does not take"),
    (["gym:Reacher-v5", "--gym.steps", "-2"], "gym.steps: expected an integer >= 0"),
    (["gym:Reacher-v5", "--gym.smooth", "-1"], "gym.smooth: expected a finite number >= 0"),
    (["gym:Reacher-v5"], "init: pd needs the actuated joints' positions"),
    (["gym:Walker2d-v5", "--init", "zero"], "task: no cost is known for the reward of 'Walker2d-v5'"),
    (["gym:Reacher-v5", "--init", "zero", "--gym.kwargs", '{"reward_control_weight": "abc"}'],
     "gym.kwargs: reward_control_weight of Reacher-v5 must be a finite number, got 'abc'"),
    (["gym:Reacher-v5", "--init", "zero", "--gym.kwargs", '{"reward_dist_weight": -1e400}'],
     "gym.kwargs: reward_dist_weight of Reacher-v5 must be a finite number, got -inf"),
    (["gym:Reacher-v5", "--init", "zero", "--gym.kwargs", '{"frame_skip": 0}'],
     "gym.kwargs: Reacher-v5 does not take {'frame_skip': 0}: ZeroDivisionError"),
    (["gym:Reacher-v5", "--init", "zero", "--gym.kwargs", '{"frame_skip": 2.5}'],
     "gym.kwargs: frame_skip of Reacher-v5: expected an integer >= 1, got 2.5"),
    (["gym:Reacher-v5", "--init", "zero", "--gym.kwargs", '{"frame_skip": -1}'],
     "gym.kwargs: frame_skip of Reacher-v5: expected an integer >= 1, got -1"),
    (["gym:Reacher-v5", "--init", "zero", "--gym.kwargs", '{"render_mode": "human"}'],
     "gym.kwargs: render_mode 'human': expected null or \"rgb_array\""),
    (["gym:Reacher-v5", "--init", "zero", "--gym.kwargs", '{"xml_file": "/nonexist.xml"}'],
     "gym.kwargs: Reacher-v5 does not take {'xml_file': '/nonexist.xml'}: OSError: File /nonexist.xml does not"),
])
def test_bad_gym_input_is_one_line_naming_the_option(tmp_path, capsys, argv, message):
    assert main(["--quiet", "train", *argv, "--iterations", "1", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "r").exists()


def test_gym_settings_decide_the_run_digest():
    from gpskit.experiment.config import config_digest, to_dict

    a = to_dict(RunConfig(task="gym:Reacher-v5"))
    b = to_dict(RunConfig(task="gym:Reacher-v5", gym=type(RunConfig().gym)(seeds="1")))
    assert config_digest(a) != config_digest(b)
    # Other tasks ignore the section.
    p, q = to_dict(RunConfig()), to_dict(RunConfig(gym=type(RunConfig().gym)(seeds="1")))
    assert config_digest(p) == config_digest(q)


def _bench_gym():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_gym.py"
    spec = importlib.util.spec_from_file_location("bench_gym", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_bench_gym_scores_the_pendulum_by_falls_and_the_others_by_distance(capsys):
    bench = _bench_gym()
    up = {"return_noiseless": 1000.0, "distance_noiseless": 0.15}
    fell = {"return_noiseless": 999.0, "distance_noiseless": 0.01}
    assert not bench.missed("InvertedPendulum-v5", up) and bench.missed("InvertedPendulum-v5", fell)
    assert bench.missed("Reacher-v5", up) and not bench.missed("Reacher-v5", fell)
    assert "restart" in bench.ENV_ARGS["InvertedPendulum-v5"]
    # A tiny run end to end: 30-step episodes never reach the full return of 1000, so the one
    # pair and both noisy rollouts count as falls.
    assert bench.main(["--env", "InvertedPendulum-v5", "--reset-seeds", "3", "--noise-seeds", "0",
                       "--eval-samples", "2", "--", "--iterations", "1", "--samples", "2", "--gym.steps", "30"]) == 0
    text = capsys.readouterr().out
    row = next(line for line in text.splitlines() if line.startswith("| LQR-FLM |"))
    assert "| falls before step 1000 |" in text and row.endswith(" s |") and "| 1/1 | 2 |" in row
    assert "noisy rollouts that fall before the episode's end: 2/2" in text
