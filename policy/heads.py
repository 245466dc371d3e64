"""Action heads. `mlp`: deterministic regression of an action chunk (BAKU): width -> 256 -> 256 ->
K x 7, tanh (LIBERO actions lie in [-1, 1]); loss = MSE over the chunk (BAKU's; `loss=l1`: mean absolute
error, ACT's choice: where the demos disagree it fits their median, not their mean), masked past the
episode end."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from common.conventions import ACTION_DIM


@dataclass
class MLPHeadConfig:
    d_in: int = 256
    hidden: int = 256
    chunk: int = 10
    action_dim: int = ACTION_DIM
    loss: str = "mse"          # mse (BAKU) or l1 (ACT)


MLP_LOSSES = ("mse", "l1")


class MLPHead(nn.Module):
    def __init__(self, cfg: MLPHeadConfig):
        super().__init__()
        if cfg.loss not in MLP_LOSSES:
            raise ValueError(f"head option loss={cfg.loss!r}: valid: {', '.join(MLP_LOSSES)}")
        self.cfg = cfg
        self.net = nn.Sequential(nn.Linear(cfg.d_in, cfg.hidden), nn.ReLU(), nn.Linear(cfg.hidden, cfg.hidden),
                                 nn.ReLU(), nn.Linear(cfg.hidden, cfg.chunk * cfg.action_dim), nn.Tanh())

    def forward(self, h: torch.Tensor) -> torch.Tensor:  # [B, width] -> [B, K, 7]
        return self.net(h).view(-1, self.cfg.chunk, self.cfg.action_dim)

    def loss(self, h: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """Masked MSE (or L1): padded chunk positions (mask False) contribute nothing."""
        diff = self(h) - target
        err = (diff ** 2 if self.cfg.loss == "mse" else diff.abs()).mean(-1)          # [B, K]
        m = mask.to(err.dtype)
        loss = (err * m).sum() / m.sum().clamp(min=1.0)
        return loss, {self.cfg.loss: loss.detach()}

    def predict(self, h: torch.Tensor) -> torch.Tensor:
        return self(h)


from .vqbet import VQBeTHead, VQBeTHeadConfig  # noqa: E402

HEADS = {"mlp": (MLPHeadConfig, MLPHead), "vqbet": (VQBeTHeadConfig, VQBeTHead)}
