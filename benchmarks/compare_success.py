"""Success per run of a `gpskit compare` directory, for tasks whose metrics.csv has a ``success``
column (the share of an iteration's rollouts that succeed): per method and seed, the share at the
last iteration and the samples per condition until an iteration first reached 80 %.

    python benchmarks/compare_success.py compare/basket-in --conditions 3
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", type=Path, help="the --out directory of gpskit compare")
    p.add_argument("--conditions", type=int, required=True, help="conditions of the task (samples are counted over all)")
    p.add_argument("--share", type=float, default=0.8, help="success share that counts as reached (default: 0.8)")
    args = p.parse_args(argv)
    print(f"| method | seed | final success | samples / condition to >= {args.share:.0%} |")
    print("|---|---|---|---|")
    for row in csv.DictReader(open(args.out / "runs.csv")):
        metrics = list(csv.DictReader(open(Path(row["run"]) / "metrics.csv")))
        # Rows written before the task had a success test (a resumed older run) leave it empty.
        metrics = [m for m in metrics if m.get("success") not in (None, "")]
        if not metrics:
            raise SystemExit(f"{row['run']}: metrics.csv has no success column")
        first = next((int(m["samples"]) // args.conditions for m in metrics if float(m["success"]) >= args.share), None)
        print(f"| {row['algo']} | {row['seed']} | {float(metrics[-1]['success']):.0%} | "
              f"{'never' if first is None else first} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
