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


def test_gru_summary_and_its_gradients_equal_one_pass_over_the_padded_batch():
    """The length-sorted segments give what one GRU pass over the whole padded batch gives at each item's last
    valid frame, gradients included: tied lengths, a one-frame and an empty history (which reads frame 0)."""
    torch.manual_seed(0)
    enc = GRUHistoryEncoder(6, 16).double()
    x, mask = _padded([9, 25, 9, 1, 0, 18], seed=1)
    x = x.double().requires_grad_(True)
    out, _ = enc.gru(x)
    last = (mask.sum(1) - 1).clamp_min(0)
    reference = out[torch.arange(len(last)), last][:, None]
    weights = torch.randn_like(reference)
    ref_grads = torch.autograd.grad((reference * weights).sum(), [x, *enc.parameters()])
    summary = enc(x, mask)
    torch.testing.assert_close(summary, reference, atol=1e-12, rtol=0)
    grads = torch.autograd.grad((summary * weights).sum(), [x, *enc.parameters()])
    for got, want in zip(grads, ref_grads):
        torch.testing.assert_close(got, want, atol=1e-12, rtol=0)
    nonempty = mask.any(dim=1)
    assert grads[0][nonempty][~mask[nonempty]].abs().max() == 0  # padding after valid frames gets no gradient
    assert grads[0][4, 0].abs().sum() > 0  # the empty history's summary is its first frame's


def test_history_groups_give_each_item_its_own_summary_and_gradients_from_one_pass_per_group():
    """Items of one history group hold prefixes of one history (data.items_per_history): the group's single
    pass gives every item what it gets alone, gradients included; groups of one, ties and any order."""
    torch.manual_seed(0)
    enc = GRUHistoryEncoder(6, 16).double()
    histories = torch.randn(3, 25, 6, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    groups = torch.tensor([7, 3, 7, 5, 3, 7, 3])  # ids need not be contiguous
    lengths = [12, 25, 25, 9, 4, 3, 25]
    source = {7: 0, 3: 1, 5: 2}
    x = torch.stack([histories[source[int(g)]] for g in groups]).clone()
    mask = torch.arange(25)[None] < torch.tensor(lengths)[:, None]
    x[~mask] = 50.0  # what lies after an item's length is padding
    x.requires_grad_(True)
    weights = torch.randn(len(lengths), 1, 16, dtype=torch.float64)
    alone = enc(x, mask)
    want = torch.autograd.grad((alone * weights).sum(), [*enc.parameters()])
    grouped = enc(x, mask, groups)
    torch.testing.assert_close(grouped, alone, atol=1e-12, rtol=0)
    got = torch.autograd.grad((grouped * weights).sum(), [*enc.parameters()])
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, atol=1e-12, rtol=0)
    bad = x.detach().clone()
    bad[2, 0] += 1.0  # not a prefix of its group's history any more
    with pytest.raises(ValueError, match="prefixes of one history"):
        enc(bad, mask, groups)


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


def _stacked_reference(enc: GRUHistoryEncoder, x: torch.Tensor, lengths) -> torch.Tensor:
    """Each item alone: its valid frames zero-filled to a multiple of k, k side by side per step, the GRU's last state."""
    k, out = enc.frames_per_step, []
    for b, n in enumerate(lengths):
        n = max(n, 1)
        frames = torch.cat([x[b, :n], x.new_zeros(-n % k, x.shape[2])])
        out.append(enc.gru(frames.reshape(1, -1, k * x.shape[2]))[1][0])
    return torch.cat(out)[:, None]


@pytest.mark.parametrize("grouped", [False, True])
def test_k_frames_per_step_equal_each_history_stacked_alone_with_gradients(grouped):
    """memory.gru_frames_per_step = 3: lengths that are and are not multiples of 3, one and two frames,
    an empty history; alone and in history groups, values and weight gradients."""
    torch.manual_seed(0)
    enc = GRUHistoryEncoder(6, 16, frames_per_step=3).double()
    lengths = [25, 7, 1, 0, 9, 2, 24]
    if grouped:
        history = torch.randn(25, 6, dtype=torch.float64)
        x = history.expand(len(lengths), 25, 6).clone()
        groups = torch.tensor([0, 0, 1, 2, 0, 1, 0])
        x[2], x[5] = torch.randn(25, 6, dtype=torch.float64), 0.0
        x[5, :2] = x[2, :2]  # group 1: items 2 (1 frame) and 5 (2 frames) share a history
    else:
        x, groups = torch.randn(len(lengths), 25, 6, dtype=torch.float64), None
    mask = torch.arange(25)[None] < torch.tensor(lengths)[:, None]
    weights = torch.randn(len(lengths), 1, 16, dtype=torch.float64)
    reference = _stacked_reference(enc, x, lengths)
    want = torch.autograd.grad((reference * weights).sum(), [*enc.parameters()])
    x_padded = torch.where(mask[..., None], x, torch.full_like(x, 50.0))  # padding content must not matter
    x_padded[3] = x[3]  # the empty history reads its first frame
    summary = enc(x_padded, mask, groups)
    torch.testing.assert_close(summary, reference, atol=1e-12, rtol=0)
    got = torch.autograd.grad((summary * weights).sum(), [*enc.parameters()])
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, atol=1e-12, rtol=0)


def test_streaming_gru_with_k_frames_per_step_equals_the_encoder_after_every_chunk():
    torch.manual_seed(0)
    enc = GRUHistoryEncoder(6, 16, frames_per_step=3).eval()
    frames = torch.randn(60, 6)
    stream, done = enc.streaming(), 0
    for n in (1, 1, 0, 4, 17, 3, 2, 32):  # whole steps, partial ones, and frames left waiting across calls
        stream.append(frames[done:done + n])
        done += n
        if done:
            full = enc(frames[None, :done], torch.ones(1, done, dtype=torch.bool))[0]
            torch.testing.assert_close(stream.features(), full, atol=1e-5, rtol=0)
            torch.testing.assert_close(stream.features(), full, atol=1e-5, rtol=0)  # reading does not advance it
    with pytest.raises(ValueError, match="gru_frames_per_step"):
        GRUHistoryEncoder(6, 16, frames_per_step=0)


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


def test_qformer_keys_and_values_from_the_narrow_input_equal_projecting_each_layers_normalised_tokens():
    """QFormerHistoryEncoder.context_kv folds the linear frame tokens and each block's LayerNorm into one
    product with the narrow input: the outputs and every parameter's gradient equal the plain computation."""
    torch.manual_seed(0)
    enc = QFormerHistoryEncoder(6, queries=4, layers=3, heads=2, width=32).double()
    with torch.no_grad():  # LayerNorms away from their identity init, so gamma and beta are exercised
        for block in enc.blocks:
            block.norm_ctx.weight.normal_(1.0, 0.3)
            block.norm_ctx.bias.normal_(0.0, 0.3)
    frames = torch.randn(3, 40, 6, dtype=torch.float64)
    mask = torch.ones(3, 40, dtype=torch.bool)
    mask[1, 25:] = False

    def plain():
        from fmvla.modules.force_vae import fourier_features

        index = torch.arange(40).expand(3, 40)
        pos = fourier_features(index, enc.max_frames, enc.bands, enc.max_freq, "log").double()
        tokens = enc.frame_proj(frames) + enc.pos_proj(pos)
        x = enc.queries.expand(3, -1, -1)
        for block in enc.blocks:
            x = block(x, tokens, mask)
        return enc.norm(x)

    weights = torch.randn(3, 4, 32, dtype=torch.float64)
    results = []
    for fn in (plain, lambda: enc(frames, mask)):
        enc.zero_grad()
        out = fn()
        (out * weights).sum().backward()
        # the key bias adds the same to every logit of a query, which the softmax drops: no gradient at all
        results.append((out.detach(), {n: torch.zeros_like(p) if p.grad is None else p.grad.clone()
                                       for n, p in enc.named_parameters()}))
    (ref, ref_grads), (fast, fast_grads) = results
    assert torch.allclose(fast, ref, atol=1e-10)
    for name, grad in ref_grads.items():
        assert torch.allclose(fast_grads[name], grad, atol=1e-9), name


def test_qformer_with_k_frames_per_token_ignores_padding_and_reads_every_frame():
    torch.manual_seed(0)
    enc = QFormerHistoryEncoder(6, queries=4, layers=2, heads=2, width=32, frames_per_token=3).double().eval()
    x, mask = _padded([25, 7, 1, 9], seed=3)
    x = x.double()
    out = enc(x, mask)
    assert out.shape == (4, 4, 32)
    x2 = x.clone()
    x2[~mask] = 100.0  # padding, also inside an item's last token (7 = 2 tokens + 1 frame), must not matter
    torch.testing.assert_close(enc(x2, mask), out, atol=1e-10, rtol=0)
    longer = torch.cat([x, torch.randn(4, 5, 6, dtype=torch.float64)], dim=1)  # more padding after the batch
    torch.testing.assert_close(enc(longer, torch.cat([mask, torch.zeros(4, 5, dtype=torch.bool)], 1)), out,
                               atol=1e-10, rtol=0)
    x3 = x.clone()
    x3[1, 6] += 1.0  # the last valid frame of a partial token is read
    assert not torch.allclose(enc(x3, mask)[1], out[1])
    with pytest.raises(ValueError, match="qformer_frames_per_token"):
        QFormerHistoryEncoder(6, frames_per_token=0)
