"""The GPU check: one script, a few minutes on one GPU, one table to paste into experiments/README.md.

    python experiments/gpu_check.py                      # on a GPU machine (CUDA torch in .venv)
    python experiments/gpu_check.py --tiny --device cpu  # the same code at sim size (what the test runs)

1. Stage-2 training at pi05 size (random weights, bf16 weights and AdamW states, obs rgb 3 x 224 px): samples/s
   and peak GPU memory of `none` and `fm_vae` at the paper's batch (32), with and without gradient
   checkpointing (backbone.gradient_checkpointing). A batch that does not fit is reported as OOM, not a crash.
2. Table 3: inference latency of pi0.5, FM-VLA, pi-MEM K = 5 and 16 (experiments/bench_policy.py --part latency)
   and FM-VLA's overhead by part (--part breakdown), mean +- std / median.
Everything prints as it finishes, so a run cut short still says what it measured.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_policy as bench  # noqa: E402


def train_throughput(memory: str, batch: int, checkpointing: bool, preset: str, device: torch.device,
                     steps: int, quick: bool) -> dict:
    """samples/s and peak memory of `steps` AdamW steps (after one warm-up step), or {"oom": True}."""
    sizes = bench.Sizes.quick() if quick else bench.Sizes()
    cfg = bench.policy_config(memory, "rgb", sizes)
    backbone = bench.backbone_preset(preset)
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    model = opt = data = None
    try:
        model = bench.build_base(cfg, backbone, device, dtype) if memory == "none" else None
        if model is None:
            base = bench.build_base(bench.policy_config("none", "rgb", sizes), backbone, device, dtype)
            model = bench.build_shared(base, cfg, backbone, sizes.vae_net if quick else {}, device, dtype)
        model.train()
        model.joint.gradient_checkpointing = checkpointing
        params = [p for p in model.parameters() if p.requires_grad]
        opt = torch.optim.AdamW(params, lr=5e-5, betas=(0.9, 0.95), weight_decay=1e-10)
        data = bench.make_batch(batch, cfg, backbone, sizes.history_frames, device, dtype)
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)

        def step():
            opt.zero_grad(set_to_none=True)
            loss, _ = model.loss(data)
            loss.backward()
            opt.step()

        step()  # warm-up: allocations and kernel selection
        times = [bench.timed_ms(step, device) for _ in range(steps)]
        peak = torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else float("nan")
        return {"samples_per_s": batch / (statistics.median(times) / 1e3), "peak_gib": peak, "oom": False}
    except torch.cuda.OutOfMemoryError:
        return {"oom": True}
    finally:
        model = opt = data = None  # free the GPU memory before the next setting  # noqa: F841
        if device.type == "cuda":
            torch.cuda.empty_cache()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cuda", choices=("cuda", "cpu"))
    p.add_argument("--tiny", action="store_true", help="sim sizes, batch 2, 2 steps: the CPU test of this script")
    p.add_argument("--batch", type=int, default=32, help="the paper's Stage-2 batch")
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--skip-latency", action="store_true")
    args = p.parse_args(argv)
    if args.device == "cuda" and not torch.cuda.is_available():
        print("gpu_check: no CUDA device (install the CUDA build of torch); --device cpu --tiny runs the CPU check")
        return 2
    device = torch.device(args.device)
    preset, batch, steps = ("sim", 2, 2) if args.tiny else ("pi05", args.batch, args.steps)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    start = time.monotonic()
    print(f"gpu_check on {name}, torch {torch.__version__}, preset {preset}, batch {batch}")
    print("| training | gradient checkpointing | samples/s | peak memory |\n| --- | --- | --- | --- |", flush=True)
    for memory in ("none", "fm_vae"):
        for checkpointing in (False, True):
            r = train_throughput(memory, batch, checkpointing, preset, device, steps, args.tiny)
            memory_cell = f"{r['peak_gib']:.1f} GiB" if device.type == "cuda" and not r["oom"] else "-"
            cells = ("OOM", "-") if r["oom"] else (f"{r['samples_per_s']:.1f}", memory_cell)
            print(f"| {memory} | {'on' if checkpointing else 'off'} | {cells[0]} | {cells[1]} |", flush=True)
    if not args.skip_latency:
        common = ["--presets", preset, "--device", args.device] + (["--quick"] if args.tiny else [])
        bench.main(["--part", "latency", *common])
        bench.main(["--part", "breakdown", *common])
    print(f"gpu_check: {time.monotonic() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
