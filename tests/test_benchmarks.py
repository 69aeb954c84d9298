"""The stability benchmark's bookkeeping, and a tiny-budget run of it end to end."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_stability.py"


def _bench():
    spec = importlib.util.spec_from_file_location("bench_stability", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_summarize_counts_first_insertion_kept_share_and_climbs():
    bench = _bench()
    d = np.array([1.6, 0.6, 0.05, 0.02, 0.7, 0.3, 0.01])
    s = 5 * np.arange(1, len(d) + 1)
    r = bench.summarize(d, s)
    # First below 0.1 at iteration 2 (15 samples); after it 0.02, 0.7, 0.3, 0.01: 2 of 4 kept,
    # one climb above 0.5.
    assert r == {"first": 15, "kept": 0.5, "climbs": 1, "final": 0.01, "later": 4}
    assert bench.summarize(np.array([1.0, 0.4]), np.array([5, 10]))["first"] is None
    assert bench.parse_seeds("20-22,7") == [20, 21, 22, 7]


def test_bench_stability_runs_on_a_tiny_budget(tmp_path, capsys):
    bench = _bench()
    out = tmp_path / "runs"
    assert bench.main(["--tasks", "pointmass", "--seeds", "0", "--iterations", "3", "--workers", "1",
                       "--out", str(out), "--json", str(tmp_path / "r.json")]) == 0
    text = capsys.readouterr().out
    assert "| pointmass | 0 |" in text and (out / "pointmass-seed0" / "metrics.csv").exists()


def test_bench_basket_summary_and_a_tiny_run(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("bench_basket", BENCH.with_name("bench_basket.py"))
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    r = bench.summarize(np.array([0.0, 0.4, 0.8, 0.6]), np.array([5, 10, 15, 20]))
    assert r == {"first": 15, "best": 0.8, "last": 0.6}
    assert bench.summarize(np.array([0.0, 0.2]), np.array([5, 10]))["first"] is None
    out = tmp_path / "runs"
    assert bench.main(["--tasks", "basket-in", "--seeds", "0", "--iterations", "1", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| basket-in | 0 |" in text and (out / "basket-in-seed0" / "eval.json").exists()


def test_bench_iteration_times_every_part_on_a_small_synthetic_problem(capsys):
    spec = importlib.util.spec_from_file_location("bench_iteration", BENCH.with_name("bench_iteration.py"))
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    import argparse

    args = argparse.Namespace(data="synthetic", warmup=2)
    gp = bench.load_gpskit(None)
    p = bench.make_problem(gp, args, 4, T=20, dX=8, dU=2)
    (r,) = bench.time_iterations([p], 2)
    assert all(r[k] > 0 for k in bench.PARTS) and r["min"] <= r["total"]
    # Every call starts from the checkpointed state: the prior's buffer does not grow.
    before = p.fresh().priors[0].n_trajectories
    state = p.fresh()
    p.call(state)
    assert state.priors[0].n_trajectories == min(before + 4, 20) and p.fresh().priors[0].n_trajectories == before
    em, K = bench.em_count(p)
    assert em >= 1 and K >= 1
    assert bench.main(["--data", "synthetic", "--N", "3", "--repeats", "1", "--warmup", "1"]) == 0
    assert "| 3 | this tree |" in capsys.readouterr().out
    assert bench.main(["--parts", "--data", "synthetic", "--N", "3", "--repeats", "1", "--warmup", "1"]) == 0
    assert "N=3 this tree: lqr_backward" in capsys.readouterr().out
