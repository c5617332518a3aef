"""The robot side of fmvla's policy server: the same interface as an in-process `Policy`.

`RemotePolicy(url)` buffers every observation it is given and sends them with the next `act`, over
openpi's own client (`openpi_client.websocket_client_policy.WebsocketClientPolicy`), so the server's memory
sees every step; `env_action` turns a chunk row into the env action as the in-process policy does.
"""

from __future__ import annotations

import numpy as np

from fmvla.data.action_repr import hand_positions, to_env_action
from fmvla.policy.noise_seed import replan_noise_seed

# observation entries that are not sent: the simulator's bookkeeping (never read by a policy)
_LOCAL_ONLY = ("time", "wrench_index")


class RemotePolicy:
    def __init__(self, url: str, seed: int | None = None):
        from openpi_client.websocket_client_policy import WebsocketClientPolicy

        self.client = WebsocketClientPolicy(url)
        self.meta = self.client.get_server_metadata()
        self.seed = seed  # set: each request carries seed, seed + 1, ... (reproducible chunks)
        self.reset()

    @property
    def task(self) -> str | None:
        return self.meta.get("task")

    def reset(self, seed: int | None = None) -> None:
        """Start an episode. `seed`: its requests carry the noise seeds the in-process `Policy.reset(seed)`
        draws from (fmvla.policy.noise_seed), so both give the same chunks; None: the constructor's scheme."""
        if seed is not None:
            replan_noise_seed(seed, 0)  # refuses a bad seed here
        self._episode_seed = seed
        self._pending: list[dict] = []
        self._reset = True
        self._chunk_start = None
        self._calls = 0

    def observe(self, obs: dict) -> None:
        self._pending.append({k: v for k, v in obs.items() if k not in _LOCAL_ONLY and k != "instruction"})

    def act(self, obs: dict) -> np.ndarray:
        self.observe(obs)
        request = {"instruction": str(obs["instruction"]), "reset": self._reset, "steps": self._pending}
        if self._episode_seed is not None:
            request["seed"] = replan_noise_seed(self._episode_seed, self._calls)
        elif self.seed is not None:
            request["seed"] = self.seed + self._calls
        reply = self.client.infer(request)
        self._pending, self._reset = [], False
        self._calls += 1
        self.action_repr = reply["action_repr"]
        self._chunk_start = reply.get("chunk_start")
        self.server_timing = reply.get("server_timing", {})
        return np.asarray(reply["actions"], dtype=np.float64)

    def env_action(self, row, obs: dict) -> np.ndarray:
        if self.action_repr == "delta":
            return np.asarray(row, dtype=np.float64)
        return to_env_action(row, self._chunk_start, hand_positions(obs["eef_pose"]))
