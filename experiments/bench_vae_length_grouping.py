"""Stage-1 training step time with and without length-grouped batches (data.length_grouping).

The CPU Force-VAE preset (conf/experiment/vae_stage1_cpu.yaml) on a real dataset: the same model, data and
optimiser; blocks of steps alternate between the ordinary loader and the length-grouped one, so both see the
same machine load. Prints the median step time of each, their ratio, and the share of padded frames.

    python experiments/bench_vae_length_grouping.py --files data/buttons.hdf5 [--pool 8] [--blocks 6] [--steps 10]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch
from hydra.utils import instantiate

from fmvla.config import compose_train_config


def _batches(datamodule, pool: int):
    datamodule.length_grouping = pool
    while True:
        yield from datamodule.train_dataloader()


def _step_ms(module, optimizer, batch) -> float:
    t0 = time.perf_counter()
    loss = module.training_step(batch, 0)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return 1000 * (time.perf_counter() - t0)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--files", nargs="+", required=True, help="HDF5 datasets (python generate.py task=...)")
    p.add_argument("--pool", type=int, default=8, help="batches per length-sorted pool")
    p.add_argument("--blocks", type=int, default=6, help="alternating blocks per loader")
    p.add_argument("--steps", type=int, default=10, help="timed steps per block")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    files = "[" + ",".join(str(Path(f).resolve()) for f in args.files) + "]"
    with tempfile.TemporaryDirectory() as tmp:
        cfg = compose_train_config(["+experiment=vae_stage1_cpu", f"data.files={files}", "data.num_workers=0"], tmp)
    dm = instantiate(cfg.data, _convert_="all")
    dm.setup("fit")
    module = instantiate(cfg.model, _convert_="all", pipeline=dm.pipeline())
    module.log = lambda *a, **k: None  # no trainer attached: logging is not what is timed
    optimizer = torch.optim.AdamW(module.parameters(), lr=1e-4)
    loaders = {"ungrouped": _batches(dm, 0), f"grouped (pool {args.pool})": _batches(dm, args.pool)}
    times = {k: [] for k in loaders}
    padded = {k: [0, 0] for k in loaders}
    for it in loaders.values():  # warm-up step each
        _step_ms(module, optimizer, next(it))
    for _ in range(args.blocks):
        for name, it in loaders.items():
            for _ in range(args.steps):
                frames, mask = next(it)
                padded[name][0] += int((~mask).sum())
                padded[name][1] += mask.numel()
                times[name].append(_step_ms(module, optimizer, (frames, mask)))
    base = statistics.median(times["ungrouped"])
    print(f"batch {dm.batch_size}, {args.blocks} x {args.steps} steps per loader, {args.threads} thread(s)")
    for name in loaders:
        med = statistics.median(times[name])
        print(f"{name:>20}: median step {med:7.1f} ms | padded frames {100 * padded[name][0] / padded[name][1]:5.1f}%"
              f" | speed-up x{base / med:.2f}")


if __name__ == "__main__":
    main()
