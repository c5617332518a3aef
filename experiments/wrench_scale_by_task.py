"""How much does one pooled quantile normaliser squash each task's wrench signal?

Stage 1 fits one q01/q99 per channel over every task file it trains on (the paper's task-agnostic
Force-VAE). When one task's forces span a much wider range than another's, the narrow task's signal
lands in a small part of [-1, 1]. For each task this prints the q01/q99 of its own training split and
of the pooled split, and the per-channel standard deviation of its normalised frames under both: the
last column is how many times smaller the pooled normalisation makes that task's signal.

  python experiments/wrench_scale_by_task.py data/buttons.hdf5 data/wipe.hdf5 data/cups.hdf5
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from fmvla.data.history_dataset import fit_normalizer, load_histories  # noqa: E402

CHANNELS = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")


def scale_report(paths: list[str]) -> dict:
    by_task: dict[str, list] = {}
    for path in paths:
        for h in load_histories([path]):
            by_task.setdefault(h.task, []).append(h)
    pooled = fit_normalizer([h for hs in by_task.values() for h in hs])
    report = {"pooled": {"q01": pooled.q01.tolist(), "q99": pooled.q99.tolist()}, "tasks": {}}
    for task, histories in sorted(by_task.items()):
        own = fit_normalizer(histories)
        frames = np.concatenate([h.frames for h in histories])
        std_own, std_pooled = own.normalize(frames).std(0), pooled.normalize(frames).std(0)
        report["tasks"][task] = {"q01": own.q01.tolist(), "q99": own.q99.tolist(), "std_own": std_own.tolist(),
                                 "std_pooled": std_pooled.tolist(), "shrink": (std_own / std_pooled).tolist()}
    return report


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="+", help="task HDF5 files (their mask/train splits are used)")
    ap.add_argument("--out", help="also write the figures as JSON here")
    args = ap.parse_args(argv)
    report = scale_report(args.files)
    print(f"pooled q01 {np.round(report['pooled']['q01'], 1)}  q99 {np.round(report['pooled']['q99'], 1)}")
    print("| task | channel | own q01..q99 | std, own stats | std, pooled stats | shrink |")
    print("| --- | --- | --- | --- | --- | --- |")
    for task, r in report["tasks"].items():
        for c, name in enumerate(CHANNELS):
            print(f"| {task} | {name} | {r['q01'][c]:.1f}..{r['q99'][c]:.1f} | {r['std_own'][c]:.2f} | "
                  f"{r['std_pooled'][c]:.2f} | {r['shrink'][c]:.1f}x |")
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
