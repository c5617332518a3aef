"""The trainable long-history encoders of the architecture ablations."""

from __future__ import annotations

import pytest
import torch
from torch.nn.utils.rnn import pack_padded_sequence

from fmvla.modules.memory_encoders import GRUHistoryEncoder, QFormerHistoryEncoder, zero_linear


def _padded(lengths, T=25, C=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(len(lengths), T, C, generator=g)
    mask = torch.zeros(len(lengths), T, dtype=torch.bool)
    for b, n in enumerate(lengths):
        mask[b, :n] = True
    return x, mask


def test_gru_summary_is_the_final_hidden_state_of_each_items_valid_frames():
    torch.manual_seed(0)
    enc = GRUHistoryEncoder(6, 16)
    x, mask = _padded([25, 7, 1])
    packed = pack_padded_sequence(x, mask.sum(1), batch_first=True, enforce_sorted=False)
    reference = enc.gru(packed)[1].transpose(0, 1)  # what the GRU's final state is, padding excluded
    torch.testing.assert_close(enc(x, mask), reference, atol=1e-6, rtol=0)
    x2 = x.clone()
    x2[1, 7:] = 100.0  # padding content must not matter
    torch.testing.assert_close(enc(x2, mask), enc(x, mask), atol=0, rtol=0)


def test_streaming_gru_equals_the_encoder_on_the_whole_history_after_every_chunk():
    torch.manual_seed(0)
    enc = GRUHistoryEncoder(6, 16).eval()
    frames = torch.randn(60, 6)
    stream, done = enc.streaming(), 0
    for n in (1, 0, 4, 17, 3, 35):  # chunk sizes as the online policy sees them, an empty one included
        stream.append(frames[done:done + n])
        done += n
        if done:
            full = enc(frames[None, :done], torch.ones(1, done, dtype=torch.bool))[0]
            torch.testing.assert_close(stream.features(), full, atol=1e-5, rtol=0)
    assert stream.features().shape == (1, 16)
    with pytest.raises(ValueError, match=r"frames \(n, 6\)"):
        stream.append(torch.randn(3, 5))
    with pytest.raises(ValueError, match="no frames"):
        enc.streaming().features()


def test_qformer_shapes_and_padding_is_ignored():
    torch.manual_seed(0)
    enc = QFormerHistoryEncoder(6, queries=8, layers=2, heads=2, width=32).eval()
    x, mask = _padded([25, 7])
    out = enc(x, mask)
    assert out.shape == (2, 8, 32)
    x2 = x.clone()
    x2[1, 7:] = 100.0
    torch.testing.assert_close(enc(x2, mask), out, atol=1e-6, rtol=0)


def test_zero_linear_outputs_zero_but_learns():
    layer = zero_linear(5, 3)
    x = torch.randn(4, 5)
    assert torch.equal(layer(x), torch.zeros(4, 3))
    layer(x).sum().backward()
    assert layer.weight.grad.abs().sum() > 0  # a zero-init projector still gets a gradient
