"""The Stage-1 -> Stage-2 contract: a frozen VAE's recorded pipeline (a typed HistoryPipeline) decides how
Stage 2 makes that VAE's histories, so a VAE trained at another rate or EMA gets frames at its own."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from conftest import tiny_stage1_overrides

from fmvla.config import compose_train_config
from fmvla.data.wrench_pipeline import HistoryPipeline


@pytest.fixture(scope="module")
def vae_at_25hz(tiny_dataset, tmp_path_factory):
    from fmvla.training import run_training

    cfg = compose_train_config(["+experiment=vae_stage1_cpu", *tiny_stage1_overrides(
        tiny_dataset[0], "data.steps_per_epoch=2", "trainer.max_steps=2", "model.decode_frames=16", "data.rate=25",
        "data.ema_alpha=0.5")], tmp_path_factory.mktemp("vae25"))
    return run_training(cfg)["last_checkpoint"]


def test_a_vae_trained_at_25_hz_gets_stage2_histories_at_25_hz(vae_at_25hz, tiny_dataset):
    from fmvla.lit.vla_datamodule import VLADataModule
    from fmvla.modules.history_encoder import load_history_encoder

    vae = load_history_encoder(vae_at_25hz)
    assert isinstance(vae.pipeline, HistoryPipeline)
    assert (vae.pipeline.rate, vae.pipeline.ema_alpha, vae.pipeline.stream) == (25.0, 0.5, "wrench")
    memory = {"name": "fm_vae", "long_history": "force", "encoder": "vae", "vae_checkpoint": vae_at_25hz,
              "state_window": True}
    dm = VLADataModule(memory=memory, obs="lowdim", files=[tiny_dataset[0]], prepad_max_frames=30, batch_size=2)
    dm.setup()
    # the configured 30 Hz / alpha 0.3 defaults gave way to the VAE's recorded pipeline
    assert (dm.window.history_rate, dm.window.ema_alpha, dm.window.arms) == (25.0, 0.5, ("right",))
    assert dm.data_meta()["window"]["history_rate"] == 25.0  # what the online policy will use
    ds = dm.valid_set  # no pre-pad outside training
    d_idx, t = ds.locate(len(ds) // 2)
    demo = ds.demos[d_idx]
    with h5py.File(demo.path, "r") as f:
        g = f["data"][demo.name]
        raw = g["wrench/right"][()].astype(np.float64)[: int(g["wrench/obs_index"][t]) + 1]
    expected = vae.process(raw, demo.task)  # the frozen encoder's own chain: 25 Hz, alpha 0.5, its normaliser
    item = ds[len(ds) // 2]
    assert len(expected) == int(np.floor((len(raw) - 1) * 25 / 100 + 1e-9)) + 1  # 25 Hz frames, not 30
    np.testing.assert_allclose(item["force_history"].numpy(), expected, atol=1e-5)


def test_a_vae_over_the_wrong_stream_is_refused_by_name(vae_at_25hz):
    from fmvla.data.vla_dataset import WindowConfig
    from fmvla.lit.vla_datamodule import vae_window
    from fmvla.modules.history_encoder import load_history_encoder

    pipeline = load_history_encoder(vae_at_25hz).pipeline
    with pytest.raises(ValueError, match="a VAE over the wrench stream, but memory.long_history=joint_state"):
        vae_window(WindowConfig(), pipeline, "joint_state", "force.ckpt")


def test_the_pipeline_reads_as_its_stored_dict_and_rejects_what_it_cannot_use(vae_at_25hz):
    from fmvla.modules.history_encoder import load_history_encoder

    pipeline = load_history_encoder(vae_at_25hz).pipeline
    stored = pipeline.to_dict()
    assert HistoryPipeline.from_dict(stored) == pipeline and pipeline["rate"] == 25.0 and dict(pipeline) == stored
    assert "task_normalizers" not in stored  # absent, as in checkpoints from before the key existed
    older = {k: v for k, v in stored.items() if not k.startswith("prepad")}
    assert HistoryPipeline.from_dict(older).prepad_max_frames is None
    with pytest.raises(ValueError, match=r"x.ckpt pipeline: missing HistoryPipeline fields \['rate'\]"):
        HistoryPipeline.from_dict({k: v for k, v in stored.items() if k != "rate"}, "x.ckpt pipeline")
    with pytest.raises(ValueError, match=r"unknown keys \['hz'\]"):
        HistoryPipeline.from_dict(dict(stored, hz=3))
    with pytest.raises(ValueError, match="pipeline.ema_alpha must be in"):
        HistoryPipeline.from_dict(dict(stored, ema_alpha=0.0))
