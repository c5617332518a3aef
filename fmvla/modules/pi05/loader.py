"""Load / export pi0.5 weights in LeRobot's `pi05_base` `model.safetensors` layout.

LeRobot's PI05Policy holds `model` = PI05Pytorch with `paligemma_with_expert` (a transformers
PaliGemmaForConditionalGeneration `paligemma` + a GemmaForCausalLM `gemma_expert` whose norms are adaRMS:
`<norm>.dense`) and the flow-matching heads `action_in_proj`, `action_out_proj`, `time_mlp_in`,
`time_mlp_out`. Derived from LeRobot's pi05 modeling without the real file at hand; the assumptions are:
- canonical layout = transformers 4.52-4.5x naming (LeRobot's pin), with the policy's leading `model.`:
  `model.paligemma_with_expert.paligemma.model.vision_tower.vision_model.encoder.layers.N...`,
  `...paligemma.model.multi_modal_projector.linear`, `...paligemma.model.language_model.layers.N...`,
  `model.paligemma_with_expert.gemma_expert.model.layers.N.input_layernorm.dense...`;
- other transformers versions spell some segments differently: KEY_VARIANTS rewrites them to canonical;
- tied or unused weights (lm heads, the expert's token embedding, old buffers) are IGNORED_KEYS.
All our names live in one table, NAME_TABLE; anything left over on either side fails loudly.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor, nn

from fmvla.modules.pi05.gemma import JointTransformer
from fmvla.modules.pi05.siglip import VisionTower
from fmvla.utils import atomic_path

POLICY = "model."
PWE = POLICY + "paligemma_with_expert."
VISION = PWE + "paligemma.model.vision_tower.vision_model."
PROJECTOR = PWE + "paligemma.model.multi_modal_projector.linear."
LM = PWE + "paligemma.model.language_model."
EXPERT = PWE + "gemma_expert.model."


def _stream_names(ours: str, theirs: str) -> list[tuple[str, str]]:
    """One Gemma stream's layer names (prefix or suffix): ours `prefix_layers.{i}.` -> theirs `layers.{i}.`."""
    return [
        (f"{ours}.{{i}}.input_norm.", f"{theirs}layers.{{i}}.input_layernorm."),
        (f"{ours}.{{i}}.q_proj.", f"{theirs}layers.{{i}}.self_attn.q_proj."),
        (f"{ours}.{{i}}.k_proj.", f"{theirs}layers.{{i}}.self_attn.k_proj."),
        (f"{ours}.{{i}}.v_proj.", f"{theirs}layers.{{i}}.self_attn.v_proj."),
        (f"{ours}.{{i}}.o_proj.", f"{theirs}layers.{{i}}.self_attn.o_proj."),
        (f"{ours}.{{i}}.post_attn_norm.", f"{theirs}layers.{{i}}.post_attention_layernorm."),
        (f"{ours}.{{i}}.mlp.", f"{theirs}layers.{{i}}.mlp."),  # gate_proj / up_proj / down_proj alike
    ]


# (our name, canonical LeRobot name) per module; a trailing "." is a module prefix (leaf names such as
# weight/bias, or dense.weight for adaRMS, are appended unchanged); {i} is the layer index.
NAME_TABLE: dict[str, list[tuple[str, str]]] = {
    "vision": [
        ("patch_embed.", VISION + "embeddings.patch_embedding."),
        ("pos_embed", VISION + "embeddings.position_embedding.weight"),
        ("blocks.{i}.norm1.", VISION + "encoder.layers.{i}.layer_norm1."),
        ("blocks.{i}.attn.q_proj.", VISION + "encoder.layers.{i}.self_attn.q_proj."),
        ("blocks.{i}.attn.k_proj.", VISION + "encoder.layers.{i}.self_attn.k_proj."),
        ("blocks.{i}.attn.v_proj.", VISION + "encoder.layers.{i}.self_attn.v_proj."),
        ("blocks.{i}.attn.out_proj.", VISION + "encoder.layers.{i}.self_attn.out_proj."),
        ("blocks.{i}.norm2.", VISION + "encoder.layers.{i}.layer_norm2."),
        ("blocks.{i}.mlp.fc1.", VISION + "encoder.layers.{i}.mlp.fc1."),
        ("blocks.{i}.mlp.fc2.", VISION + "encoder.layers.{i}.mlp.fc2."),
        ("post_norm.", VISION + "post_layernorm."),
        ("proj.", PROJECTOR),
    ],
    "joint": [
        ("lm_embed.", LM + "embed_tokens."),
        *_stream_names("prefix_layers", LM),
        ("prefix_norm.", LM + "norm."),
        *_stream_names("suffix_layers", EXPERT),
        ("suffix_norm.", EXPERT + "norm."),
    ],
}

# Spellings of other transformers versions -> canonical, applied in order to every checkpoint key.
KEY_VARIANTS: list[tuple[str, str]] = [
    (r"^paligemma_with_expert\.", PWE),  # saved from PI05Pytorch itself, without the policy's "model."
    (r"\.paligemma\.(vision_tower|multi_modal_projector)\.", r".paligemma.model.\1."),  # transformers < 4.52
    (r"\.paligemma\.language_model\.lm_head\.", ".paligemma.lm_head."),  # < 4.52
    (r"\.paligemma\.language_model\.model\.", ".paligemma.model.language_model."),  # < 4.52
    (r"\.language_model\.model\.", ".language_model."),  # a CausalLM wrapper kept inside PaliGemmaModel
    (r"\.vision_tower\.(?!vision_model\.)", ".vision_tower.vision_model."),  # >= 5: no SiglipVisionTransformer
    (r"\.gemma_expert\.(?!model\.|lm_head\.)", ".gemma_expert.model."),  # expert saved as a bare GemmaModel
]

# Canonical keys a LeRobot checkpoint may hold that we do not load, on purpose.
IGNORED_KEYS: list[str] = [
    r"\.paligemma\.lm_head\.weight$",  # tied to the token embedding
    r"\.gemma_expert\.lm_head\.weight$",  # the expert never decodes tokens
    r"\.gemma_expert\.model\.embed_tokens\.weight$",  # nor embeds them
    r"\.position_ids$",  # buffers older transformers saved
    r"\.inv_freq$",
]


class CheckpointMismatchError(KeyError):
    """The checkpoint and the modules disagree (missing, unexpected or mis-shaped keys)."""

    def __str__(self) -> str:  # KeyError would repr() the message and squash its newlines
        return str(self.args[0])


@dataclass
class LoadReport:
    path: str
    loaded: list[str] = field(default_factory=list)  # canonical keys copied into our modules
    ignored: list[str] = field(default_factory=list)  # checkpoint keys skipped on purpose (IGNORED_KEYS)
    left_at_init: list[str] = field(default_factory=list)  # our keys absent from the file, allowed by allow_missing
    renamed: dict[str, str] = field(default_factory=dict)  # checkpoint key -> canonical, where they differ


def _template_regex(template: str) -> re.Pattern:
    pattern = re.escape(template).replace(r"\{i\}", r"(?P<i>\d+)")
    return re.compile("^" + pattern + ("(?P<leaf>.*)$" if template.endswith(".") else "$"))


_COMPILED = {group: [(_template_regex(ours), theirs) for ours, theirs in rows] for group, rows in NAME_TABLE.items()}


def lerobot_name(group: str, name: str) -> str:
    """Our parameter `name` in module group "vision" or "joint" -> its canonical LeRobot key."""
    for regex, theirs in _COMPILED[group]:
        m = regex.match(name)
        if m:
            groups = m.groupdict()
            return theirs.format(i=groups.get("i")) + groups.get("leaf", "")
    raise KeyError(f"no LeRobot name for {group} parameter {name!r}: add it to loader.NAME_TABLE")


def canonical_key(key: str, top_level: Iterable[str] = ()) -> str:
    """A checkpoint key in any known spelling -> the canonical layout. `top_level`: names such as
    "action_in_proj" that get the policy's "model." prefix when a file was saved without it."""
    if key.split(".", 1)[0] in set(top_level):
        key = POLICY + key
    for pattern, replacement in KEY_VARIANTS:
        key = re.sub(pattern, replacement, key)
    return key


def _expected(vision: VisionTower, joint: JointTransformer, extra: dict[str, nn.Module] | None) -> dict[str, Tensor]:
    """Canonical key -> our tensor (parameters and persistent buffers)."""
    out: dict[str, Tensor] = {}
    for group, module in (("vision", vision), ("joint", joint)):
        for name, tensor in module.state_dict(keep_vars=True).items():
            out[lerobot_name(group, name)] = tensor
    for prefix, module in (extra or {}).items():
        for name, tensor in module.state_dict(keep_vars=True).items():
            out[f"{POLICY}{prefix}.{name}"] = tensor
    return out


def _format_keys(title: str, keys: list[str], limit: int = 40) -> str:
    shown = "\n  ".join(keys[:limit])
    more = f"\n  ... and {len(keys) - limit} more" if len(keys) > limit else ""
    return f"{len(keys)} {title}:\n  {shown}{more}"


def load_pi05_safetensors(path: str | Path, vision: VisionTower, joint: JointTransformer,
                          extra: dict[str, nn.Module] | None = None, allow_missing: Iterable[str] = ()) -> LoadReport:
    """Copy a LeRobot-layout `model.safetensors` into our modules (cast to their dtypes) and report.

    extra: LeRobot key prefix (below the policy's "model.") -> module, e.g. {"action_in_proj": linear}.
    allow_missing: prefixes (below "model.", e.g. "state_proj") whose keys may be absent from the file and then
    keep their init (new zero-initialised memory projectors). Anything else missing, unexpected or of the
    wrong shape raises CheckpointMismatchError listing every offending key; nothing is copied then.
    """
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pi05 checkpoint not found: {path}")
    allow_missing = tuple(allow_missing)
    expected = _expected(vision, joint, extra)
    report = LoadReport(path=str(path))

    with safe_open(str(path), framework="pt") as f:
        by_canonical: dict[str, str] = {}
        unexpected: list[str] = []
        for key in f.keys():
            canon = canonical_key(key, top_level=(extra or {}).keys())
            if canon != key:
                report.renamed[key] = canon
            if canon in by_canonical:
                raise CheckpointMismatchError(f"{path}: keys {by_canonical[canon]!r} and {key!r} both mean {canon!r}")
            if canon in expected:
                by_canonical[canon] = key
            elif any(re.search(p, canon) for p in IGNORED_KEYS):
                report.ignored.append(key)
            else:
                unexpected.append(key)
        missing = [k for k in expected if k not in by_canonical]
        report.left_at_init = [k for k in missing if k.removeprefix(POLICY).startswith(allow_missing)]
        missing = [k for k in missing if k not in report.left_at_init]
        mis_shaped = []
        for canon, key in by_canonical.items():
            shape = tuple(f.get_slice(key).get_shape())
            if shape != tuple(expected[canon].shape):
                mis_shaped.append(f"{key}: file {shape} vs model {tuple(expected[canon].shape)}")
        if missing or unexpected or mis_shaped:
            parts = [f"{path} does not match the pi05 modules (canonical names, see fmvla/modules/pi05/loader.py)"]
            if missing:
                parts.append(_format_keys("missing keys (in the model, not in the file)", sorted(missing)))
            if unexpected:
                parts.append(_format_keys("unexpected keys (in the file, not in the model)", sorted(unexpected)))
            if mis_shaped:
                parts.append(_format_keys("keys with a different shape", sorted(mis_shaped)))
            raise CheckpointMismatchError("\n".join(parts))

        with torch.no_grad():
            for canon, key in by_canonical.items():
                target = expected[canon]
                target.copy_(f.get_tensor(key).to(device=target.device, dtype=target.dtype))
                report.loaded.append(canon)
    return report


def export_pi05_safetensors(path: str | Path, vision: VisionTower, joint: JointTransformer,
                            extra: dict[str, nn.Module] | None = None) -> Path:
    """Write our modules in the canonical LeRobot layout (temp file, then rename)."""
    from safetensors.torch import save_file

    path = Path(path)
    tensors = {k: t.detach().cpu().contiguous().clone() for k, t in _expected(vision, joint, extra).items()}
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={"format": "pt", "layout": "lerobot_pi05"})
    return path
