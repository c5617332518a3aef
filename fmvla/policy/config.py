"""Configuration of the Stage-2 policy: one model, every row of the paper's Table 1 a `memory` setting.

`MemoryConfig` is what the `conf/memory/*.yaml` files set:
  long_history      none | force | joint_state | events   which long stream the memory encoder reads
  encoder           none, or a memory kind (fmvla.policy.memories: vae | gru | qformer | count, or the
                    dotted path of one defined elsewhere): how that stream becomes suffix tokens
                    (events + count: the diagnostic oracle, the env's true event count so far)
  vae_checkpoint    the frozen Stage-1 VAE (encoder = vae): its K sets the number of tokens
  state_window      one token of short-window joint-state taps after the memory tokens
  force_window      TA-VLA: one token of recent wrench taps BEFORE the noisy actions, and a
                    future-force chunk appended to the flow target
  visual_frames     pi-MEM: frames per camera (1 = current only), or with obs=lowdim past low-dim observations
                    as extra prefix tokens; stride in seconds
  latent_noise      std of Gaussian noise on the memory encoder's output in training steps only (0: the
                    paper's; the VAE's latents are KL-regularised towards N(0, 1), so the unit is theirs)
  row               the Table-1 row id its evaluations report as
"""

from __future__ import annotations

from dataclasses import dataclass, field

from fmvla.utils import dataclass_from_dict

LONG_HISTORIES = ("none", "force", "joint_state", "events")
BASELINE_ROW = "pi05"  # conf/memory/none.yaml's row: inherited by a variant that names no row of its own
MEMORY_ATTENTIONS = ("joint", "cached")  # see conf/memory/none.yaml
STATE_TOKENS = ("embedding", "text", "continuous")


@dataclass
class MemoryConfig:
    name: str = "none"
    row: str | None = None  # the Table-1 row id it reports as (fmvla.eval.table); None: its name
    long_history: str = "none"
    encoder: str = "none"
    vae_checkpoint: str | None = None
    state_window: bool = False
    state_window_s: float = 0.9
    state_taps: int = 10
    gru_hidden: int = 256
    gru_frames_per_step: int = 1  # k frames side by side per recurrent step (1: the paper's one frame a step)
    qformer_queries: int = 8
    qformer_layers: int = 8
    qformer_heads: int = 8
    qformer_width: int = 256
    qformer_frames_per_token: int = 1  # k frames side by side per key token (1: the paper's one frame a token)
    max_events: int = 4  # count oracle: counts above this share one code
    force_window: bool = False
    force_window_s: float = 0.9
    force_taps: int = 10
    force_loss_weight: float = 0.1
    visual_frames: int = 1
    visual_stride_s: float = 1.5
    attention: str = "joint"
    latent_noise: float = 0.0  # std of N(0, s^2) added to the memory encoder's output, training only (beyond the paper)

    def __post_init__(self):
        if not self.latent_noise >= 0:
            raise ValueError(f"memory.latent_noise: expected a std >= 0, got {self.latent_noise!r}")
        if self.row == BASELINE_ROW and self.name != "none":
            raise ValueError(f"memory ({self.name}): row {BASELINE_ROW!r} is the memoryless baseline's (conf/memory/"
                             f"none.yaml, which every variant's defaults start from): set `row:` in "
                             f"conf/memory/{self.name}.yaml to the id its results should be reported under")
        if self.attention not in MEMORY_ATTENTIONS:
            raise ValueError(f"memory.attention: {self.attention!r} not in {MEMORY_ATTENTIONS}")
        if self.attention == "cached" and self.encoder == "none" and not self.state_window:
            raise ValueError(f"memory ({self.name}): attention=cached needs memory tokens after the actions "
                             "(an encoder or the state window)")
        if self.long_history not in LONG_HISTORIES:
            raise ValueError(f"memory.long_history: {self.long_history!r} not in {LONG_HISTORIES}")
        if (self.long_history == "none") != (self.encoder == "none"):
            raise ValueError(f"memory ({self.name}): long_history={self.long_history!r} needs an encoder and "
                             f"encoder={self.encoder!r} needs a long history")
        if self.encoder != "none":
            self._check_kind()
        if self.visual_frames < 1:
            raise ValueError(f"memory.visual_frames must be >= 1, got {self.visual_frames}")

    def _check_kind(self) -> None:
        from fmvla.policy.memories import kind_class, registered  # lazily: the kinds load torch

        kind = kind_class(self.encoder)
        if self.long_history not in kind.histories:
            readers = [n for n in registered() if self.long_history in kind_class(n).histories]
            raise ValueError(f"memory ({self.name}): the {self.encoder} encoder reads long_history "
                             f"{list(kind.histories)}, not {self.long_history!r} (read by: "
                             f"{', '.join(f'the {r} encoder' for r in readers) or 'no encoder'})")
        kind(self).check()


@dataclass
class PolicyConfig:
    obs: str = "rgb"  # rgb: head + wrist cameras through the vision tower; lowdim: visible object state
    cameras: tuple = ("head", "right_wrist", "left_wrist")
    image_dropout: float = 0.4  # per view, training only
    lowdim_dim: int = 0  # object_state width (set from the data)
    lowdim_fourier_bands: int = 0  # 0: the lowdim token is a linear map of the values; n: of them + n octaves of sines/cosines
    state_dim: int = 16
    state_bins: int = 256
    state_tokens: str = "embedding"  # embedding: one token per discretised dim; text: "State: 12 200 ..." in the prompt;
    #                                continuous: one token, a linear map of the normalised state (as pi0)
    state_bin_embedding: str = "table"  # table: a free vector per bin (pi0.5-like); fourier: a linear map of
    #                                    the bin centre's Fourier features, so neighbouring bins start close
    action_dim: int = 14  # the env's real action dims; the loss covers only these
    action_pad_dim: int = 32  # pi0.5's action width
    horizon: int = 30
    max_text_tokens: int = 80  # conf/model/vla.yaml: the byte tokenizer spells the longest instruction in ~75
    flow_steps: int = 10
    time_beta: tuple = (1.5, 1.0)
    time_min: float = 0.001
    control_freq: float = 20.0
    memory: MemoryConfig = field(default_factory=MemoryConfig)

    def __post_init__(self):
        if self.obs not in ("rgb", "lowdim"):
            raise ValueError(f"obs: {self.obs!r} must be 'rgb' or 'lowdim'")
        if self.state_tokens not in STATE_TOKENS:
            raise ValueError(f"state_tokens: {self.state_tokens!r} must be one of {STATE_TOKENS}")
        if self.state_bin_embedding not in ("table", "fourier"):
            raise ValueError(f"state_bin_embedding: {self.state_bin_embedding!r} must be 'table' or 'fourier'")
        if not (isinstance(self.lowdim_fourier_bands, int) and 0 <= self.lowdim_fourier_bands <= 12):
            raise ValueError(f"lowdim_fourier_bands: {self.lowdim_fourier_bands!r} must be an integer in [0, 12]")
        if self.action_dim > self.action_pad_dim:
            raise ValueError(f"action_dim {self.action_dim} > action_pad_dim {self.action_pad_dim}")

    @classmethod
    def from_dict(cls, d: dict, where: str = "policy") -> PolicyConfig:
        d = dict(d)
        d["memory"] = dataclass_from_dict(MemoryConfig, d.get("memory"), f"{where}.memory")
        return dataclass_from_dict(cls, d, where)

    def steps(self, seconds: float) -> int:
        return int(round(seconds * self.control_freq))
