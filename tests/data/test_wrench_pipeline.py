"""The wrench history pipeline: causal resampling, causal EMA, quantile normalisation, noise pre-pad."""

from __future__ import annotations

import numpy as np
import pytest

from fmvla.data.wrench_pipeline import QuantileNormalizer, ema, noise_prepad, resample_causal


def sine(freq_hz, seconds=4.0, rate=100.0):
    t = np.arange(int(seconds * rate) + 1) / rate
    return np.sin(2 * np.pi * freq_hz * t)[:, None].repeat(6, axis=1)


def test_resample_gives_30hz_frames_of_the_same_span():
    x = np.random.default_rng(0).normal(size=(1001, 6))  # 10 s at 100 Hz
    y = resample_causal(x)
    assert y.shape == (301, 6)  # 10 s at 30 Hz, both ends included


def test_resample_is_causal_appending_samples_never_changes_past_frames():
    x = np.random.default_rng(1).normal(size=(500, 6))
    short, long = resample_causal(x[:301]), resample_causal(x)
    np.testing.assert_allclose(long[: len(short)], short, atol=1e-12)


def test_resample_is_anti_aliased():
    slow, fast = resample_causal(sine(2.0)), resample_causal(sine(40.0))  # 40 Hz would alias to 10 Hz
    assert slow[30:].std() > 0.5 and fast[30:].std() < 0.1


def test_ema_is_causal_and_smooths():
    x = np.random.default_rng(2).normal(size=(200, 6))
    y = ema(x, 0.3)
    np.testing.assert_allclose(ema(x[:120], 0.3), y[:120])
    np.testing.assert_allclose(y[0], x[0])
    np.testing.assert_allclose(y[1], 0.3 * x[1] + 0.7 * x[0])
    assert y.std() < 0.6 * x.std()
    with pytest.raises(ValueError, match="alpha"):
        ema(x, 0.0)


def test_quantile_normaliser_round_trips_and_maps_quantiles_to_unit_range():
    data = np.random.default_rng(3).normal(5.0, 2.0, size=(10000, 6))
    norm = QuantileNormalizer.fit(data)
    y = norm.normalize(data)
    assert np.mean((y >= -1) & (y <= 1)) == pytest.approx(0.98, abs=0.005)
    np.testing.assert_allclose(norm.denormalize(y), data, atol=1e-9)
    again = QuantileNormalizer.from_state_dict(norm.state_dict())
    np.testing.assert_allclose(again.normalize(data), y)
    with pytest.raises(ValueError, match="NaN"):
        QuantileNormalizer.fit(np.array([[np.nan] * 6]))


def test_soft_clip_bounds_peaks_keeps_the_unit_range_and_round_trips():
    data = np.random.default_rng(5).normal(0.0, 1.0, size=(20000, 3))
    data[::1000, 2] = 200.0  # rare impact spikes, far beyond q99
    plain, clipped = QuantileNormalizer.fit(data), QuantileNormalizer.fit(data, soft_clip=3.0)
    y, yc = plain.normalize(data), clipped.normalize(data)
    assert np.abs(y).max() > 50 and np.abs(yc).max() <= 3.0  # the spike stays the largest value, at most c
    assert np.argmax(yc[:, 2]) == np.argmax(y[:, 2])
    inside = np.abs(y) <= 1
    assert np.abs(yc[inside] - y[inside]).max() < 0.04  # 3 tanh(1/3) = 0.965: [-1, 1] barely moves
    assert np.all(np.diff(clipped.normalize(np.linspace(-20, 20, 1001)[:, None].repeat(3, 1)), axis=0) > 0)
    np.testing.assert_allclose(clipped.denormalize(yc[inside.all(1)]), data[inside.all(1)], atol=1e-8)
    again = QuantileNormalizer.from_state_dict(clipped.state_dict())
    assert again.soft_clip == 3.0
    np.testing.assert_allclose(again.normalize(data), yc)
    assert "soft_clip" not in plain.state_dict()  # off: the state dict of the checkpoints before the option
    assert QuantileNormalizer.from_state_dict(plain.state_dict()).soft_clip is None
    with pytest.raises(ValueError, match="soft_clip must be > 0"):
        QuantileNormalizer.fit(data, soft_clip=0.0)


def test_quantile_normaliser_keeps_a_near_constant_channel_bounded():
    # an idle arm: actions 0 except rare 1e-6 corrections (q01 == q99 == 0)
    data = np.zeros((10000, 2))
    data[::50, 0] = 1e-6
    data[:, 1] = np.random.default_rng(0).uniform(-1, 1, 10000)
    norm = QuantileNormalizer.fit(data)
    y = norm.normalize(data)
    assert np.abs(y[:, 0]).max() < 0.01  # the bare range (1e-8) made this 100
    assert y[:, 1].min() == pytest.approx(-1.0, abs=0.05) and y[:, 1].max() == pytest.approx(1.0, abs=0.05)
    np.testing.assert_allclose(norm.denormalize(y), data, atol=1e-12)


def test_noise_prepad_length_and_scale():
    rng = np.random.default_rng(4)
    x = np.ones((50, 6))
    lengths = []
    for _ in range(200):
        y = noise_prepad(x, rng, max_len=100, sigma=0.05)
        pad = y[: len(y) - 50]
        lengths.append(len(pad))
        np.testing.assert_array_equal(y[len(pad):], x)
        if len(pad) > 20:
            assert 0.03 < pad.std() < 0.07
    assert min(lengths) < 15 and max(lengths) > 85
