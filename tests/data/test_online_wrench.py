"""The online wrench processor reproduces the batch pipeline frame for frame, whatever the push sizes."""

from __future__ import annotations

import numpy as np
import pytest

from fmvla.data.online_wrench import OnlineWrenchProcessor
from fmvla.data.wrench_pipeline import QuantileNormalizer, ema, resample_causal


def raw_stream(n: int = 700, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, 6)).cumsum(axis=0) + 5.0 * rng.normal(size=(n, 6))


def batch(x, in_rate=100.0, out_rate=30.0, alpha=0.3, normalizer=None, num_taps=21) -> np.ndarray:
    y = ema(resample_causal(x, in_rate, out_rate, num_taps), alpha)
    return y if normalizer is None else normalizer.normalize(y)


def last_frame_reads_a_weighted_clamped_neighbour(n: int, in_rate: float, out_rate: float) -> bool:
    """resample_causal's grid for n samples: does its last frame clamp hi = lo + 1 with a nonzero weight?"""
    j = int(np.floor((n - 1) * out_rate / in_rate + 1e-9))
    pos = j * in_rate / out_rate
    lo = int(np.floor(pos + 1e-9))
    return lo == n - 1 and pos - lo != 0.0


def push_in_chunks(proc, x, seed):
    """Push x in random chunks (0..12 samples, the first of 1), yielding (samples so far, output so far)."""
    rng = np.random.default_rng(seed)
    outputs, done = [], 0
    while done < len(x):
        n = 1 if done == 0 else int(rng.integers(0, 13))
        outputs.append(proc.push(x[done : done + n]))
        done = min(done + n, len(x))
        yield done, np.concatenate(outputs)


@pytest.mark.parametrize("seed", [0, 1])
def test_online_equals_batch_after_every_push_at_100_to_30_hz(seed):
    x = raw_stream(seed=seed)
    norm = QuantileNormalizer.fit(x)
    proc = OnlineWrenchProcessor(normalizer=norm)
    for n, out in push_in_chunks(proc, x, seed):
        ref = batch(x[:n], normalizer=norm)
        # at 100 -> 30 Hz every frame the batch function returns is already final: nothing is held back
        assert out.shape == ref.shape
        np.testing.assert_allclose(out, ref, rtol=0, atol=1e-9)
    assert proc.num_frames == len(batch(x)) == 210


def test_batch_frames_at_100_to_30_hz_never_change_as_the_stream_grows():
    # what makes "equal" well defined: batch(x[:n]) is a prefix of batch(x[:n + k]) for every n
    assert not any(last_frame_reads_a_weighted_clamped_neighbour(n, 100.0, 30.0) for n in range(1, 20000))
    x = raw_stream(200)
    full = batch(x)
    for n in range(1, len(x) + 1):
        part = batch(x[:n])
        np.testing.assert_array_equal(part, full[: len(part)])


def test_one_sample_at_a_time_without_normalizer():
    x = raw_stream(100, seed=3)
    proc = OnlineWrenchProcessor()
    counts = [len(proc.push(x[i : i + 1])) for i in range(len(x))]
    assert sum(counts) == len(batch(x)) == 30
    # frame j is emitted at sample ceil(j * 10 / 3): samples 0, 4, 7, 10, ...
    assert [i for i, c in enumerate(counts) if c][:4] == [0, 4, 7, 10]


def test_rounding_rates_hold_back_the_clamped_last_frame_until_final():
    # at 0.3 -> 0.1 Hz, j * in / out rounds just below an integer: the batch function's last frame then reads a
    # clamped neighbour with a (rounding-sized) nonzero weight; the online processor waits for that neighbour
    n = max(m for m in range(2, 150) if last_frame_reads_a_weighted_clamped_neighbour(m, 0.3, 0.1))
    x = raw_stream(n, seed=4)
    proc = OnlineWrenchProcessor(in_rate=0.3, out_rate=0.1)
    held = 0
    for n, out in push_in_chunks(proc, x, 4):
        ref = batch(x[:n], in_rate=0.3, out_rate=0.1)
        assert len(ref) - 1 <= len(out) <= len(ref)
        held += len(ref) - len(out)
        final = batch(x, in_rate=0.3, out_rate=0.1)[: len(out)]  # the frames' values once every sample exists
        np.testing.assert_allclose(out, final, rtol=0, atol=1e-9)
    assert held > 0
    assert proc.num_frames == len(batch(x, in_rate=0.3, out_rate=0.1)) - 1  # the last one is still pending


@pytest.mark.parametrize("rates", [(100.0, 33.0), (30.0, 100.0), (100.0, 100.0)])
def test_other_rates_match_the_batch_on_final_frames(rates):
    x = raw_stream(300, seed=5)
    proc = OnlineWrenchProcessor(*rates, num_taps=11)
    for n, out in push_in_chunks(proc, x, 5):
        np.testing.assert_allclose(out, batch(x[:n], *rates, num_taps=11)[: len(out)], rtol=0, atol=1e-9)
    assert proc.num_frames >= len(batch(x, *rates, num_taps=11)) - 1


def test_state_stays_bounded_and_reset_restarts():
    x = raw_stream(3000, seed=6)
    proc = OnlineWrenchProcessor()
    for chunk in np.array_split(x, 300):
        proc.push(chunk)
        assert len(proc._filt) <= 2 and len(proc._raw_tail) == 20
    proc.reset()
    assert proc.num_samples == 0 and proc.num_frames == 0
    np.testing.assert_allclose(proc.push(x[:50]), batch(x[:50]), rtol=0, atol=1e-9)


def test_errors():
    proc = OnlineWrenchProcessor()
    proc.push(np.zeros((5, 6)))
    bad = np.zeros((4, 6))
    bad[3, 2] = np.nan
    with pytest.raises(ValueError, match=r"sample 3 of this push \(stream sample index 8\)"):
        proc.push(bad)
    bad[3, 2] = -np.inf
    with pytest.raises(ValueError, match="stream sample index 8"):
        proc.push(bad)
    assert proc.num_samples == 5  # a rejected push leaves the state untouched
    with pytest.raises(ValueError, match="channels"):
        proc.push(np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"\(n, C\)"):
        proc.push(np.zeros(6))
    with pytest.raises(ValueError, match="alpha"):
        OnlineWrenchProcessor(ema_alpha=0.0)
    assert proc.push(np.zeros((0, 6))).shape == (0, 6)
