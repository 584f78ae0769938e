"""Collection throughput: frames/s with MCAP writing, 1 and 2 workers, pendulum and ur10.

    MUJOCO_GL=egl python bench/collect.py [--episodes 64] [--repeats 2]

Each row collects episodes of the task's default length into a fresh temporary directory with
``lgssm_ppl.rollout.collect`` (spawned workers, each building its own task and renderer; the
spawn start-up is included). The last column projects the paper's pendulum dataset
(2048 episodes of 32 frames) at the median rate.
"""
from __future__ import annotations

import argparse
import importlib
import statistics
import tempfile
import time

from lgssm_ppl.rollout import collect


def measure(task: str, workers: int, episodes: int, repeats: int) -> list[float]:
    rates = []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as out:
            start = time.perf_counter()
            paths = collect(task, episodes, out, seed=0, workers=workers, progress=False)
            elapsed = time.perf_counter() - start
        n_frames = importlib.import_module("lgssm_ppl.plugins").TASKS.get(task).episode_length
        rates.append(len(paths) * n_frames / elapsed)
    return rates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    tasks = ["pendulum"]
    try:
        importlib.import_module("lgssm_ppl.tasks.ur10")
        tasks.append("ur10")
    except ImportError as err:
        print(f"skipping ur10: lgssm_ppl.tasks.ur10 does not import yet ({err})")
    print(f"{'task':<10}{'workers':>8}{'episodes':>10}{'frames/s (runs)':>28}{'median':>10}"
          f"{'2048x32 pendulum':>18}")
    for task in tasks:
        for workers in (1, 2):
            rates = measure(task, workers, args.episodes, args.repeats)
            median = statistics.median(rates)
            runs = " ".join(f"{r:.0f}" for r in rates)
            projection = f"{2048 * 32 / median:.0f} s" if task == "pendulum" else "-"
            print(f"{task:<10}{workers:>8}{args.episodes:>10}{runs:>28}{median:>10.0f}{projection:>18}")


if __name__ == "__main__":
    main()
