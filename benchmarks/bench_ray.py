"""What more workers buy: sampling throughput per sampler, and where an iteration's time goes.

``throughput``: rollouts per second on peg3d (a fixed PD controller, one condition, T = 100) for
the serial sampler, the process pool and the Ray actors with 1 and 2 workers. Each sampler draws
``--batches`` batches of ``--rollouts`` rollouts; the first (which starts the pool or the
actors) is timed apart as the start-up, the others give the steady rate; within a round the
samplers take turns batch by batch, and the median of ``--repeats`` rounds is shown. The Ray rows
run on a local Ray started before the timing (its own start-up is reported apart); a process
pool of 1 worker is the serial sampler (the sampler runs one worker in-process). "2 independent
processes" runs the serial case in two processes at once that share nothing: what this machine
gives two busy processes, the ceiling of any 2-worker sampler.

``breakdown``: one MDGPS iteration on peg3d split into sampling, dynamics fit (prior update and
the linear-Gaussian fit), trajectory step (cost expansion, step adaptation and the KL-constrained
update), policy training (the S-step) and the rest (policy linearisation, the KL and metric
evaluations), as N (rollouts per condition), T (steps) and the number of conditions (hole
positions) grow one at a time from N = 5, T = 100, 1 condition (``--N``, ``--T``,
``--conditions``: the first value is the base), serial sampling. The parts are timed by
wrapping the functions MDGPS calls; iteration 0 (which also fits the first policy) is left out.

    flock /tmp/gpskit-cpu.lock python benchmarks/bench_ray.py throughput --rollouts 20 --batches 6 --repeats 3
    flock /tmp/gpskit-cpu.lock python benchmarks/bench_ray.py breakdown --iterations 3

The machine may be shared: a round (or a breakdown setting) during which the other processes
used more than ``--quiet-limit`` cores (from /proc) is measured again, up to ``--quiet-tries``
times. Prints markdown tables (those of BENCHMARKS.md, "Sampling on Ray", and of its details
note); ``--json FILE`` also writes the numbers.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _peg3d(T: int = 100, conditions: int = 1):
    """A factory of peg3d with ``T`` steps and ``conditions`` hole positions (a partial of the
    task's class, so that Ray workers and pool processes import it from gpskit)."""
    from gpskit.tasks.peg import Peg3D

    holes = [(1.2, 0.0), (1.1, 0.15), (1.25, -0.1), (1.15, -0.2)]
    if conditions > len(holes):
        raise SystemExit(f"--conditions: at most {len(holes)}")
    return functools.partial(Peg3D, hole_xy=holes[:conditions], T=T)


# ------------------------------------------------------------------------------ a quiet machine
def _cpu_seconds_of_others() -> dict[int, float]:
    """CPU seconds (user + system) of each process that is neither this one nor one it started
    (Ray's raylet and workers are), from /proc; empty where there is no /proc."""
    ticks = os.sysconf("SC_CLK_TCK")
    stats = {}
    for d in Path("/proc").glob("[0-9]*"):
        try:
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        stats[int(d.name)] = (int(fields[1]), (int(fields[11]) + int(fields[12])) / ticks)
    ours = {os.getpid()}
    grew = True
    while grew:
        grew = False
        for pid, (ppid, _) in stats.items():
            if ppid in ours and pid not in ours:
                ours.add(pid)
                grew = True
    return {pid: cpu for pid, (_, cpu) in stats.items() if pid not in ours}


def quietly(measure, limit: float, tries: int, what: str):
    """``measure()`` again until the other processes of the machine used at most ``limit`` cores
    on average while it ran (the machine is shared); returns (its result, the cores the others
    used, the tries it took). After ``tries`` tries the last result is kept and says so."""
    for attempt in range(1, tries + 1):
        before, t0 = _cpu_seconds_of_others(), time.perf_counter()
        result = measure()
        after, wall = _cpu_seconds_of_others(), time.perf_counter() - t0
        others = sum(after[p] - before[p] for p in after if p in before) / wall
        if others <= limit or attempt == tries:
            if others > limit:
                print(f"{what}: other processes used {others:.2f} cores in every one of {tries} tries; kept the "
                      "last", file=sys.stderr, flush=True)
            return result, others, attempt
        print(f"{what}: other processes used {others:.2f} cores (limit {limit}); measuring again in 20 s",
              file=sys.stderr, flush=True)
        time.sleep(20)
    raise AssertionError("unreachable")


# ------------------------------------------------------------------------------ throughput
def _seeds(b: int, rollouts: int) -> list[int]:
    return list(range(b * rollouts, (b + 1) * rollouts))


class _SamplerCase:
    """One sampler, its batches timed one at a time."""

    def __init__(self, name: str, workers: int, make, ctrl, rollouts: int):
        self.name, self.workers, self.make, self.ctrl, self.rollouts = name, workers, make, ctrl, rollouts
        self.per_step = rollouts

    def start(self) -> float:
        t0 = time.perf_counter()
        self.sampler = self.make()
        self.sampler.sample(self.ctrl, 0, _seeds(0, self.rollouts))
        return time.perf_counter() - t0

    def step(self, b: int) -> float:
        t0 = time.perf_counter()
        self.sampler.sample(self.ctrl, 0, _seeds(b, self.rollouts))
        return time.perf_counter() - t0

    def close(self) -> None:
        self.sampler.close()


_ALONE = {}


def _alone_init(threads) -> None:
    from gpskit.threads import apply_threads
    from gpskit.trajopt import init_pd

    apply_threads(threads)
    task = _peg3d(100, 1)()
    _ALONE.update(task=task, ctrl=init_pd(task.x0(0), task.q_index, task.qdot_index, task.T, init_var=1.0))


def _alone_batch(b: int, rollouts: int) -> int:
    from gpskit.sampling import rollout

    for s in _seeds(b, rollouts):
        rollout(_ALONE["task"], _ALONE["ctrl"], 0, s)
    return os.getpid()


class _Independent:
    """Two processes that each run a whole batch of the serial case at once, sharing nothing but the
    start signal: what the machine gives two busy processes, the most a 2-worker sampler reaches."""

    name, workers = "2 independent processes", 2

    def __init__(self, rollouts: int):
        self.rollouts, self.per_step = rollouts, 2 * rollouts

    def start(self) -> float:
        from concurrent.futures import ProcessPoolExecutor

        from gpskit.threads import chosen_threads

        self.pool = ProcessPoolExecutor(2, initializer=_alone_init, initargs=(chosen_threads(),))
        while len(set(self.pool.map(_alone_batch, [0, 0], [1, 1]))) < 2:   # both processes started
            pass
        return float("nan")

    def step(self, b: int) -> float:
        t0 = time.perf_counter()
        list(self.pool.map(_alone_batch, [b, b], [self.rollouts] * 2))
        return time.perf_counter() - t0

    def close(self) -> None:
        self.pool.shutdown()


def throughput(args) -> dict:
    import ray

    from gpskit.sampling import Sampler
    from gpskit.sampling_ray import RaySampler
    from gpskit.trajopt import init_pd

    factory = _peg3d(100, 1)
    task = factory()
    ctrl = init_pd(task.x0(0), task.q_index, task.qdot_index, task.T, init_var=1.0)
    t0 = time.perf_counter()
    # 4 logical CPUs, so that both Ray samplers' 3 actors can be alive at once; the samplers take
    # turns, so no more than 2 actors run at any time, on the machine's 2 cores.
    ray.init(num_cpus=4, include_dashboard=False, log_to_driver=False, logging_level="warning")
    ray_start = time.perf_counter() - t0
    n = args.rollouts

    def cases():
        return [_SamplerCase("serial", 1, lambda: Sampler(factory), ctrl, n),
                _SamplerCase("process", 2, lambda: Sampler(factory, workers=2), ctrl, n),
                _SamplerCase("ray", 1, lambda: RaySampler(factory, workers=1), ctrl, n),
                _SamplerCase("ray", 2, lambda: RaySampler(factory, workers=2), ctrl, n),
                _Independent(n)]

    def one_round():
        cs = cases()
        startup = [c.start() for c in cs]
        spent = [0.0] * len(cs)
        try:
            # Batch by batch, every case in turn (the order rotating): the machine's speed drifts
            # over seconds, and so it drifts under all of them alike.
            for b in range(1, args.batches):
                for k in range(len(cs)):
                    i = (b + k) % len(cs)
                    spent[i] += cs[i].step(b)
        finally:
            for c in cs:
                c.close()
        return [(startup[i], (args.batches - 1) * cs[i].per_step / spent[i]) for i in range(len(cs))]

    names = [(c.name, c.workers) for c in cases()]
    runs: dict[int, list] = {i: [] for i in range(len(names))}
    out = {"ray_init_s": ray_start, "rollouts": n, "batches": args.batches, "cases": [], "rounds": []}
    try:
        for r in range(args.repeats):
            got, others, tries = quietly(one_round, args.quiet_limit, args.quiet_tries, f"round {r}")
            out["rounds"].append({"others_cores": round(others, 3), "tries": tries})
            for i, (name, workers) in enumerate(names):
                runs[i].append(got[i])
                print(f"round {r}: {name} x{workers}: {got[i][1]:.1f} rollouts/s, start-up {got[i][0]:.2f} s "
                      f"(others used {others:.2f} cores)", file=sys.stderr, flush=True)
    finally:
        ray.shutdown()
    for i, (name, workers) in enumerate(names):
        out["cases"].append({"sampler": name, "workers": workers,
                             "startup_s": statistics.median(r[0] for r in runs[i]),
                             "rollouts_per_s": statistics.median(r[1] for r in runs[i]),
                             "all_rollouts_per_s": [round(r[1], 2) for r in runs[i]]})
    rate = {(c["sampler"], c["workers"]): c["rollouts_per_s"] for c in out["cases"]}
    serial = rate[("serial", 1)]
    worst = max(r["others_cores"] for r in out["rounds"])
    lines = [f"peg3d, T = 100, batches of {n} rollouts ({args.batches - 1} timed after the first, the samplers "
             f"taking turns batch by batch), median of {args.repeats} rounds (other processes used at most "
             f"{worst:.2f} cores during a kept round); local Ray start-up {ray_start:.1f} s",
             "", "| sampler | workers | rollouts/s | vs serial | vs 1 worker | first batch (start-up) s |",
             "|---|---|---|---|---|---|"]
    for c in out["cases"]:
        one = rate.get((c["sampler"], 1), serial)
        start = "-" if c["startup_s"] != c["startup_s"] else f"{c['startup_s']:.2f}"
        lines.append(f"| {c['sampler']} | {c['workers']} | {c['rollouts_per_s']:.1f} | "
                     f"{c['rollouts_per_s'] / serial:.2f}x | {c['rollouts_per_s'] / one:.2f}x | {start} |")

    def ratio(a, b):
        """Median over the rounds of the ratio within a round."""
        return statistics.median(x[1] / y[1] for x, y in zip(runs[names.index(a)], runs[names.index(b)]))

    ray2_1 = ratio(("ray", 2), ("ray", 1))
    ray_proc = ratio(("ray", 2), ("process", 2))
    proc_serial = ratio(("process", 2), ("serial", 1))
    ceiling = ratio(("2 independent processes", 2), ("serial", 1))
    out.update(ray2_over_ray1=ray2_1, ray2_over_process2=ray_proc, process2_over_serial=proc_serial,
               independent_over_serial=ceiling)
    lines += ["", f"Within-round ratios, median over the rounds: Ray 2 workers / Ray 1 worker {ray2_1:.2f}x; "
                  f"process pool 2 / serial {proc_serial:.2f}x; two independent processes / serial {ceiling:.2f}x "
                  f"(the machine's ceiling for 2 workers); Ray 2 / process pool 2 {ray_proc:.2f}x (Ray's overhead "
                  f"against the process pool: {100 * (1 / ray_proc - 1):+.1f}% time per rollout)."]
    out["markdown"] = "\n".join(lines)
    return out


# ------------------------------------------------------------------------------ breakdown
PARTS = ("sampling", "dynamics fit", "trajectory step", "policy training", "other")


@contextlib.contextmanager
def _timed_parts(totals: dict):
    """Wrap the functions MDGPS calls (in its module and in the policy algorithms' base) so that
    their time adds up in ``totals`` by part."""
    import gpskit.algorithms.mdgps as mdgps
    import gpskit.algorithms.policy_algorithm as base

    names = {"update_prior": "dynamics fit", "fit_dynamics": "dynamics fit",
             "quadratic_expansion": "trajectory step", "adapt_step_mult": "trajectory step",
             "trajectory_step": "trajectory step", "train_policy": "policy training"}
    saved = {(m, n): getattr(m, n) for m in (mdgps, base) for n in names if hasattr(m, n)}

    def wrap(fn, part):
        def timed(*a, **kw):
            t0 = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                totals[part] += time.perf_counter() - t0
        return timed

    for (m, n), fn in saved.items():
        setattr(m, n, wrap(fn, names[n]))
    try:
        yield
    finally:
        for (m, n), fn in saved.items():
            setattr(m, n, fn)


def _iteration_parts(N: int, T: int, conditions: int, iterations: int) -> dict:
    from gpskit.experiment.config import RunConfig
    from gpskit.experiment.runner import initial_controllers, make_algorithm, sample_seeds
    from gpskit.sampling import Sampler

    cfg = RunConfig(task="peg3d", algo="mdgps", samples=N)
    factory = _peg3d(T, conditions)
    task = factory()
    algo = make_algorithm(cfg, task)
    state = algo.init_state(initial_controllers(cfg, task), 0)
    sampler = Sampler(factory)
    kept = []
    try:
        for it in range(iterations):
            totals = dict.fromkeys(PARTS, 0.0)
            t0 = time.perf_counter()
            batches = [sampler.sample(actor, c, sample_seeds(0, it, c, N)) for c, actor in enumerate(algo.actors(state))]
            t1 = time.perf_counter()
            with _timed_parts(totals):
                state, _ = algo.iteration(state, batches)
            t2 = time.perf_counter()
            totals["sampling"] = t1 - t0
            totals["other"] = (t2 - t1) - sum(totals[p] for p in PARTS if p != "sampling")
            if it > 0:
                kept.append(totals)
    finally:
        sampler.close()
    return {p: float(np.mean([k[p] for k in kept])) for p in PARTS}


def breakdown(args) -> dict:
    base = dict(N=args.N[0], T=args.T[0], conditions=args.conditions[0])
    grid = [dict(base)]
    grid += [dict(base, N=n) for n in args.N[1:]]
    grid += [dict(base, T=t) for t in args.T[1:]]
    grid += [dict(base, conditions=c) for c in args.conditions[1:]]
    rows = []
    for g in grid:
        parts, others, _ = quietly(lambda: _iteration_parts(g["N"], g["T"], g["conditions"], args.iterations),
                                   args.quiet_limit, args.quiet_tries, str(g))
        rows.append({**g, **parts, "total": sum(parts.values()), "others_cores": round(others, 3)})
        print(f"{g}: " + ", ".join(f"{p} {parts[p]:.2f} s" for p in PARTS), file=sys.stderr, flush=True)
    lines = [f"MDGPS on peg3d, serial sampling, mean of iterations 1-{args.iterations - 1} (seconds, share of the "
             "iteration)", "",
             "| N | T | conditions | " + " | ".join(PARTS) + " | iteration |",
             "|---|---|---|" + "---|" * (len(PARTS) + 1)]
    for r in rows:
        cells = " | ".join(f"{r[p]:.2f} ({100 * r[p] / r['total']:.0f}%)" for p in PARTS)
        lines.append(f"| {r['N']} | {r['T']} | {r['conditions']} | {cells} | {r['total']:.2f} |")
    return {"rows": rows, "markdown": "\n".join(lines)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("what", choices=("throughput", "breakdown"))
    p.add_argument("--rollouts", type=int, default=20, help="rollouts per batch (throughput)")
    p.add_argument("--batches", type=int, default=6, help="batches per sampler, the first untimed (throughput)")
    p.add_argument("--repeats", type=int, default=3, help="times each sampler is measured; the median is shown")
    p.add_argument("--iterations", type=int, default=3, help="MDGPS iterations per setting, the first untimed")
    p.add_argument("--N", type=int, nargs="+", default=[5, 10, 20],
                   help="rollouts per condition (breakdown; the first is the base the others vary from)")
    p.add_argument("--T", type=int, nargs="+", default=[100, 50, 200], help="steps per rollout (breakdown)")
    p.add_argument("--conditions", type=int, nargs="+", default=[1, 2, 4], help="hole positions, at most 4 (breakdown)")
    p.add_argument("--json", type=Path, default=None, help="also write the numbers to this file")
    p.add_argument("--quiet-limit", type=float, default=0.1,
                   help="measure a round again when the machine's other processes used more cores than this "
                        "during it (default: 0.1)")
    p.add_argument("--quiet-tries", type=int, default=10, help="tries per round before keeping a loud one (10)")
    args = p.parse_args(argv)
    if args.batches < 2 or args.iterations < 2 or args.rollouts < 1 or args.repeats < 1 or args.quiet_tries < 1:
        p.error("--batches and --iterations must be >= 2, --rollouts, --repeats and --quiet-tries >= 1")
    from gpskit.threads import set_threads, threads_from_env

    set_threads(threads_from_env())
    os.environ.setdefault("MUJOCO_GL", "egl")
    result = throughput(args) if args.what == "throughput" else breakdown(args)
    print(result["markdown"])
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
