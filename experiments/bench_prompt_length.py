"""Stage-2 training step time of the sim policy against the prompt's length in tokens.

    python experiments/bench_prompt_length.py [--lengths 80 61 35] [--rounds 16]

Prompts are padded to the batch's longest (fmvla.policy.model.VLAPolicy.embed_prefix), so a task's step
time follows its instruction length: buttons 28-35 byte tokens, wipe 58-61, cups 60 (80 was every task's
length when prompts were padded to max_text_tokens). The lengths are timed in turn in one process (one
torch thread, lowdim, batch 16); medians and the ratio to the first length are printed.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from fmvla.modules.pi05.config import backbone_preset
from fmvla.policy.config import PolicyConfig
from fmvla.policy.model import VLAPolicy


def batch(tokens: int, size: int) -> dict:
    """A training batch whose instruction is `tokens` byte tokens long (bos + tokens - 1 bytes)."""
    return {"state": torch.rand(size, 16) * 2 - 1, "instruction": ["x" * (tokens - 1)] * size,
            "object_state": torch.randn(size, 7), "actions": torch.randn(size, 30, 14),
            "action_pad_mask": torch.ones(size, 30, dtype=torch.bool), "state_window": torch.randn(size, 10, 16)}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--lengths", type=int, nargs="+", default=[80, 61, 35])
    ap.add_argument("--rounds", type=int, default=16)
    ap.add_argument("--batch", type=int, default=16)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = PolicyConfig.from_dict({"obs": "lowdim", "lowdim_dim": 7, "max_text_tokens": max(args.lengths),
                                  "state_bin_embedding": "fourier", "memory": {"name": "sw", "state_window": True}})
    model = VLAPolicy(cfg, backbone_preset("sim"))
    opt = torch.optim.AdamW(model.parameters(), 1e-3)
    times = {n: [] for n in args.lengths}
    for _ in range(args.rounds):
        for n in args.lengths:
            b = batch(n, args.batch)
            start = time.perf_counter()
            loss, _ = model.loss(b)
            opt.zero_grad()
            loss.backward()
            opt.step()
            times[n].append(time.perf_counter() - start)
    warm = min(2, args.rounds - 1)
    med = {n: statistics.median(t[warm:]) for n, t in times.items()}
    print("| prompt tokens | ms/step (median) | speed-up vs the first |\n| --- | --- | --- |")
    for n in args.lengths:
        print(f"| {n} | {1000 * med[n]:.0f} | {med[args.lengths[0]] / med[n]:.2f}x |")
    return med


if __name__ == "__main__":
    main()
