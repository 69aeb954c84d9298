"""The command sets the math libraries' thread counts (--threads, GPSKIT_THREADS, else 1), and the
sampler's worker processes get the same count. Each check runs in a fresh interpreter: the counts
belong to the whole process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from gpskit import cli
from gpskit.threads import ENV, ENV_VARS

TESTS = Path(__file__).resolve().parent
SRC = TESTS.parent / "src"

# Prints the counts the process runs with once the command has set them (in place of running it).
REPORT = """
import json, sys
{before}
from gpskit import cli

def report(args):
    import torch
    from threadpoolctl import threadpool_info
    print(json.dumps({{"libraries": {{i["internal_api"]: i["num_threads"] for i in threadpool_info()}},
                      "torch": torch.get_num_threads(), "interop": torch.get_num_interop_threads()}}))
    return 0

cli._dispatch = report
sys.exit(cli.main(sys.argv[1:]))
"""


def _python(code: str, *args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if k not in ENV_VARS and k != ENV}
    clean["PYTHONPATH"] = os.pathsep.join([str(SRC), str(TESTS)])
    return subprocess.run([sys.executable, "-c", code, *args], env={**clean, **(env or {})},
                          capture_output=True, text=True, timeout=120)


def _counts(before: str, *args: str, env: dict | None = None) -> dict:
    out = _python(REPORT.format(before=before), *args, env=env)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("torch_first", [False, True], ids=["torch-imported-later", "torch-imported-first"])
def test_the_command_runs_on_one_thread_by_default(torch_first):
    got = _counts("import torch" if torch_first else "", "plot", "RUN")
    assert got["libraries"] and set(got["libraries"].values()) == {1}
    assert got["torch"] == 1
    if torch_first:
        assert got["interop"] == 1


def test_threads_option_and_environment_variable_choose_the_count():
    # Libraries loaded before the command are set to any count, more than the cores included.
    got = _counts("import numpy, torch", "plot", "RUN", "--threads", "3")
    assert set(got["libraries"].values()) == {3} and got["torch"] == 3 and got["interop"] == 3
    got = _counts("import numpy, torch", "plot", "RUN", env={ENV: "3"})
    assert set(got["libraries"].values()) == {3} and got["torch"] == 3
    # The option wins over the variable.
    got = _counts("import numpy, torch", "plot", "RUN", "--threads", "2", env={ENV: "3"})
    assert set(got["libraries"].values()) == {2} and got["torch"] == 2


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs 2 cores")
def test_torch_imported_after_the_command_sets_threads_gets_the_count():
    # torch reads OMP_NUM_THREADS when it is loaded (and caps it at the cores: hence 2).
    got = _counts("import numpy", "plot", "RUN", "--threads", "2")
    assert set(got["libraries"].values()) == {2} and got["torch"] == 2


@pytest.mark.parametrize("argv, env, message", [
    (["--threads", "0"], {}, "gpskit: error: --threads: expected an integer >= 1, got 0"),
    (["--threads", "-2"], {}, "gpskit: error: --threads: expected an integer >= 1, got -2"),
    ([], {ENV: "0"}, "gpskit: error: GPSKIT_THREADS: expected an integer >= 1, got 0"),
    ([], {ENV: "two"}, "gpskit: error: GPSKIT_THREADS: expected an integer >= 1, got 'two'"),
])
def test_bad_thread_counts_are_one_line_errors(argv, env, message, monkeypatch, capsys):
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    assert cli.main(["plot", "RUN", *argv]) == cli.EXIT_USER_ERROR
    assert capsys.readouterr().err.strip() == message


# Rollouts of an actor whose actions are the lowest and highest thread count of the process that
# runs it (BLAS, OpenMP, torch), through worker processes started with "spawn", which share no
# memory with the caller, or through Ray tasks. The caller's environment variables are removed
# after set_threads, so the workers get the count from the sampler, as on a Ray cluster started on
# its own. The count differs from what the workers would have without it: the libraries' default
# (the cores) for spawned processes, 1 (Ray's) for Ray tasks.
SAMPLE = """
import multiprocessing, os, sys
import numpy as np
from gpskit.sampling import Sampler
from gpskit.tasks.toy import PointMass
from gpskit.threads import ENV_VARS, set_threads

class ThreadProbe:
    def act(self, t, x, noise=None):
        import torch
        from threadpoolctl import threadpool_info
        counts = [i["num_threads"] for i in threadpool_info()] + [torch.get_num_threads()]
        return np.array([min(counts), max(counts)], float)

if __name__ == "__main__":
    set_threads(int(sys.argv[2]))
    for var in ENV_VARS:
        del os.environ[var]
    if sys.argv[1] == "ray":
        import ray
        from gpskit.sampling_ray import RaySampler
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        sampler = RaySampler(PointMass, workers=2)
    else:
        multiprocessing.set_start_method("spawn")
        sampler = Sampler(PointMass, workers=2)
    batch = sampler.sample(ThreadProbe(), 0, [1, 2], noisy=False)
    sampler.close()
    print(sorted(set(batch.U.ravel().tolist())))
"""


def _sample_counts(tmp_path, sampler: str, threads: int) -> str:
    script = tmp_path / "probe.py"
    script.write_text(SAMPLE)
    out = subprocess.run([sys.executable, str(script), sampler, str(threads)], capture_output=True, text=True, timeout=300,
                         env={**{k: v for k, v in os.environ.items() if k not in ENV_VARS},
                              "PYTHONPATH": str(SRC)}, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip().splitlines()[-1]


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs 2 cores")
def test_process_sampler_workers_get_the_chosen_count(tmp_path):
    assert _sample_counts(tmp_path, "process", 1) == "[1.0]"


@pytest.mark.slow
@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs 2 cores")
def test_ray_tasks_get_the_chosen_count(tmp_path):
    assert _sample_counts(tmp_path, "ray", 2) == "[2.0]"
