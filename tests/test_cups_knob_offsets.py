"""experiments/cups_knob_offsets.py picks the frames at each cup's knob height, before that cup's lift."""

from __future__ import annotations

import sys

import h5py
import numpy as np
import pytest

from fmvla.paths import REPO_ROOT

sys.path.insert(0, str(REPO_ROOT / "experiments"))

import cups_knob_offsets  # noqa: E402

FRONT, BACK = np.array([0.0, 0.05, 0.8]), np.array([0.12, -0.02, 0.8])


def _demo(group, hand, lifts, returns):
    n = len(hand)
    eef = np.zeros((n, 14), np.float32)
    eef[:, 0:3] = hand
    cups = np.zeros((n, 21), np.float32)
    cups[:, 0:3], cups[:, 7:10] = FRONT, BACK
    group["obs/eef_pose"], group["obs/object_state"] = eef, cups
    group["events/lift"], group["events/return"] = np.asarray(lifts, np.int32), np.asarray(returns, np.int32)


def test_offsets_come_from_the_knob_band_before_each_lift(tmp_path):
    path = tmp_path / "cups.hdf5"
    up = np.array([0.0, 0.0, 0.10])
    with h5py.File(path, "w") as f:
        # back-target demo: above the front knob 1 cm off in y, then lifted (not counted), the front cup back,
        # over the back knob 2 cm off in x, then the back cup lifted (not counted)
        hand = [FRONT + up + (0, 0.01, 0), FRONT + up + (0, 0.03, 0), FRONT + up + (0, 0.05, 0),
                FRONT + up + (0, 0, 0.06), BACK + up + (0.02, 0, 0), BACK + up + (0.04, 0, 0)]
        _demo(f.create_group("data/demo_0"), hand, [0, 0, 1, 1, 1, 2], [0, 0, 0, 1, 1, 1])
        # front-target demo: never lifts the back cup, so none of its frames count for it
        _demo(f.create_group("data/demo_1"), [FRONT + up + (-0.02, 0, 0), BACK + up], [0, 1], [0, 0])
    offsets = cups_knob_offsets.knob_offsets(str(path))
    np.testing.assert_allclose(offsets["front"], [[0, 0.01], [0, 0.03], [-0.02, 0]], atol=1e-6)
    np.testing.assert_allclose(offsets["back"], [[0.02, 0]], atol=1e-6)


def test_a_file_without_demos_is_named(tmp_path):
    path = tmp_path / "empty.hdf5"
    h5py.File(path, "w").close()
    with pytest.raises(ValueError, match="empty.hdf5"):
        cups_knob_offsets.knob_offsets(str(path))
