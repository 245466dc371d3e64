"""Action heads. `mlp`: deterministic regression of an action chunk (BAKU): width -> 256 -> 256 ->
K x 7, tanh (LIBERO actions lie in [-1, 1]); loss over the chunk, masked past the episode end: `mse`;
`nll`, upstream BAKU's (`DeterministicHead`: the negative log-likelihood of a normal of std 0.1 about the
prediction, averaged: 50 x the squared error + log(0.1) + log(2 pi) / 2 per element, so its gradient is
50 x MSE's); `l1`, the mean absolute error (ACT's choice: where the demos disagree it fits their median,
not their mean)."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import torch
from torch import nn

from common.conventions import ACTION_DIM


@dataclass
class MLPHeadConfig:
    d_in: int = 256
    hidden: int = 256
    chunk: int = 10
    action_dim: int = ACTION_DIM
    loss: str = "mse"          # mse, nll (upstream BAKU's: Gaussian NLL, std NLL_STD) or l1 (ACT)


MLP_LOSSES = ("mse", "nll", "l1")
NLL_STD = 0.1                  # BAKU's DeterministicHead: std 0.1 about the predicted action
NLL_CONST = math.log(NLL_STD) + 0.5 * math.log(2 * math.pi)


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
        """Masked MSE (or NLL, or L1): padded chunk positions (mask False) contribute nothing."""
        diff = self(h) - target
        if self.cfg.loss == "l1":
            err = diff.abs().mean(-1)                                                  # [B, K]
        elif self.cfg.loss == "nll":
            err = (0.5 * (diff / NLL_STD) ** 2 + NLL_CONST).mean(-1)
        else:
            err = (diff ** 2).mean(-1)
        m = mask.to(err.dtype)
        loss = (err * m).sum() / m.sum().clamp(min=1.0)
        return loss, {self.cfg.loss: loss.detach()}

    def predict(self, h: torch.Tensor) -> torch.Tensor:
        return self(h)


from .vqbet import VQBeTHead, VQBeTHeadConfig  # noqa: E402

HEADS = {"mlp": (MLPHeadConfig, MLPHead), "vqbet": (VQBeTHeadConfig, VQBeTHead)}
HeadConfig = MLPHeadConfig | VQBeTHeadConfig
# Fields of every head config that TrunkPolicy sets from the policy config when it builds the head (trunk.width,
# head_hidden, chunk, action_dim); the other fields are the head's options (PolicyConfig.head_config).
HEAD_FIXED = ("d_in", "hidden", "chunk", "action_dim")


def head_option_names(head: str) -> list[str]:
    return [f.name for f in fields(HEADS[head][0]) if f.name not in HEAD_FIXED]


def make_head_config(head: str, options: dict) -> HeadConfig:
    """The config of head `head` with `options` (its fields but HEAD_FIXED) set, the rest at their defaults."""
    if head not in HEADS:
        raise ValueError(f"unknown head {head!r}; valid: {', '.join(HEADS)}")
    valid = head_option_names(head)
    for key in options:
        if key not in valid:
            raise ValueError(f"head option {key!r} for head {head!r}: valid: {', '.join(valid) or 'none'}")
    return HEADS[head][0](**options)


def head_config_options(cfg: HeadConfig) -> dict:
    """A head config's options (its fields but HEAD_FIXED): what PolicyConfig.to_dict records."""
    return {k: v for k, v in asdict(cfg).items() if k not in HEAD_FIXED}
