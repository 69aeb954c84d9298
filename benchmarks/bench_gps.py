"""Benchmark of guided policy search: the policy on held-out hole positions and on several arm starts.

For each task and seed: train a run directory with ``--algo gps`` (or mdgps), then evaluate it as
``gpskit eval RUN --holes 20`` does (hole tasks: 20 hole positions drawn uniformly from the
region, the same 20 for every seed; the policy's mean and, ``--samples`` times per position,
with its noise) or on the run's own conditions (peg2d-starts / peg3d-starts). Prints a markdown
table (success rate = final distance < 0.1) and writes ``results.json`` under ``--out``.

    python benchmarks/bench_gps.py --tasks hole2d,hole3d,peg2d-starts,peg3d-starts --seeds 0,1,2 \\
        [--algo gps] [--iterations 15] [--samples 3] [--set gps.lambda_step=2.0 ...] [--out bench-runs]

One run at a time, torch and BLAS on one thread (as the gpskit command; ``GPSKIT_THREADS`` chooses another count).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from gpskit.experiment.config import RunConfig, from_dict
from gpskit.experiment.evaluate import evaluate
from gpskit.experiment.policy_eval import selection_key
from gpskit.experiment.runner import Run
from gpskit.experiment.storage import write_json
from gpskit.plots import draw_evaluation


def parse_value(text: str):
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


def make_config(task: str, algo: str, seed: int, iterations: int, overrides: list[str]) -> RunConfig:
    """RunConfig with ``section.field=value`` overrides (e.g. ``gps.lambda_step=2``)."""
    cfg = RunConfig(task=task, algo=algo, seed=seed, iterations=iterations)
    nested: dict[str, dict] = {}
    top: dict = {}
    for item in overrides:
        key, _, value = item.partition("=")
        if "." in key:
            section, name = key.split(".", 1)
            nested.setdefault(section, {})[name] = parse_value(value)
        else:
            top[key] = parse_value(value)
    return from_dict(RunConfig, {**top, **nested}, base=cfg)


def one(task: str, algo: str, seed: int, iterations: int, overrides: list[str], out: Path, samples: int,
        holes: int) -> dict:
    cfg = make_config(task, algo, seed, iterations, overrides)
    path = out / f"{task}-{algo}-seed{seed}"
    t0 = time.perf_counter()
    run = Run.create(path, cfg, overwrite=True)
    rows = run.train(progress=False)
    t1 = time.perf_counter()
    ev = evaluate(path, samples=samples, holes=holes if task.startswith("hole") else None)
    draw_evaluation(ev, path)                       # RUN/plots/policy_holes.png, as gpskit eval draws it
    write_json(path / "eval.json", ev.result)
    result = ev.result
    t2 = time.perf_counter()
    section = result["holes"] if "holes" in result else result["policy"]
    return {"task": task, "algo": algo, "seed": seed, "iterations": iterations,
            "training_samples": rows[-1]["samples"], "train_s": round(t1 - t0, 1), "eval_s": round(t2 - t1, 1),
            "success_rate": section["success_rate"], "success_rate_noisy": section["success_rate_noisy"],
            "mean_distance": section["mean_distance"], "mean_distance_noisy": section["mean_distance_noisy"],
            "evaluated_on": "held-out holes" if "holes" in result else "training conditions",
            "K": len(section["distances"]), "controllers_success": result["success_rate_noiseless"],
            "policy_train_success": result["policy"]["success_rate"],
            "policy_train_distance": result["policy"]["mean_distance"],
            "run": str(path)}


def _train_cell(rs: list[dict]) -> str:
    """Success of the policy's mean and of the final controllers (noiseless) on the run's own
    conditions, per seed: where a held-out failure comes from (fit or generalisation)."""
    pol = " / ".join(f"{100 * r['policy_train_success']:.0f}" for r in rs)
    ctl = " / ".join(f"{100 * r['controllers_success']:.0f}" for r in rs)
    return f"policy {pol} %, controllers {ctl} %"


def best_by_training(rs: list[dict]) -> dict:
    """The run a user would keep without looking at held-out holes: the most training
    conditions inserted by the policy's mean, ties broken by its lower mean distance there."""
    return min(rs, key=lambda r: selection_key(r["policy_train_success"], r.get("policy_train_distance", 0.0)))


def _best_cell(rs: list[dict]) -> str:
    b = best_by_training(rs)
    return f"seed {b['seed']}: {100 * b['success_rate']:.0f} %"


def table(results: list[dict]) -> str:
    lines = ["| task | algo | evaluated on | seeds | policy mean: success | with noise: success | mean distance "
             "(mean policy) | on the training conditions (seeds) | best seed by the training conditions | "
             "real samples per run | train time per run | eval time per run |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    keys = sorted({(r["task"], r["algo"]) for r in results}, key=lambda k: [r["task"] for r in results].index(k[0]))
    for task, algo in keys:
        rs = [r for r in results if r["task"] == task and r["algo"] == algo]
        sr = [r["success_rate"] for r in rs]
        srn = [r["success_rate_noisy"] for r in rs]
        per_seed = " / ".join(f"{100 * s:.0f}" for s in sr)
        lines.append(
            f"| {task} | {algo} | {rs[0]['evaluated_on']} ({rs[0]['K']}) | {len(rs)} | "
            f"{100 * np.mean(sr):.0f} % ({per_seed}) | {100 * np.mean(srn):.0f} % | "
            f"{np.mean([r['mean_distance'] for r in rs]):.3f} | {_train_cell(rs)} | {_best_cell(rs)} | "
            f"{rs[0]['training_samples']} | "
            f"{np.mean([r['train_s'] for r in rs]):.0f} s | {np.mean([r['eval_s'] for r in rs]):.0f} s |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", default="hole2d,hole3d,peg2d-starts,peg3d-starts")
    ap.add_argument("--algo", default="gps", choices=["gps", "mdgps"])
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--iterations", type=int, default=15)
    ap.add_argument("--samples", type=int, default=3, help="noisy policy rollouts per position / condition")
    ap.add_argument("--holes", type=int, default=20)
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                    help="config override, e.g. gps.lambda_step=2 (repeatable)")
    ap.add_argument("--out", type=Path, default=Path("bench-runs"))
    args = ap.parse_args(argv)
    # One thread per process, as the gpskit command runs (GPSKIT_THREADS chooses another count).
    from gpskit.threads import set_threads, threads_from_env

    set_threads(threads_from_env())
    results = []
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    for task in args.tasks.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            r = one(task, args.algo, seed, args.iterations, args.set, out, args.samples, args.holes)
            results.append(r)
            print(json.dumps(r), flush=True)
            (out / "results.json").write_text(json.dumps({"args": vars(args) | {"out": str(out)},
                                                          "results": results}, indent=2))
    print(table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
