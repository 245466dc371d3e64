"""Language and proprioception encoders (BAKU): stored sentence embedding / 8-D proprio -> D_repr."""
from __future__ import annotations

from dataclasses import dataclass

from torch import nn

from common.conventions import PROPRIO_DIM

from .language import LANG_DIM


@dataclass
class EncoderConfig:
    lang_dim: int = LANG_DIM         # all-MiniLM-L6-v2 (policy/language.py)
    proprio_dim: int = PROPRIO_DIM   # eef pos (3) + axis-angle (3) + gripper qpos (2)
    d_repr: int = 512
    hidden: int = 512


def lang_encoder(cfg: EncoderConfig) -> nn.Module:
    return nn.Sequential(nn.Linear(cfg.lang_dim, cfg.hidden), nn.ReLU(), nn.Linear(cfg.hidden, cfg.d_repr))


def proprio_encoder(cfg: EncoderConfig) -> nn.Module:
    return nn.Sequential(nn.Linear(cfg.proprio_dim, cfg.hidden), nn.ReLU(), nn.Linear(cfg.hidden, cfg.d_repr))
