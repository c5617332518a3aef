"""The Stage-2 policy without Lightning: its config, the one VLA model, the memory kinds, the checkpoint
format, pre-trained backbones and the online runtime a robot runs (load_policy / act)."""
