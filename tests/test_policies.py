"""Gaussian MLP policies: supervised fitting, normalisation, linearisation, files and bad input."""

import json
import struct

import numpy as np
import pytest
import torch

from gpskit.policies import (GaussianPolicy, PolicyError, PolicyPrior, PolicySpec, check_layout, fit_policy,
                             fit_policy_linearization, linearize_policy, perturbed_states, teacher_targets,
                             weighted_loss)

torch.set_num_threads(1)


def linear_teacher(rng, T=20, dX=4, dU=2, N=30):
    """A time-invariant linear-Gaussian controller and states to evaluate it on."""
    K = 0.5 * rng.standard_normal((dU, dX))
    k = rng.standard_normal(dU)
    C = np.array([[0.2, 0.05], [0.05, 0.1]])
    X = rng.standard_normal((N, T, dX))
    m, P = teacher_targets(np.tile(K, (T, 1, 1)), np.tile(k, (T, 1)), np.tile(C, (T, 1, 1)), X)
    return K, k, C, X, m, P


def test_fit_recovers_a_linear_gaussian_controller():
    rng = np.random.default_rng(0)
    K, k, C, X, m, P = linear_teacher(rng)
    policy = GaussianPolicy(PolicySpec(4, 2, hidden_layers=1, hidden_units=40), seed=0)
    res = fit_policy(policy, X, m, P, epochs=200, lr=1e-2, seed=1)
    assert res.loss_after < 1e-3 * res.loss_before
    # Stated tolerance: on 200 held-out states of the training distribution the mean action is
    # within 0.05 of the teacher's everywhere (the teacher's actions have a spread of ~1.2) and the
    # mean Jacobian within 0.01 of the gains ...
    Xt = rng.standard_normal((200, 4))
    assert np.abs(policy.mean(Xt) - (Xt @ K.T + k)).max() < 0.05
    _, J = policy.jacobian(Xt[:50])
    assert np.abs(J.mean(axis=0) - K).max() < 0.01
    # ... and the covariance is the teacher's exactly (closed form: the inverse mean precision).
    np.testing.assert_allclose(policy.covariance, C, rtol=1e-10)


def test_fit_weights_points_by_precision():
    """Two teachers disagree on the same observations; the precise one wins the mean, and the
    covariance is the inverse of the mean precision."""
    rng = np.random.default_rng(1)
    O = rng.uniform(-1, 1, size=(400, 1))
    U = np.concatenate([np.full((200, 1), 1.0), np.full((200, 1), -1.0)])
    O = np.concatenate([O[:200], O[:200]])
    P = np.concatenate([np.full((200, 1, 1), 100.0), np.full((200, 1, 1), 1.0)])
    policy = GaussianPolicy(PolicySpec(1, 1, hidden_layers=0), seed=0)
    fit_policy(policy, O, U, P, epochs=300, lr=1e-2, seed=0)
    # The precision-weighted mean: (100 * 1 + 1 * -1) / 101 = 0.98.
    assert policy.mean(np.zeros((1, 1)))[0, 0] == pytest.approx(99 / 101, abs=0.02)
    assert policy.covariance[0, 0] == pytest.approx(1 / 50.5, rel=1e-10)
    # Lambda-style weights tilt it the other way.
    policy2 = GaussianPolicy(PolicySpec(1, 1, hidden_layers=0), seed=0)
    w = np.concatenate([np.full(200, 1.0), np.full(200, 1000.0)])
    fit_policy(policy2, O, U, P, w, epochs=300, lr=1e-2, seed=0)
    assert policy2.mean(np.zeros((1, 1)))[0, 0] < -0.5


def test_fit_is_deterministic_for_a_seed():
    rng = np.random.default_rng(2)
    _, _, _, X, m, P = linear_teacher(rng, N=5)
    outs = []
    for seed in (3, 3, 4):
        p = GaussianPolicy(PolicySpec(4, 2), seed=0)
        fit_policy(p, X, m, P, epochs=3, batch_size=32, seed=seed)
        outs.append(p.mean(X[0]))
    np.testing.assert_array_equal(outs[0], outs[1])
    assert not np.array_equal(outs[0], outs[2])


def test_renormalization_preserves_the_function():
    rng = np.random.default_rng(3)
    for layers in (0, 1, 2):
        p = GaussianPolicy(PolicySpec(5, 3, hidden_layers=layers), seed=1)
        p.set_normalization(rng.standard_normal((50, 5)), rng.standard_normal((50, 3)))
        O = rng.standard_normal((10, 5))
        before = p.mean(O)
        p.set_normalization(3 + 2 * rng.standard_normal((50, 5)), 5 * rng.standard_normal((50, 3)) - 1)
        np.testing.assert_allclose(p.mean(O), before, atol=1e-12)
        assert float(p.obs_mean.abs().max()) > 1.0  # the normalisation did change


def test_checkpoint_round_trip_gives_the_same_actions(tmp_path):
    rng = np.random.default_rng(4)
    _, _, _, X, m, P = linear_teacher(rng, N=5)
    spec = PolicySpec(4, 2, hidden_layers=2, hidden_units=16, activation="tanh",
                      obs_names=("a", "b", "c", "d"), task="toy")
    policy = GaussianPolicy(spec, seed=5)
    fit_policy(policy, X, m, P, epochs=2, seed=0)
    path = policy.save(tmp_path / "p.safetensors")
    loaded = GaussianPolicy.load(path)
    assert loaded.spec == spec
    noise = rng.standard_normal(2)
    for t in range(3):
        o = X[0, t]
        np.testing.assert_array_equal(loaded.act(t, o, noise), policy.act(t, o, noise))
    np.testing.assert_array_equal(loaded.covariance, policy.covariance)
    # The same through plain arrays (an algorithm checkpoint), via an npz without pickle.
    np.savez(tmp_path / "a.npz", **policy.to_arrays())
    with np.load(tmp_path / "a.npz", allow_pickle=False) as a:
        again = GaussianPolicy.from_arrays({k: a[k] for k in a.files})
    np.testing.assert_array_equal(again.mean(X[1]), policy.mean(X[1]))
    # The file is safetensors: an 8-byte header length, then a JSON header with our metadata.
    raw = path.read_bytes()
    n = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8:8 + n])
    assert header["__metadata__"]["format"] == "gpskit-policy"


def test_load_refuses_files_that_are_not_gpskit_policies(tmp_path):
    from safetensors.torch import save_file

    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"this is not a policy at all")
    with pytest.raises(PolicyError, match="not a gpskit policy file"):
        GaussianPolicy.load(junk)
    other = tmp_path / "other.safetensors"
    save_file({"w": torch.zeros(3)}, str(other))
    with pytest.raises(PolicyError, match="not a gpskit policy"):
        GaussianPolicy.load(other)
    with pytest.raises(PolicyError, match="not found"):
        GaussianPolicy.load(tmp_path / "missing.safetensors")
    # Right metadata, wrong tensors.
    bad = tmp_path / "bad.safetensors"
    save_file({"w": torch.zeros(3)}, str(bad),
              metadata={"format": "gpskit-policy", "version": "1", "spec": PolicySpec(4, 2).to_json()})
    with pytest.raises(PolicyError, match="do not fit the policy spec"):
        GaussianPolicy.load(bad)


def test_a_changed_weight_or_a_huge_spec_is_refused(tmp_path):
    """One flipped exponent bit in a weight changes the policy silently unless the file carries
    a checksum; a crafted spec must not allocate gigabytes before it is checked."""
    from safetensors.torch import load_file, save_file

    policy = GaussianPolicy(PolicySpec(4, 2))
    path = policy.save(tmp_path / "p.safetensors")
    raw = bytearray(path.read_bytes())
    n = struct.unpack("<Q", raw[:8])[0]
    raw[8 + n + 3] ^= 0x40                     # the exponent byte of the first float32 weight
    path.write_bytes(bytes(raw))
    with pytest.raises(PolicyError, match="do not match the checksum"):
        GaussianPolicy.load(path)
    with pytest.raises(PolicyError, match="beyond the"):
        PolicySpec(4, 2, hidden_units=2_000_000_000)
    # Files of format version 1 (no checksum) still load.
    good = policy.save(tmp_path / "g.safetensors")
    old = tmp_path / "v1.safetensors"
    save_file(load_file(str(good)), str(old),
              metadata={"format": "gpskit-policy", "version": "1", "spec": policy.spec.to_json()})
    np.testing.assert_array_equal(GaussianPolicy.load(old).mean(np.zeros(4)), policy.mean(np.zeros(4)))


def test_layout_and_task_mismatches_are_refused():
    spec = PolicySpec(3, 1, obs_names=("q0", "q1", "tip_x"), task="hole2d")
    check_layout(spec, ["q0", "q1", "tip_x"], "hole2d")
    with pytest.raises(PolicyError, match="observation layout mismatch.*3 entries, the task gives 4"):
        check_layout(spec, ["q0", "q1", "tip_x", "hole_x"], "hole2d")
    with pytest.raises(PolicyError, match="entry 2 is 'tip_x' for the policy and 'hole_x'"):
        check_layout(spec, ["q0", "q1", "hole_x"], "hole2d")
    with pytest.raises(PolicyError, match="trained on task 'hole2d', not 'hole3d'"):
        check_layout(spec, ["q0", "q1", "tip_x"], "hole3d")
    with pytest.raises(PolicyError, match="observation: expected shape"):
        GaussianPolicy(spec).mean(np.zeros(4))
    with pytest.raises(PolicyError, match="activation"):
        PolicySpec(3, 1, activation="sigmoid")
    with pytest.raises(PolicyError, match="obs_names: expected 3 names"):
        PolicySpec(3, 1, obs_names=("a",))


def test_jacobian_linearization_of_a_linear_policy_is_exact():
    """A 0-hidden-layer policy on o = x[obs_index]: K_t has its weights in the observed columns
    and zeros in the hidden ones."""
    rng = np.random.default_rng(6)
    policy = GaussianPolicy(PolicySpec(3, 2, hidden_layers=0), seed=2)
    policy.set_normalization(rng.standard_normal((20, 3)), rng.standard_normal((20, 2)))
    obs_index = np.array([0, 2, 3])
    X = rng.standard_normal((4, 6, 5))
    lin = linearize_policy(policy, X, X[..., obs_index], obs_index)
    W = policy.net[0].weight.detach().numpy() * (policy.act_scale.numpy()[:, None] / policy.obs_scale.numpy()[None])
    np.testing.assert_allclose(lin.K[:, :, obs_index], np.broadcast_to(W, (6, 2, 3)), atol=1e-12)
    np.testing.assert_array_equal(lin.K[:, :, [1, 4]], 0.0)
    np.testing.assert_allclose(np.einsum("tux,ntx->ntu", lin.K, X) + lin.k, policy.mean(X[..., obs_index]),
                               atol=1e-12)
    np.testing.assert_allclose(lin.covar, np.broadcast_to(policy.covariance, (6, 2, 2)))


def test_prior_linearization_recovers_linear_actions_and_handles_few_samples():
    rng = np.random.default_rng(7)
    T, dX, dU = 8, 6, 2
    K = np.tile(rng.standard_normal((dU, dX)), (T, 1, 1))
    k = np.tile(rng.standard_normal(dU), (T, 1))
    X = rng.standard_normal((40, T, dX))
    U = np.einsum("tux,ntx->ntu", K, X) + k
    Sigma = 0.3 * np.eye(dU)
    lin = fit_policy_linearization(X, U, Sigma, regularization=1e-9)
    np.testing.assert_allclose(lin.K, K, atol=1e-5)
    np.testing.assert_allclose(lin.covar, np.broadcast_to(Sigma, (T, dU, dU)), rtol=0, atol=1e-15)
    # 3 samples in 6 dimensions: without the prior the fit is only the ridge; with a prior fitted
    # on many (x, u) pairs of the same map it is close to the truth.
    prior = PolicyPrior(max_clusters=2, min_points_per_cluster=40).update(X, U)
    few = fit_policy_linearization(X[:3], U[:3], Sigma, prior=prior)
    assert np.abs(few.K - K).max() < 0.1 * np.abs(K).max()
    state = prior.state_dict()
    again = PolicyPrior().load_state_dict(state)
    np.testing.assert_array_equal(fit_policy_linearization(X[:3], U[:3], Sigma, prior=again).K, few.K)


def test_prior_linearization_covariance_is_the_policys_even_when_the_mean_is_not_linear():
    # A nonlinear mean leaves residuals in the per-step linear fit; they are approximation error,
    # not policy noise, so the linearisation's covariance stays the policy's (with and without
    # the prior). Adding them made MDGPS's controllers and policy noisier every iteration.
    rng = np.random.default_rng(8)
    T, dX, dU = 5, 3, 2
    X = rng.standard_normal((30, T, dX))
    U = np.stack([np.sin(3 * X[..., 0]), X[..., 1] ** 2], axis=-1)
    Sigma = np.array([[0.2, 0.05], [0.05, 0.1]])
    for prior in (None, PolicyPrior(max_clusters=2, min_points_per_cluster=20).update(X, U)):
        lin = fit_policy_linearization(X, U, Sigma, prior=prior)
        np.testing.assert_allclose(lin.covar, np.broadcast_to(Sigma, (T, dU, dU)), rtol=0, atol=1e-15)


def test_fit_refuses_bad_input():
    p = GaussianPolicy(PolicySpec(2, 1))
    with pytest.raises(PolicyError, match="as many target actions"):
        fit_policy(p, np.zeros((5, 2)), np.zeros((4, 1)), np.ones((5, 1, 1)))
    with pytest.raises(PolicyError, match="NaN"):
        fit_policy(p, np.full((5, 2), np.nan), np.zeros((5, 1)), np.ones((5, 1, 1)))
    with pytest.raises(PolicyError, match="non-negative weights"):
        weighted_loss(p, np.zeros((5, 2)), np.zeros((5, 1)), np.ones((5, 1, 1)), -np.ones(5))


def test_perturbed_states_move_only_the_given_entries_by_their_spread():
    rng = np.random.default_rng(0)
    X = rng.standard_normal((6, 5, 4)) * np.array([1.0, 0.1, 3.0, 2.0])
    Xa = perturbed_states(X, [0, 1], 400, 0.5, np.random.default_rng(1))
    assert Xa.shape == (401 * 6, 5, 4)
    np.testing.assert_array_equal(Xa[:6], X)                      # the states themselves first
    d = (Xa[6:].reshape(400, 6, 5, 4) - X)
    np.testing.assert_array_equal(d[..., 2:], 0.0)                # entries outside the index stay
    # Monte-Carlo: the perturbation's std is 0.5 x the per-step spread of the rollouts.
    ratio = d[..., :2].std(axis=(0, 1)) / (0.5 * X[..., :2].std(axis=0))
    assert np.all(np.abs(ratio - 1) < 0.1)
    with pytest.raises(ValueError, match="copies"):
        perturbed_states(X, [0], -1, 1.0, rng)
    with pytest.raises(ValueError, match="scale"):
        perturbed_states(X, [0], 2, 0.0, rng)


def test_perturbed_states_teach_the_policy_the_teachers_gains():
    """Five rollouts close together along a curve, labelled by a linear controller with strong
    feedback: at the S-step's default budget the fitted policy's Jacobian falls far short of
    the gains; with perturbed copies of the states it comes much closer."""
    rng = np.random.default_rng(0)
    N, T, dU = 5, 100, 3
    t = np.arange(T) / T
    curve = np.stack([np.cos(3 * t), np.sin(3 * t), t, 0.5 * t, t**2, np.cos(5 * t), np.sin(2 * t),
                      np.ones(T)], axis=1)                      # the last entry is not observed
    X = curve + 0.02 * rng.standard_normal((N, T, 8))
    X[..., -1] = 1.0
    obs = np.arange(7)
    K = 5 * rng.standard_normal((dU, 8))
    Kt, kt = np.tile(K, (T, 1, 1)), -curve @ K.T + np.sin(4 * t)[:, None]
    C = np.tile(0.1 * np.eye(dU), (T, 1, 1))
    errors = []
    for copies in (0, 4):
        Xa = perturbed_states(X, obs, copies, 1.0, np.random.default_rng(1))
        m, P = teacher_targets(Kt, kt, C, Xa)
        policy = GaussianPolicy(PolicySpec(7, dU, hidden_layers=1, hidden_units=40), seed=0)
        fit_policy(policy, Xa[..., obs], m, P, epochs=100, seed=0)
        J = linearize_policy(policy, X, X[..., obs], obs).K[:, :, obs]
        errors.append(np.linalg.norm(J - K[:, obs], axis=(1, 2)).mean() / np.linalg.norm(K[:, obs]))
    plain, augmented = errors
    assert plain > 0.9 and augmented < 0.8 * plain
