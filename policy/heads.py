"""Action heads. `mlp`: deterministic regression of an action chunk (BAKU): width -> 256 -> 256 ->
K x 7, tanh (LIBERO actions lie in [-1, 1]); loss = MSE over the chunk, masked past the episode end."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from sims.conventions import ACTION_DIM


@dataclass
class MLPHeadConfig:
    d_in: int = 256
    hidden: int = 256
    chunk: int = 10
    action_dim: int = ACTION_DIM


class MLPHead(nn.Module):
    def __init__(self, cfg: MLPHeadConfig):
        super().__init__()
        self.cfg = cfg
        self.net = nn.Sequential(nn.Linear(cfg.d_in, cfg.hidden), nn.ReLU(), nn.Linear(cfg.hidden, cfg.hidden),
                                 nn.ReLU(), nn.Linear(cfg.hidden, cfg.chunk * cfg.action_dim), nn.Tanh())

    def forward(self, h: torch.Tensor) -> torch.Tensor:  # [B, width] -> [B, K, 7]
        return self.net(h).view(-1, self.cfg.chunk, self.cfg.action_dim)

    def loss(self, h: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """Masked MSE: padded chunk positions (mask False) contribute nothing."""
        pred = self(h)
        err = ((pred - target) ** 2).mean(-1)          # [B, K]
        m = mask.to(err.dtype)
        loss = (err * m).sum() / m.sum().clamp(min=1.0)
        return loss, {"mse": loss.detach()}

    def predict(self, h: torch.Tensor) -> torch.Tensor:
        return self(h)


from .vqbet import VQBeTHead, VQBeTHeadConfig  # noqa: E402

HEADS = {"mlp": (MLPHeadConfig, MLPHead), "vqbet": (VQBeTHeadConfig, VQBeTHead)}
