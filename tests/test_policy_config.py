"""PolicyConfig's typed configs (the head's, BAKU's) and its dict form: checkpoints and save_pretrained
folders written before the typed configs (`head_options` and `baku` dicts) still load, to the same model."""
import json

import pytest
import torch

from policy.configs import BakuConfig, ProjectorConfig, TrunkConfig
from policy.factory import build_policy
from policy.heads import MLPHeadConfig
from policy.train_config import TrainConfig
from policy.trunk_policy import PolicyConfig
from policy.vqbet import VQBeTHeadConfig


def old_dict(name="baku", head="vqbet", head_options=None, baku=None) -> dict:
    """A policy_config as checkpoints before the typed configs recorded it (a BAKU + VQ-BeT run's, written out)."""
    return {"name": name, "head": head, "chunk": 10, "action_dim": 7, "num_views": 2,
            "projector": {"in_dim": 128, "num_layers": 4, "d_conv": 256, "conv_layers": 1, "d_repr": 512, "shared": True,
                          "norm": "none"},
            "encoders": {"lang_dim": 384, "proprio_dim": 8, "d_repr": 512, "hidden": 512},
            "trunk": {"d_in": 512, "width": 256, "layers": 8, "heads": 4, "dropout": 0.1, "max_tokens": 16,
                      "out_proj": True},
            "head_hidden": 256, "head_options": {"codebook_size": 8} if head_options is None else head_options,
            "state_dim": 0, "state_pos_offsets": [], "state_fine_scale": 0.0,
            "baku": {"image_size": 64, "aug": "none"} if baku is None else baku, "init": "orthogonal"}


def test_an_old_style_dict_loads_to_the_typed_config_and_the_same_model():
    old = old_dict()
    cfg = PolicyConfig.from_dict(old)
    assert cfg.head_config == VQBeTHeadConfig(codebook_size=8) and cfg.baku == BakuConfig(image_size=64)
    assert cfg == PolicyConfig(name="baku", head="vqbet", projector=ProjectorConfig(in_dim=128),
                               trunk=TrunkConfig(out_proj=True), head_config=VQBeTHeadConfig(codebook_size=8),
                               baku=BakuConfig(image_size=64), init="orthogonal")
    new = cfg.to_dict()
    assert "head_options" not in new and new["head_config"]["codebook_size"] == 8 and "d_in" not in new["head_config"]
    assert new["baku"] == {"image_size": 64, "film": True, "imagenet_norm": False, "aug": "none", "fusion_heads": 4}
    assert PolicyConfig.from_dict(json.loads(json.dumps(new))) == cfg            # the new form round-trips
    torch.manual_seed(0)
    a = build_policy(cfg).state_dict()
    torch.manual_seed(0)
    b = build_policy(PolicyConfig.from_dict(json.loads(json.dumps(new)))).state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert build_policy(cfg).head.cfg.codebook_size == 8


def test_old_empty_dicts_give_the_defaults_and_no_baku_config_for_other_policies():
    geo = PolicyConfig.from_dict(old_dict(name="geoaware", head="mlp", head_options={}, baku={}))
    assert geo.head_config == MLPHeadConfig() and geo.baku is None and geo == PolicyConfig(
        projector=ProjectorConfig(in_dim=128), trunk=TrunkConfig(out_proj=True), init="orthogonal")
    baku = PolicyConfig.from_dict(old_dict(head="mlp", head_options={"loss": "nll"}, baku={}))
    assert baku.head_config == MLPHeadConfig(loss="nll") and baku.baku == BakuConfig()   # as BakuConfig(**{}) did
    assert PolicyConfig(name="evo0").baku == BakuConfig() and PolicyConfig(name="state").baku is None
    assert PolicyConfig.from_dict(geo.to_dict()) == geo and geo.to_dict()["baku"] is None


def test_a_bad_head_option_or_head_config_is_refused_in_one_line():
    with pytest.raises(ValueError, match=r"^head option 'foo' for head 'mlp': valid: loss$"):
        PolicyConfig.from_dict(old_dict(head="mlp", head_options={"foo": 1}))
    with pytest.raises(ValueError, match="head option 'foo' for head 'vqbet': valid: n_codebooks, codebook_size"):
        PolicyConfig.from_dict({**old_dict(), "head_config": {"foo": 1}})
    with pytest.raises(ValueError, match="head option 'foo=1' for head 'mlp': expected key=value with key one of: loss"):
        from types import SimpleNamespace
        from policy.training import policy_config
        policy_config(TrainConfig(head_options="foo=1"), SimpleNamespace(V=2, C=128, L=4, state_dim=0))
    with pytest.raises(ValueError, match="head 'vqbet' takes a VQBeTHeadConfig, got head_config MLPHeadConfig"):
        build_policy(PolicyConfig(name="blind", head="vqbet", head_config=MLPHeadConfig()))


def test_the_cli_defaults_of_model_options_are_the_model_configs():
    tc = TrainConfig()
    assert (tc.d_conv, tc.conv_layers, tc.shared_projector, tc.proj_norm) == (
        ProjectorConfig.d_conv, ProjectorConfig.conv_layers, ProjectorConfig.shared, ProjectorConfig.norm)
    assert (tc.dropout, tc.aug) == (TrunkConfig.dropout, BakuConfig.aug)
