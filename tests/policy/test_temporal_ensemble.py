"""Temporal ensembling of overlapping chunks: each step executes the weighted mean of every prediction made
for it so far, with ACT's weights (the oldest heaviest for m > 0)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fmvla.policy.ensemble import TemporalEnsemble, check_decay


def _chunk(H, seed):
    return np.random.default_rng(seed).normal(size=(H, 3))


def test_each_row_is_the_weighted_mean_of_the_predictions_for_its_step():
    m, H = 0.1, 6
    ens = TemporalEnsemble(m)
    first, second, third = _chunk(H, 0), _chunk(H, 1), _chunk(H, 2)
    np.testing.assert_array_equal(ens.add(0, first), first)  # nothing older: the chunk itself
    out = ens.add(2, second)
    w_old, w_new = 1.0, math.exp(-m * 2)
    for k in range(H):
        if k < H - 2:  # step 2 + k was also predicted by the first chunk, as its row 2 + k
            expected = (w_old * first[2 + k] + w_new * second[k]) / (w_old + w_new)
        else:
            expected = second[k]
        np.testing.assert_allclose(out[k], expected, rtol=1e-12)
    out = ens.add(5, third)  # steps 5..10: the first chunk covers step 5 only, the second 5..7
    w = np.exp(-m * np.array([0.0, 2.0, 5.0]))  # ages from the oldest voter (step 0)
    np.testing.assert_allclose(out[0], (w[0] * first[5] + w[1] * second[3] + w[2] * third[0]) / w.sum(), rtol=1e-12)
    w = np.exp(-m * np.array([0.0, 3.0]))  # step 6: the first chunk has ended, the second is now the oldest
    np.testing.assert_allclose(out[1], (w[0] * second[4] + w[1] * third[1]) / w.sum(), rtol=1e-12)
    np.testing.assert_array_equal(out[3:], third[3:])


def test_the_decay_sets_which_predictions_dominate_and_reset_forgets_the_episode():
    H = 4
    old, new = np.zeros((H, 1)), np.ones((H, 1))
    means = {}
    for m in (5.0, 0.0, -5.0):
        ens = TemporalEnsemble(m)
        ens.add(0, old)
        means[m] = float(ens.add(1, new)[0, 0])
    assert means[5.0] < 0.01 and means[0.0] == pytest.approx(0.5) and means[-5.0] > 0.99
    ens.reset()
    np.testing.assert_array_equal(ens.add(0, new), new)  # the previous episode's chunks are gone


def test_resampling_at_the_same_step_replaces_and_going_back_in_time_is_refused():
    ens = TemporalEnsemble(0.0)
    ens.add(0, _chunk(4, 0))
    again = _chunk(4, 1)
    np.testing.assert_array_equal(ens.add(0, again), again)  # not a mean with the replaced chunk
    ens.add(2, _chunk(4, 2))
    with pytest.raises(ValueError, match="before the last chunk"):
        ens.add(1, _chunk(4, 3))


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), "0.1", True])
def test_the_option_is_null_or_a_finite_number(bad):
    assert check_decay(None) is None and check_decay(0) == 0.0 and check_decay(0.01) == 0.01
    with pytest.raises(ValueError, match="temporal_ensemble"):
        check_decay(bad)
