"""A websocket policy server a robot can call: `fmvla serve ckpt=PATH port=8000`.

openpi's protocol (so `openpi_client.websocket_client_policy.WebsocketClientPolicy` drives it): on connect
the server sends its metadata; then every binary message is a request, answered by one reply. Messages are
msgpack with numpy arrays (fmvla.serve.wire). GET /healthz answers 200 while the server runs.

The force memory is the whole episode, so the policy is stateful: each connection has its own history
buffers over the shared weights. A request carries every control step since the previous request, so
the memory sees the steps between replans:

    {"instruction": str,
     "reset": bool,               # optional: a new episode starts with these steps
     "steps": [obs, ...],         # oldest first; each an env observation: joint_state (16,), eef_pose (14,),
                                  # object_state (D,) for lowdim policies, <cam>_rgb (h, w, 3) uint8 for rgb
                                  # ones, wrench_new {"right": (n, 6), "left": (n, 6)}: the 100 Hz samples
                                  # since the step before
     "seed": int}                 # optional: the flow-matching noise, for a reproducible chunk

    reply: {"actions": (H, 14), "action_repr": "delta" | "chunk_relative" | "chunk_absolute" | "chunk_dual",
            "chunk_start": (2, 3) the chunk's origin (goal chunks only: the chunk-start hand positions, or zeros
            for chunk_absolute; chunk_dual sends the half it executes, with that half's origin; row k is turned
            into the env action with fmvla.data.action_repr.to_env_action),
            "server_timing": {"infer_ms": ..., "total_ms": ...}}

A bad request (not a map, a missing key, a wrong shape, NaN) is answered with a text message that names
the field, before anything of it reaches the policy, and the connection goes on serving. If the policy
itself fails on a request, the reply says so and the connection's episode is reset (the next request
must say reset=true), so no half-taken request stays in the history.
"""

from __future__ import annotations

import logging
import threading
import time
from http import HTTPStatus

import numpy as np

from fmvla.data.action_repr import is_goal_repr
from fmvla.policy.runtime import Policy, load_policy
from fmvla.serve import wire
from fmvla.shapes import EEF_POSE_DIM

log = logging.getLogger(__name__)
HEALTH_PATH = "/healthz"


class RequestError(ValueError):
    """A request the server cannot use; the message names the field."""


def _array(step: dict, key: str, where: str, shape: tuple, dtype_kind: str = "f") -> np.ndarray:
    if key not in step:
        raise RequestError(f"{where}: missing key '{key}'")
    x = np.asarray(step[key])
    if x.dtype.kind not in (dtype_kind + ("iu" if dtype_kind == "f" else "")):
        raise RequestError(f"{where}.{key}: dtype {x.dtype}, expected {'numbers' if dtype_kind == 'f' else 'uint8'}")
    if len(shape) != x.ndim or any(s is not None and s != n for s, n in zip(shape, x.shape)):
        raise RequestError(f"{where}.{key}: shape {x.shape}, expected {tuple('n' if s is None else s for s in shape)}")
    if x.dtype.kind == "f" and not np.isfinite(x).all():
        raise RequestError(f"{where}.{key}: NaN or inf")
    return x


def check_step(step, i: int, policy: Policy) -> None:
    where = f"steps[{i}]"
    if not isinstance(step, dict):
        raise RequestError(f"{where}: expected a map of observation arrays, got {type(step).__name__}")
    cfg = policy.cfg
    _array(step, "joint_state", where, (cfg.state_dim,))
    if cfg.obs == "lowdim" or is_goal_repr(policy.action_repr):
        _array(step, "eef_pose", where, (EEF_POSE_DIM,))
    if cfg.obs == "lowdim":
        _array(step, "object_state", where, (None,))
    else:
        for cam in cfg.cameras:
            _array(step, f"{cam}_rgb", where, (None, None, 3), dtype_kind="u")
    if policy.needs_wrench:
        wrench = step.get("wrench_new")
        if not isinstance(wrench, dict):
            raise RequestError(f"{where}: missing key 'wrench_new' (a map arm -> (n, 6) samples since the last step)")
        for arm in policy.window.get("arms", ["right"]):
            _array(wrench, arm, f"{where}.wrench_new", (None, 6))
    memory = policy.model.memory
    for key in memory.kind.obs_keys if memory is not None else ():
        if key not in step:
            raise RequestError(f"{where}: missing key {key!r} (memory {cfg.memory.name}'s {memory.kind.name} "
                               "encoder reads it every step; the count oracle: the simulator's true event counts)")


def metadata(policy: Policy) -> dict:
    return {"server": "fmvla", "task": policy.task, "action_repr": policy.action_repr,
            "horizon": int(policy.cfg.horizon), "action_dim": 14, "obs": policy.cfg.obs,
            "cameras": list(policy.cfg.cameras) if policy.cfg.obs == "rgb" else [],
            "memory": policy.cfg.memory.name, "control_freq": policy.control_freq, "wrench_freq": policy.wrench_freq}


def handle_request(policy: Policy, request) -> dict:
    """One request -> its reply (raises RequestError for a request it cannot use)."""
    start = time.perf_counter()
    if not isinstance(request, dict):
        raise RequestError(f"request: expected a map, got {type(request).__name__}")
    steps = request.get("steps")
    if not isinstance(steps, list) or not steps:
        raise RequestError("request: 'steps' must be a non-empty list of observations (every step since the last request)")
    instruction = request.get("instruction")
    if not isinstance(instruction, str) or not instruction:
        raise RequestError("request: 'instruction' must be a non-empty string")
    for i, step in enumerate(steps):
        check_step(step, i, policy)
    seed = request.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
        raise RequestError(f"request: 'seed' must be an integer, got {seed!r}")
    if request.get("reset"):
        policy.reset()
    elif not policy.observed:
        raise RequestError("request: the first request of a connection must say reset=true (a new episode)")
    for step in steps:
        policy.observe(step)
    noise = None if seed is None else policy.noise_from_seed(seed)
    infer_start = time.perf_counter()
    actions = policy.predict(instruction, noise=noise)
    done = time.perf_counter()
    reply = {"actions": np.asarray(actions, dtype=np.float64), "action_repr": policy.action_repr,
             "server_timing": {"infer_ms": 1e3 * (done - infer_start), "total_ms": 1e3 * (done - start)}}
    if is_goal_repr(policy.action_repr):
        reply["chunk_start"] = np.asarray(policy.chunk_start, dtype=np.float64)
    return reply


def _health(connection, request):
    if request.path == HEALTH_PATH:
        return connection.respond(HTTPStatus.OK, "OK\n")
    return None


def serve(ckpt, host: str = "127.0.0.1", port: int = 8000, device: str = "cpu", on_start=None,
          temporal_ensemble: float | None = None, sample_temperature: float = 1.0,
          gripper_temperature: float | None = None) -> None:
    """Serve `ckpt` until interrupted (or `server.shutdown()`); `on_start(server)` is called once it listens
    (port 0 picks a free port: `server.socket.getsockname()[1]`). `temporal_ensemble` (fmvla.policy.ensemble):
    each reply's rows are the means over the connection's chunks predicted for their steps. `sample_temperature`:
    the scale of the flow's starting noise, `gripper_temperature` that on the grippers alone (fmvla.policy.runtime.Policy)."""
    from websockets.sync.server import serve as ws_serve

    base = load_policy(ckpt, device, temporal_ensemble, sample_temperature=sample_temperature,
                       gripper_temperature=gripper_temperature)  # checked before listening
    lock = threading.Lock()  # one forward pass at a time: connections share the weights

    def handler(connection):
        policy = Policy(base.model, base.meta, device, temporal_ensemble, sample_temperature=sample_temperature,
                        gripper_temperature=gripper_temperature)
        connection.send(wire.pack(metadata(policy)))
        for message in connection:
            try:
                if isinstance(message, str):
                    raise RequestError("request: expected a binary msgpack message, got text")
                try:
                    request = wire.unpack(message)
                except Exception as e:
                    raise RequestError(f"request: not msgpack ({type(e).__name__}: {e})") from None
                with lock:
                    reply = handle_request(policy, request)
                connection.send(wire.pack(reply))
            except RequestError as e:
                connection.send(f"bad request: {e}")
            except Exception as e:  # the policy failed on an accepted request: say so, keep serving
                log.exception("policy error")
                policy.reset()  # its history may hold part of the request: the next one must start an episode
                connection.send(f"policy error: {type(e).__name__}: {e} (the episode was reset: send reset=true)")

    with ws_serve(handler, host, port, process_request=_health, compression=None, max_size=None) as server:
        if on_start is not None:
            on_start(server)
        log.info("serving %s on ws://%s:%d (health: http://%s:%d%s)", ckpt, host, port, host, port, HEALTH_PATH)
        server.serve_forever()
