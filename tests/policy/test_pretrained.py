"""Stage 2 from a pre-trained pi0.5: a tiny random pi0.5 exported in LeRobot's pi05_base layout is loaded
through `backbone.pretrained`, trains, and its report and hash land in the checkpoint; bad files name the
tensor; the paper configs refuse to start without weights."""

from __future__ import annotations

import warnings

import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from fmvla.config import compose_train_config
from fmvla.modules.pi05.loader import CheckpointMismatchError, export_pi05_safetensors
from fmvla.policy.pretrained import FLOW_HEADS, BackboneOptions, check_weights_given, sha256
from fmvla.training import run_training

SMALL = ["+preset=sim", "obs=rgb", "logger=csv", "data.num_workers=0", "data.batch_size=2", "data.val_batch_size=2",
         "data.val_items=2", "evaluation.enabled=false", "model.policy.state_tokens=text",
         "model.policy.max_text_tokens=160"]


def _cfg(data, tmp_path, *extra):
    return compose_train_config(["+experiment=paper/pi05", "task=buttons", *SMALL, f"data.files=[{data}]", *extra],
                                tmp_path)


def _module(cfg):
    datamodule = instantiate(cfg.data)
    datamodule.setup("fit")
    run_config = OmegaConf.to_container(cfg, resolve=True)
    return instantiate(cfg.model, _partial_=True, _convert_="all")(run_config=run_config,
                                                                   **datamodule.model_kwargs()), datamodule


def _export(policy, path):
    return export_pi05_safetensors(path, policy.vision, policy.joint,
                                   extra={name: getattr(policy, name) for name in FLOW_HEADS})


@pytest.fixture(scope="module")
def exported(tiny_rgb_dataset, tmp_path_factory):
    """A random 'pre-trained' policy of the sim sizes and its weights file."""
    tmp = tmp_path_factory.mktemp("pi05")
    torch.manual_seed(123)
    source, datamodule = _module(_cfg(tiny_rgb_dataset, tmp))
    path = _export(source.policy, tmp / "model.safetensors")
    return source, datamodule, path


def test_loaded_weights_and_the_first_forward_equal_the_exported_model(exported, tiny_rgb_dataset, tmp_path):
    source, datamodule, path = exported
    torch.manual_seed(7)  # a different init: everything that matches must have come from the file
    module, _ = _module(_cfg(tiny_rgb_dataset, tmp_path, f"backbone.pretrained={path.parent}"))
    report = module.hparams["pretrained_report"]
    assert report["sha256"] == sha256(path) and report["loaded"] > 0
    assert report["new"] == []  # pi0.5's own row: every weight comes from the checkpoint (flow heads too)
    ours, theirs = module.policy.state_dict(), source.policy.state_dict()
    assert ours.keys() == theirs.keys()
    for name in ours:
        torch.testing.assert_close(ours[name], theirs[name], rtol=0, atol=0, msg=name)
    batch = next(iter(datamodule.val_dataloader()))
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    with torch.no_grad():
        torch.testing.assert_close(module.policy.eval().loss(batch, generator=gen())[0],
                                   source.policy.eval().loss(batch, generator=gen())[0], rtol=0, atol=0)


def test_stage2_trains_from_the_file_and_the_checkpoint_records_what_was_loaded(exported, tiny_rgb_dataset,
                                                                                tiny_vae_checkpoints, tmp_path):
    _, _, path = exported
    cfg = compose_train_config(["+experiment=paper/fm_vla", "task=buttons", *SMALL, f"data.files=[{tiny_rgb_dataset}]",
                                f"backbone.pretrained={path}", f"paths.force_vae_ckpt={tiny_vae_checkpoints['force']}",
                                "trainer.max_steps=2", "data.steps_per_epoch=2", "backbone.freeze_vision=true"],
                               tmp_path)
    result = run_training(cfg)
    ckpt = torch.load(result["last_checkpoint"], map_location="cpu", weights_only=False)
    report = ckpt["fmvla_policy"]["pretrained"]
    assert report["sha256"] == sha256(path) and report["path"] == str(path)
    # the memory rows' only new weights are their zero-initialised projectors
    assert report["new"] and all(n.startswith(("memory.", "state_window_proj.")) for n in report["new"])
    exported_vision = {k: v for k, v in exported[0].policy.state_dict().items() if k.startswith("vision.")}
    for name, value in exported_vision.items():  # frozen: still the file's weights after training
        torch.testing.assert_close(ckpt["state_dict"][f"policy.{name}"], value, rtol=0, atol=0, msg=name)


def test_a_missing_wrong_shape_or_other_size_file_names_the_problem(exported, tiny_rgb_dataset, tmp_path):
    _, _, path = exported
    with pytest.raises(FileNotFoundError, match="backbone.pretrained: .*nowhere.safetensors does not exist"):
        _module(_cfg(tiny_rgb_dataset, tmp_path, f"backbone.pretrained={tmp_path / 'nowhere.safetensors'}"))
    wider, _ = _module(_cfg(tiny_rgb_dataset, tmp_path, "backbone.expert.mlp_dim=384"))
    wrong = _export(wider.policy, tmp_path / "wider.safetensors")
    with pytest.raises(CheckpointMismatchError, match=r"different shape:\n.*gemma_expert.model.layers.0.mlp"):
        _module(_cfg(tiny_rgb_dataset, tmp_path, f"backbone.pretrained={wrong}"))
    deeper, _ = _module(_cfg(tiny_rgb_dataset, tmp_path, "backbone.lm.depth=5", "backbone.expert.depth=5"))
    other = _export(deeper.policy, tmp_path / "deeper.safetensors")
    with pytest.raises(CheckpointMismatchError, match=r"unexpected keys [^\n]*\n(.*\n)*.*language_model.layers.4"):
        _module(_cfg(tiny_rgb_dataset, tmp_path, f"backbone.pretrained={other}"))


def test_the_paper_recipe_refuses_to_start_without_weights(tmp_path):
    cfg = compose_train_config(["+experiment=paper/fm_vla", "task=buttons"], tmp_path)
    assert OmegaConf.is_missing(cfg.backbone, "pretrained")
    with pytest.raises(ValueError, match="backbone.pretrained is not set.*pi05_base.*tokenizer.model"):
        check_weights_given(BackboneOptions(pretrained="???", pretrained_expected=True))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_weights_given(BackboneOptions(pretrained=None, pretrained_expected=True))
    assert "from scratch" in str(caught[0].message)


def test_train_expert_only_freezes_the_vision_tower_and_the_language_model(tiny_rgb_dataset, tmp_path):
    module, _ = _module(_cfg(tiny_rgb_dataset, tmp_path, "backbone.train_expert_only=true"))
    trainable = {n for n, p in module.policy.named_parameters() if p.requires_grad}
    assert not any(n.startswith(("vision.", "joint.prefix_layers.", "joint.lm_embed.")) for n in trainable)
    assert any(n.startswith("joint.suffix_layers.") for n in trainable) and "action_out_proj.weight" in trainable


def test_a_sentencepiece_tokenizer_from_a_local_file_is_used_in_training_and_by_the_loaded_policy(
        tiny_rgb_dataset, tmp_path):
    import sentencepiece

    from fmvla.modules.pi05.tokenizer import SentencePieceTokenizer
    from fmvla.policy.runtime import load_policy

    corpus = tmp_path / "corpus.txt"
    corpus.write_text("\n".join(f"Task: Press the blue button {w}., State: {i} {i + 1};\nAction: "
                                for i in range(40) for w in ("once", "twice", "three times")))
    sentencepiece.SentencePieceTrainer.train(input=str(corpus), model_prefix=str(tmp_path / "sp"), vocab_size=60,
                                             bos_id=2, eos_id=1, pad_id=0, unk_id=3)
    cfg = _cfg(tiny_rgb_dataset, tmp_path, f"backbone.tokenizer={tmp_path / 'sp.model'}", "trainer.max_steps=1",
               "data.steps_per_epoch=1")
    ckpt = run_training(cfg)["last_checkpoint"]
    (tmp_path / "sp.model").unlink()  # the robot has only the checkpoint: it carries the tokenizer
    policy = load_policy(ckpt)
    assert isinstance(policy.model.tokenizer, SentencePieceTokenizer) and policy.model.tokenizer.vocab_size == 60
    ids, _ = policy.model.tokenizer.encode("Press the blue button twice.", 16)
    assert ids[0] == policy.model.tokenizer.bos_id and (ids > 3).sum() >= 3


def test_gradient_checkpointing_gives_the_same_loss_and_gradients(tiny_rgb_dataset, tmp_path):
    torch.manual_seed(0)
    module, datamodule = _module(_cfg(tiny_rgb_dataset, tmp_path, "backbone.gradient_checkpointing=true"))
    policy = module.policy.train()
    assert policy.joint.gradient_checkpointing
    batch = next(iter(datamodule.train_dataloader()))
    grads = {}
    for on in (True, False):
        policy.joint.gradient_checkpointing = on
        policy.zero_grad()
        torch.manual_seed(5)  # image dropout draws from the global stream
        loss = policy.loss(batch, generator=torch.Generator().manual_seed(3))[0]
        loss.backward()
        grads[on] = (loss.detach(), {n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None})
    torch.testing.assert_close(grads[True][0], grads[False][0], rtol=0, atol=0)
    assert grads[True][1].keys() == grads[False][1].keys() and len(grads[True][1]) > 10
    for name, g in grads[True][1].items():
        diff = (g - grads[False][1][name]).abs().max().item()
        assert diff <= 1e-4 * grads[False][1][name].abs().max().item() + 1e-8, (name, diff)


def test_the_out_of_memory_message_says_what_to_change():
    from fmvla.lit.vla_module import out_of_memory_message

    message = out_of_memory_message(32, {"vision": {}, "lm": {}, "expert": {}, "gradient_checkpointing": False})
    assert "a batch of 32 does not fit" in message and "data.batch_size (now 32" in message
    assert "backbone.gradient_checkpointing=true" in message and "backbone.train_expert_only=true" in message
