"""Absolute goals to move, relative goals to hold: two trained policies of one task, one rollout.

On the wipe oracle a chunk_absolute policy reaches and grasps but never holds still at the end, and a
chunk_relative one holds still but loses the reach (experiments/README.md, session 23). This rollout
tests the split before a model is built for it: both policies observe every step; at each re-plan both
predict, and the relative chunk is executed when its hands move less than `--hold-mm` over the chunk,
else the absolute chunk. Trials are the evaluation's (same seeds, targets interleaved), one process.

  python experiments/hybrid_goals.py --absolute <abs best.ckpt> --relative <rel best.ckpt> \
      --trials 36 --out outputs/s23/hybrid/trials.jsonl
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from fmvla.data.action_repr import chunk_motion  # noqa: E402
from fmvla.eval.runner import append_jsonl, eval_env_kwargs, normalize_trials, plan_trials, task_protocol  # noqa: E402
from fmvla.policy.runtime import load_policy  # noqa: E402
from fmvla.tasks.registry import make_env  # noqa: E402


def episode(absolute, relative, env, job: dict, execute_steps: int, hold_m: float) -> dict:
    obs = env.reset(seed=job["seed"], target=job["target"])
    for p in (absolute, relative):
        p.reset()
    torch.manual_seed(job["seed"])
    done, replans, held = False, 0, 0
    while not done:
        for p in (absolute, relative):
            p.observe(obs)
        rel = relative.predict(str(obs["instruction"]))
        abs_ = absolute.predict(str(obs["instruction"]))
        hold = chunk_motion(rel) < hold_m
        policy, chunk = (relative, rel) if hold else (absolute, abs_)
        replans, held = replans + 1, held + hold
        for k in range(execute_steps):
            obs, _, done, _ = env.step(policy.env_action(chunk[k], obs))
            if done:
                break
            if k < execute_steps - 1:
                for p in (absolute, relative):
                    p.observe(obs)
    success, reason = env.outcome if env.outcome else (False, "not finished")
    return {**{k: job[k] for k in ("index", "seed", "target")}, "success": bool(success), "reason": reason,
            "detail": None if success else env.failure_detail(),
            "events": {k: int(v) for k, v in env.task_event_counts().items()},
            "duration_s": float(env.episode_time), "held_fraction": held / max(replans, 1)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--absolute", required=True, help="a chunk_absolute Stage-2 checkpoint")
    ap.add_argument("--relative", required=True, help="a chunk_relative checkpoint of the same task")
    ap.add_argument("--trials", type=int, default=36, help="split evenly over the task's targets")
    ap.add_argument("--execute-steps", type=int, default=3)
    ap.add_argument("--hold-mm", type=float, default=5.0)
    ap.add_argument("--max-episode-s", type=float, default=None)
    ap.add_argument("--out", required=True, help="trials.jsonl, appended as trials finish (a rerun skips them)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    absolute, relative = load_policy(args.absolute), load_policy(args.relative)
    for p, want in ((absolute, "chunk_absolute"), (relative, "chunk_relative")):
        if p.action_repr != want:
            raise SystemExit(f"expected a {want} checkpoint, got {p.action_repr}")
    if absolute.task != relative.task:
        raise SystemExit(f"the checkpoints are of two tasks: {absolute.task}, {relative.task}")
    env_kwargs, protocol = task_protocol(absolute)
    env = make_env(absolute.task, **eval_env_kwargs(absolute, env_kwargs, 0, args.max_episode_s))
    targets = sorted(normalize_trials(protocol["trials"]))
    per = {t: args.trials // len(targets) for t in targets}
    jobs = plan_trials(per, int(protocol.get("seed_start", 1_000_000)), 0)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    done = {json.loads(line)["index"] for line in out.read_text().splitlines()} if out.exists() else set()
    for job in jobs:
        if job["index"] in done:
            continue
        start = time.monotonic()
        record = episode(absolute, relative, env, job, args.execute_steps, args.hold_mm / 1000.0)
        record["wall_s"] = time.monotonic() - start
        append_jsonl(out, record)
        print(json.dumps(record), flush=True)


if __name__ == "__main__":
    main()
