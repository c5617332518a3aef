"""Stage-2 items whose long history comes as the frozen VAE's latents, encoded once before training.

The frozen Force-VAE (or State-VAE) maps an item's history, episode start + pre-pad to now, to K posterior
means. Re-encoding it in every training step is most of what FM-VLA's step costs over pi0.5's on CPU. Each
demo's history is pre-padded `draws` times (fixed draws, not a fresh one per read), and the latents of every
obs step's prefix come from one pass over the demo (`HistoryEncoder.encode_prefixes`); an item then carries
`memory_latent` (K, d_z), the latents of its prefix under one of the draws, picked at random per read, and no
history. The values equal encoding that item's history (tests/lit/test_latent_cache.py); what changes is that
a demo is seen with `draws` pre-pads instead of a new one each time. Validation items get no pre-pad, as
before, so their latents are exactly the uncached ones.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import torch
from torch.utils.data import Dataset

from fmvla.data.vla_dataset import VLAWindowDataset

log = logging.getLogger(__name__)


class CachedLatentDataset(Dataset):
    def __init__(self, base: VLAWindowDataset, encoder, field: str, draws: int, seed: int = 0):
        if draws < 1:
            raise ValueError(f"data.memory_cache_draws={draws}: expected >= 1 (0 turns the cache off)")
        self.base, self.field, self.seed = base, field, int(seed)
        self.draws = int(draws) if base.train else 1  # no pre-pad outside training: one draw is the history
        start = time.monotonic()
        self.latents = []  # per demo: (draws, T, K, d_z)
        for d_idx in range(len(base.demos)):
            per_draw = []
            for p in range(self.draws):
                rng = np.random.default_rng([self.seed, d_idx, p]) if base.train else None
                frames, lengths = base.history_prefixes(d_idx, field, rng)
                per_draw.append(encoder.encode_prefixes(torch.from_numpy(frames).float(), lengths).float())
            self.latents.append(torch.stack(per_draw))
        mb = sum(x.numel() for x in self.latents) * 4 / 2**20
        log.info("data: %s of %d demos encoded once by the frozen VAE (%d pre-pad draws each): %.1f s, %.0f MB",
                 field, len(base.demos), self.draws, time.monotonic() - start, mb)
        self._reads = 0

    # what the datamodule and the checkpoint's data_meta read of a window dataset
    @property
    def demos(self):
        return self.base.demos

    def sampler(self, num_samples: int, seed: int = 0, near_event=None):
        return self.base.sampler(num_samples, seed, near_event)

    def __len__(self) -> int:
        return len(self.base)

    def draw(self, i: int) -> int:
        """Which pre-pad draw item i's read uses: random per read in training (a worker's torch seed differs
        per worker and epoch, as for the uncached pre-pads), the only one otherwise."""
        if self.draws == 1:
            return 0
        self._reads += 1
        return int(np.random.default_rng([self.seed, torch.initial_seed(), i, self._reads]).integers(self.draws))

    def __getitem__(self, i: int) -> dict:
        item = self.base.item(i, without=frozenset({self.field}))
        d_idx, t = self.base.locate(i)
        item["memory_latent"] = self.latents[d_idx][self.draw(i), t]
        return item
