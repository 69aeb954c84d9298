"""The public names of DESIGN.md work as written, keyword names included."""

import numpy as np

import gpskit
from helpers import random_problem


def test_design_names_and_keywords():
    rng = np.random.default_rng(0)
    T, dX, dU = 6, 3, 2
    dyn, cost, prev = random_problem(rng, T, dX, dU)
    ctrl = gpskit.lqr_backward(dynamics=dyn, cost=cost)
    aug = gpskit.kl_augmented_cost(cost=cost, prev_controller=prev, eta=2.0)
    assert isinstance(aug, gpskit.QuadraticCost)
    mu, sigma = gpskit.forward_pass(controller=ctrl, dynamics=dyn)
    assert mu.shape == (T, dX + dU) and sigma.shape == (T, dX + dU, dX + dU)
    assert gpskit.trajectory_kl(new=ctrl, prev=prev, mu=mu, sigma=sigma) > 0
    new, eta, kl = gpskit.kl_constrained_update(dynamics=dyn, cost=cost, prev_controller=prev, kl_bound=1.0)
    assert isinstance(new, gpskit.LinearGaussianController) and eta > 0 and kl <= 1.1
    X = rng.standard_normal((4, T, dX))
    U = rng.standard_normal((4, T, dU))
    prior = gpskit.GMMPrior()
    prior.update(X, U)
    fitted = gpskit.fit_dynamics(X, U, prior=prior)
    assert isinstance(fitted, gpskit.LinearGaussianDynamics) and fitted.Fm.shape == (T - 1, dX, dX + dU)
    gpskit.LinearGaussianController(K=ctrl.K, k=ctrl.k, covar=ctrl.covar)
    gpskit.LinearGaussianDynamics(Fm=dyn.Fm, fv=dyn.fv, covar=dyn.covar, x0_mean=dyn.x0_mean, x0_covar=dyn.x0_covar)
    gpskit.QuadraticCost(Cm=cost.Cm, cv=cost.cv, cc=cost.cc)
