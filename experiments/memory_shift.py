"""Does a Stage-2 policy's memory leave the demonstrations' distribution in closed loop? The memory tokens it
reads at each re-plan of real rollouts against those of held-out demonstration windows, both measured as the
distance to the nearest training-demo window's tokens.

A memory whose input follows the policy's own motion (a joint-state history) can drift away from every
demonstration once the rollout differs from the demos; one that stays quiet off contact (a wrench history)
need not. The distances are Euclidean in the projected memory tokens (the expert's input, so each direction
weighs as much as the projector passes it on); the training windows are read as the held-out ones and the
rollouts are, without training's pre-pad draws. `ratio` is a rollout's median nearest distance over the held-out
windows' median (1: as close to the training demos as an unseen demo); it is also given over the first and the
last third of a rollout's re-plans (a drift after a stall shows in the last third only).

  python experiments/memory_shift.py --run outputs/<stage-2 run> [--ckpt best|last|PATH] [--trials 3]
      [--items 512] [--seed-start SEED]
Rollouts use the run's evaluation settings (fmvla.eval.after_training.evaluation_settings: execute_steps,
temperatures, unstick_s ...) and targets, `--trials` each, from the protocol's first seed.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from memory_reliance import add_run_arguments, stage2_run  # noqa: E402  (the two tools read a run alike)

from fmvla.data.vla_dataset import VLAWindowDataset, vla_collate  # noqa: E402
from fmvla.eval.after_training import evaluation_settings  # noqa: E402
from fmvla.eval.runner import (  # noqa: E402
    DEMO_SEED_LIMIT,
    _check_targets,
    _facts,
    _init_eval_worker,
    _run_eval_trial,
    _validate,
    check_seeds_disjoint,
    eval_env_kwargs,
    normalize_trials,
    plan_trials,
)
from fmvla.training import build  # noqa: E402

POLICY_SETTINGS = ("temporal_ensemble", "hold_latch_mm", "sample_temperature", "gripper_temperature",
                   "gripper_hold_s", "unstick_s")  # what _init_eval_worker reads besides execute_steps


@torch.no_grad()
def demo_tokens(model, dataset, items: int) -> np.ndarray:
    """Projected memory tokens (flattened) of `items` windows spread evenly over `dataset`."""
    index = np.linspace(0, len(dataset) - 1, min(items, len(dataset))).round().astype(int)
    return np.stack([model.memory(vla_collate([dataset[int(i)]])).flatten().numpy() for i in index])


def nearest_distance(points: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Each point's Euclidean distance to its nearest reference point."""
    p, r = points.astype(np.float64), reference.astype(np.float64)
    d2 = (p ** 2).sum(1)[:, None] - 2 * p @ r.T + (r ** 2).sum(1)[None]
    return np.sqrt(np.maximum(d2, 0).min(1))


@torch.no_grad()
def measure(cfg, ckpt: Path, trials: int, items: int, seed_start: int | None = None,
            max_episode_s: float | None = None) -> dict:
    """A Stage-2 run's config (its data and evaluation) and checkpoint -> the held-out windows' median nearest
    distance and one record per rollout (its outcome, `replans`, per-re-plan `distances`, `ratio`, `beyond_p95`)."""
    ckpt = Path(ckpt)
    settings = evaluation_settings(cfg)
    facts = _facts(ckpt)
    targets = sorted(normalize_trials(settings["trials"] or facts["protocol"]["trials"]))
    plan = {t: int(trials) for t in targets}
    start = int(seed_start if seed_start is not None else facts["protocol"].get("seed_start", DEMO_SEED_LIMIT))
    _validate(settings["execute_steps"], facts["horizon"], 1, 0)
    _check_targets(facts["task"], facts["env_kwargs"], plan)
    jobs = plan_trials(plan, start, 0)
    check_seeds_disjoint([j["seed"] for j in jobs], facts["data_files"])  # a demo's layout would bias the distances
    env_kwargs = eval_env_kwargs(facts.pop("policy"), facts["env_kwargs"], 0,
                                 max_episode_s if max_episode_s is not None else settings["max_episode_s"])
    worker = {k: settings[k] for k in POLICY_SETTINGS}
    worker.update(execute_steps=settings["execute_steps"], horizon=facts["horizon"], compile=False, policy_server=None)
    state = _init_eval_worker(str(ckpt), "cpu", facts["task"], env_kwargs, worker)
    model = state["policy"].model
    if model.memory is None:
        raise ValueError(f"memory_shift: {ckpt} has no long memory (memory.encoder) to measure")

    datamodule = build(cfg.data)
    datamodule.setup("fit")
    train_windows = VLAWindowDataset(datamodule.paths, "train", datamodule.window, datamodule.normalizers,
                                     train=False, seed=datamodule.seed)  # no pre-pad: read as the rollouts are
    train = demo_tokens(model, train_windows, items)
    valid = demo_tokens(model, datamodule.valid_set, items)
    held_out = nearest_distance(valid, train)
    held_out_median = float(np.median(held_out))
    if held_out_median <= 0:
        raise ValueError(f"memory_shift: {ckpt}'s memory tokens are the same for every window (a zero projector?): "
                         "there is no distribution to leave")

    readings: list[np.ndarray] = []  # the memory tokens the expert read, once per re-plan (its context tokens)
    hook = model.memory.register_forward_hook(lambda _module, _args, out: readings.append(out.flatten().numpy()))
    records = []
    try:
        for job in jobs:
            readings.clear()
            record = _run_eval_trial(state, job)
            if not readings:
                raise ValueError(f"memory_shift: trial seed {job['seed']} ended before its first re-plan "
                                 f"({record['reason']})")
            d = nearest_distance(np.stack(readings), train)
            third = max(1, len(d) // 3)
            record.update(replans=len(d), distances=d.tolist(), ratio=float(np.median(d)) / held_out_median,
                          ratio_first_third=float(np.median(d[:third])) / held_out_median,
                          ratio_last_third=float(np.median(d[-third:])) / held_out_median,
                          beyond_p95=float((d > np.quantile(held_out, 0.95)).mean()))
            records.append(record)
    finally:
        hook.remove()
    return {"held_out_median_nn": held_out_median, "train_windows": len(train), "held_out_windows": len(valid),
            "records": records}


def summarise(result: dict) -> str:
    lines = [f"held-out demo windows: median nearest distance {result['held_out_median_nn']:.3f} "
             f"({result['held_out_windows']} windows against {result['train_windows']} training windows)",
             "| trial seed | target | outcome | re-plans | median nearest / held-out | first third | last third "
             "| share beyond held-out p95 |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in result["records"]:
        outcome = "success" if r["success"] else f"{r['reason']} ({r['detail']})" if r.get("detail") else r["reason"]
        lines.append(f"| {r['seed']} | {r['target']} | {outcome} | {r['replans']} | {r['ratio']:.2f} "
                     f"| {r['ratio_first_third']:.2f} | {r['ratio_last_third']:.2f} | {r['beyond_p95']:.2f} |")
    ratios = [r["ratio"] for r in result["records"]]
    lines.append(f"median over rollouts: ratio {np.median(ratios):.2f}, share beyond p95 "
                 f"{np.median([r['beyond_p95'] for r in result['records']]):.2f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_run_arguments(ap)
    ap.add_argument("--trials", type=int, default=3, help="rollouts per target")
    ap.add_argument("--items", type=int, default=512, help="demo windows per split, spread evenly")
    ap.add_argument("--seed-start", type=int, default=None, help="first trial seed (default: the protocol's)")
    args = ap.parse_args(argv)
    cfg, ckpt = stage2_run(args, "memory_shift")
    torch.set_num_threads(1)
    try:
        result = measure(cfg, ckpt, args.trials, args.items, args.seed_start)
    except ValueError as e:
        raise SystemExit(f"{e}") from None
    print(f"{ckpt}: {args.trials} rollouts per target")
    print(summarise(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
