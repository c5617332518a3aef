"""Seeds for the flow's starting noise, one per re-plan of an episode, so that an episode's chunks depend on
its own seed alone.

Drawn from torch's global generator, the noise of a trial depends on every trial that ran before it in the
same worker: rerunning one trial (to watch it, or to take it apart with a diagnostic) then gives another
episode, and the outcome of a seed depends on the worker count. With a seed per episode, the in-process
policy and a policy behind the server (fmvla.serve: each request may carry a noise seed) draw the same noise
for the same episode. Torch-free, so the robot-side client can import it.
"""

from __future__ import annotations

import numpy as np


def replan_noise_seed(episode_seed: int, replan: int) -> int:
    """The seed of the noise for re-plan `replan` (0, 1, ...) of the episode seeded `episode_seed`: independent
    streams for every (episode, re-plan) pair, below 2**63 (a valid torch.Generator seed)."""
    if isinstance(episode_seed, bool) or not isinstance(episode_seed, (int, np.integer)) or episode_seed < 0:
        raise ValueError(f"episode seed {episode_seed!r}: expected an integer >= 0")
    state = np.random.SeedSequence([int(episode_seed), int(replan)]).generate_state(1, np.uint64)[0]
    return int(state >> np.uint64(1))
