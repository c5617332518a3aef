"""Stage 2: every paper row trains (fast_dev_run) from its config; the model's memory layout, zero-init,
flow matching, and the checkpoint -> load_policy -> act round trip on the real env."""

from __future__ import annotations

import copy
import json
import shutil

import h5py
import numpy as np
import pytest
import torch

from fmvla.config import compose_train_config
from fmvla.training import run_training

ROWS = ["pi05", "ta_vla", "pi_mem", "force_only", "state_only", "fm_gru", "fm_qformer", "fm_vla"]
SMALL = ["+preset=sim", "logger=csv", "data.num_workers=0", "data.batch_size=2", "data.val_batch_size=2",
         "data.val_items=4", "data.prepad_max_frames=30", "memory.qformer_layers=1", "memory.qformer_width=32",
         "memory.qformer_heads=2", "memory.gru_hidden=16", "evaluation.enabled=false"]


def stage2_config(row, data_path, vaes, tmp_path, *extra):
    obs = "rgb" if row == "pi_mem" else "lowdim"
    return compose_train_config([f"+experiment=paper/{row}", "task=buttons", f"obs={obs}", *SMALL,
                                 f"data.files=[{data_path}]", f"paths.force_vae_ckpt={vaes['force']}",
                                 f"paths.state_vae_ckpt={vaes['state']}", *extra], tmp_path)


@pytest.mark.parametrize("row", ROWS)
def test_fast_dev_run_of_every_paper_row(row, tiny_dataset, tiny_rgb_dataset, tiny_vae_checkpoints, tmp_path):
    data = tiny_rgb_dataset if row == "pi_mem" else tiny_dataset[0]
    cfg = stage2_config(row, data, tiny_vae_checkpoints, tmp_path, "trainer.fast_dev_run=true")
    assert cfg.row == row and cfg.model.policy.memory.name == cfg.memory.name
    result = run_training(cfg)
    assert result["global_step"] == 1
    assert np.isfinite(result["metrics"]["train/loss"]) and np.isfinite(result["metrics"]["valid/loss"])
    if row == "ta_vla":
        assert np.isfinite(result["metrics"]["train/force_mse"])


def _subnormal_survives() -> bool:
    return bool((torch.tensor([1e-39]) * 1.0).item() != 0.0)  # 1e-39 < float32's smallest normal (1.2e-38)


@pytest.mark.parametrize("flush", [True, False])
def test_training_flushes_subnormals_as_configured(flush, tiny_dataset, tiny_vae_checkpoints, tmp_path):
    # subnormal floats are slow on CPU (experiments/bench_flush_denormal.py); training flushes them by default
    try:
        torch.set_flush_denormal(not flush)
        cfg = stage2_config("pi05", tiny_dataset[0], tiny_vae_checkpoints, tmp_path, "trainer.fast_dev_run=true",
                            f"flush_denormal={str(flush).lower()}")
        run_training(cfg)
        assert _subnormal_survives() is (not flush)
    finally:
        torch.set_flush_denormal(False)  # torch's default, for the tests after this one


# ----------------------------------------------------------------------------- the model itself
def _policy(memory: dict, vae=None, obs="lowdim", seed=0):
    from fmvla.modules.pi05.config import backbone_preset
    from fmvla.policy.config import PolicyConfig
    from fmvla.policy.model import VLAPolicy

    torch.manual_seed(seed)
    cfg = PolicyConfig.from_dict({"obs": obs, "lowdim_dim": 7, "memory": memory})
    return VLAPolicy(cfg, backbone_preset("sim"), vae).eval()


def _batch(B=2, H=30, L=40, seed=1):
    g = torch.Generator().manual_seed(seed)
    return {"state": torch.rand(B, 16, generator=g) * 2 - 1, "instruction": ["Press the blue button twice."] * B,
            "object_state": torch.randn(B, 7, generator=g), "images": torch.rand(B, 3, 3, 64, 64, generator=g) * 2 - 1,
            "actions": torch.randn(B, H, 14, generator=g), "action_pad_mask": torch.ones(B, H, dtype=torch.bool),
            "force_history": torch.randn(B, L, 6, generator=g), "force_history_mask": torch.ones(B, L, dtype=torch.bool),
            "state_history": torch.randn(B, L, 16, generator=g),
            "state_history_mask": torch.ones(B, L, dtype=torch.bool),
            "state_window": torch.randn(B, 10, 16, generator=g), "wrench_window": torch.randn(B, 10, 6, generator=g),
            "future_wrench": torch.randn(B, H, 6, generator=g)}


def _open_gates(model, seed=3):
    """Make the adaRMS modulation non-zero (a trained expert), so memory tokens could matter."""
    g = torch.Generator().manual_seed(seed)
    for name, p in model.named_parameters():
        if "dense" in name or "ada" in name.lower():
            with torch.no_grad():
                p.copy_(torch.randn(p.shape, generator=g) * 0.05)


def _copy_shared(src, dst):
    """Copy every parameter both models have with the same shape; return the names left at init."""
    theirs, ours = src.state_dict(), dst.state_dict()
    same = {k: v for k, v in theirs.items() if k in ours and ours[k].shape == v.shape}
    dst.load_state_dict(same, strict=False)
    return sorted(set(ours) - set(same))


MEMORIES = {
    "fm_vae": None,  # filled with the tiny VAE in the tests
    "gru": {"name": "gru", "long_history": "force", "encoder": "gru", "state_window": True, "gru_hidden": 16},
    "qformer": {"name": "qformer", "long_history": "force", "encoder": "qformer", "state_window": True,
                "qformer_layers": 1, "qformer_width": 32, "qformer_heads": 2},
    "ta_vla": {"name": "ta_vla", "force_window": True},
}


def _memories(vaes):
    out = dict(MEMORIES)
    out["fm_vae"] = {"name": "fm_vae", "long_history": "force", "encoder": "vae", "state_window": True,
                     "vae_checkpoint": vaes["force"]}
    out["state_only"] = {"name": "state_only", "long_history": "joint_state", "encoder": "vae", "state_window": True,
                         "vae_checkpoint": vaes["state"]}
    out["fm_vae_cached"] = dict(out["fm_vae"], attention="cached")
    return out


def _vae_for(memory):
    from fmvla.modules.history_encoder import load_history_encoder

    return load_history_encoder(memory["vae_checkpoint"]) if memory.get("encoder") == "vae" else None


@pytest.mark.parametrize("variant", ["fm_vae", "fm_vae_cached", "state_only", "gru", "qformer", "ta_vla"])
def test_zero_init_variant_equals_none_and_ignores_its_memory(variant, tiny_vae_checkpoints):
    memory = _memories(tiny_vae_checkpoints)[variant]
    base = _policy({})
    model = _policy(memory, _vae_for(memory))
    missing = _copy_shared(base, model)
    assert missing and all(k.split(".")[0] in ("memory", "state_window_proj", "force_window_proj",
                                              "action_in_proj", "action_out_proj") for k in missing)
    if variant == "ta_vla":  # a 38-d flow target: the shared action dims still come out equal below
        with torch.no_grad():
            model.action_in_proj.weight.zero_()
            model.action_in_proj.weight[:, :32] = base.action_in_proj.weight
            model.action_in_proj.bias.copy_(base.action_in_proj.bias)
            model.action_out_proj.weight[:32] = base.action_out_proj.weight
            model.action_out_proj.bias[:32] = base.action_out_proj.bias
    batch = _batch()
    noise = torch.randn(2, 30, model.target_dim, generator=torch.Generator().manual_seed(5))
    # at initialisation (fresh expert: adaRMS gates closed) the variant's actions equal pi0.5's exactly
    torch.testing.assert_close(model.sample_actions(batch, noise=noise),
                               base.sample_actions(batch, noise=noise[..., :32]), atol=1e-6, rtol=0)
    # with open gates, the zero-init projectors still make the memory CONTENT irrelevant (exactly)
    _open_gates(model)
    other = copy.deepcopy(batch)
    for key in ("force_history", "state_history", "state_window", "wrench_window"):
        other[key] = torch.randn_like(other[key]) * 3
    torch.testing.assert_close(model.sample_actions(batch, noise=noise), model.sample_actions(other, noise=noise),
                               atol=1e-6, rtol=0)
    # ... and once a projector is non-zero, the memory does change the actions (the test can fail)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.startswith(("memory.proj", "state_window_proj", "force_window_proj")):
                p.normal_(0, 0.5)
    assert not torch.allclose(model.sample_actions(batch, noise=noise), model.sample_actions(other, noise=noise))


def test_latent_noise_perturbs_the_memory_tokens_in_training_steps_only(tiny_vae_checkpoints):
    from fmvla.policy.config import MemoryConfig

    memory = dict(_memories(tiny_vae_checkpoints)["fm_vae"], latent_noise=0.5)
    model = _policy(memory, _vae_for(memory))
    with torch.no_grad():
        model.memory.proj.weight.normal_(0, 0.5)  # the zero-init projector would hide any noise
    clean = _policy(_memories(tiny_vae_checkpoints)["fm_vae"], _vae_for(memory))
    clean.load_state_dict(model.state_dict())
    batch = _batch()
    with torch.no_grad():
        torch.testing.assert_close(model.memory(batch), clean.memory(batch))  # eval: the paper's posterior means
        model.train()
        first, second = model.memory(batch), model.memory(batch)
        diff = (first - clean.memory(batch)) @ torch.linalg.pinv(model.memory.proj.weight).T
    assert not torch.allclose(first, second)  # a fresh draw each step
    assert 0.4 < float(diff.std()) < 0.6  # the configured std, in the encoder's units
    with pytest.raises(ValueError, match="memory.latent_noise"):
        MemoryConfig(latent_noise=-0.1)


def _shallow_fm_vla(vaes):
    """FM-VLA at the sim preset with one layer per stream (compiling the preset's four takes ~4x as long),
    its memory projection non-zero so the memory path changes the output and carries gradient."""
    import dataclasses

    from fmvla.modules.pi05.config import backbone_preset
    from fmvla.policy.config import PolicyConfig
    from fmvla.policy.model import VLAPolicy

    memory = _memories(vaes)["fm_vae"]
    sim = backbone_preset("sim")
    shallow = dataclasses.replace(sim, lm=dataclasses.replace(sim.lm, depth=1),
                                  expert=dataclasses.replace(sim.expert, depth=1))
    torch.manual_seed(0)
    model = VLAPolicy(PolicyConfig.from_dict({"obs": "lowdim", "lowdim_dim": 7, "memory": memory}), shallow,
                      _vae_for(memory)).eval()
    _open_gates(model)
    with torch.no_grad():
        model.memory.proj.weight.normal_(0, 0.1)
    return model

def test_compiled_training_steps_equal_eager_ones_and_only_training_steps_are_compiled(tiny_vae_checkpoints):
    model = _shallow_fm_vla(tiny_vae_checkpoints)
    eager = copy.deepcopy(model)
    model.train(), eager.train()
    assert model.compile_for_training() and model.compile_for_training()  # idempotent
    assert set(model.state_dict()) == set(eager.state_dict())  # no new keys: checkpoints are unchanged
    batch = _batch()
    losses = []
    for m in (model, eager):
        loss, _ = m.loss(batch, generator=torch.Generator().manual_seed(5))
        loss.backward()
        losses.append(loss.detach())
    torch.testing.assert_close(losses[0], losses[1], rtol=1e-4, atol=1e-6)
    grads = {n: p.grad for n, p in eager.named_parameters() if p.grad is not None}
    assert grads
    for name, p in model.named_parameters():
        if name in grads:
            torch.testing.assert_close(p.grad, grads[name], rtol=1e-3, atol=1e-5, msg=name)
        elif p.grad is not None:  # the compiled graph gives zeros where eager gives None (outputs nothing reads)
            assert not p.grad.any(), name

    compiled, calls = model._train_joint, []
    model._train_joint = lambda *a, **k: calls.append(1) or compiled(*a, **k)
    model.loss(batch)
    assert len(calls) == 1  # a training step goes through it
    with torch.no_grad():
        model.loss(batch)  # validation-like: no grad
    model.eval()
    model.loss(batch)
    model.sample_actions(batch, num_steps=2)
    assert len(calls) == 1  # nothing else does



def test_compiled_inference_samples_the_eager_chunk(tiny_vae_checkpoints):
    """`compile_for_inference`: the same chunk from the same noise, FM-VLA's memory tokens in the suffix."""
    model = _shallow_fm_vla(tiny_vae_checkpoints)
    eager = copy.deepcopy(model)
    assert model.compile_for_inference() and model.compile_for_inference()  # idempotent
    assert set(model.state_dict()) == set(eager.state_dict())
    batch = _batch()
    noise = torch.randn(2, model.cfg.horizon, model.target_dim, generator=torch.Generator().manual_seed(7))
    chunk = model.sample_actions(batch, noise=noise.clone())
    torch.testing.assert_close(chunk, eager.sample_actions(batch, noise=noise.clone()), rtol=1e-4, atol=1e-5)
    with torch.no_grad():
        model.memory.proj.weight.zero_()
    # the compiled step reads the weights as they are now, not as they were when it compiled
    assert not torch.allclose(model.sample_actions(batch, noise=noise.clone()), chunk)
    assert model._train_joint is None  # inference compiles the denoising step only

def test_compiled_training_runs_end_to_end(tiny_dataset, tiny_vae_checkpoints, tmp_path):
    cfg = stage2_config("fm_vla", tiny_dataset[0], tiny_vae_checkpoints, tmp_path, "trainer.max_steps=3",
                        "model.compile_training=true", "data.steps_per_epoch=3", "backbone.lm.depth=1",
                        "backbone.expert.depth=1")
    result = run_training(cfg)
    assert result["global_step"] == 3 and np.isfinite(result["metrics"]["train/loss"])
    state = torch.load(result["last_checkpoint"], map_location="cpu", weights_only=False)["state_dict"]
    assert state and not any("_orig_mod" in k or "_train_joint" in k for k in state)


def test_fourier_state_bins_start_ordinal_and_the_policy_trains_with_them():
    from fmvla.policy.model import FourierBinEmbedding

    torch.manual_seed(0)
    emb = FourierBinEmbedding(256, 64)
    e = emb(torch.arange(256))
    near, far = (e[100] - e[101]).norm(), (e[100] - e[228]).norm()
    assert near < 0.2 * far  # neighbours start close; a free table would put them as far apart as any two bins
    table = torch.nn.Embedding(256, 64)
    assert (table.weight[100] - table.weight[101]).norm() > 0.5 * (table.weight[100] - table.weight[228]).norm()
    policy = _policy({"name": "none"}, seed=0)
    policy.cfg.state_bin_embedding = "fourier"
    from fmvla.modules.pi05.config import backbone_preset
    from fmvla.policy.model import VLAPolicy

    policy = VLAPolicy(policy.cfg, backbone_preset("sim")).train()
    assert isinstance(policy.state_embed, FourierBinEmbedding)
    _open_gates(policy)  # at zero init the expert ignores the prefix, so no gradient would reach it
    loss, _ = policy.loss(_batch())
    loss.backward()
    assert torch.isfinite(loss) and policy.state_embed.proj.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="state_bin_embedding"):
        from fmvla.policy.config import PolicyConfig
        PolicyConfig.from_dict({"state_bin_embedding": "onehot"})


def test_memory_tokens_follow_the_actions_which_keep_their_positions_and_are_read_from_the_front(
        tiny_vae_checkpoints):
    memory = _memories(tiny_vae_checkpoints)["fm_vae"]
    base, model = _policy({}), _policy(memory, _vae_for(memory))
    batch = _batch()
    _, p_mask = model.embed_prefix(batch, train=False)
    front, back = model.context_tokens(batch)
    assert front is None and back.shape[1] == model.memory.num_tokens + 1  # K memory + 1 state-window token
    pos_mem, n_front = model.suffix_layout(front, back, p_mask)
    pos_none, _ = base.suffix_layout(None, None, p_mask)
    H = model.cfg.horizon
    assert n_front == 0 and torch.equal(pos_mem[:, :H], pos_none)
    assert torch.equal(pos_mem[:, H:], pos_none[:, -1:] + 1 + torch.arange(back.shape[1]))

    seen = {}
    model.joint.register_forward_hook(lambda m, i, o: seen.__setitem__("suffix", o[1]))
    model.action_out_proj.register_forward_hook(lambda m, i, o: seen.__setitem__("read", i[0]))
    x_t = torch.randn(2, H, 32)
    prefix, _ = model.embed_prefix(batch, train=False)
    model.velocity(x_t, torch.full((2,), 0.5), front, back, p_mask, prefix=prefix)
    assert seen["suffix"].shape[1] == H + back.shape[1]
    torch.testing.assert_close(seen["read"], seen["suffix"][:, :H], atol=0, rtol=0)

    ta = _policy({"name": "ta_vla", "force_window": True})
    front, back = ta.context_tokens(batch)
    pos_ta, n_front = ta.suffix_layout(front, back, p_mask)
    assert n_front == 1 and back is None and torch.equal(pos_ta[:, 1:], pos_none + 1)  # the TA token comes first


def _randomize_memory_projections(model, seed=4):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.startswith(("memory.proj", "state_window_proj")):
                p.copy_(torch.randn(p.shape, generator=g) * 0.5)


def test_cached_memory_is_one_pass_the_euler_steps_read_and_inference_equals_training(tiny_vae_checkpoints):
    memories = _memories(tiny_vae_checkpoints)
    model = _policy(memories["fm_vae_cached"], _vae_for(memories["fm_vae_cached"]))
    paper = _policy(memories["fm_vae"], _vae_for(memories["fm_vae"]))
    assert not _copy_shared(model, paper)  # the option adds no parameters: the same weights, the paper's layout
    for m in (model, paper):
        _open_gates(m), _randomize_memory_projections(m)
    batch = _batch()
    H = model.cfg.horizon
    x_t, t = torch.randn(2, H, 32, generator=torch.Generator().manual_seed(6)), torch.full((2,), 0.4)

    with torch.no_grad():
        # training: prefix + memory in one pass; inference: the prefix's cache, then the memory pass over it
        prefix, p_mask = model.embed_prefix(batch, train=False)
        front, back = model.context_tokens(batch)
        cache = model.cache_memory(front, back, p_mask, prefix=prefix)
        trained = model.velocity(x_t, t, front, None, p_mask, kv_cache=cache)
        p_mask2, prefix_cache = model.prefix_cache(batch)
        cache2 = model.cache_memory(front, back, p_mask2, cache=prefix_cache)
        served = model.velocity(x_t, t, front, None, p_mask2, kv_cache=cache2)
    torch.testing.assert_close(served, trained, atol=1e-5, rtol=0)
    loss, _ = model.train().loss(batch)
    loss.backward()
    assert torch.isfinite(loss) and model.memory.proj.weight.grad.abs().sum() > 0  # the memory is trained
    model.eval()

    # one call: the prefix, one pass of the 9 memory tokens at the positions after the actions, then 10 Euler
    # steps of the H action tokens alone
    calls = []
    hook = model.joint.register_forward_hook(lambda m, args, kwargs, out: calls.append((args, kwargs)),
                                             with_kwargs=True)
    noise = torch.randn(2, H, 32, generator=torch.Generator().manual_seed(5))
    actions = model.sample_actions(batch, noise=noise)
    hook.remove()
    suffix_lengths = [None if a[1] is None else a[1].shape[1] for a, _ in calls]
    assert suffix_lengths == [None, back.shape[1]] + [H] * model.cfg.flow_steps
    (_, _, _, memory_pos), _ = calls[1]
    joint_pos, _ = paper.suffix_layout(None, back, p_mask)
    assert torch.equal(memory_pos, joint_pos[:, H:])  # the memory tokens keep the paper's positions
    conds = [kw.get("cond") for _, kw in calls]
    assert conds[0] is None  # the prefix stream has no time condition
    torch.testing.assert_close(conds[1], model.time_condition(torch.zeros(2)), atol=0, rtol=0)  # memory: t = 0
    steps = model.cfg.flow_steps
    for i, cond in enumerate(conds[2:]):  # the Euler steps' own t, from 1 down, as euler_sample computes it
        torch.testing.assert_close(cond, model.time_condition(torch.full((2,), 1.0 + i * (-1.0 / steps))),
                                   atol=0, rtol=0)

    # a different model from the paper's joint attention, and the memory content still steers the actions
    other = dict(batch, force_history=torch.randn_like(batch["force_history"]) * 3)
    assert (actions - paper.sample_actions(batch, noise=noise)).abs().max() > 1e-5
    assert (actions - model.sample_actions(other, noise=noise)).abs().max() > 1e-5


def test_memory_attention_config_errors_name_the_field():
    from fmvla.policy.config import PolicyConfig

    with pytest.raises(ValueError, match="memory.attention: 'lazy'"):
        PolicyConfig.from_dict({"memory": {"attention": "lazy"}})
    with pytest.raises(ValueError, match="attention=cached needs memory tokens"):
        PolicyConfig.from_dict({"memory": {"name": "none", "attention": "cached"}})


def test_cached_memory_trains_and_the_loaded_policy_acts(tiny_dataset, tiny_vae_checkpoints, buttons_env_kwargs,
                                                         tmp_path):
    from fmvla.policy.runtime import load_policy
    from fmvla.tasks.registry import make_env

    cfg = stage2_config("fm_vla", tiny_dataset[0], tiny_vae_checkpoints, tmp_path, "memory.attention=cached",
                        "trainer.max_steps=2", "data.steps_per_epoch=2")
    result = run_training(cfg)
    assert np.isfinite(result["metrics"]["valid/loss"])
    policy = load_policy(result["last_checkpoint"])
    assert policy.model.cached_memory  # recorded in the checkpoint
    env = make_env("buttons", **dict(buttons_env_kwargs, cameras=[]))
    chunk = policy.act(env.reset(seed=3))
    assert chunk.shape == (30, 14) and np.isfinite(chunk).all()
    env.close()


def test_pi_mem_with_one_frame_equals_none_and_history_matters_with_five():
    base = _policy({}, obs="rgb")
    one = _policy({"name": "pi_mem", "visual_frames": 1}, obs="rgb")
    five = _policy({"name": "pi_mem", "visual_frames": 5}, obs="rgb")
    assert not _copy_shared(base, one) and not _copy_shared(base, five)  # no new parameters at all
    _open_gates(base), _open_gates(one), _open_gates(five)
    batch = _batch()
    noise = torch.randn(2, 30, 32, generator=torch.Generator().manual_seed(5))
    hist = dict(batch, images=batch["images"][:, None])  # (B, F=1, V, 3, h, w)
    torch.testing.assert_close(one.sample_actions(hist, noise=noise), base.sample_actions(batch, noise=noise),
                               atol=0, rtol=0)
    g = torch.Generator().manual_seed(9)
    past = torch.rand(2, 4, 3, 3, 64, 64, generator=g) * 2 - 1
    five_a = dict(batch, images=torch.cat([past, batch["images"][:, None]], 1))
    five_b = dict(batch, images=torch.cat([-past, batch["images"][:, None]], 1))
    assert not torch.allclose(five.sample_actions(five_a, noise=noise), five.sample_actions(five_b, noise=noise))


def test_flow_matching_learns_a_bimodal_2d_distribution():
    from fmvla.modules.flow_matching import euler_sample, interpolate, sample_time

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 128), torch.nn.SiLU(), torch.nn.Linear(128, 128), torch.nn.SiLU(),
                              torch.nn.Linear(128, 2))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)

    def data(n):  # two modes at (+-1, 0.5 * sign), std 0.05
        s = torch.randint(0, 2, (n, 1)).float() * 2 - 1
        return torch.cat([s, 0.5 * s], 1) + 0.05 * torch.randn(n, 2)

    for _ in range(1500):
        x = data(256)
        t = sample_time(256)
        x_t, u = interpolate(x, torch.randn_like(x), t)
        loss = (net(torch.cat([x_t, t[:, None]], 1)) - u).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    samples = euler_sample(lambda x, t: net(torch.cat([x, t[:, None]], 1)), torch.randn(2000, 2), 10)
    right = samples[:, 0] > 0
    assert 0.35 < right.float().mean() < 0.65  # both modes, balanced
    for mask, sign in ((right, 1.0), (~right, -1.0)):  # each sample lands near its mode
        centre = torch.tensor([sign, 0.5 * sign])
        assert (samples[mask] - centre).norm(dim=1).median() < 0.15
    t = sample_time(20000)
    assert t.min() >= 0.001 and t.max() <= 1.0 and 0.55 < t.mean() < 0.65  # Beta(1.5, 1): mean 0.6


# ----------------------------------------------------------------------------- checkpoint -> policy -> env
@pytest.fixture(scope="module")
def trained_fm_vla(tiny_dataset, tiny_vae_checkpoints, tmp_path_factory):
    out = tmp_path_factory.mktemp("fm_vla")
    cfg = stage2_config("fm_vla", tiny_dataset[0], tiny_vae_checkpoints, out, "trainer.max_steps=3",
                        "data.steps_per_epoch=3")
    return run_training(cfg)["last_checkpoint"]


def _replayed_obs(path, demo="demo_0"):
    """The observations a policy would have received, step by step, rebuilt from a stored demo."""
    with h5py.File(path, "r") as f:
        g = f["data"][demo]
        idx = g["wrench/obs_index"][()]
        wrench = g["wrench/right"][()]
        joint, objects, eef = g["obs/joint_state"][()], g["obs/object_state"][()], g["obs/eef_pose"][()]
        instruction = g.attrs["instruction"]
    for t in range(len(idx)):
        lo = idx[t - 1] + 1 if t else 0
        yield {"joint_state": joint[t], "object_state": objects[t], "eef_pose": eef[t], "instruction": instruction,
               "wrench_new": {"right": wrench[lo: idx[t] + 1], "left": np.zeros((idx[t] + 1 - lo, 6))}}


def _training_items(policy, path, demo="demo_0"):
    """Step t of `demo` -> the training item (no augmentation) built with the policy's own windows and
    normalisers: what the online policy must reproduce at that step."""
    from fmvla.data.vla_dataset import VLAWindowDataset, WindowConfig, normalizers_from_state_dict

    meta = policy.meta["data_meta"]
    ds = VLAWindowDataset([path], "train", WindowConfig(**meta["window"]),
                          normalizers_from_state_dict(meta["normalizers"]), train=False)
    index = next(i for i, d in enumerate(ds.demos) if d.name == demo)
    start = int(ds._ends[index - 1]) if index else 0
    return lambda t: ds[start + t]


def test_online_policy_sees_exactly_the_training_windows(trained_fm_vla, tiny_dataset):
    from fmvla.policy.runtime import load_policy

    policy = load_policy(trained_fm_vla)
    item_at = _training_items(policy, tiny_dataset[0])
    vae = policy.model.memory.encoder
    for t, obs in enumerate(_replayed_obs(tiny_dataset[0])):
        policy.observe(obs)
        if t not in (0, 1, 37, 150):
            continue
        online, item = policy._batch(obs["instruction"]), item_at(t)
        torch.testing.assert_close(online["state"][0], item["state"], atol=1e-6, rtol=0)
        torch.testing.assert_close(online["state_window"][0], item["state_window"], atol=1e-6, rtol=0)
        torch.testing.assert_close(online["object_state"][0], item["object_state"], atol=1e-6, rtol=0)
        offline_latent = vae.encode_frames(item["force_history"][None])[0]
        torch.testing.assert_close(online["memory_latent"][0], offline_latent, atol=1e-5, rtol=0)


@pytest.mark.parametrize("frames_per_step", [1, 3])
def test_online_gru_policy_streams_the_summary_of_the_training_history(frames_per_step, tiny_dataset,
                                                                       tiny_vae_checkpoints, tmp_path):
    from fmvla.modules.memory_encoders import StreamingGRU
    from fmvla.policy.runtime import load_policy

    cfg = stage2_config("fm_gru", tiny_dataset[0], tiny_vae_checkpoints, tmp_path, "trainer.max_steps=2",
                        "data.steps_per_epoch=2", f"memory.gru_frames_per_step={frames_per_step}")
    policy = load_policy(run_training(cfg)["last_checkpoint"])
    assert isinstance(policy._memory.stream, StreamingGRU)  # the GRU is advanced per step, not re-run over the history
    assert policy.model.memory.encoder.frames_per_step == frames_per_step  # from the checkpoint's config
    item_at = _training_items(policy, tiny_dataset[0])
    gru = policy.model.memory.encoder
    for t, obs in enumerate(_replayed_obs(tiny_dataset[0])):
        policy.observe(obs)
        if t in (0, 37, 150):
            history = item_at(t)["force_history"][None]
            offline = gru(history, torch.ones(history.shape[:2], dtype=torch.bool))[0]
            torch.testing.assert_close(policy._batch(obs["instruction"])["memory_latent"][0], offline,
                                       atol=1e-5, rtol=0)


def test_fourier_features_of_the_lowdim_values_and_bad_band_counts():
    from fmvla.policy.config import PolicyConfig
    from fmvla.policy.model import FourierFeatures

    x = torch.tensor([[0.0, 0.25, -1.0]])
    out = FourierFeatures(2)(x)
    angles = torch.pi * torch.tensor([0.0, 0.0, 0.25, 0.5, -1.0, -2.0])  # value-major, octaves pi and 2 pi
    torch.testing.assert_close(out, torch.cat([x, angles.sin()[None], angles.cos()[None]], -1))
    assert FourierFeatures(2).out_dim(3) == out.shape[-1] == 15
    for bad in (-1, 13, 2.5):
        with pytest.raises(ValueError, match="lowdim_fourier_bands"):
            PolicyConfig(obs="lowdim", lowdim_fourier_bands=bad)


def test_hand_relative_rot6d_near_field_lowdim_trains_and_the_online_policy_builds_the_same_features(tiny_dataset,
                                                                                          tiny_vae_checkpoints, tmp_path):
    from fmvla.policy.runtime import load_policy

    cfg = stage2_config("pi05", tiny_dataset[0], tiny_vae_checkpoints, tmp_path, "obs.hand_relative=true",
                        "obs.hand_relative_near_mm=25", "obs.rotation=rot6d", "obs.rot6d_scale=fitted",
                        "model.policy.lowdim_fourier_bands=3", "trainer.max_steps=2", "data.steps_per_epoch=2")
    policy = load_policy(run_training(cfg)["last_checkpoint"])
    assert policy.window["lowdim_hand_relative"] is True and policy.window["lowdim_rotation"] == "rot6d"
    assert policy.window["rot6d_scale"] == "fitted" and policy.window["lowdim_near_mm"] == 25.0
    with h5py.File(tiny_dataset[0], "r") as f:
        objects = f["data/demo_0/obs/object_state"].shape[1] // 7
    # [pos, 6D rotation] per object and hand, + each object's offset from both hands, + their near-field values
    assert policy.cfg.lowdim_dim == 9 * objects + 18 + 12 * objects
    # the token reads each value and its sines and cosines at 3 octaves
    assert policy.cfg.lowdim_fourier_bands == 3 and policy.model.lowdim_proj.in_features == 7 * policy.cfg.lowdim_dim
    item_at = _training_items(policy, tiny_dataset[0])
    for t, obs in enumerate(_replayed_obs(tiny_dataset[0])):
        policy.observe(obs)
        if t in (0, 37, 150):
            torch.testing.assert_close(policy._batch(obs["instruction"])["object_state"][0], item_at(t)["object_state"],
                                       atol=1e-6, rtol=0)
    assert np.isfinite(policy.act(obs)).all()


def test_word_tokens_and_one_continuous_state_token_train_and_the_loaded_policy_uses_them(tiny_dataset,
                                                                                      tiny_vae_checkpoints, tmp_path):
    from fmvla.modules.pi05.tokenizer import WordTokenizer
    from fmvla.policy.runtime import load_policy

    cfg = stage2_config("pi05", tiny_dataset[0], tiny_vae_checkpoints, tmp_path, "backbone.tokenizer=words",
                        "model.policy.state_tokens=continuous", "trainer.max_steps=2", "data.steps_per_epoch=2")
    result = run_training(cfg)
    policy = load_policy(result["last_checkpoint"])
    # the training log counts passes over the training frames: 2 steps of batch 2
    frames = policy.meta["data_meta"]["train_frames"]
    assert frames > 100 and result["metrics"]["train/frame_epochs"] == pytest.approx(2 * 2 / frames)
    assert isinstance(policy.model.tokenizer, WordTokenizer)
    assert policy.model.joint.lm_embed.num_embeddings == WordTokenizer().vocab_size
    obs = next(iter(_replayed_obs(tiny_dataset[0])))
    policy.observe(obs)
    batch = policy._batch(obs["instruction"])
    tokens, mask = policy.model.embed_prefix(batch, train=False)
    words = len(obs["instruction"].replace(".", " .").split())
    assert tokens.shape[1] == int(mask.sum()) == 1 + (1 + words) + 1  # object state, BOS + words, the state
    assert np.isfinite(policy.act(obs)).all()


@pytest.mark.parametrize("action_repr", ["chunk_relative", "chunk_absolute"])
def test_goal_chunks_train_and_the_loaded_policy_acts_through_the_same_conversion(
        tiny_dataset, tiny_vae_checkpoints, buttons_env_kwargs, tmp_path, action_repr):
    from fmvla.data.action_repr import chunk_origin, hand_positions, to_env_action
    from fmvla.eval.runner import evaluate
    from fmvla.policy.runtime import load_policy
    from fmvla.tasks.registry import make_env

    cfg = stage2_config("pi05", tiny_dataset[0], tiny_vae_checkpoints, tmp_path, f"data.action_repr={action_repr}",
                        "trainer.max_steps=2", "data.steps_per_epoch=2")
    ckpt = run_training(cfg)["last_checkpoint"]
    policy = load_policy(ckpt)
    assert policy.action_repr == action_repr and policy.window["action_repr"] == action_repr
    env = make_env("buttons", **dict(buttons_env_kwargs, cameras=[]))
    obs = env.reset(seed=123)
    policy.reset()
    chunk = policy.act(obs)
    origin = chunk_origin(action_repr, hand_positions(obs["eef_pose"]))
    np.testing.assert_array_equal(policy.chunk_start, origin)
    for row in chunk[:4]:
        action = policy.env_action(row, obs)
        np.testing.assert_array_equal(action, to_env_action(row, origin, hand_positions(obs["eef_pose"])))
        assert np.abs(action).max() <= 1.0
        obs, _, done, _ = env.step(action)
        policy.observe(obs)
    _check_ensembled_goal_chunks(ckpt, env, policy)
    _check_hold_latch(ckpt, env)
    _check_gripper_hold(ckpt, env)
    _check_unstick(ckpt, env)
    env.close()
    if action_repr == "chunk_absolute":  # the evaluation runs the same policy.env_action: once is enough
        return
    metrics = evaluate(ckpt, out_dir=tmp_path / "eval", trials={1: 1}, workers=1, videos=0, max_episode_s=2,
                       progress=False, temporal_ensemble=0.01, sample_temperature=0.0, gripper_temperature=1.0)
    assert metrics["trials"] == 1 and not any(r.startswith(("policy_error", "env_error"))
                                              for r in metrics["failure_reasons"])
    assert metrics["temporal_ensemble"] == 0.01 and metrics["sample_temperature"] == 0.0
    assert metrics["gripper_temperature"] == 1.0
    for temperatures in ({"sample_temperature": 0.5}, {"gripper_temperature": 1.0}):
        with pytest.raises(ValueError, match="the server samples the chunks"):
            evaluate(ckpt, out_dir=tmp_path / "eval2", trials={1: 1}, policy_server="ws://127.0.0.1:1", **temperatures)
    with pytest.raises(ValueError, match="the server ensembles"):
        evaluate(ckpt, out_dir=tmp_path / "eval2", trials={1: 1}, policy_server="ws://127.0.0.1:1",
                 temporal_ensemble=0.01)


def test_dual_goal_chunks_train_and_the_loaded_policy_executes_the_half_the_hold_rule_picks(
        tiny_dataset, tiny_vae_checkpoints, buttons_env_kwargs, tmp_path, serving):
    from fmvla.data.action_repr import hand_positions, select_dual, to_env_action
    from fmvla.data.vla_dataset import denormalize_actions
    from fmvla.eval.runner import evaluate
    from fmvla.policy.runtime import load_policy
    from fmvla.serve.client import RemotePolicy
    from fmvla.tasks.registry import make_env

    cfg = stage2_config("pi05", tiny_dataset[0], tiny_vae_checkpoints, tmp_path, "data.action_repr=chunk_dual",
                        "data.dual_hold_mm=4.0", "model.policy.horizon=8", "trainer.max_steps=2",
                        "data.steps_per_epoch=2")
    ckpt = run_training(cfg)["last_checkpoint"]
    policy = load_policy(ckpt)
    assert policy.action_repr == "chunk_dual" and policy.cfg.action_dim == 20  # both halves are predicted
    assert policy.window["dual_hold_mm"] == 4.0 and policy.dual_hold_m == pytest.approx(0.004)
    env = make_env("buttons", **dict(buttons_env_kwargs, cameras=[]))
    obs = env.reset(seed=123)
    policy.reset()
    policy.observe(obs)
    noise = torch.randn(1, 8, policy.model.target_dim, generator=torch.Generator().manual_seed(3))
    instruction = str(obs["instruction"])
    with torch.no_grad():
        raw = denormalize_actions(policy.model.sample_actions(policy._batch(instruction), noise=noise)[0]
                                  .numpy().astype(np.float64), policy.norms)
    assert raw.shape == (8, 20)
    hands = hand_positions(obs["eef_pose"])
    for hold_m, held in ((0.0, False), (10.0, True)):  # the threshold picks the half
        policy.dual_hold_m = hold_m
        chunk = policy.predict(instruction, noise=noise)
        want, origin, _ = select_dual(raw, hands, hold_m)
        np.testing.assert_allclose(chunk, want, atol=1e-9)
        np.testing.assert_array_equal(policy.chunk_start, origin)
        np.testing.assert_array_equal(policy.env_action(chunk[0], obs), to_env_action(chunk[0], origin, hands))
        assert bool((policy.chunk_start == 0).all()) is (not held)  # relative goals: from the hands
    assert policy.hold_fraction == 0.5
    with serving(ckpt) as server:  # the server sends the half it executes, with that half's origin
        remote, local = RemotePolicy(server["url"], seed=11), load_policy(ckpt)
        local.reset()
        got = remote.act(obs)
        local.observe(obs)
        gen = torch.Generator().manual_seed(11)
        want = local.predict(instruction, noise=torch.randn(1, 8, local.model.target_dim, generator=gen))
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
        np.testing.assert_allclose(remote.env_action(got[0], obs), local.env_action(want[0], obs), rtol=0, atol=1e-6)
    env.close()
    metrics = evaluate(ckpt, out_dir=tmp_path / "eval", trials={1: 1}, workers=1, videos=0, max_episode_s=1,
                       execute_steps=3, progress=False, hold_latch_mm=5.0, gripper_hold_s=0.5, unstick_s=0.5)
    assert metrics["trials"] == 1 and not any(r.startswith(("policy_error", "env_error"))
                                              for r in metrics["failure_reasons"])
    assert metrics["hold_latch_mm"] == 5.0 and metrics["gripper_hold_s"] == 0.5 and metrics["unstick_s"] == 0.5
    record = json.loads((tmp_path / "eval" / "trials.jsonl").read_text().splitlines()[0])
    assert 0.0 <= record["hold_fraction"] <= 1.0 and 0.0 <= record["latched_fraction"] <= 1.0
    assert 0.0 <= record["gripper_held_fraction"] <= 1.0 and 0.0 <= record["unstuck_fraction"] <= 1.0
    with pytest.raises(ValueError, match="unstick_s with policy_server"):
        evaluate(ckpt, out_dir=tmp_path / "eval2", trials={1: 1}, policy_server="ws://127.0.0.1:1", unstick_s=2.0)
    with pytest.raises(ValueError, match="unstick_s=0"):
        evaluate(ckpt, out_dir=tmp_path / "eval2", trials={1: 1}, unstick_s=0)
    with pytest.raises(ValueError, match="gripper_hold_s with policy_server"):
        evaluate(ckpt, out_dir=tmp_path / "eval2", trials={1: 1}, execute_steps=3, policy_server="ws://127.0.0.1:1",
                 gripper_hold_s=0.5)
    with pytest.raises(ValueError, match="gripper_hold_s='soon'"):
        evaluate(ckpt, out_dir=tmp_path / "eval2", trials={1: 1}, gripper_hold_s="soon")
    with pytest.raises(ValueError, match="hold_latch_mm with policy_server"):
        evaluate(ckpt, out_dir=tmp_path / "eval2", trials={1: 1}, execute_steps=3, policy_server="ws://127.0.0.1:1",
                 hold_latch_mm=5.0)


def _check_unstick(ckpt, env):
    """unstick_s: at temperature 0 the policy re-plans from the noise's mean while the hands move; once they
    have held still for the setting, a re-plan is the temperature-1 chunk from the same noise, until they move."""
    from fmvla.policy.runtime import load_policy

    stuck, cold, warm = (load_policy(ckpt, sample_temperature=0.0, unstick_s=0.1),  # 0.1 s: 2 steps at 20 Hz
                         load_policy(ckpt, sample_temperature=0.0), load_policy(ckpt))
    obs = env.reset(seed=321)
    for policy in (stuck, cold, warm):
        policy.reset()
    noise = torch.randn(1, cold.cfg.horizon, cold.model.target_dim, generator=torch.Generator().manual_seed(5))
    sampled = []
    for step in range(4):  # the same observation again and again: hands that do not move
        for policy in (stuck, cold, warm):
            policy.observe(obs)
        got = stuck.predict(obs["instruction"], noise=noise)
        want = (warm if step >= 2 else cold).predict(obs["instruction"], noise=noise)
        np.testing.assert_array_equal(got, want)
        sampled.append(not np.array_equal(got, cold.predict(obs["instruction"], noise=noise)))
    assert sampled == [False, False, True, True] and stuck.unstuck_fraction == 0.5
    moved = dict(obs, eef_pose=np.asarray(obs["eef_pose"]) + np.r_[0.02, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0])
    stuck.observe(moved)  # the right hand 2 cm away: no longer still, back to the noise's mean
    cold.observe(moved)
    np.testing.assert_array_equal(stuck.predict(obs["instruction"], noise=noise),
                                  cold.predict(obs["instruction"], noise=noise))
    assert cold.unstuck_fraction is None
    with pytest.raises(ValueError, match="unstick_s=-1"):
        load_policy(ckpt, unstick_s=-1)


def _check_gripper_hold(ckpt, env):
    """gripper_hold_s: each chunk is the plain policy's from the same noise, but a gripper whose executed command
    changed keeps it over the hold: with a hold longer than the episode, each gripper's executed command changes
    sign at most once (the first command is no change); with a hold of one step the chunks are the plain ones."""
    from fmvla.policy.runtime import load_policy
    from fmvla.shapes import ACTION_GRIPPER_DIMS

    grippers = list(ACTION_GRIPPER_DIMS)
    for hold_s, forever in ((1e3, True), (1e-6, False)):
        plain, held = load_policy(ckpt), load_policy(ckpt, gripper_hold_s=hold_s)
        obs = env.reset(seed=321)
        plain.reset()
        held.reset()
        executed, planned = [], []  # the gripper commands of the rows that ran, held and plain
        for plan in range(4):
            noise = torch.randn(1, plain.cfg.horizon, plain.model.target_dim,
                                generator=torch.Generator().manual_seed(plan))
            plain.observe(obs)
            held.observe(obs)
            want, got = plain.predict(obs["instruction"], noise=noise), held.predict(obs["instruction"], noise=noise)
            np.testing.assert_array_equal(np.delete(got, grippers, 1), np.delete(want, grippers, 1))
            agrees = np.sign(want[:, grippers]) == np.sign(got[:, grippers])  # those rows keep their own command
            np.testing.assert_array_equal(got[:, grippers][agrees], want[:, grippers][agrees])
            if not forever:
                np.testing.assert_array_equal(got, want)
            executed.append(got[:3, grippers])
            planned.append(want[:3, grippers])
            for k in range(3):
                obs, *_ = env.step(held.env_action(got[k], obs))
                if k < 2:
                    plain.observe(obs)
                    held.observe(obs)
        changes = lambda rows: (np.diff(np.sign(np.concatenate(rows)), axis=0) != 0).sum(0)  # noqa: E731
        assert changes(planned).max() > 1  # the plain policy's rows flip a gripper more than once: work to do
        if forever:
            assert changes(executed).max() <= 1
            assert 0.0 < held.gripper_held_fraction <= 1.0
        else:
            assert held.gripper_held_fraction == 0.0
    assert load_policy(ckpt).gripper_held_fraction is None
    with pytest.raises(ValueError, match="gripper_hold_s=-1"):
        load_policy(ckpt, gripper_hold_s=-1)


def _check_hold_latch(ckpt, env):
    """hold_latch_mm: a still chunk starts at the goal of the row executed last; a moving one keeps its origin."""
    from fmvla.data.action_repr import chunk_origin, hand_positions, row_positions
    from fmvla.policy.runtime import check_hold_latch, load_policy

    for latch_mm, latches in ((1e6, True), (1e-9, False)):  # every chunk is still / none is
        policy = load_policy(ckpt, hold_latch_mm=latch_mm)
        obs = env.reset(seed=321)
        policy.reset()
        first = policy.act(obs)
        np.testing.assert_array_equal(policy.chunk_start,
                                      chunk_origin(policy.action_repr, hand_positions(obs["eef_pose"])))
        for k in range(3):
            obs, *_ = env.step(policy.env_action(first[k], obs))
            if k < 2:
                policy.observe(obs)
        last_goal = policy.chunk_start + row_positions(first[2])  # the goal the third row commanded
        second = policy.act(obs)
        start_goal = policy.chunk_start + row_positions(second[0])
        if latches:
            np.testing.assert_allclose(start_goal, last_goal, atol=1e-12)
        else:
            np.testing.assert_array_equal(policy.chunk_start,
                                          chunk_origin(policy.action_repr, hand_positions(obs["eef_pose"])))
        assert policy.latched_fraction == (0.5 if latches else 0.0)  # the first chunk has no goal to start from
    with pytest.raises(ValueError, match="not position goals"):
        check_hold_latch(5.0, "delta", None)
    with pytest.raises(ValueError, match="temporal_ensemble"):
        load_policy(ckpt, temporal_ensemble=0.01, hold_latch_mm=5.0)
    with pytest.raises(ValueError, match="distance > 0"):
        load_policy(ckpt, hold_latch_mm=float("nan"))


def _check_ensembled_goal_chunks(ckpt, env, plain):
    """With temporal ensembling the second chunk's goals are, in the world frame, the weighted means of both
    chunks' goals for the steps they share; chunk_relative origins differ between the two chunks."""
    from fmvla.data.action_repr import shift_positions
    from fmvla.policy.runtime import load_policy

    m, replan = 0.1, 3
    ensembled = load_policy(ckpt, temporal_ensemble=m)
    assert ensembled.temporal_ensemble == m and plain.temporal_ensemble is None
    H = plain.cfg.horizon
    noises = [torch.randn(1, H, plain.model.target_dim, generator=torch.Generator().manual_seed(s)) for s in (5, 6)]
    obs = env.reset(seed=321)
    plain.reset()
    ensembled.reset()
    raw, origins = [], []
    for i, noise in enumerate(noises):
        for p in (plain, ensembled):
            p.observe(obs)
        raw.append(plain.predict(obs["instruction"], noise=noise))
        origins.append(plain.chunk_start)
        out = ensembled.predict(obs["instruction"], noise=noise)
        np.testing.assert_array_equal(ensembled.chunk_start, plain.chunk_start)
        if i == 0:
            np.testing.assert_allclose(out, raw[0], rtol=0, atol=1e-12)  # nothing to average with yet
            for k in range(replan):
                obs, _, _, _ = env.step(plain.env_action(raw[0][k], obs))
                if k < replan - 1:  # the last obs of a chunk goes in through the next predict
                    for p in (plain, ensembled):
                        p.observe(obs)
    first, second = (shift_positions(c, o) for c, o in zip(raw, origins))
    w = np.exp(-m * replan)
    expected = np.concatenate([(first[replan:] + w * second[: H - replan]) / (1 + w), second[H - replan:]])
    np.testing.assert_allclose(shift_positions(out, origins[1]), expected, rtol=1e-9, atol=1e-12)


def test_checkpoint_load_policy_act_in_the_real_env(trained_fm_vla, buttons_env_kwargs):
    from fmvla.policy.runtime import load_policy
    from fmvla.tasks.registry import make_env

    policy = load_policy(trained_fm_vla)
    assert policy.task == "buttons" and policy.model.memory.num_tokens == 8
    env = make_env("buttons", **dict(buttons_env_kwargs, cameras=[]))
    obs = env.reset(seed=123)
    policy.reset()
    chunk = policy.act(obs)
    assert chunk.shape == (30, 14) and np.isfinite(chunk).all() and np.abs(chunk).max() <= 1.0
    for a in chunk[:5]:  # execute part of the chunk, observing every step, then re-plan
        obs, _, done, _ = env.step(a)
        policy.observe(obs)
    again = policy.predict(obs["instruction"])
    assert again.shape == (30, 14) and np.isfinite(again).all()
    env.close()


def test_resuming_continues_keeps_the_first_log_and_reads_an_older_vae_config(trained_fm_vla, tiny_dataset,
                                                                             tiny_vae_checkpoints, tmp_path):
    from fmvla.modules.history_encoder import CheckpointError

    run = tmp_path / "run"
    first = stage2_config("fm_vla", tiny_dataset[0], tiny_vae_checkpoints, run, "trainer.max_steps=2",
                          "data.steps_per_epoch=2")
    run_training(first)
    resumed = stage2_config("fm_vla", tiny_dataset[0], tiny_vae_checkpoints, run, f"ckpt_path={trained_fm_vla}",
                            "trainer.max_steps=5", "data.steps_per_epoch=2")
    assert run_training(resumed)["global_step"] == 5  # continued from the checkpoint's 3 steps
    logs = sorted((run / "csv").glob("version_*/metrics.csv"))
    assert len(logs) == 2 and all(log.stat().st_size > 0 for log in logs)  # the first run's log survives
    # a checkpoint written before `fourier_spacing` existed reads as linear bands (the dataclass default),
    # which this log-band VAE is not: the error names the field instead of an empty difference
    ckpt = torch.load(trained_fm_vla, map_location="cpu", weights_only=False)
    ckpt["fmvla_policy"]["vae_net"].pop("fourier_spacing")
    older = tmp_path / "older.ckpt"
    torch.save(ckpt, older)
    cfg = stage2_config("fm_vla", tiny_dataset[0], tiny_vae_checkpoints, tmp_path / "again", f"ckpt_path={older}",
                        "trainer.max_steps=5")
    with pytest.raises(CheckpointError, match="fourier_spacing"):
        run_training(cfg)


def test_checkpoint_and_config_mismatches_get_clear_errors(trained_fm_vla, tiny_dataset, tiny_vae_checkpoints,
                                                           tmp_path):
    from fmvla.data.store import DatasetError
    from fmvla.modules.history_encoder import CheckpointError
    from fmvla.policy.runtime import load_policy

    with pytest.raises(CheckpointError, match="not a Stage-2 policy"):
        load_policy(tiny_vae_checkpoints["force"])
    # resuming a Stage-2 run with a VAE of another K
    other_k = tmp_path / "k4"
    cfg = compose_train_config(["+experiment=vae_stage1_cpu", f"data.files=[{tiny_dataset[0]}]", "logger=csv",
                                "publish_to=null", "data.num_workers=0", "data.batch_size=2", "trainer.max_steps=1",
                                "data.steps_per_epoch=1", "model.net.width=32", "model.net.self_blocks=1",
                                "model.net.latent_dim=8", "model.net.num_latents=4"], other_k)
    k4 = run_training(cfg)["last_checkpoint"]
    cfg = stage2_config("fm_vla", tiny_dataset[0], {**tiny_vae_checkpoints, "force": k4}, tmp_path / "resume",
                        f"ckpt_path={trained_fm_vla}", "trainer.max_steps=5")
    with pytest.raises(CheckpointError, match="K=4.*K=8|K=8.*K=4"):
        run_training(cfg)
    # a force variant on data without the wrench stream
    broken = tmp_path / "no_wrench.hdf5"
    shutil.copy(tiny_dataset[0], broken)
    with h5py.File(broken, "a") as f:
        del f["data/demo_0/wrench/right"]
    cfg = stage2_config("fm_vla", broken, tiny_vae_checkpoints, tmp_path / "nowrench")
    with pytest.raises(DatasetError, match="demo_0.*wrench/right"):
        run_training(cfg)


# ----------------------------------------------------------------------------- the diagnostic oracle
def test_event_oracle_reads_the_true_count_offline_and_online(tiny_dataset, tiny_vae_checkpoints, buttons_env_kwargs,
                                                              tmp_path):
    from fmvla.policy.runtime import load_policy
    from fmvla.tasks.registry import make_env

    overrides = ["task=buttons", "obs=lowdim", *SMALL, f"data.files=[{tiny_dataset[0]}]"]
    cfg = compose_train_config(["+experiment=diagnostic/event_oracle", *overrides, "trainer.max_steps=2",
                                "data.steps_per_epoch=2"], tmp_path)
    assert cfg.row == "event_oracle" and cfg.memory.encoder == "count"
    result = run_training(cfg)
    assert np.isfinite(result["metrics"]["train/loss"])

    # the token is a one-hot of the clipped total count; -1 (an event kind of another task) counts as none
    model = _policy({"name": "event_oracle", "long_history": "events", "encoder": "count", "max_events": 2})
    _open_gates(model)
    with torch.no_grad():
        model.memory.proj.weight.normal_(0, 0.5)
    noise = torch.randn(2, 30, 32, generator=torch.Generator().manual_seed(5))

    def actions(counts):
        batch = _batch()
        batch["events_so_far"] = {"click": torch.tensor(counts)}
        return model.sample_actions(batch, noise=noise)

    torch.testing.assert_close(actions([2, 0]), actions([7, -1]), atol=0, rtol=0)
    assert not torch.allclose(actions([0, 0])[0], actions([1, 0])[0])

    # online: the env's observation carries the count, the policy reads it, and says so when it is missing
    policy = load_policy(result["last_checkpoint"])
    env = make_env("buttons", **dict(buttons_env_kwargs, cameras=[]))
    obs = env.reset(seed=123)
    assert obs["events_so_far"] == {"click": 0}
    policy.reset()
    chunk = policy.act(obs)
    assert chunk.shape == (30, 14) and np.isfinite(chunk).all()
    assert policy._batch(obs["instruction"])["events_so_far"]["click"].tolist() == [0]
    env.close()
    del obs["events_so_far"]
    with pytest.raises(ValueError, match="events_so_far"):
        policy.act(obs)


def test_memory_config_rejects_a_count_encoder_on_another_history():
    from fmvla.policy.config import MemoryConfig

    with pytest.raises(ValueError, match="count encoder"):
        MemoryConfig(name="x", long_history="force", encoder="count")
    with pytest.raises(ValueError, match="count encoder"):
        MemoryConfig(name="x", long_history="events", encoder="gru")


def test_stage2_pads_histories_as_the_frozen_vae_was_trained(trained_fm_vla, tiny_vae_checkpoints):
    from fmvla.data.vla_dataset import WindowConfig
    from fmvla.lit.vla_datamodule import vae_prepad
    from fmvla.modules.history_encoder import load_history_encoder
    from fmvla.policy.runtime import load_policy

    vae = load_history_encoder(tiny_vae_checkpoints["force"])
    assert vae.pipeline["prepad_max_frames"] == 50  # tiny Stage 1 (conftest: data.prepad_max=50)
    # the run was configured with data.prepad_max_frames=30 (SMALL): the VAE's value wins and is recorded
    assert load_policy(trained_fm_vla).window["prepad_max_frames"] == 50
    older = {k: v for k, v in vae.pipeline.items() if not k.startswith("prepad")}  # a checkpoint from before
    window = WindowConfig(prepad_max_frames=30)
    assert vae_prepad(window, older, "old.ckpt").prepad_max_frames == 30
    assert vae_prepad(window, vae.pipeline, "new.ckpt").prepad_max_frames == 50


def test_prompts_are_padded_to_the_batch_longest_and_padding_does_not_change_the_actions():
    torch.manual_seed(0)
    model = _policy({"name": "sw", "state_window": True}).eval()
    _open_gates(model)
    batch = _batch(B=2)
    short, long_ = "Press twice.", "Wipe the bowl three rounds, then put the sponge down beside it."
    batch["instruction"] = [short, long_]
    alone = {k: (v[:1] if isinstance(v, torch.Tensor) else v[:1]) for k, v in batch.items()}
    prefix, mask = model.embed_prefix(alone, train=False)
    assert mask.shape[1] == prefix.shape[1] and int(mask.sum()) == mask.shape[1]  # no padding at all alone
    _, pair_mask = model.embed_prefix(batch, train=False)
    assert pair_mask.shape[1] == 1 + (1 + len(long_)) + 16 < 1 + model.cfg.max_text_tokens + 16
    noise = torch.randn(2, model.cfg.horizon, model.target_dim, generator=torch.Generator().manual_seed(5))
    together = model.sample_actions(batch, noise=noise)[0]  # the short prompt padded to the long one
    on_its_own = model.sample_actions(alone, noise=noise[:1])[0]
    torch.testing.assert_close(together, on_its_own, atol=1e-5, rtol=1e-5)


def test_lowdim_pi_mem_tokens_are_the_observations_with_a_temporal_embedding_zero_at_now():
    """pi-MEM on low-dim observations (the CPU presets): the F frames are F prefix tokens, lowdim_proj of each
    plus the fixed temporal embedding, which is zero at the current frame (whose token is pi0.5's); the past
    changes the actions, and an input of the wrong shape is refused by name."""
    from fmvla.modules.pi05.siglip import temporal_embedding

    base = _policy({})
    five = _policy({"name": "pi_mem", "visual_frames": 5})
    assert not _copy_shared(base, five)  # no new parameters at all
    _open_gates(base), _open_gates(five)
    batch = _batch()
    past = torch.randn(2, 4, 7, generator=torch.Generator().manual_seed(9))
    hist = dict(batch, object_state=torch.cat([past, batch["object_state"][:, None]], 1))  # (B, F=5, D)
    with torch.no_grad():
        tokens, mask = five.embed_prefix(hist, train=False)
        base_tokens, _ = base.embed_prefix(batch, train=False)
        expected = five.lowdim_proj(hist["object_state"]) + temporal_embedding(5, tokens.shape[-1])
    torch.testing.assert_close(tokens[:, :5], expected)
    torch.testing.assert_close(tokens[:, 4], base_tokens[:, 0])  # now: pi0.5's token (to float rounding)
    assert tokens.shape[1] == base_tokens.shape[1] + 4 and mask[:, :5].all()
    assert not torch.allclose(expected[:, 0], five.lowdim_proj(past[:, 0]))  # the past frames are marked
    noise = torch.randn(2, 30, 32, generator=torch.Generator().manual_seed(5))
    other = dict(batch, object_state=torch.cat([-past, batch["object_state"][:, None]], 1))
    assert not torch.allclose(five.sample_actions(hist, noise=noise), five.sample_actions(other, noise=noise))
    with pytest.raises(ValueError, match=r"object_state: expected shape \(2, 5, 7\)"):
        five.embed_prefix(batch, train=False)  # one frame given to a five-frame policy


def test_lowdim_pi_mem_trains_and_the_loaded_policy_acts_on_its_observation_history(tiny_dataset, buttons_env_kwargs,
                                                                                     tmp_path):
    from fmvla.policy.runtime import load_policy
    from fmvla.tasks.registry import make_env

    cfg = compose_train_config(["+experiment=paper/pi_mem", "task=buttons", "obs=lowdim", *SMALL,
                                f"data.files=[{tiny_dataset[0]}]", "trainer.max_steps=2", "data.steps_per_epoch=2"],
                               tmp_path)
    result = run_training(cfg)
    assert np.isfinite(result["metrics"]["valid/loss"])
    policy = load_policy(result["last_checkpoint"])
    assert policy.cfg.obs == "lowdim" and policy.cfg.memory.visual_frames == 5
    env = make_env("buttons", **dict(buttons_env_kwargs, cameras=[]))
    obs = env.reset(seed=3)
    chunk = policy.act(obs)
    for k in range(40):  # 2 s: the observation history now holds past frames at the 1.5-s stride
        obs, *_ = env.step(policy.env_action(chunk[k % 10], obs))
        policy.observe(obs)
        if k % 10 == 9:
            chunk = policy.predict(str(obs["instruction"]))
    assert chunk.shape == (30, 14) and np.isfinite(chunk).all()
    env.close()
