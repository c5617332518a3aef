"""Does a Stage-2 policy's memory leave the demonstrations' distribution in closed loop? The memory tokens it
reads at each re-plan of real rollouts against those of held-out demonstration windows, both measured as the
distance to the nearest training-demo window's tokens.

A memory whose input follows the policy's own motion (a joint-state history) can drift away from every
demonstration once the rollout differs from the demos; one that stays quiet off contact (a wrench history)
need not. The distances are Euclidean in the projected memory tokens (what the action expert reads, so the
directions it ignores weigh nothing); `ratio` is a rollout's median nearest distance over the held-out
windows' median (1: as in distribution as an unseen demo).

  python experiments/memory_shift.py --run outputs/<stage-2 run> [--ckpt best|last|PATH] [--trials 3]
      [--items 512] [--seed-start SEED]
Rollouts use the run's evaluation settings (execute_steps, temperatures, unstick_s) and its protocol's seeds.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from fmvla.data.vla_dataset import vla_collate  # noqa: E402
from fmvla.eval.runner import (  # noqa: E402
    DEMO_SEED_LIMIT,
    _init_eval_worker,
    _run_eval_trial,
    eval_env_kwargs,
    plan_trials,
    task_protocol,
)
from fmvla.policy.runtime import load_policy  # noqa: E402
from fmvla.training import build  # noqa: E402


@torch.no_grad()
def demo_tokens(model, dataset, items: int) -> np.ndarray:
    """Projected memory tokens (flattened) of `items` windows spread evenly over `dataset`."""
    index = np.linspace(0, len(dataset) - 1, min(items, len(dataset))).round().astype(int)
    return np.stack([model.memory(vla_collate([dataset[int(i)]])).flatten().numpy() for i in index])


@torch.no_grad()
def rollout_tokens(ckpt: Path, eval_cfg: dict, trials: int, seed_start: int | None,
                   max_episode_s: float | None = None) -> list[dict]:
    """Run `trials` rollouts per target with the run's evaluation settings; each record gains `tokens`
    (re-plans, flattened projected memory tokens)."""
    policy = load_policy(ckpt, "cpu")
    env_kwargs, protocol = task_protocol(policy)
    targets = sorted(int(t) for t in protocol["trials"])
    start = int(seed_start if seed_start is not None else protocol.get("seed_start", DEMO_SEED_LIMIT))
    settings = {k: eval_cfg.get(k) for k in ("temporal_ensemble", "hold_latch_mm", "gripper_temperature",
                                             "gripper_hold_s", "unstick_s")}
    settings.update(execute_steps=int(eval_cfg["execute_steps"]), horizon=int(policy.cfg.horizon),
                    sample_temperature=float(eval_cfg.get("sample_temperature", 1.0)), compile=False,
                    policy_server=None)
    kwargs = eval_env_kwargs(policy, env_kwargs, 0, max_episode_s or eval_cfg.get("max_episode_s"))
    state = _init_eval_worker(str(ckpt), "cpu", policy.task, kwargs, settings)
    live = state["policy"]
    tokens: list[np.ndarray] = []
    build_batch = live._batch

    def recording_batch(instruction: str) -> dict:  # the batch each re-plan reads, and its memory tokens
        batch = build_batch(instruction)
        tokens.append(live.model.memory(batch).flatten().numpy())
        return batch

    live._batch = recording_batch
    records = []
    for job in plan_trials({t: trials for t in targets}, start, 0):
        tokens.clear()
        record = _run_eval_trial(state, job)
        records.append({**record, "tokens": np.stack(tokens)})
    return records


def nearest(points: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Each point's Euclidean distance to its nearest reference point."""
    p, r = points.astype(np.float64), reference.astype(np.float64)
    d2 = (p ** 2).sum(1)[:, None] - 2 * p @ r.T + (r ** 2).sum(1)[None]
    return np.sqrt(np.maximum(d2, 0).min(1))


def measure(cfg, ckpt: Path, trials: int, items: int, seed_start: int | None = None,
            max_episode_s: float | None = None) -> dict:
    """A Stage-2 run's config (its data and evaluation) and checkpoint -> the held-out windows' median nearest
    distance and one record per rollout (its outcome, re-plans, `ratio`, `beyond_p95`)."""
    datamodule = build(cfg.data)
    datamodule.setup("fit")
    model = load_policy(ckpt).model.eval()
    if model.memory is None:
        raise ValueError(f"memory_shift: {ckpt} has no long memory (memory.encoder) to measure")
    train = demo_tokens(model, datamodule.train_set, items)
    valid = demo_tokens(model, datamodule.valid_set, items)
    held_out = nearest(valid, train)
    records = rollout_tokens(ckpt, OmegaConf.to_container(cfg.evaluation, resolve=True), trials, seed_start,
                             max_episode_s)
    base = float(np.median(held_out))
    for r in records:
        d = nearest(r.pop("tokens"), train)
        r.update(median_nn=float(np.median(d)), ratio=float(np.median(d)) / base,
                 beyond_p95=float((d > np.quantile(held_out, 0.95)).mean()), replans=len(d))
    return {"held_out_median_nn": base, "train_windows": len(train), "held_out_windows": len(valid),
            "records": records}


def summarise(result: dict) -> str:
    lines = [f"held-out demo windows: median nearest distance {result['held_out_median_nn']:.3f} "
             f"({result['held_out_windows']} windows against {result['train_windows']} training windows)",
             "| trial seed | target | outcome | re-plans | median nearest / held-out | share beyond held-out p95 |",
             "| --- | --- | --- | --- | --- | --- |"]
    for r in result["records"]:
        outcome = "success" if r["success"] else f"{r['reason']} ({r['detail']})" if r.get("detail") else r["reason"]
        lines.append(f"| {r['seed']} | {r['target']} | {outcome} | {r['replans']} | {r['ratio']:.2f} "
                     f"| {r['beyond_p95']:.2f} |")
    ratios = [r["ratio"] for r in result["records"]]
    lines.append(f"median over rollouts: ratio {np.median(ratios):.2f}, share beyond p95 "
                 f"{np.median([r['beyond_p95'] for r in result['records']]):.2f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="a Stage-2 run folder (its .hydra/config.yaml builds the data)")
    ap.add_argument("--ckpt", default="best", help="best | last | a checkpoint path")
    ap.add_argument("--trials", type=int, default=3, help="rollouts per target")
    ap.add_argument("--items", type=int, default=512, help="demo windows per split, spread evenly")
    ap.add_argument("--seed-start", type=int, default=None, help="first trial seed (default: the protocol's)")
    args = ap.parse_args(argv)
    run = Path(args.run)
    if not (run / ".hydra" / "config.yaml").is_file():
        raise SystemExit(f"memory_shift: {run / '.hydra' / 'config.yaml'} not found (--run must be a train.py run)")
    ckpt = Path(args.ckpt) if args.ckpt not in ("best", "last") else run / "checkpoints" / f"{args.ckpt}.ckpt"
    torch.set_num_threads(1)
    try:
        result = measure(OmegaConf.load(run / ".hydra" / "config.yaml"), ckpt, args.trials, args.items, args.seed_start)
    except ValueError as e:
        raise SystemExit(f"{e}") from None
    print(f"{ckpt}: {args.trials} rollouts per target")
    print(summarise(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
