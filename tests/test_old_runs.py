"""Run directories written before the checkpoints were stored field by field by one generic
flattener (gpskit at commit f45c94f, 2 iterations, seed 1; config.json with every algorithm's
section): they load, their state saves again to the same arrays, key by key and bit by bit, and
they train on."""

import shutil
from pathlib import Path

import numpy as np
import pytest

from gpskit.experiment.runner import CHECKPOINT, Run
from gpskit.experiment.storage import flatten, load_npz

OLD = Path(__file__).parent / "data" / "runs-f45c94f"
#: State fields added after f45c94f, each with the default 0 (False).
ADDED = {"solved_shrinks", "step_taken", "mostly_in"}


@pytest.mark.parametrize("algo", sorted(p.name for p in OLD.iterdir()))
def test_an_old_run_directory_loads_saves_the_same_arrays_and_trains_on(algo, tmp_path):
    run_dir = tmp_path / algo
    shutil.copytree(OLD / algo, run_dir)
    stored = flatten(load_npz(run_dir / CHECKPOINT)[0]["state"])
    run = Run.load(run_dir)
    assert run.cfg.algo == algo and run.iteration == 2 and len(run.rows) == 2
    again = flatten(run.algo.state_arrays(run.state))
    # State fields added since (at their defaults) are the only new keys.
    added = {k: v for k, v in again.items() if k not in stored}
    assert {k.rsplit("/", 1)[-1] for k in added} <= ADDED and all(np.all(v == 0) for v in added.values())
    assert set(stored) <= set(again)
    for k in stored:
        assert again[k].dtype == stored[k].dtype and np.array_equal(again[k], stored[k]), k
    rows = run.train(iterations=3, progress=False)
    assert len(rows) == 3 and rows[-1]["iteration"] == 2 and np.isfinite(rows[-1]["distance"])
