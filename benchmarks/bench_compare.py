"""The paper's comparison on peg2d and peg3d through `gpskit compare` (docs/comparison.md).

Runs, per task, LQR-FLM (5 samples with the GMM prior, 20 without), REPS, REPS with synthetic
samples, RWR, CEM (20 and 100 samples per iteration, each with a sweep of its main
hyperparameter on held-out seeds), PILCO (5 samples, sweep of the inducing points and the cost
width at a smaller budget, one seed) and the iLQG reference with the true model, 3 seeds at 400
real samples, and copies the figures to docs/figures/compare_TASK.png.

PILCO is the slow part: an iteration costs about a CPU-minute on peg2d once its GP holds the
3000 transitions it keeps (24 CPU-minutes for iterations 8-31 of seed 1, by ``ps``) and several
on peg3d. ``--pilco-peg2d-budget`` (default 400 samples, 3 seeds, like the other methods) and
``--pilco-peg3d-budget`` / ``--pilco-peg3d-seeds`` (default 25 samples, 1 seed, no sweep: the
settings the peg2d sweep chose) set what it runs; raise them to extend the finished runs (they
are continued, not restarted).

    python benchmarks/bench_compare.py                       # both tasks, everything (hours)
    python benchmarks/bench_compare.py --tasks peg2d --no-pilco --out /tmp/cmp
    python benchmarks/bench_compare.py --tasks peg2d --no-pilco --algos lqr-flm,rwr@5 --seeds 1 \\
        --budget 10 --sweep-seeds 1 --out /tmp/cmp --figures /tmp/cmp     # a seconds-long check

Finished (method, seed) runs in ``--out`` are reused, so an interrupted benchmark continues where
it stopped. Each run's wall time is in ``OUT/TASK/runs.csv``. ``--ray [ADDRESS]`` trains the runs
as Ray tasks (``gpskit compare --ray``; docs/ray.md), with the same comparison.csv.

    python benchmarks/bench_compare.py --tasks peg3d --ray                  # a local Ray
    python benchmarks/bench_compare.py --tasks peg3d --ray auto --out /shared/cmp   # a cluster
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SWEEPS = ["reps.epsilon=0.5,1,2", "reps-synthetic.epsilon=0.5,1,2", "reps-synthetic.dynamics_prior=none,gmm",
          "rwr.temperature=0.05,0.1,0.3", "cem.elite_fraction=0.1,0.2,0.4"]
BASE_ALGOS = "lqr-flm,lqr-flm:prior=none,reps,reps-synthetic,rwr,cem,ilqg"


def pilco_spec(task: str, out: Path, settings: str | None = None) -> str:
    """PILCO on peg3d uses what the peg2d sweep chose (there is no time for a sweep on peg3d):
    ``settings`` (``cost_width=0.5:inducing=50``) where given, else the peg2d comparison's
    chosen.json, which a peg2d comparison run without PILCO rewrites without PILCO's entry."""
    if task != "peg3d":
        return "pilco"
    if settings:
        return "pilco:" + settings
    chosen = out / "peg2d" / "chosen.json"
    if not chosen.exists():
        return "pilco"
    found = json.loads(chosen.read_text()).get("pilco@5", {})
    return "pilco" + "".join(f":{k}={v}" for k, v in sorted(found.items()))


def command(task: str, out: Path, pilco: bool, args) -> list[str]:
    algos = args.algos + ("," + pilco_spec(task, out, args.pilco_peg3d_settings) if pilco else "")
    argv = ["--quiet", "compare", task, "--algos", algos, "--seeds", str(args.seeds), "--budget", str(args.budget),
            "--out", str(out / task), "--sweep-seeds", str(args.sweep_seeds)]
    # The sweeps of the methods in --algos (gpskit compare refuses a sweep no method uses).
    names = {m.split("@")[0].split(":")[0] for m in algos.split(",")}
    for s in SWEEPS:
        if s.split(".")[0] in names:
            argv += ["--sweep", s]
    if pilco and task == "peg2d":
        argv += ["--sweep", "pilco.inducing=25,50", "--sweep", "pilco.cost_width=0.5,1.0",
                 "--sweep-budget", "pilco=100", "--sweep-seeds", "pilco=1",
                 "--budget", f"pilco={args.pilco_peg2d_budget}"]
    if pilco and task == "peg3d":
        argv += ["--budget", f"pilco={args.pilco_peg3d_budget}", "--seeds", f"pilco={args.pilco_peg3d_seeds}"]
    if args.ray is not None:
        argv += ["--ray"] + ([args.ray] if args.ray else [])
    return argv


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=["peg2d", "peg3d"])
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "compare")
    p.add_argument("--algos", default=BASE_ALGOS,
                   help=f"methods other than PILCO, as gpskit compare --algos (default: {BASE_ALGOS}); the "
                        "sweeps of the methods left out are left out too")
    p.add_argument("--seeds", type=int, default=3, help="seeds per method (default: 3)")
    p.add_argument("--budget", type=int, default=400, help="real samples per run (default: 400)")
    p.add_argument("--sweep-seeds", type=int, default=2, help="seeds per sweep value (default: 2)")
    p.add_argument("--no-pilco", action="store_true", help="leave PILCO out (the slow part)")
    p.add_argument("--pilco-peg2d-budget", type=int, default=400, help="PILCO's real samples on peg2d (3 seeds)")
    p.add_argument("--pilco-peg3d-budget", type=int, default=25, help="PILCO's real samples on peg3d")
    p.add_argument("--pilco-peg3d-seeds", type=int, default=1, help="PILCO's seeds on peg3d")
    p.add_argument("--pilco-peg3d-settings", metavar="K=V[:K=V]",
                   help="PILCO's settings on peg3d (default: the peg2d sweep's, from OUT/peg2d/chosen.json); "
                        "the 2026-12-20 runs use cost_width=0.5:inducing=50")
    p.add_argument("--figures", type=Path, default=ROOT / "docs" / "figures")
    p.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="run each (method, seed) as a Ray task (gpskit compare --ray): on the cluster at "
                        "ADDRESS, or on a local Ray; --out must then be a path every node sees")
    args = p.parse_args(argv)
    # One thread per process, as the gpskit command runs (GPSKIT_THREADS chooses another count).
    from gpskit.threads import set_threads, threads_from_env

    set_threads(threads_from_env())

    from gpskit.cli import main as gpskit

    for task in args.tasks:
        cmd = command(task, args.out, not args.no_pilco, args)
        print("gpskit " + " ".join(cmd), flush=True)
        t0 = time.perf_counter()
        code = gpskit(cmd)
        if code:
            return code
        print(f"{task}: {time.perf_counter() - t0:.0f} s", flush=True)
        args.figures.mkdir(parents=True, exist_ok=True)
        shutil.copy(args.out / task / "comparison.png", args.figures / f"compare_{task}.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
