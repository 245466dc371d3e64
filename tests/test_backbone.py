"""The VGGT backbone (policy/backbones): what it computes, how it loads, what it refuses.

Everything runs on the CPU with the random-weight `vggt-tiny` config (dim 64, 4 heads, 2 patch-embed
blocks, 4 frame + 4 global blocks); the full 1B config is only built on the meta device.
"""

import hashlib
import logging
import math

import pytest
import torch
import torch.nn.functional as F

from policy.backbones import (
    VGGT_1B,
    VGGT_TINY,
    CheckpointMismatchError,
    VGGTBackbone,
    count_parameters,
    load_backbone,
    random_state_dict,
    resolve_layers,
)
from policy.backbones.vggt import apply_rope, rope_tables, token_positions

torch.manual_seed(0)


@pytest.fixture(scope="module")
def tiny():
    return load_backbone("vggt-tiny", layers="all", device="cpu")  # layers 0..3


def images(B=1, S=2, H=126, W=126, seed=0):
    return torch.rand(B, S, 3, H, W, generator=torch.Generator().manual_seed(seed))


def with_layers(model, layers):
    """A second backbone with the same weights and another layer selection."""
    clone = VGGTBackbone(model.config, tuple(layers), weights_id=model.weights_id)
    clone.load_state_dict(model.state_dict())
    return clone.freeze()


# ---------------------------------------------------------------------------------------------
# Shapes and layer selection
# ---------------------------------------------------------------------------------------------
def test_output_shape_126(tiny):
    out = tiny(images(B=2, S=2))
    assert out.shape == (2, 2, 4, 5 + 9 * 9, 128)  # P = 86 at 126x126; 2 * dim channels
    assert out.dtype == torch.float32
    assert (tiny.out_dim, tiny.num_layers, tiny.patch_start_idx) == (128, 4, 5)


def test_output_shape_non_square(tiny):
    out = tiny(images(B=1, S=3, H=112, W=196))
    assert out.shape == (1, 3, 4, 5 + 8 * 14, 128)
    assert tiny.num_tokens(112, 196) == 117


def test_full_model_sizes():
    with torch.device("meta"):
        full = VGGTBackbone(VGGT_1B)
    assert (full.out_dim, full.num_layers, full.patch_start_idx, full.layers) == (2048, 24, 5, (4, 11, 17, 23))
    assert full.num_tokens(126, 126) == 86 and full.num_tokens(196, 196) == 201


def test_layer_presets():
    assert resolve_layers("even4", VGGT_1B) == (4, 11, 17, 23)
    assert resolve_layers("last4", VGGT_1B) == (20, 21, 22, 23)
    assert resolve_layers("all", VGGT_1B) == tuple(range(24))
    assert resolve_layers("last1", VGGT_1B) == (23,) and resolve_layers("last1", VGGT_TINY) == (3,)
    assert resolve_layers("4, 11,17,23", VGGT_1B) == (4, 11, 17, 23)
    assert resolve_layers([23, 0], VGGT_1B) == (23, 0)
    assert resolve_layers(None, VGGT_1B) == (4, 11, 17, 23)
    # 4-deep tiny config: every preset is all four layers
    assert resolve_layers("even4", VGGT_TINY) == resolve_layers("last4", VGGT_TINY) == (0, 1, 2, 3)
    assert resolve_layers("all", VGGT_TINY) == (0, 1, 2, 3)


@pytest.mark.parametrize("spec, fragment", [
    ([4, 24], "layers [24] out of range: vggt-1b has layers 0..23"),
    ("-1", "out of range"),
    ("first4", "expected a preset (even4, last4, last1, all)"),
    ([], "empty selection"),
    ([4, 4], "each layer may appear once"),
])
def test_layer_validation(spec, fragment):
    with pytest.raises(ValueError) as err:
        resolve_layers(spec, VGGT_1B)
    assert fragment in str(err.value)


def test_tiny_layer_out_of_range_names_range():
    with pytest.raises(ValueError, match=r"vggt-tiny has layers 0\.\.3"):
        load_backbone("vggt-tiny", layers=[4, 11, 17, 23], device="cpu")


def test_layer_order_as_given(tiny):
    x = images()
    ref = tiny(x)  # layers 0, 1, 2, 3
    out = with_layers(tiny, [3, 0, 2])(x)
    assert out.shape[2] == 3
    for j, layer in enumerate([3, 0, 2]):
        assert torch.equal(out[:, :, j], ref[:, :, layer])


def test_early_stop_same_values_and_skips_deeper_blocks(tiny):
    x = images(S=3)
    ref = tiny(x)
    shallow = with_layers(tiny, [1, 0])
    calls = {"frame": 0, "global": 0}
    hooks = [shallow.aggregator.frame_blocks[2].register_forward_hook(lambda *a: calls.__setitem__("frame", 1)),
             shallow.aggregator.global_blocks[3].register_forward_hook(lambda *a: calls.__setitem__("global", 1))]
    out = shallow(x)
    for h in hooks:
        h.remove()
    assert calls == {"frame": 0, "global": 0}  # blocks past the deepest requested layer never ran
    assert torch.equal(out[:, :, 0], ref[:, :, 1]) and torch.equal(out[:, :, 1], ref[:, :, 0])


def test_layer_is_frame_then_global_output(tiny):
    """Layer i = cat(frame block i output, global block i output): capture both with hooks."""
    seen = {}
    agg = tiny.aggregator
    hooks = [agg.frame_blocks[2].register_forward_hook(lambda m, a, o: seen.__setitem__("frame", o)),
             agg.global_blocks[2].register_forward_hook(lambda m, a, o: seen.__setitem__("global", o))]
    out = tiny(images(B=2, S=2))
    for h in hooks:
        h.remove()
    B, S, _, P, C2 = out.shape
    assert torch.equal(out[:, :, 2, :, : C2 // 2], seen["frame"].view(B, S, P, -1))
    assert torch.equal(out[:, :, 2, :, C2 // 2 :], seen["global"].view(B, S, P, -1))


# ---------------------------------------------------------------------------------------------
# Against an independent straightforward implementation of the published architecture
# ---------------------------------------------------------------------------------------------
def _ref_rope(x, pos, base):
    """Published-style 2-D RoPE: cos/sin tables indexed by integer position (F.embedding)."""
    half = x.shape[-1] // 2
    exps = torch.arange(0, half, 2).float() / half
    inv = 1.0 / (base ** exps)
    ang = torch.outer(torch.arange(int(pos.max()) + 1).float(), inv)
    ang = torch.cat([ang, ang], dim=-1)
    cos_t, sin_t = ang.cos(), ang.sin()
    parts = []
    for axis, feats in enumerate(x.chunk(2, dim=-1)):
        cos = F.embedding(pos[..., axis], cos_t)[:, None]
        sin = F.embedding(pos[..., axis], sin_t)[:, None]
        a, b = feats.chunk(2, dim=-1)
        parts.append(feats * cos + torch.cat([-b, a], dim=-1) * sin)
    return torch.cat(parts, dim=-1)


def _ref_block(x, sd, pre, heads, eps, qk_norm, pos=None):
    def ln(t, name, e):
        return F.layer_norm(t, t.shape[-1:], sd[f"{pre}{name}.weight"], sd[f"{pre}{name}.bias"], e)

    B, N, C = x.shape
    d = C // heads
    y = ln(x, "norm1", eps)
    qkv = F.linear(y, sd[pre + "attn.qkv.weight"], sd[pre + "attn.qkv.bias"]).reshape(B, N, 3, heads, d)
    q, k, v = (qkv[:, :, i].transpose(1, 2) for i in range(3))  # [B, heads, N, d]
    if qk_norm:
        q, k = ln(q, "attn.q_norm", 1e-5), ln(k, "attn.k_norm", 1e-5)
        q, k = _ref_rope(q, pos, 100.0), _ref_rope(k, pos, 100.0)
    attn = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(d), dim=-1)
    y = (attn @ v).transpose(1, 2).reshape(B, N, C)
    x = x + sd[pre + "ls1.gamma"] * F.linear(y, sd[pre + "attn.proj.weight"], sd[pre + "attn.proj.bias"])
    y = F.gelu(F.linear(ln(x, "norm2", eps), sd[pre + "mlp.fc1.weight"], sd[pre + "mlp.fc1.bias"]))
    return x + sd[pre + "ls2.gamma"] * F.linear(y, sd[pre + "mlp.fc2.weight"], sd[pre + "mlp.fc2.bias"])


def reference_aggregator(sd, cfg, imgs):
    """All layers [depth x (B, S, P, 2C)], written from docs/vggt.md without the package's code."""
    sd = {k[len("aggregator."):]: v for k, v in sd.items()}
    B, S, _, H, W = imgs.shape
    C, R, heads, M = cfg.embed_dim, cfg.num_register_tokens, cfg.num_heads, cfg.pos_grid
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 1, 3, 1, 1)
    x = ((imgs - mean) / std).reshape(B * S, 3, H, W)
    x = F.conv2d(x, sd["patch_embed.patch_embed.proj.weight"], sd["patch_embed.patch_embed.proj.bias"], stride=14)
    h, w = x.shape[-2:]
    x = torch.cat([sd["patch_embed.cls_token"].expand(B * S, 1, C), x.flatten(2).transpose(1, 2)], dim=1)
    pe = sd["patch_embed.pos_embed"]
    grid = pe[:, 1:].reshape(1, M, M, C).permute(0, 3, 1, 2)
    grid = F.interpolate(grid, size=(h, w), mode="bicubic", antialias=True).permute(0, 2, 3, 1).reshape(1, -1, C)
    x = x + torch.cat([pe[:, :1], grid], dim=1)
    x = torch.cat([x[:, :1], sd["patch_embed.register_tokens"].expand(B * S, R, C), x[:, 1:]], dim=1)
    for i in range(cfg.patch_embed_depth):
        x = _ref_block(x, sd, f"patch_embed.blocks.{i}.", heads, 1e-6, qk_norm=False)
    x = F.layer_norm(x, (C,), sd["patch_embed.norm.weight"], sd["patch_embed.norm.bias"], 1e-6)[:, 1 + R:]

    def per_frame(tok):  # [1, 2, n, C] -> [B*S, n, C]
        return torch.cat([tok[:, :1].expand(B, 1, -1, -1), tok[:, 1:].expand(B, S - 1, -1, -1)], 1).flatten(0, 1)

    t = torch.cat([per_frame(sd["camera_token"]), per_frame(sd["register_token"]), x], dim=1)
    P = t.shape[1]
    pos = torch.cartesian_prod(torch.arange(h), torch.arange(w)) + 1
    pos = torch.cat([torch.zeros(1 + R, 2, dtype=pos.dtype), pos])[None].expand(B * S, P, 2)
    outs = []
    for i in range(cfg.depth):
        t = _ref_block(t.reshape(B * S, P, C), sd, f"frame_blocks.{i}.", heads, 1e-5, True, pos)
        f = t.reshape(B, S, P, C)
        t = _ref_block(t.reshape(B, S * P, C), sd, f"global_blocks.{i}.", heads, 1e-5, True,
                       pos.reshape(B, S * P, 2))
        outs.append(torch.cat([f, t.reshape(B, S, P, C)], dim=-1))
    return outs


def test_matches_independent_reference(tiny):
    x = images(B=2, S=3, H=126, W=154)
    ref = torch.stack(reference_aggregator(random_state_dict(VGGT_TINY, 0), VGGT_TINY, x), dim=2)
    out = tiny(x)
    rel = (out - ref).abs().max() / ref.abs().max()
    assert rel < 1e-5, rel


# ---------------------------------------------------------------------------------------------
# RoPE and position-embedding interpolation
# ---------------------------------------------------------------------------------------------
def _rotation_matrix(angles):
    """[d, d] rotating dims (j, j + d/2) by angles[j] (rotate-half pairing)."""
    half = len(angles)
    R = torch.zeros(2 * half, 2 * half, dtype=torch.float64)
    for j, a in enumerate(angles.tolist()):
        c, s = math.cos(a), math.sin(a)
        R[j, j], R[j, j + half], R[j + half, j], R[j + half, j + half] = c, -s, s, c
    return R


@pytest.mark.parametrize("head_dim", [16, 64, 12])
def test_rope_equals_explicit_rotations(head_dim):
    h, w = 3, 4
    pos = token_positions(h, w, num_special=5)  # [5 + 12, 2]
    assert pos[:5].abs().sum() == 0 and pos[5].tolist() == [1, 1] and pos[5 + w].tolist() == [2, 1]
    x = torch.randn(2, 3, len(pos), head_dim, dtype=torch.float64)
    got = apply_rope(x, *rope_tables(pos, head_dim, 100.0))
    half = head_dim // 2
    inv = 100.0 ** (-torch.arange(0, half, 2, dtype=torch.float64) / half)  # half/2 frequencies
    for n, (r, c) in enumerate(pos.tolist()):
        R = torch.block_diag(_rotation_matrix(r * inv), _rotation_matrix(c * inv))  # rows, then columns
        want = x[:, :, n] @ R.T
        assert torch.allclose(got[:, :, n], want, atol=1e-5), n


def test_rope_scores_depend_on_relative_position_only():
    pos = torch.tensor([[1, 2], [3, 5], [4, 4], [6, 7]])
    q, k = torch.randn(1, 1, 1, 16).expand(1, 1, 4, 16), torch.randn(1, 1, 1, 16).expand(1, 1, 4, 16)
    cos, sin = rope_tables(pos, 16, 100.0)
    qr, kr = apply_rope(q, cos, sin)[0, 0], apply_rope(k, cos, sin)[0, 0]
    shifted = rope_tables(pos + torch.tensor([2, 3]), 16, 100.0)
    qs, ks = apply_rope(q, *shifted)[0, 0], apply_rope(k, *shifted)[0, 0]
    assert torch.allclose(qr @ kr.T, qs @ ks.T, atol=1e-4)
    assert not torch.allclose(qr @ kr.T, q[0, 0] @ k[0, 0].T, atol=1e-2)  # but it does rotate


def test_position_embedding_skipped_when_grid_matches(tiny):
    pe = tiny.aggregator.patch_embed
    assert pe.position_embedding(37, 37) is pe.pos_embed  # 518 px: the trained grid, no resize


@pytest.mark.parametrize("size, grid", [((126, 126), (9, 9)), ((196, 196), (14, 14)), ((126, 196), (9, 14))])
def test_position_embedding_is_antialiased_bicubic(tiny, size, grid):
    Image = pytest.importorskip("PIL.Image")
    import numpy as np

    pe = tiny.aggregator.patch_embed
    out = pe.position_embedding(*grid)
    h, w = grid
    assert out.shape == (1, 1 + h * w, 64)
    assert torch.equal(out[:, 0], pe.pos_embed[:, 0])  # cls position kept
    full = pe.pos_embed[0, 1:].reshape(37, 37, 64).detach().numpy()
    for ch in (0, 17, 63):  # PIL's BICUBIC (antialiased when reducing), per channel, rows = H axis
        img = Image.fromarray(np.ascontiguousarray(full[:, :, ch]), mode="F").resize((w, h), Image.BICUBIC)
        want = torch.from_numpy(np.array(img)).reshape(-1)
        assert torch.allclose(out[0, 1:, ch], want, atol=1e-6), ch


# ---------------------------------------------------------------------------------------------
# Frame 0 is the reference frame
# ---------------------------------------------------------------------------------------------
def test_swapping_views_changes_outputs(tiny):
    x = images(B=1, S=2, seed=1)
    out = tiny(x)
    swapped = tiny(x.flip(1))
    scale = out.abs().max()
    # frame 0 gets camera/register index 0, frame 1 index 1: the swapped pass is not a permutation
    assert (swapped[:, 1] - out[:, 0]).abs().max() > 1e-3 * scale
    assert (swapped[:, 0] - out[:, 1]).abs().max() > 1e-3 * scale


def test_equal_frame_tokens_make_views_permutable(tiny):
    model = with_layers(tiny, tiny.layers)
    agg = model.aggregator
    agg.camera_token.data[:, 1] = agg.camera_token.data[:, 0]
    agg.register_token.data[:, 1] = agg.register_token.data[:, 0]
    x = images(B=1, S=2, seed=1)
    out, swapped = model(x), model(x.flip(1))
    assert torch.allclose(swapped.flip(1), out, atol=1e-5)  # then only the split made order matter


def test_frames_after_the_first_share_tokens(tiny):
    x = images(B=1, S=3, seed=2)
    out = tiny(x)
    swapped = tiny(x[:, [0, 2, 1]])
    assert torch.allclose(swapped[:, [0, 2, 1]], out, atol=1e-5)  # frames 1 and 2 are interchangeable


def test_single_view_uses_only_index_0(tiny):
    x = images(B=2, S=1, seed=3)
    out = tiny(x)
    model = with_layers(tiny, tiny.layers)
    model.aggregator.camera_token.data[:, 1] += 1.0
    model.aggregator.register_token.data[:, 1] += 1.0
    assert torch.equal(model(x), out)
    model.aggregator.camera_token.data[:, 0] += 1.0
    assert not torch.allclose(model(x), out, atol=1e-4)


# ---------------------------------------------------------------------------------------------
# Checkpoints
# ---------------------------------------------------------------------------------------------
def published_layout(seed=3):
    sd = random_state_dict(VGGT_TINY, seed)
    sd["camera_head.trunk.0.weight"] = torch.randn(8, 8)
    sd["depth_head.scratch.output_conv.weight"] = torch.randn(4, 4)
    sd["depth_head.scratch.output_conv.bias"] = torch.randn(4)
    sd["track_head.fnet.weight"] = torch.randn(2)
    return sd


def test_pt_checkpoint_round_trip(tmp_path, caplog):
    path = tmp_path / "model.pt"
    torch.save(published_layout(seed=3), path)
    with caplog.at_level(logging.INFO, logger="policy.backbones"):
        loaded = load_backbone(path, layers=[3, 1], device="cpu")
    assert "ignored 4 head tensors (camera_head: 1, depth_head: 2, track_head: 1)" in caplog.text
    in_memory = load_backbone("random:vggt-tiny", layers=[3, 1], seed=3, device="cpu")
    x = images(B=1, S=2, H=140, W=112, seed=4)
    assert torch.equal(loaded(x), in_memory(x))
    assert loaded.weights_id == "sha256:" + hashlib.sha256(path.read_bytes()).hexdigest()
    assert in_memory.weights_id == "random:vggt-tiny:3"
    assert loaded.config.name == "vggt-tiny"  # picked from the checkpoint's embed dim


def test_safetensors_checkpoint_round_trip(tmp_path):
    st = pytest.importorskip("safetensors.torch")
    path = tmp_path / "model.safetensors"
    st.save_file(published_layout(seed=5), str(path))
    loaded = load_backbone(path, layers="all", device="cpu")
    x = images(B=1, S=2, seed=6)
    assert torch.equal(loaded(x), load_backbone("random:vggt-tiny", layers="all", seed=5, device="cpu")(x))


def test_fp16_checkpoint_is_upcast(tmp_path):
    path = tmp_path / "half.pt"
    torch.save({k: v.half() for k, v in published_layout().items()}, path)
    model = load_backbone(path, device="cpu")
    assert {p.dtype for p in model.parameters()} == {torch.float32}


def test_strict_loading_names_missing_unexpected_and_mismatched(tmp_path):
    sd = published_layout()
    del sd["aggregator.global_blocks.2.attn.k_norm.weight"]
    sd["aggregator.frame_blocks.9.attn.qkv.weight"] = torch.randn(192, 64)
    sd["aggregator.patch_embed.pos_embed"] = torch.randn(1, 82, 64)
    path = tmp_path / "bad.pt"
    torch.save(sd, path)
    with pytest.raises(CheckpointMismatchError) as err:
        load_backbone(path, device="cpu")
    msg = str(err.value)
    assert str(path) in msg
    assert "1 missing: aggregator.global_blocks.2.attn.k_norm.weight" in msg
    assert "1 unexpected: aggregator.frame_blocks.9.attn.qkv.weight" in msg
    assert "aggregator.patch_embed.pos_embed [1, 82, 64] (expected [1, 1370, 64])" in msg
    assert err.value.missing == ["aggregator.global_blocks.2.attn.k_norm.weight"]
    assert len(err.value.unexpected) == 1 and len(err.value.mismatched) == 1


def test_unprefixed_checkpoint_is_refused_with_hint(tmp_path):
    sd = {k[len("aggregator."):]: v for k, v in random_state_dict(VGGT_TINY).items()}
    path = tmp_path / "bare.pt"
    torch.save(sd, path)
    with pytest.raises(CheckpointMismatchError, match="`aggregator.` prefix"):
        load_backbone(path, config="vggt-tiny", device="cpu")


def test_missing_file_and_unknown_name():
    with pytest.raises(FileNotFoundError, match="no checkpoint file at"):
        load_backbone("/nonexistent/model.pt", device="cpu")
    with pytest.raises(ValueError, match="unknown config 'vggt-2b'"):
        load_backbone("random:vggt-2b", device="cpu")


def test_vggt_1b_offline_gives_clear_error(tmp_path, monkeypatch):
    pytest.importorskip("huggingface_hub")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HOME", str(tmp_path))
    monkeypatch.delenv("HF_HUB_CACHE", raising=False)
    with pytest.raises(FileNotFoundError) as err:
        load_backbone("vggt-1b", device="cpu")
    msg = str(err.value)
    assert "\n" not in msg
    assert str(tmp_path / "hub") in msg and "HF_HUB_OFFLINE" in msg
    assert "https://huggingface.co/facebook/VGGT-1B" in msg and "load_backbone('/path/to/model.pt')" in msg


def test_vggt_1b_found_in_offline_cache(tmp_path, monkeypatch):
    """A cached model.pt (hub cache layout) is used offline; here a tiny stand-in with the same keys."""
    pytest.importorskip("huggingface_hub")
    snap = tmp_path / "hub" / "models--facebook--VGGT-1B" / "snapshots" / ("a" * 40)
    snap.mkdir(parents=True)
    (tmp_path / "hub" / "models--facebook--VGGT-1B" / "refs").mkdir()
    (tmp_path / "hub" / "models--facebook--VGGT-1B" / "refs" / "main").write_text("a" * 40)
    torch.save(published_layout(seed=7), snap / "model.pt")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HOME", str(tmp_path))
    monkeypatch.delenv("HF_HUB_CACHE", raising=False)
    model = load_backbone("vggt-1b", device="cpu")
    assert model.weights_id.startswith("sha256:") and model.config.name == "vggt-tiny"


# ---------------------------------------------------------------------------------------------
# The full 1B layout, on the meta device (no memory)
# ---------------------------------------------------------------------------------------------
def test_full_config_parameters_and_layout():
    with torch.device("meta"):
        full = VGGTBackbone(VGGT_1B)
    assert all(p.is_meta for p in full.parameters())
    agg = full.aggregator
    assert count_parameters(full) == 909_112_320
    assert count_parameters(agg.patch_embed) == 304_372_736
    assert count_parameters(agg.frame_blocks) == count_parameters(agg.global_blocks) == 302_364_672
    shapes = {k: list(v.shape) for k, v in full.state_dict().items()}
    assert all(k.startswith("aggregator.") for k in shapes)
    expected = {
        "aggregator.camera_token": [1, 2, 1, 1024],
        "aggregator.register_token": [1, 2, 4, 1024],
        "aggregator.patch_embed.cls_token": [1, 1, 1024],
        "aggregator.patch_embed.pos_embed": [1, 1370, 1024],
        "aggregator.patch_embed.register_tokens": [1, 4, 1024],
        "aggregator.patch_embed.mask_token": [1, 1024],
        "aggregator.patch_embed.patch_embed.proj.weight": [1024, 3, 14, 14],
        "aggregator.patch_embed.patch_embed.proj.bias": [1024],
        "aggregator.patch_embed.norm.weight": [1024],
        "aggregator.patch_embed.blocks.23.attn.qkv.weight": [3072, 1024],
        "aggregator.patch_embed.blocks.0.ls1.gamma": [1024],
        "aggregator.frame_blocks.0.attn.qkv.weight": [3072, 1024],
        "aggregator.frame_blocks.0.attn.q_norm.weight": [64],
        "aggregator.global_blocks.23.attn.k_norm.bias": [64],
        "aggregator.frame_blocks.5.mlp.fc1.weight": [4096, 1024],
        "aggregator.global_blocks.5.mlp.fc2.weight": [1024, 4096],
        "aggregator.global_blocks.0.ls2.gamma": [1024],
    }
    for key, shape in expected.items():
        assert shapes[key] == shape, key
    block = ["norm1.weight", "norm1.bias", "attn.qkv.weight", "attn.qkv.bias", "attn.proj.weight", "attn.proj.bias",
             "ls1.gamma", "norm2.weight", "norm2.bias", "mlp.fc1.weight", "mlp.fc1.bias", "mlp.fc2.weight",
             "mlp.fc2.bias", "ls2.gamma"]
    qk = ["attn.q_norm.weight", "attn.q_norm.bias", "attn.k_norm.weight", "attn.k_norm.bias"]
    want = {f"aggregator.{k}" for k in ["camera_token", "register_token"]}
    want |= {f"aggregator.patch_embed.{k}" for k in ["cls_token", "pos_embed", "register_tokens", "mask_token",
                                                     "patch_embed.proj.weight", "patch_embed.proj.bias",
                                                     "norm.weight", "norm.bias"]}
    want |= {f"aggregator.patch_embed.blocks.{i}.{k}" for i in range(24) for k in block}
    want |= {f"aggregator.{kind}.{i}.{k}" for kind in ["frame_blocks", "global_blocks"]
             for i in range(24) for k in block + qk}
    assert set(shapes) == want  # nothing more (mean/std are non-persistent), nothing less


# ---------------------------------------------------------------------------------------------
# Frozen, precision, fingerprint
# ---------------------------------------------------------------------------------------------
def test_frozen(tiny):
    assert not any(p.requires_grad for p in tiny.parameters())
    assert not tiny.training
    tiny.train()
    assert not tiny.training and not any(m.training for m in tiny.modules())
    x = images().requires_grad_(True)
    out = tiny(x)
    assert not out.requires_grad and out.grad_fn is None


def test_bf16_autocast_on_cpu_is_close_to_fp32(tiny):
    bf16 = load_backbone("vggt-tiny", layers="all", device="cpu", precision="bf16")
    x = images(B=1, S=2, seed=8)
    ref, out = tiny(x), bf16(x)
    assert out.dtype == torch.float32
    rel = (out - ref).abs().max() / ref.abs().max()
    assert 0 < rel < 2e-2, rel
    assert bf16.fingerprint(126)["precision"] == "bf16" and tiny.fingerprint(126)["precision"] == "fp32"
    with pytest.raises(ValueError, match="precision must be one of"):
        load_backbone("vggt-tiny", device="cpu", precision="fp16")


def test_fingerprint(tiny):
    fp = tiny.fingerprint((126, 154))
    assert fp == {"backbone": "vggt-aggregator", "config": "vggt-tiny", "weights": "random:vggt-tiny:0",
                  "layers": [0, 1, 2, 3], "image_size": [126, 154], "precision": "fp32", "out_dim": 128,
                  "patch_start_idx": 5}
    other = load_backbone("vggt-tiny", layers="1,3", seed=1, device="cpu").fingerprint(126)
    assert other["weights"] == "random:vggt-tiny:1" and other["layers"] == [1, 3] and other["image_size"] == [126, 126]


def test_random_weights_are_seeded():
    a, b = random_state_dict(VGGT_TINY, 0), random_state_dict(VGGT_TINY, 0)
    c = random_state_dict(VGGT_TINY, 1)
    key = "aggregator.frame_blocks.0.attn.qkv.weight"
    assert torch.equal(a[key], b[key]) and not torch.equal(a[key], c[key])
    assert torch.all(a["aggregator.frame_blocks.0.ls1.gamma"] == 0.01)
    assert torch.all(a["aggregator.patch_embed.blocks.0.ls1.gamma"] == 1.0)


# ---------------------------------------------------------------------------------------------
# Input validation: one-line ValueErrors
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("make, fragment", [
    (lambda: torch.rand(2, 3, 126, 126), "must be 5-D [B, S, 3, H, W], got shape (2, 3, 126, 126)"),
    (lambda: torch.rand(1, 2, 4, 126, 126), "3 (RGB) channels at dim 2"),
    (lambda: torch.rand(1, 2, 126, 126, 3), "channels-last"),
    (lambda: (torch.rand(1, 2, 3, 126, 126) * 255).to(torch.uint8), "must be float in [0, 1], got torch.uint8"),
    (lambda: torch.rand(1, 2, 3, 126, 126) * 255, "values must lie in [0, 1]"),
    (lambda: torch.rand(1, 2, 3, 126, 126) - 0.5, "got min -0.5"),
    (lambda: torch.full((1, 2, 3, 126, 126), float("nan")), "values must lie in [0, 1]"),
    (lambda: torch.rand(1, 2, 3, 198, 126), "H=198 is not a multiple of the patch size 14; nearest valid size is 196"),
    (lambda: torch.rand(1, 2, 3, 126, 130), "W=130 is not a multiple of the patch size 14; nearest valid size is 126"),
    (lambda: torch.rand(1, 2, 3, 126, 8), "nearest valid size is 14"),
    (lambda: torch.rand(0, 2, 3, 126, 126), "at least one sample and one view"),
    (lambda: [[0.0]], "must be a torch.Tensor"),
])
def test_bad_inputs(tiny, make, fragment):
    with pytest.raises(ValueError) as err:
        tiny(make())
    assert fragment in str(err.value) and "\n" not in str(err.value)
