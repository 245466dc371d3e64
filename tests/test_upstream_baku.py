"""Upstream BAKU's training choices as config values (siddhanthaldar/BAKU): the Gaussian NLL head loss,
orthogonal init with a N(0, 1) ACTION token, the output Linear after the trunk, weight decay on every
parameter; BAKU's defaults, each available to every policy, and the project's choices unchanged."""
from __future__ import annotations

import math

import pytest
import torch

from policy.heads import NLL_STD, MLPHead, MLPHeadConfig
from policy.train_config import TrainConfig
from policy.trunk_policy import PolicyConfig


def test_nll_is_50_mse_plus_the_normal_constant():
    head = MLPHead(MLPHeadConfig(d_in=8, hidden=16, chunk=3, action_dim=7, loss="nll"))
    mse = MLPHead(MLPHeadConfig(d_in=8, hidden=16, chunk=3, action_dim=7, loss="mse"))
    mse.load_state_dict(head.state_dict())
    torch.manual_seed(0)
    h, target = torch.randn(4, 8), torch.rand(4, 3, 7) * 2 - 1
    mask = torch.tensor([[1, 1, 1], [1, 1, 0], [1, 0, 0], [1, 1, 1]], dtype=torch.bool)
    nll, _ = head.loss(h, target, mask)
    m, _ = mse.loss(h, target, mask)
    const = math.log(NLL_STD) + 0.5 * math.log(2 * math.pi)
    assert abs(nll.item() - (m.item() / (2 * NLL_STD ** 2) + const)) < 1e-5
    # BAKU's own loss: -Normal(mu, 0.1).log_prob(target).mean() over the unmasked steps
    mu = head(h)
    ref = -torch.distributions.Normal(mu, NLL_STD).log_prob(target)[mask].mean()
    assert abs(nll.item() - ref.item()) < 1e-4


def test_baku_defaults_follow_upstream_and_other_policies_keep_theirs():
    b = TrainConfig(policy="baku")
    assert (b.init, b.out_proj, b.decay_all, b.head_options) == ("orthogonal", True, True, "loss=nll")
    e = TrainConfig(policy="evo0", head_options="loss=l1")          # an explicit loss is kept
    assert (e.init, e.head_options) == ("orthogonal", "loss=l1")
    g = TrainConfig(policy="geoaware")
    assert (g.init, g.out_proj, g.decay_all, g.head_options) == ("default", False, False, "")
    b0 = TrainConfig(policy="baku", init="default", out_proj=False, decay_all=False, head_options="loss=mse")
    assert (b0.init, b0.out_proj, b0.decay_all, b0.head_options) == ("default", False, False, "loss=mse")
    with pytest.raises(ValueError, match="init must be default, orthogonal or auto"):
        TrainConfig(init="xavier").check_values()


def test_orthogonal_init_and_output_projection():
    from policy.factory import build_policy
    torch.manual_seed(0)
    cfg = PolicyConfig(name="blind", init="orthogonal")
    cfg.trunk.out_proj = True
    p = build_policy(cfg)
    w = p.trunk.blocks[0].attn.qkv.weight                      # [768, 256]: orthonormal columns
    assert torch.allclose(w.T @ w, torch.eye(w.shape[1]), atol=1e-4)
    assert float(p.trunk.blocks[0].attn.qkv.bias.detach().abs().max()) == 0.0
    assert 0.7 < float(p.action_token.std()) < 1.3             # N(0, 1), not N(0, 0.02)
    assert p.trunk.out.weight.shape == (256, 256) and p.trunk.out.bias is None
    torch.manual_seed(0)
    d = build_policy(PolicyConfig(name="blind"))
    assert float(d.action_token.std()) < 0.05 and not hasattr(d.trunk, "out")
    # the default path draws what it drew before the option existed: the same weights for the same seed
    torch.manual_seed(0)
    d2 = build_policy(PolicyConfig.from_dict({k: v for k, v in PolicyConfig(name="blind").to_dict().items() if k != "init"}))
    assert all(torch.equal(a, b) for a, b in zip(d.state_dict().values(), d2.state_dict().values()))
    with pytest.raises(ValueError, match="unknown init 'xavier'"):
        build_policy(PolicyConfig(name="blind", init="xavier"))


def test_decay_all_puts_every_parameter_under_weight_decay():
    from policy.factory import build_policy
    from policy.training import make_optimizer
    p = build_policy(PolicyConfig(name="blind"))
    n = sum(1 for q in p.parameters() if q.requires_grad)
    groups = make_optimizer(p, TrainConfig(policy="blind", decay_all=True)).param_groups
    assert len(groups[0]["params"]) == n and not groups[1]["params"] and groups[0]["weight_decay"] == 1e-4
    groups = make_optimizer(p, TrainConfig(policy="blind")).param_groups
    assert 0 < len(groups[1]["params"]) < n and all(q.dim() < 2 for q in groups[1]["params"])
