"""Peg-insertion benchmark of LQR-FLM: each (task, prior, seed) trained through gpskit's runner.

For every run it records the real samples until the mean distance of an iteration's samples is
below 0.1 (or "not reached"), the last iteration's and the best iteration's mean distance, an
evaluation of the final controller (:func:`gpskit.experiment.evaluate.evaluate_run`: one
noiseless rollout and 10 noisy ones) and the wall time. With ``--write-md`` it rewrites the
"## Peg insertion (LQR-FLM)" section of BENCHMARKS.md and draws, per task, distance against
samples (mean and min-max over seeds, prior against no prior) and one seed's peg-tip traces into
docs/figures/.

    python benchmarks/bench_peg.py --workers 2 --write-md          # the full benchmark
    python benchmarks/bench_peg.py --tasks peg2d --seeds 0 1 --priors gmm --out /tmp/bench

Budgets are real rollouts per run; the samples per iteration are the runner's defaults (5 with
the GMM prior, 20 without), so a budget of 100 with the prior is 20 iterations. A budget is
given as ``N`` (every run), ``PRIOR=N``, ``TASK=N`` or ``TASK/PRIOR=N``; the most specific
entry wins. Targets (from the issue): with the prior, peg2d below 0.1 within 100 samples and
peg3d within 200, in at least 4 of 5 seeds.

Every run has its own directory ``OUT/TASK-PRIOR-seedS`` (a normal gpskit run directory plus
``bench.json``); a run whose directory already holds a finished result for the same config is
reused unless ``--fresh`` is given.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import platform
import re
import shlex
import shutil
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SECTION = "## Peg insertion (LQR-FLM)"
NOTES = "### Notes"
INSERTED = 0.1
#: Samples within which the issue wants the mean distance below 0.1, with the prior, in >= 4/5 seeds.
TARGETS = {"peg2d": 100, "peg3d": 200}
DEFAULT_BUDGETS = ("peg2d/gmm=100", "peg3d/gmm=200", "none=400")
PRIOR_LABEL = {"gmm": "GMM prior", "none": "no prior"}


@dataclass(frozen=True)
class Job:
    task: str
    prior: str
    seed: int
    budget: int
    out: Path

    @property
    def name(self) -> str:
        return f"{self.task}-{self.prior}-seed{self.seed}"

    @property
    def path(self) -> Path:
        return self.out / self.name


# ----------------------------------------------------------------------------- budgets
def parse_budgets(entries: list[str]) -> dict[tuple[str | None, str | None], int]:
    """``["300", "none=400", "peg3d/gmm=200"]`` -> {(task, prior): samples}, None a wildcard."""
    out: dict[tuple[str | None, str | None], int] = {}
    for e in entries:
        key, sep, value = e.rpartition("=")
        if not sep:
            key, value = "", e
        try:
            n = int(value)
        except ValueError:
            raise SystemExit(f"--budget: {e!r}: expected N, PRIOR=N, TASK=N or TASK/PRIOR=N") from None
        if n < 1:
            raise SystemExit(f"--budget: {e!r}: the budget must be a positive number of samples")
        task, prior = None, None
        if "/" in key:
            task, prior = key.split("/", 1)
        elif key in PRIOR_LABEL:
            prior = key
        elif key:
            task = key
        if prior is not None and prior not in PRIOR_LABEL:
            raise SystemExit(f"--budget: {e!r}: unknown prior {prior!r}; expected one of {sorted(PRIOR_LABEL)}")
        out[(task, prior)] = n
    return out


def budget_for(budgets, task: str, prior: str) -> int:
    for key in ((task, prior), (task, None), (None, prior), (None, None)):
        if key in budgets:
            return budgets[key]
    raise SystemExit(f"--budget: no budget for {task} with prior {prior!r}; give e.g. {task}/{prior}=200")


# ----------------------------------------------------------------------------- one run
def make_config(job: Job):
    from gpskit.algorithms.lqr_flm import LQRFLMConfig
    from gpskit.dynamics import DynamicsConfig
    from gpskit.experiment.config import RunConfig

    probe = RunConfig(task=job.task, seed=job.seed, lqr_flm=LQRFLMConfig(dynamics=DynamicsConfig(prior=job.prior)))
    n = probe.samples_per_iteration
    iterations = max(1, job.budget // n)
    return RunConfig(task=job.task, seed=job.seed, iterations=iterations,
                     lqr_flm=LQRFLMConfig(dynamics=DynamicsConfig(prior=job.prior)))


def samples_to_threshold(rows: list[dict], threshold: float = INSERTED) -> int | None:
    """Real samples drawn up to and including the first iteration whose mean distance < threshold."""
    for r in rows:
        if r["distance"] < threshold:
            return int(r["samples"])
    return None


def run_job(job: Job, fresh: bool = False) -> dict:
    """Train (or reuse) one run and evaluate its final controller; returns its bench.json."""
    from gpskit.experiment.config import to_dict
    from gpskit.experiment.evaluate import evaluate_run
    from gpskit.experiment.runner import Run
    from gpskit.experiment.storage import read_json, write_json

    cfg = make_config(job)
    result_file = job.path / "bench.json"
    if not fresh and result_file.is_file():
        old = read_json(result_file)
        if old.get("config") == to_dict(cfg):
            old["reused"] = True
            return old
    if (job.path / "config.json").is_file():
        # An earlier run of this benchmark: start clean, so no samples of it are left behind.
        shutil.rmtree(job.path)
    t0 = time.perf_counter()
    run = Run.create(job.path, cfg)
    error = None
    try:
        rows = run.train(progress=False)
    except (ArithmeticError, ValueError, np.linalg.LinAlgError, RuntimeError) as err:
        # A failed update (e.g. the eta search) or an unstable simulation ends the run; it
        # counts as a failure and keeps the iterations finished before it (checkpointed).
        rows = run.rows
        error = f"{type(err).__name__} in iteration {len(rows)}: {err}"
        if not rows:
            raise
    t_train = time.perf_counter() - t0
    ev = evaluate_run(job.path)
    t_eval = time.perf_counter() - t0 - t_train
    result = {
        "task": job.task, "prior": job.prior, "seed": job.seed, "budget": job.budget,
        "samples_per_iteration": cfg.samples_per_iteration, "iterations": len(rows),
        "samples": [int(r["samples"]) for r in rows],
        "distance": [float(r["distance"]) for r in rows],
        "samples_to_0.1": samples_to_threshold(rows),
        "final_distance": float(rows[-1]["distance"]),
        "best_distance": float(min(r["distance"] for r in rows)),
        "eval_distance": ev["mean_distance"], "eval_distance_noiseless": ev["mean_distance_noiseless"],
        "eval_success_rate": ev["success_rate"],
        "not_pd": int(sum(int(r.get("not_pd", 0)) for r in rows)),
        "wall_train_s": round(t_train, 2), "wall_eval_s": round(t_eval, 2),
        "time_sampling_s": round(sum(float(r["time_sampling"]) for r in rows), 2),
        "time_update_s": round(sum(float(r["time_update"]) for r in rows), 2),
        "error": error, "config": to_dict(cfg), "reused": False,
    }
    write_json(result_file, result)
    return result


def _run_job_star(args):
    return run_job(*args)


# ----------------------------------------------------------------------------- summaries
def fmt_samples(n: int | None) -> str:
    return "not reached" if n is None else str(n)


def summarise(results: list[dict]) -> list[dict]:
    """One row per (task, prior), in the order first seen."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in results:
        groups.setdefault((r["task"], r["prior"]), []).append(r)
    rows = []
    for (task, prior), rs in groups.items():
        rs = sorted(rs, key=lambda r: r["seed"])
        reached = [r["samples_to_0.1"] for r in rs if r["samples_to_0.1"] is not None]
        target = TARGETS.get(task) if prior == "gmm" else None
        within = None if target is None else sum(1 for n in reached if n <= target)
        rows.append({
            "task": task, "prior": prior, "runs": rs, "n": len(rs),
            "reached": len(reached), "median_samples": float(np.median(reached)) if reached else None,
            "target": target, "within_target": within,
            # "In at least 4 of 5 seeds": a rate of 80 %, judged only on 5 seeds or more.
            "target_met": None if target is None or len(rs) < 5 else 5 * within >= 4 * len(rs),
        })
    return rows


def print_table(results: list[dict]) -> None:
    print(f"{'run':<22} {'to<0.1':>11} {'final':>7} {'best':>7} {'eval':>7} {'eval0':>7} {'wall s':>7}")
    for r in sorted(results, key=lambda r: (r["task"], r["prior"], r["seed"])):
        print(f"{r['task'] + '-' + r['prior'] + '-seed' + str(r['seed']):<22} {fmt_samples(r['samples_to_0.1']):>11} "
              f"{r['final_distance']:7.3f} {r['best_distance']:7.3f} {r['eval_distance']:7.3f} "
              f"{r['eval_distance_noiseless']:7.3f} {r['wall_train_s'] + r['wall_eval_s']:7.1f}"
              + ("  (reused)" if r.get("reused") else "") + (f"  ERROR {r['error']}" if r.get("error") else ""))


# ----------------------------------------------------------------------------- figures
def draw_figures(results: list[dict], out: Path, fig_dir: Path) -> dict[str, list[Path]]:
    """Per task: distance against samples (prior vs no prior) and the traces of the first seed."""
    from gpskit.experiment.storage import load_npz
    from gpskit.plots import plot_distance, plot_traces
    from gpskit.tasks.registry import make_task

    figures: dict[str, list[Path]] = {}
    for task in dict.fromkeys(r["task"] for r in results):
        curves = []
        for prior in ("gmm", "none"):
            rs = sorted((r for r in results if r["task"] == task and r["prior"] == prior), key=lambda r: r["seed"])
            if not rs:
                continue
            n = min(len(r["distance"]) for r in rs)
            dist = np.array([r["distance"][:n] for r in rs])
            label = f"{PRIOR_LABEL[prior]}, {rs[0]['samples_per_iteration']}/iteration ({len(rs)} seeds)"
            curves.append((label, np.array(rs[0]["samples"][:n]), dist))
        files = [plot_distance(curves, fig_dir / f"{task}_distance.png",
                               title=f"{task}: LQR-FLM, mean and min-max over seeds")]
        # Traces of one seed (the lowest) of the prior's runs (else the first prior present).
        pick = sorted((r for r in results if r["task"] == task),
                      key=lambda r: (r["prior"] != "gmm", r["seed"]))[0]
        path = out / f"{task}-{pick['prior']}-seed{pick['seed']}"
        n_it = pick["iterations"]
        its = sorted(set(np.linspace(0, n_it - 1, min(4, n_it)).round().astype(int)))
        traces = []
        for it in its:
            arrays, _ = load_npz(path / "samples" / f"iter_{it:04d}.npz")
            X = np.concatenate([arrays[k]["X"] for k in sorted(arrays) if k.startswith("cond")])
            traces.append((f"iteration {it} ({pick['samples'][it]} samples)", X))
        t = make_task(task)
        try:
            files.append(plot_traces(t, traces, fig_dir / f"{task}_traces_seed{pick['seed']}.png",
                                     title=f"{task}, {PRIOR_LABEL[pick['prior']]}, seed {pick['seed']}: "
                                           "peg tip (x, z) of each sample"))
        finally:
            if hasattr(t, "close"):
                t.close()
        figures[task] = files
    return figures


# ----------------------------------------------------------------------------- BENCHMARKS.md
def machine_line() -> str:
    model = platform.processor() or platform.machine()
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        m = re.search(r"^Model name:\s*(.+)$", out, re.M)
        if m:
            model = m.group(1).strip()
    except (OSError, subprocess.CalledProcessError):
        pass
    return f"{model}, {os.cpu_count()} cores, Python {platform.python_version()}"


def section_text(results: list[dict], figures: dict[str, list[Path]], command: str, wall_s: float,
                 workers: int, md_dir: Path, notes: str) -> str:
    summary = summarise(results)
    L = [SECTION, ""]
    n_reused = sum(1 for r in results if r.get("reused"))
    run_s = sum(r["wall_train_s"] + r["wall_eval_s"] for r in results)
    reused = (f" ({n_reused} of {len(results)} runs reused from an earlier invocation; their wall times "
              "are from when they ran)" if n_reused else "")
    L.append(f"Machine: {machine_line()}; {workers} run(s) at a time, one BLAS thread each. "
             f"Written by `benchmarks/bench_peg.py` on {time.strftime('%Y-%m-%d')}; wall time "
             f"{wall_s / 60:.1f} min{reused}, {run_s / 60:.1f} min summed over the runs.")
    L += ["", "```", command, "```", ""]
    L.append("Each run is `Run.create(...).train()` with the runner's defaults for LQR-FLM (5 samples per "
             "iteration with the GMM prior, 20 without) and the budget below. *Samples to < 0.1*: real "
             "rollouts drawn until the first iteration whose samples' mean final tip distance to the hole "
             "bottom is below 0.1 (inserted). *Final*: that mean for the last iteration. *Best*: the lowest "
             "iteration mean. *Eval*: the controller after the last update (which no training rollout "
             "tried), 10 noisy rollouts (mean distance) and one noiseless rollout.")
    L += ["", "### Summary", ""]
    L.append("| task | prior | samples / iteration | budget | seeds below 0.1 | samples to < 0.1 (per seed) "
             "| final distance, mean (per seed) | eval distance noisy / noiseless, mean | target |")
    L.append("|---|---|---|---|---|---|---|---|---|")
    for s in summary:
        rs = s["runs"]
        per_seed = ", ".join(fmt_samples(r["samples_to_0.1"]) for r in rs)
        finals = ", ".join(f"{r['final_distance']:.3f}" for r in rs)
        n_err = sum(1 for r in rs if r.get("error"))
        errors = f" ({n_err} stopped by an error)" if n_err else ""
        if s["target"] is None:
            target = "none set"
        else:
            verdict = "met" if s["target_met"] else ("not met" if s["target_met"] is False else "needs 5 seeds")
            target = f"< 0.1 within {s['target']} in >= 4/5: {s['within_target']}/{s['n']}, **{verdict}**"
        L.append(f"| {s['task']} | {PRIOR_LABEL[s['prior']]} | {rs[0]['samples_per_iteration']} | {rs[0]['budget']} "
                 f"| {s['reached']}/{s['n']}{errors} | {per_seed} | {np.mean([r['final_distance'] for r in rs]):.3f} ({finals}) "
                 f"| {np.mean([r['eval_distance'] for r in rs]):.3f} / "
                 f"{np.mean([r['eval_distance_noiseless'] for r in rs]):.3f} | {target} |")
    L += ["", "### Per run", ""]
    L.append("| task | prior | seed | samples to < 0.1 | final | best | eval noisy | eval noiseless | eval inserted "
             "| wall (s) | note |")
    L.append("|---|---|---|---|---|---|---|---|---|---|---|")
    for s in summary:
        for r in s["runs"]:
            note = ""
            if r.get("error"):
                note = f"stopped after {r['samples'][-1]} samples: {r['error'].splitlines()[0][:160]}"
            L.append(f"| {r['task']} | {PRIOR_LABEL[r['prior']]} | {r['seed']} | {fmt_samples(r['samples_to_0.1'])} "
                     f"| {r['final_distance']:.3f} | {r['best_distance']:.3f} | {r['eval_distance']:.3f} "
                     f"| {r['eval_distance_noiseless']:.3f} | {r['eval_success_rate'] * 10:.0f}/10 "
                     f"| {r['wall_train_s'] + r['wall_eval_s']:.1f} | {note} |")
    L += ["", "### Figures", ""]
    for task, files in figures.items():
        for f in files:
            rel = os.path.relpath(f, md_dir)
            L.append(f"![{task}: {f.stem}]({rel})")
            L.append("")
    if notes:
        L += [notes.rstrip(), ""]
    return "\n".join(L).rstrip() + "\n"


def write_section(md: Path, text: str) -> str:
    """Replace the section (from its heading to the next '## ' heading) in ``md``, or append it.
    Returns the hand-written '### Notes' part of the old section, which the caller keeps."""
    if md.is_file():
        old = md.read_text()
    else:
        old = f"# Benchmarks\n\nMachine: {machine_line()}.\n"
    lines = old.splitlines(keepends=True)
    start = next((i for i, l in enumerate(lines) if l.rstrip() == SECTION), None)
    if start is None:
        new = old.rstrip("\n") + "\n\n" + text
    else:
        end = next((j for j in range(start + 1, len(lines)) if lines[j].startswith("## ")), len(lines))
        tail = "".join(lines[end:])
        new = "".join(lines[:start]) + text + ("\n" + tail if tail else "")
    from gpskit.experiment.storage import atomic_write_text

    atomic_write_text(md, new)
    return new


def old_notes(md: Path) -> str:
    """The '### Notes' subsection of the old section (hand-written; kept across rewrites)."""
    if not md.is_file():
        return ""
    text = md.read_text()
    m = re.search(rf"^{re.escape(SECTION)}\s*$(.*?)(?=^## |\Z)", text, re.M | re.S)
    if not m:
        return ""
    n = re.search(rf"^{re.escape(NOTES)}\s*$.*", m.group(1), re.M | re.S)
    return n.group(0).rstrip() if n else ""


# ----------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=["peg2d", "peg3d"], help="tasks (default: peg2d peg3d)")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4], help="seeds (default: 0-4)")
    p.add_argument("--priors", nargs="+", choices=sorted(PRIOR_LABEL), default=["gmm", "none"],
                   help="dynamics priors (default: gmm none)")
    p.add_argument("--budget", nargs="+", default=list(DEFAULT_BUDGETS), metavar="SPEC",
                   help="real samples per run: N, PRIOR=N, TASK=N or TASK/PRIOR=N, the most specific "
                        f"wins (default: {' '.join(DEFAULT_BUDGETS)})")
    p.add_argument("--out", type=Path, default=REPO / "runs" / "bench_peg", help="parent of the run directories")
    p.add_argument("--workers", type=int, default=1, help="runs in parallel (processes; default 1)")
    p.add_argument("--fresh", action="store_true", help="rerun runs that already have a result")
    p.add_argument("--write-md", action="store_true",
                   help="rewrite the peg section of BENCHMARKS.md and the figures in docs/figures/")
    p.add_argument("--md", type=Path, default=REPO / "BENCHMARKS.md", help="benchmark file (with --write-md)")
    p.add_argument("--figures", type=Path, default=REPO / "docs" / "figures", help="figure folder (with --write-md)")
    a = p.parse_args(argv)
    # One thread per process, as the gpskit command runs (GPSKIT_THREADS chooses another count).
    from gpskit.threads import set_threads, threads_from_env

    set_threads(threads_from_env())

    from gpskit.tasks.registry import TASKS

    for t in a.tasks:
        if t not in TASKS:
            p.error(f"--tasks: unknown task {t!r}; expected some of {sorted(TASKS)}")
    if a.workers < 1:
        p.error("--workers: expected an integer >= 1")
    budgets = parse_budgets(a.budget)
    jobs = [Job(t, pr, s, budget_for(budgets, t, pr), a.out) for t in a.tasks for pr in a.priors for s in a.seeds]
    # Longest first, so the pool does not end on one long run.
    jobs.sort(key=lambda j: -j.budget * (3 if j.task == "peg3d" else 1))
    command = " ".join(shlex.quote(x) for x in ["python", "benchmarks/bench_peg.py", *(sys.argv[1:] if argv is None else argv)])

    t0 = time.perf_counter()
    results = []
    if a.workers == 1:
        for j in jobs:
            results.append(run_job(j, a.fresh))
            print(f"done {j.name}: samples to < 0.1 {fmt_samples(results[-1]['samples_to_0.1'])}, "
                  f"final {results[-1]['final_distance']:.3f}", flush=True)
    else:
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(a.workers, mp_context=ctx) as ex:
            futures = {ex.submit(_run_job_star, (j, a.fresh)): j for j in jobs}
            for f in as_completed(futures):
                r = f.result()
                results.append(r)
                print(f"done {futures[f].name}: samples to < 0.1 {fmt_samples(r['samples_to_0.1'])}, "
                      f"final {r['final_distance']:.3f}", flush=True)
    wall = time.perf_counter() - t0
    results.sort(key=lambda r: (a.tasks.index(r["task"]), a.priors.index(r["prior"]), r["seed"]))
    print_table(results)
    print(f"wall time {wall:.1f} s")
    from gpskit.experiment.storage import write_json

    write_json(a.out / "results.json", {"command": command, "wall_s": round(wall, 1), "runs": results})
    if a.write_md:
        figures = draw_figures(results, a.out, a.figures)
        notes = old_notes(a.md)
        text = section_text(results, figures, command, wall, a.workers, a.md.parent, notes)
        write_section(a.md, text)
        print(f"wrote {a.md} ({SECTION}) and {sum(len(v) for v in figures.values())} figures in {a.figures}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
