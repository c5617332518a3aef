"""How much of each low-dim input's normalised range the episode layouts span: what a reach has to read.

The obs=lowdim normaliser maps each feature's 1st-99th percentile over every training frame to [-1, 1].
Where the objects are carried far (the cups 20-30 cm aside), a feature's range is set by the carry, and
the layouts' spread at the first frame, the thing a reach must follow, can be a small part of it. For
each position feature this prints the fitted range, the standard deviation of its first-frame values
across demos in cm and in normalised units (std / half-range: 1 spans the range, 0 is constant).

  python experiments/feature_spread.py data/cups_knob6_reach.hdf5 --rotation rot6d --hand-relative [--near-mm 30]
"""

from __future__ import annotations

import argparse

import h5py
import numpy as np

from fmvla.data.vla_dataset import LOWDIM_KEYS, OBJECT_BLOCK, WindowConfig, fit_vla_normalizers, lowdim_observation

AXES = "xyz"


def feature_names(num_objects: int, cfg: WindowConfig) -> list[str]:
    """Names of lowdim_observation's values in order: objects' and hands' poses, then the offsets."""
    rot = [f"r{i}" for i in range(6 if cfg.lowdim_rotation == "rot6d" else 4)]
    names = [f"object{o}.{a}" for o in range(num_objects) for a in [*AXES, *rot]]
    names += [f"{hand}_hand.{a}" for hand in ("right", "left") for a in [*AXES, *rot]]
    pairs = [(o, hand) for o in range(num_objects) for hand in ("right", "left")]
    if cfg.lowdim_hand_relative:
        names += [f"object{o}-{hand}.{a}" for o, hand in pairs for a in AXES]
    if cfg.lowdim_near_mm is not None:
        names += [f"near(object{o}-{hand}).{a}" for o, hand in pairs for a in AXES]
    return names


def first_frames(path: str, cfg: WindowConfig) -> tuple[np.ndarray, int]:
    """(demos, D) lowdim observation at each demo's first step (unnormalised), and the number of objects."""
    rows, num_objects = [], 0
    with h5py.File(path, "r") as f:
        if "data" not in f:
            raise ValueError(f"{path}: no 'data' group (not an fmvla demo file)")
        for name in sorted(f["data"]):
            obs = {k: f["data"][name][f"obs/{k}"][:1].reshape(1, -1) for k in LOWDIM_KEYS}
            num_objects = obs["object_state"].shape[1] // OBJECT_BLOCK
            rows.append(lowdim_observation(obs, cfg.lowdim_hand_relative, cfg.lowdim_rotation, cfg.lowdim_near_mm)[0])
    if not rows:
        raise ValueError(f"{path}: no demos in its 'data' group")
    return np.stack(rows), num_objects


def spread_table(path: str, cfg: WindowConfig) -> list[tuple[str, float, float, float, float]]:
    """(feature, q01, q99, layout std in metres, layout std / half-range) for every position feature. The range is
    the one Stage 2 fits (its training split); the layouts are every demo's first step."""
    first, num_objects = first_frames(path, cfg)
    norm = fit_vla_normalizers([path], cfg)["object_state"]
    names = feature_names(num_objects, cfg)
    if len(names) != first.shape[1]:
        raise ValueError(f"{path}: {first.shape[1]} lowdim values do not match the layout's {len(names)} names")
    q01, q99 = np.asarray(norm.q01), np.asarray(norm.q99)
    half = np.maximum(q99 - q01, norm.MIN_RANGE) / 2
    std = first.std(axis=0)
    return [(n, q01[i], q99[i], std[i], std[i] / half[i]) for i, n in enumerate(names) if n[-1] in AXES]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("file", help="a demo HDF5 file (generate.py)")
    parser.add_argument("--rotation", default="quat", choices=["quat", "rot6d"])
    parser.add_argument("--hand-relative", action="store_true")
    parser.add_argument("--near-mm", type=float, default=None)
    args = parser.parse_args(argv)
    cfg = WindowConfig(fields=(), obs="lowdim", lowdim_rotation=args.rotation, lowdim_hand_relative=args.hand_relative,
                       lowdim_near_mm=args.near_mm)
    print(f"{args.file}: position features, first-frame spread over demos against the normalised range")
    print(f"{'feature':28s} {'q01':>8s} {'q99':>8s} {'layout std':>16s} {'std / half-range':>17s}   (m, cm; near(...): unitless)")
    for name, lo, hi, std, rel in spread_table(args.file, cfg):
        unit = 1.0 if name.startswith("near(") else 100.0  # the near-field values are unitless
        print(f"{name:28s} {lo:+8.3f} {hi:+8.3f} {std * unit:16.2f} {rel:17.3f}")


if __name__ == "__main__":
    main()
