"""VQ-BeT head (policy/vqbet.py): multimodal chunks, padding, the two training stages, checkpoints,
and the head inside GeoAwarePolicy. CPU, seeded, a few seconds."""
from __future__ import annotations

import io
import json

import pytest
import torch
from torch import nn

from policy.factory import build_policy
from policy.trunk_policy import PolicyConfig
from policy.heads import HEADS, MLPHead, MLPHeadConfig
from policy.vqbet import VQBeTHead, VQBeTHeadConfig, hold_last_valid

K, A = 10, 7
N_OBS, D_OBS, D = 8, 16, 32          # observations, their size, the feature width fed to the heads


def l1(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a - b).abs().mean((-1, -2))


class Bimodal:
    """N_OBS fixed observations; after each, chunk A or chunk B with probability 1/2 (+ noise 0.02).
    The modes are far apart (mean |A - B| / 2 ~ 0.5) and vary smoothly with a scalar s per observation."""

    def __init__(self):
        g = torch.Generator().manual_seed(0)
        self.obs = torch.randn(N_OBS, D_OBS, generator=g)
        self.base = (torch.rand(A, generator=g) * 0.4 + 0.3) * torch.where(torch.rand(A, generator=g) < 0.5, -1.0, 1.0)
        self.slope = torch.randn(A, generator=g)
        self.slope = self.slope / self.slope.abs().max()
        self.modes = self.make(torch.linspace(-1, 1, N_OBS))              # [N_OBS, 2, K, A]

    def make(self, s: torch.Tensor) -> torch.Tensor:
        ramp = torch.linspace(0, 1, K)[:, None]
        s = s[:, None, None]
        a = self.base + 0.2 * s * ramp * self.slope + 0.1 * ramp
        b = -self.base + 0.2 * s * ramp - 0.1 * ramp
        return torch.stack([a, b], 1).clamp(-1, 1)

    def batch(self, n: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        i, m = torch.randint(0, N_OBS, (n,), generator=g), torch.randint(0, 2, (n,), generator=g)
        return i, self.modes[i, m] + 0.02 * torch.randn(n, K, A, generator=g)

    def nearest(self, pred: torch.Tensor, i: torch.Tensor) -> tuple[float, torch.Tensor]:
        """Mean over rows of the L1 error to the nearer mode, and which mode is nearer."""
        e = l1(pred[:, None], self.modes[i])                               # [n, 2]
        return float(e.min(1).values.mean()), e.argmin(1)

    @property
    def collapse(self) -> float:
        """Nearest-mode error of predicting the mean of the two modes."""
        return float(l1(self.modes[:, 0], self.modes[:, 1]).mean() / 2)


def obs_encoder() -> nn.Module:
    torch.manual_seed(1)
    return nn.Sequential(nn.Linear(D_OBS, D), nn.ReLU(), nn.Linear(D, D))


def full(n: int) -> torch.Tensor:
    return torch.ones(n, K, dtype=torch.bool)


def train_stage1(head: VQBeTHead, chunks_fn, steps: int, batch: int = 64) -> None:
    """Stage 1 as in the reference: Adam lr 1e-3, weight decay 1e-4, on the chunks alone."""
    head.train()
    opt = torch.optim.Adam(head.vqvae_parameters(), lr=1e-3, weight_decay=1e-4)
    for _ in range(steps):
        loss, _ = head.vqvae_loss(chunks_fn(batch), full(batch))
        opt.zero_grad()
        loss.backward()
        opt.step()
    head.freeze_vqvae()


def fit(enc: nn.Module, head: nn.Module, data: "Bimodal", gen: torch.Generator, steps: int) -> dict:
    """Train encoder + head with the head's own loss (AdamW 1e-3, batch 64); the last step's info."""
    opt = torch.optim.AdamW([*enc.parameters(), *(p for p in head.parameters() if p.requires_grad)], lr=1e-3)
    for _ in range(steps):
        i, y = data.batch(64, gen)
        loss, info = head.loss(enc(data.obs[i]), y, full(64))
        opt.zero_grad()
        loss.backward()
        opt.step()
    return info


@pytest.fixture(scope="module")
def bimodal():
    """Both heads trained on the bimodal data (MLP: 300 steps; VQ-BeT: 500 stage-1 + 400 stage-2)."""
    data, gen = Bimodal(), torch.Generator().manual_seed(1)
    torch.manual_seed(0)
    enc_mlp, mlp = obs_encoder(), MLPHead(MLPHeadConfig(d_in=D, hidden=64))
    fit(enc_mlp, mlp, data, gen, 300)

    torch.manual_seed(0)
    enc_vq, head = obs_encoder(), VQBeTHead(VQBeTHeadConfig(d_in=D, hidden=64))
    train_stage1(head, lambda n: data.batch(n, gen)[1], steps=500)
    head.train()
    info = fit(enc_vq, head, data, gen, 400)
    return data, (enc_mlp.eval(), mlp.eval()), (enc_vq.eval(), head.eval()), info


def test_vqbet_keeps_both_modes_where_the_mlp_head_averages_them(bimodal):
    data, (enc_mlp, mlp), (enc_vq, head), info = bimodal
    i = torch.arange(N_OBS).repeat(8)                                        # 64 queries, 8 per observation
    with torch.no_grad():
        err_mlp, _ = data.nearest(mlp.predict(enc_mlp(data.obs[i])), i)
        err_vq, _ = data.nearest(head.predict(enc_vq(data.obs[i])), i)
    collapse = data.collapse
    print(f"\nbimodal nearest-mode L1: mean-collapse {collapse:.4f}, MLP head {err_mlp:.4f}, VQ-BeT argmax {err_vq:.4f}; "
          f"last stage-2 info {({k: round(float(v), 4) for k, v in info.items()})}")
    assert collapse > 0.4
    assert err_mlp > 0.8 * collapse                                          # the MLP predicts the mean
    assert err_vq < 0.25 * collapse, (err_vq, collapse)
    assert err_vq < 0.05


def test_sampling_draws_both_modes(bimodal):
    data, _, (enc_vq, head), _ = bimodal
    i = torch.arange(N_OBS).repeat(16)                                       # 128 draws, 16 per observation
    head.cfg.sample = True
    try:
        torch.manual_seed(3)
        with torch.no_grad():
            err, which = data.nearest(head.predict(enc_vq(data.obs[i])), i)
    finally:
        head.cfg.sample = False
    frac_b = float(which.float().mean())
    per_obs = which.view(16, N_OBS).float().mean(0)                           # fraction of mode B per observation
    print(f"\nsampled: nearest-mode L1 {err:.4f}, fraction of mode B {frac_b:.2f}, per observation {per_obs.tolist()}")
    assert err < 0.25 * data.collapse
    assert 0.3 < frac_b < 0.7
    assert int(((per_obs > 0) & (per_obs < 1)).sum()) >= N_OBS - 1           # both modes after (nearly) every observation


def test_vqvae_reconstructs_held_out_chunks(bimodal):
    data, _, (_, head), _ = bimodal
    g = torch.Generator().manual_seed(2)
    s = torch.rand(256, generator=g) * 2 - 1                                 # observations not in the training set
    held = data.make(s)[torch.arange(256), torch.randint(0, 2, (256,), generator=g)] + 0.02 * torch.randn(256, K, A, generator=g)
    before = {k: v.clone() for k, v in head.state_dict().items()}
    with torch.no_grad():
        _, info = head.vqvae_loss(held, full(256))
    recon = float(info["recon_l1"])
    print(f"\nVQ-VAE held-out reconstruction L1 {recon:.4f} (mean-collapse error {data.collapse:.4f}, noise std 0.02)")
    assert recon < 0.1
    assert all(torch.equal(before[k], v) for k, v in head.state_dict().items())   # frozen: no EMA update


def test_padded_steps_hold_the_last_action_and_do_not_change_the_loss():
    torch.manual_seed(0)
    chunks = torch.rand(3, K, A) * 2 - 1
    mask = torch.zeros(3, K, dtype=torch.bool)
    for row, n in enumerate((K, 6, 1)):
        mask[row, :n] = True
    held = chunks.clone()
    held[1, 6:] = chunks[1, 5]
    held[2, 1:] = chunks[2, 0]
    garbage = chunks.clone()
    garbage[~mask] = 0.0                                                     # the store's zero padding
    assert torch.equal(hold_last_valid(garbage, mask), held)

    head = VQBeTHead(VQBeTHeadConfig(d_in=D, hidden=32))
    train_stage1(head, lambda n: torch.rand(n, K, A) * 2 - 1, steps=20)
    assert torch.equal(head.encode(garbage, mask), head.encode(held, full(3)))
    h = torch.randn(3, D, requires_grad=True)
    loss_a, _ = head.loss(h, garbage, mask)
    (ga,) = torch.autograd.grad(loss_a, h)
    other = chunks.clone()
    other[~mask] = 123.0                                                     # anything past the episode end
    loss_b, _ = head.loss(h, other, mask)
    (gb,) = torch.autograd.grad(loss_b, h)
    assert torch.equal(loss_a, loss_b) and torch.equal(ga, gb)
    # and the same for stage 1
    head2 = VQBeTHead(VQBeTHeadConfig(d_in=D, hidden=32)).eval()
    assert torch.equal(head2.vqvae_loss(garbage, mask)[0], head2.vqvae_loss(other, mask)[0])


def test_stage2_needs_a_frozen_vqvae_and_checkpoints_keep_it():
    torch.manual_seed(0)
    head = VQBeTHead(VQBeTHeadConfig(d_in=D, hidden=32))
    h, y = torch.randn(4, D), torch.rand(4, K, A) * 2 - 1
    with pytest.raises(RuntimeError, match="VQ-VAE is not trained"):
        head.loss(h, y, full(4))
    with pytest.raises(RuntimeError, match="VQ-VAE is not trained"):
        head.predict(h)
    train_stage1(head, lambda n: torch.rand(n, K, A) * 2 - 1, steps=20)
    assert bool(head.vq_trained) and not any(p.requires_grad for p in head.vqvae.parameters())
    head.train()
    assert not head.vqvae.training                                           # policy.train() keeps it in eval
    codebook = head.vqvae.rvq.layers[0]._codebook.embed.clone()
    loss, info = head.loss(h, y, full(4))
    loss.backward()
    assert torch.equal(codebook, head.vqvae.rvq.layers[0]._codebook.embed)   # no EMA update in stage 2
    assert set(info) >= {"focal_primary", "focal_secondary", "offset_l1", "code_acc_primary"}
    assert head.vqvae.encoder[0].weight.grad is None and head.offset_net[0].weight.grad is not None

    buf = io.BytesIO()
    torch.save(head.state_dict(), buf)
    buf.seek(0)
    torch.manual_seed(5)
    fresh = VQBeTHead(VQBeTHeadConfig(d_in=D, hidden=32))
    assert not bool(fresh.vq_trained)
    fresh.load_state_dict(torch.load(buf))
    assert bool(fresh.vq_trained) and not any(p.requires_grad for p in fresh.vqvae.parameters())
    head.eval()
    fresh.eval()
    q = torch.randn(6, D)
    assert torch.equal(head.predict(q), fresh.predict(q))
    assert head.predict(q).abs().max() <= 1.0


def test_geoaware_policy_with_the_vqbet_head():
    assert "vqbet" in HEADS
    cfg = PolicyConfig(head="vqbet", head_config=VQBeTHeadConfig(codebook_size=8, offset_weight=50.0))
    cfg.projector.in_dim, cfg.projector.num_layers = 128, 4                  # vggt-tiny tokens, as tests/test_train.py
    cfg.trunk.dropout = 0.0
    assert PolicyConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    torch.manual_seed(0)
    model = build_policy(cfg)
    head = model.head
    assert isinstance(head, VQBeTHead) and head.needs_stage1 and not getattr(MLPHead, "needs_stage1", False)
    assert (head.cfg.d_in, head.cfg.hidden, head.cfg.chunk, head.cfg.codebook_size, head.cfg.offset_weight) == (256, 256, 10, 8, 50.0)
    B = 2
    batch = {"tokens": torch.randn(B, 2, 4, 86, 128), "lang": torch.randn(B, 384), "proprio": torch.randn(B, 8),
             "actions": torch.rand(B, K, A) * 2 - 1, "mask": torch.tensor([[True] * K, [True] * 4 + [False] * 6])}
    model.train()
    with pytest.raises(RuntimeError, match="VQ-VAE is not trained"):
        model(batch)
    loss1, _ = head.vqvae_loss(batch["actions"], batch["mask"])
    loss1.backward()
    head.freeze_vqvae()
    loss, info = model(batch)
    assert loss.ndim == 0 and torch.isfinite(loss)
    loss.backward()
    assert model.trunk.inp.weight.grad is not None
    # the reported code accuracy is the argmax accuracy: fitting this one batch drives it to 1 and the loss down
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    first = float(loss.detach())
    for _ in range(60):
        loss, info = model(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    last = float(loss.detach())
    assert float(info["code_acc_primary"]) == 1.0 and last < first / 2, (last, first)
    model.eval()
    pred = model.predict(batch)
    assert pred.shape == (B, K, A) and pred.abs().max() <= 1.0
    one = {k: batch[k][:1] for k in ("tokens", "lang", "proprio")}
    assert model.predict(one).shape == (1, K, A)
    # a checkpoint restores a frozen, trained head
    fresh = build_policy(cfg)
    fresh.load_state_dict(model.state_dict())
    fresh.eval()
    assert bool(fresh.head.vq_trained)
    assert torch.equal(fresh.predict(batch), pred)
