"""Build a policy by name from one config (the one place that knows every policy and head)."""
from __future__ import annotations

from torch import nn

from .baku import BakuPolicy, Evo0BakuPolicy
from .controls import BlindPolicy, StatePolicy
from .geoaware import GeoAwarePolicy
from .trunk_policy import PolicyConfig

# baku (HEAD=vqbet: VQ-BeT BAKU) and evo0 are the paper's baselines (policy/baku.py); state and blind
# are controls, never baselines: privileged object poses instead of images, and nothing
POLICIES = {"geoaware": GeoAwarePolicy, "baku": BakuPolicy, "evo0": Evo0BakuPolicy,
            "state": StatePolicy, "blind": BlindPolicy}


def build_policy(cfg: PolicyConfig) -> nn.Module:
    if cfg.name not in POLICIES:
        raise ValueError(f"unknown policy {cfg.name!r}; valid: {', '.join(POLICIES)}")
    return POLICIES[cfg.name](cfg)
