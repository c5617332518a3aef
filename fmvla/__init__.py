"""fmvla: force-based memory for vision-language-action models (FM-VLA), as a Hydra + Lightning framework."""

__version__ = "0.1.0"
