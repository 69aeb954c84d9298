"""`gpskit compare`: a tiny comparison writes its csv, summary and figure; reruns are skipped;
sweeps record their choice; bad input ends in one line and exit status 2."""

import json

import numpy as np
import pytest

from gpskit.algorithms import ALGORITHMS
from gpskit.algorithms.reps import REPS
from gpskit.cli import main
from gpskit.experiment.compare import CompareSpec, run_config
from gpskit.experiment.methods import CompareError, Method, parse_methods
from gpskit.experiment.summary import samples_to, summarize
from gpskit.experiment.storage import read_csv


def test_compare_tiny_budget_writes_csv_summary_and_figure(tmp_path, capsys):
    out = tmp_path / "cmp"
    argv = ["--quiet", "compare", "pointmass", "--algos", "lqr-flm,reps@10,rwr@10,cem@10", "--seeds", "2",
            "--budget", "20", "--out", str(out)]
    assert main(argv) == 0
    rows = read_csv(out / "comparison.csv")
    assert set(rows[0]) == {"algo", "seed", "samples", "distance"}
    assert {r["algo"] for r in rows} == {"lqr-flm@5", "reps@10", "rwr@10", "cem@10"}
    lqr = [r for r in rows if r["algo"] == "lqr-flm@5" and r["seed"] == 1]
    assert [r["samples"] for r in lqr] == [5, 10, 15, 20]
    assert [r["samples"] for r in rows if r["algo"] == "reps@10" and r["seed"] == 0] == [10, 20]
    png = (out / "comparison.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    summary = {r["algo"]: r for r in read_csv(out / "summary.csv")}
    assert summary["reps@10"]["seeds"] == 2 and summary["reps@10"]["samples"] == 20
    finals = [r["distance"] for r in rows if r["algo"] == "cem@10" and r["samples"] == 20]
    assert summary["cem@10"]["final_mean"] == pytest.approx(np.mean(finals))
    assert "| reps@10 |" in (out / "summary.md").read_text()
    # Each (method, seed) is an ordinary, resumable run directory.
    assert (out / "runs" / "reps@10" / "seed1" / "checkpoint.npz").exists()
    # A second call skips the finished runs and writes the same numbers.
    capsys.readouterr()
    assert main(argv) == 0
    assert capsys.readouterr().out.count("skipped") == 8
    assert read_csv(out / "comparison.csv") == rows
    # Another algorithm's settings do not matter to a finished run; its own do.
    import json as _json
    cfg_path = out / "runs" / "reps@10" / "seed0" / "config.json"
    cfg = _json.loads(cfg_path.read_text())
    cfg["cem"] = {"elite_fraction": 0.5}        # as config.json files with every section hold it
    cfg_path.write_text(_json.dumps(cfg))
    assert main(argv) == 0
    cfg["reps"]["epsilon"] = 3.0
    cfg_path.write_text(_json.dumps(cfg))
    assert main(argv) == 2
    assert "holds a run with other settings (reps.epsilon: 3.0 != 1.0)" in capsys.readouterr().err
    cfg["reps"]["epsilon"] = 1.0
    cfg_path.write_text(_json.dumps(cfg))
    # A larger budget continues the runs instead of starting again.
    assert main(argv[:-4] + ["--budget", "30", "--out", str(out)]) == 0
    assert "continued" in capsys.readouterr().out
    assert max(r["samples"] for r in read_csv(out / "comparison.csv")) == 30


def test_compare_sweep_records_choice_and_uses_it(tmp_path, capsys):
    out = tmp_path / "sw"
    assert main(["--quiet", "compare", "pointmass", "--algos", "rwr@10", "--seeds", "1", "--budget", "20",
                 "--sweep", "rwr.temperature=0.05,2.0", "--sweep-seeds", "1", "--out", str(out)]) == 0
    sweep = read_csv(out / "sweep.csv")
    assert sorted(r["rwr.temperature"] for r in sweep) == [0.05, 2.0]
    assert all(r["seed"] == 1000 for r in sweep)                   # sweep seeds are held out
    chosen = json.loads((out / "chosen.json").read_text())
    # Two iterations: the score (mean over the last quarter, at least one iteration) is the final.
    assert all(r["last_quarter_distance"] == r["final_distance"] for r in sweep)
    best = min(sweep, key=lambda r: r["last_quarter_distance"])
    assert chosen == {"rwr@10": {"temperature": best["rwr.temperature"]}}
    summary = read_csv(out / "summary.csv")
    assert summary[0]["settings"] == f"temperature={best['rwr.temperature']}"
    cfg = json.loads((out / "runs" / f"rwr_temperature-{best['rwr.temperature']}@10" / "seed0" /
                      "config.json").read_text())
    assert cfg["rwr"]["temperature"] == best["rwr.temperature"] and cfg["seed"] == 0


def test_compare_budget_and_seeds_per_algorithm(tmp_path):
    out = tmp_path / "per"
    assert main(["--quiet", "compare", "pointmass", "--algos", "reps@10,cem@5", "--seeds", "2", "--seeds", "cem=1",
                 "--budget", "20", "--budget", "cem=10", "--out", str(out)]) == 0
    summary = {r["algo"]: r for r in read_csv(out / "summary.csv")}
    assert (summary["reps@10"]["seeds"], summary["reps@10"]["samples"]) == (2, 20)
    assert (summary["cem@5"]["seeds"], summary["cem@5"]["samples"]) == (1, 10)


class FailingREPS(REPS):
    """REPS whose third update breaks down, as an eta search can."""

    name = "failing-reps"

    def iteration(self, state, batches, extra=None):
        if state.iteration == 2:
            raise ArithmeticError("eta search failed (test)")
        return super().iteration(state, batches, extra)


def test_compare_keeps_a_run_that_breaks_down_and_says_so(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(ALGORITHMS, "failing-reps", FailingREPS)
    out = tmp_path / "f"
    assert main(["--quiet", "compare", "pointmass", "--algos", "failing-reps@10,reps@10", "--seeds", "1",
                 "--budget", "40", "--out", str(out)]) == 0
    assert "failed after 2 iterations (ArithmeticError: eta search failed (test))" in capsys.readouterr().out
    rows = read_csv(out / "comparison.csv")
    assert [r["samples"] for r in rows if r["algo"] == "failing-reps@10"] == [10, 20]
    summary = {r["algo"]: r for r in read_csv(out / "summary.csv")}
    assert summary["failing-reps@10"]["ended_early"] == 1 and summary["reps@10"]["ended_early"] == 0
    assert "1 ended early" in (out / "summary.md").read_text()


def test_parse_methods_expands_the_papers_settings():
    labels = [m.label for m in parse_methods("lqr-flm,lqr-flm:prior=none,reps,pilco,ilqg,cem@7")]
    assert labels == ["lqr-flm@5", "lqr-flm:prior=none@20", "reps@20", "reps@100", "pilco@5", "ilqg@1", "cem@7"]
    m = parse_methods("reps:epsilon=0.5@40")[0]
    assert m == Method("reps", 40, (("epsilon", 0.5),)) and m.slug == "reps_epsilon-0.5@40"


def test_sweep_score_is_the_last_quarter():
    from gpskit.experiment.compare import late_distance

    rows = [{"distance": d} for d in (9.0, 9.0, 9.0, 9.0, 9.0, 9.0, 1.0, 3.0)]
    assert late_distance(rows) == pytest.approx(2.0)
    assert late_distance(rows[:3]) == pytest.approx(9.0)


def test_samples_to_threshold_uses_the_seed_mean():
    samples = np.array([10, 20, 30])
    dist = np.array([[1.0, 0.4, 0.05], [1.0, 0.7, 0.3]])
    assert samples_to(samples, dist, 0.5) == (30, 2)        # mean 0.55 at 20, 0.175 at 30
    assert samples_to(samples, dist, 0.1) == (None, 1)
    rows = [{"algo": "a", "seed": s, "samples": int(n), "distance": float(d)}
            for s in range(2) for n, d in zip(samples, dist[s])]
    summary = summarize(rows, {})[0]
    assert summary["final_mean"] == pytest.approx(0.175) and summary["inserted_final"] == 1


@pytest.mark.parametrize("args, message", [
    (["--algos", "reps,foo"], "--algos: unknown algorithm 'foo'"),
    (["--algos", "reps", "--budget", "10"], "--budget 10 is smaller than one iteration of reps@20 (20 samples)"),
    (["--algos", "reps", "--sweep", "reps.epsilon=0.5,abc"], "--sweep reps.epsilon: 'abc' is not a number"),
    (["--algos", "pilco", "--sweep", "pilco.inducing=10,2.5"], "--sweep pilco.inducing: '2.5' is not an integer"),
    (["--algos", "cem", "--sweep", "cem.weighting=often"], "--sweep cem.weighting: 'often' is not one of"),
    (["--algos", "reps", "--sweep", "reps.nothing=1"], "REPSConfig has no field 'nothing'"),
    (["--algos", "reps", "--sweep", "rwr.temperature=1"], "no method in --algos uses the 'rwr' settings"),
    (["--algos", "reps", "--sweep", "epsilon"], "expected SECTION.FIELD=V1,V2"),
    (["--algos", "reps@x"], "samples after '@' must be an integer"),
    (["--algos", "reps:epsilon=-1"], "epsilon: expected a number > 0.0"),
    (["--seeds", "0"], "--seeds: expected an integer >= 1"),
    (["--algos", "reps", "--budget", "foo=3"], "--budget foo=3: unknown algorithm 'foo'"),
    (["--algos", "ilqg"], "cannot linearise"),
    (["--algos", "reps", "--seeds", "cem=1"], "--seeds cem=1: no method in --algos uses 'cem'"),
    (["--algos", "reps", "--sweep-budget", "cem=40"], "--sweep-budget cem=40: no method in --algos uses 'cem'"),
    (["--algos", "lqr-flm@2,,cem@2"], "--algos lqr-flm@2,,cem@2: an empty entry (two commas in a row, or one at"),
    (["--algos", "reps,"], "--algos reps,: an empty entry"),
])
def test_compare_bad_input_is_one_line_exit_2(tmp_path, capsys, args, message):
    code = main(["--quiet", "compare", "pointmass", "--out", str(tmp_path / "bad")] + args)
    err = capsys.readouterr().err
    assert code == 2
    assert message in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_a_comparison_refuses_methods_whose_rollouts_the_budget_does_not_count():
    spec = CompareSpec(task="pointmass", methods=[])
    method = parse_methods("mdgps@5:policy_samples=2")[0]
    with pytest.raises(CompareError, match="policy_samples: must be 0 in a comparison"):
        run_config(spec, method, 0, 400)
    assert run_config(spec, parse_methods("mdgps@5")[0], 0, 400).iterations == 80


def test_a_line_search_s_trials_count_against_the_budget(tmp_path, capsys):
    """LQR-FLM with a line search of two multiples draws 5 + 3 rollouts per iteration on the one
    condition, so a budget of 400 is 50 iterations, not 80; and every run stays within it."""
    spec = CompareSpec(task="pointmass", methods=[])
    method = parse_methods("lqr-flm@5:line_search=4 16")[0]
    assert method.slug == "lqr-flm_line_search-4-16@5"
    cfg = run_config(spec, method, 0, 400)
    assert cfg.lqr_flm.line_search_mults == (4.0, 16.0) and cfg.iterations == 50
    assert main(["--quiet", "compare", "pointmass", "--algos", "lqr-flm@5:line_search=4 16", "--budget", "7",
                 "--out", str(tmp_path / "c")]) == 2
    assert "--budget 7 is smaller than one iteration of lqr-flm:line_search=4 16@5 (8 samples)" in capsys.readouterr().err
    assert main(["--quiet", "compare", "pointmass", "--algos", "lqr-flm@5:line_search=4 16", "--budget", "40",
                 "--seeds", "1", "--out", str(tmp_path / "c")]) == 0
    rows = read_csv(next((tmp_path / "c" / "runs").glob("lqr-flm_line_search-4-16@5/seed0/metrics.csv")))
    assert len(rows) == 5 and int(rows[-1]["samples"]) <= 40


def test_comparison_figure_marks_the_task_s_own_levels(monkeypatch, tmp_path):
    """The peg lines ("peg in hole", "inserted") are the peg tasks' levels; a basket comparison
    is drawn with its own axis label and no peg lines."""
    import gpskit.plots as plots
    from gpskit.tasks.registry import task_class

    figures = []
    monkeypatch.setattr(plots, "save_figure", lambda fig, path: figures.append(fig) or path)
    rows = [{"algo": "cem@20", "seed": s, "samples": n, "distance": 1.0 / n} for s in range(2) for n in (20, 40)]
    for name in ("peg2d", "basket-in"):
        cls = task_class(name)
        plots.plot_comparison(rows, tmp_path / "c.png", ylabel=cls.distance_label, levels=cls.distance_levels)
    peg, basket = ([t.get_text() for t in f.axes[0].get_legend().get_texts()] for f in figures)
    assert peg == ["cem@20", "peg in hole (0.5)", "inserted (0.1)"]
    assert basket == ["cem@20"]
    assert figures[1].axes[0].get_ylabel() == "ball to target at the last step"
