"""Wall time of the ``gpskit train`` command as users run it, by thread count and by how many runs
share the machine.

    python benchmarks/bench_cli.py [--threads default 2] [--concurrent 1 2] [--repeats 3] \\
        [-- hole2d --algo mdgps --iterations 3 --seed 30]

Each measurement starts CONCURRENT identical commands at once (``python -m gpskit.cli --quiet
train ARGS --out DIR --overwrite [--threads N]``, each into its own scratch directory) and times
each from its start to its exit; ``default`` passes no ``--threads`` (the command's default). The
thread variables (OMP_NUM_THREADS, GPSKIT_THREADS, ...) are removed from the commands'
environment. Prints one line per command and a markdown table: wall time and the algorithm's
update time (metrics.csv's time_update, summed over the iterations) per command, median and
range over the repeats and the concurrent commands, with the load average before each run.
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEFAULT_TRAIN = ["hole2d", "--algo", "mdgps", "--iterations", "3", "--seed", "30"]
THREAD_VARS = ("GPSKIT_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
               "BLIS_NUM_THREADS", "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")


def measure(train: list[str], threads: str, concurrent: int, scratch: Path) -> list[dict]:
    env = {k: v for k, v in os.environ.items() if k not in THREAD_VARS}
    load = os.getloadavg()[0]
    procs = []
    for i in range(concurrent):
        out = scratch / f"t{threads}-c{concurrent}-{i}"
        cmd = [sys.executable, "-m", "gpskit.cli", "--quiet", "train", *train, "--out", str(out), "--overwrite"]
        if threads != "default":
            cmd += ["--threads", threads]
        procs.append((out, time.perf_counter(), subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL)))
    results = []
    for out, t0, proc in procs:
        if proc.wait():
            raise SystemExit(f"gpskit train exited {proc.returncode}")
        wall = time.perf_counter() - t0
        with open(out / "metrics.csv", newline="") as f:
            update = sum(float(r["time_update"]) for r in csv.DictReader(f))
        results.append({"threads": threads, "concurrent": concurrent, "wall": wall, "update": update,
                        "load": load})
    return results


def spread(values: list[float]) -> str:
    return f"{statistics.median(values):.1f} ({min(values):.1f}-{max(values):.1f})"


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    train = argv[argv.index("--") + 1:] if "--" in argv else DEFAULT_TRAIN
    argv = argv[:argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", nargs="+", default=["default", str(os.cpu_count() or 1)],
                   help="values of --threads to compare; 'default' gives none (default: default and the "
                        "number of cores, which is what the libraries use by themselves)")
    p.add_argument("--concurrent", type=int, nargs="+", default=[1, 2], help="commands at a time (default: 1 2)")
    p.add_argument("--repeats", type=int, default=3, help="measurements of each setting (default: 3)")
    args = p.parse_args(argv)
    for t in args.threads:
        if t != "default" and not (t.isdigit() and int(t) >= 1):
            p.error(f"--threads: expected 'default' or integers >= 1, got {t!r}")
    if min(args.concurrent) < 1 or args.repeats < 1:
        p.error("--concurrent and --repeats: expected integers >= 1")

    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_cli-") as scratch:
        # Settings interleaved within each repeat, so a change in the machine's load spreads over all.
        for rep in range(args.repeats):
            for threads in args.threads:
                for conc in args.concurrent:
                    for r in measure(train, threads, conc, Path(scratch)):
                        rows.append(r)
                        print(f"repeat {rep}: threads {threads}, {conc} at a time: wall {r['wall']:.1f} s, "
                              f"update {r['update']:.1f} s (load before {r['load']:.1f})", flush=True)
    print(f"\n`gpskit train {' '.join(train)}`, {os.cpu_count()} cores, {args.repeats} repeats\n")
    print("| --threads | runs at a time | wall s per run: median (range) | update s per run | load before |")
    print("|---|---|---|---|---|")
    for threads in args.threads:
        for conc in args.concurrent:
            rs = [r for r in rows if r["threads"] == threads and r["concurrent"] == conc]
            loads = sorted({round(r["load"], 1) for r in rs})
            print(f"| {threads} | {conc} | {spread([r['wall'] for r in rs])} | {spread([r['update'] for r in rs])} | "
                  f"{loads[0]:.1f}-{loads[-1]:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
