"""Render camera images from stored MuJoCo states, at any resolution, after generation.

Generation runs with cameras off (the fast path) and stores the flattened simulator state of every
step. Rebuilding the env from the demo's stored kwargs, resetting it to the demo's seed and layout and
restoring each state reproduces the scene exactly, so images rendered now equal images that would
have been rendered live.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
from tqdm.auto import tqdm

from fmvla.data import store
from fmvla.utils import atomic_path


def render_env_kwargs(env_kwargs: dict, *, height: int, width: int, cameras=None, render_geoms=None) -> dict:
    kwargs = dict(env_kwargs, render=True, camera_height=int(height), camera_width=int(width))
    if cameras is not None:
        kwargs["cameras"] = list(cameras)
    if render_geoms is not None:
        kwargs["render_geoms"] = render_geoms
    return kwargs


def render_states(env, *, seed: int, target: int, layout: dict, states: np.ndarray) -> dict[str, np.ndarray]:
    """Images of every camera of `env` for each stored state: {"<cam>_rgb": (T, H, W, 3) uint8}."""
    env.reset(seed=seed, target=target, layout=layout)
    frames = {cam: [] for cam in env.camera_keys}
    for state in states:
        env.set_flat_state(state)
        for cam in env.camera_keys:
            frames[cam].append(env.render_view(cam))
    return {f"{cam}_rgb": np.stack(v) for cam, v in frames.items()}


def rerender_dataset(src, out, *, height: int, width: int, cameras=None, render_geoms=None,
                     progress: bool = True) -> Path:
    """Copy `src` to `out` with obs/<cam>_rgb (re)rendered at height x width; atomic (temp file + rename)."""
    from fmvla.tasks.registry import make_env

    src, out = Path(src), Path(out)
    summary = store.validate_dataset(src)
    with atomic_path(out) as tmp:
        shutil.copyfile(src, tmp)
        with h5py.File(tmp, "r+") as f:
            data = f["data"]
            env_kwargs = render_env_kwargs(json.loads(data.attrs["env_kwargs"]), height=height, width=width,
                                           cameras=cameras, render_geoms=render_geoms)
            env = make_env(summary["task"], **env_kwargs)
            for name in tqdm(store.demo_names(data), desc="rerender", unit="demo", disable=not progress):
                demo = data[name]
                images = render_states(env, seed=int(demo.attrs["seed"]), target=int(demo.attrs["target"]),
                                       layout=json.loads(demo.attrs["layout"]), states=demo["states"][()])
                for key in [k for k in demo["obs"] if k.endswith("_rgb")]:
                    del demo["obs"][key]
                for key, arr in images.items():
                    demo["obs"].create_dataset(key, data=arr, chunks=(1, *arr.shape[1:]), **store.IMAGE_COMPRESSION)
                demo.attrs["env_kwargs"] = json.dumps(env_kwargs)
            data.attrs["env_kwargs"] = json.dumps(env_kwargs)
            env.close()
    return out
