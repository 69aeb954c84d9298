"""The interface the runner drives: one algorithm, its state, and the state's arrays."""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

from gpskit._arrays import from_tree, to_tree
from gpskit.sampling import SampleBatch
from gpskit.tasks.base import Task
from gpskit.types import LinearGaussianController, LinearGaussianDynamics, QuadraticCost


def inline(factory):
    """A nested config field whose own fields are written to config.json and given as options as
    if they were the enclosing config's (see :mod:`gpskit.experiment.config`)."""
    return dataclasses.field(default_factory=factory, metadata={"inline": True})


@dataclass(frozen=True, eq=False)
class StepCondition:
    """What the trajectory step keeps per condition (LQR-FLM, GPS, MDGPS): the controller to sample
    next, its step multiplier and eta, the controller, dynamics and cost the last step used, and how
    many solved steps have shrunk its covariance (:meth:`gpskit.trajopt.TrajectoryStepConfig.shrinks`)."""

    controller: LinearGaussianController
    step_mult: float = 1.0
    eta: float = 1.0
    prev_controller: LinearGaussianController | None = None
    prev_dynamics: LinearGaussianDynamics | None = None
    prev_cost: QuadraticCost | None = None
    solved_shrinks: int = 0


@dataclass(eq=False)
class Counters:
    """What the states of GPS, MDGPS, the episodic baselines and PILCO start with: the iterations
    finished, the real samples drawn and the run's seed."""

    iteration: int
    samples: int
    seed: int


class Algorithm(ABC):
    """An iterative algorithm over a task's conditions: the runner samples ``actors(state)`` (one
    per condition; ``extra_actors`` may ask for more rollouts, passed to ``iteration`` as ``extra``),
    ``iteration`` turns the batches into the next state and a metrics row, and ``state_arrays`` /
    ``load_state`` round-trip the state (a ``state_class`` dataclass) to the bit, without pickle."""

    name: str
    #: The RunConfig field that holds this algorithm's settings.
    config_field: str
    #: The dataclass of its state, which the checkpoints hold field by field.
    state_class: type

    def __init__(self, config: Any, task: Task):
        self.config = config
        self.task = task

    @staticmethod
    def default_samples(config) -> int:
        """Rollouts per condition per iteration when the run does not set them (the paper's 5)."""
        return 5

    @staticmethod
    def rollouts_per_iteration(config, samples: int) -> int:
        """The most real rollouts per condition one iteration draws with ``samples`` per batch
        (what a comparison's budget plans with): the batch, unless an algorithm draws more."""
        return samples

    @abstractmethod
    def init_state(self, initial_controllers: list[LinearGaussianController], seed: int) -> Any: ...

    @abstractmethod
    def actors(self, state) -> list: ...

    def extra_actors(self, state) -> tuple[list, int] | None:
        """(actors, rollouts each) that the runner samples besides ``actors`` and hands to
        ``iteration(state, batches, extra=...)``; None (the default) for none."""
        return None

    def previous_actors(self, state) -> list | None:
        """The actors that drew the last batch, if the state keeps them (for evaluation)."""
        return None

    def candidates(self, state) -> list[list[tuple[Any, Any]]] | None:
        """After ``iteration``: per condition, ``(actor, candidate)`` pairs that the runner rolls
        out once each without noise and hands back to :meth:`choose` (a sampled line search);
        None (the default) for none."""
        return None

    def choose(self, state, candidates: list[list[tuple[Any, Any]]], trials: list[list]) -> tuple[Any, dict]:
        """The state after :meth:`candidates`' trials (per condition, one rollout per candidate,
        None for one that went unstable) and the entries they add to the iteration's metrics row."""
        raise NotImplementedError(f"{self.name} proposes no candidates")

    @abstractmethod
    def iteration(self, state, batches: list[SampleBatch], extra: list[SampleBatch] | None = None) -> tuple[Any, dict]:
        """The next state and a metrics row from one batch per condition and, when
        ``extra_actors`` asked for them, the extra rollouts (None otherwise)."""

    def check_no_extra(self, extra) -> None:
        """Refuse extra rollouts an algorithm did not ask for."""
        if extra is not None:
            raise ValueError(f"extra: {self.name} asks for no extra rollouts, got {len(extra)} batches")

    def state_arrays(self, state) -> dict:
        """The state as a nested dict of arrays (:func:`gpskit._arrays.to_tree`)."""
        return to_tree(state)

    def load_state(self, arrays: dict) -> Any:
        """The state from :meth:`state_arrays`' form (loaders of fields the type does not say how
        to load: :meth:`state_loaders`)."""
        return from_tree(self.state_class, arrays, self.state_loaders())

    def state_loaders(self) -> dict:
        """{state field: function of its stored arrays} (see :func:`gpskit._arrays.from_tree`)."""
        return {}


class ControllerAlgorithm(Algorithm):
    """An algorithm whose state holds the controller to sample next on each condition
    (``controllers``) and those that drew the last batch (``prev_controllers``)."""

    def actors(self, state):
        return list(state.controllers)

    def previous_actors(self, state):
        return None if any(c is None for c in state.prev_controllers) else list(state.prev_controllers)

    def check_batches(self, state, batches: list[SampleBatch], extra=None) -> None:
        self.check_no_extra(extra)
        if len(batches) != len(state.controllers):
            raise ValueError(f"batches: expected one per condition ({len(state.controllers)}), got {len(batches)}")
