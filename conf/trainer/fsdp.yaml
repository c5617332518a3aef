# Fully sharded data parallel for the pi05 preset (backbone=pi05: PaliGemma 3B + the 300M expert, as
# +experiment=paper/<row> without +preset=sim): parameters, gradients and AdamW states are sharded over
# the GPUs instead of replicated. Launch like ddp (SLURM tasks_per_node = trainer.devices, or torchrun).
#   python train.py -m hydra/launcher=slurm trainer=fsdp trainer.devices=8 +experiment=paper/fm_vla task=wipe
# Only the SigLIP blocks are their own FSDP units (and checkpoint their activations): the Gemma layers are
# driven through methods other than forward() (StreamLayer.qkv/finish), which FSDP does not gather for,
# so they stay in the root unit (gathered once per forward).
defaults:
  - default
accelerator: gpu
devices: 8
num_nodes: 1
precision: bf16-mixed
strategy:
  _target_: lightning.pytorch.strategies.FSDPStrategy
  sharding_strategy: FULL_SHARD  # SHARD_GRAD_OP: less communication, more memory
  state_dict_type: full  # a single-file checkpoint (rank 0 gathers), what the loaders and eval read
  limit_all_gathers: true
  cpu_offload: false
  auto_wrap_policy:
    _target_: torch.distributed.fsdp.wrap.ModuleWrapPolicy
    module_classes:
      - _target_: hydra.utils.get_class
        path: fmvla.modules.pi05.siglip.SiglipBlock
  activation_checkpointing_policy:
    _target_: torch.distributed.fsdp.wrap.ModuleWrapPolicy
    module_classes:
      - _target_: hydra.utils.get_class
        path: fmvla.modules.pi05.siglip.SiglipBlock
