"""benchmarks/bench_ray.py on a tiny budget: both parts print their tables."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_ray.py"


def _bench():
    spec = importlib.util.spec_from_file_location("bench_ray", BENCH)
    mod = importlib.util.module_from_spec(spec)
    # Registered, so that the pool processes it starts (forked) find its functions by name.
    sys.modules["bench_ray"] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_bench_ray_breakdown_parts_add_up_to_the_iteration(tmp_path, capsys):
    import json

    bench = _bench()
    assert bench.main(["breakdown", "--N", "2", "--T", "20", "--conditions", "1", "2", "--iterations", "2", "--quiet-limit", "99",
                       "--json", str(tmp_path / "b.json")]) == 0
    assert "| 2 | 20 | 2 |" in capsys.readouterr().out
    rows = json.loads((tmp_path / "b.json").read_text())["rows"]
    assert len(rows) == 2
    for r in rows:
        assert all(r[p] >= 0 for p in bench.PARTS) and r["policy training"] > 0 and r["dynamics fit"] > 0
        assert r["total"] == pytest.approx(sum(r[p] for p in bench.PARTS))


@pytest.mark.slow
def test_bench_ray_throughput_measures_every_sampler(capsys):
    pytest.importorskip("ray", reason="Ray is not installed (pip install 'gpskit[ray]')")
    bench = _bench()
    assert bench.main(["throughput", "--rollouts", "2", "--batches", "2", "--repeats", "1", "--quiet-limit", "99"]) == 0
    out = capsys.readouterr().out
    for row in ("| serial | 1 |", "| process | 2 |", "| ray | 1 |", "| ray | 2 |", "| 2 independent processes | 2 |"):
        assert row in out
    assert "Ray's overhead against the process pool" in out and "the machine's ceiling" in out
