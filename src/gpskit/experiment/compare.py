"""`gpskit compare`: the paper's comparison of LQR-FLM with the episodic and model-based baselines.

A *method* is an algorithm with a number of samples per iteration and optional settings, written
``ALGO[@SAMPLES][:FIELD=VALUE[:FIELD=VALUE...]]`` (``reps@100``, ``lqr-flm:prior=none``). An
algorithm given without ``@SAMPLES`` expands to the paper's settings (:data:`PAPER_SAMPLES`:
LQR-FLM 5 with the GMM prior and 20 without, PILCO 5, REPS/RWR/CEM 20 and 100, REPS with synthetic
samples 20, iLQG 1). Each (method, seed) is an ordinary run directory under ``OUT/runs/`` (so
``gpskit resume`` and ``gpskit plot`` work on it) trained for ``budget // samples`` iterations
(iLQG, the reference with the true model, for ``ilqg_iterations``).

Outputs in ``OUT``: ``comparison.csv`` (algo, seed, samples, distance: one row per iteration of
every run), ``summary.csv`` and ``summary.md`` (final distance, samples to 0.5 and 0.1, the
settings used), ``runs.csv`` (wall time of each run), ``comparison.png`` and, with sweeps,
``sweep.csv`` and ``chosen.json``.

``--seeds``, ``--budget``, ``--sweep-seeds`` and ``--sweep-budget`` take ``N`` for every method or
``ALGO=N`` for one algorithm's (``--budget 400 --budget pilco=50``), so a slow method can run
what fits.

Sweeps (``--sweep reps.epsilon=0.5,1,2``) run every value of a baseline's setting on separate
seeds (``sweep_seeds``, numbered from 1000 so they never coincide with the reported seeds), pick
the value with the lowest distance over the last quarter of the iterations (mean over those
iterations and the sweep seeds; ties: the lower mean distance over the whole curve), record the
choice and use it for the reported runs. Finished runs are skipped unless ``rerun``; a run with
fewer iterations than needed is continued.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import time
import typing
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gpskit.experiment.config import RunConfig, flat_hints, from_dict, relevant_config, to_dict, with_earlier_settings
from gpskit.experiment.storage import read_csv, read_json, write_csv, write_json

log = logging.getLogger(__name__)

#: Samples per iteration of each algorithm in the paper's comparison (None: the algorithm's default).
PAPER_SAMPLES: dict[str, tuple[int | None, ...]] = {
    "lqr-flm": (None,), "reps": (20, 100), "rwr": (20, 100), "cem": (20, 100),
    "reps-synthetic": (20,), "pilco": (5,), "ilqg": (1,),
}
#: The methods compared when --algos is not given.
DEFAULT_ALGOS = "lqr-flm,lqr-flm:prior=none,reps,reps-synthetic,rwr,cem,pilco,ilqg"
THRESHOLDS = (0.5, 0.1)
SWEEP_SEED0 = 1000


class CompareError(ValueError):
    """Bad input to `gpskit compare` (reported in one line, exit status 2)."""


# ------------------------------------------------------------------------------------ parsing
def _algorithms():
    from gpskit.algorithms import ALGORITHMS

    return ALGORITHMS


def _section_class(section: str):
    hints = typing.get_type_hints(RunConfig)
    if section not in hints or not dataclasses.is_dataclass(hints[section]):
        raise CompareError(f"{section}: not an algorithm's settings section of the run config")
    return hints[section]


def parse_value(where: str, cls, name: str, text: str):
    """Parse ``text`` as the type of field ``name`` of config dataclass ``cls``."""
    fields = flat_hints(cls)
    if name not in fields:
        raise CompareError(f"{where}: {cls.__name__} has no field {name!r}; fields: {', '.join(sorted(fields))}")
    hint = fields[name]
    text = text.strip()
    if typing.get_origin(hint) is typing.Literal:
        allowed = typing.get_args(hint)
        if text not in allowed:
            raise CompareError(f"{where}: {text!r} is not one of {', '.join(map(repr, allowed))}")
        return text
    if hint is bool:
        if text.lower() in ("true", "1", "yes"):
            return True
        if text.lower() in ("false", "0", "no"):
            return False
        raise CompareError(f"{where}: {text!r} is not a boolean (true/false)")
    if hint in (int, float):
        try:
            return hint(text)
        except ValueError:
            try:
                v = float(text)
            except ValueError:
                v = None
            if hint is int and v is not None and v.is_integer():
                return int(v)
            raise CompareError(f"{where}: {text!r} is not {'an integer' if hint is int else 'a number'}") from None
    return text


@dataclass(frozen=True)
class Method:
    """One line of the comparison: an algorithm, its samples per iteration and settings."""

    algo: str
    samples: int
    overrides: tuple[tuple[str, object], ...] = ()

    @property
    def label(self) -> str:
        opts = "".join(f":{k}={v}" for k, v in self.overrides)
        return f"{self.algo}{opts}@{self.samples}"

    @property
    def slug(self) -> str:
        return self.label.replace(":", "_").replace("=", "-").replace("/", "-")

    @property
    def section(self) -> str:
        return _algorithms()[self.algo].config_field

    def with_overrides(self, extra: dict) -> "Method":
        d = dict(self.overrides)
        d.update(extra)
        return Method(self.algo, self.samples, tuple(sorted(d.items())))


def parse_methods(spec: str) -> list[Method]:
    """``ALGO[@N][:FIELD=VALUE...]`` entries separated by commas."""
    algos = _algorithms()
    if not spec or not spec.strip():
        raise CompareError("--algos: expected at least one algorithm")
    out: list[Method] = []
    for item in spec.split(","):
        item = item.strip()
        if not item:
            continue
        head, _, rest = item.partition(":")
        samples_txt = None
        if "@" in rest:
            rest, _, samples_txt = rest.rpartition("@")
        if "@" in head:
            head, _, samples_txt = head.partition("@")
        name = head.strip()
        if name not in algos:
            raise CompareError(f"--algos: unknown algorithm {name!r}; allowed: {', '.join(sorted(algos))}")
        cls = _section_class(algos[name].config_field)
        overrides = {}
        for kv in filter(None, rest.split(":")):
            if "=" not in kv:
                raise CompareError(f"--algos {item}: expected FIELD=VALUE after ':', got {kv!r}")
            k, v = kv.split("=", 1)
            k = k.strip().replace("-", "_")
            overrides[k] = parse_value(f"--algos {item}", cls, k, v)
        ov = tuple(sorted(overrides.items()))
        if samples_txt is not None:
            try:
                counts = (int(samples_txt),)
            except ValueError:
                raise CompareError(f"--algos {item}: samples after '@' must be an integer, got {samples_txt!r}") from None
            if counts[0] < 1:
                raise CompareError(f"--algos {item}: samples after '@' must be >= 1, got {counts[0]}")
        else:
            counts = PAPER_SAMPLES.get(name, (None,))
        for n in counts:
            if n is None:
                n = algos[name].default_samples(from_dict(cls, dict(ov)))
            m = Method(name, int(n), ov)
            if m not in out:
                out.append(m)
    if not out:
        raise CompareError("--algos: expected at least one algorithm")
    return out


def parse_sweeps(specs: list[str], methods: list[Method]) -> dict[str, list[tuple[str, list]]]:
    """``SECTION.FIELD=V1,V2,...`` -> {section: [(field, values), ...]}."""
    out: dict[str, list[tuple[str, list]]] = {}
    sections = {m.section for m in methods}
    for spec in specs or []:
        if "=" not in spec or "." not in spec.split("=", 1)[0]:
            raise CompareError(f"--sweep {spec}: expected SECTION.FIELD=V1,V2,... (e.g. reps.epsilon=0.5,1,2)")
        key, values = spec.split("=", 1)
        section, name = key.strip().split(".", 1)
        section = section.replace("-", "_")
        name = name.replace("-", "_")
        cls = _section_class(section)
        if section not in sections:
            raise CompareError(f"--sweep {spec}: no method in --algos uses the {section!r} settings")
        vals = [parse_value(f"--sweep {key}", cls, name, v) for v in values.split(",") if v.strip()]
        if not vals:
            raise CompareError(f"--sweep {spec}: expected at least one value")
        out.setdefault(section, []).append((name, vals))
    return out


# ------------------------------------------------------------------------------------ runs
@dataclass
class CompareSpec:
    """Everything `gpskit compare` needs."""

    task: str
    methods: list[Method]
    seeds: dict = field(default_factory=lambda: {"": 3})          # {"" or algo: K}
    budget: dict = field(default_factory=lambda: {"": 400})       # {"" or algo: real samples}
    out: Path = Path("compare")
    sweeps: dict = field(default_factory=dict)
    sweep_seeds: dict = field(default_factory=lambda: {"": 2})    # default: 2
    sweep_budget: dict = field(default_factory=dict)              # default: the budget

    def count(self, what: str, method: Method) -> int:
        """``seeds``, ``budget``, ``sweep_seeds`` or ``sweep_budget`` of ``method``'s algorithm."""
        d = getattr(self, what)
        if method.algo in d:
            return d[method.algo]
        if "" in d:
            return d[""]
        return self.count(what.replace("sweep_", ""), method)
    ilqg_iterations: int = 30
    rerun: bool = False
    workers: int = 1
    base: dict = field(default_factory=dict)     # extra RunConfig fields (init, init_var, ...)
    ray: bool = False                            # runs as Ray tasks (on the Ray the caller started)
    ray_retries: int = 3                         # times a run's Ray task is started again after it died


def run_config(spec: CompareSpec, method: Method, seed: int, budget: int) -> RunConfig:
    cls = _section_class(method.section)
    try:
        section = from_dict(cls, dict(method.overrides))
        if getattr(section, "policy_samples", 0):
            raise ValueError("policy_samples: must be 0 in a comparison (the sample budget counts "
                             f"{method.samples} rollouts per condition per iteration), got {section.policy_samples}")
        iterations = spec.ilqg_iterations if method.algo == "ilqg" else budget // (method.samples * _n_conditions(spec))
        kwargs = dict(spec.base)
        kwargs.update(task=spec.task, algo=method.algo, iterations=max(iterations, 1), samples=method.samples,
                      seed=seed, workers=spec.workers)
        kwargs[method.section] = section
        return RunConfig(**kwargs)
    except (TypeError, ValueError) as err:
        raise CompareError(f"{method.label}: {err}") from None


_NCOND: dict[str, int] = {}


def _n_conditions(spec: CompareSpec) -> int:
    from gpskit.experiment.config import is_gym_task

    if is_gym_task(spec.task):     # the conditions are the reset seeds of the gym section
        from gpskit.tasks.gym_rewards import parse_seeds

        gym = spec.base.get("gym")
        return len(parse_seeds(gym.seeds)) if gym is not None else 1
    task = spec.task
    if task not in _NCOND:
        from gpskit.tasks.registry import make_task

        t = make_task(task)
        _NCOND[task] = t.n_conditions
        t.close()
    return _NCOND[task]


def check_budget(spec: CompareSpec) -> None:
    n_cond = _n_conditions(spec)
    for m in spec.methods:
        if m.algo == "ilqg":
            continue
        checks = [(spec.count("budget", m), "--budget")]
        if m.section in spec.sweeps:
            checks.append((spec.count("sweep_budget", m), "--sweep-budget"))
        for budget, what in checks:
            if budget < m.samples * n_cond:
                raise CompareError(f"{what} {budget} is smaller than one iteration of {m.label} "
                                   f"({m.samples * n_cond} samples)")


def parse_counts(option: str, specs: list[str] | None) -> dict:
    """``N`` or ``ALGO=N`` entries (an option given several times) -> {"" or algo: N}."""
    out = {}
    for spec in specs or []:
        algo, _, value = str(spec).rpartition("=")
        algo = algo.strip()
        if algo and algo not in _algorithms():
            raise CompareError(f"{option} {spec}: unknown algorithm {algo!r}; allowed: {', '.join(sorted(_algorithms()))}")
        try:
            n = int(value)
        except ValueError:
            raise CompareError(f"{option} {spec}: expected N or ALGO=N with an integer N") from None
        if n < 1:
            raise CompareError(f"{option}: expected an integer >= 1, got {n}")
        out[algo] = n
    return out


def _differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _differences(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}: {va!r} != {vb!r}")
    return out


def _relevant(config: dict, cfg: RunConfig) -> dict:
    return relevant_config(config, cfg.algo)


def _check_held(path: Path, cfg: RunConfig) -> None:
    """Refuse a run directory that holds a run with other deciding settings than ``cfg``."""
    from gpskit.experiment.runner import CONFIG

    # Through RunConfig, so that fields added since the run was written count as the values
    # that reproduce it (their defaults, or the earlier settings of with_earlier_settings).
    held = to_dict(from_dict(RunConfig, with_earlier_settings(read_json(path / CONFIG))))
    diff = _differences(_relevant(held, cfg), _relevant(to_dict(cfg), cfg))
    if diff:
        raise CompareError(f"{path}: holds a run with other settings ({'; '.join(diff[:3])}); "
                           "pass --rerun to replace it or choose another --out")


def finished_rows(path: Path, cfg: RunConfig, rerun: bool) -> list[dict] | None:
    """The rows of the run in ``path`` if it has finished ``cfg``'s iterations (and is not to be
    rerun), else None; refuses a run with other settings."""
    from gpskit.experiment.runner import CHECKPOINT, Run

    if rerun or not (path / CHECKPOINT).exists():
        return None
    _check_held(path, cfg)
    run = Run.load(path)
    return run.rows[:cfg.iterations] if run.iteration >= cfg.iterations else None


def train_one(path: Path, cfg: RunConfig, rerun: bool) -> tuple[list[dict], float, str]:
    """Train (or skip, or continue) one run; returns its rows, wall time and what was done."""
    from gpskit.experiment.runner import CHECKPOINT, Run

    t0 = time.perf_counter()
    if (path / CHECKPOINT).exists() and not rerun:
        _check_held(path, cfg)
        run = Run.load(path)
        if run.iteration >= cfg.iterations:
            return run.rows[:cfg.iterations], 0.0, "skipped"
        return _train(run, cfg, t0, "continued")
    run = Run.create(path, cfg, overwrite=True)
    return _train(run, cfg, t0, "trained")


def _train(run, cfg: RunConfig, t0: float, what: str) -> tuple[list[dict], float, str]:
    """Train ``run`` to ``cfg.iterations``; a run whose algorithm or simulation breaks down
    keeps the iterations it finished and is reported as failed (the comparison goes on)."""
    from gpskit.tasks.base import SimulationError

    try:
        rows = run.train(iterations=cfg.iterations, progress=False)
    except (ArithmeticError, SimulationError, np.linalg.LinAlgError) as err:
        if not run.rows:
            raise CompareError(f"{run.path}: failed in its first iteration ({type(err).__name__}: {err})") from None
        msg = " ".join(str(err).split())[:160]
        return run.rows, time.perf_counter() - t0, f"failed after {len(run.rows)} iterations ({type(err).__name__}: {msg})"
    return rows, time.perf_counter() - t0, what


def _final(rows: list[dict]) -> float:
    return float(rows[-1]["distance"])


def late_distance(rows: list[dict]) -> float:
    """Mean distance of the last quarter of the iterations (at least the last one): the sweeps'
    score, the final performance with less of one iteration's noise."""
    n = max(1, len(rows) // 4)
    return float(np.mean([r["distance"] for r in rows[-n:]]))


# ------------------------------------------------------------------------------------ where runs train
@dataclass(frozen=True)
class Job:
    """One run of the comparison: its directory and config, and what it is to its caller."""

    key: tuple
    path: Path
    cfg: RunConfig


def run_jobs(spec: CompareSpec, jobs: list[Job], done) -> None:
    """Train (skip, continue) every job and call ``done(job, rows, wall, what)`` as each finishes:
    one after another here, or with ``spec.ray`` all at once as Ray tasks, in the order they end."""
    if spec.ray:
        _run_on_ray(spec, jobs, done)
        return
    for job in jobs:
        done(job, *train_one(job.path, job.cfg, spec.rerun))


def _train_task(path: str, cfg: RunConfig, threads):
    """The body of a run's Ray task: train it, continuing from its checkpoint when the task is a
    retry of one whose worker died; bad input comes back as a message, not an exception."""
    from gpskit.sampling import WorkersLostError
    from gpskit.threads import apply_threads

    apply_threads(threads)
    try:
        return "ok", train_one(Path(path), cfg, rerun=False)
    except (ValueError, OSError, WorkersLostError) as err:
        return "error", str(err)


def _run_on_ray(spec: CompareSpec, jobs: list[Job], done) -> None:
    """Each unfinished job as a Ray task that declares its CPUs (the run's sampling workers) and is
    started again, up to ``spec.ray_retries`` times, when its worker or node dies."""
    from gpskit.experiment.runner import CHECKPOINT, Run
    from gpskit.experiment.storage import load_npz
    from gpskit.sampling_ray import lost_worker_errors, require_ray
    from gpskit.threads import chosen_threads

    ray = require_ray("--ray")
    remote = ray.remote(_train_task)
    threads = chosen_threads()
    pending = {}
    for job in jobs:
        rows = finished_rows(job.path, job.cfg, spec.rerun)
        if rows is not None:
            done(job, rows, 0.0, "skipped")
            continue
        if spec.rerun:
            # Replaced here, once, so that a retried task continues the new run's checkpoint.
            Run.create(job.path, job.cfg, overwrite=True).lock.release()
        ref = remote.options(num_cpus=job.cfg.workers, max_retries=spec.ray_retries,
                             retry_exceptions=False).remote(str(job.path), job.cfg, threads)
        pending[ref] = job
    lost_errors = lost_worker_errors(ray)
    lost: list[tuple[Job, BaseException]] = []
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        for ref in ready:
            job = pending.pop(ref)
            try:
                status, value = ray.get(ref)
            except lost_errors as err:
                lost.append((job, err))
                continue
            if status == "error":
                for other in pending:
                    ray.cancel(other, force=True)
                raise CompareError(value)
            done(job, *value)
    if lost:
        job, err = lost[0]
        held = load_npz(job.path / CHECKPOINT)[1].get("iteration", 0) if (job.path / CHECKPOINT).exists() else 0
        others = f" (and {len(lost) - 1} other runs)" if len(lost) > 1 else ""
        raise CompareError(f"{job.path}{others}: its Ray task was started {spec.ray_retries + 1} times and its "
                           f"worker died each time (--ray-retries {spec.ray_retries}; last: {type(err).__name__}); "
                           f"its checkpoint holds {held} iterations; run the same command again to continue it")


def run_sweeps(spec: CompareSpec, report) -> tuple[dict[str, dict], list[dict]]:
    """Run the sweeps; returns {method label: chosen overrides} and the sweep rows."""
    earlier = {}
    if (spec.out / "sweep.csv").exists():
        earlier = {(str(r.get("variant")), int(r["seed"])): r for r in read_csv(spec.out / "sweep.csv")}
    jobs, grids = [], []
    for m in spec.methods:
        grid = spec.sweeps.get(m.section)
        if not grid:
            continue
        budget = spec.count("sweep_budget", m)
        names = [g[0] for g in grid]
        settings = [dict(zip(names, combo)) for combo in itertools.product(*[g[1] for g in grid])]
        grids.append((m, settings))
        for setting in settings:
            variant = m.with_overrides(setting)
            for s in range(spec.count("sweep_seeds", m)):
                seed = SWEEP_SEED0 + s
                jobs.append(Job((variant.label, seed), spec.out / "sweep" / variant.slug / f"seed{seed}",
                                run_config(spec, variant, seed, budget)))
    results: dict[tuple, tuple[list[dict], float, str]] = {}

    def finished(job, rows, wall, what):
        if what == "skipped" and job.key in earlier:
            wall = float(earlier[job.key]["wall_s"])
        results[job.key] = (rows, wall, what)
        report(f"sweep {job.key[0]} seed {job.key[1]}: final distance {_final(rows):.3f}, last quarter "
               f"{late_distance(rows):.3f} ({what}, {wall:.0f} s)")

    run_jobs(spec, jobs, finished)
    chosen: dict[str, dict] = {}
    rows_out: list[dict] = []
    for m, settings in grids:
        scores = []
        for setting in settings:
            variant = m.with_overrides(setting)
            late, means = [], []
            for s in range(spec.count("sweep_seeds", m)):
                seed = SWEEP_SEED0 + s
                rows, wall, _ = results[(variant.label, seed)]
                late.append(late_distance(rows))
                means.append(float(np.mean([r["distance"] for r in rows])))
                rows_out.append({"method": m.label, "variant": variant.label,
                                 **{f"{m.section}.{k}": v for k, v in setting.items()},
                                 "seed": seed, "samples": rows[-1]["samples"], "final_distance": _final(rows),
                                 "last_quarter_distance": late[-1], "mean_distance": means[-1],
                                 "wall_s": round(wall, 1)})
            scores.append((float(np.mean(late)), float(np.mean(means)), setting))
        best = min(scores, key=lambda s: (s[0], s[1]))
        chosen[m.label] = best[2]
        report(f"sweep {m.label}: chose {best[2]} (mean distance over the last quarter {best[0]:.3f})")
    return chosen, rows_out


def run_compare(spec: CompareSpec, report=print) -> dict:
    """Run the comparison described by ``spec``; returns paths and the summary rows.

    comparison.csv and runs.csv are rewritten as each run finishes (holding the runs finished so
    far, in the order of the methods and seeds), so that a comparison stopped half-way shows what
    it has; the summary and the figure are written at the end."""
    check_budget(spec)
    for m in spec.methods:                    # refuse bad settings before any training
        run_config(spec, m, 0, spec.count("budget", m))
    spec.out.mkdir(parents=True, exist_ok=True)
    chosen, sweep_rows = run_sweeps(spec, report)
    if sweep_rows:
        write_csv(spec.out / "sweep.csv", sweep_rows)
        write_json(spec.out / "chosen.json", chosen)
    final_methods, jobs = [], []
    for m in spec.methods:
        fm = m.with_overrides(chosen.get(m.label, {}))
        final_methods.append((m, fm))
        for seed in range(spec.count("seeds", m)):
            jobs.append(Job((m.label, seed), spec.out / "runs" / fm.slug / f"seed{seed}",
                            run_config(spec, fm, seed, spec.count("budget", m))))
    labels = {m.label: fm.label for m, fm in final_methods}
    earlier_runs = _read_runs_csv(spec.out / "runs.csv")
    results: dict[tuple, tuple[list[dict], float, str]] = {}

    def tables():
        rows, runs = [], []
        for job in jobs:
            if job.key not in results:
                continue
            (label, seed), (run_rows, wall, what) = job.key, results[job.key]
            runs.append({"algo": label, "seed": seed, "run": str(job.path), "status": what,
                         "iterations": len(run_rows), "wall_s": round(wall, 1)})
            rows += [{"algo": label, "seed": seed, "samples": int(r["samples"]), "distance": float(r["distance"])}
                     for r in run_rows]
        return rows, runs

    def finished(job, run_rows, wall, what):
        label, seed = job.key
        results[job.key] = (run_rows, wall, what)
        report(f"{labels[label]} seed {seed}: {run_rows[-1]['samples']} samples, final distance "
               f"{_final(run_rows):.3f} ({what}, {wall:.0f} s)")
        rows, runs = tables()
        write_csv(spec.out / "comparison.csv", rows)
        _merge_runs_csv(spec.out / "runs.csv", runs, earlier_runs)

    run_jobs(spec, jobs, finished)
    rows, runs = tables()
    write_csv(spec.out / "comparison.csv", rows)
    _merge_runs_csv(spec.out / "runs.csv", runs, earlier_runs)
    failed: dict[str, int] = {}
    for r in runs:
        if r["status"].startswith("failed"):
            failed[r["algo"]] = failed.get(r["algo"], 0) + 1
    summary = summarize(rows, {m.label: fm for m, fm in final_methods}, failed)
    write_csv(spec.out / "summary.csv", summary)
    (spec.out / "summary.md").write_text(summary_markdown(summary, spec) + "\n")
    fig = plot_comparison(rows, spec.out / "comparison.png", title=f"{spec.task}: distance against real samples")
    return {"csv": spec.out / "comparison.csv", "figure": fig, "summary": summary, "chosen": chosen}


def _read_runs_csv(path: Path) -> dict:
    """{(algo, seed): row} of a runs.csv written by an earlier call (empty when there is none)."""
    if not path.exists():
        return {}
    return {(str(r["algo"]), int(r["seed"])): r for r in read_csv(path)}


def _merge_runs_csv(path: Path, runs: list[dict], old: dict) -> None:
    """Write ``runs``, keeping the wall time of a run trained by an earlier call (``old``) when
    this call only skipped it."""
    for r in runs:
        prev = old.get((r["algo"], r["seed"]))
        if r["status"] == "skipped" and prev is not None:
            r["wall_s"] = prev["wall_s"]
            r["status"] = f"skipped (trained earlier: {prev['status']})" if "skipped" not in str(prev["status"]) \
                else prev["status"]
    write_csv(path, runs)


# ------------------------------------------------------------------------------------ summary
def curves(rows: list[dict]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{algo: (samples [n], distance [seeds, n])}; a run that ended early (failed) is padded
    with NaN after its last iteration."""
    by: dict[str, dict[int, dict]] = {}
    for r in rows:
        by.setdefault(r["algo"], {}).setdefault(int(r["seed"]), {})[int(r["samples"])] = float(r["distance"])
    out = {}
    for algo, seeds in by.items():
        samples = np.array(sorted(set().union(*[set(v) for v in seeds.values()])))
        dist = np.array([[v.get(int(s), np.nan) for s in samples] for _, v in sorted(seeds.items())])
        out[algo] = (samples, dist)
    return out


def _nanmean(a, axis=0):
    with np.errstate(invalid="ignore"):
        n = np.sum(~np.isnan(a), axis=axis)
        return np.where(n > 0, np.nansum(a, axis=axis) / np.maximum(n, 1), np.nan)


def samples_to(samples: np.ndarray, dist: np.ndarray, threshold: float) -> tuple[int | None, int]:
    """First sample count at which the seed-mean distance is <= threshold (None if never), and
    the number of seeds whose distance ever is."""
    mean = _nanmean(dist)
    hit = np.flatnonzero(mean <= threshold)
    first = int(samples[hit[0]]) if hit.size else None
    return first, int(np.sum(np.nan_to_num(dist, nan=np.inf) <= threshold, axis=1).astype(bool).sum())


def _last(dist: np.ndarray) -> np.ndarray:
    """Each seed's last recorded distance."""
    return np.array([row[~np.isnan(row)][-1] for row in dist])


def summarize(rows: list[dict], methods: dict, failed: dict | None = None) -> list[dict]:
    """Per method: final distances over seeds, samples to 0.5 and 0.1, the runs that ended early
    (``failed``: {algo: number of runs}) and the settings."""
    failed = failed or {}
    out = []
    for algo, (samples, dist) in curves(rows).items():
        final = _last(dist)
        row = {"algo": algo, "seeds": dist.shape[0], "samples": int(samples[-1]),
               "final_mean": float(final.mean()), "final_std": float(final.std()),
               "final_min": float(final.min()), "final_max": float(final.max()),
               "inserted_final": int(np.sum(final < 0.1)),
               "ended_early": int(failed.get(algo, 0))}
        for thr in THRESHOLDS:
            first, n = samples_to(samples, dist, thr)
            row[f"samples_to_{thr}"] = "" if first is None else first
            row[f"seeds_reaching_{thr}"] = n
        m = methods.get(algo)
        row["settings"] = "" if m is None or not m.overrides else " ".join(f"{k}={v}" for k, v in m.overrides)
        out.append(row)
    return out


def summary_markdown(summary: list[dict], spec: CompareSpec | None = None) -> str:
    head = ("| method | settings | samples | final distance (mean ± std) | min-max | samples to 0.5 | "
            "samples to 0.1 |\n|---|---|---|---|---|---|---|")
    lines = [head]
    for r in summary:
        k = r["seeds"]
        s5 = f"{r['samples_to_0.5']} ({r['seeds_reaching_0.5']}/{k})" if r["samples_to_0.5"] != "" else \
            f"never ({r['seeds_reaching_0.5']}/{k})"
        s1 = f"{r['samples_to_0.1']} ({r['seeds_reaching_0.1']}/{k})" if r["samples_to_0.1"] != "" else \
            f"never ({r['seeds_reaching_0.1']}/{k})"
        early = f" ({r['ended_early']} ended early)" if r.get("ended_early") else ""
        lines.append(f"| {r['algo']} | {r['settings'] or '-'} | {r['samples']} | {r['final_mean']:.3f} ± "
                     f"{r['final_std']:.3f}{early} | {r['final_min']:.3f}-{r['final_max']:.3f} | {s5} | {s1} |")
    return "\n".join(lines)


def plot_comparison(rows: list[dict], path: Path, title: str = "") -> Path:
    """Mean (line) and min-max over seeds (band) of distance against real samples per method,
    iLQG (true dynamics) as a horizontal line at its final distance, and the 0.5 / 0.1 lines."""
    from gpskit.plots import _pyplot, save_figure

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9.5, 4.8))
    xmax = 1
    data = curves(rows)
    for algo, (samples, dist) in data.items():
        if algo.startswith("ilqg"):
            continue
        xmax = max(xmax, int(samples[-1]))
        line, = ax.plot(samples, _nanmean(dist), marker="o", ms=2.5, lw=1.4, label=algo)
        if dist.shape[0] > 1:
            ax.fill_between(samples, np.nanmin(dist, 0), np.nanmax(dist, 0), color=line.get_color(), alpha=0.15)
    for algo, (samples, dist) in data.items():
        if algo.startswith("ilqg"):
            level = float(_last(dist).mean())
            ax.axhline(level, color="tab:gray", lw=2, alpha=0.8, label=f"iLQG, true model ({level:.2f})")
    ax.axhline(0.5, color="k", ls="--", lw=1, label="peg in hole (0.5)")
    ax.axhline(0.1, color="k", ls=":", lw=1, label="inserted (0.1)")
    ax.set_xlim(0, xmax)
    ax.set_ylim(bottom=0)
    ax.set_xlabel("samples (real rollouts)")
    ax.set_ylabel("distance to hole bottom")
    if title:
        ax.set_title(title)
    ax.legend(fontsize=7.5, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    ax.grid(alpha=0.3)
    return save_figure(fig, path)


# ------------------------------------------------------------------------------------ CLI
def add_arguments(p) -> None:
    """The options of `gpskit compare` (cli.py adds the subcommand)."""
    from gpskit.cli import task_name
    from gpskit.tasks.registry import TASKS

    p.add_argument("task", type=task_name, metavar="TASK",
                   help=f"one of: {', '.join(sorted(TASKS))}, or gym:ENV_ID (with the --gym.* options)")
    p.add_argument("--algos", default=DEFAULT_ALGOS,
                   help="methods, comma-separated: ALGO[@SAMPLES][:FIELD=VALUE...]; without @SAMPLES the "
                        "paper's (lqr-flm 5 with the prior / 20 without, pilco 5, reps/rwr/cem 20 and 100, "
                        f"reps-synthetic 20, ilqg 1) (default: {DEFAULT_ALGOS})")
    p.add_argument("--seeds", action="append", metavar="[ALGO=]K",
                   help="seeds per method, 0..K-1; ALGO=K for one algorithm's methods (repeatable; default: 3)")
    p.add_argument("--budget", action="append", metavar="[ALGO=]N",
                   help="real samples per run; ALGO=N for one algorithm's (repeatable; default: 400)")
    p.add_argument("--out", type=Path, default=None, help="output directory (default: compare/TASK)")
    p.add_argument("--sweep", action="append", default=[], metavar="SECTION.FIELD=V1,V2,...",
                   help="hyperparameter values to try for a baseline, e.g. reps.epsilon=0.5,1,2 "
                        "(repeatable; the value with the lowest mean distance over the last quarter of the "
                        "iterations on the sweep seeds is used)")
    p.add_argument("--sweep-seeds", action="append", metavar="[ALGO=]K",
                   help="seeds per sweep value, numbered from 1000 (repeatable like --seeds; default: 2)")
    p.add_argument("--sweep-budget", action="append", metavar="[ALGO=]N",
                   help="real samples per sweep run, e.g. pilco=100 (repeatable; default: the budget)")
    p.add_argument("--ilqg-iterations", type=int, default=30, help="iterations of the iLQG reference (default: 30)")
    p.add_argument("--workers", type=int, default=1, help="sampling processes per run (default: 1)")
    p.add_argument("--rerun", action="store_true", help="train again runs that are already finished")
    p.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="train the runs as Ray tasks (gpskit[ray]), each declaring its --workers CPUs, on the "
                        "Ray cluster at ADDRESS (e.g. auto, ray://HEAD:10001); without ADDRESS on a local Ray "
                        "started for the comparison and shut down after it (put a bare --ray after TASK). --out "
                        "must be a path every node sees")
    p.add_argument("--ray-address", default=None, metavar="ADDRESS", help="the same as --ray ADDRESS")
    p.add_argument("--ray-retries", type=int, default=3, metavar="N",
                   help="with --ray: times a run's task is started again, from its last checkpoint, after its "
                        "worker or node died; then the comparison stops (default: 3)")


#: RunConfig fields that `gpskit compare` takes as options, the same for every method.
BASE_FIELDS = ("init", "init_var", "gym")


def _base_config(args) -> dict:
    """The RunConfig fields of BASE_FIELDS given as options (``--init``, ``--gym.seeds``, ...)."""
    from gpskit.experiment.config import GymConfig

    given = {k: v for k, v in vars(args).items() if k.split(".")[0] in BASE_FIELDS}
    base = {k: v for k, v in given.items() if "." not in k}
    gym = {k.split(".", 1)[1]: v for k, v in given.items() if k.startswith("gym.")}
    if gym:
        base["gym"] = GymConfig(**gym)
    return base


def main(args) -> int:
    for name in ("ilqg_iterations", "workers"):
        if getattr(args, name) < 1:
            raise CompareError(f"--{name.replace('_', '-')}: expected an integer >= 1, got {getattr(args, name)}")
    if args.ray_retries < 0:
        raise CompareError(f"--ray-retries: expected an integer >= 0, got {args.ray_retries}")
    if args.ray is not None and args.ray_address is not None and args.ray and args.ray != args.ray_address:
        raise CompareError(f"--ray-address: {args.ray_address!r} differs from --ray {args.ray!r}; give one of them")
    on_ray = args.ray is not None or args.ray_address is not None
    counts = {name: parse_counts("--" + name.replace("_", "-"), getattr(args, name))
              for name in ("seeds", "budget", "sweep_seeds", "sweep_budget")}
    counts["seeds"].setdefault("", 3)
    counts["budget"].setdefault("", 400)
    counts["sweep_seeds"].setdefault("", 2)
    methods = parse_methods(args.algos)
    base = _base_config(args)
    spec = CompareSpec(task=args.task, methods=methods, seeds=counts["seeds"], budget=counts["budget"],
                       base=base, out=args.out or Path("compare") / args.task.replace(":", "-"), sweeps=parse_sweeps(args.sweep, methods),
                       sweep_seeds=counts["sweep_seeds"], sweep_budget=counts["sweep_budget"],
                       ilqg_iterations=args.ilqg_iterations, rerun=args.rerun, workers=args.workers,
                       ray=on_ray, ray_retries=args.ray_retries)
    t0 = time.perf_counter()
    if on_ray:
        from gpskit.sampling_ray import ray_session

        with ray_session(args.ray_address or args.ray or None, what="--ray"):
            result = run_compare(spec)
    else:
        result = run_compare(spec)
    print(summary_markdown(result["summary"], spec))
    if result["chosen"]:
        print("chosen by the sweeps: " + json.dumps(result["chosen"]))
    print(f"wrote {result['csv']}, {spec.out / 'summary.md'} and {result['figure']} "
          f"({time.perf_counter() - t0:.0f} s)")
    return 0
