"""Diagnostic: can the Force-VAE (CPU-preset size) reconstruct one episode's contact peak at all?

Overfits a fresh VAE on ONE episode (no dropout) and prints, every 150 steps, the reconstruction MSE
and the sensor-z force at the episode's peak (input vs reconstruction) next to the baseline level. If
the peak is drawn here but not after normal training, the architecture can express contacts and the
training budget is what is missing.

  python experiments/overfit_vae_episode.py --ckpt checkpoints/force_vae.ckpt --data data/buttons.hdf5 --demo demo_6
"""

from __future__ import annotations

import argparse
import time

import h5py
import torch

from fmvla.modules.force_vae import ForceVAE, ForceVAEConfig, vae_loss
from fmvla.modules.history_encoder import load_history_encoder


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ckpt", required=True, help="a Stage-1 checkpoint: only its pipeline + normaliser are used")
    ap.add_argument("--data", default="data/buttons.hdf5")
    ap.add_argument("--demo", default="demo_6")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--channel", type=int, default=2, help="wrench channel to report (2 = fz)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    pipeline = load_history_encoder(args.ckpt)
    with h5py.File(args.data, "r") as f:
        raw = f[f"data/{args.demo}/wrench/{pipeline.pipeline['arm']}"][()]
        task = str(f["data"].attrs["task"])
    x = torch.from_numpy(pipeline.process(raw, task)).float()[None]
    cfg = ForceVAEConfig(width=128, self_blocks=4, self_heads=4, self_head_dim=32, dec_heads=4, mlp_ratio=2,
                         dropout=0.0, input_dropout=0.0)
    vae = ForceVAE(cfg)
    opt = torch.optim.AdamW(vae.parameters(), lr=1e-3)
    T, c = x.shape[1], args.channel
    mask, index = torch.ones(1, T, dtype=torch.bool), torch.arange(T)[None]
    peak = int(x[0, :, c].argmax())
    start = time.time()
    for step in range(1, args.steps + 1):
        recon, mu, logvar = vae(x, mask)
        loss, parts = vae_loss(recon, x, mask, mu, logvar)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 150 == 0 or step == args.steps:
            vae.eval()
            with torch.no_grad():
                r = vae.decode(vae.encode(x)[0], index)
            vae.train()
            print(f"step {step}: recon MSE {parts['recon'].item():.4f}; channel {c} at the peak (frame {peak}): "
                  f"input {x[0, peak, c]:.2f}, reconstruction {r[0, peak, c]:.2f}; baseline before it "
                  f"{x[0, : max(peak - 30, 1), c].mean():.2f} ({time.time() - start:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
