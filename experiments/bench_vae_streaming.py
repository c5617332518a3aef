"""Force-VAE encoding cost per policy call: full re-encode of the history vs the streaming encoder.

Paper-size Force-VAE (default ForceVAEConfig, random weights, eval mode). For each history length the full
re-encode encodes the whole history; the streaming encoder, pre-filled with the history, appends the frames
of one policy call (default 2 control steps at 20 Hz = 0.1 s = 3 frames at 30 Hz). Medians over repeats.

    python experiments/bench_vae_streaming.py [--threads 1] [--repeats 20] [--repeats-long 3] [--quick]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from dataclasses import dataclass

import torch

from fmvla.modules.force_vae import ForceVAE, ForceVAEConfig
from fmvla.modules.force_vae_streaming import StreamingForceEncoder

FRAME_RATE = 30
HISTORIES = [("1 s", 30), ("10 s", 300), ("1 min", 1800), ("10 min", 18000)]
LONG_FRAMES = 5000  # full re-encodes above this many frames use --repeats-long (they take ~1 s each)


@dataclass
class Row:
    label: str
    frames: int
    full_ms: float
    stream_ms: float

    @property
    def ratio(self) -> float:
        return self.full_ms / self.stream_ms


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm-up: first-call allocations are not what a robot pays every step
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


@torch.no_grad()
def measure(vae: ForceVAE, histories, frames_per_call: int, repeats: int, repeats_long: int) -> list[Row]:
    """One Row per (label, frames) history: median ms of a full re-encode and of one streaming call."""
    vae.eval()
    rows = []
    gen = torch.Generator().manual_seed(0)
    for label, frames in histories:
        history = torch.randn(1, frames, vae.cfg.in_dim, generator=gen)
        full_ms = _median_ms(lambda h=history: vae.encode(h), repeats_long if frames > LONG_FRAMES else repeats)
        stream = StreamingForceEncoder(vae)
        stream.append(history[0])
        chunk = torch.randn(frames_per_call, vae.cfg.in_dim, generator=gen)
        stream_ms = _median_ms(lambda s=stream, c=chunk: s.update(c), repeats)
        rows.append(Row(label, frames, full_ms, stream_ms))
    return rows


def format_table(rows: list[Row]) -> str:
    lines = ["| history | frames | full ms (median) | streaming ms (median) | full / stream |",
             "| --- | --- | --- | --- | --- |"]
    lines += [f"| {r.label} | {r.frames} | {r.full_ms:.2f} | {r.stream_ms:.2f} | {r.ratio:.1f}x |" for r in rows]
    return "\n".join(lines)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    p.add_argument("--repeats", type=int, default=20, help="timed calls per measurement")
    p.add_argument("--repeats-long", type=int, default=3, help=f"timed full re-encodes above {LONG_FRAMES} frames")
    p.add_argument("--control-hz", type=float, default=20.0)
    p.add_argument("--steps-per-call", type=int, default=2, help="control steps between policy calls")
    p.add_argument("--quick", action="store_true", help="only the 1 s and 10 s histories, 3 repeats")
    return p.parse_args(argv)


def main(argv=None) -> list[Row]:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    frames_per_call = max(1, round(args.steps_per_call / args.control_hz * FRAME_RATE))
    histories = HISTORIES[:2] if args.quick else HISTORIES
    repeats = min(args.repeats, 3) if args.quick else args.repeats
    # 10-min histories need a position scale beyond the default 3000 frames (100 s): widen it for the bench
    vae = ForceVAE(ForceVAEConfig(max_frames=20000)).eval()
    print(f"machine: {platform.platform()} ({platform.processor() or platform.machine()}), "
          f"python {platform.python_version()}, torch {torch.__version__}, threads {torch.get_num_threads()}")
    print(f"Force-VAE {sum(p.numel() for p in vae.parameters()) / 1e6:.1f} M params; {frames_per_call} frames "
          f"per policy call ({args.steps_per_call} steps at {args.control_hz:g} Hz); repeats {repeats}, "
          f"long full re-encodes {args.repeats_long}")
    rows = measure(vae, histories, frames_per_call, repeats, args.repeats_long)
    print(format_table(rows))
    return rows


if __name__ == "__main__":
    main()
