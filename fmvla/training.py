"""What `train.py` does with a composed config: build data, model, loggers, callbacks, trainer; fit.

The datamodule is set up first and hands the model what it must carry in its checkpoint
(`model_kwargs()`: normalisation statistics, data pipeline, shapes), so a checkpoint is
self-contained. The final metrics are written to <run>/metrics.json before returning.
"""

from __future__ import annotations

import inspect
import json
import math
import os
import shutil
import time
import typing
from pathlib import Path

import lightning as L
from hydra.errors import InstantiationException
from hydra.utils import get_object as _locate
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from fmvla.eval.after_training import evaluate_run
from fmvla.utils import atomic_path


def build(node, **kwargs):
    """hydra `instantiate`, but our own config/data errors surface as themselves (they name the
    file, key or field) instead of wrapped in Hydra's InstantiationException; values of the wrong type
    for the target's annotated int/float/bool parameters are refused first, naming their full key."""
    check_value_types(node)
    try:
        return instantiate(node, **kwargs)
    except InstantiationException as e:
        if isinstance(e.__cause__, (ValueError, FileNotFoundError, KeyError)):
            raise e.__cause__ from e
        raise


_CONVERTIBLE = {int: "an integer", float: "a number", bool: "true or false"}


def _plain_type(annotation):
    """int, float or bool for `x`, `x | None` and Optional[x] (float for int | float); None for anything
    else (not checked)."""
    if annotation in _CONVERTIBLE:
        return annotation
    args = {a for a in typing.get_args(annotation) if a is not type(None)}
    if args == {int, float}:
        return float
    return args.pop() if len(args) == 1 and next(iter(args)) in _CONVERTIBLE else None


def _fits(value, kind) -> bool:
    if value is None or isinstance(value, bool):
        return value is None or kind is bool
    if kind is bool:
        return isinstance(value, str) and value.lower() in ("true", "false")
    if kind is int and isinstance(value, float):
        return value.is_integer()
    try:
        kind(value)
    except (TypeError, ValueError):
        return False
    return True


def check_value_types(node) -> None:
    """Raise ValueError naming `<full.key>=<value>` and the expected type for every value of `node`
    that its `_target_`'s annotated int, float or bool parameter could not take (e.g.
    `data.batch_size=abc`, `trainer.max_steps=-5x`), instead of the target's own int()/comparison error."""
    if not OmegaConf.is_dict(node) or "_target_" not in node:
        return
    try:
        target = _locate(node._target_)
        hints = typing.get_type_hints(target.__init__ if inspect.isclass(target) else target)
    except Exception:  # unresolvable annotations: nothing to check against
        return
    for key in node:
        value = node[key]
        if OmegaConf.is_dict(value):
            check_value_types(value)  # a nested `_target_` node, whatever its key's annotation
        kind = _plain_type(hints.get(key))
        if kind is None:
            continue
        if OmegaConf.is_config(value) or _fits(value, kind):
            continue
        raise ValueError(f"{node._get_full_key(key)}={value!r}: expected {_CONVERTIBLE[kind]}")


def instantiate_group(cfg: DictConfig | None) -> list:
    """A group like `logger:` or `callbacks:` is a mapping name -> {_target_: ...}; null entries are off."""
    if not cfg:
        return []
    return [build(node) for node in cfg.values() if node is not None and "_target_" in node]


def _as_float(value) -> float | None:
    try:
        out = float(value)
    except (TypeError, ValueError):
        return None
    return out if math.isfinite(out) else None


def check_preset_task(cfg: DictConfig) -> None:
    """A task's recipe preset (conf/preset/sim_<task>.yaml sets `preset_task`) is refused with another task:
    its settings were measured on that task only."""
    preset_task, task = cfg.get("preset_task"), (cfg.get("task") or {}).get("name")
    if preset_task is not None and preset_task != task:
        raise ValueError(f"preset_task={preset_task!r}: +preset=sim_{preset_task} is the {preset_task} task's recipe, "
                         f"but task={task!r}; use +preset=sim_{task} or +preset=sim")


def run_training(cfg: DictConfig) -> dict:
    """Fit `cfg.model` on `cfg.data`; returns {metrics, best_checkpoint, last_checkpoint, output_dir}."""
    L.seed_everything(int(cfg.seed), workers=True)
    import torch

    if cfg.get("torch_threads"):  # small CPU models train fastest on one thread (no sync between 2 cores)
        torch.set_num_threads(int(cfg.torch_threads))
    # subnormal floats are up to ~100x slower on x86 CPUs; trained weights and attention tails produce them
    # (a trained Q-Former step measured 4.4x slower than with flushing; experiments/bench_flush_denormal.py)
    torch.set_flush_denormal(bool(cfg.get("flush_denormal", True)))
    for node in (cfg.data, cfg.model, cfg.trainer, *(cfg.get("logger") or {}).values(),
                 *(cfg.get("callbacks") or {}).values()):
        check_value_types(node)  # every bad value named before anything is built or loaded
    check_preset_task(cfg)
    out_dir = Path(cfg.paths.output_dir)
    out_dir.mkdir(parents=True, exist_ok=True)

    datamodule = build(cfg.data)
    datamodule.setup("fit")
    run_config = OmegaConf.to_container(cfg, resolve=True)
    # partial: kwargs given to instantiate() itself would be instantiated too (run_config holds _target_s)
    model = build(cfg.model, _partial_=True, _convert_="all")(run_config=run_config,
                                                                      **datamodule.model_kwargs())
    trainer = build(cfg.trainer, logger=instantiate_group(cfg.get("logger")) or False,
                          callbacks=instantiate_group(cfg.get("callbacks")), default_root_dir=str(out_dir))
    trainer.fit(model, datamodule=datamodule, ckpt_path=cfg.get("ckpt_path"))

    ckpt_cb = trainer.checkpoint_callback
    result = {
        "output_dir": str(out_dir),
        "metrics": {k: v for k, v in ((k, _as_float(v)) for k, v in trainer.callback_metrics.items()) if v is not None},
        "best_checkpoint": (ckpt_cb.best_model_path or None) if ckpt_cb else None,
        "last_checkpoint": (ckpt_cb.last_model_path or None) if ckpt_cb else None,
        "global_step": int(trainer.global_step),
        "train_seconds": _train_seconds(trainer),
    }
    _fill_from_spawned_run(result, out_dir)
    result["evaluation"] = evaluate_run(cfg, result)  # Stage 2: roll the best checkpoint out (evaluation.enabled)
    # (Ctrl-C never gets here: Lightning shuts the fit down and exits 1, so nothing is evaluated or published)
    if cfg.get("publish_to") and not cfg.trainer.get("fast_dev_run"):
        result.update(publish_checkpoint(result["best_checkpoint"] or result["last_checkpoint"], cfg.publish_to,
                                         trained_steps=result["global_step"], force=bool(cfg.get("publish_force", False))))
    (out_dir / "metrics.json").write_text(json.dumps(result, indent=2))
    return result


def _train_seconds(trainer) -> float | None:
    """Seconds spent fitting, resumed runs included (Lightning's Timer keeps its elapsed time in the
    checkpoint); None without a `max_time` (no Timer)."""
    from lightning.pytorch.callbacks import Timer

    timers = [c for c in trainer.callbacks if isinstance(c, Timer)]
    return round(float(timers[0].time_elapsed("train")), 1) if timers else None


def _fill_from_spawned_run(result: dict, out_dir: Path) -> None:
    """Under ddp_spawn the fitting happened in child processes: this process's trainer never saw the
    checkpoints or the step count, so read them from the run folder the children wrote."""
    last = out_dir / "checkpoints" / "last.ckpt"
    if result["last_checkpoint"] or not last.is_file():
        return
    import torch

    result["last_checkpoint"] = str(last)
    best = out_dir / "checkpoints" / "best.ckpt"
    result["best_checkpoint"] = result["best_checkpoint"] or (str(best) if best.is_file() else None)
    ckpt = torch.load(last, map_location="cpu", weights_only=False)
    result["global_step"] = int(ckpt.get("global_step", 0))
    timers = [v for k, v in (ckpt.get("callbacks") or {}).items() if str(k).startswith("Timer")]
    if timers and result.get("train_seconds") is not None:  # this process's Timer never ran: the children's did
        result["train_seconds"] = round(float(timers[0].get("time_elapsed", {}).get("train", 0.0)), 1)


def _trained_steps(path: Path) -> int | None:
    """The global step stored in a checkpoint (memory-mapped: only the entry is read); None if unreadable."""
    import torch

    try:
        return int(torch.load(path, map_location="cpu", weights_only=False, mmap=True).get("global_step", 0))
    except Exception:
        return None


def publish_checkpoint(src: str | None, dest: str | Path, *, trained_steps: int, force: bool = False) -> dict:
    """Copy a run's checkpoint to a fixed path (e.g. checkpoints/force_vae.ckpt) via a temp file + rename,
    so a reader never sees half a file nor a missing one. The shared encoder is never replaced silently:
    a run that trained fewer steps (`trained_steps`) than the checkpoint there holds is not published unless
    `force` (publish_force=true), and a replaced one is kept beside it as <name>.replaced-<time>-<pid>.ckpt.
    Returns {published, replaced, kept_as} or {published: None, publish_skipped: why}; each is printed."""
    if not src:
        raise FileNotFoundError("publish_to: the run wrote no checkpoint to publish (fast_dev_run?)")
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    old_steps = _trained_steps(dest) if dest.is_file() else None
    if old_steps is not None and trained_steps < old_steps and not force:
        why = (f"{dest} holds a checkpoint trained {old_steps} steps and this run trained {trained_steps}: kept it "
               f"(publish_force=true replaces it; this run's checkpoint is {src})")
        print(f"publish_to: not published: {why}")
        return {"published": None, "publish_skipped": why}
    kept_as = None
    with atomic_path(dest) as tmp:
        shutil.copyfile(src, tmp)
        if dest.is_file():  # keep the one being replaced (a hard link: dest itself is never missing)
            kept_as = dest.with_name(f"{dest.stem}.replaced-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
                                     f"{dest.suffix}")
            try:
                os.link(dest, kept_as)
            except OSError:
                shutil.copy2(dest, kept_as)
    print(f"publish_to: published {src} -> {dest}" + (f" (the checkpoint it replaced is kept as {kept_as})"
                                                      if kept_as else ""))
    return {"published": str(dest), "replaced": kept_as is not None, "kept_as": str(kept_as) if kept_as else None}
