"""The VGGT aggregator (heads removed) as a frozen multi-layer feature extractor.

Architecture facts: docs/vggt.md (the published facebook/VGGT-1B release). Parameter names
mirror the published state dict, so `VGGTBackbone.state_dict()` keys are exactly the checkpoint's
`aggregator.*` keys. Loading / presets / fingerprints live in `loading.py`.

Shapes: B batch, S views fed together, h x w patch grid (H/14 x W/14), C embed dim,
P = 1 + R + h*w tokens per frame (camera, R registers, patches), Dh head dim.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class VGGTConfig:
    """Sizes of the aggregator. `VGGT_1B` and `VGGT_TINY` differ only in these numbers."""

    name: str = "vggt-1b"
    patch_size: int = 14
    pos_grid: int = 37  # learned position grid of the patch embed (trained at 37 * 14 = 518 px)
    embed_dim: int = 1024
    num_heads: int = 16
    mlp_ratio: int = 4
    num_register_tokens: int = 4
    patch_embed_depth: int = 24  # DINOv2 ViT-L/14 blocks
    depth: int = 24  # frame/global block pairs = number of output layers
    rope_base: float = 100.0
    patch_embed_layerscale: float = 1.0  # LayerScale init (random weights only)
    trunk_layerscale: float = 0.01
    even4: tuple[int, ...] = (4, 11, 17, 23)  # layers VGGT's dense heads read (the `even4` preset)

    def __post_init__(self):
        if self.embed_dim % self.num_heads:
            raise ValueError(f"{self.name}: embed_dim {self.embed_dim} not divisible by num_heads {self.num_heads}")
        if self.head_dim % 4:
            # 2-D RoPE splits the head in a row half and a column half, each rotated pairwise (rotate-half).
            raise ValueError(f"{self.name}: head dim {self.head_dim} must be a multiple of 4 for 2-D RoPE")
        if not all(0 <= i < self.depth for i in self.even4):
            raise ValueError(f"{self.name}: even4 layers {self.even4} outside 0..{self.depth - 1}")

    @property
    def head_dim(self) -> int:
        return self.embed_dim // self.num_heads

    @property
    def patch_start_idx(self) -> int:
        return 1 + self.num_register_tokens  # camera token + registers

    @property
    def out_dim(self) -> int:
        return 2 * self.embed_dim  # frame-block output ++ global-block output


VGGT_1B = VGGTConfig()
# Same architecture, small numbers: 4 heads of 16 dims, 2 patch-embed blocks, 4 frame + 4 global blocks.
VGGT_TINY = VGGTConfig(
    name="vggt-tiny", embed_dim=64, num_heads=4, patch_embed_depth=2, depth=4, even4=(0, 1, 2, 3)
)
# Sizes `make pretrain-backbone` trains here (policy/backbones/pretraining.py), position grid at 126 px (9 x 9):
# vggt-s, the CPU default: 6 heads of 32 dims, 2 patch-embed blocks, 6 frame + 6 global blocks (6.4 M parameters);
# vggt-m, the GPU-sized one: 384 wide, 12 block pairs.
VGGT_S = VGGTConfig(name="vggt-s", pos_grid=9, embed_dim=192, num_heads=6, patch_embed_depth=2, depth=6,
                    even4=(1, 3, 4, 5))
VGGT_M = VGGTConfig(name="vggt-m", pos_grid=9, embed_dim=384, num_heads=6, patch_embed_depth=4, depth=12,
                    even4=(2, 5, 8, 11))
CONFIGS = {c.name: c for c in (VGGT_1B, VGGT_TINY, VGGT_S, VGGT_M)}


# ---------------------------------------------------------------------------------------------
# 2-D rotary position embedding
# ---------------------------------------------------------------------------------------------
def token_positions(h: int, w: int, num_special: int, device=None) -> torch.Tensor:
    """(row, col) of each token of one frame, [P, 2]: special tokens (0, 0), patch (r, c) -> (r+1, c+1)."""
    rows = torch.arange(h, device=device).repeat_interleave(w)
    cols = torch.arange(w, device=device).repeat(h)
    patches = torch.stack([rows, cols], dim=-1) + 1
    special = torch.zeros(num_special, 2, dtype=patches.dtype, device=device)
    return torch.cat([special, patches], dim=0)


def rope_tables(positions: torch.Tensor, head_dim: int, base: float) -> tuple[torch.Tensor, torch.Tensor]:
    """cos, sin tables [N, Dh] for `positions` [N, 2]: first half of the head by row, second by column.

    Within a half of size D2 = Dh/2: inverse frequencies 1 / base**(arange(0, D2, 2) / D2), duplicated
    as [f, f] to D2 angles (the rotate-half pairing of dims j and j + D2/2).
    """
    half = head_dim // 2
    inv_freq = 1.0 / (base ** (torch.arange(0, half, 2, device=positions.device).float() / half))  # [D2/2]
    pos = positions.float()
    row = pos[:, :1] * inv_freq  # [N, D2/2]
    col = pos[:, 1:] * inv_freq
    angles = torch.cat([row, row, col, col], dim=-1)  # [N, Dh]
    return angles.cos(), angles.sin()


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """x [..., N, Dh]; each half (a, b) of quarters -> (a, b) * cos + (-b, a) * sin."""
    q = x.unflatten(-1, (2, 2, x.shape[-1] // 4))  # [..., N, half, quarter, Dh/4]
    rotated = torch.stack([-q[..., 1, :], q[..., 0, :]], dim=-2).flatten(-3)
    return x * cos.to(x.dtype) + rotated * sin.to(x.dtype)


# ---------------------------------------------------------------------------------------------
# Transformer block (shared by the DINOv2 patch embed and the alternating trunk)
# ---------------------------------------------------------------------------------------------
class LayerScale(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.gamma = nn.Parameter(torch.empty(dim))

    def forward(self, x):
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


class Attention(nn.Module):
    """Softmax attention with qkv bias; optional qk-norm (LayerNorm over each head, eps 1e-5) and RoPE."""

    def __init__(self, dim: int, num_heads: int, qk_norm: bool):
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.q_norm = nn.LayerNorm(self.head_dim, eps=1e-5) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim, eps=1e-5) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        B, N, C = x.shape
        qkv = self.qkv(x).view(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)  # [3, B, nh, N, Dh]
        q, k, v = qkv.unbind(0)
        q, k = self.q_norm(q), self.k_norm(k)  # qk-norm before RoPE
        if rope is not None:
            q, k = apply_rope(q, *rope), apply_rope(k, *rope)
        # Under autocast LayerNorm returns fp32 while v is bf16: attend in v's dtype.
        out = F.scaled_dot_product_attention(q.to(v.dtype), k.to(v.dtype), v)  # [B, nh, N, Dh], scale 1/sqrt(Dh)
        return self.proj(out.transpose(1, 2).reshape(B, N, C))


class Block(nn.Module):
    """Pre-norm block: x + ls1(attn(norm1(x))), then x + ls2(mlp(norm2(x)))."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: int, norm_eps: float, qk_norm: bool):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(dim, num_heads, qk_norm)
        self.ls1 = LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim, mlp_ratio * dim)
        self.ls2 = LayerScale(dim)

    def forward(self, x: torch.Tensor, rope=None) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), rope))
        return x + self.ls2(self.mlp(self.norm2(x)))


# ---------------------------------------------------------------------------------------------
# Patch embed: DINOv2 ViT-L/14 with registers
# ---------------------------------------------------------------------------------------------
class ConvPatchEmbed(nn.Module):
    def __init__(self, patch_size: int, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x):  # [N, 3, H, W] -> [N, h*w, C]
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoV2(nn.Module):
    """Tokens [cls, registers, patches] through 24 blocks (LayerNorm eps 1e-6, no qk-norm, no RoPE)."""

    def __init__(self, cfg: VGGTConfig):
        super().__init__()
        C = cfg.embed_dim
        self.pos_grid = cfg.pos_grid
        self.num_register_tokens = cfg.num_register_tokens
        self.cls_token = nn.Parameter(torch.empty(1, 1, C))
        self.pos_embed = nn.Parameter(torch.empty(1, 1 + cfg.pos_grid**2, C))  # cls + grid, no registers
        self.register_tokens = nn.Parameter(torch.empty(1, cfg.num_register_tokens, C))
        self.mask_token = nn.Parameter(torch.empty(1, C))  # unused at inference; kept for the key layout
        self.patch_embed = ConvPatchEmbed(cfg.patch_size, C)
        self.blocks = nn.ModuleList(
            Block(C, cfg.num_heads, cfg.mlp_ratio, norm_eps=1e-6, qk_norm=False) for _ in range(cfg.patch_embed_depth)
        )
        self.norm = nn.LayerNorm(C, eps=1e-6)

    def position_embedding(self, h: int, w: int) -> torch.Tensor:
        """[1, 1 + h*w, C]: the learned grid resized (bicubic, antialiased, in fp32) to h x w; cls kept.

        The resize is skipped only when the grid already matches (h == w == pos_grid)."""
        M = self.pos_grid
        if (h, w) == (M, M):
            return self.pos_embed
        pe = self.pos_embed.float()
        grid = pe[:, 1:].reshape(1, M, M, -1).permute(0, 3, 1, 2)  # [1, C, M, M]
        grid = F.interpolate(grid, size=(h, w), mode="bicubic", antialias=True)
        grid = grid.permute(0, 2, 3, 1).reshape(1, h * w, -1)
        return torch.cat([pe[:, :1], grid], dim=1).to(self.pos_embed.dtype)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [N, 3, H, W] normalised -> final-norm patch tokens [N, h*w, C]."""
        N, _, H, W = x.shape
        p = self.patch_embed.proj.kernel_size[0]
        h, w = H // p, W // p
        t = self.patch_embed(x)  # [N, h*w, C]
        t = torch.cat([self.cls_token.expand(N, -1, -1), t], dim=1) + self.position_embedding(h, w)
        t = torch.cat([t[:, :1], self.register_tokens.expand(N, -1, -1), t[:, 1:]], dim=1)  # registers: no pos
        for blk in self.blocks:
            t = blk(t)
        return self.norm(t[:, 1 + self.num_register_tokens :])  # per-token norm: only the patch tokens are kept


# ---------------------------------------------------------------------------------------------
# The aggregator: patch embed + camera/register tokens + alternating frame/global attention
# ---------------------------------------------------------------------------------------------
def frame_tokens(token: torch.Tensor, B: int, S: int) -> torch.Tensor:
    """[1, 2, n, C] -> [B*S, n, C]: index 0 for frame 0 (the reference frame), index 1 for frames 1..S-1."""
    first = token[:, :1].expand(B, 1, *token.shape[2:])
    others = token[:, 1:].expand(B, S - 1, *token.shape[2:])
    return torch.cat([first, others], dim=1).reshape(B * S, *token.shape[2:])


class Aggregator(nn.Module):
    def __init__(self, cfg: VGGTConfig):
        super().__init__()
        self.cfg = cfg
        C = cfg.embed_dim
        self.patch_embed = DinoV2(cfg)
        self.frame_blocks = nn.ModuleList(
            Block(C, cfg.num_heads, cfg.mlp_ratio, norm_eps=1e-5, qk_norm=True) for _ in range(cfg.depth)
        )
        self.global_blocks = nn.ModuleList(
            Block(C, cfg.num_heads, cfg.mlp_ratio, norm_eps=1e-5, qk_norm=True) for _ in range(cfg.depth)
        )
        self.camera_token = nn.Parameter(torch.empty(1, 2, 1, C))
        self.register_token = nn.Parameter(torch.empty(1, 2, cfg.num_register_tokens, C))
        # Explicit device: real tensors even when the module is built under torch.device("meta").
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN, device="cpu").view(1, 1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD, device="cpu").view(1, 1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor, layers: tuple[int, ...]) -> torch.Tensor:
        """images [B, S, 3, H, W] in [0, 1] -> [B, S, len(layers), P, 2C], layer i = frame_i ++ global_i.

        Only blocks up to max(layers) are run."""
        cfg = self.cfg
        B, S, _, H, W = images.shape
        h, w = H // cfg.patch_size, W // cfg.patch_size
        C = cfg.embed_dim
        x = ((images - self.mean) / self.std).reshape(B * S, 3, H, W)
        patches = self.patch_embed(x)  # [B*S, h*w, C]
        special = [frame_tokens(self.camera_token, B, S), frame_tokens(self.register_token, B, S)]
        tokens = torch.cat([*special, patches], dim=1)  # [B*S, P, C]
        P = tokens.shape[1]

        pos = token_positions(h, w, cfg.patch_start_idx, device=images.device)  # [P, 2]
        rope_frame = rope_tables(pos, cfg.head_dim, cfg.rope_base)  # [P, Dh] each
        rope_global = tuple(t.repeat(S, 1) for t in rope_frame)  # [S*P, Dh]: same per-frame positions

        out = tokens.new_empty(B, S, len(layers), P, 2 * C)
        slots = {layer: j for j, layer in enumerate(layers)}
        for i in range(max(layers) + 1):
            tokens = self.frame_blocks[i](tokens.view(B * S, P, C), rope_frame)  # attention within each frame
            frame_out = tokens
            tokens = self.global_blocks[i](tokens.view(B, S * P, C), rope_global)  # attention across views
            if i in slots:
                out[:, :, slots[i], :, :C] = frame_out.view(B, S, P, C)
                out[:, :, slots[i], :, C:] = tokens.view(B, S, P, C)
        return out


# ---------------------------------------------------------------------------------------------
# The frozen backbone returned by load_backbone
# ---------------------------------------------------------------------------------------------
PRECISIONS = ("auto", "fp32", "bf16")


class VGGTBackbone(nn.Module):
    """Frozen VGGT aggregator returning the tokens of selected layers.

    forward(images [B, S, 3, H, W] float in [0, 1]) -> [B, S, len(layers), P, out_dim], layers in the
    order given, P = patch_start_idx + (H/14)*(W/14). View order matters (frame 0 is the reference).
    """

    def __init__(self, cfg: VGGTConfig, layers: tuple[int, ...] | None = None, precision: str = "auto",
                 weights_id: str = "uninitialised"):
        super().__init__()
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        self.config = cfg
        self.aggregator = Aggregator(cfg)
        self.layers = tuple(cfg.even4 if layers is None else layers)  # presets: loading.resolve_layers
        if not self.layers or not all(0 <= i < cfg.depth for i in self.layers):
            raise ValueError(f"layers {list(self.layers)}: {cfg.name} has layers 0..{cfg.depth - 1}")
        self.precision = precision
        self.weights_id = weights_id  # "sha256:<hex>" of the checkpoint file, or "random:<config>:<seed>"

    # --- sizes ---
    @property
    def out_dim(self) -> int:
        return self.config.out_dim

    @property
    def num_layers(self) -> int:
        return self.config.depth

    @property
    def patch_start_idx(self) -> int:
        return self.config.patch_start_idx

    @property
    def patch_size(self) -> int:
        return self.config.patch_size

    def num_tokens(self, height: int, width: int) -> int:
        """Tokens per frame P for an H x W image."""
        return self.patch_start_idx + (height // self.patch_size) * (width // self.patch_size)

    def fingerprint(self, image_size: tuple[int, int] | int) -> dict:
        """JSON-serialisable record of what produces the tokens (store it with cached features)."""
        hw = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
        return {
            "backbone": "vggt-aggregator",
            "config": self.config.name,
            "weights": self.weights_id,
            "layers": list(self.layers),
            "image_size": [int(hw[0]), int(hw[1])],
            "precision": self.resolved_precision(),
            "out_dim": self.out_dim,
            "patch_start_idx": self.patch_start_idx,
        }

    # --- frozen ---
    def freeze(self) -> "VGGTBackbone":
        for p in self.parameters():
            p.requires_grad_(False)
        return self.train(False)

    def train(self, mode: bool = True):
        return super().train(False)  # always eval: the backbone is frozen

    # --- forward ---
    def resolved_precision(self, device: torch.device | None = None) -> str:
        if self.precision != "auto":
            return self.precision
        if device is None:
            device = self.aggregator.camera_token.device
        return "bf16" if torch.device(device).type == "cuda" else "fp32"

    def check_images(self, images) -> None:
        """Raise a one-line ValueError unless images is float [B, S, 3, H, W] in [0, 1], H, W multiples of 14."""
        if not isinstance(images, torch.Tensor):
            raise ValueError(f"images must be a torch.Tensor [B, S, 3, H, W], got {type(images).__name__}")
        shape = tuple(images.shape)
        if images.ndim != 5:
            hint = " (one view per sample? add the view axis: images.unsqueeze(1))" if images.ndim == 4 else ""
            raise ValueError(f"images must be 5-D [B, S, 3, H, W], got shape {shape}{hint}")
        if shape[2] != 3:
            hint = " (channels-last? use images.permute(0, 1, 4, 2, 3))" if shape[4] == 3 else ""
            raise ValueError(f"images must have 3 (RGB) channels at dim 2, got shape {shape}{hint}")
        if not images.is_floating_point():
            raise ValueError(f"images must be float in [0, 1], got {images.dtype} (convert with images.float() / 255)")
        if shape[0] == 0 or shape[1] == 0:
            raise ValueError(f"images must have at least one sample and one view, got shape {shape}")
        for axis, size in (("H", shape[3]), ("W", shape[4])):
            if size % self.patch_size or size == 0:
                p = self.patch_size
                down, up = (size // p) * p, (size // p + 1) * p
                nearest = up if down == 0 or (size - down) > (up - size) else down
                raise ValueError(f"image {axis}={size} is not a multiple of the patch size {p}; "
                                 f"nearest valid size is {nearest}")
        device = self.aggregator.camera_token.device
        if images.device != device:
            raise ValueError(f"images are on {images.device} but the backbone is on {device}")
        lo, hi = torch.aminmax(images.detach())
        lo, hi = float(lo), float(hi)
        if not (lo >= 0.0 and hi <= 1.0):  # also catches NaN
            raise ValueError(f"image values must lie in [0, 1] (ImageNet normalisation happens inside), "
                             f"got min {lo:.4g} max {hi:.4g}")

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        self.check_images(images)
        device = images.device
        if self.resolved_precision(device) == "bf16":
            cast = torch.autocast(device.type, dtype=torch.bfloat16)
        else:
            cast = contextlib.nullcontext()
        with torch.no_grad(), cast:
            return self.aggregator(images.float(), self.layers)  # [B, S, L, P, out_dim]

    def extra_repr(self) -> str:
        return f"config={self.config.name}, layers={list(self.layers)}, weights={self.weights_id}"


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def gflops_per_timestep(cfg: VGGTConfig, height: int, width: int, views: int, layers_run: int | None = None) -> float:
    """Multiply-add FLOPs (2 per MAC) of the matmuls/convs of one timestep (S views), in GFLOP.

    `layers_run` trunk block pairs (default: all). Elementwise ops, norms and softmax are ignored."""
    C, R, p = cfg.embed_dim, cfg.num_register_tokens, cfg.patch_size
    n_patch = (height // p) * (width // p)
    hidden = cfg.mlp_ratio * C

    def block(n_tokens: int, seq: int, n_seq: int) -> float:
        linear = 2 * n_tokens * (C * 3 * C + C * C + 2 * C * hidden)
        attention = 2 * n_seq * 2 * seq * seq * C  # QK^T and AV
        return linear + attention

    n_pe = 1 + R + n_patch  # DINOv2 tokens per frame
    patch_embed = 2 * views * n_patch * (3 * p * p) * C + cfg.patch_embed_depth * block(views * n_pe, n_pe, views)
    P = cfg.patch_start_idx + n_patch
    pairs = cfg.depth if layers_run is None else layers_run
    trunk = pairs * (block(views * P, P, views) + block(views * P, views * P, 1))
    return (patch_embed + trunk) / 1e9

