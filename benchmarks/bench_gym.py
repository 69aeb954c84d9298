"""Episode returns of ``gpskit train gym:ENV_ID`` by the environment's own reward, on reset seeds
that were not used to choose the settings, against the zero-action baseline.

    python benchmarks/bench_gym.py [--env Reacher-v5] [--reset-seeds 1001,...,1008] [--noise-seeds 0 1 2] \\
        [-- TRAIN_OPTIONS]

For each noise seed (``--seed`` of the run) it runs ``gpskit train gym:ENV --gym.seeds
RESET_SEEDS --init zero TRAIN_OPTIONS`` (one condition per reset seed; without TRAIN_OPTIONS the
env's settings in :data:`ENV_ARGS`) and ``gpskit eval`` (the final controllers, once without
their noise and 5 times with it). Prints one line per run and a markdown table: the median and
range over (reset seed, noise seed) of the noiseless final controller's return, the median of the
noisy rollouts' returns, how many (reset seed, noise seed) pairs miss (Reacher, Pusher: end
farther than 0.05 from the target, the task's ``distance``; InvertedPendulum: the noiseless
rollout falls before the episode's end), the training samples and wall time per run, and the
zero-action return of the same reset seeds.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# Each env's settings, chosen on tuning reset seeds (docs/notes/2026-12-19-gym-balance-and-push.md).
# Reacher (seeds 0-3): LQR-FLM's exploration decay, fallback shrink and step floor included (they
# were its defaults then; its defaults since are tuned for 80-iteration peg runs, and 15
# iterations want the faster decay). InvertedPendulum (seeds 0-7): each fall restarts the condition, so that the
# dynamics fitted at every step are those of the pendulum up.
ENV_ARGS = {
    "Reacher-v5": ["--prior", "gmm", "--samples", "5", "--init-var", "0.1", "--iterations", "15",
                   "--exploration-decay", "0.94", "--fallback-shrink", "0.5", "--min-step-mult", "0.01"],
    "InvertedPendulum-v5": ["--prior", "gmm", "--samples", "5", "--init-var", "0.1", "--iterations", "12",
                            "--gym.terminate", "restart"],
}
DEFAULT_ARGS = ENV_ARGS["Reacher-v5"]
DEFAULT_SEEDS = "1001,1002,1003,1004,1005,1006,1007,1008"
STUCK = 0.05
#: Envs scored by whether the episode runs to its end (the return of a full episode) rather
#: than by the final distance.
FULL_RETURN = {"InvertedPendulum-v5": 1000.0}


def missed(env_id: str, condition: dict) -> bool:
    """Whether a condition's noiseless final rollout misses: falls before the episode's end
    (:data:`FULL_RETURN`), or ends farther than :data:`STUCK` from the target."""
    if env_id in FULL_RETURN:
        return condition["return_noiseless"] < FULL_RETURN[env_id]
    return condition["distance_noiseless"] > STUCK


def zero_action_returns(env_id: str, seeds: list[int]) -> list[float]:
    import gymnasium as gym

    env = gym.make(env_id)
    out = []
    for s in seeds:
        env.reset(seed=s)
        total, done = 0.0, False
        while not done:
            _, r, terminated, truncated, _ = env.step(np.zeros(env.action_space.shape))
            total += r
            done = terminated or truncated
        out.append(total)
    env.close()
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="Reacher-v5")
    p.add_argument("--reset-seeds", default=DEFAULT_SEEDS, help="comma-separated, one condition each")
    p.add_argument("--noise-seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--eval-samples", type=int, default=5)
    p.add_argument("train_args", nargs="*", help="extra options of gpskit train (after --)")
    args = p.parse_args(argv)
    train_args = args.train_args or ENV_ARGS.get(args.env, DEFAULT_ARGS)
    seeds = [int(s) for s in args.reset_seeds.split(",")]

    noiseless, noisy, stuck, walls, samples = [], [], 0, [], None
    with tempfile.TemporaryDirectory() as scratch:
        for ns in args.noise_seeds:
            out = Path(scratch) / f"seed{ns}"
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "gpskit.cli", "--quiet", "train", f"gym:{args.env}",
                            "--gym.seeds", args.reset_seeds, "--init", "zero", "--seed", str(ns), "--out", str(out),
                            *train_args], check=True, stdout=subprocess.DEVNULL)
            walls.append(time.perf_counter() - t0)
            subprocess.run([sys.executable, "-m", "gpskit.cli", "--quiet", "eval", str(out), "--samples",
                            str(args.eval_samples)], check=True, stdout=subprocess.DEVNULL)
            result = json.loads((out / "eval.json").read_text())
            samples = result["training_samples"]
            for c in result["conditions"]:
                noiseless.append(c["return_noiseless"])
                noisy.extend(c["returns"])
                stuck += missed(args.env, c)
            per = [round(c["return_noiseless"], 2) for c in result["conditions"]]
            print(f"noise seed {ns}: {samples} samples, {walls[-1]:.1f} s; noiseless return per reset seed {per}")
    if args.env in FULL_RETURN:
        short = sum(r < FULL_RETURN[args.env] for r in noisy)
        print(f"noisy rollouts that fall before the episode's end: {short}/{len(noisy)}")
    zero = zero_action_returns(args.env, seeds)
    print(f"zero action: return per reset seed {[round(float(z), 2) for z in zero]}")
    n = len(noiseless)
    print()
    print(f"{args.env}, reset seeds {args.reset_seeds}, noise seeds {args.noise_seeds}, "
          f"gpskit train ... {' '.join(train_args)}")
    print()
    miss = (f"falls before step {FULL_RETURN[args.env]:.0f}" if args.env in FULL_RETURN
            else f"final distance > {STUCK}")
    print("| | median return (noiseless) | range | median return (noisy, "
          f"{args.eval_samples} per pair) | {miss} | samples per run | wall time per run |")
    print("|---|---|---|---|---|---|---|")
    print(f"| LQR-FLM | {statistics.median(noiseless):.2f} | {min(noiseless):.2f} to {max(noiseless):.2f} | "
          f"{statistics.median(noisy):.2f} | {stuck}/{n} | {samples} | {statistics.median(walls):.1f} s |")
    print(f"| zero action | {statistics.median(zero):.2f} | {min(zero):.2f} to {max(zero):.2f} | - | - | 0 | - |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
