"""The only trainable vision part: frozen-backbone tokens of L layers -> one D_repr vector per view.

Per layer: Conv1d over the token sequence (channels C -> D_conv, kernel 1 = a per-token linear map,
then ReLU; `conv_layers=2` adds a kernel-3 conv that mixes neighbouring tokens), adaptive average
pooling over tokens to one vector; the L vectors are concatenated and an MLP maps them to D_repr.
Defaults: D_conv 256, one conv layer, D_repr 512; one projector shared by both views. `norm="layernorm"`
LayerNorms each layer's tokens over their channels before its conv (VGGT's own heads normalise the
aggregator's tokens first; the layers of VGGT-1B may differ in scale); `none` (the paper's design) feeds
them as stored.
"""
from __future__ import annotations

import torch
from torch import nn

from .configs import PROJ_NORMS, ProjectorConfig   # defined there (no torch: train_config.py reads its defaults)


class LayerConv(nn.Module):
    def __init__(self, cfg: ProjectorConfig):
        super().__init__()
        if cfg.norm not in PROJ_NORMS:
            raise ValueError(f"unknown projector norm {cfg.norm!r}; valid: {', '.join(PROJ_NORMS)}")
        self.norm = nn.LayerNorm(cfg.in_dim) if cfg.norm == "layernorm" else nn.Identity()
        mods: list[nn.Module] = [nn.Conv1d(cfg.in_dim, cfg.d_conv, kernel_size=1), nn.ReLU()]
        for _ in range(cfg.conv_layers - 1):
            mods += [nn.Conv1d(cfg.d_conv, cfg.d_conv, kernel_size=3, padding=1), nn.ReLU()]
        self.net = nn.Sequential(*mods)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [N, P, C] -> [N, D_conv]
        return self.net(self.norm(x).transpose(1, 2)).mean(dim=-1)  # adaptive average pooling to length 1


class ViewProjector(nn.Module):
    def __init__(self, cfg: ProjectorConfig):
        super().__init__()
        self.convs = nn.ModuleList(LayerConv(cfg) for _ in range(cfg.num_layers))
        self.mlp = nn.Sequential(nn.Linear(cfg.num_layers * cfg.d_conv, cfg.d_repr), nn.ReLU(),
                                 nn.Linear(cfg.d_repr, cfg.d_repr))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [N, L, P, C] -> [N, D_repr]
        return self.mlp(torch.cat([conv(x[:, i]) for i, conv in enumerate(self.convs)], dim=-1))


class Projector(nn.Module):
    """tokens [B, V, L, P, C] -> view embeddings [B, V, D_repr]."""

    def __init__(self, cfg: ProjectorConfig, num_views: int = 2):
        super().__init__()
        self.cfg = cfg
        n = 1 if cfg.shared else num_views
        self.views = nn.ModuleList(ViewProjector(cfg) for _ in range(n))

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        B, V, L, P, C = tokens.shape
        if L != self.cfg.num_layers or C != self.cfg.in_dim:
            raise ValueError(f"projector expects {self.cfg.num_layers} layers x {self.cfg.in_dim} channels, "
                             f"got tokens {tuple(tokens.shape)}")
        if self.cfg.shared:
            return self.views[0](tokens.reshape(B * V, L, P, C)).reshape(B, V, -1)
        return torch.stack([self.views[v](tokens[:, v]) for v in range(V)], dim=1)
