"""Round-trip cost of a policy call through `fmvla serve` on localhost vs the same call in process.

    python experiments/bench_policy_server.py --ckpt outputs/<run>/checkpoints/best.ckpt [--calls 50]

Both sides get the same observations (a buttons episode under zero actions, replanning every 2 steps as
evaluation does) and the same noise seeds; the calls alternate, so a loaded machine slows both alike.
Prints median and p95 per call and the network + (de)serialisation overhead.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from fmvla.policy.runtime import load_policy  # noqa: E402
from fmvla.serve.client import RemotePolicy  # noqa: E402
from fmvla.serve.server import serve  # noqa: E402
from fmvla.tasks.registry import make_env  # noqa: E402


def p95(xs: list[float]) -> float:
    return float(np.percentile(xs, 95))


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", required=True)
    p.add_argument("--calls", type=int, default=50)
    p.add_argument("--replan-every", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    holder, started = [], threading.Event()
    threading.Thread(target=serve, args=(args.ckpt,), daemon=True,
                     kwargs={"port": 0, "on_start": lambda s: (holder.append(s), started.set())}).start()
    if not started.wait(120):
        raise SystemExit("the server did not start")
    url = f"ws://127.0.0.1:{holder[0].socket.getsockname()[1]}"
    local, remote = load_policy(args.ckpt), RemotePolicy(url, seed=0)
    env = make_env(local.task, **dict(local.task_config.get("env", {}), cameras=[], render=False))
    obs = env.reset(seed=1)
    local.reset()
    times = {"in process": [], "through the server": []}
    for call in range(args.calls):
        for _ in range(args.replan_every - 1):
            obs = env.step(np.zeros(14))[0]
            local.observe(obs)
            remote.observe(obs)
        obs = env.step(np.zeros(14))[0]
        gen = torch.Generator().manual_seed(call)
        noise = torch.randn(1, local.cfg.horizon, local.model.target_dim, generator=gen)
        start = time.perf_counter()
        local.observe(obs)
        local.predict(obs["instruction"], noise=noise)
        times["in process"].append(1e3 * (time.perf_counter() - start))
        start = time.perf_counter()
        remote.act(obs)
        times["through the server"].append(1e3 * (time.perf_counter() - start))
    holder[0].shutdown()
    env.close()
    print(f"policy call round trip, {args.calls} calls, replanning every {args.replan_every} steps, one torch thread")
    print("| path | median ms | p95 ms |\n| --- | --- | --- |")
    for name, xs in times.items():
        print(f"| {name} | {statistics.median(xs):.2f} | {p95(xs):.2f} |")
    overhead = statistics.median(b - a for a, b in zip(times["in process"], times["through the server"]))
    print(f"overhead of the server (median of paired differences): {overhead:+.2f} ms per call")
    return {"times_ms": times, "overhead_ms": overhead}


if __name__ == "__main__":
    main()
