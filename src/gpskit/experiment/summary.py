"""The summary of a comparison: each method's distance curve over its seeds, its final distance,
and the samples it needed to come within 0.5 and 0.1 of the hole bottom."""

from __future__ import annotations

import numpy as np

THRESHOLDS = (0.5, 0.1)


def curves(rows: list[dict]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{algo: (samples [n], distance [seeds, n])}, a run that ended early padded with NaN."""
    by: dict[str, dict[int, dict]] = {}
    for r in rows:
        by.setdefault(r["algo"], {}).setdefault(int(r["seed"]), {})[int(r["samples"])] = float(r["distance"])
    out = {}
    for algo, seeds in by.items():
        samples = np.array(sorted(set().union(*[set(v) for v in seeds.values()])))
        dist = np.array([[v.get(int(s), np.nan) for s in samples] for _, v in sorted(seeds.items())])
        out[algo] = (samples, dist)
    return out


def seed_mean(a, axis=0):
    """Mean over seeds (axis 0) of the distances recorded; NaN where no seed has one."""
    with np.errstate(invalid="ignore"):
        n = np.sum(~np.isnan(a), axis=axis)
        return np.where(n > 0, np.nansum(a, axis=axis) / np.maximum(n, 1), np.nan)


def samples_to(samples: np.ndarray, dist: np.ndarray, threshold: float) -> tuple[int | None, int]:
    """First sample count at which the seed-mean distance is <= threshold (None if never), and
    the number of seeds whose distance ever is."""
    mean = seed_mean(dist)
    hit = np.flatnonzero(mean <= threshold)
    first = int(samples[hit[0]]) if hit.size else None
    return first, int(np.sum(np.nan_to_num(dist, nan=np.inf) <= threshold, axis=1).astype(bool).sum())


def final_distances(dist: np.ndarray) -> np.ndarray:
    """Each seed's last recorded distance."""
    return np.array([row[~np.isnan(row)][-1] for row in dist])


def summarize(rows: list[dict], methods: dict, failed: dict | None = None) -> list[dict]:
    """Per method: final distances over seeds, samples to 0.5 and 0.1, the runs that ended early
    (``failed``: {algo: number of runs}) and the settings."""
    failed = failed or {}
    out = []
    for algo, (samples, dist) in curves(rows).items():
        final = final_distances(dist)
        row = {"algo": algo, "seeds": dist.shape[0], "samples": int(samples[-1]), "final_mean": float(final.mean()),
               "final_std": float(final.std()), "final_min": float(final.min()), "final_max": float(final.max()),
               "inserted_final": int(np.sum(final < 0.1)), "ended_early": int(failed.get(algo, 0))}
        for thr in THRESHOLDS:
            first, n = samples_to(samples, dist, thr)
            row[f"samples_to_{thr}"] = "" if first is None else first
            row[f"seeds_reaching_{thr}"] = n
        m = methods.get(algo)
        row["settings"] = "" if m is None or not m.overrides else " ".join(f"{k}={v}" for k, v in m.overrides)
        out.append(row)
    return out


def summary_markdown(summary: list[dict]) -> str:
    head = ("| method | settings | samples | final distance (mean ± std) | min-max | samples to 0.5 | "
            "samples to 0.1 |\n|---|---|---|---|---|---|---|")
    lines = [head]
    for r in summary:
        s5, s1 = (f"{r[f'samples_to_{t}'] if r[f'samples_to_{t}'] != '' else 'never'} "
                  f"({r[f'seeds_reaching_{t}']}/{r['seeds']})" for t in THRESHOLDS)
        early = f" ({r['ended_early']} ended early)" if r.get("ended_early") else ""
        lines.append(f"| {r['algo']} | {r['settings'] or '-'} | {r['samples']} | {r['final_mean']:.3f} ± "
                     f"{r['final_std']:.3f}{early} | {r['final_min']:.3f}-{r['final_max']:.3f} | {s5} | {s1} |")
    return "\n".join(lines)
