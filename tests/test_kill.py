"""SIGKILL a real `gpskit train` / `gpskit resume` at random moments, again and again, then
resume to the end: the metrics are bit-identical to an uninterrupted run's."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from gpskit.experiment.storage import read_csv

TIMING = ("time_sampling", "time_update")


def _strip(rows):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


@pytest.mark.slow
@pytest.mark.parametrize("task, extra, iterations", [("peg2d", [], 14), ("hole2d", ["--algo", "mdgps"], 5)])
def test_random_kills_then_resume_match_an_uninterrupted_run(tmp_path, task, extra, iterations):
    args = ["--samples", "2", "--seed", "5", *extra]
    ref = tmp_path / "ref"
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "gpskit.cli", "--quiet", "train", task, "--iterations", str(iterations),
                    "--out", str(ref), *args], check=True, stdout=subprocess.DEVNULL, timeout=300)
    wall = time.perf_counter() - t0            # imports included, as for the killed processes
    expected = _strip(read_csv(ref / "metrics.csv"))

    rng = np.random.default_rng(11)
    kills, runs, mid_run, d = 0, 0, 0, tmp_path / "killed0"

    def more():
        # Ten kills, and more (up to 30) while fewer than five have landed inside a run: how many
        # land there depends on this machine's speed against the reference run's.
        return kills < 10 or (mid_run < 5 and kills < 30)

    while True:
        cmd = ["resume", str(d)] if (d / "checkpoint.npz").exists() else \
            ["train", task, "--iterations", str(iterations), "--out", str(d), *args]
        proc = subprocess.Popen([sys.executable, "-m", "gpskit.cli", "--quiet", *cmd],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        if more():
            # Anywhere from the imports to near the end of a whole run: before, between or inside
            # iterations (sampling, the update, the atomic writes of samples, checkpoint, metrics).
            time.sleep(float(rng.uniform(0.35, 0.95)) * wall)
        if more() and proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            kills += 1
            done = len(read_csv(d / "metrics.csv")) if (d / "metrics.csv").exists() else 0
            mid_run += 0 < done < iterations
            continue
        assert proc.wait() == 0, proc.stderr.read().decode()[-2000:]
        # This directory's run is complete, after every kill it took: exactly the reference.
        assert _strip(read_csv(d / "metrics.csv")) == expected, f"{d} after kills"
        runs += 1
        if not more():
            break
        d = tmp_path / f"killed{runs}"
    assert kills >= 10 and runs >= 1
    assert mid_run >= 5, f"only {mid_run} of the kills landed after the first iteration and before the last"
