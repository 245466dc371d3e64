"""The BAKU baselines: BAKU's language-conditioned ResNet-18 image encoder, the BAKU policy built on
it (with HEAD=vqbet: "VQ-BeT BAKU") and "Evo-0 BAKU" (the same encoder with frozen-VGGT tokens fused
into its feature map by cross-attention).

BAKU encoder, as in siddhanthaldar/BAKU (`baku/agent/networks/rgb_modules.py: ResnetEncoder,
SpatialProjection, SpatialSoftmax`, copied there from LIBERO's rgb_modules.py; `baku/utils.py`;
`baku/agent/baku.py: BCAgent`; `baku/cfgs/agent/baku.yaml`, `baku/cfgs/suite/libero.yaml`):
- torchvision `resnet18(pretrained=False)`: the stem (conv1 7x7/2 no bias, norm, ReLU, maxpool 3x3/2)
  and the two BasicBlocks of layer1 and of layer2 (block_1..block_4); layer3/layer4 are unused.
  Weights: torchvision's init (convs kaiming-normal fan_out, norms weight 1 bias 0).
- Every BatchNorm2d replaced by GroupNorm (`utils.batch_norm_to_group_norm`: 8 groups for both 64 and
  128 channels).
- FiLM after each of the 4 blocks, outside the block, i.e. after its ReLU(residual sum):
  `beta, gamma = split(Linear(lang), [C, C])` (beta first), `h = (1 + gamma) * h + beta`.
  `lang` is the 512-d output of the language MLP (`language_projector(task_emb)`, the very tensor that
  is also the trunk's language token; `ResnetEncoder(language_dim=lang_repr_dim=512)`), not the raw
  384-d MiniLM embedding; here: `TrunkPolicy.lang(lang)`. On in the LIBERO config (`film: true`).
- SpatialProjection: 1x1 conv (with bias) 128 -> 256 keypoint maps (num_kp = out_dim // 2), softmax
  over the H*W cells with temperature 1 (nothing learned), expected (x, y) on linspace(-1, 1) grids,
  `cat([x_1..x_K], [y_1..y_K])`, then Linear(512, 512). Convs, FiLM and projection keep PyTorch's
  default init (BCAgent applies its orthogonal `weight_init` to the actor and the projectors only).
  BAKU builds its grids with `torch.meshgrid` in 'ij' indexing, so on a square map its "x" half is
  really the row coordinate; here x follows the columns. On square maps that is a fixed permutation
  of the final Linear's inputs: the same function class.
- Input: images in [0, 1] (`ToTensor`); `norm: false` in the agent config, so the ImageNet
  `Normalize` is not applied (and the one inside ResnetEncoder is commented out). No augmentation in
  training (`augment: True` only builds an eval-time ToPILImage -> ToTensor conversion;
  `utils.RandomShiftsAug` exists but BCAgent never calls it). LIBERO images are 128 x 128.
- One encoder shared by both cameras (`separate_encoders: false`).
At 128 px: stem 64 x 32 x 32 -> layer1 64 x 32 x 32 -> layer2 128 x 16 x 16 -> 512.

Evo-0 BAKU: Evo-0 has no public code; this follows the paper's description (and GeoAware-VLA's use
of it as a baseline): VGGT *final-layer* patch tokens (camera and register tokens dropped) are fused
into the 2-D encoder's tokens by one cross-attention layer, the 2-D tokens being the queries. Here the
2-D tokens are BAKU's 128 x 16 x 16 map after block 4's FiLM (256 queries of width 128); keys/values
are Linear(C -> 128) of the view's own VGGT patch tokens; `LayerNorm(q + attention(q, kv))` (post-norm,
our reading of "a residual connection and LayerNorm"), 4 heads, no added position embedding (the VGGT
tokens carry theirs); the result goes back to 128 x 16 x 16 and into BAKU's SpatialProjection. VGGT is
frozen (its tokens come precomputed in obs["tokens"]); everything else trains.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .backbones.vggt import IMAGENET_MEAN, IMAGENET_STD, VGGT_1B
# BakuConfig and the block table are defined in policy/configs.py (no torch: PolicyConfig holds a BakuConfig)
from .configs import BLOCK_CHANNELS, BLOCKS, BakuConfig
from .trunk_policy import PolicyConfig, TrunkPolicy

SHIFT_PAD = 4                             # DrQ's random shift: pad 4 (replicate), random crop back
GROUPS = 8                                # GroupNorm groups (BAKU: 8 for 64 and 128 channels)
PATCH_START = VGGT_1B.patch_start_idx     # camera token + 4 registers lead each frame's VGGT tokens


def group_norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(GROUPS, channels)


class BasicBlock(nn.Module):
    """torchvision's ResNet BasicBlock, GroupNorm for BatchNorm:
    relu(norm(conv3x3(relu(norm(conv3x3/stride(x))))) + shortcut(x)), shortcut = 1x1 conv/stride + norm
    when the shape changes, else identity."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, padding=1, bias=False)
        self.norm1 = group_norm(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, padding=1, bias=False)
        self.norm2 = group_norm(c_out)
        self.shortcut = nn.Identity()
        if stride != 1 or c_in != c_out:
            self.shortcut = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), group_norm(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.norm1(self.conv1(x)))
        return F.relu(self.norm2(self.conv2(h)) + self.shortcut(x))


class SpatialSoftmax(nn.Module):
    """Maps [N, K, H, W] -> [N, 2K] = [x_1..x_K, y_1..y_K]: the expected column (x) and row (y) under
    each map's softmax over its H*W cells, on linspace(-1, 1) grids; temperature 1, no parameters.
    Computed in float32 (a keypoint is a small difference of large sums)."""

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        N, K, H, W = maps.shape
        p = F.softmax(maps.float().flatten(2), dim=-1).view(N, K, H, W)
        x = (p.sum(2) * torch.linspace(-1, 1, W, device=maps.device)).sum(-1)   # column marginal [N, K, W]
        y = (p.sum(3) * torch.linspace(-1, 1, H, device=maps.device)).sum(-1)   # row marginal [N, K, H]
        return torch.cat([x, y], dim=1)


class SpatialProjection(nn.Module):
    """BAKU's head of the encoder: [N, C, H, W] -> 1x1 conv to K keypoint maps -> spatial softmax
    [N, 2K] -> Linear -> [N, out_dim], K = out_dim // 2."""

    def __init__(self, c_in: int, out_dim: int):
        super().__init__()
        self.keypoints = nn.Conv2d(c_in, out_dim // 2, kernel_size=1)
        self.softmax = SpatialSoftmax()
        self.linear = nn.Linear(2 * (out_dim // 2), out_dim)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.linear(self.softmax(self.keypoints(h)))


class BakuEncoder(nn.Module):
    """BAKU's ResNet-18 (stem + layer1 + layer2, GroupNorm, FiLM) + spatial-softmax projection:
    images [N, 3, H, W] float, language feature [N, lang_dim] -> [N, out_dim]."""

    def __init__(self, out_dim: int = 512, lang_dim: int = 512, film: bool = True):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, 64, 7, 2, padding=3, bias=False), group_norm(64), nn.ReLU(),
                                  nn.MaxPool2d(3, 2, padding=1))
        self.blocks = nn.ModuleList(BasicBlock(*b) for b in BLOCKS)
        for m in [*self.stem.modules(), *self.blocks.modules()]:    # torchvision's ResNet init
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        self.film = nn.ModuleList(nn.Linear(lang_dim, 2 * c) for c in BLOCK_CHANNELS) if film else None
        self.projection = SpatialProjection(BLOCK_CHANNELS[-1], out_dim)

    def feature_map(self, x: torch.Tensor, lang: torch.Tensor) -> torch.Tensor:
        """[N, 3, H, W], [N, lang_dim] -> [N, 128, H/8, W/8] (16 x 16 at 128 px), FiLMed after each block."""
        h = self.stem(x)
        for i, block in enumerate(self.blocks):
            h = block(h)
            if self.film is not None:
                beta, gamma = self.film[i](lang)[:, :, None, None].chunk(2, dim=1)   # [N, C, 1, 1] each
                h = (1 + gamma) * h + beta
        return h

    def forward(self, x: torch.Tensor, lang: torch.Tensor) -> torch.Tensor:
        return self.projection(self.feature_map(x, lang))

    def parameter_counts(self) -> dict[str, int]:
        """Parameters by part: resnet (stem + 4 blocks), film (4 linears), keypoints (1x1 conv), linear."""
        parts = {"resnet": (self.stem, self.blocks), "film": (self.film,) if self.film is not None else (),
                 "keypoints": (self.projection.keypoints,), "linear": (self.projection.linear,)}
        return {k: sum(p.numel() for m in mods for p in m.parameters()) for k, mods in parts.items()}


def random_shift(x: torch.Tensor, pad: int = SHIFT_PAD) -> torch.Tensor:
    """DrQ augmentation: [N, C, H, W] -> each image translated by its own random integer offset in
    [-pad, pad]^2, borders replicated (pad, then crop H x W at a random corner)."""
    N, _, H, W = x.shape
    padded = F.pad(x, (pad,) * 4, mode="replicate").permute(0, 2, 3, 1)     # [N, H + 2p, W + 2p, C]
    dy, dx = torch.randint(0, 2 * pad + 1, (2, N, 1), device=x.device)
    rows = torch.arange(H, device=x.device) + dy                             # [N, H]
    cols = torch.arange(W, device=x.device) + dx                             # [N, W]
    n = torch.arange(N, device=x.device)[:, None, None]
    return padded[n, rows[:, :, None], cols[:, None, :]].permute(0, 3, 1, 2)  # [N, C, H, W]


class BakuPolicy(TrunkPolicy):
    """BAKU: the shared BAKU encoder per camera view -> [B, V, 512] into the shared trunk (the trunk,
    language/proprio encoders and heads are BAKU's already). HEAD=vqbet gives VQ-BeT BAKU.
    Its settings: `cfg.baku`, a BakuConfig (defined in policy/configs.py)."""

    obs_keys = ("images",)

    def build_observation_encoder(self, cfg: PolicyConfig) -> None:
        if not isinstance(cfg.baku, BakuConfig):
            raise ValueError(f"POLICY={cfg.name} needs PolicyConfig.baku, a BakuConfig; got {cfg.baku!r}")
        self.baku = cfg.baku
        d = cfg.encoders.d_repr
        self.vision = BakuEncoder(out_dim=d, lang_dim=d, film=self.baku.film)
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def pixels(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 [B, V, S, S, 3] upright -> float [B*V, 3, S, S] in [0, 1] (or ImageNet-normalised),
        randomly shifted in training mode when aug="shift"."""
        S, V = self.baku.image_size, self.cfg.num_views
        if images.dtype != torch.uint8 or tuple(images.shape[1:]) != (V, S, S, 3):
            raise ValueError(f"images must be uint8 [B, {V}, {S}, {S}, 3] (num_views, BakuConfig.image_size), "
                             f"got {images.dtype} {tuple(images.shape)}")
        x = images.flatten(0, 1).permute(0, 3, 1, 2).float() / 255.0
        if self.training and self.baku.aug == "shift":
            x = random_shift(x)
        if self.baku.imagenet_norm:
            x = (x - self.pixel_mean) / self.pixel_std
        return x

    def film_language(self, lang: torch.Tensor, views: int) -> torch.Tensor:
        """[B, 384] -> [B*V, D]: the trunk's language feature (BAKU FiLMs on it), repeated per view."""
        return self.lang(lang).repeat_interleave(views, dim=0)

    def observation(self, obs: dict, lang: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        images = obs["images"]
        B, V = images.shape[:2]
        return self.vision(self.pixels(images), self.film_language(lang, V)).view(B, V, -1)   # [B, V, D]


class CrossAttentionFusion(nn.Module):
    """Evo-0's fuser: the cells of a 2-D feature map (queries) attend to 3-D tokens (keys/values):
    [N, W, h, w], [N, P, C] -> LayerNorm(q + MHA(q, kv, kv)) reshaped to [N, W, h, w], kv = Linear(C -> W)."""

    def __init__(self, width: int, token_dim: int, heads: int):
        super().__init__()
        self.kv_proj = nn.Linear(token_dim, width)
        self.attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.norm = nn.LayerNorm(width)

    def forward(self, fmap: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        N, W, h, w = fmap.shape
        q = fmap.flatten(2).transpose(1, 2)                                  # [N, h*w, W]
        kv = self.kv_proj(tokens)                                            # [N, P, W]
        out = self.norm(q + self.attn(q, kv, kv, need_weights=False)[0])     # [N, h*w, W]
        return out.transpose(1, 2).reshape(N, W, h, w)


class Evo0BakuPolicy(BakuPolicy):
    """Evo-0 BAKU: BAKU's encoder with each view's VGGT final-layer patch tokens fused into its
    128 x 16 x 16 map before the spatial softmax (see the module docstring). obs["tokens"] is
    [B, V, L, P, C] from a store of the final layer (layers=(23,)); the last stored layer is used and the
    first PATCH_START tokens of each frame (camera, registers) are dropped. C = cfg.projector.in_dim."""

    obs_keys = ("images", "tokens")

    def build_observation_encoder(self, cfg: PolicyConfig) -> None:
        super().build_observation_encoder(cfg)
        self.fusion = CrossAttentionFusion(BLOCK_CHANNELS[-1], cfg.projector.in_dim, self.baku.fusion_heads)

    def observation(self, obs: dict, lang: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        images, tokens = obs["images"], obs["tokens"]
        B, V = images.shape[:2]
        C = self.fusion.kv_proj.in_features
        if tokens.ndim != 5 or tokens.shape[:2] != images.shape[:2] or tokens.shape[-1] != C:
            raise ValueError(f"tokens must be [B={B}, V={V}, L, P, C={C}] (C: projector.in_dim), "
                             f"got {tuple(tokens.shape)}")
        patches = tokens[:, :, -1, PATCH_START:].flatten(0, 1).float()               # [B*V, h'*w', C]
        fmap = self.vision.feature_map(self.pixels(images), self.film_language(lang, V))   # [B*V, 128, h, w]
        return self.vision.projection(self.fusion(fmap, patches)).view(B, V, -1)     # [B, V, D]
