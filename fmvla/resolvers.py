"""The OmegaConf resolvers fmvla's configs use, registered on import (fmvla.config and fmvla.sweep import
this, so every way of composing a config has them):

  ${fmvla.job_dir:${hydra.job.override_dirname},${hydra.job.num}}   a sweep job's folder name
  ${fmvla.wandb_group:${hydra:mode},${hydra:sweep.dir},${name}}      a run's wandb group
  ${fmvla.tokenizer_vocab:${..tokenizer}}                            the sim backbone's vocabulary size

Light on purpose (no torch): Hydra callbacks and launcher workers import it before any job runs.
"""

from __future__ import annotations

import hashlib
import pathlib
import re

from omegaconf import OmegaConf

from fmvla.vocab import BYTE_VOCAB, WORD_VOCAB

MAX_DIRNAME = 128  # well under NAME_MAX (255); longer names keep a prefix plus a hash of the whole

_UNSAFE = re.compile(r"[^A-Za-z0-9._=,+\-\[\]@%]")


def job_dirname(override_dirname: str, job_num: int | str = 0) -> str:
    """A readable, filesystem-safe folder name for a sweep job from Hydra's `override_dirname`.

    `/` (paths, `+experiment=paper/fm_vla`) would nest folders and other characters trouble shells,
    so both become `-`/`_`; a name over MAX_DIRNAME characters is cut and suffixed with a hash of the
    full string so two jobs never share a folder. No task overrides at all: the job number."""
    if not override_dirname:
        return str(job_num)
    name = _UNSAFE.sub("_", override_dirname.replace("/", "-"))
    if len(name) > MAX_DIRNAME:
        digest = hashlib.sha1(override_dirname.encode()).hexdigest()[:10]
        name = f"{name[:MAX_DIRNAME - len(digest) - 1]}~{digest}"
    return name


def sweep_wandb_group(sweep_dir) -> str:
    """The wandb group of every run of a sweep (and of the sweep's Table 1): its folder."""
    return f"sweep:{sweep_dir}"


def wandb_group(mode, sweep_dir, run_name) -> str:
    """A run's wandb group: in a multirun the sweep's, so one project view compares every row of the
    sweep; a single run is its own group."""
    return sweep_wandb_group(sweep_dir) if str(mode).endswith("MULTIRUN") else str(run_name)


def tokenizer_vocab(tokenizer) -> int:
    """The vocabulary size backbone.tokenizer needs: null = bytes, "words" = bytes + the sim tasks' words, or a
    local SentencePiece model file, whose own size it is."""
    if tokenizer is None or str(tokenizer) in ("null", "None", "bytes"):
        return BYTE_VOCAB
    if str(tokenizer) == "words":
        return WORD_VOCAB
    path = pathlib.Path(str(tokenizer)).expanduser()
    if not path.is_file():
        raise ValueError(f"backbone.tokenizer={tokenizer!r}: not null, 'words' or an existing SentencePiece model file")
    import sentencepiece  # light, and only needed for this branch

    return int(sentencepiece.SentencePieceProcessor(model_file=str(path)).get_piece_size())


OmegaConf.register_new_resolver("fmvla.job_dir", job_dirname, replace=True)
OmegaConf.register_new_resolver("fmvla.wandb_group", wandb_group, replace=True)
OmegaConf.register_new_resolver("fmvla.tokenizer_vocab", tokenizer_vocab, replace=True)
