"""data.memory_cache_draws: the frozen VAE's latents computed once per demo and pre-pad draw equal encoding
each item's own history; training and the loaded policy work from them; memories that train are refused."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_vla_stage2 import stage2_config

from fmvla.lit.vla_datamodule import VLADataModule
from fmvla.modules.force_vae import ForceVAE, ForceVAEConfig
from fmvla.modules.history_encoder import load_history_encoder
from fmvla.training import run_training


def test_prefix_encoding_equals_encoding_each_prefix_alone():
    torch.manual_seed(0)
    vae = ForceVAE(ForceVAEConfig(width=32, self_blocks=2, self_heads=2, self_head_dim=16, enc_cross_head_dim=16,
                                  latent_dim=8, dec_heads=2, fourier_spacing="log")).double().eval()
    frames = torch.randn(57, 6, dtype=torch.float64)
    lengths = torch.tensor([1, 2, 19, 40, 57])
    mu, logvar = vae.encode_prefixes(frames, lengths)
    for row, n in enumerate(lengths.tolist()):
        want_mu, want_logvar = vae.encode(frames[None, :n])
        torch.testing.assert_close(mu[row], want_mu[0], atol=1e-10, rtol=0)
        torch.testing.assert_close(logvar[row], want_logvar[0], atol=1e-10, rtol=0)
    with pytest.raises(ValueError, match=r"prefix lengths must lie in \[1, 57\]"):
        vae.encode_prefixes(frames, torch.tensor([0, 5]))


STREAM = {"force": ("force", "force_history"), "state": ("joint_state", "state_history")}  # vae -> memory


def _datamodule(data, vaes, draws, name="fm_vla", encoder="vae", vae="force"):
    memory = {"name": name, "encoder": encoder, "long_history": STREAM[vae][0], "state_window": True,
              "vae_checkpoint": vaes[vae]}
    return VLADataModule(memory=memory, obs="lowdim", cameras=(), files=[str(data)], num_workers=0,
                         prepad_max_frames=30, memory_cache_draws=draws, task="buttons")


@pytest.mark.parametrize("vae", ["force", "state"])
def test_cached_latents_equal_encoding_the_items_own_history(tiny_dataset, tiny_vae_checkpoints, vae):
    data, _ = tiny_dataset
    dm = _datamodule(data, tiny_vae_checkpoints, draws=3, vae=vae)
    dm.setup()
    encoder = load_history_encoder(tiny_vae_checkpoints[vae])
    cache, field = dm.train_set, dm.train_set.field
    assert field == STREAM[vae][1] and cache.draws == 3
    padded_lengths = set()
    for d_idx in range(len(cache.demos)):
        for p in range(cache.draws):
            frames, lengths = cache.base.history_prefixes(d_idx, field, np.random.default_rng([cache.seed, d_idx, p]))
            padded_lengths.add(int(lengths[0]))
            for t in (0, len(lengths) // 2, len(lengths) - 1):
                want = encoder.encode_frames(torch.from_numpy(frames[None, : lengths[t]]).float())[0]
                torch.testing.assert_close(cache.latents[d_idx][p, t], want, atol=1e-5, rtol=1e-5)
    assert len(padded_lengths) > 1  # the draws pre-pad differently

    item = cache[5]
    assert field not in item and item["memory_latent"].shape == (encoder.num_latents, encoder.latent_dim)
    # validation: no pre-pad, so a cached item's latents are those of the uncached item's history
    plain = _datamodule(data, tiny_vae_checkpoints, draws=0, vae=vae)
    plain.setup()
    for i in (0, len(plain.valid_set) - 1):
        history = plain.valid_set[i][field]
        want = encoder.encode_frames(history[None])[0]
        torch.testing.assert_close(dm.valid_set[i]["memory_latent"], want, atol=1e-5, rtol=1e-5)


def test_a_run_trains_from_cached_latents_and_the_loaded_policy_acts(tiny_dataset, tiny_vae_checkpoints,
                                                                     buttons_env_kwargs, tmp_path):
    from fmvla.policy.runtime import load_policy
    from fmvla.tasks.registry import make_env

    cfg = stage2_config("fm_vla", tiny_dataset[0], tiny_vae_checkpoints, tmp_path, "data.memory_cache_draws=2",
                        "trainer.max_steps=2", "data.steps_per_epoch=2")
    result = run_training(cfg)
    assert result["global_step"] == 2 and np.isfinite(result["metrics"]["valid/loss"])
    policy = load_policy(result["last_checkpoint"])  # acts online: the streaming encoder, no cache
    env = make_env("buttons", **dict(buttons_env_kwargs, cameras=[]))
    chunk = policy.act(env.reset(seed=3))
    assert chunk.shape == (30, 14) and np.isfinite(chunk).all()
    env.close()


def test_a_memory_that_trains_with_the_policy_cannot_be_cached(tiny_dataset, tiny_vae_checkpoints):
    with pytest.raises(ValueError, match=r"memory_cache_draws=2: only a frozen VAE's latents .* encoder=gru"):
        _datamodule(tiny_dataset[0], tiny_vae_checkpoints, draws=2, name="fm_gru", encoder="gru")
    with pytest.raises(ValueError, match=r"memory_cache_draws=-1: expected >= 1"):
        _datamodule(tiny_dataset[0], tiny_vae_checkpoints, draws=-1).setup()
