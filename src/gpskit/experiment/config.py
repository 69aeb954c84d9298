"""Run configuration: frozen dataclasses whose field docstrings become ``--help``."""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import inspect
import json
import typing
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Literal

from gpskit._checks import check_integer, check_ints, check_literal, check_nonnegative, check_positive
from gpskit.algorithms import ALGORITHMS
from gpskit.algorithms.gps import GPSConfig
from gpskit.algorithms.lqr_flm import LQRFLMConfig
from gpskit.algorithms.mdgps import MDGPSConfig
from gpskit.algorithms.cem import CEMConfig
from gpskit.algorithms.ilqg import ILQGConfig
from gpskit.algorithms.pilco import PILCOConfig
from gpskit.algorithms.reps import REPSConfig, REPSSyntheticConfig
from gpskit.algorithms.rwr import RWRConfig
from gpskit.tasks.registry import TASKS, task_class


#: Seeds are below this, so that every seed a run derives (seed + condition, ...) fits an int64.
MAX_SEED = 2 ** 62


#: A task name of this form is any gymnasium MuJoCo environment: ``gym:Reacher-v5``.
GYM_PREFIX = "gym:"


def is_gym_task(task: str) -> bool:
    return isinstance(task, str) and task.startswith(GYM_PREFIX)


@dataclass(frozen=True)
class GymConfig:
    """The gymnasium environment of a ``gym:ENV_ID`` task (unused by the other tasks)."""

    seeds: str = "0"
    """Reset seeds, comma-separated, one condition each (e.g. 101,102,103)."""
    kwargs: str = ""
    """Keyword arguments of gymnasium.make, as a JSON object (e.g. '{"reward_control_weight": 0.5}')."""
    steps: int = 0
    """Env steps (actions applied) per episode; 0: the env's max_episode_steps (one gymnasium episode)."""
    smooth: float = 0.0
    """Rounds the reward's distance terms off near zero: sqrt(d^2 + s^2) - s in place of d (0: the reward's own)."""
    terminate: Literal["restart", "hold", "continue"] = "restart"
    """After the env says terminated: restart the condition on the next step (so that the dynamics
    fitted at every step are those of the system before it fell), hold the terminal state for the
    rest of the episode (its cost counted each step), or keep stepping the env."""

    def __post_init__(self):
        from gpskit.tasks.gym_rewards import parse_kwargs, parse_seeds

        parse_seeds(self.seeds)
        parse_kwargs(self.kwargs)
        check_literal(self, "terminate", prefix="gym.")
        check_integer("gym.steps", self.steps, 0)
        if isinstance(self.smooth, bool) or not isinstance(self.smooth, (int, float)) \
                or not 0 <= self.smooth < float("inf"):
            raise ValueError(f"gym.smooth: expected a finite number >= 0, got {self.smooth!r}")


@dataclass(frozen=True)
class RunConfig:
    """One training run (defaults reproduce the paper's LQR-FLM setting; ``gpskit train TASK``
    starts from the task's recommended algo, iterations and samples instead,
    :func:`recommended_settings`)."""

    task: str = "peg2d"
    """Task to train on: a registered name, or gym:ENV_ID for a gymnasium MuJoCo environment."""
    algo: str = "lqr-flm"
    """Algorithm (see `gpskit.algorithms.ALGORITHMS`); its options are listed by --help with --algo NAME."""
    iterations: int = 20
    """Iterations to run (each samples every condition once)."""
    samples: int = 0
    """Rollouts per condition per iteration; 0 picks the paper's: 5 with the GMM prior, 20 without."""
    seed: int = 0
    """Seed of the exploration noise and of the prior's mixture initialisation."""
    workers: int = 1
    """Parallel samplers: processes (1: serial) or Ray tasks."""
    sampler: Literal["local", "ray"] = "local"
    """Where rollouts run: this machine (serial or a process pool), or Ray (gpskit[ray])."""
    init: Literal["pd", "lqr", "zero"] = "pd"
    """Initial controller: PD holding the start pose, LQR on a double-integrator guess (both need
    the actuated joints' positions and velocities in the state), or zero-mean Gaussian actions."""
    init_var: float = 1.0
    """Initial action variance per action dimension."""
    init_kp: float = 2.0
    """Proportional gain of the initial PD controller."""
    init_kd: float = 0.5
    """Derivative gain of the initial PD controller."""
    lqr_flm: LQRFLMConfig = field(default_factory=LQRFLMConfig)
    """LQR-FLM settings (--algo lqr-flm)."""
    gps: GPSConfig = field(default_factory=GPSConfig)
    """GPS settings (--algo gps)."""
    mdgps: MDGPSConfig = field(default_factory=MDGPSConfig)
    """MDGPS settings (--algo mdgps)."""
    reps: REPSConfig = field(default_factory=REPSConfig)
    """REPS settings (--algo reps)."""
    reps_synthetic: REPSSyntheticConfig = field(default_factory=REPSSyntheticConfig)
    """REPS with synthetic samples (--algo reps-synthetic)."""
    rwr: RWRConfig = field(default_factory=RWRConfig)
    """RWR settings (--algo rwr)."""
    cem: CEMConfig = field(default_factory=CEMConfig)
    """CEM settings (--algo cem)."""
    pilco: PILCOConfig = field(default_factory=PILCOConfig)
    """PILCO settings (--algo pilco)."""
    ilqg: ILQGConfig = field(default_factory=ILQGConfig)
    """iLQG with the true dynamics (--algo ilqg)."""
    gym: GymConfig = field(default_factory=GymConfig)
    """The gymnasium environment of a gym:ENV_ID task (--gym.seeds, --gym.kwargs, ...)."""

    def __post_init__(self):
        if is_gym_task(self.task):
            if not self.task[len(GYM_PREFIX):].strip():
                raise ValueError("task: expected gym:ENV_ID with a gymnasium id, e.g. gym:Reacher-v5")
        elif self.task not in TASKS:
            raise ValueError(f"task: unknown task {self.task!r}; allowed: {', '.join(sorted(TASKS))}, or gym:ENV_ID")
        if self.algo not in ALGORITHMS:
            raise ValueError(f"algo: unknown algorithm {self.algo!r}; allowed: {', '.join(sorted(ALGORITHMS))}")
        check_literal(self, "init")
        check_literal(self, "sampler")
        check_ints(self, (("iterations", 1), ("samples", 0), ("workers", 1), ("seed", 0)))
        # Checkpoints store the seed as an int64 (a larger one would be saved as an object array
        # that cannot be loaded back), and seeds also feed per-condition offsets.
        if self.seed >= MAX_SEED:
            raise ValueError(f"seed: expected an integer below 2**62, got {self.seed!r}")
        check_positive(self, ("init_var", "init_kp"))
        check_nonnegative(self, ("init_kd",))

    @property
    def algo_config(self):
        """The settings of the chosen algorithm (the RunConfig field its class names)."""
        return getattr(self, ALGORITHMS[self.algo].config_field)

    @property
    def samples_per_iteration(self) -> int:
        return self.samples or ALGORITHMS[self.algo].default_samples(self.algo_config)


def recommended_settings(task: str) -> dict:
    """The run settings ``task`` recommends (:attr:`gpskit.tasks.base.Task.recommended`: algo,
    iterations, samples, and settings of that algorithm as its config section) as RunConfig
    fields; none for a gym:ENV_ID task (RunConfig's defaults)."""
    if is_gym_task(task):
        return {}
    rec = task_class(task).recommended
    out = {"algo": rec.algo, "iterations": rec.iterations, "samples": rec.samples}
    if rec.settings:
        out[ALGORITHMS[rec.algo].config_field] = dict(rec.settings)
    return out


@lru_cache(maxsize=None)
def field_docs(cls) -> dict[str, str]:
    """Attribute docstrings (the string literal after each field) of a dataclass, including
    those of the dataclasses it inherits from (a subclass's own docstring wins)."""
    docs = {}
    for base in reversed(cls.__mro__[1:]):
        if dataclasses.is_dataclass(base):
            docs.update(field_docs(base))
    try:
        tree = ast.parse(inspect.getsource(cls))
    except (OSError, TypeError):
        return docs
    body = tree.body[0].body
    for a, b in zip(body, body[1:]):
        if isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name) and isinstance(b, ast.Expr) \
                and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str):
            docs[a.target.id] = " ".join(b.value.value.split())
    return docs


def is_inline(f: dataclasses.Field) -> bool:
    """Whether a nested config field is inline (:func:`gpskit.algorithms.base.inline`): its
    fields are written and given as options as the enclosing config's own."""
    return f.metadata.get("inline", False)


def flat_hints(cls) -> dict:
    """Type hint of every field of ``cls`` by its name in config.json (inline sections' fields flat)."""
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        out.update(flat_hints(hints[f.name]) if is_inline(f) else {f.name: hints[f.name]})
    return out


def to_dict(cfg) -> dict:
    """The config as config.json holds it: nested sections as mappings, inline ones merged."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if is_inline(f):
            out.update(to_dict(v))
        else:
            out[f.name] = to_dict(v) if dataclasses.is_dataclass(v) else v
    return out


def config_file_dict(cfg) -> dict:
    """What config.json holds of a RunConfig: :func:`to_dict` without the sections of the
    algorithms the run does not use (a file that has them, as earlier ones do, still loads)."""
    others = {a.config_field for a in ALGORITHMS.values()} - {ALGORITHMS[cfg.algo].config_field}
    return {k: v for k, v in to_dict(cfg).items() if k not in others}


#: Settings whose default changes results, and the value a config.json without the key gets: how
#: runs written before the setting ran, so that they resume (and evaluate) as they were trained.
EARLIER = {"lqr_flm": {"exploration_decay": 1.0, "fallback": False, "fallback_noise": 0.0,
                       "solved_shrink": 1.0, "solved_max_shrinks": 10**6, "solved_max_step_mult": 1e6,
                       "cost_hessian": "exact", "solved_share": 1.0, "solved_below_floor": False,
                       "fallback_keeps_solved_noise": False},
           "gps": {"solved_shrink": 1.0, "solved_max_step_mult": 1e6},
           "mdgps": {"solved_shrink": 1.0, "solved_max_step_mult": 1e6}}

#: Settings removed, and the one value of each that the current code reproduces where it acted
#: (:func:`_reproduced`).
REMOVED = {"lqr_flm": {"solved_distance": 0.1}}


def with_earlier_settings(data: dict) -> dict:
    """``data`` (a RunConfig as config.json holds it) with the keys of :data:`EARLIER` it lacks
    and without those of :data:`REMOVED` (refused by name if they hold another value)."""
    out = dict(data)
    for section, values in EARLIER.items():
        if isinstance(out.get(section), dict):
            out[section] = {**values, **out[section]}
    for section, values in REMOVED.items():
        if isinstance(out.get(section), dict):
            own = dict(out[section])
            for key, value in values.items():
                if key in own and not _reproduced(out, own, own.pop(key), value):
                    raise ValueError(f"{section}.{key} = {data[section][key]}: a setting this version no longer has, "
                                     f"and the run depended on it; train the run again")
            out[section] = own
    return out


def _reproduced(data: dict, lqr_flm: dict, value, kept) -> bool:
    """Whether the current code reproduces a run written with ``solved_distance = value``: it
    decided nothing with the solved rule off, or on a basket task (their own success test); on
    the peg and hole tasks it is reproduced at ``kept``, their success test's level; on the
    others (gymnasium, the toy) it is not, as they are now never solved."""
    if data.get("algo", "lqr-flm") != "lqr-flm" or lqr_flm.get("solved_shrink", 1.0) == 1.0:
        return True
    task = str(data.get("task", ""))
    if task.startswith("basket"):
        return True
    return value == kept and task.split("-")[0] in ("peg2d", "peg3d", "hole2d", "hole3d")


def from_dict(cls, data: dict, base=None):
    """Rebuild a config dataclass from :func:`to_dict`'s form, refusing unknown keys by name;
    fields not given keep their defaults (or those of ``base``, an instance of ``cls``)."""
    if not isinstance(data, dict):
        raise ValueError(f"{cls.__name__}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = flat_hints(cls)
    unknown = set(data) - set(names)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown field(s) {', '.join(sorted(unknown))}; "
                         f"allowed: {', '.join(sorted(names))}")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if is_inline(f):
            own = {k: v for k, v in data.items() if k in flat_hints(hints[f.name])}
            if own:
                kwargs[f.name] = from_dict(hints[f.name], own, getattr(base, f.name, None) or f.default_factory())
        elif f.name in data:
            v = data[f.name]
            if dataclasses.is_dataclass(hints[f.name]):
                v = from_dict(hints[f.name], v, getattr(base, f.name, None))
            kwargs[f.name] = v
    return cls(**kwargs) if base is None else dataclasses.replace(base, **kwargs)


def relevant_config(config: dict, algo: str) -> dict:
    """The parts of a run config (as in config.json) that decide its result: the top-level
    fields but ``iterations``, the run's own algorithm section (other algorithms' sections
    may change freely) and, for a gym:ENV_ID task, its ``gym`` section."""
    section = ALGORITHMS[algo].config_field
    own = {section, "gym"} if is_gym_task(config.get("task")) else {section}
    return {k: v for k, v in config.items() if k != "iterations" and (not isinstance(v, dict) or k in own)}


def config_digest(config: dict) -> str:
    """SHA-256 of :func:`relevant_config`: what a checkpoint records of the config it was
    trained with, so that a later edit that would change the run is noticed."""
    text = json.dumps(relevant_config(config, str(config.get("algo"))), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()
