"""How far off the knob a cups grasp may close and still finish the episode, per knob length.

The scripted expert runs whole episodes with its right-hand grasp pose moved by (dx, dy) from each cup's
knob centre (`expert.grasp_offset`; the hover above the cup stays centred, so the hand arrives off-centre
as a policy's does);
everything else is the task's default config. A row per knob length and offset: episodes that succeed,
and the failure reasons of the others.

  python experiments/cups_knob_tolerance.py --knob-lengths 0.024,0.06 --dy-cm 0,1,1.5,2,2.5,3 --seeds 0,1,2
"""

from __future__ import annotations

import argparse
import collections
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from fmvla.config import task_env_and_expert_kwargs  # noqa: E402
from fmvla.tasks.registry import make_env, make_expert  # noqa: E402
from fmvla.tasks.rollout import expert_rng  # noqa: E402


def episode(env, expert_config: dict, seed: int, target: int, offset: np.ndarray) -> str:
    env.reset(seed=seed, target=target)
    expert = make_expert("cups", env, expert_rng(seed), {**expert_config, "grasp_offset": offset.tolist()})
    done = False
    while not done:
        _, _, done, _ = env.step(expert.act())
    success, reason = env.outcome or (False, "timeout")
    return "success" if success else str(reason)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--knob-lengths", default="0.024,0.06", help="m along y, comma-separated")
    ap.add_argument("--dy-cm", default="0,1,1.5,2,2.5,3")
    ap.add_argument("--dx-cm", default="0")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--targets", default="0,1")
    args = ap.parse_args(argv)
    env_kwargs, expert_config = task_env_and_expert_kwargs("cups")
    env_kwargs.update(cameras=[], render=False)
    floats = lambda s: [float(v) for v in s.split(",")]  # noqa: E731
    seeds, targets = [int(v) for v in args.seeds.split(",")], [int(v) for v in args.targets.split(",")]
    print("| knob length cm | dx cm | dy cm | success | failures |\n| --- | --- | --- | --- | --- |")
    for length in floats(args.knob_lengths):
        env = make_env("cups", **{**env_kwargs, "knob_length": length})
        for dx in floats(args.dx_cm):
            for dy in floats(args.dy_cm):
                offset = np.array([dx, dy, 0.0]) / 100
                outcomes = collections.Counter(episode(env, expert_config, s, t, offset) for s in seeds for t in targets)
                fails = ", ".join(f"{k} {v}" for k, v in sorted(outcomes.items()) if k != "success") or "-"
                print(f"| {100 * length:.1f} | {dx:g} | {dy:g} | {outcomes['success']}/{sum(outcomes.values())} "
                      f"| {fails} |", flush=True)
        env.close()


if __name__ == "__main__":
    main()
