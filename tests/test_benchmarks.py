"""Every script in benchmarks/ run end to end on a tiny budget (bench_ray.py in test_bench_ray.py,
bench_gym.py in test_gym_cli.py), each test checking what the script printed or wrote, and the
bookkeeping of some of them."""

from __future__ import annotations

import csv
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from gpskit.experiment.storage import read_csv

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "benchmarks" / "bench_stability.py"
#: A small policy, so that the GPS and MDGPS runs below take seconds.
SMALL_GPS = ["gps.epochs=5", "gps.hidden_units=8"]
SMALL_MDGPS = ["--mdgps.epochs", "5", "--mdgps.hidden-units", "8"]


def _load(name: str):
    """The script benchmarks/NAME.py as a module (the scripts are not a package)."""
    spec = importlib.util.spec_from_file_location(name, REPO / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    # Registered, as an imported module is: dataclasses (bench_peg's Job) look their module up.
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def _bench():
    return _load("bench_stability")


def test_every_benchmark_script_has_a_smoke_test():
    tests = "".join(p.read_text() for p in sorted((REPO / "tests").glob("test_*.py")))
    untested = [s.name for s in sorted((REPO / "benchmarks").glob("*.py")) if f'"{s.stem}' not in tests]
    assert untested == []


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
    assert [bench.verdict(w, n) for w, n in ((4, 5), (3, 5), (9, 15), (12, 15))] == ["met", "not met", "not met", "met"]
    out = tmp_path / "runs"
    assert bench.main(["--tasks", "basket-in", "--seeds", "0", "--iterations", "1", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| basket-in | 0 |" in text and (out / "basket-in-seed0" / "eval.json").exists()
    # --reuse keeps a run trained with the same settings, and retrains one trained with others.
    checkpoint = out / "basket-in-seed0" / "checkpoint.npz"
    written = checkpoint.stat().st_mtime_ns
    assert bench.main(["--tasks", "basket-in", "--seeds", "0", "--iterations", "1", "--out", str(out), "--reuse"]) == 0
    assert checkpoint.stat().st_mtime_ns == written
    assert bench.main(["--tasks", "basket-in", "--seeds", "0", "--iterations", "1", "--out", str(out), "--reuse",
                       "--", "--line-search", ""]) == 0
    assert checkpoint.stat().st_mtime_ns != written
    assert "line_search" not in read_csv(out / "basket-in-seed0" / "metrics.csv")[0]


def test_bench_cli_times_a_tiny_train_command(capsys):
    bench = _load("bench_cli")
    assert bench.main(["--threads", "1", "--concurrent", "1", "--repeats", "1", "--", "pointmass",
                       "--iterations", "1"]) == 0
    out = capsys.readouterr().out
    assert "`gpskit train pointmass --iterations 1`" in out and "1 repeats" in out
    row = next(line for line in out.splitlines() if line.startswith("| 1 | 1 |"))
    wall = float(row.split("|")[3].split()[0])
    assert wall > 0


def test_bench_compare_runs_the_methods_given_with_their_sweeps_only(tmp_path, capsys):
    bench = _load("bench_compare")
    out, figures = tmp_path / "cmp", tmp_path / "figures"
    assert bench.main(["--tasks", "peg2d", "--no-pilco", "--algos", "lqr-flm,rwr@5", "--seeds", "1",
                       "--budget", "10", "--sweep-seeds", "1", "--out", str(out), "--figures", str(figures)]) == 0
    printed = capsys.readouterr().out
    # Only rwr's sweep goes to gpskit compare: the others name methods left out.
    assert "--sweep rwr.temperature=0.05,0.1,0.3" in printed and "reps.epsilon" not in printed
    with open(out / "peg2d" / "summary.csv", newline="") as f:
        rows = {r["algo"]: r for r in csv.DictReader(f)}
    assert sorted(rows) == ["lqr-flm@5", "rwr@5"]
    assert all(r["seeds"] == "1" and r["samples"] == "10" for r in rows.values())
    chosen = json.loads((out / "peg2d" / "chosen.json").read_text())
    assert chosen["rwr@5"]["temperature"] in (0.05, 0.1, 0.3)
    assert rows["rwr@5"]["settings"] == f"temperature={chosen['rwr@5']['temperature']}"
    assert (figures / "compare_peg2d.png").stat().st_size > 0


def test_bench_compare_names_pilco_on_peg3d_by_the_settings_given_or_chosen(tmp_path):
    """PILCO's peg3d settings: the option's, else the peg2d sweep's chosen.json entry (which a
    peg2d comparison without PILCO leaves out), else PILCO's defaults."""
    bench = _load("bench_compare")
    assert bench.pilco_spec("peg3d", tmp_path) == bench.pilco_spec("peg2d", tmp_path) == "pilco"
    (tmp_path / "peg2d").mkdir()
    (tmp_path / "peg2d" / "chosen.json").write_text(json.dumps({"pilco@5": {"inducing": 50, "cost_width": 0.5}}))
    assert bench.pilco_spec("peg3d", tmp_path) == "pilco:cost_width=0.5:inducing=50"
    (tmp_path / "peg2d" / "chosen.json").write_text(json.dumps({"rwr@20": {"temperature": 0.1}}))
    assert bench.pilco_spec("peg3d", tmp_path, "cost_width=0.5:inducing=50") == "pilco:cost_width=0.5:inducing=50"


def test_bench_dynamics_measures_every_fit_on_small_sizes(capsys):
    results = _load("bench_dynamics").main(["--repeats", "1", "--T", "20", "--dX", "6", "--dU", "2"])
    for N in (5, 10, 20):
        assert results[f"fit_dynamics N={N}, prior"][0] > 0 and results[f"fit_dynamics N={N}, no prior"][0] > 0
    assert any(k.startswith("EM on 380 pts, D=14, K=") for k in results)   # 20 rollouts x 19 steps, 6+2+6
    assert 0 < results["(fraction of responsibilities > 1e-15)"][0] <= 1
    assert capsys.readouterr().out.count(" ms") >= 2


def test_bench_gps_table_results_and_the_held_out_figure(tmp_path, capsys):
    bench = _load("bench_gps")
    out = tmp_path / "runs"
    assert bench.main(["--tasks", "hole2d", "--seeds", "0", "--iterations", "1", "--samples", "1", "--holes", "2",
                       "--set", "samples=2", *sum((["--set", s] for s in SMALL_GPS), []), "--out", str(out)]) == 0
    assert "| hole2d | gps | held-out holes (2) | 1 |" in capsys.readouterr().out
    (r,) = json.loads((out / "results.json").read_text())["results"]
    assert r["training_samples"] == 2 * 4 and r["K"] == 2          # 2 samples on each of hole2d's 4 conditions
    ev = json.loads((out / "hole2d-gps-seed0" / "eval.json").read_text())
    assert ev["holes"]["success_rate"] == r["success_rate"] and Path(ev["holes"]["figure"]).is_file()


def test_bench_peg_writes_its_section_elsewhere_than_benchmarks_md(tmp_path, capsys):
    bench = _load("bench_peg")
    repo_md = (REPO / "BENCHMARKS.md").read_bytes()
    md, figures = tmp_path / "B.md", tmp_path / "figures"
    assert bench.main(["--tasks", "peg2d", "--seeds", "0", "--priors", "gmm", "--budget", "5", "--out",
                       str(tmp_path / "runs"), "--write-md", "--md", str(md), "--figures", str(figures)]) == 0
    assert "peg2d-gmm-seed0" in capsys.readouterr().out
    text = md.read_text()
    assert bench.SECTION in text and "| peg2d | GMM prior | 5 | 5 | " in text
    assert (figures / "peg2d_distance.png").is_file() and (figures / "peg2d_traces_seed0.png").is_file()
    (r,) = json.loads((tmp_path / "runs" / "results.json").read_text())["runs"]
    assert r["iterations"] == 1 and r["samples"] == [5]
    assert (REPO / "BENCHMARKS.md").read_bytes() == repo_md


def test_bench_trajopt_times_each_step_once(capsys):
    _load("bench_trajopt").main(["--repeats", "1", "--N", "5"])
    rows = capsys.readouterr().out.splitlines()[1:]
    names = [r[:48].strip() for r in rows]
    assert names == ["lqr_backward (N=5)", "forward_pass (N=5)", "kl_constrained_update, eta0=1 (N=5)",
                     "kl_constrained_update, warm eta0 (N=5)"]
    assert all(float(r[48:].split()[0]) > 0 for r in rows) and "evaluations" in rows[2]


def test_diagnose_drift_tables_and_the_reuse_of_its_runs(tmp_path, capsys):
    diag = _load("diagnose_drift")
    argv = ["--task", "pointmass", "--seeds", "1", "--iterations", "2", "--out", str(tmp_path)]
    assert diag.main(argv) == 0
    first = capsys.readouterr().out
    assert first.count("\n| 0 | ") == 2 and "pointmass, 1 seeds, 2 iterations" in first
    stamp = (tmp_path / "seed0" / "checkpoint.npz").stat().st_mtime_ns
    assert diag.main(argv + ["--reuse"]) == 0
    # The same tables, without the training run's report line: the run was analysed, not retrained.
    again = capsys.readouterr().out
    assert again.startswith("| seed |") and first.endswith(again) and "2 iterations, 10 samples" in first
    assert (tmp_path / "seed0" / "checkpoint.npz").stat().st_mtime_ns == stamp


@pytest.fixture(scope="module")
def mdgps_run(tmp_path_factory):
    """A one-iteration MDGPS run on hole2d with a small policy."""
    from gpskit.cli import main as gpskit

    path = tmp_path_factory.mktemp("mdgps") / "run"
    assert gpskit(["--quiet", "train", "hole2d", "--algo", "mdgps", "--iterations", "1", "--samples", "2",
                   "--out", str(path), *SMALL_MDGPS]) == 0
    return path


def test_diagnose_mdgps_gains_of_a_finished_run(mdgps_run, capsys):
    assert _load("diagnose_mdgps").main(["gains", str(mdgps_run)]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith(f"| {mdgps_run.parent.name}/run |")]
    assert [r.split("|")[2].strip() for r in rows] == ["0", "1", "2", "3"]       # hole2d's 4 conditions
    assert all(len(r.split("|")[3].split()) == 4 for r in rows)                 # |K_t| at t = 10, 30, 60, 90


def test_diagnose_mdgps_distills_the_controllers_into_a_policy(mdgps_run, capsys):
    assert _load("diagnose_mdgps").main(["distill", str(mdgps_run), "--epochs", "2", "--augment", "2"]) == 0
    out = capsys.readouterr().out
    assert "fitted on the last 1 iteration(s), 2 epochs, augment 2" in out
    assert [line.split(":")[0].strip() for line in out.splitlines()[1:]] == [f"condition {c}" for c in range(4)]


def test_bench_numba_sweep_times_gpskits_sweep_and_says_when_numba_is_missing(capsys, monkeypatch):
    bench = _load("bench_numba_sweep")

    def no_numba():
        raise ImportError("No module named 'numba'")

    monkeypatch.setattr(bench, "numba_sweep", no_numba)
    assert bench.main(["--repeats", "2"]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0].startswith("T = 100, dX = 26, dU = 7; numba is not installed")
    assert len(lines) == 2 and lines[1].startswith("numpy (gpskit)   median ")
    # The test problem is one gpskit's sweep solves (Q_uu positive definite at every step).
    from gpskit.trajopt.lqr import backward_sweep

    F, C, dU = bench.peg3d_problem()
    assert backward_sweep(F, C, dU)[-1] == -1


def test_bench_iteration_times_every_part_on_a_small_synthetic_problem(capsys):
    import argparse

    bench = _load("bench_iteration")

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


def test_bench_iteration_baseline_runs_its_own_code(tmp_path):
    """A --baseline tree's state, cost and batch are of its own classes (its checkpoint loader
    resolves classes in sys.modules by name), and this tree's modules are back afterwards."""
    import argparse
    import shutil

    import gpskit
    from gpskit.dynamics.gmm import GaussianMixture

    bench = _load("bench_iteration")
    shutil.copytree(Path(gpskit.__file__).parent, tmp_path / "src" / "gpskit")
    args = argparse.Namespace(data="synthetic", warmup=1)
    base = bench.load_gpskit(str(tmp_path / "src"))
    ours = bench.load_gpskit(None)
    cache: dict = {}
    pb = bench.make_problem(base, args, 3, T=10, dX=8, dU=2, cache=cache)
    po = bench.make_problem(ours, args, 3, T=10, dX=8, dU=2, cache=cache)
    with bench.active(base):
        state = pb.fresh()
    for obj in (state.priors[0].gmm, pb.cost, pb.batch, state, state.conditions[0].controller):
        cls = type(obj)
        assert cls is getattr(base.modules[cls.__module__], cls.__name__), cls
        assert cls is not getattr(ours.modules[cls.__module__], cls.__name__), cls
    assert type(po.cost) is getattr(ours.modules[type(po.cost).__module__], type(po.cost).__name__)
    assert sys.modules["gpskit.dynamics.gmm"].GaussianMixture is GaussianMixture
    (rb, ro) = bench.time_iterations([pb, po], 1)
    assert rb["mixture"] > 0 and ro["mixture"] > 0


def test_bench_pilco_times_each_part_on_the_point_mass(capsys):
    pytest.importorskip("torch")
    bench = _load("bench_pilco")
    assert bench.main(["--task", "pointmass", "--rollouts", "3", "--repeats", "1", "--hyp-iterations", "2",
                       "--policy-iterations", "1", "--reference", "--policy"]) == 0
    out = capsys.readouterr().out
    for part in ("| gp fit |", "| cost + gradient |", "| cost + gradient, plain |", "| policy optimisation ("):
        assert part in out
    diff = float(out.split("its gradient ")[1].split()[0])
    assert diff < 1e-8


def test_bench_pilco_against_another_tree_times_both_in_turn(capsys):
    """--against with this checkout itself: the two modules are the same code, so the results
    agree exactly and each repeat gives one ratio."""
    pytest.importorskip("torch")
    bench = _load("bench_pilco")
    assert bench.main(["--task", "pointmass", "--rollouts", "3", "--repeats", "2", "--hyp-iterations", "2",
                       "--against", str(REPO)]) == 0
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("this tree / "))
    assert "of 2;" in line and "differ by 0.0e+00 (cost), 0.0e+00 (gradient)" in line, line


def test_bench_pilco_float32_measures_the_float32_jacobian_on_the_point_mass_and_the_toy(capsys):
    """The float64 Jacobian rebuilt from H agrees with pair_sums' (the script asserts it); the float32
    one leaves the expected cost at float64 round-off, and on the toy GPs fitted to noise 0.01 (sums
    cancelling by more than 1e8) it is far off: more than 1e-3 of dF/dS's largest entry."""
    pytest.importorskip("torch")
    bench = _load("bench_pilco_float32")
    assert bench.main(["--task", "pointmass", "--rollouts", "3"]) == 0
    out = capsys.readouterr().out
    assert "pointmass GP: cancellation" in out and "products in torch.float32:" in out
    for line in (x for x in out.splitlines() if "whole propagation" in x):
        assert float(line.split("cost off by ")[1].split(",")[0]) < 1e-9, line
    for line in (x for x in out.splitlines() if x.startswith("toy GP")):
        assert float(line.split("Σ|H|/max|F| up to ")[1].split(";")[0]) > 1e8, line
        assert float(line.split("off by up to ")[1].split()[0]) > 1e-3, line


def test_compare_success_reads_each_run_s_success_column(tmp_path, capsys):
    bench = _load("compare_success")
    rows = []
    for seed, shares in enumerate([(0.2, 0.9, 0.7), (0.1, 0.3, 0.5)]):
        run = tmp_path / "runs" / f"seed{seed}"
        run.mkdir(parents=True)
        with open(run / "metrics.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["iteration", "samples", "distance", "success"])
            w.writerows([i, 15 * (i + 1), 0.1, s] for i, s in enumerate(shares))
        rows.append(["lqr-flm@5", seed, str(run), "trained", 3, 1.0])
    with open(tmp_path / "runs.csv", "w", newline="") as f:
        csv.writer(f).writerows([["algo", "seed", "run", "status", "iterations", "wall_s"], *rows])
    assert bench.main([str(tmp_path), "--conditions", "3"]) == 0
    text = capsys.readouterr().out
    # seed 0 first reaches 80 % at its second iteration: 30 samples over 3 conditions
    assert "| lqr-flm@5 | 0 | 70% | 10 |" in text and "| lqr-flm@5 | 1 | 50% | never |" in text
    (tmp_path / "runs" / "seed1" / "metrics.csv").write_text("iteration,samples,distance\n0,15,0.1\n")
    with pytest.raises(SystemExit, match="no success column"):
        bench.main([str(tmp_path), "--conditions", "3"])


def test_diagnose_pusher_state_and_cost_are_gymnasiums_pusher_and_a_tiny_run_reports_each_seed(capsys):
    import gymnasium as gym

    from gpskit.sampling import rollout

    diag = _load("diagnose_pusher")
    task = diag.pusher_task([3, 4], 20)
    U = np.random.default_rng(0).uniform(-1.0, 1.0, (20, 7))

    class Replay:
        def act(self, t, x, noise=None):
            return U[min(t, 19)]

    for c, seed in enumerate((3, 4)):
        env = gym.make("Pusher-v5")
        obs, _ = env.reset(seed=seed)
        tr = rollout(task, Replay(), c, None, noisy=False)
        ret = sum(env.step(u)[1] for u in U)
        env.close()
        # The same start (the arm's joints and velocities; fingertip, object and goal); the return
        # agrees up to gymnasium reading body positions one substep stale.
        x0 = tr.X[0]
        assert np.array_equal(x0[:7], obs[:7]) and np.array_equal(x0[11:18], obs[7:14])
        assert np.array_equal(x0[task.site_pos_index.ravel()], obs[14:23])
        assert abs(-diag.reward_cost(task).evaluate(tr.X, tr.U).sum() - ret) < 1e-3 * abs(ret)
    target = diag.reach_cost(task, 0, 0.08).costs[0].target
    x0 = task.x0(0)
    obj, goal = x0[task.site_pos_index[1]], x0[task.site_pos_index[2]]
    assert np.linalg.norm(target - obj) == pytest.approx(0.08)
    assert np.linalg.norm((target - goal)[:2]) > np.linalg.norm((obj - goal)[:2])   # beyond, away from the goal

    assert diag.main(["--seeds", "3,4", "--iterations", "1", "--steps", "10", "--start", "behind"]) == 0
    out = capsys.readouterr().out
    assert [line.split("|")[1].strip() for line in out.splitlines() if line.startswith("| ") and "seed" not in line] \
        == ["3", "4"]
    assert "median final distance" in out
