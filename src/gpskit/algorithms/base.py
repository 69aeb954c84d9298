"""The interface the runner drives: one algorithm, its state, and the state's arrays."""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from gpskit.sampling import SampleBatch
from gpskit.tasks.base import Task
from gpskit.trajopt import BestController
from gpskit.types import LinearGaussianController, LinearGaussianDynamics, QuadraticCost


def inline(factory):
    """A nested config field whose own fields are written to config.json and given as options as
    if they were the enclosing config's (see :mod:`gpskit.experiment.config`)."""
    return dataclasses.field(default_factory=factory, metadata={"inline": True})


class Algorithm(ABC):
    """An iterative algorithm over a task's conditions.

    ``actors(state)`` are what the runner samples (one per condition; ``extra_actors`` may ask
    for more rollouts, passed to ``iteration`` as ``extra``), ``iteration`` turns the batches
    into the next state and a metrics row, and ``state_arrays``/``load_state`` give a
    pickle-free round trip of the state, exact to the bit so a resumed run continues as an
    uninterrupted one would.
    """

    name: str
    #: The RunConfig field that holds this algorithm's settings.
    config_field: str

    def __init__(self, config: Any, task: Task):
        self.config = config
        self.task = task

    @staticmethod
    def default_samples(config) -> int:
        """Rollouts per condition per iteration when the run does not set them."""
        return 5

    @abstractmethod
    def init_state(self, initial_controllers: list[LinearGaussianController], seed: int) -> Any: ...

    @abstractmethod
    def actors(self, state) -> list: ...

    def extra_actors(self, state) -> tuple[list, int] | None:
        """Actors (one per condition) and a number of rollouts each that the runner samples
        besides ``actors`` and hands to ``iteration(state, batches, extra=...)``; None (the
        default) for none."""
        return None

    def previous_actors(self, state) -> list | None:
        """The actors that drew the last batch, if the state keeps them (for evaluation)."""
        return None

    @abstractmethod
    def iteration(self, state, batches: list[SampleBatch]) -> tuple[Any, dict]: ...

    @abstractmethod
    def state_arrays(self, state) -> dict: ...

    @abstractmethod
    def load_state(self, arrays: dict) -> Any: ...


def _joint_gains(c: LinearGaussianController) -> bool:
    """Whether K and k are views of one [T, dU, dX+1] array, as the backward pass makes them."""
    base = c.K.base
    return (base is not None and c.k.base is base and getattr(base, "shape", None) == c.K.shape[:2] + (c.K.shape[2] + 1,)
            and c.K.strides == base.strides and c.k.strides == base.strides[:2])


def controller_arrays(c: LinearGaussianController | None):
    if c is None:
        return None
    out = c.to_arrays()
    out["joint_gains"] = np.array(_joint_gains(c))   # the memory layout, for an exact resume
    return out


def dynamics_arrays(d: LinearGaussianDynamics | None):
    return None if d is None else d.to_arrays()


def cost_arrays(c: QuadraticCost | None):
    return None if c is None else {"Cm": c.Cm, "cv": c.cv, "cc": c.cc}


def controller_from(a: dict | None) -> LinearGaussianController | None:
    """A controller from its checkpoint arrays, laid out in memory as it was when saved: K and
    k as views of one [T, dU, dX+1] array (as the backward pass makes them; checkpoints without
    the record) or contiguous. numpy rounds products of strided and of contiguous arrays
    differently, and a resumed run must take the same paths as an uninterrupted one."""
    if a is None:
        return None
    c = LinearGaussianController(a["K"], a["k"], a["covar"])
    if not bool(np.asarray(a.get("joint_gains", True))):
        return c
    gains = np.empty(c.K.shape[:2] + (c.K.shape[2] + 1,))
    gains[..., :-1] = c.K
    gains[..., -1] = c.k
    return LinearGaussianController._unchecked(gains[..., :-1], gains[..., -1], c.covar)


def dynamics_from(a: dict | None) -> LinearGaussianDynamics | None:
    return None if a is None else LinearGaussianDynamics(a["Fm"], a["fv"], a["covar"], a["x0_mean"], a["x0_covar"])


def cost_from(a: dict | None) -> QuadraticCost | None:
    return None if a is None else QuadraticCost(a["Cm"], a["cv"], a["cc"])


def scalar(a) -> float:
    return float(np.asarray(a))


def step_arrays(cs, **extra) -> dict:
    """Checkpoint arrays of a condition's trajectory-step state (the controller, step_mult, eta
    and what the last step used), and ``extra`` entries."""
    return {"controller": controller_arrays(cs.controller), "step_mult": cs.step_mult, "eta": cs.eta,
            "prev_controller": controller_arrays(cs.prev_controller),
            "prev_dynamics": dynamics_arrays(cs.prev_dynamics), "prev_cost": cost_arrays(cs.prev_cost), **extra}


def step_fields(a: dict) -> dict:
    """The condition-state fields that :func:`step_arrays` saved."""
    return dict(controller=controller_from(a["controller"]), step_mult=scalar(a["step_mult"]), eta=scalar(a["eta"]),
                prev_controller=controller_from(a.get("prev_controller")),
                prev_dynamics=dynamics_from(a.get("prev_dynamics")), prev_cost=cost_from(a.get("prev_cost")))


def best_arrays(cs) -> dict:
    """Checkpoint entries of a condition's best measured controller (none before the first batch)."""
    if cs.best is None:
        return {}
    b = cs.best
    return {"resampled": cs.resampled,
            "best": {"controller": controller_arrays(b.controller), "cost": b.cost, "count": b.count,
                     "first_cost": b.first_cost, "step_mult": b.step_mult, "eta": b.eta, "error": b.error}}


def best_fields(a: dict) -> dict:
    """The condition-state fields that :func:`best_arrays` saved (checkpoints without them: none)."""
    if "best" not in a:
        return {}
    b = a["best"]
    return {"resampled": bool(np.asarray(a["resampled"])),
            "best": BestController(controller_from(b["controller"]), scalar(b["cost"]), int(np.asarray(b["count"])),
                                   scalar(b["first_cost"]), scalar(b["step_mult"]), scalar(b["eta"]),
                                   scalar(b["error"]) if "error" in b else 0.0)}


def prior_arrays(priors) -> dict:
    return {f"prior{i}": p.state_dict() for i, p in enumerate(priors) if p is not None}


def load_priors(dynamics_config, arrays: dict, n: int) -> list:
    """The dynamics priors of ``n`` conditions, as :func:`prior_arrays` saved them."""
    priors = [dynamics_config.make_prior(0) for _ in range(n)]
    for i, p in enumerate(priors):
        if p is not None and f"prior{i}" in arrays:
            p.load_state_dict(arrays[f"prior{i}"])
    return priors
