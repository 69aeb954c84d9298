"""Can LQR-FLM with the GMM prior put the ball into the basket and take it out? Per task and seed:
the samples per condition to the first iteration in which at least ``SHARE`` of the rollouts
succeed, the success share of the last iteration, the final controllers' evaluation (10 noisy
rollouts and one noiseless per condition) and the final distance; then a summary line per task
against the issue's target (success in at least 4 of 5 seeds within 200 samples per condition).

    python benchmarks/bench_basket.py [--tasks basket-in basket-out basket-in-via basket-out-via] [--seeds 0-4] \\
        [--iterations N] [--workers 1] [--out runs/bench_basket] [--reuse] [-- extra train options]

Each run is ``gpskit train TASK --seed S`` with the task's recommended settings (LQR-FLM, GMM prior,
5 samples per condition per iteration; the plain tasks with the line search, 18 iterations, the
via-point variants without, 40; ``--iterations`` for all; plus the options after ``--``, e.g.
``--iterations 40 -- --line-search ""`` for plain LQR-FLM), in its own process and run
directory, then ``gpskit eval``. ``--reuse`` keeps a finished run only if it was trained with
the settings this command would train it with. Prints markdown.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_stability import parse_seeds  # noqa: E402

#: An iteration "succeeds" when at least this share of its rollouts (all conditions) succeed.
SHARE = 0.8
#: The tasks measured by default: the plain ones and their via-point variants (docs/tasks.md).
TASKS = ("basket-in", "basket-out", "basket-in-via", "basket-out-via")
#: The issue's target: samples per condition, and TARGET_SEEDS of every OF_SEEDS seeds.
TARGET_SAMPLES, TARGET_SEEDS, OF_SEEDS = 200, 4, 5


def verdict(within: int, seeds: int) -> str:
    """The target is a share, 4 of every 5 seeds: 9 of 15 is not met, 12 of 15 is."""
    return "met" if OF_SEEDS * within >= TARGET_SEEDS * seeds else "not met"


def summarize(success: np.ndarray, samples_per_condition: np.ndarray) -> dict:
    """Samples per condition to the first iteration with a success share >= SHARE (None if never),
    the best and the last iteration's share."""
    hit = np.flatnonzero(success >= SHARE)
    return {"first": None if len(hit) == 0 else int(samples_per_condition[hit[0]]),
            "best": float(success.max()), "last": float(success[-1])}


def _same_run(path: Path, argv: list[str], iterations: int) -> bool:
    """Whether ``path`` holds a finished run of at least ``iterations`` trained with the settings
    ``gpskit train`` would use for ``argv`` (the config's digest, iterations aside)."""
    from gpskit.cli import _build_config, _parser
    from gpskit.experiment.config import config_digest, config_file_dict
    from gpskit.experiment.runner import CHECKPOINT, Run
    from gpskit.experiment.storage import read_json

    if not (path / CHECKPOINT).exists() or Run.load(path).iteration < iterations:
        return False
    want = config_file_dict(_build_config(_parser(argv).parse_args(argv)))
    return config_digest(read_json(path / "config.json", "a run config")) == config_digest(want)


def _train(job) -> dict:
    task, seed, iterations, out, extra, reuse = job
    from gpskit.cli import main as gpskit
    from gpskit.experiment.evaluate import evaluate_run
    from gpskit.experiment.runner import Run

    path = Path(out) / f"{task}-seed{seed}"
    t0 = time.perf_counter()
    argv = ["train", task, "--iterations", str(iterations), "--seed", str(seed), "--out", str(path),
            "--overwrite", "--algo", "lqr-flm", *extra]
    if not (reuse and _same_run(path, argv, iterations)):
        rc = gpskit(["--quiet", *argv])
        if rc:
            raise SystemExit(f"{task} seed {seed}: gpskit train exited {rc}")
    run = Run.load(path)
    rows = run.rows[:iterations]
    per = np.array([r["samples"] for r in rows]) / run.task.n_conditions
    ok = np.array([r["success"] for r in rows])
    ev = evaluate_run(path, samples=10)
    return {"task": task, "seed": seed, **summarize(ok, per), "final_distance": float(rows[-1]["distance"]),
            "eval_success": ev["success_rate"], "eval_success_noiseless": ev["success_rate_noiseless"],
            "eval_distance": ev["mean_distance"], "samples_per_condition": int(per[-1]),
            "wall_s": round(time.perf_counter() - t0, 1)}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=list(TASKS),
                   help="the plain tasks and their via-point variants by default")
    p.add_argument("--seeds", type=parse_seeds, default=parse_seeds("0-4"))
    p.add_argument("--iterations", type=int, default=None, help="default: each task's recommendation")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--out", type=Path, default=Path("runs/bench_basket"))
    p.add_argument("--reuse", action="store_true", help="use finished runs in --out instead of retraining")
    p.add_argument("--json", type=Path, help="also write the per-run results here")
    args = p.parse_args(argv)

    from gpskit.experiment.config import recommended_settings

    iterations = {t: args.iterations or recommended_settings(t)["iterations"] for t in args.tasks}
    jobs = [(t, s, iterations[t], str(args.out), extra, args.reuse) for t in args.tasks for s in args.seeds]
    if args.workers > 1:
        with ProcessPoolExecutor(args.workers) as pool:
            results = list(pool.map(_train, jobs))
    else:
        results = [_train(j) for j in jobs]
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))

    its = ", ".join(f"{t} {n}" for t, n in iterations.items())
    print(f"iterations: {its}; seeds {args.seeds[0]}-{args.seeds[-1]} {' '.join(extra)}\n")
    print(f"| task | seed | samples / condition to >= {SHARE:.0%} succeeding | best iteration | last iteration | "
          "final distance | eval success noisy / noiseless | wall (s) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in results:
        print(f"| {r['task']} | {r['seed']} | {r['first'] or 'never'} | {r['best']:.0%} | {r['last']:.0%} | "
              f"{r['final_distance']:.3f} | {r['eval_success']:.0%} / {r['eval_success_noiseless']:.0%} | "
              f"{r['wall_s']:.0f} |")
    print(f"\n| task | seeds within {TARGET_SAMPLES} samples / condition | median samples to first | "
          "eval success noisy, mean | final distance: median (max) | target |")
    print("|---|---|---|---|---|---|")
    for task in args.tasks:
        rs = [r for r in results if r["task"] == task]
        firsts = [r["first"] for r in rs if r["first"] is not None]
        within = sum(f <= TARGET_SAMPLES for f in firsts)
        finals = np.array([r["final_distance"] for r in rs])
        med = f"{np.median(firsts):.0f}" if firsts else "never"
        met = verdict(within, len(rs))
        print(f"| {task} | {within}/{len(rs)} | {med} | {np.mean([r['eval_success'] for r in rs]):.0%} | "
              f"{np.median(finals):.3f} ({finals.max():.3f}) | >= {TARGET_SEEDS}/{OF_SEEDS}: **{met}** |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
