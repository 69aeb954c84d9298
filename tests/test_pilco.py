"""PILCO: the GP, moment matching against Monte Carlo, the expected saturating cost, and learning
on the linear-quadratic toy."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from gpskit.algorithms.pilco import PILCO, PILCOConfig  # noqa: E402
from gpskit.algorithms.pilco.algorithm import GPHyper  # noqa: E402
from gpskit.algorithms.pilco.gp import (Standardizer, _moment_match_std,  # noqa: E402
                                        _noise_std, fit_hyperparameters, log_evidence, moment_match,
                                        posterior, propagate, saturating_cost_for)
from gpskit.experiment.runner import sample_seeds  # noqa: E402
from gpskit.experiment.storage import load_npz, save_npz  # noqa: E402
from gpskit.sampling import Sampler, rollout  # noqa: E402
from lq_toy import LinearToy  # noqa: E402
from plain import log_evidence as plain_log_evidence, moment_match_std as plain_moment_match  # noqa: E402


@pytest.fixture(autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def smooth(Z):
    return np.stack([np.sin(Z[:, 0]) + 0.5 * Z[:, 1] * Z[:, 2], np.cos(Z[:, 1]) * Z[:, 0]], axis=1)


@pytest.fixture(scope="module")
def fitted():
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    Z = rng.uniform(-2, 2, (200, 3))
    Y = smooth(Z) + 0.01 * rng.standard_normal((200, 2))
    std = Standardizer.fit(Z, Y)
    Zn, Yn = (Z - std.in_mean) / std.in_std, (Y - std.out_mean) / std.out_std
    hyp, nle = fit_hyperparameters(Zn, Yn, None, iterations=60)
    return Zn, Yn, std, hyp, nle


def test_gp_predicts_a_known_smooth_function(fitted):
    """200 noisy samples of a smooth 3-D -> 2-D function: the full GP and the 50-point sparse GP
    predict it on held-out points inside the data to 0.05 (outputs range over about ±3), the
    fitted noise is near the true 0.01, and the predicted std covers the errors."""
    Zn, Yn, std, hyp, nle = fitted
    assert nle < -2.0                     # evidence improved well beyond a constant fit (~1.4)
    noise = (np.exp(hyp.log_sn) + 1e-3) * std.out_std
    assert np.all((noise > 0.003) & (noise < 0.03))
    rng = np.random.default_rng(1)
    Zt = rng.uniform(-1.5, 1.5, (500, 3))
    for inducing, tol in ((1000, 0.03), (50, 0.05)):
        gp = posterior(Zn, Yn, hyp, std, inducing, np.random.default_rng(2))
        mean, var = gp.predict(Zt)
        err = np.abs(mean - smooth(Zt))
        assert err.max() < tol, (inducing, err.max())
        assert np.mean(err <= 3 * np.sqrt(var) + 0.03) > 0.95


@pytest.mark.parametrize("inducing", [1000, 50], ids=["full", "sparse"])
def test_moment_matching_agrees_with_monte_carlo(fitted, inducing):
    """Mean, covariance and input-output covariance of the GP's prediction at a Gaussian input,
    against 60 000 Monte-Carlo samples through the same GP (inputs drawn, then outputs from the
    GP's predictive distribution with its noise): within 0.01 (the Monte-Carlo error is ~0.002)."""
    Zn, Yn, std, hyp, _ = fitted
    gp = posterior(Zn, Yn, hyp, std, inducing, np.random.default_rng(2))
    rng = np.random.default_rng(3)
    m = np.array([0.3, -0.2, 0.5])
    A = rng.standard_normal((3, 3))
    S = 0.1 * A @ A.T + 0.05 * np.eye(3)
    M, Sd, C = (t.numpy() for t in moment_match(gp, torch.tensor(m), torch.tensor(S)))
    z = rng.multivariate_normal(m, S, 60_000)
    mean, var = gp.predict(z)
    noise = (_noise_std(gp.log_sn).numpy() ** 2) * std.out_std ** 2
    d = mean + np.sqrt(var + noise) * rng.standard_normal(mean.shape)
    np.testing.assert_allclose(M, d.mean(axis=0), atol=0.01)
    np.testing.assert_allclose(Sd, np.cov(d.T), atol=0.01)
    np.testing.assert_allclose(C, (z - z.mean(0)).T @ (d - d.mean(0)) / len(d), atol=0.01)
    assert np.abs(Sd - np.cov(d.T)).max() < 0.05 * np.abs(Sd).max()


def synthetic_gp(D=33, E=26, n=300, M=50, seed=0):
    """A GP on a random smooth function with noise 0.05 and length-scales spread as the fitted
    ones are; by default a sparse GP of the 3D peg's sizes (26 outputs, 33 inputs, 50 inducing
    inputs), the full GP when M >= n."""
    rng = np.random.default_rng(seed)
    Z = rng.standard_normal((n, D))
    Y = np.tanh(Z @ rng.standard_normal((D, E)) / np.sqrt(D)) + 0.05 * rng.standard_normal((n, E))
    std = Standardizer.fit(Z, Y)
    hyp = GPHyper(rng.normal(np.log(4.0), 0.5, (E, D)), rng.normal(0.0, 0.3, E), rng.normal(np.log(0.05), 0.3, E))
    return posterior((Z - std.in_mean) / std.in_std, (Y - std.out_mean) / std.out_std, hyp, std, M, rng)


def _moments_and_gradients(f, gp, m, S, w):
    """f's moments at N(m, S) and the gradient in (m, S) of a random linear function of them
    (the S gradient symmetrised: S is symmetric wherever it is used)."""
    m = m.clone().requires_grad_()
    S = S.clone().requires_grad_()
    out = f(gp, m, S)
    sum(((wi * o).sum() for wi, o in zip(w, out)), torch.zeros((), dtype=torch.float64)).backward()
    return [o.detach().numpy() for o in out] + [m.grad.numpy(), 0.5 * (S.grad + S.grad.T).numpy()]


def covariance_long_double(gp, m, S):
    """The predicted covariance of moment matching (standardised units), term by term as
    in tests/plain.py's ``moment_match_std`` but in numpy's long double (80-bit on x86-64)."""
    ld = np.longdouble
    Z, beta, iK = (t.numpy().astype(ld) for t in (gp.Z, gp.beta, gp.iK))
    ell2, sf2 = np.exp(2 * gp.log_ell.numpy().astype(ld)), np.exp(2 * gp.log_sf.numpy().astype(ld))
    sn2 = (np.exp(gp.log_sn.numpy().astype(ld)) + ld(1e-3)) ** 2
    S, nu = S.astype(ld), Z - m.astype(ld)
    E, D = ell2.shape

    def solve_det(A, B):                        # A⁻¹B and |A| by Gauss-Jordan with partial pivoting
        A, B, det = A.copy(), B.copy(), ld(1)
        for i in range(len(A)):
            p = i + int(np.argmax(np.abs(A[i:, i])))
            if p != i:
                A[[i, p]], B[[i, p]], det = A[[p, i]], B[[p, i]], -det
            det *= A[i, i]
            B[i] /= A[i, i]
            A[i] /= A[i, i]
            for j in range(len(A)):
                if j != i:
                    B[j] -= A[j, i] * B[i]
                    A[j] -= A[j, i] * A[i]
        return B, det

    Mn = np.zeros(E, dtype=ld)
    for a in range(E):
        Bi, det = solve_det(S + np.diag(ell2[a]), np.eye(D, dtype=ld))
        q = sf2[a] / np.sqrt(det / np.prod(ell2[a])) * np.exp(-0.5 * np.einsum("id,de,ie->i", nu, Bi, nu))
        Mn[a] = (beta[a] * q).sum()
    C = np.zeros((E, E), dtype=ld)
    for a in range(E):
        for b in range(E):
            la, lb = 1 / ell2[a], 1 / ell2[b]
            R = S * (la + lb)[None, :] + np.eye(D, dtype=ld)
            T, detR = solve_det(R, S)
            z = (nu * la)[:, None, :] + (nu * lb)[None, :, :]
            Q = np.exp(np.log(sf2[a] * sf2[b]) - 0.5 * (nu ** 2 @ la)[:, None] - 0.5 * (nu ** 2 @ lb)[None, :]
                       + 0.5 * np.einsum("ijd,de,ije->ij", z, T, z) - 0.5 * np.log(detR))
            C[a, b] = (np.outer(beta[a], beta[b]) * Q).sum() - Mn[a] * Mn[b]
            if a == b:
                C[a, a] += sf2[a] - (iK[a] * Q.T).sum() + sn2[a]
    return C.astype(float)


@pytest.mark.parametrize("case", ["full", "peg3d-sized", "toy-full", "toy-sparse"])
def test_fast_moment_matching_equals_the_plain_version(fitted, case):
    """The moment matching with the pair sums and their closed-form gradient against the direct
    formulation under autograd: moments and their gradients in (m, S) agree to round-off, 1e-9
    of each quantity's largest entry, for a full GP (80 points) and a sparse GP at the 3D peg's
    sizes (351 output pairs), at a broad and at a nearly singular input covariance.

    The predicted covariance is a difference of sums (Σ β_a β_b Q − M_a M_b, σ_f² − Σ iK Q) that
    can be thousands of times larger than itself (on the toy GPs fitted above, noise 0.01, and
    the small full GP): where the two versions differ by more than 1e-9, each is compared with
    the same formulas evaluated in 80-bit long double, and the fast one must be no farther from
    it than twice the plain one's error (measured: both 1e-9 to 5e-8 away, neither always the
    closer)."""
    if case == "full":
        gp = synthetic_gp(D=5, E=3, n=80, M=100)
    elif case == "peg3d-sized":
        gp = synthetic_gp()
    else:
        Zn, Yn, std, hyp, _ = fitted
        gp = posterior(Zn, Yn, hyp, std, 1000 if case == "toy-full" else 50, np.random.default_rng(2))
    E, D = gp.beta.shape[0], gp.Z.shape[1]
    rng = np.random.default_rng(4)
    A = rng.standard_normal((D, D))
    w = [torch.tensor(rng.standard_normal(s)) for s in ((E,), (E, E), (D, E))]
    for S in (0.1 * A @ A.T / D + 0.01 * np.eye(D), 1e-8 * np.eye(D) + 1e-3 * np.outer(A[0], A[0])):
        m = torch.tensor(gp.Z.numpy().mean(0) + 0.3 * rng.standard_normal(D))
        fast = _moments_and_gradients(_moment_match_std, gp, m, torch.tensor(S), w)
        plain = _moments_and_gradients(plain_moment_match, gp, m, torch.tensor(S), w)
        exact = None
        for name, a, b in zip(["mean", "cov", "in-out cov", "d/dm", "d/dS"], fast, plain):
            tol = 1e-9 * np.abs(b).max()
            if name == "cov" and np.abs(a - b).max() > tol:
                exact = covariance_long_double(gp, m.numpy(), S) if exact is None else exact
                assert np.abs(a - exact).max() <= 2 * np.abs(b - exact).max() + tol, (case, name)
            elif name in ("d/dm", "d/dS") and case.startswith("toy"):
                # the gradient of that covariance: the same cancellation, bounded loosely
                np.testing.assert_allclose(a, b, rtol=0, atol=1e-6 * np.abs(b).max(), err_msg=name)
            else:
                np.testing.assert_allclose(a, b, rtol=0, atol=tol, err_msg=name)


def test_closed_form_evidence_gradient_equals_autograd():
    """The GP evidence's closed-form gradient against autograd through the Cholesky factor, at
    the hyperparameter fit's size on the 3D peg (300 points, 33 inputs, 26 outputs): equal to
    round-off, and the value is the same."""
    rng = np.random.default_rng(5)
    n, D, E = 300, 33, 26
    Z = torch.tensor(rng.standard_normal((n, D)))
    Y = torch.tensor(np.tanh(Z.numpy() @ rng.standard_normal((D, E)) / 4) + 0.1 * rng.standard_normal((n, E)))
    init = [rng.normal(np.log(3.0), 0.5, (E, D)), rng.normal(0, 0.3, E), rng.normal(np.log(0.1), 0.3, E)]
    res = []
    for f in (log_evidence, plain_log_evidence):
        ps = [torch.tensor(a, requires_grad=True) for a in init]
        v = f(Z, Y, *ps)
        v.backward()
        res.append([v.detach().numpy()] + [p.grad.numpy() for p in ps])
    for a, b in zip(*res):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-10 * np.abs(b).max())


def test_expected_saturating_cost_matches_sampling():
    task = LinearToy()
    sat = saturating_cost_for(task.cost, width=0.5, T=task.T)
    rng = np.random.default_rng(0)
    m = np.array([0.4, -0.3, 0.2, 0.1])
    A = rng.standard_normal((4, 4))
    S = 0.05 * A @ A.T
    x = rng.multivariate_normal(m, S, 100_000)
    X = np.broadcast_to(x[:, None, :], (len(x), task.T, 4))
    mc = sat.value(X, np.zeros((len(x), task.T, 2)))[:, -1].mean()
    exact = float(sat.expected(task.T - 1, torch.tensor(m), torch.tensor(S)))
    assert sat.ramp[-1] == 10.0          # the last step counts 10x: values up to 10
    assert exact == pytest.approx(mc, abs=0.05)   # Monte-Carlo error about 0.015


def test_propagation_matches_rollouts_on_a_learned_linear_model():
    """The GP fitted to rollouts of the (linear) toy predicts the state distribution of the same
    controller: the propagated mean final position is within 0.05 of the sampled one."""
    task = LinearToy()
    ctrl = task.initial_controller(var=0.2)
    batch = Sampler(LinearToy).sample(ctrl, 0, range(10))
    from gpskit.algorithms.pilco.gp import fit_model

    gp, _, _ = fit_model(batch.X, batch.U, 10, PILCOConfig(hyp_points=190, hyp_iterations=40),
                         np.random.default_rng(0), None)
    sat = saturating_cost_for(task.cost, 0.5, T=task.T)
    with torch.no_grad():
        _, mu, cov = propagate(gp, torch.tensor(ctrl.K), torch.tensor(ctrl.k), torch.tensor(ctrl.covar),
                               torch.tensor(task.start), 1e-8 * torch.eye(4, dtype=torch.float64), sat,
                               return_path=True)
    ref = Sampler(LinearToy).sample(ctrl, 0, range(100, 400))
    np.testing.assert_allclose(mu.numpy()[-1, :2], ref.X[:, -1, :2].mean(axis=0), atol=0.05)
    np.testing.assert_allclose(np.sqrt(np.diagonal(cov.numpy()[-1])[:2]), ref.X[:, -1, :2].std(axis=0),
                               rtol=0.35)
    # The expected cost and its gradient in the policy, fast against plain moment matching.
    grads = []
    for reference in (False, True):
        K, k = (torch.tensor(a, requires_grad=True) for a in (ctrl.K, ctrl.k))
        total = propagate(gp, K, k, torch.tensor(ctrl.covar), torch.tensor(task.start),
                          1e-8 * torch.eye(4, dtype=torch.float64), sat,
                          match=plain_moment_match if reference else None)
        total.backward()
        grads.append([total.detach().numpy(), K.grad.numpy(), k.grad.numpy()])
    for a, b in zip(*grads):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * np.abs(b).max())


def test_policy_optimisation_takes_the_cost_before_from_its_first_evaluation(monkeypatch):
    """The predicted cost before the optimisation is L-BFGS's first evaluation, at the starting
    controller: equal to a propagation of that controller without the gradient (1e-12), and no
    propagation runs without the gradient."""
    import gpskit.algorithms.pilco.gp as G

    task = LinearToy()
    ctrl = task.initial_controller(var=0.2)
    batch = Sampler(LinearToy).sample(ctrl, 0, range(5))
    gp, _, _ = G.fit_model(batch.X, batch.U, 5, PILCOConfig(hyp_points=95, hyp_iterations=10),
                           np.random.default_rng(0), None)
    sat = saturating_cost_for(task.cost, 0.5, T=task.T)
    plain, grad_enabled = G.propagate, []

    def recording(*args, **kwargs):
        grad_enabled.append(torch.is_grad_enabled())
        return plain(*args, **kwargs)

    monkeypatch.setattr(G, "propagate", recording)
    _, _, before, after = G.optimise_policy(gp, ctrl, task.start, 1e-8 * np.eye(4), sat, 3)
    assert len(grad_enabled) > 1 and all(grad_enabled)
    with torch.no_grad():
        alone = float(plain(gp, torch.tensor(ctrl.K), torch.tensor(ctrl.k), torch.tensor(ctrl.covar),
                            torch.tensor(task.start), 1e-8 * torch.eye(4, dtype=torch.float64), sat))
    assert before == pytest.approx(alone, rel=1e-12)
    assert after < before


SMALL = PILCOConfig(hyp_points=100, hyp_iterations=15, policy_iterations=6, cost_width=0.5)


def run_pilco(cfg, iterations, seed=0):
    task = LinearToy()
    algo = PILCO(cfg, task)
    state = algo.init_state([task.initial_controller()], seed)
    sampler = Sampler(LinearToy)
    rows = []
    for it in range(iterations):
        batch = sampler.sample(algo.actors(state)[0], 0, sample_seeds(seed, it, 0, 5))
        state, row = algo.iteration(state, [batch])
        rows.append(row)
    return task, algo, state, rows


def test_pilco_lowers_cost_of_linear_quadratic_toy(tmp_path):
    """Budget: 3 iterations of 5 samples. The PD controller costs 29.0 noiseless (the LQR optimum
    is 6.0); PILCO must bring the noiseless cost of its controller below 60 % of that (measured
    about 11 with these settings), and the model's predicted cost must fall during the
    optimisation. The state checkpoints (data, hyperparameters) and continues exactly."""
    task, algo, state, rows = run_pilco(SMALL, 3)
    traj = rollout(task, algo.actors(state)[0], 0, None, noisy=False)
    assert float(task.cost.evaluate(traj.X, traj.U).sum()) < 0.6 * 29.0
    assert rows[-1]["cost"] < 0.6 * rows[0]["cost"]
    assert all(r["predicted_after"] < r["predicted_before"] for r in rows)
    assert rows[-1]["samples"] == 15
    save_npz(tmp_path / "c.npz", {"state": algo.state_arrays(state)})
    arrays, _ = load_npz(tmp_path / "c.npz")
    loaded = algo.load_state(arrays["state"])
    assert loaded.data_X[0].shape == (15, task.T, 4)
    np.testing.assert_array_equal(loaded.hyper[0].log_ell, state.hyper[0].log_ell)
    batch = Sampler(LinearToy).sample(algo.actors(state)[0], 0, sample_seeds(0, 3, 0, 5))
    _, r1 = algo.iteration(state, [batch])
    _, r2 = algo.iteration(loaded, [batch])
    timing = ("time_gp", "time_policy")
    assert {k: v for k, v in r1.items() if k not in timing} == {k: v for k, v in r2.items() if k not in timing}


def test_pilco_config_refuses_bad_values():
    with pytest.raises(ValueError, match="inducing"):
        PILCOConfig(inducing=0)
    with pytest.raises(ValueError, match="cost_width"):
        PILCOConfig(cost_width=-1.0)
    with pytest.raises(ValueError, match="StateTargetCost"):
        from gpskit.costs import ActionCost

        saturating_cost_for(ActionCost(1.0), 0.5)
