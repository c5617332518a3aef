"""Environment benchmarks (`make bench`): env steps/s with cameras off and on, and demos/minute.

Runs in one process (one core), medians over repeats. Targets from the issue: >= 40 steps/s with
cameras off, >= 15 steps/s with three 64x64 cameras.

    python experiments/bench_env.py [--tasks buttons] [--steps 200] [--repeats 3] [--demos 3]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from fmvla.config import task_env_and_expert_kwargs
from fmvla.tasks.registry import make_env
from fmvla.tasks.rollout import record_expert_episode


def steps_per_second(env, steps: int, repeats: int) -> float:
    rates = []
    rng = np.random.default_rng(0)
    for r in range(repeats):
        env.reset(seed=r)
        start = time.perf_counter()
        for _ in range(steps):
            _, _, done, _ = env.step(rng.uniform(-0.3, 0.3, 14))
            if done:
                env.reset(seed=r + 100)
        rates.append(steps / (time.perf_counter() - start))
    return statistics.median(rates)


def demos_per_minute(task: str, env_kwargs: dict, expert_cfg: dict, demos: int) -> tuple[float, float]:
    env = make_env(task, **env_kwargs)
    start = time.perf_counter()
    steps = 0
    for seed in range(demos):
        steps += record_expert_episode(env, task=task, seed=seed, env_kwargs=env_kwargs,
                                       expert_config=expert_cfg).num_steps
    wall = time.perf_counter() - start
    env.close()
    return 60.0 * demos / wall, steps / wall


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--tasks", nargs="+", default=["buttons", "wipe", "cups"])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--demos", type=int, default=3)
    args = parser.parse_args()

    print(f"{'task':<9} {'setting':<34} {'steps/s':>8}  target")
    for task in args.tasks:
        env_kwargs, expert_cfg = task_env_and_expert_kwargs(task)
        settings = [
            ("cameras off", dict(render=False), 40),
            ("3 x 64x64 cameras (collision geoms)", dict(render=True, render_geoms="collision"), 15),
            ("3 x 64x64 cameras (visual meshes)", dict(render=True, render_geoms="visual"), None),
        ]
        base = None
        for name, override, target in settings:
            env = make_env(task, **{**env_kwargs, **override, "camera_height": 64, "camera_width": 64})
            rate = steps_per_second(env, args.steps, args.repeats)
            env.close()
            base = base or rate
            verdict = "" if target is None else (f">= {target}: " + ("met" if rate >= target else "NOT met"))
            print(f"{task:<9} {name:<34} {rate:8.1f}  {verdict}  ({rate / base:.2f}x of cameras off)")
        dpm, sps = demos_per_minute(task, {**env_kwargs, "render": False}, expert_cfg, args.demos)
        print(f"{task:<9} {'expert demos, cameras off':<34} {sps:8.1f}  -> {dpm:.1f} demos/min on one core")


if __name__ == "__main__":
    main()
