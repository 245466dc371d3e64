"""BAKU's encoder, the BAKU and Evo-0 BAKU policies (policy/baku.py), on 32 px images."""
import pytest
import torch
from torch import nn

from policy.baku import (PATCH_START, BakuConfig, BakuEncoder, BakuPolicy, Evo0BakuPolicy, SpatialSoftmax,
                         random_shift)
from policy.trunk_policy import PolicyConfig
from policy.vqbet import VQBeTHeadConfig

S, V, C_TINY = 32, 2, 128      # image size, views, vggt-tiny token channels
P_TINY = PATCH_START + 4       # tokens per frame: camera + 4 registers + a 2 x 2 patch grid


def make_cfg(name="baku", **baku) -> PolicyConfig:
    cfg = PolicyConfig(name=name)
    cfg.projector.in_dim, cfg.projector.num_layers = C_TINY, 1
    cfg.trunk.dropout = 0.0
    cfg.baku = BakuConfig(image_size=S, **baku)
    return cfg


def make_policy(cls=BakuPolicy, **baku) -> nn.Module:
    torch.manual_seed(0)
    return cls(make_cfg(**baku)).eval()


def make_batch(B=2, seed=1) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {"images": torch.randint(0, 256, (B, V, S, S, 3), dtype=torch.uint8, generator=g),
            "tokens": torch.randn(B, V, 1, P_TINY, C_TINY, generator=g),
            "lang": torch.randn(B, 384, generator=g), "proprio": torch.randn(B, 8, generator=g),
            "actions": torch.rand(B, 10, 7, generator=g) * 2 - 1, "mask": torch.ones(B, 10, dtype=torch.bool)}


def views(policy, batch, **override) -> torch.Tensor:
    b = {**batch, **override}
    with torch.no_grad():
        return policy.observation({k: b[k] for k in policy.obs_keys}, b["lang"], b["proprio"])   # [B, V, 512]


def test_instruction_changes_features_through_film_only():
    policy, batch = make_policy(), make_batch()
    other_lang = torch.randn(2, 384)
    base = views(policy, batch)
    assert base.shape == (2, V, 512)
    assert (views(policy, batch, lang=other_lang) - base).abs().max() > 1e-3
    with torch.no_grad():
        for linear in policy.vision.film:
            linear.weight.zero_()
            linear.bias.zero_()
    assert torch.equal(views(policy, batch, lang=other_lang), views(policy, batch))


def test_film_off_has_no_film_parameters_and_ignores_language():
    policy, batch = make_policy(film=False), make_batch()
    assert policy.vision.film is None and policy.vision.parameter_counts()["film"] == 0
    assert torch.equal(views(policy, batch, lang=torch.randn(2, 384)), views(policy, batch))


def test_spatial_softmax_keypoints_follow_a_moving_peak():
    H, W, row = 9, 16, 3
    softmax = SpatialSoftmax()
    xs = []
    for col in range(W):
        maps = torch.zeros(1, 1, H, W)
        maps[0, 0, row, col] = 20.0                      # all but e^-20 of the mass on one cell
        x, y = softmax(maps)[0].tolist()
        assert x == pytest.approx(-1 + 2 * col / (W - 1), abs=1e-4)
        assert y == pytest.approx(-1 + 2 * row / (H - 1), abs=1e-4)
        xs.append(x)
    assert all(b > a for a, b in zip(xs, xs[1:]))


def test_spatial_softmax_follows_a_blob_and_stays_in_range():
    r, c = torch.meshgrid(torch.arange(16.0), torch.arange(16.0), indexing="ij")
    for c0 in (4.0, 7.5, 11.0):                          # a Gaussian blob, sigma 1 px, away from the border
        maps = (-((r - 8) ** 2 + (c - c0) ** 2) / 2)[None, None]
        x, y = SpatialSoftmax()(maps)[0].tolist()
        assert x == pytest.approx(-1 + 2 * c0 / 15, abs=1e-3) and y == pytest.approx(-1 + 2 * 8 / 15, abs=1e-3)
    kp = SpatialSoftmax()(10 * torch.randn(4, 256, 16, 16))
    assert kp.shape == (4, 512) and kp.abs().max() <= 1.0


def test_encoder_is_groupnorm_resnet_with_hand_counted_parameters():
    enc = BakuEncoder(out_dim=512, lang_dim=512)
    assert not any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in enc.modules())
    norms = [m for m in enc.modules() if isinstance(m, nn.GroupNorm)]
    assert len(norms) == 1 + 4 * 2 + 1 and {m.num_groups for m in norms} == {8}   # stem, blocks, shortcut
    stem = 3 * 64 * 7 * 7 + 2 * 64                                          # conv1 (no bias) + norm = 9536
    layer1_block = 2 * (64 * 64 * 3 * 3 + 2 * 64)                           # 73984
    layer2_first = (64 * 128 * 9 + 2 * 128) + (128 * 128 * 9 + 2 * 128) + (64 * 128 + 2 * 128)   # 230144
    layer2_second = 2 * (128 * 128 * 9 + 2 * 128)                           # 295424
    resnet = stem + 2 * layer1_block + layer2_first + layer2_second         # 683072
    film = 2 * (512 * 2 * 64 + 2 * 64) + 2 * (512 * 2 * 128 + 2 * 128)     # 393984
    keypoints = 128 * 256 + 256                                             # 33024
    linear = 512 * 512 + 512                                                # 262656
    assert enc.parameter_counts() == {"resnet": resnet, "film": film, "keypoints": keypoints, "linear": linear}
    assert sum(p.numel() for p in enc.parameters()) == 1_372_736 == resnet + film + keypoints + linear
    with torch.no_grad():
        assert enc.feature_map(torch.rand(1, 3, 128, 128), torch.randn(1, 512)).shape == (1, 128, 16, 16)


def test_evo0_attends_to_patch_tokens_only_of_its_own_view():
    policy, batch = make_policy(Evo0BakuPolicy), make_batch()
    tokens = batch["tokens"]
    base = views(policy, batch)
    special = tokens.clone()
    special[:, :, :, :PATCH_START] += 10 * torch.randn_like(special[:, :, :, :PATCH_START])
    assert torch.equal(views(policy, batch, tokens=special), base)
    wrist_patches = tokens.clone()
    wrist_patches[:, 1, :, PATCH_START:] += torch.randn_like(wrist_patches[:, 1, :, PATCH_START:])
    moved = views(policy, batch, tokens=wrist_patches)
    assert (moved[:, 1] - base[:, 1]).abs().max() > 1e-3
    assert torch.equal(moved[:, 0], base[:, 0])
    fusion = sum(p.numel() for p in policy.fusion.parameters())
    assert fusion == (C_TINY * 128 + 128) + (3 * 128 * 128 + 3 * 128) + (128 * 128 + 128) + 2 * 128   # 82816


@pytest.mark.parametrize("cls", [BakuPolicy, Evo0BakuPolicy])
def test_train_step_reaches_the_encoder_and_state_dict_round_trips(cls):
    policy, batch = make_policy(cls).train(), make_batch()
    loss, metrics = policy(batch)
    loss.backward()
    assert torch.isfinite(loss) and "mse" in metrics
    for p in (policy.vision.stem[0].weight, policy.vision.film[0].weight, policy.vision.projection.linear.weight):
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0
    if cls is Evo0BakuPolicy:
        assert policy.fusion.kv_proj.weight.grad.abs().sum() > 0
    twin = cls(make_cfg())
    twin.load_state_dict(policy.state_dict())
    policy.eval(), twin.eval()
    assert torch.equal(policy.predict(batch), twin.predict(batch))


def test_vqbet_head_makes_vqbet_baku():
    torch.manual_seed(0)
    cfg = make_cfg()
    cfg.head, cfg.head_config = "vqbet", VQBeTHeadConfig()
    policy, batch = BakuPolicy(cfg).train(), make_batch(B=4)
    policy.head.vqvae_loss(batch["actions"], batch["mask"])          # stage 1 (one EMA step), then freeze
    policy.head.freeze_vqvae()
    loss, _ = policy(batch)
    loss.backward()
    assert torch.isfinite(loss) and policy.vision.stem[0].weight.grad.abs().sum() > 0
    assert policy.eval().predict(batch).shape == (4, 10, 7)


def test_random_shift_translates_each_image_within_4_pixels():
    x = torch.arange(6 * 16 * 16, dtype=torch.float32).view(6, 1, 16, 16)   # every pixel distinct
    out = random_shift(x)
    padded = nn.functional.pad(x, (4, 4, 4, 4), mode="replicate")
    offsets = [[(dy, dx) for dy in range(9) for dx in range(9) if torch.equal(out[n], padded[n, :, dy:dy + 16, dx:dx + 16])]
               for n in range(6)]
    assert all(len(o) == 1 for o in offsets), offsets


def test_shift_augmentation_only_in_training_mode():
    policy, images = make_policy(aug="shift"), make_batch(B=8)["images"]
    plain = images.flatten(0, 1).permute(0, 3, 1, 2).float() / 255
    assert torch.equal(policy.eval().pixels(images), plain)
    assert not torch.equal(policy.train().pixels(images), plain)   # 16 images all unshifted: p = 81^-16


def test_unknown_augmentation_is_a_clear_error():
    with pytest.raises(ValueError, match="valid: none, shift"):
        BakuConfig(aug="crop")


def test_wrong_image_size_is_a_clear_error():
    policy = make_policy()
    with pytest.raises(ValueError, match="BakuConfig.image_size"):
        policy.pixels(torch.zeros(1, V, 64, 64, 3, dtype=torch.uint8))


def test_dropout_reaches_the_trunk_on_an_image_only_store():
    """`--dropout` on an image-only store (BAKU's): the trunk gets it (it was once dropped before the
    projector's settings, which such a store does not use)."""
    from types import SimpleNamespace

    from policy.train_config import TrainConfig
    from policy.training import policy_config
    store = SimpleNamespace(V=2, image_size=64, has_tokens=False, has_images=True, state_dim=0, path="x")
    pc = policy_config(TrainConfig(policy="baku", dropout=0.25), store)
    assert pc.trunk.dropout == 0.25 and pc.baku == BakuConfig(image_size=64)
