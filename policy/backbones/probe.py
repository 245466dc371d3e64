"""Does a frozen backbone's token say where things are? A probe with the shape of the paper's projector.

    err_cm = probe_error(tokens, xy, train_idx, test_idx)

tokens [N, V, L, P, C] (N scenes, V views, L layers, P tokens, C channels), xy [N, 2] metres. The probe is
the projector's shape (policy/projector.py): per layer a pointwise map (a 1 x 1 convolution over the
tokens) + ReLU, average pooling over the tokens of each view, then one linear map of the pooled vectors
of every view and layer to (x, y). Trained with AdamW on the training scenes (inputs standardised by
their statistics), it reports the held-out mean Euclidean error in centimetres, and the same for the
mean of the training targets (what a probe that learnt nothing gets).
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn


class ProjectorProbe(nn.Module):
    def __init__(self, V: int, L: int, C: int, width: int = 64):
        super().__init__()
        self.conv = nn.ModuleList(nn.Linear(C, width) for _ in range(L))
        self.out = nn.Linear(V * L * width, 2)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        N, V, L = tokens.shape[:3]
        pooled = [torch.relu(self.conv[l](tokens[:, :, l])).mean(dim=2) for l in range(L)]   # [N, V, width] each
        return self.out(torch.stack(pooled, dim=2).reshape(N, -1))


def probe_error(tokens: np.ndarray, xy: np.ndarray, train_idx: np.ndarray, test_idx: np.ndarray, *,
                steps: int = 600, lr: float = 3e-3, weight_decay: float = 1e-3, width: int = 64, seed: int = 0) -> dict:
    """{"probe_err_cm": held-out error, "probe_mean_cm": the mean predictor's, "probe_train_cm"}."""
    torch.manual_seed(seed)
    x = torch.as_tensor(tokens, dtype=torch.float32)
    mu = x[train_idx].mean(dim=(0, 3), keepdim=True)
    sd = x[train_idx].std(dim=(0, 3), keepdim=True).clamp(min=1e-6)
    x = (x - mu) / sd
    y = torch.as_tensor(xy, dtype=torch.float32)
    y_mu, y_sd = y[train_idx].mean(0), y[train_idx].std(0).clamp(min=1e-6)
    yn = (y - y_mu) / y_sd
    N, V, L, P, C = x.shape
    probe = ProjectorProbe(V, L, C, width)
    opt = torch.optim.AdamW(probe.parameters(), lr=lr, weight_decay=weight_decay)
    tr, te = torch.as_tensor(train_idx), torch.as_tensor(test_idx)
    for _ in range(steps):
        loss = ((probe(x[tr]) - yn[tr]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        pred = probe(x) * y_sd + y_mu
    err = lambda p, idx: float((p[idx] - y[idx]).norm(dim=-1).mean() * 100)
    return {"probe_err_cm": err(pred, te), "probe_train_cm": err(pred, tr),
            "probe_mean_cm": err(y_mu.expand_as(y), te)}
