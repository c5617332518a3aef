"""Measure a scripted expert's success rate over a range of seeds (the issue target: >= 98%).

    python experiments/expert_success.py --task buttons --episodes 100 --workers 2
    python experiments/expert_success.py --task wipe --episodes 20 task.expert.grasp_height=[0.0,0.012]
Prints the success rate, per-target breakdown, failure reasons, episode-length statistics and the
peak wrist force (the largest contact force held over the env's force-limit window, and the largest
single 100 Hz sample, both tool-weight tared and noise-free) against the env's protective force limit.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time
from collections import Counter, defaultdict
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from fmvla.config import task_env_and_expert_kwargs

_ENV = {}


def _init(task, env_kwargs, expert_cfg):
    from fmvla.tasks.registry import make_env
    from fmvla.utils import exit_with_parent

    exit_with_parent()

    _ENV.update(task=task, env=make_env(task, **env_kwargs), env_kwargs=env_kwargs, expert=expert_cfg)


def _episode(seed):
    from fmvla.tasks.rollout import record_expert_episode

    ep = record_expert_episode(_ENV["env"], task=_ENV["task"], seed=seed, env_kwargs=_ENV["env_kwargs"],
                               expert_config=_ENV["expert"])
    env = _ENV["env"]
    sample_peak = max(float(np.linalg.norm(ep.wrench_clean[arm][:, :3], axis=1).max()) for arm in ep.wrench_clean)
    return (seed, ep.target, ep.success, ep.failure_reason, ep.info["duration_s"], ep.info["final_events"],
            ep.info["phases"], max(env.peak_force.values()), sample_peak)


def time_leak(results, bin_s: float = 1.0) -> tuple[float, float, int]:
    """How well elapsed time alone predicts the events so far at the expert's same-looking waypoints
    (phases named dwell_<k>, k = events so far): majority class per time bin, fitted on one half of the
    seeds and scored on the other, against always guessing the fitting half's most common class.

    Targets cycle with the seed, so the halves are even/odd seeds when the number of targets is odd
    (buttons, wipe: 3) and alternating seed pairs when it is even (cups: 2); each half then holds every
    target."""
    period = len({r[1] for r in results})
    stride = 1 if period % 2 else 2

    def waypoints(rows):
        return [(t, int(name.split("_")[1])) for r in rows for name, t in r[6]
                if name.startswith("dwell_") and name.split("_")[1].isdigit()]

    fit = waypoints([r for r in results if (r[0] // stride) % 2 == 0])
    test = waypoints([r for r in results if (r[0] // stride) % 2 == 1])
    if not fit or not test:
        return float("nan"), float("nan"), 0
    bins = defaultdict(Counter)
    for t, k in fit:
        bins[int(t // bin_s)][k] += 1
    prior = Counter(k for _, k in fit).most_common(1)[0][0]
    guess = {b: c.most_common(1)[0][0] for b, c in bins.items()}
    accuracy = sum(guess.get(int(t // bin_s), prior) == k for t, k in test) / len(test)
    chance = sum(k == prior for _, k in test) / len(test)
    return accuracy, chance, len(test)


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--task", default="buttons")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed-start", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of the task, e.g. task.expert.grasp_height=[0.0,0.012]")
    args = parser.parse_args()

    env_kwargs, expert_cfg = task_env_and_expert_kwargs(args.task, args.overrides)
    start = time.monotonic()
    with ProcessPoolExecutor(args.workers, mp_context=mp.get_context("spawn"), initializer=_init,
                             initargs=(args.task, env_kwargs, expert_cfg)) as pool:
        results = list(pool.map(_episode, range(args.seed_start, args.seed_start + args.episodes)))
    wall = time.monotonic() - start

    ok = sum(r[2] for r in results)
    by_target = defaultdict(lambda: [0, 0])
    for _, target, success, *_ in results:
        by_target[target][0] += success
        by_target[target][1] += 1
    reasons = Counter(r[3] for r in results if not r[2])
    durations = np.array([r[4] for r in results])
    print(f"task {args.task}: expert success {ok}/{len(results)} = {100 * ok / len(results):.1f}% "
          f"(seeds {args.seed_start}..{args.seed_start + args.episodes - 1})")
    for target in sorted(by_target):
        s, n = by_target[target]
        print(f"  target {target}: {s}/{n}")
    print(f"  failures: {dict(reasons) or 'none'}" + "".join(
        f"\n    seed {r[0]}: {r[3]} (target {r[1]}, events {r[5]})" for r in results if not r[2]))
    print(f"  episode length: mean {durations.mean():.1f} s, min {durations.min():.1f} s, max {durations.max():.1f} s")
    held = np.array([r[7] for r in results])
    sample = np.array([r[8] for r in results])
    limit = env_kwargs.get("force_limit")
    print(f"  peak wrist force held over {env_kwargs.get('force_limit_window_s')} s: median {np.median(held):.1f} N, "
          f"max {held.max():.1f} N (limit {limit} N); largest single sample: median {np.median(sample):.1f} N, "
          f"max {sample.max():.1f} N (impacts)")
    leak, chance, n = time_leak(results)
    print(f"  elapsed-time leak at the same-looking waypoints: {100 * leak:.1f}% of held-out waypoints' "
          f"event count guessed from elapsed time alone (majority-class baseline {100 * chance:.1f}%, {n} waypoints)")
    print(f"  wall {wall:.0f} s with {args.workers} workers ({60 * len(results) / wall:.1f} episodes/min)")


if __name__ == "__main__":
    main()
