"""The Perceiver-IO Force-VAE module: shapes, padding masks, the free-bits KL floor."""

from __future__ import annotations

import pytest
import torch

from fmvla.modules.force_vae import ForceVAE, ForceVAEConfig, fourier_features, kl_per_dim, vae_loss


def tiny(**overrides):
    cfg = ForceVAEConfig(width=32, num_latents=4, latent_dim=8, self_blocks=2, self_heads=2, self_head_dim=8,
                         enc_cross_head_dim=16, dec_heads=2, **overrides)
    return ForceVAE(cfg).eval()


def test_shapes_and_the_paper_configuration():
    model = tiny()
    x = torch.randn(3, 50, 6)
    recon, mu, logvar = model(x)
    assert recon.shape == (3, 50, 6) and mu.shape == (3, 4, 8) and logvar.shape == (3, 4, 8)
    paper = ForceVAE(ForceVAEConfig())  # K=8, d_z=96, width 384, 2 + 10 encoder blocks, 2 decoder blocks
    assert paper.latents.shape == (8, 384) and paper.head_w.shape == (8, 384, 192)
    assert 15e6 < sum(p.numel() for p in paper.parameters()) < 30e6


def test_padding_does_not_change_the_encoding():
    torch.manual_seed(0)
    model = tiny()
    x = torch.randn(1, 40, 6)
    padded = torch.cat([x, 100 * torch.randn(1, 25, 6)], dim=1)
    mask = torch.zeros(1, 65, dtype=torch.bool)
    mask[:, :40] = True
    mu, _ = model.encode(x)
    mu_padded, _ = model.encode(padded, mask)
    torch.testing.assert_close(mu_padded, mu, atol=1e-5, rtol=1e-5)


def test_loss_ignores_padded_frames():
    recon, target = torch.zeros(2, 10, 6), torch.zeros(2, 10, 6)
    target[:, 7:] = 50.0  # garbage in the padding
    mask = torch.ones(2, 10, dtype=torch.bool)
    mask[:, 7:] = False
    mu, logvar = torch.zeros(2, 4, 8), torch.zeros(2, 4, 8)
    loss, parts = vae_loss(recon, target, mask, mu, logvar, beta=1e-3, free_bits=0.5)
    assert parts["recon"] == 0.0
    assert loss.item() == torch.tensor(1e-3 * 0.5).item()  # the KL floor: every dim at 0 nats counts 0.5


def test_free_bits_floor_stops_the_kl_gradient_below_lambda():
    mu = torch.zeros(4, 2, 3, requires_grad=True)
    small = torch.full((4, 2, 3), 0.1)
    with torch.no_grad():
        mu[:, 0] = 2.0  # dimension group 0: KL = 2 nats > 0.5; group 1: 0.005 nats < 0.5
        mu[:, 1] = small[:, 1]
    logvar = torch.zeros(4, 2, 3)
    assert (kl_per_dim(mu, logvar)[0] > 0.5).all() and (kl_per_dim(mu, logvar)[1] < 0.5).all()
    loss, parts = vae_loss(torch.zeros(4, 5, 6), torch.zeros(4, 5, 6), torch.ones(4, 5, dtype=torch.bool),
                           mu, logvar, beta=1.0, free_bits=0.5)
    loss.backward()
    assert (mu.grad[:, 0] != 0).all() and (mu.grad[:, 1] == 0).all()
    assert parts["active_dims"] == 3


def test_log_spaced_positions_are_unique_where_linear_spacing_repeats():
    """The decoder's queries are positions only: a code that nearly repeats cannot place a contact."""
    t = torch.arange(0, 900)  # 30 s at 30 Hz, the paper's position scale (3000 frames, 32 bands, f_max 1500)

    def worst_alias(spacing):
        f = fourier_features(t, 3000, 32, 1500.0, spacing)
        f = f / f.norm(dim=-1, keepdim=True)
        sim = f @ f[180]
        sim[170:191] = -1.0  # neighbours are meant to be similar
        return sim.max().item()

    assert worst_alias("linear") > 0.95  # frame 428 (8 s later) looks like frame 180
    assert worst_alias("log") < 0.7
    from fmvla.config import compose_train_config

    assert compose_train_config(["+experiment=vae_stage1"]).model.net.fourier_spacing == "log"
    assert ForceVAEConfig().fourier_spacing == "linear"  # checkpoints older than the field were linear
    with pytest.raises(ValueError, match="spacing"):
        fourier_features(t, 3000, 32, 1500.0, "mel")
    with pytest.raises(ValueError, match="net.fourier_spacing"):
        ForceVAEConfig(fourier_spacing="mel")
