"""Build a policy by name from one config (the one place that knows every policy and head)."""
from __future__ import annotations

from torch import nn

from .geoaware import GeoAwarePolicy, PolicyConfig, StatePolicy

POLICIES = {"geoaware": GeoAwarePolicy, "state": StatePolicy}   # state: a diagnostic control


def build_policy(cfg: PolicyConfig) -> nn.Module:
    if cfg.name not in POLICIES:
        raise ValueError(f"unknown policy {cfg.name!r}; valid: {', '.join(POLICIES)}")
    return POLICIES[cfg.name](cfg)
