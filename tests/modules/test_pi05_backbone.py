"""The pi0.5 backbone: equivalence with transformers' SigLIP/Gemma, pi-MEM, KV cache, loader, tokenizers, configs."""

from __future__ import annotations

import pytest
import torch
import transformers
from omegaconf import OmegaConf
from safetensors.torch import load_file, save_file
from torch import nn

from fmvla.modules.pi05 import (
    AdaRMSNorm,
    ByteTokenizer,
    CheckpointMismatchError,
    GemmaConfig,
    JointTransformer,
    RMSNorm,
    SentencePieceTokenizer,
    VisionConfig,
    VisionTower,
    WordTokenizer,
    backbone_config,
    backbone_preset,
    export_pi05_safetensors,
    load_pi05_safetensors,
    temporal_embedding,
)
from fmvla.modules.pi05.config import BACKBONE_CONF_DIR
from fmvla.modules.pi05.loader import PWE

VISION = VisionConfig(image_size=32, patch_size=8, width=32, depth=4, heads=4, mlp_dim=64, temporal_every=2)
LM = GemmaConfig(width=64, depth=2, heads=4, kv_heads=2, head_dim=16, mlp_dim=128, vocab_size=100)
EXPERT = GemmaConfig(width=48, depth=2, heads=4, kv_heads=2, head_dim=16, mlp_dim=96)
COND = 48


def randomize(module: nn.Module, std: float = 0.2) -> nn.Module:
    """Random values everywhere (norm weights and adaRMS included) so every parameter is exercised."""
    torch.manual_seed(0)
    with torch.no_grad():
        for p in module.parameters():
            p.normal_(0.0, std)
    return module.eval()


def tiny_modules(vision_cfg: VisionConfig = VISION) -> tuple[VisionTower, JointTransformer]:
    return VisionTower(vision_cfg, LM.width).eval(), JointTransformer(LM, EXPERT, COND).eval()


def hf_gemma(cfg: GemmaConfig, vocab_size: int) -> transformers.GemmaModel:
    hf_cfg = transformers.GemmaConfig(vocab_size=vocab_size, hidden_size=cfg.width, intermediate_size=cfg.mlp_dim,
                                      num_hidden_layers=cfg.depth, num_attention_heads=cfg.heads,
                                      num_key_value_heads=cfg.kv_heads, head_dim=cfg.head_dim,
                                      rms_norm_eps=cfg.rms_eps, hidden_act="gelu_pytorch_tanh")
    hf_cfg._attn_implementation = "eager"
    return randomize(transformers.GemmaModel(hf_cfg))


def causal(B: int, L: int) -> torch.Tensor:
    return torch.ones(L, L, dtype=torch.bool).tril().expand(B, L, L)


def arange(B: int, L: int) -> torch.Tensor:
    return torch.arange(L).expand(B, L)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """Tiny random transformers models written as one LeRobot-layout checkpoint, in mixed key spellings."""
    siglip_cfg = transformers.SiglipVisionConfig(hidden_size=VISION.width, intermediate_size=VISION.mlp_dim,
                                                 num_hidden_layers=VISION.depth, num_attention_heads=VISION.heads,
                                                 image_size=VISION.image_size, patch_size=VISION.patch_size,
                                                 layer_norm_eps=VISION.layer_norm_eps, vision_use_head=False)
    siglip_cfg._attn_implementation = "eager"
    siglip = randomize(transformers.SiglipVisionModel(siglip_cfg))
    projector = randomize(nn.Linear(VISION.width, LM.width))
    lm = hf_gemma(LM, LM.vocab_size)
    expert = hf_gemma(EXPERT, 10)
    action_in = randomize(nn.Linear(7, EXPERT.width))

    sd = {}
    # transformers 5 names the tower without `vision_model.`: the loader must map that variant.
    sd.update({f"{PWE}paligemma.model.vision_tower.{k}": v for k, v in siglip.state_dict().items()})
    sd.update({f"{PWE}paligemma.model.multi_modal_projector.linear.{k}": v for k, v in projector.state_dict().items()})
    sd.update({f"{PWE}paligemma.model.language_model.{k}": v for k, v in lm.state_dict().items()})
    sd[f"{PWE}paligemma.lm_head.weight"] = lm.embed_tokens.weight  # tied: ignored by the loader
    for k, v in expert.state_dict().items():
        # A plain Gemma norm (1 + w) is the adaRMS norm whose dense gives scale = w, shift = 0, gate = 1 for
        # cond = 0: weight zero, bias [w, 0, 1]. Saved without the policy's "model." (another variant).
        name = "paligemma_with_expert.gemma_expert.model." + k
        if k.endswith("layernorm.weight") or k == "norm.weight":
            stem = name.removesuffix("weight")
            sd[stem + "dense.weight"] = torch.zeros(3 * EXPERT.width, COND)
            sd[stem + "dense.bias"] = torch.cat([v, torch.zeros_like(v), torch.ones_like(v)])
        else:
            sd[name] = v  # embed_tokens included: ignored by the loader
    sd.update({f"model.action_in_proj.{k}": v for k, v in action_in.state_dict().items()})
    path = tmp_path_factory.mktemp("pi05") / "model.safetensors"
    save_file({k: v.detach().clone().contiguous() for k, v in sd.items()}, str(path))

    vision, joint = tiny_modules()
    ours_action_in = nn.Linear(7, EXPERT.width)
    report = load_pi05_safetensors(path, vision, joint, extra={"action_in_proj": ours_action_in})
    return dict(siglip=siglip, projector=projector, lm=lm, expert=expert, action_in=action_in, vision=vision,
                joint=joint, ours_action_in=ours_action_in, report=report, path=path)


# ---- equivalence with transformers, through the loader's name mapping ----

def test_loader_maps_every_transformers_weight(reference):
    report = reference["report"]
    ignored = set(report.ignored)
    assert f"{PWE}paligemma.lm_head.weight" in ignored
    assert "paligemma_with_expert.gemma_expert.model.embed_tokens.weight" in ignored
    assert not report.left_at_init
    assert torch.equal(reference["ours_action_in"].weight, reference["action_in"].weight)


@torch.no_grad()
def test_vision_tower_equals_siglip_plus_projector(reference):
    torch.manual_seed(1)
    images = torch.rand(2, 3, VISION.image_size, VISION.image_size) * 2 - 1
    expected = reference["projector"](reference["siglip"](pixel_values=images).last_hidden_state)
    torch.testing.assert_close(reference["vision"](images), expected, atol=1e-5, rtol=1e-5)


@torch.no_grad()
def test_lm_stream_equals_gemma(reference):
    ids = torch.randint(0, LM.vocab_size, (2, 7))
    expected = reference["lm"](input_ids=ids).last_hidden_state  # causal mask, positions 0..L-1
    joint = reference["joint"]
    prefix_out, suffix_out, cache = joint(joint.embed_tokens(ids), None, causal(2, 7), arange(2, 7))
    assert suffix_out is None and cache is None
    torch.testing.assert_close(prefix_out, expected, atol=1e-5, rtol=1e-5)


@torch.no_grad()
def test_expert_stream_equals_gemma(reference):
    torch.manual_seed(2)
    x = torch.randn(2, 5, EXPERT.width)
    joint, expert = reference["joint"], reference["expert"]
    expected = expert(inputs_embeds=x).last_hidden_state
    # cond = 0 selects the adaRMS bias [w, 0, 1]: Gemma's (1 + w) norm and an open gate, exactly.
    _, out, _ = joint(None, x, causal(2, 5), arange(2, 5), cond=torch.zeros(2, COND))
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=1e-5)

    # cond = None: no modulation at all = a Gemma whose norm weights are zero (unit scale).
    for name, p in expert.named_parameters():
        if "norm" in name:
            p.zero_()
    _, out_plain, _ = joint(None, x, causal(2, 5), arange(2, 5), cond=None)
    torch.testing.assert_close(out_plain, expert(inputs_embeds=x).last_hidden_state, atol=1e-5, rtol=1e-5)


# ---- adaRMS ----

def test_ada_rms_norm_at_zero_init_is_plain_rms_norm_with_a_closed_gate():
    torch.manual_seed(3)
    ada, plain = AdaRMSNorm(16, cond_dim=8), RMSNorm(16)
    x, cond = torch.randn(2, 5, 16) * 3, torch.randn(2, 8)
    out, gate = ada(x, cond)
    torch.testing.assert_close(out, plain(x)[0], atol=0, rtol=0)
    assert torch.equal(gate, torch.zeros(2, 1, 16))  # openpi's raw gate: the block starts as the identity
    out_none, gate_none = ada(x, None)
    assert gate_none is None and torch.equal(out_none, out)
    joint = JointTransformer(LM, EXPERT, COND).eval()
    s = torch.randn(1, 3, EXPERT.width)
    _, out, _ = joint(None, s, causal(1, 3), arange(1, 3), cond=torch.randn(1, COND))
    torch.testing.assert_close(out, joint.suffix_norm(s)[0])  # every suffix block is the identity at init


# ---- KV cache: pi0.5's prefix-once, suffix-many inference ----

@torch.no_grad()
def test_cached_suffix_equals_joint_pass():
    joint = randomize(JointTransformer(LM, EXPERT, COND))
    B, Lp, Ls = 2, 6, 4
    prefix, suffix, cond = torch.randn(B, Lp, LM.width), torch.randn(B, Ls, EXPERT.width), torch.randn(B, COND)
    valid = torch.ones(B, Lp + Ls, dtype=torch.bool)
    valid[1, 4:Lp] = False  # sample 1 has 2 padded prefix tokens
    # pi0.5's mask: the prefix attends bidirectionally to itself, the suffix to the prefix and itself.
    is_suffix = torch.arange(Lp + Ls) >= Lp
    mask = (is_suffix[:, None] | ~is_suffix[None, :]) & valid[:, None, :]
    positions = valid.long().cumsum(-1) - 1

    joint_prefix, joint_suffix, _ = joint(prefix, suffix, mask, positions, cond)
    prefix_out, none, cache = joint(prefix, None, mask[:, :Lp, :Lp], positions[:, :Lp], use_cache=True)
    assert none is None and len(cache) == LM.depth and cache[0][0].shape == (B, LM.kv_heads, Lp, LM.head_dim)
    before = [(k.clone(), v.clone()) for k, v in cache]
    for _ in range(2):  # denoising steps reuse the same cache
        _, cached_suffix, no_cache = joint(None, suffix, mask[:, Lp:], positions[:, Lp:], cond, kv_cache=cache)
        assert no_cache is None
        torch.testing.assert_close(cached_suffix, joint_suffix, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(prefix_out[0], joint_prefix[0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(prefix_out[1, :4], joint_prefix[1, :4], atol=1e-5, rtol=1e-5)
    assert all(torch.equal(k, k0) and torch.equal(v, v0) for (k, v), (k0, v0) in zip(cache, before))
    with pytest.raises(ValueError, match="mask"):
        joint(None, suffix, mask[:, Lp:, Lp:], positions[:, Lp:], cond, kv_cache=cache)


def test_streams_must_share_attention_shape():
    with pytest.raises(ValueError, match="expert.head_dim"):
        JointTransformer(LM, GemmaConfig(width=48, depth=2, heads=4, kv_heads=2, head_dim=8, mlp_dim=96), COND)
    with pytest.raises(ValueError, match="expert.depth"):
        JointTransformer(LM, GemmaConfig(width=48, depth=3, heads=4, kv_heads=2, head_dim=16, mlp_dim=96), COND)


# ---- pi-MEM ----

def frames(B: int = 2, F: int = 3, seed: int = 4) -> torch.Tensor:
    torch.manual_seed(seed)
    return torch.rand(B, F, 3, VISION.image_size, VISION.image_size) * 2 - 1


def test_temporal_embedding_is_zero_now_and_distinct_in_the_past():
    emb = temporal_embedding(5, 32)
    assert emb.shape == (5, 32) and torch.equal(emb[-1], torch.zeros(32))
    assert (emb[:-1].abs().sum(-1) > 0).all()
    assert torch.cdist(emb, emb)[~torch.eye(5, dtype=torch.bool)].min() > 1e-3


@torch.no_grad()
def test_pimem_single_frame_equals_plain():
    vision = randomize(VisionTower(VISION, LM.width))
    images = frames(F=1)
    assert torch.equal(vision(images), vision(images[:, 0]))


@torch.no_grad()
def test_pimem_history_acts_only_through_temporal_attention():
    vision = randomize(VisionTower(VISION, LM.width))
    x = frames(F=3)
    out = vision(x)
    assert out.shape == (2, VISION.num_patches, LM.width)
    assert not torch.allclose(out, vision(x[:, -1]), atol=1e-4)  # history matters...
    no_temporal = VisionTower(VisionConfig(**{**VISION.__dict__, "temporal_every": 100}), LM.width).eval()
    no_temporal.load_state_dict(vision.state_dict())  # ...and only via the temporal sub-blocks (no new params)
    torch.testing.assert_close(no_temporal(x), vision(x[:, -1]), atol=1e-6, rtol=1e-6)
    changed = x.clone()
    changed[:, 0] = frames(F=1, seed=5)[:, 0]  # another oldest frame reaches the current one
    assert not torch.allclose(vision(changed), out, atol=1e-4)
    torch.testing.assert_close(vision(x, return_all_frames=True)[:, -1], out, atol=1e-6, rtol=1e-6)


@torch.no_grad()
def test_pimem_temporal_attention_is_causal():
    vision = randomize(VisionTower(VISION, LM.width))
    x = frames(F=3)
    every = vision(x, return_all_frames=True)
    newer = x.clone()
    newer[:, -1] = frames(F=1, seed=6)[:, 0]
    changed = vision(newer, return_all_frames=True)
    torch.testing.assert_close(changed[:, :-1], every[:, :-1], atol=1e-6, rtol=1e-6)  # the past never sees now
    assert not torch.allclose(changed[:, -1], every[:, -1], atol=1e-4)


# ---- loader: round trip and loud failures ----

def test_export_load_round_trip_with_extras(tmp_path):
    vision, joint = tiny_modules()
    randomize(vision), randomize(joint)
    extra = {"action_out_proj": randomize(nn.Linear(EXPERT.width, 7))}
    path = export_pi05_safetensors(tmp_path / "model.safetensors", vision, joint, extra)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.safetensors"]  # no temp file left
    vision2, joint2 = tiny_modules()
    extra2 = {"action_out_proj": nn.Linear(EXPERT.width, 7), "state_proj": nn.Linear(160, EXPERT.width)}
    nn.init.zeros_(extra2["state_proj"].weight)
    report = load_pi05_safetensors(path, vision2, joint2, extra2, allow_missing=("state_proj",))
    assert report.left_at_init == ["model.state_proj.weight", "model.state_proj.bias"]
    assert not report.ignored and not report.renamed and len(report.loaded) == len(load_file(str(path)))
    for a, b in ((vision, vision2), (joint, joint2), (extra["action_out_proj"], extra2["action_out_proj"])):
        sa, sb = a.state_dict(), b.state_dict()
        assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    assert torch.equal(extra2["state_proj"].weight, torch.zeros(EXPERT.width, 160))


def test_loader_fails_loudly_on_missing_unexpected_and_mis_shaped_keys(tmp_path):
    vision, joint = tiny_modules()
    sd = load_file(str(export_pi05_safetensors(tmp_path / "ok.safetensors", vision, joint)))
    gone = f"{PWE}gemma_expert.model.layers.1.input_layernorm.dense.weight"
    bad = dict(sd)
    del bad[gone]
    bad[f"{PWE}paligemma.model.language_model.layers.0.self_attn.qkv.weight"] = torch.zeros(3)
    bad[f"{PWE}paligemma.model.multi_modal_projector.linear.bias"] = torch.zeros(5)
    save_file(bad, str(tmp_path / "bad.safetensors"))
    before = joint.state_dict()["lm_embed.weight"].clone()
    with pytest.raises(CheckpointMismatchError) as info:
        load_pi05_safetensors(tmp_path / "bad.safetensors", *tiny_modules()[:1], joint)
    message = str(info.value)
    assert gone in message and "self_attn.qkv.weight" in message and "multi_modal_projector.linear.bias" in message
    assert "1 missing" in message and "1 unexpected" in message and "1 keys with a different shape" in message
    assert torch.equal(joint.state_dict()["lm_embed.weight"], before)  # nothing copied on failure
    with pytest.raises(CheckpointMismatchError, match="model.action_in_proj.weight"):
        load_pi05_safetensors(tmp_path / "ok.safetensors", vision, joint, {"action_in_proj": nn.Linear(7, 48)})
    with pytest.raises(FileNotFoundError, match="nope.safetensors"):
        load_pi05_safetensors(tmp_path / "nope.safetensors", vision, joint)


# ---- tokenizers ----

def test_byte_tokenizer_round_trip_padding_and_errors():
    tok = ByteTokenizer()
    assert tok.vocab_size == 259 == backbone_preset("sim").lm.vocab_size
    ids, mask = tok.encode("pick up the cup, près", max_len=32)
    assert ids.shape == mask.shape == (32,) and ids[0] == tok.bos_id and ids.max() < tok.vocab_size
    n = 1 + len("pick up the cup, près".encode())
    assert mask[:n].all() and not mask[n:].any() and (ids[n:] == tok.pad_id).all()
    assert tok.decode(ids) == "pick up the cup, près"
    ids, mask = tok.encode(["a", "longer text"], max_len=4)
    assert ids.shape == (2, 4) and mask.tolist() == [[True, True, False, False], [True] * 4]
    assert tok.decode(ids[1]) == "lon"  # truncated to max_len
    with pytest.raises(ValueError, match="max_len"):
        tok.encode("x", max_len=0)
    with pytest.raises(ValueError, match="259"):
        tok.decode([300])


def test_word_tokenizer_gives_one_token_per_instruction_word_and_still_spells_any_text():
    from fmvla.tasks.buttons import button_instruction
    from fmvla.tasks.cups import INSTRUCTION
    from fmvla.tasks.wipe import wipe_instruction

    tok, byte = WordTokenizer(), ByteTokenizer()
    assert tok.vocab_size == backbone_config(OmegaConf.merge(OmegaConf.load(BACKBONE_CONF_DIR / "sim.yaml"),
                                                            {"tokenizer": "words"})).lm.vocab_size
    for text in (button_instruction(3), wipe_instruction(2), INSTRUCTION):
        ids, mask = tok.encode(text, 80)
        words = len(text.replace(".", " .").split())
        assert int(mask.sum()) == 1 + words  # BOS + a token per word and per full stop
        assert int(mask.sum()) * 4 <= int(byte.encode(text, 80)[1].sum())
        assert (ids[1:int(mask.sum())] >= byte.vocab_size).all()  # every piece is a word token
        assert tok.decode(ids) == text.replace(".", " .")
    ids, mask = tok.encode("Press the red mug twice", 32)
    n = int(mask.sum())
    assert tok.decode(ids[:n]) == "Press the red mug twice"  # unknown words spelled, each after a space
    assert n == 1 + 3 + len(" red") + len(" mug")
    with pytest.raises(ValueError, match="distinct"):
        WordTokenizer(("a", "a"))
    with pytest.raises(ValueError, match=str(tok.vocab_size)):
        tok.decode([tok.vocab_size])


def test_sentencepiece_tokenizer(tmp_path):
    import sentencepiece

    corpus = tmp_path / "corpus.txt"
    corpus.write_text("\n".join(["press the blue button twice", "wipe the table", "stack the cups"] * 50))
    sentencepiece.SentencePieceTrainer.train(input=str(corpus), model_prefix=str(tmp_path / "sp"), vocab_size=25,
                                             pad_id=0, eos_id=1, bos_id=2, unk_id=3, minloglevel=2)
    tok = SentencePieceTokenizer(tmp_path / "sp.model")
    assert (tok.pad_id, tok.eos_id, tok.bos_id, tok.vocab_size) == (0, 1, 2, 25)  # PaliGemma's special ids
    ids, mask = tok.encode("press the blue button", max_len=24)
    assert ids[0] == 2 and mask.sum() < 24 and tok.decode(ids) == "press the blue button"
    with pytest.raises(FileNotFoundError, match="missing/tokenizer.model"):
        SentencePieceTokenizer(tmp_path / "missing" / "tokenizer.model")


# ---- configs ----

def test_presets_come_from_yaml_and_have_the_paper_sizes():
    sim, real = backbone_preset("sim"), backbone_preset("pi05")
    assert (real.vision.width, real.vision.depth, real.vision.heads, real.vision.mlp_dim) == (1152, 27, 16, 4304)
    assert (real.lm.width, real.lm.mlp_dim, real.lm.vocab_size, real.expert.width) == (2048, 16384, 257152, 1024)
    assert sim.vision.image_size == 64 and sim.lm.depth == sim.expert.depth == 4
    with torch.device("meta"):  # count 3B parameters without allocating them
        vision, joint = VisionTower(real.vision, real.lm.width), JointTransformer(real.lm, real.expert, 1024)
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert 2.9e9 < count(vision) + count(joint) - count(joint.suffix_layers) - count(joint.suffix_norm) < 2.95e9
    with pytest.raises(ValueError, match="expert.kv_heads"):
        backbone_config({**real.to_dict(), "expert": {**real.to_dict()["expert"], "kv_heads": 2}})
    with pytest.raises(ValueError, match="unknown VisionConfig field"):
        backbone_config({**sim.to_dict(), "vision": {**sim.to_dict()["vision"], "widht": 3}})
    with pytest.raises(FileNotFoundError, match="nope"):
        backbone_preset("nope")


def test_fused_attention_equals_explicit_softmax_attention_with_fully_masked_rows():
    from fmvla.modules.pi05.gemma import attention

    def explicit(q, k, v, mask):  # the definition: softmax(q k^T / sqrt(D)) v, a row masked everywhere uniform
        B, H, Lq, D = q.shape
        k, v = (t.repeat_interleave(H // k.shape[1], dim=1) for t in (k, v))
        logits = (q @ k.transpose(-1, -2) * D**-0.5).masked_fill(~mask[:, None], torch.finfo(q.dtype).min)
        return (torch.softmax(logits, dim=-1) @ v).transpose(1, 2).reshape(B, Lq, H * D)

    torch.manual_seed(0)
    for heads, kv, lq, lk in ((4, 1, 7, 7), (4, 2, 5, 9), (2, 2, 6, 6)):
        q, k, v = torch.randn(3, heads, lq, 8), torch.randn(3, kv, lk, 8), torch.randn(3, kv, lk, 8)
        mask = torch.rand(3, lq, lk) > 0.4
        mask[0, 1] = False  # a query that may attend nowhere (a padded token)
        out = attention(q, k, v, mask)
        assert out.shape == (3, lq, heads * 8) and torch.isfinite(out).all()
        torch.testing.assert_close(out, explicit(q, k, v, mask), atol=1e-5, rtol=1e-5)
