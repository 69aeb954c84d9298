"""GPS and MDGPS: the trajectory step with the policy term, the dual update, a toy run, the hole
tasks' observation, checkpoints and resume, the CLI and bad input."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from helpers import explosive_dynamics, random_controller, random_cost, random_dynamics

from gpskit.algorithms.gps import GPS, GPSConfig, PolicyFitConfig, dual_update, guided_step, policy_trajectory_kl
from gpskit.algorithms.mdgps import MDGPSConfig
from gpskit.cli import main
from gpskit.experiment.runner import Run, sample_seeds
from gpskit.experiment.storage import RunDirError, load_npz, read_csv, save_npz
from gpskit.policies import GaussianPolicy
from gpskit.sampling import Sampler, rollout
from gpskit.tasks.hole import Hole2D, Hole3D
from gpskit.tasks.peg import Peg2D
from gpskit.tasks.toy import PointMass
from gpskit.trajopt import (EtaSearchError, TrajectoryStepConfig, forward_pass, init_pd, kl_constrained_update,
                            policy_constrained_update, trajectory_kl)

torch.set_num_threads(1)
TIMING = ("time_sampling", "time_update")
SMALL = ["--gps.epochs", "5", "--gps.hidden-units", "8"]
SMALL_MD = ["--mdgps.epochs", "5", "--mdgps.hidden-units", "8"]


def test_dual_update_moves_lambda_towards_the_constraint():
    lam = np.array([1.0, 1.0, 1.0, 1e-6])
    kl = np.array([2.0, 0.5, 0.0, 0.0])
    new = dual_update(lam, kl, step=0.5)
    # Gradient ascent on the dual: the gradient is the KL, so lambda grows where policy and
    # trajectory disagree, in proportion, and stays where they agree.
    np.testing.assert_allclose(new, [2.0, 1.25, 1.0, 1e-6])
    # With a KL target lambda falls where the KL is below it, never below the clip.
    new = dual_update(lam, kl, step=0.5, target=1.0, lo=0.1)
    np.testing.assert_allclose(new, [1.5, 0.75, 0.5, 0.1])


def test_trajectory_step_with_the_policy_term():
    rng = np.random.default_rng(0)
    T, dX, dU = 12, 4, 2
    dyn, prev = random_dynamics(rng, T, dX, dU), random_controller(rng, T, dX, dU)
    cost, pol = random_cost(rng, T, dX, dU), random_controller(rng, T, dX, dU)
    bound = 3.0
    # lambda = 0 is exactly the LQR-FLM update.
    ref = kl_constrained_update(dyn, cost, prev, bound)
    got = policy_constrained_update(dyn, cost, prev, pol, 0.0, bound)
    np.testing.assert_allclose(got.controller.K, ref.controller.K, atol=1e-10)
    np.testing.assert_allclose(got.controller.covar, ref.controller.covar, atol=1e-10)
    # Larger multipliers pull the new controller towards the policy while the step bound holds.
    kls = []
    for lam in (0.0, 1.0, 10.0, 100.0):
        upd = policy_constrained_update(dyn, cost, prev, pol, lam, bound)
        assert upd.converged and upd.kl <= 1.1 * bound
        mu, sigma = forward_pass(upd.controller, dyn)
        kls.append(trajectory_kl(upd.controller, pol, mu, sigma))
    assert all(a > b for a, b in zip(kls, kls[1:])), kls
    # A huge multiplier makes the new controller (nearly) the linearised policy's projection: its
    # covariance tends to the policy's.
    upd = policy_constrained_update(dyn, cost, prev, pol, 1e6, 1e3)
    np.testing.assert_allclose(upd.controller.covar, pol.covar, rtol=1e-3)


def toy_gps(iterations, seed=0, **kw):
    task = PointMass(T=30, starts=((1.0, -0.8), (-0.9, 0.7), (0.5, 0.9)))
    cfg = GPSConfig(policy=PolicyFitConfig(epochs=20, hidden_units=20), **kw)
    algo = GPS(cfg, task)
    ctrls = [init_pd(task.x0(c), task.q_index, task.qdot_index, task.T) for c in range(task.n_conditions)]
    state = algo.init_state(ctrls, seed)
    sampler = Sampler(lambda: task)
    rows = []
    for it in range(iterations):
        batches = [sampler.sample(a, c, sample_seeds(seed, it, c, 5)) for c, a in enumerate(algo.actors(state))]
        state, row = algo.iteration(state, batches)
        rows.append(row)
    return task, algo, state, rows


def test_gps_policy_trajectory_kl_falls_on_the_toy_task():
    task, algo, state, rows = toy_gps(8, init_lambda=0.1, lambda_step=1.0)
    kl = [r["policy_kl"] for r in rows]
    lam = [r["lambda"] for r in rows]
    # The multipliers only grow (the exact constraint), and the policy-trajectory KL after the
    # policy step falls: the last iterations are well below the first ones.
    assert all(b >= a for a, b in zip(lam, lam[1:]))
    assert np.mean(kl[-2:]) < 0.5 * np.mean(kl[1:3]), kl
    # Meanwhile the controllers learn the task: the samples end much closer to the target.
    assert rows[-1]["distance"] < 0.5 * rows[0]["distance"]
    # And the policy (on observations) does what the controllers do.
    d = [rollout(task, state.policy, c, None, noisy=False, observe=True).distance for c in range(3)]
    assert np.mean(d) < 0.5 * rows[0]["distance"]
    # policy_trajectory_kl is a KL: zero for the policy against itself made linear-Gaussian.
    b = Sampler(lambda: task).sample(state.conditions[0].controller, 0, [1, 2])
    from gpskit.policies import linearize_policy

    lin = linearize_policy(state.policy, b.X, b.O, np.arange(4))
    assert policy_trajectory_kl(state.policy, lin, b.X, b.O).min() > -1e-9


def test_hole_tasks_hide_the_hole_from_the_policy():
    for cls, n in ((Hole2D, 1), (Hole3D, 2)):
        task = cls()
        assert task.n_conditions == 4 and len(task.hole_index) == n
        assert task.dX == task.dO + n
        assert not any("hole" in name for name in task.observation_names)
        assert all(np.isin(task.hole_index, task.observation_index, invert=True))
        # The state says which hole it is; the observation, identical for every hole, does not.
        x0 = [task.reset(c) for c in range(4)]
        assert len({tuple(x[task.hole_index]) for x, _ in x0}) == 4
        assert all(np.array_equal(o, x0[0][1]) for _, o in x0)

        class Spy:
            inputs = []

            def act(self, t, o, noise=None):
                self.inputs.append(np.array(o))
                return np.zeros(task.dU)

        spy = Spy()
        traj = rollout(task, spy, 1, None, noisy=False, observe=True)
        assert {len(o) for o in spy.inputs} == {task.dO}
        np.testing.assert_array_equal(np.array(spy.inputs), traj.X[:len(spy.inputs), task.observation_index])
        # A policy for the task is built on the observation layout, without the hole.
        algo = GPS(GPSConfig(), task)
        policy = algo.new_policy(0)
        assert policy.dO == task.dO and policy.spec.obs_names == tuple(task.observation_names)
        task.close()


def test_held_out_holes_are_drawn_from_the_region():
    t2 = Hole2D()
    h = t2.sample_holes(200, 0)
    assert h.shape == (200, 1) and t2.in_region(h).all()
    assert h.min() < 0.82 and h.max() > 1.18
    t3 = Hole3D()
    h3 = t3.sample_holes(300, 1)
    r = np.linalg.norm(h3 - np.array([1.2, 0.0]), axis=1)
    assert r.max() <= 0.1 and (r > 0.07).mean() > 0.3   # uniform on the disc, not bunched at its centre
    assert not np.isin(h, np.array(Hole2D.TRAIN_HOLES)).any()
    held = t2.with_holes(h[:3])
    assert held.n_conditions == 3 and np.array_equal(held.holes, h[:3])
    np.testing.assert_array_equal(held.q0(0), t2.q0(0))
    with pytest.raises(ValueError, match="holes: expected shape"):
        Hole3D(holes=[1.0, 2.0, 3.0])


def test_hole_tasks_let_the_peg_slide_along_the_surface():
    """The hole tasks' low friction reaches the contacts: a peg standing on the floor, pressed down
    five times harder than it is pushed sideways, stays put at the plain peg tasks' friction (0.5)
    and slides along the surface at the hole tasks' default (0.05)."""
    import mujoco

    from tests.test_peg_tasks import vertical_pose

    base = Hole2D(holes=[1.2])
    assert base.friction == Hole2D.FRICTION == 0.05
    q = vertical_pose(base, [0.6, -0.002], base.inserted_pose(0))   # resting on the floor
    moved = {}
    for friction in (0.5, Hole2D.FRICTION):
        task = Hole2D(holes=[1.2], q0=q, friction=friction)
        task.reset(0)
        assert task.data.ncon > 0 and all(task.data.contact[i].friction[0] == friction for i in range(task.data.ncon))

        class Press:
            def act(self, t, o, noise=None):
                J = np.zeros((3, task.model.nv))
                mujoco.mj_jacSite(task.model, task.data, J, None, task.model.site("tip").id)
                return J[[0, 2]].T @ np.array([1.0, -5.0])   # tip force: 1 right, 5 down

        traj = rollout(task, Press(), 0, None, noisy=False)
        moved[friction] = traj.X[20, task.tip_index[0]] - traj.X[0, task.tip_index[0]]
        task.close()
    assert abs(moved[0.5]) < 0.01 and moved[Hole2D.FRICTION] > 0.3
    assert Hole2D(friction=0.2).with_holes([0.9]).friction == 0.2
    assert Hole3D(friction=0.2).with_holes([[1.2, 0.0]]).model.geom_friction[-1, 0] == 0.2
    for bad in (0.0, -1.0, float("nan"), "low", True):
        with pytest.raises(ValueError, match=r"friction: expected a number in \(0, 2\]"):
            Hole2D(friction=bad)


def test_hole_tasks_bevel_the_mouth_so_an_offset_peg_slides_in():
    """A vertical peg set 0.03 off the hole's centre (its edge 0.02 past the mouth's edge) and
    pressed straight down (a tip force of 2) rests on the rim of a sharp mouth and slides into a
    bevelled one; the
    surface heights along a line across the mouth are the bevel's slope, in 2D and 3D."""
    import mujoco

    from tests.test_peg_tasks import vertical_pose

    assert Hole2D.CHAMFER == Hole3D.CHAMFER == 0.03 and Peg2D.chamfer == 0.0
    depth = {}
    for chamfer in (0.0, 0.03):
        task = Hole2D(holes=[1.0], chamfer=chamfer)
        q = vertical_pose(task, [1.03, 0.001], task.inserted_pose(0))
        task = Hole2D(holes=[1.0], q0=q, chamfer=chamfer)

        class Press:
            def act(self, t, o, noise=None):
                J = np.zeros((3, task.model.nv))
                mujoco.mj_jacSite(task.model, task.data, J, None, task.model.site("tip").id)
                return J[[0, 2]].T @ np.array([0.0, -2.0])   # tip force: 2 down

        traj = rollout(task, Press(), 0, None, noisy=False)
        depth[chamfer] = traj.X[-1, task.tip_index[1]]
    assert depth[0.0] > -0.02 and depth[0.03] < -0.3

    def surface(task, dx, dy=0.0):
        task.reset(0)
        start = task.hole_position(0) + np.array([dx, dy, 0.0])
        start[2] = 1.0
        geom = np.array([-1], dtype=np.int32)
        return 1.0 - mujoco.mj_ray(task.model, task.data, start, np.array([0.0, 0.0, -1.0]), None, 1, -1, geom)

    for task in (Hole2D(holes=[1.0]), Hole3D(holes=[[1.2, 0.0]])):
        for dx, z in ((-0.12, 0.0), (-0.075, -0.015), (-0.0605, -0.0295), (0.0, -0.5), (0.075, -0.015), (0.1, 0.0)):
            assert surface(task, dx) == pytest.approx(z, abs=1e-9)
        assert task.with_holes(task.holes).chamfer == 0.03
        np.testing.assert_allclose(task.model.geom_friction[task.model.geom_contype > 0, 0], task.friction)
    hole3d = Hole3D(holes=[[1.2, 0.0]])
    for dy, z in ((0.075, -0.015), (-0.075, -0.015), (0.2, 0.0)):
        assert surface(hole3d, 0.0, dy) == pytest.approx(z, abs=1e-9)
    # hole2d starts with the peg upright, its tip at (0.50, 0.30), left of the region [0.8, 1.2].
    x0 = Hole2D().x0(0)
    task = Hole2D()
    np.testing.assert_allclose(x0[task.tip_index], [0.5, 0.3], atol=1e-3)
    np.testing.assert_allclose(x0[task.point_index] - x0[task.tip_index], [0.0, 0.2], atol=1e-3)
    # The outline the plots draw follows the bevel.
    np.testing.assert_allclose(Hole2D(holes=[1.0]).outline(0)[0][1:7],
                               [[0.91, 0], [0.94, -0.03], [0.94, -0.5], [1.06, -0.5], [1.06, -0.03], [1.09, 0]])
    for bad in (-0.01, 0.06, float("nan"), "wide", True):
        with pytest.raises(ValueError, match=r"chamfer: expected a number in \[0, 0.05\]"):
            Hole2D(chamfer=bad)


def test_gps_and_mdgps_configs_refuse_bad_values():
    with pytest.raises(ValueError, match="lambda_step"):
        GPSConfig(lambda_step=-1.0)
    with pytest.raises(ValueError, match="init_lambda"):
        GPSConfig(init_lambda=1e9)
    with pytest.raises(ValueError, match="activation"):
        PolicyFitConfig(activation="sigmoid")
    with pytest.raises(ValueError, match="linearization"):
        MDGPSConfig(linearization="exact")
    with pytest.raises(ValueError, match="hidden_layers"):
        PolicyFitConfig(hidden_layers=-1)
    with pytest.raises(ValueError, match="policy_samples"):
        MDGPSConfig(policy_samples=-1)
    with pytest.raises(ValueError, match="augment"):
        MDGPSConfig(augment=-1)
    with pytest.raises(ValueError, match="augment_scale"):
        MDGPSConfig(augment=2, augment_scale=0.0)
    with pytest.raises(ValueError, match="policy_samples: must be 0 with sample_policy"):
        MDGPSConfig(policy_samples=2, sample_policy=True)
    with pytest.raises(ValueError, match="policy_samples"):
        GPSConfig(policy_samples=-1)
    with pytest.raises(ValueError, match="policy_samples: must be 0 with sample_policy"):
        GPSConfig(policy_samples=2, sample_policy=True)


@pytest.mark.parametrize("algo, small", [("gps", SMALL), ("mdgps", SMALL_MD)])
def test_policy_samples_are_rollouts_of_the_policy_on_observations(tmp_path, monkeypatch, algo, small):
    """DAgger-style extra rollouts (GPS and MDGPS): drawn by the policy of the iteration (on
    observations, seeded apart from the controllers' rollouts), saved beside them, counted as real
    samples, and part of the policy step's training set."""
    run_dir = tmp_path / "r"
    assert main(["--quiet", "train", "hole2d", "--algo", algo, "--iterations", "1", "--samples", "2",
                 f"--{algo}.policy-samples", "3", "--out", str(run_dir)] + small) == 0
    run = Run.load(run_dir)
    policy_1 = GaussianPolicy.from_arrays(run.algo.policy(run.state).to_arrays())
    # Iteration 0 has no extra rollouts (the policy is not fitted yet).
    arrays0, _ = load_npz(run_dir / "samples" / "iter_0000.npz")
    assert sorted(arrays0) == [f"cond{c}" for c in range(4)]
    assert main(["--quiet", "resume", str(run_dir), "--iterations", "2"]) == 0
    arrays1, _ = load_npz(run_dir / "samples" / "iter_0001.npz")
    assert sorted(k for k in arrays1 if k.startswith("extra")) == [f"extra{c}" for c in range(4)]
    task = Hole2D()
    for c in range(4):
        e = arrays1[f"extra{c}"]
        assert e["X"].shape == (3, task.T, task.dX)
        assert list(e["seeds"]) == sample_seeds(0, 1, c, 3, stream=1) != sample_seeds(0, 1, c, 3)
        # The same rollout replayed with the policy after iteration 0, acting on observations.
        tr = rollout(task, policy_1, c, int(e["seeds"][0]), observe=True)
        np.testing.assert_allclose(tr.X, e["X"][0], atol=1e-12)
        assert (tr.X[:, task.hole_index] == task.holes[c]).all()
    rows = read_csv(run_dir / "metrics.csv")
    assert [r["samples"] for r in rows] == [8, 8 + 8 + 12]
    assert rows[1]["policy_distance"] == pytest.approx(
        np.mean([arrays1[f"extra{c}"]["distance"] for c in range(4)]))
    # Each condition's dynamics prior saw both iterations' controller rollouts and the extras.
    assert [p.n_trajectories for p in Run.load(run_dir).state.priors] == [2 + 2 + 3] * 4
    # The S-step's training set: per condition the controllers' samples and the extra rollouts,
    # labelled by the new local controller.
    import gpskit.algorithms.gps as gps_module
    import gpskit.algorithms.mdgps as mdgps_module

    module = gps_module if algo == "gps" else mdgps_module
    seen = {}

    def capture(cfg, policy, batches, controllers, weights, seed, limits=None):
        seen["batches"], seen["teachers"], seen["weights"] = batches, controllers, weights
        return real_train(cfg, policy, batches, controllers, weights, seed, limits)

    real_train = module.train_policy
    monkeypatch.setattr(module, "train_policy", capture)
    run = Run.load(run_dir)
    run.train(3, progress=False)
    arrays2, _ = load_npz(run_dir / "samples" / "iter_0002.npz")
    assert len(seen["batches"]) == 4
    for c in range(4):
        np.testing.assert_array_equal(seen["batches"][c].X, np.concatenate([arrays2[f"cond{c}"]["X"],
                                                                            arrays2[f"extra{c}"]["X"]]))
        np.testing.assert_array_equal(seen["batches"][c].O, seen["batches"][c].X[..., task.observation_index])
        assert seen["teachers"][c] is run.state.conditions[c].controller
        if algo == "gps":  # weighted by the lambda the policy step was run with (before the dual step)
            assert seen["weights"][c].shape == (task.T,)


def test_mdgps_augment_adds_perturbed_copies_that_keep_the_hole(tmp_path, monkeypatch):
    """augment = 2: the S-step trains on each condition's states and two perturbed copies; the
    hole entries (not observed) stay at the condition's hole."""
    import gpskit.algorithms.mdgps as mdgps_module

    seen = {}
    real_train = mdgps_module.train_policy

    def capture(cfg, policy, batches, controllers, weights, seed, limits=None):
        seen["batches"] = batches
        return real_train(cfg, policy, batches, controllers, weights, seed, limits)

    monkeypatch.setattr(mdgps_module, "train_policy", capture)
    run_dir = tmp_path / "r"
    assert main(["--quiet", "train", "hole2d", "--algo", "mdgps", "--iterations", "1", "--samples", "2",
                 "--mdgps.augment", "2", "--out", str(run_dir)] + SMALL_MD) == 0
    arrays, _ = load_npz(run_dir / "samples" / "iter_0000.npz")
    task = Hole2D()
    for c, b in enumerate(seen["batches"]):
        X = arrays[f"cond{c}"]["X"]
        assert b.X.shape == (3 * 2, task.T, task.dX)
        np.testing.assert_array_equal(b.X[:2], X)
        obs = task.observation_index
        assert not np.allclose(b.X[2:, 1:, obs], np.concatenate([X, X])[:, 1:, obs])
        assert (b.X[..., task.hole_index] == task.holes[c]).all()
        np.testing.assert_array_equal(b.O, b.X[..., task.observation_index])


def strip(rows):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


@pytest.mark.parametrize("algo, small", [("gps", SMALL), ("gps", SMALL + ["--gps.policy-samples", "2"]),
                                         ("mdgps", SMALL_MD),
                                         ("mdgps", SMALL_MD + ["--mdgps.policy-samples", "2",
                                                               "--mdgps.augment", "2"])])
def test_cli_smoke_and_exact_resume(tmp_path, algo, small, capsys):
    full, part = tmp_path / "full", tmp_path / "part"
    args = ["--quiet", "train", "pointmass", "--algo", algo, "--samples", "3"] + small
    assert main(args + ["--iterations", "3", "--out", str(full)]) == 0
    # Stop after 2 iterations, then resume to 3: the same metrics and the same policy weights.
    assert main(args + ["--iterations", "2", "--out", str(part)]) == 0
    assert main(["--quiet", "resume", str(part), "--iterations", "3"]) == 0
    a, b = read_csv(full / "metrics.csv"), read_csv(part / "metrics.csv")
    assert strip(a) == strip(b) and len(a) == 3
    assert "policy_kl" in a[0]
    sa, _ = load_npz(full / "checkpoint.npz")
    sb, _ = load_npz(part / "checkpoint.npz")
    for k, v in sa["state"]["policy"].items():
        np.testing.assert_array_equal(v, sb["state"]["policy"][k])
    # eval: the policy's numbers, and the policy as a standalone file that acts like the run's.
    assert main(["--quiet", "eval", str(full), "--samples", "2"]) == 0
    ev = json.loads((full / "eval.json").read_text())
    assert 0.0 <= ev["policy"]["success_rate"] <= 1.0 and len(ev["policy"]["distances"]) == 1
    run = Run.load(full)
    policy = GaussianPolicy.load(full / "policy.safetensors")
    o = np.array([0.3, -0.2, 0.1, 0.0])
    np.testing.assert_array_equal(policy.act(0, o), run.algo.policy(run.state).act(0, o))
    assert main(["--quiet", "eval", str(full), "--policy", str(full / "policy.safetensors")]) == 0


def test_cli_bad_input(tmp_path, capsys):
    run = tmp_path / "r"
    assert main(["--quiet", "train", "pointmass", "--algo", "gps", "--iterations", "1", "--samples", "2",
                 "--out", str(run)] + SMALL) == 0
    capsys.readouterr()
    # A file that is not a policy.
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x00" * 64)
    assert main(["--quiet", "eval", str(run), "--policy", str(junk)]) == 2
    assert "not a gpskit policy" in capsys.readouterr().err
    # A policy for another task.
    other = GaussianPolicy(GPS(GPSConfig(), Hole2D()).new_policy(0).spec)
    other.save(tmp_path / "hole2d.safetensors")
    assert main(["--quiet", "eval", str(run), "--policy", str(tmp_path / "hole2d.safetensors")]) == 2
    assert "trained on task 'hole2d', not 'pointmass'" in capsys.readouterr().err
    # --holes on a task without a hole region, and a run that learns no policy.
    assert main(["--quiet", "eval", str(run), "--holes", "3"]) == 2
    assert "no hole region" in capsys.readouterr().err
    flm = tmp_path / "flm"
    assert main(["--quiet", "train", "pointmass", "--iterations", "1", "--out", str(flm)]) == 0
    assert main(["--quiet", "eval", str(flm), "--holes", "2"]) == 2
    assert "learns no policy" in capsys.readouterr().err
    # A checkpoint whose policy has another observation layout than the task gives.
    arrays, meta = load_npz(run / "checkpoint.npz")
    spec = json.loads(str(arrays["state"]["policy"]["spec"]))
    spec["obs_names"] = ["p0", "p1", "v0", "hole_x"]
    arrays["state"]["policy"]["spec"] = np.array(json.dumps(spec))
    save_npz(run / "checkpoint.npz", arrays, meta)
    with pytest.raises(RunDirError, match="observation layout mismatch"):
        Run.load(run)
    assert main(["--quiet", "eval", str(run)]) == 2
    assert "observation layout mismatch" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize("algo, small", [("gps", SMALL), ("mdgps", SMALL_MD)])
def test_cli_hole2d_smoke(tmp_path, algo, small):
    run = tmp_path / "h"
    assert main(["--quiet", "train", "hole2d", "--algo", algo, "--iterations", "1", "--samples", "2",
                 "--out", str(run)] + small) == 0
    assert main(["--quiet", "eval", str(run), "--holes", "2", "--samples", "1"]) == 0
    ev = json.loads((run / "eval.json").read_text())
    assert len(ev["holes"]["positions"]) == 2 and Path(ev["holes"]["figure"]).is_file()
    assert Hole2D().in_region(np.array(ev["holes"]["positions"])).all()


def test_trajectory_step_keeps_the_previous_controller_when_no_eta_fits(caplog):
    """Explosive fitted dynamics (gain 2.5 per step over 40 steps): the value function outgrows
    any eta up to 1e16, so the step cannot meet a small bound; the previous controller (the limit
    eta -> inf) is kept with a warning instead of stopping the run."""
    rng = np.random.default_rng(3)
    T, dX, dU = 40, 3, 2
    dyn = explosive_dynamics(rng, T, dX, dU)
    prev, pol = random_controller(rng, T, dX, dU), random_controller(rng, T, dX, dU)
    cost = random_cost(rng, T, dX, dU)
    with pytest.raises(EtaSearchError, match="no eta") as err:
        policy_constrained_update(dyn, cost, prev, pol, 1.0, 1e-3)
    assert err.value.kl_bound == 1e-3 and err.value.evaluations > 0
    step = TrajectoryStepConfig(kl_step=1e-3 / T)
    upd = guided_step(step, dyn, cost, prev, pol, 1.0, step_mult=1.0, eta=3.0, shrink=True)
    # The previous controller itself, unshrunk: GPS counts a solved shrink only for a new one.
    assert not upd.converged and upd.controller is prev and upd.kl == 0.0 and upd.eta == 3.0
    assert upd.kl_bound == pytest.approx(1e-3) and upd.not_pd == err.value.not_pd
    assert "keeping the previous controller" in caplog.text


def test_policy_targets_are_clipped_to_the_action_limits():
    from gpskit.algorithms.gps import policy_training_set
    from gpskit.sampling import SampleBatch
    from gpskit.types import LinearGaussianController

    T, dX, dU, N = 3, 2, 1, 2
    K = np.full((T, dU, dX), 100.0)
    ctrl = LinearGaussianController(K, np.zeros((T, dU)), np.ones((T, dU, dU)))
    X = np.ones((N, T, dX))
    b = SampleBatch(X, np.zeros((N, T, dU)), X.copy(), np.zeros(N), 0, np.arange(N))
    _, U, _, _ = policy_training_set([b], [ctrl])
    assert U.max() == 200.0
    _, U, _, _ = policy_training_set([b], [ctrl], limits=(np.array([-10.0]), np.array([10.0])))
    assert U.max() == 10.0


def test_cli_select_ranks_runs_by_their_policy_on_the_training_conditions(tmp_path, capsys):
    runs = []
    for seed, iterations in ((0, 1), (1, 3), (2, 2)):
        out = tmp_path / f"s{seed}"
        assert main(["--quiet", "train", "pointmass", "--algo", "gps", "--iterations", str(iterations),
                     "--samples", "2", "--seed", str(seed), "--out", str(out)] + SMALL) == 0
        runs.append(out)
    capsys.readouterr()
    assert main(["--quiet", "select", *map(str, runs), "--out", str(tmp_path / "sel.json")]) == 0
    printed = capsys.readouterr().out
    sel = json.loads((tmp_path / "sel.json").read_text())
    # The ranking agrees with the policies' own noiseless rollouts, redone here.
    expected = []
    for path in runs:
        run = Run.load(path)
        policy = run.algo.policy(run.state)
        d = np.array([Sampler(lambda: run.task).sample(policy, c, [0], noisy=False, observe=True).distance[0]
                      for c in range(run.task.n_conditions)])
        expected.append((-int((d < 0.1).sum()), float(d.mean()), str(path), run.state.samples))
    expected.sort()
    assert [r["run"] for r in sel["runs"]] == [e[2] for e in expected] and sel["chosen"] == expected[0][2]
    for r, e in zip(sel["runs"], expected):
        assert r["inserted"] == -e[0] and r["mean_distance"] == pytest.approx(e[1], abs=1e-12)
    assert sel["training_samples"] == sum(e[3] for e in expected)
    assert sel["selection_samples"] == 3 * sel["runs"][0]["conditions"]
    assert f"chose {expected[0][2]}" in printed
    # A run that learns no policy, one that has not trained, and runs of different tasks.
    flm = tmp_path / "flm"
    assert main(["--quiet", "train", "pointmass", "--iterations", "1", "--out", str(flm)]) == 0
    assert main(["--quiet", "select", str(runs[0]), str(flm)]) == 2
    assert "learns no policy" in capsys.readouterr().err
    fresh = tmp_path / "fresh"
    from gpskit.experiment.config import RunConfig

    Run.create(fresh, RunConfig(task="pointmass", algo="gps", iterations=1))
    assert main(["--quiet", "select", str(fresh)]) == 2
    assert "has not finished an iteration" in capsys.readouterr().err
    hole = tmp_path / "hole"
    assert main(["--quiet", "train", "hole2d", "--algo", "gps", "--iterations", "1", "--samples", "1",
                 "--out", str(hole)] + SMALL) == 0
    capsys.readouterr()
    assert main(["--quiet", "select", str(runs[0]), str(hole)]) == 2
    assert "select compares runs of one task" in capsys.readouterr().err


def test_cli_select_refuses_a_run_given_twice(tmp_path, capsys):
    again = tmp_path / "x" / ".." / "r"
    assert main(["--quiet", "select", str(tmp_path / "r"), str(again)]) == 2
    assert capsys.readouterr().err == f"gpskit: error: {again}: given twice; select counts each run once\n"


@pytest.mark.parametrize("algo", ["gps", "mdgps"])
def test_gps_and_mdgps_take_the_solved_step_of_lqr_flm(algo):
    """The trajectory step's solved rule acts in GPS's trajectory step and MDGPS's C-step as in
    LQR-FLM: from a batch whose every rollout succeeded the stepped controller's covariance is
    solved_shrink times the plain one (same gains), the step multiplier is at most
    solved_max_step_mult, the count grows, and a batch with one failure steps as before."""
    import copy
    from dataclasses import replace

    from gpskit.algorithms.mdgps import MDGPS

    task, gps, state, _ = toy_gps(2)
    if algo == "mdgps":
        gps = MDGPS(MDGPSConfig(policy=PolicyFitConfig(epochs=20, hidden_units=20)), task)
        state = gps.init_state([c.controller for c in state.conditions], 0)
        sampler = Sampler(lambda: task)
        for it in range(2):
            batches = [sampler.sample(a, c, sample_seeds(0, it, c, 5)) for c, a in enumerate(gps.actors(state))]
            state, _ = gps.iteration(state, batches)
    state.conditions = [replace(cs, step_mult=1.8) for cs in state.conditions]
    sampler = Sampler(lambda: task)
    batches = [sampler.sample(a, c, sample_seeds(0, 9, c, 5)) for c, a in enumerate(gps.actors(state))]
    ok = [replace(b, success=np.ones(b.N, dtype=bool)) for b in batches]
    miss = [replace(b, success=np.array([True] * (b.N - 1) + [False])) for b in batches]

    def step(bs, **kw):
        cfg = gps.config
        algo_ = type(gps)(replace(cfg, step=replace(cfg.step, **kw)), task)
        new, row = algo_.iteration(copy.deepcopy(state), bs)
        return new.conditions, row

    rule = {"solved_shrink": 0.3, "solved_max_step_mult": 1.0}
    plain, plain_row = step(ok, solved_shrink=1.0, solved_max_step_mult=100.0)
    shrunk, _ = step(ok, solved_shrink=0.3, solved_max_step_mult=100.0)
    capped, capped_row = step(ok, **rule)
    missed, missed_row = step(miss, **rule)
    assert plain_row["step_mult"] > 1.0 and capped_row["step_mult"] <= 1.0
    assert missed_row["step_mult"] == plain_row["step_mult"]
    for p, s, c, m in zip(plain, shrunk, capped, missed):
        np.testing.assert_array_equal(s.controller.K, p.controller.K)
        np.testing.assert_array_equal(s.controller.covar, p.controller.covar * 0.3)
        np.testing.assert_array_equal(m.controller.covar, p.controller.covar)
        assert (p.solved_shrinks, s.solved_shrinks, c.solved_shrinks, m.solved_shrinks) == (0, 1, 1, 0)
