"""GeoAware policy: frozen-backbone tokens -> projector (one trunk token per view) -> the shared trunk
(policy/trunk_policy.py: language, proprio, a learned ACTION token, GPT trunk, action head)."""
from __future__ import annotations

import torch

from .projector import Projector
from .trunk_policy import PolicyConfig, TrunkPolicy


class GeoAwarePolicy(TrunkPolicy):
    """The method: backbone tokens obs["tokens"] [B, V, L, P, C] through the projector."""

    obs_keys = ("tokens",)

    def build_observation_encoder(self, cfg: PolicyConfig) -> None:
        self.projector = Projector(cfg.projector, cfg.num_views)

    def observation(self, obs: dict, lang: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """Backbone tokens obs["tokens"] [B, V, L, P, C] -> one trunk token per view [B, V, D_repr]."""
        return self.projector(obs["tokens"])
