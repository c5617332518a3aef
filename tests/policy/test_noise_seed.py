"""The per-re-plan noise seeds behind `Policy.reset(seed)`."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fmvla.policy.noise_seed import replan_noise_seed


def test_each_episode_and_replan_gets_its_own_repeatable_torch_seed():
    seeds = {(e, r): replan_noise_seed(e, r) for e in (0, 1, 1000000, 1000001) for r in range(50)}
    assert len(set(seeds.values())) == len(seeds)  # no two (episode, re-plan) pairs share a stream
    assert all(0 <= s < 2**63 for s in seeds.values())
    assert replan_noise_seed(1000000, 7) == seeds[(1000000, 7)] == replan_noise_seed(np.int64(1000000), 7)
    draws = [torch.randn(4, generator=torch.Generator().manual_seed(seeds[(1000000, r)])) for r in (0, 1)]
    assert not torch.allclose(draws[0], draws[1])


@pytest.mark.parametrize("seed", [-1, 2.0, True, "5", None])
def test_a_bad_episode_seed_is_refused(seed):
    with pytest.raises(ValueError, match="episode seed"):
        replan_noise_seed(seed, 0)
