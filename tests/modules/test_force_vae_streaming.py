"""The streaming Force-VAE encoder equals a full re-encode, whatever the chunking; its errors; the benchmark."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import pytest
import torch
from torch.nn import functional as F

from fmvla.modules.force_vae import ForceVAE, ForceVAEConfig
from fmvla.modules.force_vae_streaming import StreamingForceEncoder

BENCH = Path(__file__).resolve().parents[2] / "experiments" / "bench_vae_streaming.py"


@pytest.fixture(autouse=True)
def one_thread():
    # tiny matmuls: with two threads on a shared 2-core machine, thread hand-offs cost 10x the work
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def tiny(seed: int = 0, **overrides) -> ForceVAE:
    torch.manual_seed(seed)
    kwargs = dict(width=32, num_latents=4, latent_dim=8, self_blocks=2, self_heads=2, self_head_dim=8,
                  enc_cross_head_dim=16, dec_heads=2)
    return ForceVAE(ForceVAEConfig(**{**kwargs, **overrides})).eval()


def full_encode(vae: ForceVAE, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    mu, logvar = vae.encode(frames[None])
    return mu[0], logvar[0]


def random_chunks(total: int, seed: int) -> list[int]:
    """Chunk sizes from {1, 2, 3, 5, 17, 40} summing to total, the first one always 1."""
    gen = torch.Generator().manual_seed(seed)
    sizes, done = [1], 1
    choices = [1, 2, 3, 5, 17, 40]
    while done < total:
        n = min(choices[int(torch.randint(len(choices), (1,), generator=gen))], total - done)
        sizes.append(n)
        done += n
    return sizes


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_streaming_equals_full_encode_after_every_chunk(seed):
    vae = tiny(seed)
    frames = 2.0 * torch.randn(230, 6)
    stream = StreamingForceEncoder(vae)
    done = 0
    for n in random_chunks(len(frames), seed):
        mu = stream.update(frames[done : done + n])
        done += n
        assert stream.num_frames == done
        ref_mu, ref_logvar = full_encode(vae, frames[:done])
        torch.testing.assert_close(mu, ref_mu, atol=1e-5, rtol=0)
        torch.testing.assert_close(stream.posterior()[1], ref_logvar, atol=1e-5, rtol=0)


def test_paper_head_dims_at_small_width():
    """K = 8, d_z = 96, cross head-dim 64, 8 self heads of 32 (the paper's), width 64, over a longer history."""
    vae = tiny(3, width=64, num_latents=8, latent_dim=96, enc_cross_head_dim=64, self_heads=8, self_head_dim=32)
    frames = torch.randn(700, 6)
    stream = StreamingForceEncoder(vae)
    done = 0
    for n in random_chunks(len(frames), 3):
        stream.append(frames[done : done + n])
        done += n
        if done in (1, 700) or n == 17:
            torch.testing.assert_close(stream.posterior_mean(), full_encode(vae, frames[:done])[0], atol=1e-5, rtol=0)
    assert stream.posterior_mean().shape == (8, 96)


def test_first_block_accumulator_for_one_frame_is_that_frames_value():
    # one key: softmax weight 1, so the first block's attention is exactly that frame's V
    vae = tiny(4)
    stream = StreamingForceEncoder(vae)
    stream.append(torch.randn(1, 6))
    _, v0 = stream.cached_kv(0)
    expected = v0.expand(-1, -1, vae.cfg.num_latents, -1)
    torch.testing.assert_close(stream._first.value(), expected, atol=1e-6, rtol=0)


def test_first_block_accumulator_equals_softmax_over_cached_kv_with_large_scores():
    # K projection x 300: scores in the hundreds, where a naive exp-sum overflows and the running max matters
    vae = tiny(5)
    with torch.no_grad():
        vae.enc_cross[0].attn.k.weight.mul_(300.0)
    frames = torch.randn(90, 6)
    stream = StreamingForceEncoder(vae)
    for chunk in frames.split([1, 3, 17, 69]):
        stream.append(chunk)
    first = vae.enc_cross[0]
    q = first.attn.q(first.norm_q(vae.latents))[None, None]  # (1, heads=1, K, D)
    k, v = stream.cached_kv(0)
    assert (q @ k.transpose(-1, -2) / math.sqrt(first.attn.head_dim)).abs().max() > 100
    torch.testing.assert_close(stream._first.value(), F.scaled_dot_product_attention(q, k, v), atol=1e-5, rtol=0)
    torch.testing.assert_close(stream.posterior_mean(), full_encode(vae, frames)[0], atol=1e-5, rtol=0)


def test_batched_streams_match_each_full_encode():
    vae = tiny(6)
    frames = torch.randn(3, 60, 6)
    stream = StreamingForceEncoder(vae, batch_size=3)
    for chunk in frames.split([1, 2, 17, 40], dim=1):
        stream.append(chunk)
    mu = stream.posterior_mean()
    assert mu.shape == (3, 4, 8)
    torch.testing.assert_close(mu, vae.encode(frames)[0], atol=1e-5, rtol=0)


def test_float64_model_and_caches_grow_geometrically():
    vae = tiny(7).double()
    frames = torch.randn(300, 6, dtype=torch.float64)
    stream = StreamingForceEncoder(vae)
    buffers = set()
    for frame in frames:
        stream.append(frame[None].float())  # input dtype follows the model
        buffers.add(stream._kv[1][0].buf.data_ptr())
    assert len(buffers) <= 4  # 64 -> 128 -> 256 -> 512 frames: a handful of reallocations, not one per call
    mu = stream.posterior_mean()
    assert mu.dtype == torch.float64
    torch.testing.assert_close(mu, full_encode(vae, frames.float().double())[0], atol=1e-10, rtol=0)


def test_reset_and_zero_frame_append():
    vae = tiny(8)
    stream = StreamingForceEncoder(vae)
    stream.append(torch.randn(20, 6))
    stream.reset()
    assert stream.num_frames == 0
    frames = torch.randn(5, 6)
    stream.append(frames)
    stream.append(torch.empty(0, 6))
    assert stream.num_frames == 5
    torch.testing.assert_close(stream.posterior_mean(), full_encode(vae, frames)[0], atol=1e-5, rtol=0)


def test_errors():
    vae = tiny(9, max_frames=10)
    stream = StreamingForceEncoder(vae)
    with pytest.raises(ValueError, match="empty"):
        stream.posterior_mean()
    with pytest.raises(ValueError, match="5 channels"):
        stream.append(torch.zeros(2, 5))
    with pytest.raises(ValueError, match=r"\(n, C\)"):
        stream.append(torch.zeros(1, 2, 6))
    stream.append(torch.zeros(4, 6))
    bad = torch.zeros(3, 6)
    bad[2, 1] = float("nan")
    with pytest.raises(ValueError, match="frame 2 of this chunk .stream frame index 6."):
        stream.append(bad)
    bad[2, 1] = float("inf")
    with pytest.raises(ValueError, match="stream frame index 6"):
        stream.append(bad)
    assert stream.num_frames == 4  # a rejected chunk leaves the stream untouched
    with pytest.raises(ValueError, match="max_frames=10"):
        stream.append(torch.zeros(7, 6))
    stream.append(torch.zeros(6, 6))  # exactly max_frames is fine
    vae.train()
    with pytest.raises(RuntimeError, match="eval"):
        stream.append(torch.zeros(0, 6))


def load_bench():
    spec = importlib.util.spec_from_file_location("bench_vae_streaming", BENCH)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclass resolves annotations through sys.modules
    spec.loader.exec_module(module)
    return module


def test_benchmark_measures_and_prints_a_table():
    bench = load_bench()
    rows = bench.measure(tiny(10), [("1 s", 30), ("10 s", 300)], frames_per_call=3, repeats=2, repeats_long=1)
    assert [(r.label, r.frames) for r in rows] == [("1 s", 30), ("10 s", 300)]
    assert all(r.full_ms > 0 and r.stream_ms > 0 for r in rows)
    table = bench.format_table(rows)
    assert table.count("\n") == 3 and "| 10 s | 300 |" in table
    args = bench.parse_args(["--quick", "--threads", "2"])
    assert args.quick and args.threads == 2 and args.repeats_long == 3
