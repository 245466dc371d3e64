"""GPT-style decoder-only trunk (nanoGPT's shape, BAKU's sizes): causal self-attention, pre-LayerNorm,
GELU MLP, learned positions, input projection D_repr -> width."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .configs import TrunkConfig   # defined there (no torch: train_config.py reads its defaults)


class CausalSelfAttention(nn.Module):
    def __init__(self, cfg: TrunkConfig):
        super().__init__()
        self.heads, self.dropout = cfg.heads, cfg.dropout
        self.qkv = nn.Linear(cfg.width, 3 * cfg.width)
        self.proj = nn.Linear(cfg.width, cfg.width)
        self.resid_drop = nn.Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [B, N, W]
        B, N, W = x.shape
        q, k, v = self.qkv(x).view(B, N, 3, self.heads, W // self.heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v, is_causal=True, dropout_p=self.dropout if self.training else 0.0)
        return self.resid_drop(self.proj(y.transpose(1, 2).reshape(B, N, W)))


class Block(nn.Module):
    def __init__(self, cfg: TrunkConfig):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(cfg.width), nn.LayerNorm(cfg.width)
        self.attn = CausalSelfAttention(cfg)
        self.mlp = nn.Sequential(nn.Linear(cfg.width, 4 * cfg.width), nn.GELU(), nn.Linear(4 * cfg.width, cfg.width),
                                 nn.Dropout(cfg.dropout))

    def forward(self, x):
        x = x + self.attn(self.ln1(x))
        return x + self.mlp(self.ln2(x))


class GPTTrunk(nn.Module):
    """[B, N, d_in] token embeddings -> [B, N, width] (position i sees positions <= i only)."""

    def __init__(self, cfg: TrunkConfig):
        super().__init__()
        self.cfg = cfg
        self.inp = nn.Linear(cfg.d_in, cfg.width)
        self.pos = nn.Parameter(torch.zeros(1, cfg.max_tokens, cfg.width))
        nn.init.normal_(self.pos, std=0.02)
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.layers))
        self.ln_f = nn.LayerNorm(cfg.width)
        if cfg.out_proj:
            self.out = nn.Linear(cfg.width, cfg.width, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        N = x.shape[1]
        if N > self.cfg.max_tokens:
            raise ValueError(f"{N} tokens exceed the trunk's max_tokens={self.cfg.max_tokens}")
        h = self.drop(self.inp(x) + self.pos[:, :N])
        for blk in self.blocks:
            h = blk(h)
        h = self.ln_f(h)
        return self.out(h) if self.cfg.out_proj else h
