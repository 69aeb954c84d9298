"""Does LQR-FLM keep an insertion once it has one? Long runs on the peg tasks, per seed: samples to
the first insertion (an iteration whose samples' mean final distance is below 0.1), the share of
the later iterations that stay below 0.1, how many of them climb back above 0.5, and the final
distance; then a summary line per task against the targets.

    python benchmarks/bench_stability.py [--tasks peg2d peg3d] [--seeds 20-29] [--iterations 80] \\
        [--workers 2] [--out runs/bench_stability] [--reuse] [-- extra gpskit train options]

Each run is ``gpskit train TASK --iterations N --seed S`` with the defaults (plus the options
after ``--``), in its own process and run directory. Iterations count from 0; "later" means the
iterations after the first insertion. Prints markdown.
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

IN, OUT = 0.1, 0.5
#: Targets of the issue: samples to the first insertion per task, share kept, climbs allowed.
FIRST_TARGET = {"peg2d": 100, "peg3d": 150}


def parse_seeds(text: str) -> list[int]:
    """``20-29`` or ``1,2,5`` (or a mix: ``0-2,7``)."""
    seeds: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        seeds.extend(range(int(lo), int(hi) + 1) if hi else [int(lo)])
    return seeds


def summarize(distance: np.ndarray, samples: np.ndarray) -> dict:
    """Stability figures of one run from its per-iteration mean distances and sample counts."""
    inside = np.flatnonzero(distance < IN)
    if len(inside) == 0:
        return {"first": None, "kept": None, "climbs": None, "final": float(distance[-1])}
    first = int(inside[0])
    later = distance[first + 1:]
    return {"first": int(samples[first]), "kept": float((later < IN).mean()) if len(later) else 1.0,
            "climbs": int((later > OUT).sum()), "final": float(distance[-1]), "later": int(len(later))}


def _train(job) -> dict:
    task, seed, iterations, out, extra, reuse = job
    from gpskit.cli import main as gpskit
    from gpskit.experiment.runner import CHECKPOINT, Run

    path = Path(out) / f"{task}-seed{seed}"
    if not (reuse and (path / CHECKPOINT).exists() and Run.load(path).iteration >= iterations):
        rc = gpskit(["--quiet", "train", task, "--iterations", str(iterations), "--seed", str(seed),
                     "--out", str(path), "--overwrite", "--algo", "lqr-flm", *extra])
        if rc:
            raise SystemExit(f"{task} seed {seed}: gpskit train exited {rc}")
    rows = Run.load(path).rows[:iterations]
    d = np.array([r["distance"] for r in rows])
    s = np.array([r["samples"] for r in rows])
    return {"task": task, "seed": seed, **summarize(d, s)}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=["peg2d", "peg3d"])
    p.add_argument("--seeds", type=parse_seeds, default=parse_seeds("20-29"))
    p.add_argument("--iterations", type=int, default=80)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, default=Path("runs/bench_stability"))
    p.add_argument("--reuse", action="store_true", help="use finished runs in --out instead of retraining")
    p.add_argument("--json", type=Path, help="also write the per-run results here")
    args = p.parse_args(argv)
    # One thread per process, as the gpskit command runs (GPSKIT_THREADS chooses another count).
    from gpskit.threads import set_threads, threads_from_env

    set_threads(threads_from_env())

    jobs = [(t, s, args.iterations, str(args.out), extra, args.reuse) for t in args.tasks for s in args.seeds]
    if args.workers > 1:
        with ProcessPoolExecutor(args.workers) as pool:
            results = list(pool.map(_train, jobs))
    else:
        results = [_train(j) for j in jobs]
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))

    print(f"{args.iterations} iterations, seeds {args.seeds[0]}-{args.seeds[-1]} {' '.join(extra)}\n")
    print("| task | seed | samples to first < 0.1 | later iterations < 0.1 | later > 0.5 | final distance |")
    print("|---|---|---|---|---|---|")
    for r in results:
        kept = "-" if r["kept"] is None else f"{100 * r['kept']:.0f} % of {r['later']}"
        print(f"| {r['task']} | {r['seed']} | {r['first'] or 'never'} | {kept} | "
              f"{'-' if r['climbs'] is None else r['climbs']} | {r['final']:.3f} |")
    print("\n| task | inserted within target | median samples to first | later iterations < 0.1 | "
          "runs that climb above 0.5 | final distance: median (max) |")
    print("|---|---|---|---|---|---|")
    for task in args.tasks:
        rs = [r for r in results if r["task"] == task]
        target = FIRST_TARGET.get(task, 10 ** 9)
        firsts = [r["first"] for r in rs if r["first"] is not None]
        within = sum(f <= target for f in firsts)
        kept = [r["kept"] * r["later"] for r in rs if r["kept"] is not None]
        later = sum(r["later"] for r in rs if r["kept"] is not None)
        climbs = sum(1 for r in rs if r["climbs"])
        finals = np.array([r["final"] for r in rs])
        med = f"{np.median(firsts):.0f}" if firsts else "never"
        share = f"{100 * sum(kept) / later:.0f} %" if later else "-"
        print(f"| {task} | {within}/{len(rs)} within {target} | {med} | {share} | {climbs}/{len(rs)} | "
              f"{np.median(finals):.3f} ({finals.max():.3f}) |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
