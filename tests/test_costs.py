"""Tests of gpskit.costs: exact derivatives against finite differences, expansions, errors."""

from __future__ import annotations

import numpy as np
import pytest

from gpskit.costs import (
    ActionCost,
    Cost,
    CostDerivatives,
    CostSum,
    FunctionCost,
    StateQuadraticCost,
    StateTargetCost,
    quadratic_expansion,
    time_ramp,
)
from gpskit.types import QuadraticCost

T, DX, DU = 6, 7, 3
FIELDS = ("l", "lx", "lu", "lxx", "luu", "lux")


def rand_xu(rng, lead=(4,), T=T, dX=DX, dU=DU):
    return rng.normal(size=lead + (T, dX)), rng.normal(size=lead + (T, dU))


def fd_derivatives(cost: Cost, X, U, h=1e-6):
    """Central differences: gradients from ``evaluate``, Hessians from the analytic gradients."""
    dX, dU = X.shape[-1], U.shape[-1]
    lead = X.shape[:-1]
    lx = np.empty(lead + (dX,))
    lu = np.empty(lead + (dU,))
    lxx = np.empty(lead + (dX, dX))
    luu = np.empty(lead + (dU, dU))
    lux = np.empty(lead + (dU, dX))
    for j in range(dX):
        E = np.zeros_like(X)
        E[..., j] = h
        lx[..., j] = (cost.evaluate(X + E, U) - cost.evaluate(X - E, U)) / (2 * h)
        dp, dm = cost.derivatives(X + E, U), cost.derivatives(X - E, U)
        lxx[..., :, j] = (dp.lx - dm.lx) / (2 * h)
        lux[..., :, j] = (dp.lu - dm.lu) / (2 * h)
    for j in range(dU):
        E = np.zeros_like(U)
        E[..., j] = h
        lu[..., j] = (cost.evaluate(X, U + E) - cost.evaluate(X, U - E)) / (2 * h)
        dp, dm = cost.derivatives(X, U + E), cost.derivatives(X, U - E)
        luu[..., :, j] = (dp.lu - dm.lu) / (2 * h)
    return lx, lu, lxx, luu, lux


def assert_matches_fd(cost: Cost, X, U, rtol=1e-6, h=1e-6):
    """Analytic derivatives equal central differences to ``rtol`` of each array's largest entry."""
    d = cost.derivatives(X, U)
    lead = X.shape[:-1]
    assert d.l.shape == lead
    assert d.lx.shape == lead + (X.shape[-1],) and d.lu.shape == lead + (U.shape[-1],)
    assert d.lxx.shape == lead + (X.shape[-1],) * 2 and d.luu.shape == lead + (U.shape[-1],) * 2
    assert d.lux.shape == lead + (U.shape[-1], X.shape[-1])
    np.testing.assert_allclose(cost.evaluate(X, U), d.l, rtol=1e-12, atol=1e-12)
    for name, fd in zip(("lx", "lu", "lxx", "luu", "lux"), fd_derivatives(cost, X, U, h)):
        an = getattr(d, name)
        scale = max(np.abs(an).max(), np.abs(fd).max(), 1.0)
        np.testing.assert_allclose(an, fd, rtol=rtol, atol=rtol * scale, err_msg=name)
    np.testing.assert_allclose(d.lxx, np.swapaxes(d.lxx, -1, -2), atol=1e-12)
    np.testing.assert_allclose(d.luu, np.swapaxes(d.luu, -1, -2), atol=1e-12)
    return d


def target_cost(rng, alpha=1e-3, ramp=None, time_varying=False, **kw):
    """Two overlapping points in a 7-d state: (x, z) at [1, 4] and a 3-d point at [4, 5, 0]."""
    t0 = rng.normal(size=(T, 2)) if time_varying else rng.normal(size=2)
    return StateTargetCost(points=[[1, 4], np.array([4, 5, 0])], targets=[t0, rng.normal(size=3)],
                           w_l2=[10.0, 2.0], w_log=[1.0, 0.5], alpha=alpha, ramp=ramp, dX=DX, **kw)


def near_target_states(rng, cost: StateTargetCost, lead=(5,), scale=0.05):
    """States whose first point lies within a few sqrt(alpha) of its target."""
    X, U = rand_xu(rng, lead)
    tgt = cost.targets[0]
    X[..., cost.points[0]] = tgt + scale * rng.normal(size=X[..., cost.points[0]].shape)
    return X, U


# ----------------------------------------------------------------------------------------------
# ramps


def test_time_ramp_values():
    np.testing.assert_array_equal(time_ramp("constant", 4), np.ones(4))
    np.testing.assert_allclose(time_ramp("linear", 4), [0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(time_ramp("quadratic", 4), [0.0625, 0.25, 0.5625, 1.0])
    np.testing.assert_array_equal(time_ramp("final_only", 4), [0, 0, 0, 1])
    np.testing.assert_array_equal(time_ramp("constant", 3, final_weight=10), [1, 1, 10])
    np.testing.assert_allclose(time_ramp("linear", 2, final_weight=10), [0.5, 10.0])
    np.testing.assert_array_equal(time_ramp("final_only", 3, final_weight=10), [0, 0, 10])
    np.testing.assert_array_equal(time_ramp("constant", 1, final_weight=3), [3])
    assert time_ramp("quadratic", 100).shape == (100,)


@pytest.mark.parametrize("kwargs, field", [
    ({"kind": "cubic", "T": 5}, "kind"),
    ({"kind": "linear", "T": 0}, "T"),
    ({"kind": "linear", "T": 2.5}, "T"),
    ({"kind": "linear", "T": 5, "final_weight": -1.0}, "final_weight"),
    ({"kind": "linear", "T": 5, "final_weight": float("nan")}, "final_weight"),
])
def test_time_ramp_errors(kwargs, field):
    with pytest.raises(ValueError, match=field) as e:
        time_ramp(**kwargs)
    if field == "kind":
        for k in ("constant", "linear", "quadratic", "final_only"):
            assert k in str(e.value)


# ----------------------------------------------------------------------------------------------
# derivatives against finite differences


@pytest.mark.parametrize("weights", [1e-3, [0.5, 2.0, 0.0]])
def test_action_cost_derivatives(weights):
    rng = np.random.default_rng(0)
    ramp = time_ramp("linear", T, final_weight=10)
    cost = ActionCost(weights, ramp=ramp)
    X, U = rand_xu(rng)
    d = assert_matches_fd(cost, X, U)
    w = np.broadcast_to(np.asarray(weights, float), (DU,))
    np.testing.assert_allclose(d.l, 0.5 * ramp * (U**2 @ w))
    assert not d.lx.any() and not d.lxx.any() and not d.lux.any()


@pytest.mark.parametrize("time_varying", [False, True])
@pytest.mark.parametrize("gauss_newton", [False, True])
def test_state_target_cost_derivatives_random(time_varying, gauss_newton):
    rng = np.random.default_rng(1)
    cost = target_cost(rng, ramp=time_ramp("quadratic", T, 10), time_varying=time_varying,
                       gauss_newton=gauss_newton)
    X, U = rand_xu(rng)
    d = cost.derivatives(X, U)
    assert not d.lu.any() and not d.luu.any() and not d.lux.any()
    if gauss_newton:  # gradient exact; Hessian is the PSD approximation, checked below
        lx_fd = fd_derivatives(cost, X, U)[0]
        np.testing.assert_allclose(d.lx, lx_fd, rtol=1e-6, atol=1e-6 * np.abs(d.lx).max())
        assert np.linalg.eigvalsh(d.lxx).min() >= -1e-10
    else:
        assert_matches_fd(cost, X, U)


def test_state_target_cost_derivatives_near_target():
    """Within a few sqrt(alpha) of the target the log term's curvature dominates; FD still exact."""
    rng = np.random.default_rng(2)
    cost = target_cost(rng, alpha=1e-3)
    X, U = near_target_states(rng, cost, lead=(8,), scale=0.03)
    d = assert_matches_fd(cost, X, U, rtol=1e-5, h=1e-7)
    assert np.abs(d.lxx).max() > 100  # the sharp region really was exercised
    assert np.linalg.eigvalsh(d.lxx).min() < 0  # exact Hessian is indefinite there


def test_state_target_cost_formula_and_curvature():
    """Value by hand; at the target the Hessian is (w_l2 + w_log/alpha) I; at d² = 3 alpha the
    exact Hessian has eigenvalue w_l2 − w_log/(8 alpha) along the residual, the Gauss-Newton one
    w_l2 + w_log/(4 alpha)."""
    w_l2, w_log, alpha = 10.0, 1.0, 1e-5
    tgt = np.array([1.0, 0.0])
    kw = dict(points=[[0, 1]], targets=[tgt], w_l2=w_l2, w_log=w_log, alpha=alpha)
    exact, gn = StateTargetCost(**kw), StateTargetCost(**kw, gauss_newton=True)
    U = np.zeros((3, 1))
    r = np.sqrt(3 * alpha) * np.array([0.6, 0.8])
    X = np.array([[1.0, 0.0, 0.0], [*(tgt + r), 5.0], [3.0, 4.0, -1.0]])
    d2 = np.array([0.0, 3 * alpha, 4.0 + 16.0])
    np.testing.assert_allclose(exact.evaluate(X, U), 0.5 * w_l2 * d2 + 0.5 * w_log * np.log(d2 + alpha))
    de, dg = exact.derivatives(X, U), gn.derivatives(X, U)
    np.testing.assert_allclose(de.lx, dg.lx)
    np.testing.assert_allclose(de.lx[0], 0, atol=1e-15)
    np.testing.assert_allclose(de.lxx[0, :2, :2], (w_l2 + w_log / alpha) * np.eye(2))
    assert not de.lxx[:, 2].any() and not de.lxx[:, :, 2].any()
    unit = r / np.linalg.norm(r)
    np.testing.assert_allclose(unit @ de.lxx[1, :2, :2] @ unit, w_l2 - w_log / (8 * alpha), rtol=1e-10)
    np.testing.assert_allclose(unit @ dg.lxx[1, :2, :2] @ unit, w_l2 + w_log / (4 * alpha), rtol=1e-10)


def test_state_quadratic_cost_derivatives():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(DX, DX))
    Q = A @ A.T
    target = rng.normal(size=(T, DX))
    cost = StateQuadraticCost(Q, target, ramp=time_ramp("constant", T, 10))
    X, U = rand_xu(rng)
    d = assert_matches_fd(cost, X, U)
    r = X - target
    np.testing.assert_allclose(d.l[..., -1], 10 * 0.5 * np.einsum("ni,ij,nj->n", r[:, -1], Q, r[:, -1]))
    np.testing.assert_allclose(d.lxx[0, 0], Q)


def test_batched_over_several_leading_axes():
    """X [2, 3, T, dX] gives the same numbers as each trajectory on its own."""
    rng = np.random.default_rng(4)
    cost = target_cost(rng) + ActionCost([1.0, 2.0, 3.0])
    X, U = rand_xu(rng, lead=(2, 3))
    d = cost.derivatives(X, U)
    for i in range(2):
        for j in range(3):
            dij = cost.derivatives(X[i, j], U[i, j])
            for f in FIELDS:
                np.testing.assert_allclose(getattr(d, f)[i, j], getattr(dij, f), rtol=1e-13, err_msg=f)


# ----------------------------------------------------------------------------------------------
# quadratic expansion


def _cross_cost():
    """A cost with nonzero lux (via FunctionCost) plus analytic parts, for expansion tests."""
    import torch

    def fn(x, u):
        return torch.sin(x[:, 0]) * u[:, 1] + 0.3 * (x[:, 2] * u[:, 0]) ** 2 + torch.exp(0.1 * x[:, 3])

    rng = np.random.default_rng(5)
    return CostSum([FunctionCost(fn, DX, DU), target_cost(rng, alpha=1e-2), ActionCost(0.1)], weights=[1.0, 0.5, 2.0])


def test_quadratic_expansion_single_sample():
    rng = np.random.default_rng(6)
    cost = _cross_cost()
    X, U = rand_xu(rng, lead=())
    q = quadratic_expansion(cost, X, U)
    d = cost.derivatives(X, U)
    assert isinstance(q, QuadraticCost) and q.Cm.shape == (T, DX + DU, DX + DU)
    Z = np.concatenate([X, U], axis=-1)
    np.testing.assert_allclose(q.evaluate(Z), d.l, rtol=1e-10, atol=1e-10)
    grad = np.einsum("tij,tj->ti", q.Cm, Z) + q.cv
    np.testing.assert_allclose(grad, np.concatenate([d.lx, d.lu], -1), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(q.Cm[:, :DX, :DX], d.lxx, atol=1e-12)
    np.testing.assert_allclose(q.Cm[:, DX:, DX:], d.luu, atol=1e-12)
    np.testing.assert_allclose(q.Cm[:, DX:, :DX], d.lux, atol=1e-12)
    assert np.abs(d.lux).max() > 1e-3  # the cross term is really there
    # The model is the second-order Taylor expansion: off the expansion point it is off by O(eps³).
    dz = rng.normal(size=Z.shape)
    eps = 1e-3
    Zp = Z + eps * dz
    err = np.abs(q.evaluate(Zp) - cost.evaluate(Zp[:, :DX], Zp[:, DX:])).max()
    assert err < 1e-6


def test_quadratic_expansion_mean_of_samples():
    rng = np.random.default_rng(7)
    cost = _cross_cost()
    X, U = rand_xu(rng, lead=(5,))
    q = quadratic_expansion(cost, X, U)
    singles = [quadratic_expansion(cost, X[n], U[n]) for n in range(5)]
    for f in ("Cm", "cv", "cc"):
        np.testing.assert_allclose(getattr(q, f), np.mean([getattr(s, f) for s in singles], axis=0),
                                   rtol=1e-12, atol=1e-12, err_msg=f)
    # And so its value at every sample is the mean over local models evaluated there.
    Z = np.concatenate([X, U], -1)
    np.testing.assert_allclose(q.evaluate(Z), np.mean([s.evaluate(Z) for s in singles], axis=0), rtol=1e-10)


def test_quadratic_expansion_errors():
    cost = ActionCost(1.0)
    with pytest.raises(ValueError, match="X, U"):
        quadratic_expansion(cost, np.zeros((2, T, DX)), np.zeros((3, T, DU)))
    with pytest.raises(ValueError, match="X"):
        quadratic_expansion(cost, np.full((T, DX), np.nan), np.zeros((T, DU)))


# ----------------------------------------------------------------------------------------------
# sums


def test_cost_sum_adds_values_and_derivatives():
    rng = np.random.default_rng(8)
    a = target_cost(rng, ramp=time_ramp("linear", T))
    b = ActionCost([1.0, 0.1, 3.0])
    c = StateQuadraticCost(np.eye(DX), np.zeros(DX))
    X, U = rand_xu(rng)
    da, db, dc = (k.derivatives(X, U) for k in (a, b, c))
    s = CostSum([a, b, c], weights=[2.0, 0.5, 0.0])
    ds = s.derivatives(X, U)
    for f in FIELDS:
        np.testing.assert_allclose(getattr(ds, f), 2.0 * getattr(da, f) + 0.5 * getattr(db, f), err_msg=f)
    np.testing.assert_allclose(s.evaluate(X, U), 2.0 * a.evaluate(X, U) + 0.5 * b.evaluate(X, U))
    plus = a + b + c  # flat, unit weights
    assert isinstance(plus, CostSum) and len(plus.costs) == 3
    np.testing.assert_allclose(plus.evaluate(X, U), a.evaluate(X, U) + b.evaluate(X, U) + c.evaluate(X, U))
    dp = plus.derivatives(X, U)
    for f in FIELDS:
        np.testing.assert_allclose(getattr(dp, f), getattr(da + db + dc, f), err_msg=f)
    assert_matches_fd(s, X, U)
    with pytest.raises(TypeError):
        a + 1.0


def test_cost_derivatives_scale_per_step():
    rng = np.random.default_rng(9)
    cost = ActionCost(1.0)
    X, U = rand_xu(rng)
    w = np.arange(T, dtype=float)
    ds = cost.derivatives(X, U).scale(w)
    np.testing.assert_allclose(ds.luu, np.broadcast_to(w[:, None, None] * np.eye(DU), (4, T, DU, DU)))
    np.testing.assert_allclose(ds.l, ActionCost(1.0, ramp=w).evaluate(X, U))


# ----------------------------------------------------------------------------------------------
# FunctionCost


def test_function_cost_matches_state_target_cost():
    """The same formula written in torch, with the ramp applied through the time index t."""
    import torch

    rng = np.random.default_rng(10)
    ramp = time_ramp("quadratic", T, final_weight=10)
    alpha = 1e-3
    tgt = rng.normal(size=2)
    analytic = StateTargetCost([[1, 4]], [tgt], w_l2=10.0, w_log=1.0, alpha=alpha, ramp=ramp, dX=DX)
    ramp_t, tgt_t = torch.tensor(ramp), torch.tensor(tgt)

    def fn(x, u, t):
        d2 = ((x[:, [1, 4]] - tgt_t) ** 2).sum(-1)
        return ramp_t[t] * (5.0 * d2 + 0.5 * torch.log(d2 + alpha))

    fc = FunctionCost(fn, DX, DU)
    assert fc.takes_time
    X, U = near_target_states(rng, analytic, lead=(4,), scale=0.05)
    X[0] = rng.normal(size=(T, DX))  # some far from the target as well
    da, df = analytic.derivatives(X, U), fc.derivatives(X, U)
    for f in FIELDS:
        scale = max(np.abs(getattr(da, f)).max(), 1.0)
        np.testing.assert_allclose(getattr(df, f), getattr(da, f), rtol=1e-10, atol=1e-10 * scale, err_msg=f)


def test_function_cost_cross_terms_and_module():
    import torch

    rng = np.random.default_rng(11)
    cost = _cross_cost().costs[0]
    assert not cost.takes_time
    X, U = rand_xu(rng, lead=(3,))
    d = assert_matches_fd(cost, X, U)
    # Closed form of the cross term: d²/du1 dx0 of sin(x0) u1 = cos(x0).
    np.testing.assert_allclose(d.lux[..., 1, 0], np.cos(X[..., 0]), rtol=1e-12)

    class Quad(torch.nn.Module):
        def forward(self, x, u):
            return (x**2).sum(-1) + 3.0 * (u**2).sum(-1)

    mod = FunctionCost(Quad(), DX, DU)
    assert not mod.takes_time
    dm = mod.derivatives(X, U)
    np.testing.assert_allclose(dm.lxx, np.broadcast_to(2 * np.eye(DX), dm.lxx.shape))
    np.testing.assert_allclose(dm.luu, np.broadcast_to(6 * np.eye(DU), dm.luu.shape))
    np.testing.assert_allclose(dm.l, (X**2).sum(-1) + 3 * (U**2).sum(-1))


def test_function_cost_errors():
    import torch

    with pytest.raises(ValueError, match="fn"):
        FunctionCost(3.0, DX, DU)
    with pytest.raises(ValueError, match="dX"):
        FunctionCost(lambda x, u: x.sum(-1), 0, DU)
    with pytest.raises(ValueError, match="fn"):
        FunctionCost(lambda x: x.sum(-1), DX, DU)
    bad_shape = FunctionCost(lambda x, u: x, DX, DU)  # returns [B, dX], not [B]
    rng = np.random.default_rng(12)
    X, U = rand_xu(rng)
    with pytest.raises(ValueError, match="fn"):
        bad_shape.derivatives(X, U)
    with pytest.raises(ValueError, match="fn"):
        FunctionCost(lambda x, u: torch.log(x[:, 0] - 1e3), DX, DU).evaluate(X, U)
    with pytest.raises(ValueError, match="U"):
        FunctionCost(lambda x, u: x.sum(-1), DX, DU).derivatives(X, U[..., :2])


# ----------------------------------------------------------------------------------------------
# constructor and call errors


@pytest.mark.parametrize("make, field", [
    (lambda: ActionCost(-1.0), "weights"),
    (lambda: ActionCost([1.0, -0.1]), "weights"),
    (lambda: ActionCost(np.ones((2, 2))), "weights"),
    (lambda: ActionCost(1.0, ramp=[1.0, -1.0]), "ramp"),
    (lambda: ActionCost(1.0, ramp=np.ones((2, 2))), "ramp"),
    (lambda: StateTargetCost([[0, 1]], [[0.0, 0.0, 0.0]]), r"targets\[0\]"),
    (lambda: StateTargetCost([[0, 1]], [np.zeros((T, 3))]), r"targets\[0\]"),
    (lambda: StateTargetCost([[0, 1]], [[0.0, 0.0], [1.0, 1.0]]), "targets"),
    (lambda: StateTargetCost([[0, 1], [2]], [[0.0, 0.0], [0.0]], w_l2=[1.0, 2.0, 3.0]), "w_l2"),
    (lambda: StateTargetCost([[0, 1]], [[0.0, 0.0]], w_l2=-1.0), "w_l2"),
    (lambda: StateTargetCost([[0, 1]], [[0.0, 0.0]], w_log=-1.0), "w_log"),
    (lambda: StateTargetCost([[0, 1]], [[0.0, 0.0]], alpha=0.0), "alpha"),
    (lambda: StateTargetCost([[0, 9]], [[0.0, 0.0]], dX=DX), r"points\[0\]"),
    (lambda: StateTargetCost([[0, -1]], [[0.0, 0.0]]), r"points\[0\]"),
    (lambda: StateTargetCost([[0, 0]], [[0.0, 0.0]]), r"points\[0\]"),
    (lambda: StateTargetCost([[0.5, 1.0]], [[0.0, 0.0]]), r"points\[0\]"),
    (lambda: StateTargetCost([6, 7], [[0.0], [0.0]]), r"points\[0\]"),
    (lambda: StateTargetCost([], []), "points"),
    (lambda: StateTargetCost([[0, 1]], [[0.0, 0.0]], dX=0), "dX"),
    (lambda: StateQuadraticCost(np.ones((2, 3)), np.zeros(2)), "Q"),
    (lambda: StateQuadraticCost(-np.eye(2), np.zeros(2)), "Q"),
    (lambda: StateQuadraticCost(np.array([[1.0, 2.0], [0.0, 1.0]]), np.zeros(2)), "Q"),
    (lambda: StateQuadraticCost(np.eye(2), np.zeros(3)), "target"),
    (lambda: StateQuadraticCost(np.eye(2), np.zeros((T, 3))), "target"),
    (lambda: CostSum([]), "costs"),
    (lambda: CostSum([ActionCost(1.0), "not a cost"]), r"costs\[1\]"),
    (lambda: CostSum([ActionCost(1.0)], weights=[-1.0]), "weights"),
    (lambda: CostSum([ActionCost(1.0)], weights=[1.0, 2.0]), "weights"),
])
def test_constructor_errors(make, field):
    with pytest.raises(ValueError, match=field):
        make()


@pytest.mark.parametrize("cost", [
    ActionCost([1.0, 1.0, 1.0]),
    StateTargetCost([[0, 1]], [[0.0, 0.0]], dX=DX),
    StateQuadraticCost(np.eye(DX), np.zeros(DX)),
])
def test_call_shape_errors(cost):
    rng = np.random.default_rng(13)
    X, U = rand_xu(rng)
    bad = {
        "X": [(X[..., :-1], U), (X[0, 0], U[0, 0]), (np.full_like(X, np.inf), U)],
        "U": [(X, np.zeros((4, T, DU + 1))), (X, U[0, 0])],
        "X, U": [(X, U[:, :-1]), (X[:2], U)],
    }
    if isinstance(cost, ActionCost):  # knows dU but not dX
        bad["X"] = bad["X"][1:]
    else:  # knows dX but not dU
        bad["U"] = bad["U"][1:]
    for field, cases in bad.items():
        for Xb, Ub in cases:
            for call in (cost.derivatives, cost.evaluate):
                with pytest.raises(ValueError, match=f"^{field}:"):
                    call(Xb, Ub)


@pytest.mark.parametrize("cost", [
    ActionCost(1.0, ramp=np.ones(T + 1)),
    StateTargetCost([[0, 1]], [[0.0, 0.0]], ramp=np.ones(T - 1)),
    StateQuadraticCost(np.eye(DX), np.zeros(DX), ramp=np.ones(2)),
])
def test_ramp_length_mismatch(cost):
    X, U = rand_xu(np.random.default_rng(14))
    with pytest.raises(ValueError, match="^ramp:"):
        cost.derivatives(X, U)


def test_time_varying_target_length_mismatch():
    X, U = rand_xu(np.random.default_rng(15))
    with pytest.raises(ValueError, match=r"targets\[0\]"):
        StateTargetCost([[0, 1]], [np.zeros((T + 2, 2))]).derivatives(X, U)
    with pytest.raises(ValueError, match="target"):
        StateQuadraticCost(np.eye(DX), np.zeros((T + 2, DX))).derivatives(X, U)
    with pytest.raises(ValueError, match="^X:"):  # index beyond the state when dX was not given
        StateTargetCost([[0, 9]], [[0.0, 0.0]]).derivatives(X, U)


def test_import_does_not_load_torch():
    import subprocess
    import sys

    code = "import sys, gpskit.costs; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_cost_derivatives_add_and_types():
    rng = np.random.default_rng(16)
    X, U = rand_xu(rng)
    d = ActionCost(1.0).derivatives(X, U)
    assert isinstance(d, CostDerivatives)
    s = d + d
    np.testing.assert_allclose(s.lu, 2 * d.lu)


def test_gauss_newton_derivatives_of_a_sum_and_of_costs_without_a_gauss_newton_form():
    """A sum takes each term's Gauss-Newton derivatives; a cost without a Gauss-Newton form (the
    action cost, a quadratic state cost) gives its exact ones; value and gradient never change."""
    rng = np.random.default_rng(7)
    target = target_cost(rng)
    X, U = near_target_states(rng, target)
    action = ActionCost(np.full(DU, 0.1))
    total = CostSum([action, target], weights=[2.0, 0.5])
    gn_target = StateTargetCost(target.points, target.targets, target.w_l2, target.w_log, target.alpha,
                                gauss_newton=True)
    d, ref = total.gauss_newton_derivatives(X, U), action.derivatives(X, U).scale(2.0) + gn_target.derivatives(X, U).scale(0.5)
    exact = total.derivatives(X, U)
    for name in ("l", "lx", "lu", "lxx", "luu", "lux"):
        np.testing.assert_allclose(getattr(d, name), getattr(ref, name), rtol=1e-12, atol=1e-12)
    for name in ("l", "lx", "lu"):
        np.testing.assert_array_equal(getattr(d, name), getattr(exact, name))
    assert not np.allclose(d.lxx, exact.lxx)
    for cost in (action, StateQuadraticCost(np.eye(DX), np.zeros(DX))):
        for a, b in zip(vars(cost.gauss_newton_derivatives(X, U)).values(), vars(cost.derivatives(X, U)).values()):
            np.testing.assert_array_equal(a, b)
    # The expansion with the flag uses them.
    qg, qe = quadratic_expansion(total, X, U, gauss_newton=True), quadratic_expansion(total, X, U)
    assert np.linalg.eigvalsh(qg.Cm).min() > -1e-9 and not np.allclose(qg.Cm, qe.Cm)
