"""`gpskit compare`: the paper's comparison of LQR-FLM with the baselines (docs/comparison.md).

Each (method, seed) is an ordinary run directory under ``OUT/runs/`` trained for ``budget //
samples`` iterations (iLQG for ``ilqg_iterations``); finished runs are skipped unless ``rerun``,
shorter ones continued. ``OUT`` gets ``comparison.csv``, ``summary.csv``, ``summary.md``,
``runs.csv`` (wall times) and, with sweeps, ``sweep.csv`` and ``chosen.json``: the value of
lowest :func:`late_distance` over the seeds from ``SWEEP_SEED0`` (ties: lowest mean distance).
"""

from __future__ import annotations

import itertools
import logging
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gpskit.algorithms import ALGORITHMS
from gpskit.experiment.config import RunConfig, from_dict, is_gym_task, relevant_config, to_dict, with_earlier_settings
from gpskit.experiment.methods import CompareError, Method, section_class
from gpskit.experiment.runner import CHECKPOINT, CONFIG, Run
from gpskit.experiment.storage import load_npz, read_csv, read_json, write_csv, write_json
from gpskit.experiment.summary import summarize, summary_markdown
from gpskit.sampling import WorkersLostError
from gpskit.sampling_ray import lost_worker_errors, require_ray
from gpskit.tasks.base import SimulationError
from gpskit.tasks.registry import make_task
from gpskit.threads import apply_threads, chosen_threads

log = logging.getLogger(__name__)

SWEEP_SEED0 = 1000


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
    ilqg_iterations: int = 30
    rerun: bool = False
    workers: int = 1
    base: dict = field(default_factory=dict)     # extra RunConfig fields (init, init_var, ...)
    ray: bool = False                            # runs as Ray tasks (on the Ray the caller started)
    ray_retries: int = 3                         # times a run's Ray task is started again after it died

    def count(self, what: str, method: Method) -> int:
        """``seeds``, ``budget``, ``sweep_seeds`` or ``sweep_budget`` of ``method``'s algorithm."""
        d = getattr(self, what)
        for key in (method.algo, ""):       # the algorithm's own count, else the one for all
            if key in d:
                return d[key]
        return self.count(what.replace("sweep_", ""), method)


def run_config(spec: CompareSpec, method: Method, seed: int, budget: int) -> RunConfig:
    cls = section_class(method.section)
    try:
        section = from_dict(cls, dict(method.overrides))
        if getattr(section, "policy_samples", 0):
            raise ValueError("policy_samples: must be 0 in a comparison (the sample budget counts "
                             f"{method.samples} rollouts per condition per iteration), got {section.policy_samples}")
        per_iteration = ALGORITHMS[method.algo].rollouts_per_iteration(section, method.samples)
        iterations = spec.ilqg_iterations if method.algo == "ilqg" else budget // (per_iteration * _n_conditions(spec))
        kwargs = dict(spec.base)
        kwargs.update(task=spec.task, algo=method.algo, iterations=max(iterations, 1), samples=method.samples,
                      seed=seed, workers=spec.workers)
        kwargs[method.section] = section
        return RunConfig(**kwargs)
    except (TypeError, ValueError) as err:
        raise CompareError(f"{method.label}: {err}") from None


_NCOND: dict[str, int] = {}


def _n_conditions(spec: CompareSpec) -> int:
    if is_gym_task(spec.task):     # the conditions are the reset seeds of the gym section
        from gpskit.tasks.gym_rewards import parse_seeds

        gym = spec.base.get("gym")
        return len(parse_seeds(gym.seeds)) if gym is not None else 1
    task = spec.task
    if task not in _NCOND:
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
        try:
            section = from_dict(section_class(m.section), dict(m.overrides))
            per_iteration = ALGORITHMS[m.algo].rollouts_per_iteration(section, m.samples)
        except (TypeError, ValueError) as err:
            raise CompareError(f"{m.label}: {err}") from None
        for budget, what in checks:
            if budget < per_iteration * n_cond:
                raise CompareError(f"{what} {budget} is smaller than one iteration of {m.label} "
                                   f"({per_iteration * n_cond} samples)")


def _differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _differences(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}: {va!r} != {vb!r}")
    return out


def _check_held(path: Path, cfg: RunConfig) -> None:
    """Refuse a run directory that holds a run with other deciding settings than ``cfg``."""
    # Through RunConfig, so that fields added since the run was written count as the values
    # that reproduce it (their defaults, or the earlier settings of with_earlier_settings).
    held = to_dict(from_dict(RunConfig, with_earlier_settings(read_json(path / CONFIG, "a run config"))))
    diff = _differences(relevant_config(held, cfg.algo), relevant_config(to_dict(cfg), cfg.algo))
    if diff:
        raise CompareError(f"{path}: holds a run with other settings ({'; '.join(diff[:3])}); "
                           "pass --rerun to replace it or choose another --out")


def _held_run(path: Path, cfg: RunConfig, rerun: bool):
    """The run in ``path`` unless there is none or it is to be rerun; refuses one with other settings."""
    if rerun or not (path / CHECKPOINT).exists():
        return None
    _check_held(path, cfg)
    return Run.load(path)


def finished_rows(path: Path, cfg: RunConfig, rerun: bool) -> list[dict] | None:
    """The rows of the run in ``path`` if it has finished ``cfg``'s iterations (see :func:`_held_run`)."""
    run = _held_run(path, cfg, rerun)
    return run.rows[:cfg.iterations] if run is not None and run.iteration >= cfg.iterations else None


def train_one(path: Path, cfg: RunConfig, rerun: bool) -> tuple[list[dict], float, str]:
    """Train (or skip, or continue) one run; returns its rows, wall time and what was done."""
    t0 = time.perf_counter()
    run = _held_run(path, cfg, rerun)
    if run is None:
        return _train(Run.create(path, cfg, overwrite=True), cfg, t0, "trained")
    if run.iteration >= cfg.iterations:
        return run.rows[:cfg.iterations], 0.0, "skipped"
    return _train(run, cfg, t0, "continued")


def _train(run, cfg: RunConfig, t0: float, what: str) -> tuple[list[dict], float, str]:
    """Train ``run`` to ``cfg.iterations``; a run whose algorithm or simulation breaks down
    keeps the iterations it finished and is reported as failed (the comparison goes on)."""
    try:
        rows = run.train(iterations=cfg.iterations, progress=False)
    except (ArithmeticError, SimulationError, np.linalg.LinAlgError) as err:
        if not run.rows:
            raise CompareError(f"{run.path}: failed in its first iteration ({type(err).__name__}: {err})") from None
        msg = " ".join(str(err).split())[:160]
        return run.rows, time.perf_counter() - t0, f"failed after {len(run.rows)} iterations ({type(err).__name__}: {msg})"
    return rows, time.perf_counter() - t0, what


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
    apply_threads(threads)
    try:
        return "ok", train_one(Path(path), cfg, rerun=False)
    except (ValueError, OSError, WorkersLostError) as err:
        return "error", str(err)


def _run_on_ray(spec: CompareSpec, jobs: list[Job], done) -> None:
    """Each unfinished job as a Ray task that declares its CPUs (the run's sampling workers) and is
    started again, up to ``spec.ray_retries`` times, when its worker or node dies."""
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
    earlier = _earlier_rows(spec.out / "sweep.csv", "variant")
    jobs, grids = [], []
    for m in spec.methods:
        grid = spec.sweeps.get(m.section)
        if not grid:
            continue
        budget = spec.count("sweep_budget", m)
        names = [g[0] for g in grid]
        settings = [dict(zip(names, combo)) for combo in itertools.product(*[g[1] for g in grid])]
        seeds = [SWEEP_SEED0 + s for s in range(spec.count("sweep_seeds", m))]
        grids.append((m, settings, seeds))
        for setting in settings:
            variant = m.with_overrides(setting)
            jobs += [Job((variant.label, seed), spec.out / "sweep" / variant.slug / f"seed{seed}",
                         run_config(spec, variant, seed, budget)) for seed in seeds]
    results: dict[tuple, tuple[list[dict], float, str]] = {}

    def finished(job, rows, wall, what):
        if what == "skipped" and job.key in earlier:
            wall = float(earlier[job.key]["wall_s"])
        results[job.key] = (rows, wall, what)
        report(f"sweep {job.key[0]} seed {job.key[1]}: final distance {rows[-1]['distance']:.3f}, last quarter "
               f"{late_distance(rows):.3f} ({what}, {wall:.0f} s)")

    run_jobs(spec, jobs, finished)
    chosen: dict[str, dict] = {}
    rows_out: list[dict] = []
    for m, settings, seeds in grids:
        scores = []
        for setting in settings:
            variant = m.with_overrides(setting)
            late, means = [], []
            for seed in seeds:
                rows, wall, _ = results[(variant.label, seed)]
                late.append(late_distance(rows))
                means.append(float(np.mean([r["distance"] for r in rows])))
                rows_out.append({"method": m.label, "variant": variant.label,
                                 **{f"{m.section}.{k}": v for k, v in setting.items()},
                                 "seed": seed, "samples": rows[-1]["samples"], "final_distance": rows[-1]["distance"],
                                 "last_quarter_distance": late[-1], "mean_distance": means[-1],
                                 "wall_s": round(wall, 1)})
            scores.append((float(np.mean(late)), float(np.mean(means)), setting))
        best = min(scores, key=lambda s: (s[0], s[1]))
        chosen[m.label] = best[2]
        report(f"sweep {m.label}: chose {best[2]} (mean distance over the last quarter {best[0]:.3f})")
    return chosen, rows_out


def run_compare(spec: CompareSpec, report=print) -> dict:
    """Run the comparison described by ``spec``; returns the csv's path, its rows (for the figure),
    the summary rows and the sweeps' choices. comparison.csv and runs.csv are rewritten as each run
    finishes, so that a comparison stopped half-way shows what it has."""
    check_budget(spec)
    for m in spec.methods:                    # refuse bad settings before any training
        run_config(spec, m, 0, spec.count("budget", m))
    spec.out.mkdir(parents=True, exist_ok=True)
    chosen, sweep_rows = run_sweeps(spec, report)
    if sweep_rows:
        write_csv(spec.out / "sweep.csv", sweep_rows)
        write_json(spec.out / "chosen.json", chosen)
    final, jobs = {}, []           # {method label: the method with the sweeps' choice}
    for m in spec.methods:
        fm = final[m.label] = m.with_overrides(chosen.get(m.label, {}))
        for seed in range(spec.count("seeds", m)):
            jobs.append(Job((m.label, seed), spec.out / "runs" / fm.slug / f"seed{seed}",
                            run_config(spec, fm, seed, spec.count("budget", m))))
    earlier_runs = _earlier_rows(spec.out / "runs.csv", "algo")
    results: dict[tuple, tuple[list[dict], float, str]] = {}

    def write_tables():
        """comparison.csv and runs.csv of the runs finished so far."""
        rows, runs = [], []
        for job in jobs:
            if job.key not in results:
                continue
            (label, seed), (run_rows, wall, what) = job.key, results[job.key]
            runs.append({"algo": label, "seed": seed, "run": str(job.path), "status": what,
                         "iterations": len(run_rows), "wall_s": round(wall, 1)})
            rows += [{"algo": label, "seed": seed, "samples": int(r["samples"]), "distance": float(r["distance"])}
                     for r in run_rows]
        write_csv(spec.out / "comparison.csv", rows)
        _merge_runs_csv(spec.out / "runs.csv", runs, earlier_runs)
        return rows, runs

    def finished(job, run_rows, wall, what):
        label, seed = job.key
        results[job.key] = (run_rows, wall, what)
        report(f"{final[label].label} seed {seed}: {run_rows[-1]['samples']} samples, final distance "
               f"{run_rows[-1]['distance']:.3f} ({what}, {wall:.0f} s)")
        write_tables()

    run_jobs(spec, jobs, finished)
    rows, runs = write_tables()
    failed = Counter(r["algo"] for r in runs if r["status"].startswith("failed"))
    summary = summarize(rows, final, failed)
    write_csv(spec.out / "summary.csv", summary)
    (spec.out / "summary.md").write_text(summary_markdown(summary) + "\n")
    return {"csv": spec.out / "comparison.csv", "rows": rows, "summary": summary, "chosen": chosen}


def _earlier_rows(path: Path, name: str) -> dict:
    """{(row[name], seed): row} of a runs.csv or sweep.csv an earlier call wrote (empty when there is none)."""
    return {(str(r.get(name)), int(r["seed"])): r for r in read_csv(path)} if path.exists() else {}


def _merge_runs_csv(path: Path, runs: list[dict], old: dict) -> None:
    """Write ``runs``, keeping the wall time from ``old`` of a run this call only skipped."""
    for r in runs:
        prev = old.get((r["algo"], r["seed"]))
        if r["status"] == "skipped" and prev is not None:
            r["wall_s"] = prev["wall_s"]
            r["status"] = f"skipped (trained earlier: {prev['status']})" if "skipped" not in str(prev["status"]) \
                else prev["status"]
    write_csv(path, runs)
