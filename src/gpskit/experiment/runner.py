"""The runner: wires a task, a sampler and an algorithm into a run directory (docs/architecture.md,
"Run directories": its files, and what is checked when a run is loaded)."""

from __future__ import annotations

import functools
import logging
import os
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

from gpskit.algorithms import ALGORITHMS
from gpskit.algorithms.base import Algorithm
from gpskit.experiment.config import (GYM_PREFIX, RunConfig, config_digest, config_file_dict, from_dict, is_gym_task,
                                      to_dict, with_earlier_settings)
from gpskit.experiment.storage import (RunDirError, csv_text, flatten, inside, load_npz, read_csv, read_json,
                                       remove_orphan_temporaries, require_run_dir, save_npz, write_csv, write_json)
from gpskit.sampling import SampleBatch, Sampler, WorkersLostError
from gpskit.threads import chosen_threads
from gpskit.tasks.base import Task
from gpskit.tasks.registry import make_task
from gpskit.trajopt import init_lqr, init_pd
from gpskit.types import LinearGaussianController

log = logging.getLogger(__name__)

CHECKPOINT = "checkpoint.npz"
CONFIG = "config.json"
TASK = "task.json"
METRICS = "metrics.csv"
LOCK = ".lock"
#: What a run writes into its directory; ``--overwrite`` removes these and nothing else.
RUN_FILES = (CHECKPOINT, CONFIG, TASK, METRICS, "eval.json")
RUN_GLOBS = ("samples/iter_*.npz", "plots/distance.png", "plots/success.png", "plots/traces.png",
             "plots/policy_holes.png", "plots/filmstrip.png", "plots/final.gif", "plots/final.mp4")


class RunLock:
    """An exclusive OS lock (``flock``) on ``RUN/.lock`` while a process writes a run; the kernel drops
    it when its process dies, so a killed run never blocks its resume."""

    def __init__(self, path: Path):
        self.path = Path(path) / LOCK
        self._fd: int | None = None

    def acquire(self) -> None:
        import fcntl

        if self._fd is not None:
            return
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise RunDirError(f"{self.path.parent}: another gpskit process is writing this run (it holds "
                              f"{self.path}); wait for it to finish or stop it") from None
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def make_task_factory(cfg: RunConfig) -> Callable[[], Task]:
    """A picklable factory of the run's task (the sampling workers build their own from it)."""
    if is_gym_task(cfg.task):
        from gpskit.tasks.gym_rewards import make_gym_task, parse_kwargs, parse_seeds

        g = cfg.gym
        return functools.partial(make_gym_task, cfg.task[len(GYM_PREFIX):], seeds=parse_seeds(g.seeds),
                                 env_kwargs=parse_kwargs(g.kwargs), steps=g.steps, smooth=g.smooth,
                                 terminate=g.terminate)
    return functools.partial(make_task, cfg.task)


def make_algorithm(cfg: RunConfig, task: Task) -> Algorithm:
    return ALGORITHMS[cfg.algo](cfg.algo_config, task)


def initial_controllers(cfg: RunConfig, task: Task):
    """One initial controller per condition: PD or LQR on the actuated joints (the task's
    ``q_index``/``qdot_index``), or zero-mean Gaussian actions of variance ``init_var``."""
    if cfg.init == "zero":
        return [zero_controller(task.T, task.dU, task.dX, cfg.init_var) for _ in range(task.n_conditions)]
    if task.q_index is None:
        why = task.joints_missing or f"{task.name} does not say where its joints are in the state"
        raise ValueError(f"init: {cfg.init} needs the actuated joints' positions and velocities in the "
                         f"state ({why}); use --init zero")
    q, qdot = task.q_index[:task.dU], task.qdot_index[:task.dU]
    if cfg.init == "pd":
        return [init_pd(task.x0(c), q, qdot, task.T, kp=cfg.init_kp, kd=cfg.init_kd, init_var=cfg.init_var)
                for c in range(task.n_conditions)]
    return [init_lqr(task.x0(c), q, qdot, task.T, task.dt, init_var=cfg.init_var) for c in range(task.n_conditions)]


def zero_controller(T: int, dU: int, dX: int, var: float):
    """Zero-mean Gaussian actions with covariance ``var`` · I, no feedback: needs no joint layout."""
    return LinearGaussianController(np.zeros((T, dU, dX)), np.zeros((T, dU)),
                                    np.tile(float(var) * np.eye(dU), (T, 1, 1)))


def make_sampler(cfg: RunConfig) -> Sampler:
    if cfg.sampler == "ray":
        from gpskit.sampling_ray import RaySampler

        return RaySampler(make_task_factory(cfg), workers=cfg.workers)
    return Sampler(make_task_factory(cfg), workers=cfg.workers)


def sample_seeds(seed: int, iteration: int, condition: int, n: int, stream: int = 0) -> list[int]:
    """Seeds of the rollouts of one (iteration, condition), independent of everything else.
    ``stream`` 1 seeds an algorithm's extra rollouts (:meth:`Algorithm.extra_actors`)."""
    ss = np.random.SeedSequence([seed, iteration, condition] + ([stream] if stream else []))
    return [int(s) for s in ss.generate_state(n, dtype=np.uint32)]


def task_differences(then: dict, now: dict, tol: float = 1e-9) -> list[str]:
    """The entries in which two task records (``Task.describe()``) differ, as readable lines."""
    out = []
    for key in sorted(set(then) | set(now)):
        both = key in then and key in now
        if both and (then[key] == now[key] or _numbers_close(then[key], now[key], tol)):
            continue
        if both and key == "x0":
            out.append("x0: the initial states differ (start pose or hole positions)")
            continue
        a, b = (repr(record[key]) if key in record else "absent" for record in (then, now))
        out.append(f"{key}: {a} in the run, {b} now")
    return out


def _numbers_close(a, b, tol: float) -> bool:
    """Whether a and b are numbers or nested lists of numbers of one shape within ``tol``."""
    if isinstance(a, (str, type(None))) or isinstance(b, (str, type(None))):
        return False
    try:
        a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    except (TypeError, ValueError):
        return False
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=0.0, atol=tol))


class Run:
    """A run directory with its config, algorithm and state."""

    def __init__(self, path: Path, cfg: RunConfig, config_sha256: str | None = None):
        self.path = Path(path)
        self.cfg = cfg
        #: Digest of the deciding settings as config.json holds them (see _check_ties).
        self.config_sha256 = config_digest(to_dict(cfg)) if config_sha256 is None else config_sha256
        self.task = make_task_factory(cfg)()
        self.algo = make_algorithm(cfg, self.task)
        self.rows: list[dict] = []
        self.state = None
        self.lock = RunLock(self.path)
        #: The threads the checkpoint was written with (:func:`_thread_record`; None: not
        #: recorded, or a new run).
        self.threads_then: int | str | None = None

    @classmethod
    def create(cls, path: Path, cfg: RunConfig, overwrite: bool = False) -> "Run":
        path = Path(path)
        if path.exists() and not path.is_dir():
            raise RunDirError(f"{path}: exists and is not a directory; choose another --out")
        enclosing = next((p for p in path.absolute().parents if (p / CONFIG).is_file() and (p / TASK).is_file()), None)
        if enclosing is not None:
            raise RunDirError(f"{path}: inside the run directory {enclosing}; choose an --out outside it")
        held = (path / CHECKPOINT).exists() or (path / METRICS).exists()
        if held and not overwrite:
            raise RunDirError(f"{path}: already holds a run; use `gpskit resume {path}`, --overwrite or another --out")
        run = cls(path, cfg)
        init = initial_controllers(cfg, run.task)    # refused settings leave no directory behind
        path.mkdir(parents=True, exist_ok=True)
        run.lock.acquire()
        if overwrite:
            _remove_run_files(path)
        write_json(path / CONFIG, config_file_dict(cfg))
        write_json(path / TASK, run.task.describe())
        run.state = run.algo.init_state(init, cfg.seed)
        return run

    @classmethod
    def load(cls, path: Path, repair: bool = False) -> "Run":
        """The run in ``path``, refused with a one-line error when its files are missing, corrupt or
        disagree with each other. ``repair``: accept a metrics.csv whose extra rows are not
        metrics rows (``gpskit resume`` then rewrites it from the checkpoint)."""
        path = Path(path)
        require_run_dir(path)
        data = read_json(path / CONFIG, "a run config")
        try:
            earlier = with_earlier_settings(data)
        except ValueError as err:
            raise RunDirError(f"{path / CONFIG}: {err}") from None
        try:
            cfg = from_dict(RunConfig, earlier)
        except (TypeError, ValueError) as err:
            raise RunDirError(f"{path / CONFIG}: not a gpskit run config ({err})") from None
        if missing := [k for k in ("task", "algo") if k not in data]:   # always written; the digest needs algo
            raise RunDirError(f"{path / CONFIG}: {missing[0]}: missing (a run config names its task and algo)")
        # The file's own digest, not the config's: fields added to the config since the run was
        # written (at their defaults) do not count as an edit.
        run = cls(path, cfg, config_digest(data))
        run._check_task()
        run.state = run.algo.init_state(initial_controllers(cfg, run.task), cfg.seed)
        if (path / CHECKPOINT).exists():
            arrays, meta = load_npz(path / CHECKPOINT)
            fresh = {k: list(v.shape) for k, v in flatten(run.algo.state_arrays(run.state)).items() if v.size}
            try:
                run.state = run.algo.load_state(arrays["state"])
            except (KeyError, ValueError, TypeError) as err:
                raise RunDirError(f"{path / CHECKPOINT}: checkpoint does not match the run's config "
                                  f"({type(err).__name__}: {err})") from None
            run.rows = meta.get("rows", [])
            for key, a in flatten(arrays["state"]).items():    # a new state's shapes (empty arrays grow with data)
                if fresh.get(key, list(a.shape)) != list(a.shape):
                    raise RunDirError(f"{path / CHECKPOINT}: state/{key}: shape {list(a.shape)}, expected {fresh[key]}")
            if run.state.iteration != len(run.rows):
                raise RunDirError(f"{path / CHECKPOINT}: state/iteration is {run.state.iteration}, but it has "
                                  f"{len(run.rows)} rows")
            run.threads_then = meta.get("threads")
            run._check_ties(meta, repair)
        else:
            # A kill inside the first iteration leaves at most its samples (iter_0000, which a new
            # start draws again identically); anything more means the checkpoint was lost.
            done = len(read_csv(path / METRICS)) if (path / METRICS).exists() else 0
            later = [f for f in (path / "samples").glob("iter_*.npz") if f.name != "iter_0000.npz"]
            if done or later:
                raise RunDirError(f"{path / CHECKPOINT}: missing, but the run has {done} rows in {METRICS} "
                                  f"and {len(later) + 1} iterations of samples; refusing to start it again over "
                                  "them (train with --overwrite to discard them)")
        return run

    def _check_ties(self, meta: dict, repair: bool = False) -> None:
        """Refuse files of the run that disagree with its checkpoint: a config.json edited since
        the checkpoint was written, or a metrics.csv with rows the checkpoint does not have (rows
        that are not metrics rows at all only without ``repair``)."""
        want = meta.get("config_sha256")
        if want is not None and self.config_sha256 != want:
            raise RunDirError(f"{self.path / CONFIG}: settings that decide the run changed since its checkpoint "
                              "was written; put the original back, or train a new run with the new settings")
        if (self.path / METRICS).exists():
            try:
                rows = read_csv(self.path / METRICS)
            except (OSError, UnicodeDecodeError, ValueError) as err:
                raise RunDirError(f"{self.path / METRICS}: unreadable ({err})") from None
            # Metrics rows the checkpoint does not have, or other iterations than its own at the
            # same places: this checkpoint is not the run's last (a repair would lose those rows).
            good = [i for i, r in enumerate(rows) if _is_metrics_row(r)]
            if good and good[-1] >= len(self.rows):
                raise RunDirError(f"{self.path / METRICS}: has {len(good)} rows but {CHECKPOINT} has "
                                  f"{len(self.rows)}; the checkpoint is not this run's last")
            if any((rows[i]["iteration"], rows[i]["samples"]) != (self.rows[i]["iteration"], self.rows[i]["samples"])
                   for i in good):
                raise RunDirError(f"{self.path / METRICS}: its rows are not those of {CHECKPOINT} (iterations "
                                  "and samples differ); the checkpoint is not this run's")
            bad = next((i for i, r in enumerate(rows, 1) if not _is_metrics_row(r)), None)
            if bad is not None and len(rows) > len(self.rows) and not repair:
                raise RunDirError(f"{self.path / METRICS}: row {bad} is not a metrics row; `gpskit resume "
                                  f"{self.path}` rewrites the file from {CHECKPOINT}")

    def _check_task(self) -> None:
        """Refuse a run whose task (task.json, written at creation) differs from the one this
        version of gpskit builds from its config, e.g. after a task's default friction changed."""
        if not (self.path / TASK).exists():
            log.warning("%s: no %s (the run predates task records), so it cannot be checked that "
                        "the task is the one it was trained on", self.path, TASK)
            return
        diffs = task_differences(read_json(self.path / TASK, "a task record"), self.task.describe())
        if diffs:
            raise RunDirError(f"{self.path}: the run was trained on another {self.cfg.task} than the one "
                              f"gpskit builds now ({'; '.join(diffs)}); train a new run")

    @property
    def iteration(self) -> int:
        return len(self.rows)

    def train(self, iterations: int | None = None, progress: bool | None = None) -> list[dict]:
        """Run until ``iterations`` (default: the config's) have finished, checkpointing each.
        The run directory is locked from :meth:`create` (or from here) until this returns."""
        total = self.cfg.iterations if iterations is None else iterations
        n = self.cfg.samples_per_iteration
        self.lock.acquire()     # creates RUN/.lock: an unwritable run directory fails here, before any rollout
        sampler = None
        try:
            inside(self.path, self.path / "samples" / "x").parent.mkdir(exist_ok=True)
            for tmp in remove_orphan_temporaries(self.path):
                log.info("removed %s, left by an interrupted write", tmp)
            self.complete_metrics()
            if total > self.cfg.iterations:     # config.json says what the run trains to (resume --iterations)
                write_json(self.path / CONFIG, {**read_json(self.path / CONFIG, "a run config"), "iterations": total})
            now = _thread_record()
            if self.rows and self.threads_then is not None and now != self.threads_then:
                log.warning("%s: continuing with threads = %s a run written with threads = %s; its later "
                            "iterations may round differently from an uninterrupted run's%s", self.path, now,
                            self.threads_then, f" (give --threads {self.threads_then} to continue it exactly)"
                            if isinstance(self.threads_then, int) else "")
            sampler = make_sampler(self.cfg)
            show = sys.stderr.isatty() if progress is None else progress
            with _Progress(show, total, self.iteration, self.cfg) as bar:
                while self.iteration < total:
                    it = self.iteration
                    t0 = time.perf_counter()
                    batches = [sampler.sample(actor, c, sample_seeds(self.cfg.seed, it, c, n))
                               for c, actor in enumerate(self.algo.actors(self.state))]
                    extra_plan = self.algo.extra_actors(self.state)
                    extra = None
                    if extra_plan is not None:
                        actors, m = extra_plan
                        extra = [sampler.sample(actor, c, sample_seeds(self.cfg.seed, it, c, m, stream=1))
                                 for c, actor in enumerate(actors)]
                    t1 = time.perf_counter()
                    self.state, row = self.algo.iteration(self.state, batches, extra=extra)
                    t2 = time.perf_counter()
                    trials = self._line_search(sampler)
                    searching = time.perf_counter() - t2    # mostly its rollouts: counted as sampling
                    row = with_success(row, batches)
                    returns = [b.returns for b in batches if b.returns is not None]
                    if returns:     # the env's own return, beside the task's distance
                        row["return"] = float(np.mean(np.concatenate(returns)))
                    row["failed_rollouts"] = sum(len(b.failed_seeds) for b in batches + (extra or []))
                    row.update(time_sampling=round(t1 - t0 + searching, 4), time_update=round(t2 - t1, 4))
                    if trials is not None:
                        info, trials, unstable = trials
                        row.update(info)
                        row["failed_rollouts"] += unstable
                    self._save_iteration(it, batches, row, extra, trials)
                    bar.update(row)
        except WorkersLostError as err:
            where = (f"its checkpoint after iteration {self.iteration} is in {self.path}; `gpskit resume "
                     f"{self.path}` continues from it") if self.iteration else "no iteration had finished"
            raise WorkersLostError(f"{err}; stopped ({where})") from None
        finally:
            if sampler is not None:
                sampler.close()
            self.lock.release()
        return self.rows

    def _line_search(self, sampler) -> tuple[dict, list[tuple[SampleBatch, np.ndarray]], int] | None:
        """The algorithm's candidates rolled out once each without noise, the state set to its
        choice; the metrics it adds, per condition the trial rollouts that stayed stable with
        their candidates' indices (0: the step itself), and how many went unstable (None: no
        candidates)."""
        plan = self.algo.candidates(self.state)
        if plan is None:
            return None
        trials = [[sampler.trial(actor, c) for actor, _ in cands] for c, cands in enumerate(plan)]
        kept = []
        for ts in trials:
            good = [(i, t) for i, t in enumerate(ts) if t is not None]
            if good:
                kept.append((SampleBatch.stack([t for _, t in good]), np.array([i for i, _ in good])))
        self.state, info = self.algo.choose(self.state, plan, trials)
        return info, kept, sum(t is None for ts in trials for t in ts)

    def complete_metrics(self) -> None:
        """Write metrics.csv from the checkpoint's rows where it differs from them (a kill between
        writing the checkpoint and metrics.csv, or an edited file); the caller holds the run's lock."""
        path = self.path / METRICS
        if not self.rows:
            return
        try:
            same = path.read_bytes() == csv_text(self.rows).encode()
        except OSError:
            same = False
        if not same:
            write_csv(path, self.rows)

    def _save_iteration(self, it: int, batches: list[SampleBatch], row: dict,
                        extra: list[SampleBatch] | None = None,
                        trials: list[tuple[SampleBatch, np.ndarray]] | None = None) -> None:
        def arrays(b):      # save_npz drops the None entries (no success test, no env return)
            return {"X": b.X, "U": b.U, "distance": b.distance, "seeds": b.seeds, "success": b.success,
                    "return": b.returns}

        content = {f"cond{b.condition}": arrays(b) for b in batches}
        content.update({f"extra{b.condition}": arrays(b) for b in extra or []})
        # A trial's seed means nothing (no noise): -1, as a noiseless rollout's; "candidate" says
        # which candidate each row is.
        content.update({f"trial{b.condition}": {**arrays(b), "seeds": np.full(b.N, -1), "candidate": index}
                        for b, index in trials or []})
        save_npz(inside(self.path, self.path / "samples" / f"iter_{it:04d}.npz"), content)
        self.rows.append(row)
        save_npz(self.path / CHECKPOINT, {"state": self.algo.state_arrays(self.state)},
                 meta={"rows": self.rows, "iteration": len(self.rows),
                       "config_sha256": self.config_sha256, "threads": _thread_record()})
        write_csv(self.path / METRICS, self.rows)


def _thread_record() -> int | str:
    """The thread count this process set (:func:`gpskit.threads.set_threads`), else ``'default'``."""
    n = chosen_threads()
    return "default" if n is None else n


def _is_metrics_row(row: dict) -> bool:
    """A row of metrics.csv as gpskit writes it: integer iteration and samples counts."""
    return all(isinstance(row.get(k), int) for k in ("iteration", "samples"))


def with_success(row: dict, batches: list[SampleBatch]) -> dict:
    """``row`` with a ``success`` entry after ``distance``: the share of the batches' rollouts
    that succeed, for a task that defines success (every batch has ``success``); else ``row``."""
    if not batches or any(b.success is None for b in batches):
        return row
    share = float(np.mean(np.concatenate([b.success for b in batches])))
    keys = list(row)
    at = keys.index("distance") + 1 if "distance" in row else len(keys)
    return {**{k: row[k] for k in keys[:at]}, "success": share, **{k: row[k] for k in keys[at:]}}


def _remove_run_files(path: Path) -> None:
    """Delete what a run wrote into ``path`` (RUN_FILES, RUN_GLOBS); other files stay."""
    for f in [path / name for name in RUN_FILES] + [f for pattern in RUN_GLOBS for f in path.glob(pattern)]:
        if f.is_file() or f.is_symlink():
            f.unlink()
    remove_orphan_temporaries(path)


class _Progress:
    """A rich progress bar per iteration on a terminal; plain log lines otherwise."""

    def __init__(self, show: bool, total: int, done: int, cfg: RunConfig):
        self.show, self.total, self.done, self.cfg = show, total, done, cfg
        self._progress = None

    def __enter__(self):
        if self.show:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                                      TimeElapsedColumn(), TextColumn("{task.fields[info]}"))
            self._progress.start()
            self._task = self._progress.add_task(f"{self.cfg.task} {self.cfg.algo}", total=self.total,
                                                 completed=self.done, info="")
        return self

    def update(self, row: dict) -> None:
        ret = f"return {row['return']:.4g}  " if "return" in row else ""
        # The KL step and eta of the algorithms that have them (not CEM, REPS, PILCO, ...).
        kl = "".join(f"  {name} {row[key]:.3g}" for key, name in (("kl_bound", "KL step"), ("eta", "eta"))
                     if isinstance(row.get(key), (int, float)) and np.isfinite(row[key]))
        info = f"samples {row['samples']}  distance {row['distance']:.3f}  cost {row['cost']:.4g}  {ret}".rstrip() + kl
        if self._progress is not None:
            self._progress.update(self._task, advance=1, info=info)
        else:
            log.info("iteration %d: %s", row["iteration"], info)

    def __exit__(self, *exc):
        if self._progress is not None:
            self._progress.stop()
        return False
