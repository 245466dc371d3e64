"""Model configs that need no torch, each defined once here: the projector's (policy/projector.py), the
trunk's (policy/trunk.py) and the BAKU image encoder's (policy/baku.py). Those modules re-export them.
Here, not there, so that the torch-free training settings (policy/train_config.py) take their CLI
defaults from these very fields, and `PolicyConfig` (policy/trunk_policy.py) holds a typed `BakuConfig`
without importing policy/baku.py (which imports it).
"""
from __future__ import annotations

from dataclasses import dataclass

PROJ_NORMS = ("none", "layernorm")


@dataclass
class ProjectorConfig:
    in_dim: int = 2048       # backbone channels (taken from the feature store)
    num_layers: int = 4      # selected backbone layers (taken from the feature store)
    d_conv: int = 256        # the definition of TrainConfig.d_conv's default
    conv_layers: int = 1
    d_repr: int = 512
    shared: bool = True      # one projector for all views (else one per view); TrainConfig.shared_projector's default
    norm: str = "none"       # token normalisation before each layer's conv: none | layernorm


@dataclass
class TrunkConfig:
    d_in: int = 512
    width: int = 256
    layers: int = 8
    heads: int = 4
    dropout: float = 0.1     # the definition of TrainConfig.dropout's default
    max_tokens: int = 16
    out_proj: bool = False   # a Linear(width, width, no bias) after the final LayerNorm (upstream BAKU's lm_head)


AUGS = ("none", "shift")
# BAKU's ResNet-18 blocks (policy/baku.py BakuEncoder): (in, out, stride) of layer1.0..layer2.1
BLOCKS = ((64, 64, 1), (64, 64, 1), (64, 128, 2), (128, 128, 1))
BLOCK_CHANNELS = tuple(c_out for _, c_out, _ in BLOCKS)
FINE_SCALE_M = 0.01   # the fine channels tanh(offset to the hand / this, m): the state control's default and the oracle's
BAKU_POLICIES = ("baku", "evo0")   # the policies that read a BakuConfig (policy/baku.py; registry policy/factory.py)


@dataclass
class BakuConfig:
    """The BAKU image encoder's settings (POLICY=baku / evo0: PolicyConfig.baku)."""
    image_size: int = 128         # square input H = W; the store holds the images at this size
    film: bool = True             # FiLM the 4 ResNet blocks on the language feature
    imagenet_norm: bool = False   # BAKU's LIBERO config feeds [0, 1] images (norm: false)
    aug: str = "none"             # "shift": DrQ random shift by up to +-4 px, training mode only
    fusion_heads: int = 4         # Evo-0: heads of the cross-attention (width 128)

    def __post_init__(self):
        if self.aug not in AUGS:
            raise ValueError(f"BakuConfig.aug={self.aug!r}; valid: {', '.join(AUGS)}")
        if BLOCK_CHANNELS[-1] % self.fusion_heads:
            raise ValueError(f"BakuConfig.fusion_heads={self.fusion_heads} must divide {BLOCK_CHANNELS[-1]}")
