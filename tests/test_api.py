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


def test_the_task_interface_declares_what_its_readers_use():
    """What the runner, the algorithms, evaluation and the plots read of a task has a default
    on Task, so a task that sets only the abstract part works with all of them."""
    import pytest

    from gpskit.tasks.toy import PointMass

    task = PointMass()
    assert task.dt == 0.05 and task.render_camera is None and task.holes is None and task.joints_missing is None
    assert np.array_equal(task.observation_index, np.arange(task.dX))
    assert task.observation_names == ["o0", "o1", "o2", "o3"]
    assert task.success(np.zeros((2, task.T, task.dX))) is None and task.episode_return() is None
    for call, match in ((lambda: task.sample_holes(3), "no hole region"), (lambda: task.with_holes([[1.0]]), "no hole"),
                        (lambda: task.render(), "cannot render"), (lambda: task.linearize_step(np.zeros(2)),
                                                                   "cannot linearise")):
        with pytest.raises(ValueError, match=match):
            call()


def test_no_algorithm_imports_a_concrete_task():
    import ast
    from pathlib import Path

    root = Path(gpskit.__file__).parent / "algorithms"
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [node.module or ""] if isinstance(node, ast.ImportFrom) else \
                [a.name for a in node.names] if isinstance(node, ast.Import) else []
            for name in names:
                assert not name.startswith("gpskit.tasks") or name == "gpskit.tasks.base", f"{path.name}: {name}"


def test_experiment_imports_nothing_of_the_face():
    """experiment/ returns data; cli.py, plots.py and video.py draw and print it."""
    import ast
    from pathlib import Path

    root = Path(gpskit.__file__).parent / "experiment"
    face = ("gpskit.cli", "gpskit.plots", "gpskit.video")
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [node.module or ""] if isinstance(node, ast.ImportFrom) else \
                [a.name for a in node.names] if isinstance(node, ast.Import) else []
            for name in names:
                assert name not in face, f"experiment/{path.name} imports {name}"


def test_every_algorithm_takes_its_batches_the_same_way():
    """The runner calls ``iteration(state, batches, extra=...)`` on every algorithm; one that
    asked for no extra rollouts refuses them by name instead of dropping them."""
    import inspect

    import pytest

    from gpskit.algorithms import ALGORITHMS

    for name, cls in ALGORITHMS.items():
        params = inspect.signature(cls.iteration).parameters
        assert list(params)[:4] == ["self", "state", "batches", "extra"], name
        assert params["extra"].default is None, name
        if cls.extra_actors is gpskit.algorithms.Algorithm.extra_actors:
            algo = cls.__new__(cls)
            with pytest.raises(ValueError, match=f"extra: {name} asks for no extra rollouts"):
                algo.iteration(None, [], extra=[object()])
