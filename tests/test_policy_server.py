"""The policy server on localhost, driven by openpi's own client: metadata, replies equal to the in-process
policy on the same observations, per-connection episodes, bad requests answered with the field named,
/healthz, a sim episode and an evaluation whose actions come over the network."""

from __future__ import annotations

import json
import urllib.request

import numpy as np
import pytest
import torch
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from fmvla.policy.runtime import load_policy
from fmvla.serve.client import RemotePolicy
from fmvla.serve.server import serve
from fmvla.tasks.registry import make_env


@pytest.fixture(scope="module")
def trained_fm_vla(tiny_dataset, tiny_vae_checkpoints, tmp_path_factory):
    """A real FM-VLA checkpoint (3 steps on the tiny dataset, the sim preset)."""
    from fmvla.config import compose_train_config
    from fmvla.training import run_training

    cfg = compose_train_config(["+experiment=paper/fm_vla", "task=buttons", "obs=lowdim", "+preset=sim", "logger=csv",
                                "data.num_workers=0", "data.batch_size=2", "data.val_batch_size=2", "data.val_items=4",
                                "data.prepad_max_frames=30", "evaluation.enabled=false", "trainer.max_steps=3",
                                "data.steps_per_epoch=3", f"data.files=[{tiny_dataset[0]}]",
                                f"paths.force_vae_ckpt={tiny_vae_checkpoints['force']}"],
                               tmp_path_factory.mktemp("served"))
    return run_training(cfg)["last_checkpoint"]


@pytest.fixture(scope="module")
def server(trained_fm_vla, serving):
    with serving(trained_fm_vla) as s:
        yield s


def _episode_obs(buttons_env_kwargs, steps: int):
    env = make_env("buttons", **dict(buttons_env_kwargs, cameras=[]))
    obs = [env.reset(seed=77)]
    for _ in range(steps):
        obs.append(env.step(np.zeros(14))[0])
    env.close()
    return obs


def test_replies_equal_the_in_process_policy_on_the_same_observations(server, buttons_env_kwargs):
    obs = _episode_obs(buttons_env_kwargs, 12)
    remote = RemotePolicy(server["url"], seed=5)
    assert remote.meta["server"] == "fmvla" and remote.meta["task"] == "buttons" and remote.meta["horizon"] == 30
    _check_replies_equal_local(remote, load_policy(server["ckpt"]), obs)


def test_a_server_with_temporal_ensembling_replies_the_ensembled_chunks(trained_fm_vla, buttons_env_kwargs, serving):
    obs = _episode_obs(buttons_env_kwargs, 12)
    with serving(trained_fm_vla, temporal_ensemble=0.05) as s:
        _check_replies_equal_local(RemotePolicy(s["url"], seed=5), load_policy(trained_fm_vla, temporal_ensemble=0.05),
                                   obs)
    with pytest.raises(ValueError, match="temporal_ensemble"):  # refused before the server listens
        serve(trained_fm_vla, port=0, temporal_ensemble=float("nan"))


def test_sample_temperature_scales_the_starting_noise_in_process_and_behind_a_server(trained_fm_vla, buttons_env_kwargs,
                                                                                   serving):
    obs = _episode_obs(buttons_env_kwargs, 1)[0]
    plain, cold, warm = (load_policy(trained_fm_vla, sample_temperature=t) for t in (1.0, 0.0, 0.5))
    noise = torch.randn(1, 30, plain.model.target_dim, generator=torch.Generator().manual_seed(9))
    for p in (plain, cold, warm):
        p.reset()
        p.observe(obs)
    np.testing.assert_allclose(warm.predict(obs["instruction"], noise=noise),
                               plain.predict(obs["instruction"], noise=0.5 * noise), rtol=0, atol=1e-6)
    zero = plain.predict(obs["instruction"], noise=torch.zeros_like(noise))
    for _ in range(2):  # temperature 0: every fresh draw gives the flow's path from the noise's mean
        np.testing.assert_allclose(cold.predict(obs["instruction"]), zero, rtol=0, atol=1e-6)
    assert not np.allclose(plain.predict(obs["instruction"]), zero, atol=1e-3)  # the trained noise does vary
    with serving(trained_fm_vla, sample_temperature=0.5) as s:
        _check_replies_equal_local(RemotePolicy(s["url"], seed=5), warm, _episode_obs(buttons_env_kwargs, 12))
    for bad in (-0.1, float("nan"), "warm"):
        with pytest.raises(ValueError, match="sample_temperature="):
            load_policy(trained_fm_vla, sample_temperature=bad)
    with pytest.raises(ValueError, match="sample_temperature"):  # refused before the server listens
        serve(trained_fm_vla, port=0, sample_temperature=-1.0)


def test_gripper_temperature_scales_only_the_grippers_noise(trained_fm_vla, buttons_env_kwargs, serving):
    from fmvla.shapes import ACTION_GRIPPER_DIMS

    obs = _episode_obs(buttons_env_kwargs, 1)[0]
    plain = load_policy(trained_fm_vla)
    mixed = load_policy(trained_fm_vla, sample_temperature=0.0, gripper_temperature=1.0)
    noise = torch.randn(1, 30, plain.model.target_dim, generator=torch.Generator().manual_seed(3))
    grippers_only = torch.zeros_like(noise)
    grippers_only[..., list(ACTION_GRIPPER_DIMS)] = noise[..., list(ACTION_GRIPPER_DIMS)]
    for p in (plain, mixed):
        p.reset()
        p.observe(obs)
    np.testing.assert_allclose(mixed.predict(obs["instruction"], noise=noise),
                               plain.predict(obs["instruction"], noise=grippers_only), rtol=0, atol=1e-6)
    same = load_policy(trained_fm_vla, sample_temperature=0.5, gripper_temperature=0.5)
    same.reset()
    same.observe(obs)
    np.testing.assert_allclose(same.predict(obs["instruction"], noise=noise),
                               plain.predict(obs["instruction"], noise=0.5 * noise), rtol=0, atol=1e-6)
    with serving(trained_fm_vla, sample_temperature=0.0, gripper_temperature=1.0) as s:
        _check_replies_equal_local(RemotePolicy(s["url"], seed=5), mixed, _episode_obs(buttons_env_kwargs, 12))
    with pytest.raises(ValueError, match="gripper_temperature=-1"):
        load_policy(trained_fm_vla, gripper_temperature=-1)


def _check_replies_equal_local(remote, local, obs):
    local.reset()
    for t, o in enumerate(obs):
        if t % 6:  # the steps between replans are observed, and reach the server with the next request
            remote.observe(o)
            local.observe(o)
            continue
        got = remote.act(o)
        local.observe(o)
        gen = torch.Generator().manual_seed(5 + t // 6)
        want = local.predict(o["instruction"], noise=torch.randn(1, 30, local.model.target_dim, generator=gen))
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
        assert remote.server_timing["infer_ms"] > 0


def test_bad_requests_name_the_field_and_the_connection_keeps_serving(server, buttons_env_kwargs):
    obs = _episode_obs(buttons_env_kwargs, 1)
    client = WebsocketClientPolicy(server["url"])
    step = {k: v for k, v in obs[0].items() if k not in ("time", "wrench_index", "instruction")}
    good = {"instruction": obs[0]["instruction"], "reset": True, "steps": [step]}
    cases = [
        ({"instruction": "x", "reset": True}, "'steps' must be a non-empty list"),
        ({**good, "steps": [{k: v for k, v in step.items() if k != "joint_state"}]}, r"steps\[0\]: missing key 'joint_state'"),
        ({**good, "steps": [{**step, "joint_state": np.zeros(15)}]}, r"steps\[0\].joint_state: shape \(15,\)"),
        ({**good, "steps": [{**step, "eef_pose": np.full(14, np.nan)}]}, r"steps\[0\].eef_pose: NaN or inf"),
        ({**good, "steps": [{**step, "wrench_new": {"left": np.zeros((5, 6))}}]},
         r"steps\[0\].wrench_new: missing key 'right'"),
        ({**good, "seed": "x"}, "'seed' must be an integer"),
        ({**good, "reset": False}, "the first request of a connection must say reset=true"),
    ]
    for request, message in cases:
        with pytest.raises(RuntimeError, match="bad request: (request: )?" + message):
            client.infer(request)
    reply = client.infer(good)  # still serving, and a good request still works
    assert reply["actions"].shape == (30, 14) and np.isfinite(reply["actions"]).all()
    with urllib.request.urlopen(f"http://127.0.0.1:{server['port']}/healthz", timeout=10) as r:
        assert r.status == 200 and r.read() == b"OK\n"


def test_each_connection_is_its_own_episode(server, buttons_env_kwargs):
    obs = _episode_obs(buttons_env_kwargs, 3)
    step = {k: v for k, v in obs[0].items() if k not in ("time", "wrench_index", "instruction")}
    a, b = WebsocketClientPolicy(server["url"]), WebsocketClientPolicy(server["url"])
    a.infer({"instruction": obs[0]["instruction"], "reset": True, "steps": [step]})
    a.infer({"instruction": obs[0]["instruction"], "steps": [step]})  # a's episode goes on
    with pytest.raises(RuntimeError, match="first request of a connection must say reset=true"):
        b.infer({"instruction": obs[0]["instruction"], "steps": [step]})  # b has no episode of its own yet


def test_an_episode_seed_fixes_its_chunks_whatever_ran_before_in_process_and_over_the_server(server,
                                                                                          buttons_env_kwargs):
    obs = _episode_obs(buttons_env_kwargs, 12)
    local = load_policy(server["ckpt"])

    def chunks(policy, seed, global_seed):
        policy.reset(seed)
        torch.manual_seed(global_seed)  # the global generator's state differs from run to run
        out = []
        for t, o in enumerate(obs):
            if t % 6:
                policy.observe(o)
            else:
                out.append(policy.act(o))
        return np.stack(out)

    first = chunks(local, 3, global_seed=0)
    np.testing.assert_array_equal(chunks(local, 3, global_seed=1), first)
    assert not np.allclose(chunks(local, 4, global_seed=0), first)  # another episode, other noise
    assert not np.allclose(first[0], first[1])  # each re-plan of an episode has its own draw
    np.testing.assert_allclose(chunks(RemotePolicy(server["url"]), 3, global_seed=2), first, rtol=0, atol=1e-6)
    # without an episode seed the global generator decides, as before
    assert not np.allclose(chunks(local, None, global_seed=0), chunks(local, None, global_seed=1))
    for bad in (-1, 1.5, True, "3"):
        with pytest.raises(ValueError, match="episode seed"):
            local.reset(bad)


def test_an_evaluation_trial_replays_alone_as_it_ran_after_others(server, buttons_env_kwargs):
    from fmvla.eval.runner import _episode

    policy = load_policy(server["ckpt"])
    recorded, act = [], policy.act
    policy.act = lambda o: recorded.append(act(o)) or recorded[-1]  # records what the evaluation executes
    env = make_env("buttons", **dict(buttons_env_kwargs, cameras=[], horizon_s=0.5))
    job = {"index": 1, "seed": 1000001, "target": 2, "video": False}
    _episode(policy, env, {**job, "index": 0, "seed": 1000000}, 3, 30, None)  # a trial before it, in this worker
    recorded.clear()
    _episode(policy, env, job, 3, 30, None)
    after_another = np.stack(recorded)
    recorded.clear()
    torch.manual_seed(123)
    _episode(policy, env, job, 3, 30, None)
    env.close()
    np.testing.assert_array_equal(np.stack(recorded), after_another)


def test_an_evaluation_through_the_server_matches_the_in_process_one(server, tmp_path):
    from fmvla.eval.runner import evaluate

    kwargs = {"trials": {1: 1}, "workers": 1, "videos": 0, "max_episode_s": 2, "progress": False}
    remote = evaluate(server["ckpt"], out_dir=tmp_path / "remote", policy_server=server["url"], **kwargs)
    assert remote["trials"] == 1
    assert not any(r.startswith(("policy_error", "env_error", "worker")) for r in remote["failure_reasons"])
    evaluate(server["ckpt"], out_dir=tmp_path / "local", **kwargs)
    # the trial's noise comes from its seed on both paths, so the episodes are the same
    records = [json.loads((tmp_path / arm / "trials.jsonl").read_text()) for arm in ("remote", "local")]
    for record in records:
        del record["wall_s"]
    assert records[0] == records[1]


def test_the_round_trip_benchmark_times_both_paths(trained_fm_vla, capsys):
    import sys as _sys

    from fmvla.paths import REPO_ROOT

    _sys.path.insert(0, str(REPO_ROOT / "experiments"))
    import bench_policy_server

    result = bench_policy_server.main(["--ckpt", str(trained_fm_vla), "--calls", "3"])
    assert all(len(v) == 3 and min(v) > 0 for v in result["times_ms"].values())
    assert "| through the server |" in capsys.readouterr().out


@pytest.mark.parametrize("args, message", [
    (["serve", "port=8000"], "ckpt=<Stage-2 checkpoint> is required"),
    (["serve", "ckpt=x.ckpt", "port=eighty"], "port='eighty': expected an integer"),
    (["serve", "ckpt=x.ckpt", "temporal_ensemble=some"], "temporal_ensemble='some': expected null or a number"),
    (["serve", "ckpt=x.ckpt", "sample_temperature=hot"], "sample_temperature='hot': expected a number"),
    (["serve", "ckpt=x.ckpt", "gripper_temperature=cold"], "gripper_temperature='cold': expected a number"),
    (["serve", "ckpt=x.ckpt", "colour=red"], "expected key=value with key one of"),
])
def test_the_serve_command_names_a_bad_setting(args, message, capsys):
    from fmvla.cli import main

    assert main(args) == 2
    assert message in capsys.readouterr().err
