"""The optimised routines against their plain versions (tests/plain.py): same results to round-off."""

from __future__ import annotations

import numpy as np
import pytest

import plain
from helpers import explosive_dynamics, random_problem
from gpskit.algorithms.base import _joint_gains
from gpskit.trajopt import kl_augmented_cost, lqr_backward
from gpskit.trajopt.lqr import backward_sweep, homogeneous_cost, homogeneous_dynamics, state_marginals


def assert_roundoff(a, b, rtol=1e-11):
    """a equals b up to rounding: |a - b| <= rtol * max|b| (entries near 0 are judged on b's scale)."""
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape
    scale = np.abs(b).max()
    assert np.abs(a - b).max() <= rtol * scale, f"differ by {np.abs(a - b).max():.3g} at scale {scale:.3g}"


def sweep_inputs(seed, T, dX, dU):
    rng = np.random.default_rng(seed)
    dyn, cost, ctrl = random_problem(rng, T, dX, dU)
    aug = kl_augmented_cost(cost, ctrl, 0.5)
    return homogeneous_dynamics(dyn.Fm, dyn.fv), homogeneous_cost(aug.Cm, aug.cv, aug.cc, dX), dyn, aug


@pytest.mark.parametrize("T, dX, dU", [(2, 1, 1), (12, 4, 2), (100, 26, 7)])
def test_backward_sweep_matches_plain(T, dX, dU):
    F, C, _, _ = sweep_inputs(T * dX, T, dX, dU)
    fast, ref = backward_sweep(F, C, dU), plain.backward_sweep(F, C, dU)
    assert fast[4] == ref[4] == -1
    for a, b in zip(fast[:4], ref[:4]):
        assert_roundoff(a, b)
    np.testing.assert_array_equal(fast[2], np.swapaxes(fast[2], 1, 2))   # covariances exactly symmetric


def test_backward_sweep_fails_where_plain_fails():
    rng = np.random.default_rng(5)
    T, dX, dU = 30, 3, 2
    dyn = explosive_dynamics(rng, T, dX, dU)
    _, cost, _ = random_problem(rng, T, dX, dU)
    Cm = cost.Cm.copy()
    Cm[:, dX:, dX:] *= -1.0                                       # concave in u: Q_uu indefinite
    C = homogeneous_cost(Cm, cost.cv, cost.cc, dX)
    F = homogeneous_dynamics(dyn.Fm, dyn.fv)
    fast, ref = backward_sweep(F, C, dU), plain.backward_sweep(F, C, dU)
    assert fast[4] == ref[4] == T - 1
    assert fast[:4] == (None,) * 4


def test_lqr_backward_gains_share_one_array():
    """K and k are views of one [T, dU, dX+1] array, the layout checkpoints store as one."""
    _, _, dyn, aug = sweep_inputs(3, 20, 5, 2)
    assert _joint_gains(lqr_backward(dyn, aug))


@pytest.mark.parametrize("T, dX, dU", [(2, 1, 1), (40, 6, 3), (100, 26, 7)])
def test_state_marginals_match_plain(T, dX, dU):
    rng = np.random.default_rng(T + dX)
    dyn, _, ctrl = random_problem(rng, T, dX, dU)
    args = (ctrl.K, ctrl.k, ctrl.covar, dyn.Fm, dyn.fv, dyn.covar, dyn.x0_mean, dyn.x0_covar)
    for a, b in zip(state_marginals(*args), plain.state_marginals(*args)):
        assert_roundoff(a, b)
