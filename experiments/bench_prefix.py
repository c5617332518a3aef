"""Stage-2 training throughput of the sim policy per prefix layout, action horizon and batch size, on each
task's real instruction.

    python experiments/bench_prefix.py [--rounds 12] [--batches 16] [--horizons 30] [--layouts ...]
                                       [--tasks buttons wipe cups]

Layouts (the prefix is object state + prompt + robot state; the suffix is H action tokens and the
state-window token):
  bytes+bins       the sim preset: byte tokenizer, one token per discretised state dim (16)
  words+bins       backbone.tokenizer=words
  words+continuous backbone.tokenizer=words model.policy.state_tokens=continuous (one state token)
Each task's longest instruction (buttons N=3, wipe N=2, cups); lowdim obs with the task's object-state
width; one torch thread; the layouts take turns in every round (a shared machine's load hits all);
medians after 2 warm-up rounds. Every combination of layout x horizon x batch is timed in each round;
samples/s and the speed-up in samples/s against each task's first combination are printed.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from fmvla.modules.pi05.config import backbone_preset
from fmvla.modules.pi05.tokenizer import ByteTokenizer, WordTokenizer
from fmvla.policy.config import PolicyConfig
from fmvla.policy.model import VLAPolicy

LAYOUTS = {"bytes+bins": ("bytes", "embedding"), "words+bins": ("words", "embedding"),
           "words+continuous": ("words", "continuous")}
OBJECT_STATE = {"buttons": 7, "wipe": 14, "cups": 21}


def instruction(task: str) -> str:
    from fmvla.tasks.buttons import button_instruction
    from fmvla.tasks.cups import INSTRUCTION
    from fmvla.tasks.wipe import wipe_instruction

    return {"buttons": button_instruction(3), "wipe": wipe_instruction(2), "cups": INSTRUCTION}[task]


def policy(layout: str, lowdim: int, horizon: int) -> VLAPolicy:
    tokenizer, state_tokens = LAYOUTS[layout]
    tok = WordTokenizer() if tokenizer == "words" else ByteTokenizer()
    backbone = backbone_preset("sim")
    backbone.lm.vocab_size = tok.vocab_size
    cfg = PolicyConfig.from_dict({"obs": "lowdim", "lowdim_dim": lowdim, "state_tokens": state_tokens,
                                  "state_bin_embedding": "fourier", "horizon": horizon,
                                  "memory": {"name": "sw", "state_window": True}})
    return VLAPolicy(cfg, backbone, tokenizer=tok)


def batch(task: str, size: int, horizon: int) -> dict:
    return {"state": torch.rand(size, 16) * 2 - 1, "instruction": [instruction(task)] * size,
            "object_state": torch.randn(size, OBJECT_STATE[task]), "actions": torch.randn(size, horizon, 14),
            "action_pad_mask": torch.ones(size, horizon, dtype=torch.bool), "state_window": torch.randn(size, 10, 16)}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=12)
    ap.add_argument("--batches", nargs="+", type=int, default=[16])
    ap.add_argument("--horizons", nargs="+", type=int, default=[30])
    ap.add_argument("--layouts", nargs="+", default=list(LAYOUTS), choices=list(LAYOUTS))
    ap.add_argument("--tasks", nargs="+", default=list(OBJECT_STATE), choices=list(OBJECT_STATE))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    runs = {}
    for task in args.tasks:
        for layout in args.layouts:
            for horizon in args.horizons:
                model = policy(layout, OBJECT_STATE[task], horizon)
                with torch.no_grad():
                    prefix = model.embed_prefix(batch(task, 1, horizon), train=False)[1].shape[1]
                for size in args.batches:
                    runs[task, layout, horizon, size] = (model, torch.optim.AdamW(model.parameters(), 1e-3),
                                                         batch(task, size, horizon), prefix, [])
    for _ in range(args.rounds):
        for model, opt, b, _, times in runs.values():
            start = time.perf_counter()
            loss, _ = model.loss(b)
            opt.zero_grad()
            loss.backward()
            opt.step()
            times.append(time.perf_counter() - start)
    warm = min(2, args.rounds - 1)
    med = {key: statistics.median(run[4][warm:]) for key, run in runs.items()}
    print("| task | layout | horizon | batch | prefix tokens | ms/step (median) | samples/s | speed-up |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    first = {}
    for (task, layout, horizon, size), seconds in med.items():
        rate = size / seconds
        first.setdefault(task, rate)
        print(f"| {task} | {layout} | {horizon} | {size} | {runs[task, layout, horizon, size][3]} | "
              f"{1000 * seconds:.0f} | {rate:.1f} | {rate / first[task]:.2f}x |")
    return med


if __name__ == "__main__":
    main()
