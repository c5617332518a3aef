"""Stage-2 training throughput of the sim policy per prefix layout, on each task's real instruction.

    python experiments/bench_prefix.py [--rounds 12] [--batch 16] [--tasks buttons wipe cups]

Layouts (the prefix is object state + prompt + robot state; the suffix, 30 actions and the state-window
token, is the same in all):
  bytes+bins       the sim preset: byte tokenizer, one token per discretised state dim (16)
  words+bins       backbone.tokenizer=words
  words+continuous backbone.tokenizer=words model.policy.state_tokens=continuous (one state token)
Each task's longest instruction (buttons N=3, wipe N=2, cups); lowdim obs with the task's object-state
width; one torch thread; the layouts take turns in every round (a shared machine's load hits all);
medians after 2 warm-up rounds, and samples/s and the speed-up against bytes+bins are printed.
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


def policy(layout: str, lowdim: int) -> VLAPolicy:
    tokenizer, state_tokens = LAYOUTS[layout]
    tok = WordTokenizer() if tokenizer == "words" else ByteTokenizer()
    backbone = backbone_preset("sim")
    backbone.lm.vocab_size = tok.vocab_size
    cfg = PolicyConfig.from_dict({"obs": "lowdim", "lowdim_dim": lowdim, "state_tokens": state_tokens,
                                  "state_bin_embedding": "fourier", "memory": {"name": "sw", "state_window": True}})
    return VLAPolicy(cfg, backbone, tokenizer=tok)


def batch(task: str, size: int) -> dict:
    return {"state": torch.rand(size, 16) * 2 - 1, "instruction": [instruction(task)] * size,
            "object_state": torch.randn(size, OBJECT_STATE[task]), "actions": torch.randn(size, 30, 14),
            "action_pad_mask": torch.ones(size, 30, dtype=torch.bool), "state_window": torch.randn(size, 10, 16)}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=12)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--tasks", nargs="+", default=list(OBJECT_STATE), choices=list(OBJECT_STATE))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    runs = {}
    for task in args.tasks:
        for layout in LAYOUTS:
            model = policy(layout, OBJECT_STATE[task])
            b = batch(task, args.batch)
            with torch.no_grad():
                prefix = model.embed_prefix(b, train=False)[1].shape[1]
            runs[task, layout] = (model, torch.optim.AdamW(model.parameters(), 1e-3), b, prefix, [])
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
    print("| task | layout | prefix tokens | ms/step (median) | samples/s | speed-up vs bytes+bins |")
    print("| --- | --- | --- | --- | --- | --- |")
    for (task, layout), seconds in med.items():
        print(f"| {task} | {layout} | {runs[task, layout][3]} | {1000 * seconds:.0f} | {args.batch / seconds:.1f} | "
              f"{med[task, 'bytes+bins'] / seconds:.2f}x |")
    return med


if __name__ == "__main__":
    main()
