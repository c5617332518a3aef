"""How far a cups dataset's right hand strays from each cup's knob in x-y: what corrections the demos hold.

For every demo, the frames where the right hand is 9-13 cm above a cup's rim centre (the knob's height: the
expert closes at ~9.9 cm) before that cup is lifted: the front cup before the first lift; the back cup, in
back-target demos, once the front cup is back and the hand is nearer the back cup in x. Prints |x| and |y|
percentiles in cm. A policy whose hand reaches the knob's height further off than the data ever is has
never seen the way back from there.

  python experiments/cups_knob_offsets.py data/cups_dart.hdf5 data/cups_dart_reach.hdf5
"""

from __future__ import annotations

import argparse

import h5py
import numpy as np

CUP_POS = {"front": slice(0, 3), "back": slice(7, 10)}  # cups' visible_object_state: [pos, quat] per cup
KNOB_BAND_M = (0.09, 0.13)


def knob_offsets(path: str) -> dict[str, np.ndarray]:
    """x-y offsets (m) of the right hand from each cup over the frames near its knob, all demos of `path`."""
    out = {"front": [], "back": []}
    with h5py.File(path, "r") as f:
        if "data" not in f:
            raise ValueError(f"{path}: no 'data' group (not an fmvla demo file)")
        for name in f["data"]:
            demo = f["data"][name]
            hand = demo["obs/eef_pose"][:, 0:3]
            cups = demo["obs/object_state"][:]
            lifts, returns = demo["events/lift"][:], demo["events/return"][:]
            for cup, before_lift in (("front", lifts == 0), ("back", lifts == 1)):
                offset = hand - cups[:, CUP_POS[cup]]
                near = before_lift & (offset[:, 2] > KNOB_BAND_M[0]) & (offset[:, 2] < KNOB_BAND_M[1])
                if cup == "back":
                    at_back = np.abs(offset[:, 0]) < np.abs(hand[:, 0] - cups[:, CUP_POS["front"]][:, 0])
                    near &= (lifts.max() >= 2) & (returns >= 1) & at_back
                out[cup].append(offset[near, :2])
    return {cup: np.concatenate(parts) for cup, parts in out.items()}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("files", nargs="+", help="cups demo HDF5 files (generate.py task=cups)")
    args = parser.parse_args(argv)
    for path in args.files:
        for cup, offsets in knob_offsets(path).items():
            cm = np.abs(offsets) * 100
            x, y = (np.percentile(cm[:, i], [50, 90, 99]) for i in (0, 1))
            print(f"{path} {cup}: {len(cm)} frames; |x| p50/p90/p99 {x[0]:.2f}/{x[1]:.2f}/{x[2]:.2f} cm, "
                  f"|y| {y[0]:.2f}/{y[1]:.2f}/{y[2]:.2f} cm")


if __name__ == "__main__":
    main()
