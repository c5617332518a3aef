"""What subnormal floats cost a CPU training step, and what flushing them to zero gives back.

    python experiments/bench_flush_denormal.py multirun/s7/fm_qformer3k [more run folders] [--repeats 5]

For each run folder (any Stage-1 or Stage-2 job with .hydra/config.yaml and checkpoints/last.ckpt) it
rebuilds the model and data from the job's config, takes one training batch, and times forward + backward
with the freshly initialised weights and with the checkpoint's trained weights, each with
torch.set_flush_denormal off and on. Prints medians and the ratios; `flush_denormal` (conf/train.yaml,
default true) is what training and evaluation use.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf


def load_job(run: Path):
    from fmvla.training import build

    cfg = OmegaConf.load(run / ".hydra" / "config.yaml")
    cfg.pop("hydra", None)
    cfg.paths.output_dir = str(run / "bench_flush_denormal")  # nothing is written there
    cfg.data.num_workers = 0
    datamodule = build(cfg.data)
    datamodule.setup("fit")
    run_config = OmegaConf.to_container(cfg, resolve=True)

    def model():
        return build(cfg.model, _partial_=True, _convert_="all")(run_config=run_config, **datamodule.model_kwargs())

    fresh, trained = model(), model()
    ckpt = run / "checkpoints" / "last.ckpt"
    trained.load_state_dict(torch.load(ckpt, map_location="cpu", weights_only=False)["state_dict"])
    batch = next(iter(datamodule.train_dataloader()))
    return fresh, trained, batch


def step_seconds(module, batch) -> float:
    module.train()
    module.zero_grad(set_to_none=True)
    start = time.perf_counter()
    out = module.training_step(batch, 0)
    (out["loss"] if isinstance(out, dict) else out).backward()
    return time.perf_counter() - start


def median_ms(module, batch, repeats: int) -> float:
    step_seconds(module, batch)  # warm-up: allocator, first-call dispatch
    return 1000 * statistics.median(step_seconds(module, batch) for _ in range(repeats))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", type=Path, nargs="+")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    print("| run | weights | ms/step, subnormals kept | ms/step, flushed | kept / flushed |")
    print("| --- | --- | --- | --- | --- |")
    for run in args.runs:
        fresh, trained, batch = load_job(run)
        for label, module in (("init", fresh), ("trained (last.ckpt)", trained)):
            times = {}
            for flush in (False, True):
                torch.set_flush_denormal(flush)
                times[flush] = median_ms(module, batch, args.repeats)
            print(f"| {run.name} | {label} | {times[False]:.1f} | {times[True]:.1f} | "
                  f"{times[False] / times[True]:.2f}x |", flush=True)
    torch.set_flush_denormal(True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
