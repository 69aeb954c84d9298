"""Why LQR-FLM loses an insertion it had: long runs on one task, the first iteration after the
peg was in (mean distance < 0.05) at which the batch's mean distance is back above 0.3, and how
each run ends, with the rollouts' final distances and largest commanded torques.

    python benchmarks/diagnose_drift.py [--task peg2d] [--seeds 10] [--iterations 80] \\
        [--out drift-runs] [--reuse] [-- extra gpskit train options, e.g. --max-step-mult 2]

Iterations are numbered from 0 (iteration i drew samples 5i+1 .. 5i+5 at 5 per iteration).
``--reuse`` analyses runs already in ``--out`` that have the iterations instead of training them
again. Prints two markdown tables and a summary line (mean final distance, mean distance over the
last quarter of the iterations, fraction of the second half's iterations below 0.1).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

INSERTED, OUT, IN = 0.05, 0.3, 0.1


def first_drop(d: np.ndarray) -> int | None:
    """First iteration after the first one below INSERTED whose mean distance exceeds OUT."""
    inside = np.flatnonzero(d < INSERTED)
    if len(inside) == 0:
        return None
    later = [i for i in range(int(inside[0]), len(d)) if d[i] > OUT]
    return later[0] if later else None


def _batch(path: Path, i: int) -> tuple[str, str]:
    """The first condition's rollouts of iteration i: final distances, largest |commanded torque|."""
    from gpskit.experiment.storage import load_npz

    arrays, _ = load_npz(path / "samples" / f"iter_{i:04d}.npz")
    b = arrays["cond0"]
    torque = np.abs(b["U"]).max(axis=(1, 2))
    return " ".join(f"{v:.2f}" for v in b["distance"]), " ".join(f"{v:.0f}" for v in torque)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="peg2d")
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--iterations", type=int, default=80)
    p.add_argument("--out", type=Path, default=Path("drift-runs"))
    p.add_argument("--reuse", action="store_true", help="analyse finished runs in --out instead of retraining")
    args = p.parse_args(argv)
    # One thread per process, as the gpskit command runs (GPSKIT_THREADS chooses another count).
    from gpskit.threads import set_threads, threads_from_env

    set_threads(threads_from_env())

    from gpskit.cli import main as gpskit
    from gpskit.experiment.runner import CHECKPOINT, Run

    drops = ["| seed | left the hole at iteration | back below 0.1 at | that batch: final distances | "
             "that batch: largest commanded torque |", "|---|---|---|---|---|"]
    ends = ["| seed | final distance | mean over the last quarter | iterations above 0.3 after the first drop | "
            "last batch: final distances | last batch: largest commanded torque | final controller: largest gain |",
            "|---|---|---|---|---|---|---|"]
    finals, late, frac = [], [], []
    for seed in range(args.seeds):
        path = args.out / f"seed{seed}"
        if not (args.reuse and (path / CHECKPOINT).exists() and Run.load(path).iteration >= args.iterations):
            rc = gpskit(["--quiet", "train", args.task, "--iterations", str(args.iterations), "--seed", str(seed),
                         "--out", str(path), "--overwrite", "--algo", "lqr-flm", *extra])
            if rc:
                return rc
        run = Run.load(path)
        d = np.array([r["distance"] for r in run.rows[:args.iterations]])
        finals.append(d[-1])
        late.append(d[-max(1, len(d) // 4):].mean())
        frac.append((d[len(d) // 2:] < IN).mean())
        i = first_drop(d)
        gain = np.abs(run.state.conditions[0].controller.K).max()
        last_d, last_u = _batch(path, len(d) - 1)
        if i is None:
            drops.append(f"| {seed} | - | | | |")
            ends.append(f"| {seed} | {d[-1]:.3f} | {late[-1]:.3f} | - | {last_d} | {last_u} | {gain:.0f} |")
            continue
        back = next((j for j in range(i + 1, len(d)) if d[j] < IN), None)
        dd, uu = _batch(path, i)
        drops.append(f"| {seed} | {i} | {'-' if back is None else back} | {dd} | {uu} |")
        ends.append(f"| {seed} | {d[-1]:.3f} | {late[-1]:.3f} | {int((d[i:] > OUT).sum())} of {len(d) - i} | "
                    f"{last_d} | {last_u} | {gain:.0f} |")
    print("\n".join(drops) + "\n\n" + "\n".join(ends))
    print(f"\n{args.task}, {args.seeds} seeds, {args.iterations} iterations {' '.join(extra)}: mean final distance "
          f"{np.mean(finals):.3f}, mean over the last quarter {np.mean(late):.3f}, fraction of the second half's "
          f"iterations below 0.1: {np.mean(frac):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
