"""Stage 1 end to end on a real (tiny) dataset: Hydra experiments -> Lightning fit -> checkpoint -> encode."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import torch
from conftest import tiny_stage1_overrides

from fmvla.config import compose_train_config
from fmvla.modules.history_encoder import CheckpointError, load_history_encoder
from fmvla.training import run_training


def _overrides(tiny_path, *extra):
    return [o for o in tiny_stage1_overrides(tiny_path, *extra) if not o.startswith("model.net.")]


@pytest.mark.parametrize("experiment", ["vae_stage1", "state_vae_stage1"])
def test_fast_dev_run_of_the_paper_experiments(experiment, tiny_dataset, tmp_path):
    """The paper-size recipe (width 384, 10 self blocks, bf16) runs one train + valid batch."""
    path, _ = tiny_dataset
    cfg = compose_train_config([f"+experiment={experiment}", *_overrides(path), "trainer.fast_dev_run=true"],
                               tmp_path)
    assert cfg.model.net.width == 384 and cfg.model.net.self_blocks == 10 and cfg.data.batch_size == 2
    assert cfg.trainer.precision == "bf16-mixed" and cfg.trainer.max_steps == 100000
    result = run_training(cfg)
    assert result["global_step"] == 1
    assert np.isfinite(result["metrics"]["train/recon"]) and np.isfinite(result["metrics"]["valid/recon"])


def test_cpu_preset_trains_checkpoints_and_encodes_from_the_checkpoint_alone(tiny_dataset, tmp_path):
    path, _ = tiny_dataset
    cfg = compose_train_config(["+experiment=vae_stage1_cpu", *tiny_stage1_overrides(path),
                                "model.net.num_latents=4", "data.steps_per_epoch=3", "trainer.max_steps=6",
                                "model.decode_frames=16"], tmp_path)
    result = run_training(cfg)
    assert result["global_step"] == 6
    ckpt = result["last_checkpoint"]
    assert ckpt and (tmp_path / "checkpoints" / "last.ckpt").is_file()
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["global_step"] == 6
    # the tiny demos click: the event-window scores are logged next to the whole-history recon
    assert np.isfinite(metrics["metrics"]["valid/event_recon_explained"])
    assert metrics["metrics"]["valid/event_recon_mse"] >= 0
    assert sorted(p.name for p in (tmp_path / "plots").glob("*.png")) == ["recon_step0000003.png",
                                                                          "recon_step0000006.png"]

    enc = load_history_encoder(ckpt)
    assert not enc.training and not any(p.requires_grad for p in enc.parameters())
    enc.train()  # a training Stage-2 policy calls train(): the frozen encoder must stay in eval mode
    assert not enc.vae.training
    with h5py.File(path, "r") as f:
        raw = f["data/demo_0/wrench/right"][()]
    mu = enc.encode(raw)
    assert mu.shape == (4, 8) and torch.isfinite(mu).all()

    # the checkpoint's normaliser is the training split's, and encode == the module's own encoder
    from fmvla.lit.vae_module import HistoryVAEModule

    module = HistoryVAEModule.load_from_checkpoint(ckpt).eval()
    frames = torch.from_numpy(enc.process(raw)).float()[None]
    with torch.no_grad():
        ref, _ = module.vae.encode(frames)
    torch.testing.assert_close(mu, ref[0], atol=1e-6, rtol=0)
    assert enc.pipeline["tasks"] == ["buttons"] and enc.pipeline["in_rate"] == 100.0
    assert len(enc.pipeline["normalizer"]["q01"]) == 6

    # bad input names the problem
    bad = raw.copy()
    bad[7, 2] = np.nan
    with pytest.raises(ValueError, match="sample 7"):
        enc.encode(bad)
    with pytest.raises(ValueError, match=r"\(T, 6\)"):
        enc.encode(raw[:, :5])
    with pytest.raises(ValueError, match="empty"):
        enc.encode(raw[:0])


def test_a_shorter_run_never_silently_replaces_the_published_encoder(tiny_dataset, tmp_path, capsys):
    """A 3-step smoke run of vae_stage1* used to overwrite checkpoints/force_vae.ckpt, the encoder every
    Stage-2 row reads."""
    path, _ = tiny_dataset
    published = tmp_path / "checkpoints" / "force_vae.ckpt"

    def train(steps, *extra):
        cfg = compose_train_config(["+experiment=vae_stage1_cpu", *tiny_stage1_overrides(path), "model.decode_frames=16",
                                    f"trainer.max_steps={steps}", "data.steps_per_epoch=2",
                                    f"publish_to={published}", *extra], tmp_path / f"run{steps}{len(extra)}")
        return run_training(cfg)

    first = train(4)
    assert first["published"] == str(published) and not first["replaced"]
    longer = published.read_bytes()
    smoke = train(2)
    assert smoke["published"] is None and "trained 4 steps and this run trained 2" in smoke["publish_skipped"]
    assert published.read_bytes() == longer  # untouched
    assert "publish_to: not published" in capsys.readouterr().out
    forced = train(2, "publish_force=true")
    assert forced["published"] == str(published) and forced["replaced"]
    assert torch.load(published, weights_only=False)["global_step"] == 2
    kept = forced["kept_as"]
    assert kept and torch.load(kept, weights_only=False)["global_step"] == 4  # the replaced one is kept
    assert f"the checkpoint it replaced is kept as {kept}" in capsys.readouterr().out


def test_cpu_preset_is_capped_at_15_minutes_and_a_time_stopped_run_still_publishes(tiny_dataset, tmp_path):
    """The CPU preset's budget is a step count with a wall-time cap; stopping on the cap must leave a
    published, loadable encoder exactly as stopping on max_steps does."""
    path, _ = tiny_dataset
    preset = compose_train_config(["+experiment=vae_stage1_cpu", *tiny_stage1_overrides(path)], tmp_path / "p")
    assert preset.trainer.max_steps == 8000 and preset.trainer.max_time == "00:00:15:00"

    published = tmp_path / "published" / "vae.ckpt"
    cfg = compose_train_config(["+experiment=vae_stage1_cpu", *tiny_stage1_overrides(path),
                                "model.net.num_latents=4", "data.steps_per_epoch=5", "model.decode_frames=16",
                                "trainer.max_steps=1000000", "trainer.max_time=00:00:00:03",
                                f"publish_to={published}"], tmp_path / "run")
    result = run_training(cfg)
    assert 0 < result["global_step"] < 1000000  # stopped by the clock, not by the step budget
    assert result["published"] == str(published) and published.is_file()
    assert load_history_encoder(published).encode(np.zeros((50, 6), np.float32)).shape[0] == 4


def test_checkpoint_errors_name_the_file(tmp_path):
    missing = tmp_path / "nope.ckpt"
    with pytest.raises(CheckpointError, match="nope.ckpt does not exist"):
        load_history_encoder(missing)
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.ckpt is unreadable"):
        load_history_encoder(junk)
    other = tmp_path / "other.ckpt"
    torch.save({"state_dict": {}}, other)
    with pytest.raises(CheckpointError, match="not a Stage-1 history VAE"):
        load_history_encoder(other)


def test_missing_dataset_file_says_how_to_make_it(tmp_path):
    cfg = compose_train_config(["+experiment=vae_stage1_cpu", f"paths.data_dir={tmp_path}"], tmp_path)
    with pytest.raises(FileNotFoundError, match=r"buttons.hdf5 does not exist.*generate.py task=buttons"):
        run_training(cfg)


def test_unknown_config_key_is_named(tmp_path, tiny_dataset):
    path, _ = tiny_dataset
    cfg = compose_train_config(["+experiment=vae_stage1_cpu", *_overrides(path), "+model.net.widht=3"], tmp_path)
    with pytest.raises(ValueError, match="model.net: unknown keys \\['widht'\\]"):
        run_training(cfg)


def test_random_query_index_stays_inside_each_items_valid_frames():
    from fmvla.lit.vae_module import random_query_index

    mask = torch.zeros(3, 50, dtype=torch.bool)
    for b, n in enumerate([1, 17, 50]):
        mask[b, :n] = True
    idx = random_query_index(mask, 400, torch.Generator().manual_seed(0))
    assert idx.shape == (3, 400)
    assert idx[0].max() == 0 and idx[1].max() == 16 and idx[2].max() == 49 and idx.min() == 0
    assert len(torch.unique(idx[2])) > 40  # spread over the whole valid range


def test_contact_queries_draw_the_contact_frames_and_their_weights_keep_the_full_mse():
    from fmvla.lit.vae_module import contact_query_index

    frames = torch.zeros(2, 200, 6)
    frames[:, :, 2] = 0.3  # a constant baseline the running median removes
    frames[0, :, 0] = torch.linspace(-0.2, 0.2, 200)  # a slow drift it follows
    frames[0, 100:110, 2] += 2.0  # one contact: 10 of 150 valid frames
    mask = torch.zeros(2, 200, dtype=torch.bool)
    mask[0, :150] = True
    mask[1, :40] = True  # item 1 is flat: its draws fall back to uniform
    gen = torch.Generator().manual_seed(0)
    index, weight = contact_query_index(frames, mask, 4000, 0.5, generator=gen)
    assert index.shape == weight.shape == (2, 4000)
    assert index[0].max() < 150 and index[1].max() < 40
    in_contact = ((index[0] >= 100) & (index[0] < 110)).float().mean()
    assert 0.5 < in_contact < 0.6  # half drawn on the contact + its uniform share (10/150 of the other half)
    assert torch.allclose(weight[1], torch.ones(4000))
    # the self-normalised importance-weighted mean of any per-frame error equals its mean over valid frames
    err = torch.rand(2, 200, generator=gen)
    err[0, 100:110] += 5.0
    est = (torch.gather(err, 1, index) * weight).sum(1) / weight.sum(1)
    exact = (err * mask).sum(1) / mask.sum(1)
    assert torch.allclose(est, exact, rtol=0.05)
    uniform_draws = torch.gather(err[0:1], 1, torch.randint(0, 150, (1, 4000), generator=gen))
    assert abs(est[0] - exact[0]) < 3 * uniform_draws.std() / 4000 ** 0.5
    _, ones = contact_query_index(frames, mask, 8, 0.5, unbiased=False)
    assert torch.equal(ones, torch.ones(2, 8))
    with pytest.raises(ValueError, match="decode_contact_share"):
        contact_query_index(frames, mask, 8, 1.5)


def test_stage1_trains_with_contact_queries(tiny_dataset, tmp_path):
    path, _ = tiny_dataset
    cfg = compose_train_config(["+experiment=vae_stage1_cpu", *tiny_stage1_overrides(path), "model.net.num_latents=4",
                                "data.steps_per_epoch=2", "trainer.max_steps=2", "model.decode_frames=16",
                                "model.decode_contact_share=0.5"], tmp_path)
    result = run_training(cfg)
    assert result["global_step"] == 2 and np.isfinite(result["metrics"]["train/recon"])


def test_the_lr_schedule_warms_up_holds_and_decays_to_zero_over_its_last_fraction():
    from fmvla.lit.schedules import adamw_with_warmup

    param = torch.nn.Parameter(torch.zeros(1))
    sched = adamw_with_warmup([param], lr=1.0, warmup_steps=10, total_steps=100, decay_fraction=0.2)["lr_scheduler"]
    factor = sched["scheduler"].lr_lambdas[0]
    assert [factor(s) for s in (0, 9, 50, 79)] == [0.1, 1.0, 1.0, 1.0]
    assert factor(80) == 1.0 and factor(90) == pytest.approx(0.5) and factor(99) == pytest.approx(0.05)
    assert factor(100) == 0.0
    constant = adamw_with_warmup([param], lr=1.0, warmup_steps=10)["lr_scheduler"]["scheduler"].lr_lambdas[0]
    assert constant(10_000) == 1.0  # the paper's: no decay
    with pytest.raises(ValueError, match="needs trainer.max_steps"):
        adamw_with_warmup([param], lr=1.0, warmup_steps=10, total_steps=-1, decay_fraction=0.2)


def test_fused_adamw_steps_as_the_loop_implementation_and_only_full_precision_runs_use_it():
    from fmvla.lit.schedules import adamw_with_warmup

    torch.manual_seed(0)
    weights = [torch.randn(5, 3), torch.randn(7)]
    runs = {}
    for name in ("fused", "loop"):
        params = [torch.nn.Parameter(w.clone()) for w in weights]
        opt = (adamw_with_warmup(params, lr=0.1, weight_decay=0.01, warmup_steps=0, fused=True)["optimizer"] if name == "fused"
               else torch.optim.AdamW(params, lr=0.1, betas=(0.9, 0.95), weight_decay=0.01, foreach=False))
        gen = torch.Generator().manual_seed(1)
        for _ in range(5):
            for p in params:
                p.grad = torch.randn(p.shape, generator=gen)
            opt.step()
        runs[name] = (opt, params)
    assert runs["fused"][0].defaults["fused"] is True
    assert not adamw_with_warmup(weights[:1], lr=0.1)["optimizer"].defaults["fused"]  # only when asked
    # mixed precision clips gradients through Lightning's unscaling, which refuses a fused optimizer
    from types import SimpleNamespace

    from fmvla.lit.schedules import fused_adamw_fits
    assert fused_adamw_fits(SimpleNamespace(precision="32-true"))
    assert not fused_adamw_fits(SimpleNamespace(precision="bf16-mixed"))
    for fused, loop in zip(runs["fused"][1], runs["loop"][1]):
        torch.testing.assert_close(fused, loop)
        assert not torch.equal(fused, torch.zeros_like(fused))


def test_a_stage1_run_with_lr_decay_ends_at_zero_lr(tiny_dataset, tmp_path):
    path, _ = tiny_dataset
    cfg = compose_train_config(["+experiment=vae_stage1_cpu", *tiny_stage1_overrides(path), "model.net.num_latents=4",
                                "data.steps_per_epoch=2", "trainer.max_steps=4", "model.decode_frames=16",
                                "model.warmup_steps=1", "model.lr_decay_fraction=0.5"], tmp_path)
    result = run_training(cfg)
    ckpt = torch.load(result["last_checkpoint"], map_location="cpu", weights_only=False)
    assert ckpt["global_step"] == 4
    assert ckpt["lr_schedulers"][0]["_last_lr"] == [0.0]


def test_event_window_scores_tell_a_drawn_contact_from_a_baseline():
    from dataclasses import dataclass

    from fmvla.lit.recon_metrics import event_recon_scores, event_windows

    @dataclass
    class Ex:
        frames: np.ndarray
        event_frames: np.ndarray

    t = np.arange(300)
    x = np.full((300, 2), -0.8)
    x[:, 0] += 1.2 * np.exp(-0.5 * ((t - 100) / 4.0) ** 2)  # a press at frame 100
    ex = Ex(x, np.array([95]))
    assert event_windows(300, [95], 30.0).sum() == 6 + 24 and event_windows(300, [95], 30.0)[89:119].all()
    exact = event_recon_scores([ex], [x], 30.0)
    flat = event_recon_scores([ex], [np.full_like(x, -0.8)], 30.0)
    half = x.copy()
    half[:, 0] = -0.8 + (x[:, 0] + 0.8) / 2
    assert exact["event_recon_explained"] == pytest.approx(1.0) and exact["event_recon_mse"] == 0
    assert flat["event_recon_explained"] == pytest.approx(0.0, abs=1e-9)
    assert event_recon_scores([ex], [half], 30.0)["event_recon_explained"] == pytest.approx(0.75, abs=1e-6)
    assert event_recon_scores([Ex(x, np.array([], dtype=int))], [x], 30.0) == {}


def _louder_copy(path, tmp_path, task="cups", gain=5.0):
    """The tiny buttons dataset relabelled as another task with every wrench sample `gain` times larger:
    a task whose forces span a wider range than buttons'."""
    import shutil

    out = tmp_path / f"{task}.hdf5"
    shutil.copyfile(path, out)
    with h5py.File(out, "r+") as f:
        f["data"].attrs["task"] = task
        for demo in f["data"]:
            for arm in ("right", "left"):
                f[f"data/{demo}/wrench/{arm}"][...] *= gain
    return out


def test_per_task_normalisation_gives_each_task_its_own_scale_through_stage1_and_stage2(tiny_dataset, tmp_path):
    from fmvla.lit.history_datamodule import HistoryDataModule
    from fmvla.lit.vla_datamodule import VLADataModule

    path, _ = tiny_dataset
    loud = _louder_copy(path, tmp_path)
    kw = dict(files=[str(path), str(loud)], num_workers=0, batch_size=2, prepad_max=0, whole_prob=1.0)
    pooled, per_task = HistoryDataModule(**kw), HistoryDataModule(**kw, normalize_per_task=True)
    pooled.setup(), per_task.setup()
    # a quantile normaliser cancels a constant gain: with per-task stats the loud copy's items equal the
    # originals'; with one pooled normaliser the quiet task is squashed next to the loud one
    valid = per_task.val_dataloader().dataset
    quiet = [i for i, h in enumerate(valid.histories) if h.task == "buttons"]
    louds = [i for i, h in enumerate(valid.histories) if h.task == "cups"]
    torch.testing.assert_close(valid[louds[0]], valid[quiet[0]], atol=1e-5, rtol=1e-5)
    p_valid = pooled.val_dataloader().dataset
    torch.testing.assert_close(5.0 * p_valid[quiet[0]].std(0), p_valid[louds[0]].std(0), atol=1e-4, rtol=1e-4)
    assert "task_normalizers" not in pooled.pipeline()  # the paper's pooled stats stay the default
    assert sorted(per_task.pipeline()["task_normalizers"]) == ["buttons", "cups"]

    # Stage 1 with it: the checkpoint carries both, encode needs the task, Stage 2 picks its task's stats
    cfg = compose_train_config(["+experiment=vae_stage1_cpu", *tiny_stage1_overrides(path),
                                f"data.files=[{path},{loud}]", "data.normalize_per_task=true",
                                "data.steps_per_epoch=2", "trainer.max_steps=2", "model.decode_frames=16"], tmp_path)
    enc = load_history_encoder(run_training(cfg)["last_checkpoint"])
    with h5py.File(path, "r") as f:
        raw = f["data/demo_0/wrench/right"][()]
    torch.testing.assert_close(enc.encode(raw * 5.0, "cups"), enc.encode(raw, "buttons"), atol=1e-4, rtol=1e-4)
    with pytest.raises(ValueError, match="per-task normalisation on \\['buttons', 'cups'\\].*'wipe'"):
        enc.encode(raw, "wipe")
    with pytest.raises(ValueError, match="no statistics for task None"):
        enc.process(raw)
    vae_ckpt = tmp_path / "checkpoints" / "last.ckpt"
    memory = {"name": "fm_vae", "encoder": "vae", "long_history": "force", "vae_checkpoint": str(vae_ckpt)}
    stage2 = VLADataModule(memory=memory, obs="lowdim", cameras=[], files=[str(loud)], num_workers=0,
                           prepad_max_frames=0)
    stage2.setup()
    np.testing.assert_allclose(stage2.normalizers["wrench"].q99, enc.task_normalizers["cups"].q99)
    both = VLADataModule(memory=memory, obs="lowdim", cameras=[], files=[str(path), str(loud)], num_workers=0)
    with pytest.raises(ValueError, match="normalises per task.*\\['buttons', 'cups'\\]"):
        both.setup()


def test_soft_clip_travels_from_stage1_into_the_encoder_and_stage2(tiny_dataset, tmp_path):
    from fmvla.lit.vla_datamodule import VLADataModule

    path, _ = tiny_dataset
    loud = _louder_copy(path, tmp_path, gain=40.0)  # its contact peaks far beyond the pooled q99
    cfg = compose_train_config(["+experiment=vae_stage1_cpu", *tiny_stage1_overrides(path),
                                f"data.files=[{path},{loud}]", "data.soft_clip=2.0", "data.steps_per_epoch=2",
                                "trainer.max_steps=2", "model.decode_frames=16"], tmp_path)
    enc = load_history_encoder(run_training(cfg)["last_checkpoint"])
    assert enc.pipeline["normalizer"]["soft_clip"] == 2.0
    with h5py.File(loud, "r") as f:
        raw = f["data/demo_0/wrench/right"][()]
    frames = enc.process(raw)
    linear = 2.0 * (enc.pipeline.process(raw) - enc.normalizer._centre()) / enc.normalizer._scale()
    assert np.abs(linear).max() > 3.0 and np.abs(frames).max() < 2.0  # the peaks bounded, not cut off
    np.testing.assert_allclose(frames, 2.0 * np.tanh(linear / 2.0))
    memory = {"name": "fm_vae", "encoder": "vae", "long_history": "force",
              "vae_checkpoint": str(tmp_path / "checkpoints" / "last.ckpt")}
    stage2 = VLADataModule(memory=memory, obs="lowdim", cameras=[], files=[str(loud)], num_workers=0,
                           prepad_max_frames=0)
    stage2.setup()
    assert stage2.normalizers["wrench"].soft_clip == 2.0  # Stage 2 and the online policy normalise the same way


def test_last_checkpoint_is_the_latest_step_even_when_the_best_is_older(tiny_dataset, tmp_path):
    """A run resumed from last.ckpt continues where it stopped, not from its best validation (Lightning 2.6
    alone rewrites last.ckpt only with a new best). With lr 0 every validation ties, so the first stays the best."""
    path, _ = tiny_dataset
    cfg = compose_train_config(["+experiment=vae_stage1_cpu", *tiny_stage1_overrides(path), "data.steps_per_epoch=2",
                                "trainer.max_steps=6", "model.decode_frames=16", "model.lr=0.0"], tmp_path)
    result = run_training(cfg)
    steps = {name: torch.load(result[f"{name}_checkpoint"], map_location="cpu", weights_only=False)["global_step"]
             for name in ("best", "last")}
    assert steps == {"best": 2, "last": 6}
