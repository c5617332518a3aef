"""Why a policy does not grasp: where its hand is when it closes, and whether it reacts to the object.

  rollout      roll the policy out and log, every control step, the right hand's offset from the grasp
               target (wipe: the sponge; cups: the front cup) and the gripper command: how far off the
               hand is when the gripper first closes.
  sensitivity  drive the env with the scripted expert to the start of one of its phases, move the target
               by +-2 cm in the policy's input only, and compare the sum of the next 10 predicted x / y
               actions: d(sum)/d(target) per m. The expert steps `offset / 0.05` per step, about 20 per m.
  flip         drive the env with the expert to the start of a phase and flip the sign of both hands'
               quaternions in the policy's input only (q and -q are one rotation, and the env's flip by
               themselves near w = 0): how far the next 10 predicted position goals move, cm (0 for a
               policy trained with obs.rotation=rot6d, whose input does not change).
  closes       cups only: roll a whole episode out (the evaluation's target for the seed under
               `trials={0: n, 1: n}` from seed 1000000: the parity of the seed; --targets to name them) and log
               every close of the right gripper: the hand's offset from the nearest cup's knob grasp site,
               whether the pads then hold that cup, and whether it is lifted before the gripper reopens; then
               the left hand: its closest approach to the block's grasp site once the block's cup was first
               lifted, and every close of the left gripper (offset from that site, whether the pads held it).
  tracking     cups only: whether the reach follows the cup. Per seed, the expert drives to the start of
               --phase (`start`: the policy acts from the first step), then the policy acts until the right
               gripper first closes within 8 cm (x-y) of the --cup's knob; the cup's x / y and the close's
               offset from the knob's grasp site, then per axis the slope of offset against the cup's
               position over the seeds: 0 the hand goes where the cup is, -1 it goes to one place wherever
               the cup is (the demos: 0).
  takeover     drive the env with the expert to the start of one of its phases, then let the policy act:
               per replan the hand's offset from the target, the gripper opening and how many steps ahead
               the predicted chunk first closes; splits "cannot get there" from "closes in the wrong place".

  python experiments/grasp_diagnostics.py rollout --ckpt <best.ckpt> --seeds 1000000,1000001
  python experiments/grasp_diagnostics.py sensitivity --ckpt <best.ckpt> --phase descend
  python experiments/grasp_diagnostics.py flip --ckpt <best.ckpt> --phase descend_front
  python experiments/grasp_diagnostics.py closes --ckpt <best.ckpt> --seeds 1000000,1000001 --max-episode-s 75 \
      --execute-steps 3 --temperature 0 --gripper-temperature 1 [--unstick-s 3.5]
  python experiments/grasp_diagnostics.py takeover --ckpt <best.ckpt> --phase descend --seeds 1000000,1000001
  python experiments/grasp_diagnostics.py tracking --ckpt <best.ckpt> --phase to_back --cup back --targets 1 \
      --seeds 1000001,1000003,1000005,1000009,1000011 --execute-steps 3 --temperature 0 --gripper-temperature 1
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from fmvla.data.action_repr import POS_DIMS  # noqa: E402
from fmvla.eval.runner import eval_env_kwargs, task_protocol  # noqa: E402
from fmvla.policy.runtime import load_policy  # noqa: E402
from fmvla.tasks.base import TABLE_TOP_Z  # noqa: E402
from fmvla.tasks.cups import CUP_NAMES  # noqa: E402
from fmvla.tasks.cups_expert import BLOCK_GRIP, KNOB_GRIP  # noqa: E402
from fmvla.tasks.expert_base import hand_pos  # noqa: E402
from fmvla.tasks.registry import make_env, make_expert  # noqa: E402
from fmvla.tasks.rollout import expert_rng  # noqa: E402

RIGHT_GRIPPER = 6  # action index of the right gripper command (+1 closes)
LEFT_GRIPPER = 13  # and of the left one
RIGHT_OPENING = 14  # joint_state index of the right gripper opening (1 = open)


def _target_pos(env, obs) -> np.ndarray:
    return env.sponge_pos() if env.task_name == "wipe" else np.asarray(obs["object_state"][0:3])


def _first_target(task: str) -> int:
    return 0 if task == "cups" else 1


def rollout(policy, env, seed: int, execute_steps: int) -> dict:
    obs = env.reset(seed=seed, target=_first_target(policy.task))
    policy.reset(seed)  # the flow's noise as eval.py draws it for this trial seed: the rollout replays the trial
    log, done = [], False
    while not done:
        chunk = policy.act(obs)
        for k, row in enumerate(chunk[:execute_steps]):
            action = policy.env_action(row, obs)
            offset = hand_pos(env, "right") - _target_pos(env, obs)
            log.append((env.episode_time, *offset, action[RIGHT_GRIPPER], obs["joint_state"][RIGHT_OPENING]))
            obs, _, done, _ = env.step(action)
            if done:
                break
            if k < execute_steps - 1:
                policy.observe(obs)
    log = np.array(log)
    closes = np.flatnonzero(log[:, 4] > 0)
    first = None if not len(closes) else {"t": float(log[closes[0], 0]), "offset_cm": (100 * log[closes[0], 1:4]).tolist()}
    return {"seed": seed, "outcome": env.outcome, "detail": env.failure_detail(), "first_close": first, "log": log}


def closes(policy, env, seed: int, target: int, execute_steps: int) -> list[str]:
    """Every close of either gripper in one cups episode: where it happened and what it led to."""
    obs = env.reset(seed=seed, target=target)
    policy.reset(seed)  # eval.py's noise for this trial seed
    grips, closed, done = [], False, False  # grips: [t, cup, offset cm, held, lifts at the close, lifted]
    nearest = [(np.inf, None, None)] * 2  # per cup: (distance, t, offset) of the hand's closest approach
    left_grips, left_closed = [], False  # left_grips: [t, offset cm from the block's grasp site, held]
    nearest_block = (np.inf, None, None)  # the left hand's closest approach once the block's cup was lifted
    while not done:
        chunk = policy.act(obs)
        for k, row in enumerate(chunk[:execute_steps]):
            action = policy.env_action(row, obs)
            sites = [env.cup_pos(i) + (0.0, 0.0, KNOB_GRIP) for i in range(2)]
            offsets = [hand_pos(env, "right") - site for site in sites]
            nearest = [min(n, (float(np.linalg.norm(o)), env.episode_time, 100 * o), key=lambda v: v[0])
                       for n, o in zip(nearest, offsets)]
            block = env.block_pos()
            to_block = hand_pos(env, "left") - np.array([block[0], block[1], TABLE_TOP_Z + BLOCK_GRIP])
            if env.cup_lifts[target]:
                nearest_block = min(nearest_block, (float(np.linalg.norm(to_block)), env.episode_time, 100 * to_block),
                                    key=lambda v: v[0])
            if action[RIGHT_GRIPPER] > 0 and not closed:
                cup = int(np.argmin([np.hypot(*o[:2]) for o in offsets]))
                grips.append([env.episode_time, cup, 100 * offsets[cup], False, env.cup_lifts[cup], False])
            if closed and action[RIGHT_GRIPPER] <= 0:  # reopens: did that close lift its cup?
                grips[-1][5] = env.cup_lifts[grips[-1][1]] > grips[-1][4]
            if action[LEFT_GRIPPER] > 0 and not left_closed:
                left_grips.append([env.episode_time, 100 * to_block, False])
            closed, left_closed = action[RIGHT_GRIPPER] > 0, action[LEFT_GRIPPER] > 0
            obs, _, done, _ = env.step(action)
            if grips and closed:
                grips[-1][3] |= env.holds(0, env._cup_geoms[grips[-1][1]])
            if left_grips and left_closed:
                left_grips[-1][2] |= env.holds(1, env._block_geoms)
            if done:
                break
            if k < execute_steps - 1:
                policy.observe(obs)
    if grips and closed:  # still closed at the end
        grips[-1][5] = env.cup_lifts[grips[-1][1]] > grips[-1][4]
    lines = [f"seed {seed} target {target}: {env.outcome} ({env.failure_detail()}), {len(grips)} closes, "
             f"lifts {env.cup_lifts}"]
    for cup, (_, t, offset) in enumerate(nearest):
        lines.append(f"  closest to the {CUP_NAMES[cup]} knob at {t:5.1f} s: offset cm ({offset[0]:+5.1f}, "
                     f"{offset[1]:+5.1f}, {offset[2]:+5.1f})")
    for t, cup, offset, held, _, lifted in grips:
        lines.append(f"  {t:5.1f} s {CUP_NAMES[cup]:5s} offset cm ({offset[0]:+5.1f}, {offset[1]:+5.1f}, "
                     f"{offset[2]:+5.1f}) held {'yes' if held else 'no '} lifted {'yes' if lifted else 'no'}")
    _, t, offset = nearest_block
    lines.append("  left hand: the block's cup never lifted" if t is None else
                 f"  left hand closest to the block at {t:5.1f} s: offset cm ({offset[0]:+5.1f}, {offset[1]:+5.1f}, "
                 f"{offset[2]:+5.1f}), {len(left_grips)} closes")
    for t, offset, held in left_grips:
        lines.append(f"  {t:5.1f} s left  offset cm ({offset[0]:+5.1f}, {offset[1]:+5.1f}, {offset[2]:+5.1f}) "
                     f"held {'yes' if held else 'no'}")
    return lines


def _probe(policy, env, seed: int, phase: str):
    """Drive to `phase`, then (obs, predict): predict(changed_obs) observes a changed copy of that step on
    the same history and predicts with the same noise, so two calls differ only by the change."""
    obs = _drive_expert_to(policy, env, seed, phase)
    noise = torch.randn(1, policy.cfg.horizon, policy.model.target_dim, generator=torch.Generator().manual_seed(0))
    history = (list(policy._states), list(policy._frames))

    def predict(changed: dict) -> np.ndarray:
        policy._states, policy._frames = list(history[0]), list(history[1])
        policy.observe(changed)
        return policy.predict(str(obs["instruction"]), noise=noise)

    return obs, predict


def sensitivity(policy, env, seed: int, phase: str, shift: float = 0.02) -> list[float]:
    obs, predict = _probe(policy, env, seed, phase)
    gains = []
    for axis in (0, 1):
        sums = []
        for d in (-shift, shift):
            moved = dict(obs, object_state=np.array(obs["object_state"], copy=True))
            moved["object_state"][axis] += d  # the target's x / y (every task's object state starts with it)
            sums.append(predict(moved)[:10, axis].sum())
        gains.append(float((sums[1] - sums[0]) / (2 * shift)))
    return gains


def flip(policy, env, seed: int, phase: str) -> float:
    obs, predict = _probe(policy, env, seed, phase)
    chunks = []
    for sign in (1.0, -1.0):
        pose = np.array(obs["eef_pose"], copy=True)
        pose[3:7] *= sign  # the right hand's quaternion (eef_pose: [pos, quat xyzw] per hand)
        pose[10:14] *= sign
        chunks.append(predict(dict(obs, eef_pose=pose))[:10])
    moved = [np.linalg.norm(chunks[1][:, s] - chunks[0][:, s], axis=1).max() for s in POS_DIMS]
    return 100 * float(max(moved))


def _drive_expert_to(policy, env, seed: int, phase: str, target: int | None = None):
    obs = env.reset(seed=seed, target=_first_target(policy.task) if target is None else target)
    expert = make_expert(policy.task, env, expert_rng(seed))
    policy.reset(seed)
    while expert.phase_name != phase:
        if env.timestep > env.horizon:
            raise SystemExit(f"seed {seed}: the expert never reached phase {phase!r}")
        policy.observe(obs)
        obs, *_ = env.step(expert.act())
    return obs


def tracking(policy, env, seed: int, target: int, phase: str, cup: int, execute_steps: int,
             max_s: float = 20.0) -> tuple[np.ndarray, np.ndarray | None]:
    """The cup's position at the policy's first close near its knob, and the close's offset from the knob's grasp
    site (m; None: no close within `max_s` of the takeover)."""
    obs = _drive_expert_to(policy, env, seed, phase, target)
    start, done = env.episode_time, False
    while not done and env.episode_time < start + max_s:
        chunk = policy.act(obs)
        for k, row in enumerate(chunk[:execute_steps]):
            action = policy.env_action(row, obs)
            offset = hand_pos(env, "right") - (env.cup_pos(cup) + (0.0, 0.0, KNOB_GRIP))
            if action[RIGHT_GRIPPER] > 0 and np.hypot(*offset[:2]) < 0.08:
                return env.cup_pos(cup).copy(), offset
            obs, _, done, _ = env.step(action)
            if done:
                break
            if k < execute_steps - 1:
                policy.observe(obs)
    return env.cup_pos(cup).copy(), None


def tracking_slopes(cup_positions, offsets) -> list[float]:
    """Per axis (x, y), the least-squares slope of the close's offset against the cup's position."""
    cups, off = np.asarray(cup_positions), np.asarray(offsets)
    return [float(np.polyfit(cups[:, a], off[:, a], 1)[0]) for a in (0, 1)]


def takeover(policy, env, seed: int, phase: str, execute_steps: int, max_steps: int = 200) -> list[str]:
    obs = _drive_expert_to(policy, env, seed, phase)
    lines = [f"seed {seed}: policy takes over at {env.episode_time:.2f} s ({phase})"]
    done, steps = False, 0
    while not done and steps < max_steps:
        chunk = policy.act(obs)
        closes = np.flatnonzero(chunk[:, RIGHT_GRIPPER] > 0)
        offset = 100 * (hand_pos(env, "right") - _target_pos(env, obs))
        lines.append(f"  t+{steps:3d}: offset cm {np.round(offset, 1)}, opening {obs['joint_state'][RIGHT_OPENING]:.2f}, "
                     f"chunk closes {'never' if not len(closes) else f'in {closes[0]} steps'}")
        for k, row in enumerate(chunk[:execute_steps]):
            obs, _, done, _ = env.step(policy.env_action(row, obs))
            steps += 1
            if done:
                break
            if k < execute_steps - 1:
                policy.observe(obs)
    lines.append(f"  end: {env.outcome} ({env.failure_detail()}) at {env.episode_time:.2f} s")
    return lines


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=["rollout", "sensitivity", "flip", "takeover", "closes", "tracking"])
    ap.add_argument("--ckpt", required=True, help="a Stage-2 checkpoint of wipe or cups")
    ap.add_argument("--seeds", default="1000000,1000001,1000002,1000003,1000004")
    ap.add_argument("--execute-steps", type=int, default=10)
    ap.add_argument("--max-episode-s", type=float, default=15.0)
    ap.add_argument("--phase", default="descend", help="the expert phase to probe at or take over from")
    ap.add_argument("--temporal-ensemble", type=float, default=None,
                    help="execute each step's mean over the chunks predicted for it (fmvla.policy.ensemble)")
    ap.add_argument("--temperature", type=float, default=1.0,
                    help="scale of the flow's starting noise (eval.py's sample_temperature; 0: deterministic)")
    ap.add_argument("--targets", default=None, help="closes, tracking: one target per seed, or one for all "
                    "(default: the seed's parity)")
    ap.add_argument("--cup", choices=list(CUP_NAMES), default="front", help="tracking: the cup whose knob to reach")
    ap.add_argument("--gripper-temperature", type=float, default=None,
                    help="the gripper dimension's own noise scale (eval.py's gripper_temperature)")
    ap.add_argument("--unstick-s", type=float, default=None,
                    help="re-plans sample at temperature 1 once both hands held still this long (eval.py's unstick_s)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    policy = load_policy(args.ckpt, temporal_ensemble=args.temporal_ensemble, sample_temperature=args.temperature,
                         gripper_temperature=args.gripper_temperature, unstick_s=args.unstick_s)
    if policy.task not in ("wipe", "cups"):
        raise SystemExit(f"{args.ckpt}: task {policy.task!r}; these diagnostics are for the grasping tasks")
    # the env the policy was trained and is evaluated on (cups: the uncovered block in its observation)
    env = make_env(policy.task, **eval_env_kwargs(policy, task_protocol(policy)[0], 0, args.max_episode_s))
    seeds = [int(s) for s in args.seeds.split(",")]
    if args.mode == "rollout":
        for seed in seeds:
            r = rollout(policy, env, seed, args.execute_steps)
            dist = np.hypot(r["log"][:, 1], r["log"][:, 2])
            print(f"seed {seed}: {r['outcome']} ({r['detail']}); closest x-y approach {100 * dist.min():.1f} cm; "
                  f"first close {r['first_close']}")
    elif args.mode in ("closes", "tracking"):
        if policy.task != "cups":
            raise SystemExit(f"{args.ckpt}: {args.mode} is for cups, this checkpoint is {policy.task!r}")
        targets = [int(t) for t in args.targets.split(",")] if args.targets else [(s - 1000000) % 2 for s in seeds]
        targets = targets * len(seeds) if len(targets) == 1 else targets
        if len(targets) != len(seeds):
            raise SystemExit(f"--targets: {len(targets)} targets for {len(seeds)} seeds")
        if args.mode == "closes":
            for seed, target in zip(seeds, targets):
                print("\n".join(closes(policy, env, seed, target, args.execute_steps)), flush=True)
            return
        cup, found = CUP_NAMES.index(args.cup), []
        for seed, target in zip(seeds, targets):
            position, offset = tracking(policy, env, seed, target, args.phase, cup, args.execute_steps)
            where = "no close" if offset is None else f"close offset cm ({100 * offset[0]:+5.1f}, {100 * offset[1]:+5.1f})"
            print(f"seed {seed} target {target}: {args.cup} cup at cm ({100 * position[0]:+5.1f}, "
                  f"{100 * position[1]:+5.1f}), {where}", flush=True)
            if offset is not None:
                found.append((position, offset))
        if len(found) < 3:
            raise SystemExit(f"{len(found)} closes near the {args.cup} knob: too few for a slope")
        sx, sy = tracking_slopes(*zip(*found))
        print(f"{len(found)} closes; slope of the offset against the cup's position: x {sx:+.2f}, y {sy:+.2f} "
              "(0: the reach follows the cup, -1: it ignores it)")
    elif args.mode == "takeover":
        for seed in seeds:
            print("\n".join(takeover(policy, env, seed, args.phase, args.execute_steps)))
    elif args.mode == "flip":
        if policy.action_repr == "delta":
            raise SystemExit("flip compares position goals: a chunk_relative / chunk_absolute checkpoint")
        moved = [flip(policy, env, seed, args.phase) for seed in seeds]
        for seed, cm in zip(seeds, moved):
            print(f"seed {seed}: the next 10 goals move up to {cm:.2f} cm when the hand quaternions flip sign")
        print(f"median {np.median(moved):.2f} cm")
    else:
        gains = []
        for seed in seeds:
            g = sensitivity(policy, env, seed, args.phase)
            gains += g
            print(f"seed {seed}: d(sum of 10 actions)/d(target) x {g[0]:.1f}, y {g[1]:.1f} per m")
        print(f"median {np.median(gains):.1f} per m (the expert: ~20)")


if __name__ == "__main__":
    main()
