"""Does a trained Stage-2 policy use its memory? Its flow loss on held-out windows with the window's own
memory against the memory of another window of the same task whose event count so far differs.

A policy that reads the count from its memory tokens predicts the actions after an event (press again or
go home) better with its own memory, so swapping in a wrong-count memory raises its loss there; a policy
that ignores the memory scores the same either way. Same flow time and noise for both (per item and
repeat), windows spread evenly over the validation demos, grouped by the events so far.

  python experiments/memory_reliance.py --run outputs/<stage-2 run> [--ckpt best|last|PATH] [--items 256]
      [--split valid|train] [--swap memory|state_window] [--partner other_count|same_count]
--swap state_window swaps FM-VLA's short state-window token instead (the recent motion, not the count).
--partner same_count swaps in the memory of a window of another demo with the same count: a policy that reads
only the count from its memory scores the same; one that reads its demo's own trajectory from it does not.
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
from fmvla.policy.runtime import load_policy  # noqa: E402
from fmvla.tasks.registry import MEMORY_EVENT  # noqa: E402
from fmvla.training import build  # noqa: E402


def item_count(item: dict) -> int:
    """The window's count so far of its task's memory event (buttons clicks, wipe rounds, cups lifts)."""
    event = MEMORY_EVENT.get(item["task"])
    count = item["events_so_far"].get(event)
    if count is None or int(count) < 0:
        raise ValueError(f"memory_reliance: the {item['task']} windows carry no count of {event!r} "
                         f"(events_so_far has {sorted(item['events_so_far'])})")
    return int(count)


SWAPS = ("memory", "state_window")  # what is swapped: the long memory's features, or the short state-window token's taps
PARTNERS = ("other_count", "same_count")  # whose memory is swapped in: another count's, or another demo's at this count


@torch.no_grad()
def reliance(model, dataset, items: int, repeats: int, seed: int, swap: str = "memory",
             partner: str = "other_count") -> list[dict]:
    if swap not in SWAPS:
        raise ValueError(f"memory_reliance: swap={swap!r}, expected one of {SWAPS}")
    if partner not in PARTNERS:
        raise ValueError(f"memory_reliance: partner={partner!r}, expected one of {PARTNERS}")
    if (model.memory if swap == "memory" else model.state_window_proj) is None:
        raise ValueError(f"memory_reliance: the policy has no {swap} input to swap (memory.encoder / memory.state_window)")
    rng = np.random.default_rng(seed)
    index = np.linspace(0, len(dataset) - 1, min(items, len(dataset))).round().astype(int)
    chosen = [dataset[int(i)] for i in index]
    batches = [vla_collate([item]) for item in chosen]
    counts = np.array([item_count(item) for item in chosen])
    demos = np.array([f"{item['path']}:{item['demo']}" for item in chosen])
    if swap == "memory":
        key, values = "memory_latent", [model.memory.features(b) for b in batches]
    else:
        key, values = "state_window", [b["state_window"] for b in batches]
    rows = []
    for j, batch in enumerate(batches):
        if partner == "other_count":
            others = np.flatnonzero(counts != counts[j])
        else:
            others = np.flatnonzero((counts == counts[j]) & (demos != demos[j]))
        if not len(others):
            continue
        k = int(rng.choice(others))
        other = values[k]
        losses = {"own": 0.0, "swapped": 0.0}
        for r in range(repeats):
            for name, value in (("own", values[j]), ("swapped", other)):
                gen = torch.Generator().manual_seed(seed * 100003 + j * 101 + r)  # paired: same t and noise
                loss, _ = model.loss(dict(batch, **{key: value}), generator=gen)
                losses[name] += float(loss) / repeats
        rows.append({"window": int(index[j]), "count": int(counts[j]), "demo": str(demos[j]),
                     "partner_count": int(counts[k]), "partner_demo": str(demos[k]), **losses})
    return rows


def measure(data_cfg, ckpt, items: int = 256, repeats: int = 4, seed: int = 0, split: str = "valid",
            swap: str = "memory", partner: str = "other_count") -> list[dict]:
    """The Stage-2 data config (cfg.data of the run) and a checkpoint -> one row per window of `split`
    (valid: held-out demos; train: the demos it was trained on, as training reads them, pre-pad included:
    reliance there far above the held-out one is a policy that tells its training demos apart by memory)."""
    if split not in ("valid", "train"):
        raise ValueError(f"memory_reliance: split={split!r}, expected 'valid' or 'train'")
    datamodule = build(data_cfg)
    datamodule.setup("fit")
    model = load_policy(ckpt).model.eval()
    dataset = datamodule.valid_set if split == "valid" else datamodule.train_set
    return reliance(model, dataset, items, repeats, seed, swap, partner)


def summarise(rows: list[dict], partner: str = "other_count") -> str:
    """Per group: mean losses, their ratio, and the paired difference's mean +- its standard error (the
    windows differ far more between each other than the two memories do, so only the pairing resolves it)."""
    whose = "another count's" if partner == "other_count" else "another demo's, same count,"
    lines = [f"| events so far | windows | loss, own memory | loss, {whose} memory | ratio "
             "| difference (+- s.e.) |", "| --- | --- | --- | --- | --- | --- |"]
    groups = [("0", [r for r in rows if r["count"] == 0]), (">= 1", [r for r in rows if r["count"] >= 1]),
              ("all", rows)]
    for name, group in groups:
        if not group:
            continue
        own = float(np.mean([r["own"] for r in group]))
        swapped = float(np.mean([r["swapped"] for r in group]))
        diff = np.array([r["swapped"] - r["own"] for r in group])
        se = float(diff.std(ddof=1) / np.sqrt(len(diff))) if len(diff) > 1 else float("nan")
        lines.append(f"| {name} | {len(group)} | {own:.4f} | {swapped:.4f} | {swapped / max(own, 1e-12):.3f} "
                     f"| {diff.mean():+.4f} +- {se:.4f} |")
    return "\n".join(lines)


def add_run_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--run", required=True, help="a Stage-2 run folder (its .hydra/config.yaml builds the data)")
    ap.add_argument("--ckpt", default="best", help="best | last | a checkpoint path")


def stage2_run(args, tool: str):
    """--run and --ckpt -> (the run's config, the checkpoint's path); a folder that is no train.py run exits."""
    run = Path(args.run)
    config = run / ".hydra" / "config.yaml"
    if not config.is_file():
        raise SystemExit(f"{tool}: {config} not found (--run must be a train.py run folder)")
    ckpt = Path(args.ckpt) if args.ckpt not in ("best", "last") else run / "checkpoints" / f"{args.ckpt}.ckpt"
    return OmegaConf.load(config), ckpt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_run_arguments(ap)
    ap.add_argument("--items", type=int, default=256, help="windows, spread evenly over the split")
    ap.add_argument("--split", default="valid", choices=("valid", "train"), help="held-out or training demos")
    ap.add_argument("--swap", default="memory", choices=SWAPS,
                    help="swap the long memory (default) or the short state-window token's taps")
    ap.add_argument("--partner", default="other_count", choices=PARTNERS,
                    help="swap in another count's memory (default) or another demo's at the same count")
    ap.add_argument("--repeats", type=int, default=4, help="flow times and noises per window")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    cfg, ckpt = stage2_run(args, "memory_reliance")
    torch.set_num_threads(1)
    try:
        rows = measure(cfg.data, ckpt, args.items, args.repeats, args.seed, args.split, args.swap,
                       args.partner)
    except ValueError as e:  # a checkpoint without the input to swap, windows without event counts
        raise SystemExit(f"{e} ({ckpt})") from None
    print(f"{ckpt}: {len(rows)} {args.split} windows, {args.repeats} flow draws each, {args.swap} swapped "
          f"({args.partner})")
    print(summarise(rows, args.partner))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
