"""Pretraining the project's VGGT aggregator on multi-view simulator sets, with VGGT's own objectives.

Facts: ../shared/docs/pretraining.md (VGGT paper and release). What is kept and what is simpler:

* **The aggregator** is `vggt.Aggregator`, unchanged, at a registered config (`vggt-s` by default); it
  is saved with VGGT-1B's key names (`aggregator.*`), so `load_backbone(<file>)` loads it like VGGT-1B.
* **Ground truth normalisation** (as VGGT): extrinsics made relative to the first frame, the scene
  scaled so that the mean distance of the valid points (in the first camera's frame) to its origin is 1;
  depths and translations scaled with it.
* **Camera head** (simpler than VGGT's, said in the README): each frame's camera token of the last
  layer (frame ++ global half), LayerNorm, a linear map, `CAMERA_BLOCKS` self-attention blocks across
  the frames, then `CAMERA_ITERS` refinement steps, each adding an MLP's correction given the current
  estimate (VGGT: 4 adaLN blocks, 4 iterations); every iteration supervised, iteration i of n weighed
  0.6 ** (n - 1 - i). Output: the 9-d `absT_quaR_FoV` encoding (t, quaternion x y z w, fov_h, fov_w).
* **Depth head** (`depth_head`): `dpt` (default), a smaller DPT as VGGT's: the 4 stored layers reassembled at
  4x, 2x, 1x and 1/2x the patch grid, fused coarse to fine with residual conv units (48 channels, VGGT 256),
  upsampled to the image, two convs that also see the image; or `patch` (the first runs'): the patch tokens
  of the 4 layers concatenated, an MLP to a 14 x 14 x 2 patch of (log depth, confidence), pixel-shuffled to
  full size, a residual 3 x 3 conv pair. Depth = exp, confidence = 1 + exp (as VGGT).
* **Segmentation head** (the stand-in for DINOv2's semantics): a linear map of each last-layer patch
  token to the class fractions of its 14 x 14 pixels (sims/libero/multiview.categories), soft cross-entropy.
* **Point head** (VGGT's point map; off by default, as in VGGT's release config; `point_weight` > 0
  builds it): a second DPT head (the depth head's shape, 4 outputs) predicting each pixel's 3-D point in
  the first camera's frame, in scene units (the normalised world VGGT's point map lives in): xyz through
  VGGT's `inv_log` activation (sign(x) (exp|x| - 1)), confidence 1 + exp. Unlike depth, which each view
  predicts in its own camera, it makes every view's tokens say where a surface is in one frame shared by
  the views.
* **Layout head** (beyond VGGT, off by default; `layout_weight` > 0 builds it): where each object is, read the
  way the policy's projector reads tokens (policy/projector.py): per stored layer a LayerNorm, a pointwise linear
  map to `layout_width` channels (256, the projector's D_conv; the first run's 64) + ReLU, the mean over the view's
  patch tokens, then one linear map to every class's centroid (x, y, z in the
  first camera's frame, scene units, as the point map) and a presence logit. The truth: the mean of the lifted
  valid pixels of each class (>= 1, not the scene) over the set's views, present when at least
  LAYOUT_MIN_PIXELS pixels show it. Dense heads make a token say what its own patch is; this one makes the
  pooled tokens of every view say where the objects are, the form a pooled read-out of a frozen backbone needs.
* **Token point head** (beyond VGGT, off by default; `token_point_weight` > 0 builds it): what a token says
  about its own patch, linearly, in the form a pooled read-out keeps: per stored layer a LayerNorm and one linear
  map of each patch token to, for every class c, (c's share of the patch's pixels) x (the mean point of those
  pixels), x y z in the first camera's frame, scene units (the oracle backbone's role-weighted points, with the
  classes for roles; `class_points`). Linear in the token and summed over a view's patches it is (each class's
  visible area) x (its centroid), so the projector's pointwise map and average pool can read where each object
  is; the DPT heads leave the where to their convolutions and the layout head to a pooled map trained once per set.
  `token_point_groups="roles"`: three groups instead of the classes, the scene, the robot and every object
  together (`role_groups`): the where of "an object" without the which, trained on every object patch of every set.
* **Losses**: total = 5 x camera + depth + seg_weight x segmentation + point_weight x points + layout_weight x
  layout (L1 of the present classes' centroids, summed over x y z, + binary cross-entropy of presence) +
  token_point_weight x token points (L1 summed over classes and x y z, per patch, averaged over patches and
  layers, each patch weighed as the segmentation loss weighs it). Camera: L1 on
  T, R and 0.5 x FoV (the release's weights). Depth: |d - d_gt| c - 0.2 log c over valid pixels, plus the
  confidence-weighted gradient of the depth error at 3 scales. Points: the same with the Euclidean norm of
  the point error. Segmentation: soft cross-entropy per patch; `seg_object_weight` > 1 weighs a patch by
  1 + (seg_object_weight - 1) x its object pixels' fraction (a weighted mean: the objects count more).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from .vggt import Aggregator, Block, VGGTConfig

POSE_DIM = 9
CAMERA_BLOCKS = 2
CAMERA_ITERS = 3
VALID_MAX_M = 7.99          # depth is clipped at 8 m (sims/geometry.MAX_DEPTH_M): farther pixels are not supervised
CONF_REG = 0.2
GRAD_SCALES = (1, 2, 4)
CAMERA_WEIGHT = 5.0
LAYOUT_MIN_PIXELS = 4        # a class counts as present in a set when at least this many valid pixels show it


# ---- geometry of the ground truth ------------------------------------------------------------------
def mat_to_quat_xyzw(R: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] rotation -> [..., 4] unit quaternion (x, y, z, w), the sign making its largest-magnitude
    component positive. (w >= 0, the usual choice, flips sign at random for the wrist camera, whose rotation
    from the agentview is near 180 degrees, so w is near 0: an L1 target that jumps. Largest-positive is w >= 0
    for small rotations and stable near 180 degrees about a fixed axis.)"""
    m = R
    t = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    q = torch.stack([
        torch.sqrt(torch.clamp(1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], min=0)) / 2,
        torch.sqrt(torch.clamp(1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], min=0)) / 2,
        torch.sqrt(torch.clamp(1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2], min=0)) / 2,
        torch.sqrt(torch.clamp(1 + t, min=0)) / 2], dim=-1)
    # signs from the off-diagonal terms, relative to w (copysign); w >= 0
    q[..., 0] = torch.copysign(q[..., 0], m[..., 2, 1] - m[..., 1, 2])
    q[..., 1] = torch.copysign(q[..., 1], m[..., 0, 2] - m[..., 2, 0])
    q[..., 2] = torch.copysign(q[..., 2], m[..., 1, 0] - m[..., 0, 1])
    q = F.normalize(q, dim=-1)
    big = q.gather(-1, q.abs().argmax(-1, keepdim=True))
    return q * torch.where(big < 0, -1.0, 1.0)


def quat_xyzw_to_mat(q: torch.Tensor) -> torch.Tensor:
    q = F.normalize(q, dim=-1)
    x, y, z, w = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], dim=-1).reshape(*q.shape[:-1], 3, 3)


def lift_points(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """depth [..., H, W] (camera z), K [..., 3, 3] -> camera-frame points [..., H, W, 3] (pixel centres +0.5)."""
    H, W = depth.shape[-2:]
    u = torch.arange(W, dtype=depth.dtype, device=depth.device) + 0.5
    v = torch.arange(H, dtype=depth.dtype, device=depth.device) + 0.5
    fx, fy = K[..., 0, 0, None, None], K[..., 1, 1, None, None]
    cx, cy = K[..., 0, 2, None, None], K[..., 1, 2, None, None]
    x = (u[None, :] - cx) / fx * depth
    y = (v[:, None] - cy) / fy * depth
    return torch.stack([x, y, depth], dim=-1)


@dataclass
class Target:
    """The normalised ground truth of a batch of sets (B sets of S views)."""
    pose: torch.Tensor      # [B, S, 9]
    depth: torch.Tensor     # [B, S, H, W] in scene units
    valid: torch.Tensor     # [B, S, H, W] bool
    seg: torch.Tensor       # [B, S, h*w, n_classes] class fractions per patch
    scale: torch.Tensor     # [B] metres -> scene units
    rel: torch.Tensor       # [B, S, 4, 4] camera_i from camera_0 (metres)
    points: torch.Tensor    # [B, S, H, W, 3] each pixel's point in camera 0's frame, scene units (the point map)
    layout: torch.Tensor    # [B, n_classes, 3] each class's centroid over the set's views, camera 0's frame, scene units
    present: torch.Tensor   # [B, n_classes] bool: the class shows on >= LAYOUT_MIN_PIXELS valid pixels (never the scene)
    class_points: torch.Tensor   # [B, S, h*w, n_classes, 3] per patch: each class's valid-pixel share x their mean point (camera 0, scene units)


def normalise(depth_m: torch.Tensor, K: torch.Tensor, T_wc: torch.Tensor, seg: torch.Tensor, n_classes: int,
              patch: int) -> Target:
    """VGGT's normalisation of one batch: depth_m [B, S, H, W] metres, K [B, S, 3, 3], T_wc [B, S, 4, 4]
    (world_from_camera, OpenCV), seg [B, S, H, W] class ids -> Target."""
    B, S, H, W = depth_m.shape
    valid = (depth_m > 0) & (depth_m < VALID_MAX_M)
    T64 = T_wc.double()                                          # rotations in float64: quaternions near 180 deg
    rel = torch.linalg.inv(T64) @ T64[:, :1]                     # camera_i from camera_0
    cam0_from_cam = torch.linalg.inv(rel).float()                # camera_0 from camera_i
    pts = lift_points(depth_m, K)                                # [B, S, H, W, 3] in camera i
    p0 = torch.einsum("bsij,bshwj->bshwi", cam0_from_cam[..., :3, :3], pts) + cam0_from_cam[..., None, None, :3, 3]
    dist = p0.norm(dim=-1)
    mean = (dist * valid).sum(dim=(1, 2, 3)) / valid.sum(dim=(1, 2, 3)).clamp(min=1)
    scale = 1.0 / mean.clamp(min=1e-6)
    t = rel[..., :3, 3].float() * scale[:, None, None]
    quat = mat_to_quat_xyzw(rel[..., :3, :3]).float()
    rel = rel.float()
    fov_h = 2 * torch.atan((H / 2) / K[..., 1, 1])
    fov_w = 2 * torch.atan((W / 2) / K[..., 0, 0])
    pose = torch.cat([t, quat, fov_h[..., None], fov_w[..., None]], dim=-1)
    points = p0 * scale[:, None, None, None, None]
    layout, present = class_centroids(points, valid, seg, n_classes)
    return Target(pose, depth_m * scale[:, None, None, None], valid, patch_fractions(seg, n_classes, patch), scale, rel,
                  points, layout, present, class_points(points, valid, seg, n_classes, patch))


def class_points(points: torch.Tensor, valid: torch.Tensor, seg: torch.Tensor, n_classes: int, patch: int) -> torch.Tensor:
    """points [B, S, H, W, 3], valid [B, S, H, W], seg class ids [B, S, H, W] -> [B, S, h*w, n_classes, 3]: per
    patch, the sum of each class's valid points over the patch's patch x patch pixels, divided by that pixel count
    (= the class's valid share of the patch x the mean of its points; 0 where the class is absent)."""
    B, S, H, W = seg.shape
    h, w = H // patch, W // patch
    tile = lambda x: x.reshape(B * S, h, patch, w, patch, *x.shape[4:]).transpose(2, 3).reshape(B * S * h * w, patch * patch, *x.shape[4:])
    cls = tile(seg.long().clamp(max=n_classes - 1))                                   # [BS hw, pp]
    idx = (cls + n_classes * torch.arange(cls.shape[0], device=seg.device)[:, None]).reshape(-1)
    pts = (tile(points) * tile(valid)[..., None].to(points.dtype)).reshape(-1, 3)
    out = torch.zeros(cls.shape[0] * n_classes, 3, device=points.device, dtype=points.dtype).index_add_(0, idx, pts)
    return out.reshape(B, S, h * w, n_classes, 3) / (patch * patch)


TOKEN_POINT_GROUPS = ("classes", "roles")


def role_groups(x: torch.Tensor, dim: int) -> torch.Tensor:
    """Classes -> the three roles along dim: the scene (0), the robot (1), every object (classes >= 2) summed.
    Exact for anything linear in the class indicator (class_points, patch fractions, class probabilities)."""
    x = x.movedim(dim, -1)
    return torch.cat([x[..., :2], x[..., 2:].sum(-1, keepdim=True)], dim=-1).movedim(-1, dim)


def class_centroids(points: torch.Tensor, valid: torch.Tensor, seg: torch.Tensor, n_classes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """points [B, S, H, W, 3], valid [B, S, H, W], seg class ids [B, S, H, W] -> the mean point of each class's
    valid pixels over the views [B, n_classes, 3] and its presence [B, n_classes] (>= LAYOUT_MIN_PIXELS pixels;
    the scene, class 0, never)."""
    B = points.shape[0]
    cls = seg.long().reshape(B, -1).clamp(max=n_classes - 1) + n_classes * torch.arange(B, device=seg.device)[:, None]
    v = valid.reshape(B, -1)
    idx, pts = cls[v], points.reshape(B, -1, 3)[v]
    sums = torch.zeros(B * n_classes, 3, device=points.device, dtype=points.dtype).index_add_(0, idx, pts)
    counts = torch.zeros(B * n_classes, device=points.device, dtype=points.dtype).index_add_(0, idx, torch.ones_like(idx, dtype=points.dtype))
    centroid = (sums / counts.clamp(min=1)[:, None]).reshape(B, n_classes, 3)
    present = (counts >= LAYOUT_MIN_PIXELS).reshape(B, n_classes)
    present[:, 0] = False
    return centroid, present


def patch_fractions(seg: torch.Tensor, n_classes: int, patch: int) -> torch.Tensor:
    """seg [B, S, H, W] class ids -> [B, S, h*w, n_classes]: the fraction of each patch's pixels per class."""
    B, S, H, W = seg.shape
    h, w = H // patch, W // patch
    cls = seg.long().reshape(B * S, h, patch, w, patch).permute(0, 1, 3, 2, 4).reshape(B * S, h * w, patch * patch)
    if int(cls.max()) >= n_classes:
        raise ValueError(f"segmentation class {int(cls.max())} outside the {n_classes} classes of the heads")
    counts = torch.zeros(B * S, h * w, n_classes, device=seg.device).scatter_add_(2, cls, torch.ones(cls.shape, device=seg.device))
    return (counts / (patch * patch)).reshape(B, S, h * w, n_classes)


# ---- heads ---------------------------------------------------------------------------------------------
class CameraHead(nn.Module):
    def __init__(self, cfg: VGGTConfig):
        super().__init__()
        C = cfg.embed_dim
        self.norm = nn.LayerNorm(2 * C)
        self.proj = nn.Linear(2 * C, C)
        self.blocks = nn.ModuleList(Block(C, cfg.num_heads, cfg.mlp_ratio, norm_eps=1e-5, qk_norm=True)
                                    for _ in range(CAMERA_BLOCKS))
        for blk in self.blocks:                   # vggt.LayerScale is allocated empty (its loaders fill it)
            nn.init.constant_(blk.ls1.gamma, 0.1)
            nn.init.constant_(blk.ls2.gamma, 0.1)
        self.embed_pose = nn.Linear(POSE_DIM, C)
        self.refine = nn.Sequential(nn.LayerNorm(C), nn.Linear(C, C), nn.GELU(), nn.Linear(C, POSE_DIM))
        nn.init.zeros_(self.embed_pose.weight)
        nn.init.zeros_(self.embed_pose.bias)

    def forward(self, camera_tokens: torch.Tensor) -> list[torch.Tensor]:
        """camera_tokens [B, S, 2C] -> CAMERA_ITERS estimates [B, S, 9], the last the best."""
        x = self.proj(self.norm(camera_tokens))
        for blk in self.blocks:
            x = blk(x)
        pose = torch.zeros(*x.shape[:-1], POSE_DIM, device=x.device, dtype=x.dtype)
        out = []
        for _ in range(CAMERA_ITERS):
            pose = pose + self.refine(x + self.embed_pose(pose.detach()))
            out.append(pose)
        return out


class DepthHead(nn.Module):
    def __init__(self, cfg: VGGTConfig, n_layers: int, hidden: int = 256, refine: int = 32):
        super().__init__()
        self.p = cfg.patch_size
        d = n_layers * 2 * cfg.embed_dim
        self.mlp = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, hidden), nn.GELU(), nn.Linear(hidden, 2 * self.p * self.p))
        self.refine = nn.Sequential(nn.Conv2d(5, refine, 3, padding=1), nn.ReLU(), nn.Conv2d(refine, 2, 3, padding=1))
        nn.init.zeros_(self.refine[-1].weight)
        nn.init.zeros_(self.refine[-1].bias)

    def forward(self, patch_tokens: torch.Tensor, images: torch.Tensor, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
        """patch_tokens [B, S, L, h*w, 2C], images [B, S, 3, H, W] -> depth, confidence [B, S, H, W]."""
        B, S = patch_tokens.shape[:2]
        x = patch_tokens.permute(0, 1, 3, 2, 4).reshape(B * S, h * w, -1)
        y = self.mlp(x).reshape(B * S, h, w, 2, self.p, self.p)
        y = y.permute(0, 3, 1, 4, 2, 5).reshape(B * S, 2, h * self.p, w * self.p)
        y = y + self.refine(torch.cat([y, images.reshape(B * S, 3, *images.shape[-2:]) - 0.5], dim=1))
        y = y.reshape(B, S, 2, h * self.p, w * self.p)
        return torch.exp(y[:, :, 0].clamp(max=10.0)), 1 + torch.exp(y[:, :, 1].clamp(max=10.0))


class ResidualConvUnit(nn.Module):
    """DPT's residual unit: x + conv(relu(conv(relu(x))))."""

    def __init__(self, c: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c, c, 3, padding=1)
        self.conv2 = nn.Conv2d(c, c, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class FusionBlock(nn.Module):
    """DPT's feature fusion: (the coarser path, upsampled) + RCU(skip), RCU, then a 1 x 1 conv."""

    def __init__(self, c: int, skip: bool):
        super().__init__()
        self.skip = ResidualConvUnit(c) if skip else None
        self.unit = ResidualConvUnit(c)
        self.out = nn.Conv2d(c, c, 1)

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None, size: tuple[int, int]) -> torch.Tensor:
        if skip is not None:
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=True) + self.skip(skip)
        x = F.interpolate(self.unit(x), size=size, mode="bilinear", align_corners=True)
        return self.out(x)


class DPTHead(nn.Module):
    """A smaller DPT (VGGT's dense head, Ranftl et al.): the patch tokens of the 4 stored layers, each
    LayerNormed and projected, reassembled as maps at 4x, 2x, 1x and 1/2x the patch grid (earliest layer
    finest), fused coarse to fine with residual conv units, then upsampled to the image, where two convs
    that also see the image give (log depth, confidence). Where the patch head (`DepthHead`) predicts
    each 14 x 14 patch from its own token alone, neighbouring patches meet here at every scale."""

    SCALES = (4.0, 2.0, 1.0, 0.5)

    def __init__(self, cfg: VGGTConfig, n_layers: int, features: int = 48, widths=(48, 96, 192, 192), out: int = 16,
                 n_out: int = 2):
        super().__init__()
        if n_layers != len(self.SCALES):
            raise ValueError(f"DPTHead reads {len(self.SCALES)} layers; the config stores {n_layers}")
        d = 2 * cfg.embed_dim
        self.norm = nn.LayerNorm(d)
        self.proj = nn.ModuleList(nn.Conv2d(d, w, 1) for w in widths)
        self.resize = nn.ModuleList([nn.ConvTranspose2d(widths[0], widths[0], 4, stride=4),
                                     nn.ConvTranspose2d(widths[1], widths[1], 2, stride=2), nn.Identity(),
                                     nn.Conv2d(widths[3], widths[3], 3, stride=2, padding=1)])
        self.rn = nn.ModuleList(nn.Conv2d(w, features, 3, padding=1, bias=False) for w in widths)
        self.fuse = nn.ModuleList([FusionBlock(features, skip=i < 3) for i in range(4)])   # [0] finest
        self.head1 = nn.Conv2d(features, out, 3, padding=1)
        self.head2 = nn.Sequential(nn.Conv2d(out + 3, out, 3, padding=1), nn.ReLU(), nn.Conv2d(out, n_out, 1))

    def forward(self, patch_tokens: torch.Tensor, images: torch.Tensor, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
        """patch_tokens [B, S, L, h*w, 2C], images [B, S, 3, H, W] -> depth, confidence [B, S, H, W]."""
        y = self.maps(patch_tokens, images, h, w)
        return torch.exp(y[:, :, 0].clamp(max=10.0)), 1 + torch.exp(y[:, :, 1].clamp(max=10.0))

    def maps(self, patch_tokens: torch.Tensor, images: torch.Tensor, h: int, w: int) -> torch.Tensor:
        """The head's raw outputs [B, S, n_out, H, W] (before the activations)."""
        B, S, L = patch_tokens.shape[:3]
        H, W = images.shape[-2:]
        x = self.norm(patch_tokens).reshape(B * S, L, h, w, -1).permute(0, 1, 4, 2, 3)   # [BS, L, 2C, h, w]
        maps = [self.rn[i](self.resize[i](self.proj[i](x[:, i]))) for i in range(L)]
        y = self.fuse[3](maps[3], None, maps[2].shape[-2:])
        y = self.fuse[2](y, maps[2], maps[1].shape[-2:])
        y = self.fuse[1](y, maps[1], maps[0].shape[-2:])
        y = self.fuse[0](y, maps[0], (2 * maps[0].shape[-2], 2 * maps[0].shape[-1]))
        y = F.interpolate(self.head1(y), size=(H, W), mode="bilinear", align_corners=True)
        return self.head2(torch.cat([F.relu(y), images.reshape(B * S, 3, H, W) - 0.5], dim=1)).reshape(B, S, -1, H, W)


class PointHead(DPTHead):
    """VGGT's point map: the DPT head with 4 outputs, xyz (camera 0's frame, scene units) and confidence."""

    def __init__(self, cfg: VGGTConfig, n_layers: int):
        super().__init__(cfg, n_layers, n_out=4)

    def forward(self, patch_tokens: torch.Tensor, images: torch.Tensor, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
        """-> points [B, S, H, W, 3], confidence [B, S, H, W]."""
        y = self.maps(patch_tokens, images, h, w)
        xyz = y[:, :, :3].permute(0, 1, 3, 4, 2).clamp(-10.0, 10.0)
        return torch.sign(xyz) * torch.expm1(xyz.abs()), 1 + torch.exp(y[:, :, 3].clamp(max=10.0))


DEPTH_HEADS = {"patch": DepthHead, "dpt": DPTHead}


class SegHead(nn.Module):
    def __init__(self, cfg: VGGTConfig, n_classes: int):
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(2 * cfg.embed_dim), nn.Linear(2 * cfg.embed_dim, n_classes))

    def forward(self, patch_tokens: torch.Tensor) -> torch.Tensor:
        return self.net(patch_tokens)             # [B, S, h*w, n_classes] logits


class LayoutHead(nn.Module):
    """Every class's centroid and presence from each view's pooled tokens (the projector's read-out shape)."""

    def __init__(self, cfg: VGGTConfig, n_layers: int, n_classes: int, width: int):
        super().__init__()
        C2 = 2 * cfg.embed_dim
        self.norms = nn.ModuleList(nn.LayerNorm(C2) for _ in range(n_layers))
        self.maps = nn.ModuleList(nn.Linear(C2, width) for _ in range(n_layers))
        self.out = nn.Linear(n_layers * width, 4 * n_classes)
        self.n_classes = n_classes

    def forward(self, patch_tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """patch_tokens [B, S, L, h*w, 2C] -> centroids [B, S, n_classes, 3], presence logits [B, S, n_classes]."""
        B, S, L = patch_tokens.shape[:3]
        pooled = [torch.relu(self.maps[l](self.norms[l](patch_tokens[:, :, l]))).mean(dim=2) for l in range(L)]
        y = self.out(torch.cat(pooled, dim=-1)).reshape(B, S, self.n_classes, 4)
        return y[..., :3], y[..., 3]


class TokenPointHead(nn.Module):
    """Per stored layer, each patch token's class-weighted points (class_points) by one linear map."""

    def __init__(self, cfg: VGGTConfig, n_layers: int, n_classes: int):
        super().__init__()
        C2 = 2 * cfg.embed_dim
        self.norms = nn.ModuleList(nn.LayerNorm(C2) for _ in range(n_layers))
        self.maps = nn.ModuleList(nn.Linear(C2, 3 * n_classes) for _ in range(n_layers))
        for m in self.maps:      # zero at the start: the truth is 0 on every channel of a class the patch does not show
            nn.init.zeros_(m.weight)   # (a random map starts ~70x the all-zero guess's error; its gradient, clipped
            nn.init.zeros_(m.bias)     # with the others', starved the other heads: measured, seg 3.4 against 1.2 at step 90)
        self.n_classes = n_classes

    def forward(self, patch_tokens: torch.Tensor) -> torch.Tensor:
        """patch_tokens [B, S, L, h*w, 2C] -> [B, S, L, h*w, n_classes, 3]."""
        L = patch_tokens.shape[2]
        y = torch.stack([self.maps[l](self.norms[l](patch_tokens[:, :, l])) for l in range(L)], dim=2)
        return y.reshape(*y.shape[:-1], self.n_classes, 3)


class PretrainModel(nn.Module):
    """The aggregator (trainable) and the pretraining-only heads (dropped when the backbone is frozen).
    `freeze_aggregator`: train the heads only (the random-init baseline of `make backbone-eval`); `point_head`:
    also VGGT's point-map head; `layout_width` > 0: the pooled object-layout head, that many channels per layer;
    `token_points`: the per-token class-weighted point head (each built after the others: their seeded init is
    the same with or without it)."""

    def __init__(self, cfg: VGGTConfig, n_classes: int, freeze_aggregator: bool = False, depth_head: str = "dpt",
                 point_head: bool = False, layout_width: int = 0, token_points: bool = False,
                 token_point_groups: str = "classes"):
        super().__init__()
        if depth_head not in DEPTH_HEADS:
            raise ValueError(f"unknown depth head {depth_head!r}; valid: {', '.join(DEPTH_HEADS)}")
        if token_point_groups not in TOKEN_POINT_GROUPS:
            raise ValueError(f"unknown token point groups {token_point_groups!r}; valid: {', '.join(TOKEN_POINT_GROUPS)}")
        self.cfg = cfg
        self.aggregator = Aggregator(cfg)
        self.layers = tuple(sorted(set(cfg.even4) | {cfg.depth - 1}))
        self.camera_head = CameraHead(cfg)
        self.depth_head = DEPTH_HEADS[depth_head](cfg, len(cfg.even4))
        self.seg_head = SegHead(cfg, n_classes)
        self.point_head = PointHead(cfg, len(cfg.even4)) if point_head else None
        self.layout_head = LayoutHead(cfg, len(cfg.even4), n_classes, layout_width) if layout_width > 0 else None
        self.token_point_head = TokenPointHead(cfg, len(cfg.even4), 3 if token_point_groups == "roles" else n_classes) \
            if token_points else None
        self.n_classes = n_classes
        self.freeze_aggregator = freeze_aggregator
        if freeze_aggregator:
            self.aggregator.requires_grad_(False)

    def aggregator_state(self) -> dict[str, torch.Tensor]:
        """The aggregator's tensors under VGGT-1B's names (`aggregator.*`)."""
        return {f"aggregator.{k}": v.detach().cpu().clone().contiguous() for k, v in self.aggregator.state_dict().items()}

    def load_aggregator(self, state: dict[str, torch.Tensor]) -> None:
        self.aggregator.load_state_dict({k[len("aggregator."):]: v for k, v in state.items()}, strict=True)

    def forward(self, images: torch.Tensor) -> dict:
        """images [B, S, 3, H, W] in [0, 1] -> {"tokens": [B, S, L, P, 2C], "pose": [..], "depth", "conf", "seg"}."""
        cfg = self.cfg
        B, S, _, H, W = images.shape
        h, w = H // cfg.patch_size, W // cfg.patch_size
        ctx = torch.no_grad() if self.freeze_aggregator else torch.enable_grad()
        with ctx:
            tokens = self.aggregator(images, self.layers)
        last = tokens[:, :, self.layers.index(cfg.depth - 1)]
        ps = cfg.patch_start_idx
        dense = tokens[:, :, [self.layers.index(i) for i in cfg.even4], ps:]
        depth, conf = self.depth_head(dense, images, h, w)
        out = {"tokens": tokens, "pose": self.camera_head(last[:, :, 0]), "depth": depth, "conf": conf,
               "seg": self.seg_head(last[:, :, ps:])}
        if self.point_head is not None:
            out["points"], out["point_conf"] = self.point_head(dense, images, h, w)
        if self.layout_head is not None:
            out["layout"], out["layout_logit"] = self.layout_head(dense)
        if self.token_point_head is not None:
            out["token_points"] = self.token_point_head(dense)
        return out


# ---- losses ---------------------------------------------------------------------------------------------
def camera_loss(preds: list[torch.Tensor], gt: torch.Tensor) -> tuple[torch.Tensor, dict]:
    n = len(preds)
    total, parts = 0.0, {}
    for i, p in enumerate(preds):
        lt = (p[..., :3] - gt[..., :3]).abs().mean()
        lr = (p[..., 3:7] - gt[..., 3:7]).abs().mean()
        lf = (p[..., 7:] - gt[..., 7:]).abs().mean()
        total = total + 0.6 ** (n - 1 - i) * (lt + lr + 0.5 * lf)
        if i == n - 1:
            parts = {"cam_T": float(lt.detach()), "cam_R": float(lr.detach()), "cam_FoV": float(lf.detach())}
    return total, parts


def dense_loss(err: torch.Tensor, conf: torch.Tensor, v: torch.Tensor, dist, channels: int) -> tuple[torch.Tensor, torch.Tensor]:
    """VGGT's confidence-weighted regression over valid pixels: dist(err) c - 0.2 log c, plus the confidence-
    weighted dist of the error's differences between neighbouring pixels at 3 scales. err [..., H, W] (depth,
    channels 0) or [..., H, W, C] (points, channels 1); dist maps an error to its size per pixel."""
    tail = (slice(None),) * channels       # the channel dims after H, W
    n = v.sum().clamp(min=1)
    reg = ((dist(err) * conf - CONF_REG * torch.log(conf)) * v).sum() / n
    grad = 0.0
    every, drop_first, drop_last = slice(None), slice(1, None), slice(None, -1)
    for s in GRAD_SCALES:
        e = err[(Ellipsis, slice(None, None, s), slice(None, None, s), *tail)]
        c, m = conf[..., ::s, ::s], v[..., ::s, ::s]
        mx = m[..., :, 1:] * m[..., :, :-1]
        my = m[..., 1:, :] * m[..., :-1, :]
        dx = e[(Ellipsis, every, drop_first, *tail)] - e[(Ellipsis, every, drop_last, *tail)]
        dy = e[(Ellipsis, drop_first, every, *tail)] - e[(Ellipsis, drop_last, every, *tail)]
        gx = (dist(dx) * c[..., :, 1:] * mx).sum() / mx.sum().clamp(min=1)
        gy = (dist(dy) * c[..., 1:, :] * my).sum() / my.sum().clamp(min=1)
        grad = grad + (gx + gy) / len(GRAD_SCALES)
    return reg, grad


def depth_loss(depth: torch.Tensor, conf: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, dict]:
    v = valid.float()
    reg, grad = dense_loss((depth - gt) * v, conf, v, torch.abs, 0)
    return reg + grad, {"depth_reg": float(reg.detach()), "depth_grad": float(grad.detach())}


def point_loss(points: torch.Tensor, conf: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, dict]:
    """depth_loss for the point map: points, gt [B, S, H, W, 3], a pixel's error its Euclidean distance (and
    the gradient term's, the norm of the error vectors' difference)."""
    v = valid.float()
    err = (points - gt) * v[..., None]
    reg, grad = dense_loss(err, conf, v, lambda e: e.norm(dim=-1), 1)
    dist = err.detach().norm(dim=-1)
    return reg + grad, {"point_l2": float((dist * v).sum() / v.sum().clamp(min=1))}


def seg_loss(logits: torch.Tensor, frac: torch.Tensor, object_weight: float = 1.0) -> torch.Tensor:
    """Soft cross-entropy per patch, averaged. `object_weight` != 1: a weighted average, each patch weighing
    1 + (object_weight - 1) x the fraction of its pixels on objects (classes >= 2: not the scene, not the
    robot), so the patches that tell objects apart count more than the table's."""
    ce = -(frac * F.log_softmax(logits.float(), dim=-1)).sum(-1)
    if object_weight == 1.0:
        return ce.mean()
    w = patch_weights(frac, object_weight)
    return (w * ce).sum() / w.sum()


def patch_weights(frac: torch.Tensor, object_weight: float) -> torch.Tensor:
    """frac [..., n_classes] class fractions per patch -> each patch's weight 1 + (object_weight - 1) x its
    object pixels' fraction (classes >= 2): the one convention of SEG_OBJECT_WEIGHT, for every loss it weighs."""
    return 1.0 + (object_weight - 1.0) * frac[..., 2:].sum(-1)


def layout_loss(xyz: torch.Tensor, logit: torch.Tensor, target: Target) -> tuple[torch.Tensor, dict]:
    """xyz [B, S, n, 3], logit [B, S, n] (every view predicts the set's layout): L1 of the present classes'
    centroids (summed over x y z, averaged over present class-views) + presence cross-entropy; `layout_cm`: the
    mean centroid error in centimetres (scene units back to metres)."""
    m = target.present[:, None, :].expand_as(logit).float()
    diff = xyz.float() - target.layout[:, None]
    n = m.sum().clamp(min=1)
    l1 = (diff.abs().sum(-1) * m).sum() / n
    bce = F.binary_cross_entropy_with_logits(logit.float(), m)
    cm = (diff.detach().norm(dim=-1) / target.scale[:, None, None] * m).sum() / n * 100
    return l1 + bce, {"layout_l1": float(l1.detach()), "layout_presence": float(bce.detach()), "layout_cm": float(cm)}


def token_point_loss(pred: torch.Tensor, target: Target, object_weight: float = 1.0) -> tuple[torch.Tensor, dict]:
    """pred [B, S, L, h*w, n, 3] (n: the classes, or the 3 roles: role_groups): L1 summed over classes and x y z per
    patch, averaged over layers and patches, each patch weighed 1 + (object_weight - 1) x its object pixels'
    fraction (as seg_loss); `token_point_cm`: the mean per-patch error of the objects' channels (classes >= 2) on
    patches that show an object, in cm."""
    diff = pred.float() - token_point_truth(target.class_points, pred.shape[-2])[:, :, None]   # [B, S, L, hw, n, 3]
    per_patch = diff.abs().sum(dim=(-1, -2)).mean(dim=2)                   # [B, S, hw]
    w = patch_weights(target.seg, object_weight)                           # [B, S, hw]
    loss = (w * per_patch).sum() / w.sum()
    with torch.no_grad():
        cm = token_point_cm(diff, target.seg, target.scale)
    return loss, {"token_point_cm": cm}


def token_point_truth(class_pts: torch.Tensor, n: int) -> torch.Tensor:
    """class_points [.., n_classes, 3] in the head's groups: as they are (n = n_classes) or the 3 roles."""
    if n == class_pts.shape[-2]:
        return class_pts
    if n == 3:
        return role_groups(class_pts, -2)
    raise ValueError(f"a token point head of {n} groups: neither the {class_pts.shape[-2]} classes nor the 3 roles")


def token_point_cm(diff: torch.Tensor, frac: torch.Tensor, scale: torch.Tensor) -> float:
    """diff [B, S, (L,) hw, n, 3] (prediction - class_points; L layers: their mean error), frac [B, S, hw, n] patch
    class fractions, scale [B]: the mean per-patch error of the objects' channels (classes >= 2, summed) on patches
    that show an object, in cm."""
    err = diff[..., 2:, :].double().norm(dim=-1).sum(-1)
    err = (err.mean(dim=2) if err.dim() == 4 else err) / scale[:, None, None].double() * 100   # [B, S, hw]
    m = frac[..., 2:].sum(-1) > 0
    return float(err[m].mean()) if m.any() else math.nan


def view_centroids(points: torch.Tensor, share: torch.Tensor) -> torch.Tensor:
    """points [N, S, hw, n, 3] class-weighted points per patch (class_points' form), share [N, S, hw, n] each
    class's share of each patch -> [N, S, n, 3]: each class's centroid in each view (sum of points / sum of shares)."""
    return points.double().sum(2) / share.double().sum(2).clamp(min=1e-6)[..., None]


def token_point_metrics(pred: torch.Tensor | None, seg_logits: torch.Tensor | None, class_pts: torch.Tensor,
                        frac: torch.Tensor, scale: torch.Tensor, patch_pixels: int,
                        guess: torch.Tensor | None = None, roles: bool = False) -> dict:
    """What the token point head says of held-out scenes (pred [N, S, hw, n, 3], the stored layers' mean; None: the
    all-zero guess; n: the classes, or the 3 roles, as `roles` says), against the truth class_pts [N, S, hw, n_classes,
    3] and frac [N, S, hw, n_classes] (patches of patch_pixels pixels), scale [N]: `token_point_cm`
    (token_point_loss's part); and each object's centroid per view read from the pooled head, in cm, over the
    class-views that show >= LAYOUT_MIN_PIXELS pixels of it: `token_layout_cm_objects` with the shares the model's
    segmentation head gives (the model alone), `token_layout_cm_objects_true_share` with the true shares (the where
    without the which; with roles, "the objects" as one). `guess` [N, S, n, 3]: a centroid guess in place of the
    head's (the trivial row)."""
    share = None if seg_logits is None else torch.softmax(seg_logits.double(), dim=-1)
    if roles:
        class_pts, frac = role_groups(class_pts, -2), role_groups(frac, -1)
        share = None if share is None else role_groups(share, -1)
    truth = view_centroids(class_pts, frac)
    shown = frac.sum(2) * patch_pixels >= LAYOUT_MIN_PIXELS                 # [N, S, n]
    shown[..., :2] = False                                                   # objects only: not the scene, not the robot
    cm = lambda xyz: float(((xyz.double() - truth).norm(dim=-1) / scale.double()[:, None, None] * 100)[shown].mean()) \
        if shown.any() else math.nan
    if pred is None:
        out = {"token_point_cm": token_point_cm(-class_pts, frac, scale)}
        if guess is not None:
            out["token_layout_cm_objects"] = out["token_layout_cm_objects_true_share"] = cm(guess)
        return out
    return {"token_point_cm": token_point_cm(pred - class_pts, frac, scale),
            "token_layout_cm_objects": cm(view_centroids(pred, share)),
            "token_layout_cm_objects_true_share": cm(view_centroids(pred, frac))}


def total_loss(out: dict, target: Target, seg_weight: float, point_weight: float = 0.0,
               seg_object_weight: float = 1.0, layout_weight: float = 0.0,
               token_point_weight: float = 0.0) -> tuple[torch.Tensor, dict]:
    cam, parts = camera_loss(out["pose"], target.pose)
    dep, dparts = depth_loss(out["depth"], out["conf"], target.depth, target.valid)
    seg = seg_loss(out["seg"], target.seg, seg_object_weight)
    loss = CAMERA_WEIGHT * cam + dep + seg_weight * seg
    extra = {}
    if "points" in out:
        pts, extra = point_loss(out["points"].float(), out["point_conf"].float(), target.points, target.valid)
        loss = loss + point_weight * pts
        extra["point"] = float(pts.detach())
    if "layout" in out:
        lay, lparts = layout_loss(out["layout"], out["layout_logit"], target)
        loss = loss + layout_weight * lay
        extra.update(lparts, layout=float(lay.detach()))
    if "token_points" in out:
        tp, tparts = token_point_loss(out["token_points"], target, seg_object_weight)
        loss = loss + token_point_weight * tp
        extra.update(tparts, token_point=float(tp.detach()))
    return loss, {"loss": float(loss.detach()), "camera": float(cam.detach()), "depth": float(dep.detach()),
                  "seg": float(seg.detach()), **parts, **dparts, **extra}


# ---- metrics ----------------------------------------------------------------------------------------------
def depth_metrics(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> dict:
    """AbsRel and delta < 1.25 over the valid pixels (both in scene units, no per-frame alignment)."""
    p, g = pred[valid].double().clamp(min=1e-6), gt[valid].double()
    return {"depth_absrel": float(((p - g).abs() / g).mean()), "depth_delta1": float((torch.maximum(p / g, g / p) < 1.25).double().mean())}


def camera_metrics(pose: torch.Tensor, gt: torch.Tensor) -> dict:
    """Frames 1.. (frame 0 is the identity by construction): rotation error (deg, geodesic) and
    translation error (scene units, L2), means."""
    Rp, Rg = quat_xyzw_to_mat(pose[:, 1:, 3:7].double()), quat_xyzw_to_mat(gt[:, 1:, 3:7].double())
    cos = ((Rp.transpose(-1, -2) @ Rg).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    rot = torch.rad2deg(torch.arccos(cos.clamp(-1, 1)))
    trans = (pose[:, 1:, :3].double() - gt[:, 1:, :3].double()).norm(dim=-1)
    return {"rot_err_deg": float(rot.mean()), "trans_err": float(trans.mean())}


def seg_metrics(logits: torch.Tensor, frac: torch.Tensor) -> dict:
    """Patch accuracy against the majority class, over all patches and over patches whose majority is an
    object (class >= 2: not the scene, not the robot)."""
    pred, true = logits.argmax(-1), frac.argmax(-1)
    obj = true >= 2
    return {"seg_acc": float((pred == true).double().mean()),
            "seg_acc_objects": float((pred[obj] == true[obj]).double().mean()) if obj.any() else math.nan}


def layout_metrics(xyz: torch.Tensor, gt: torch.Tensor, present: torch.Tensor, scale: torch.Tensor) -> dict:
    """xyz [N, S, n, 3] (each view's estimate), gt [N, n, 3], present [N, n], scale [N]: the mean centroid error in
    cm over present class-views (`layout_cm`) and over the objects' (classes >= 2: not the robot,
    `layout_cm_objects`)."""
    err = (xyz.double() - gt[:, None].double()).norm(dim=-1) / scale[:, None, None].double() * 100   # [N, S, n]
    m = present[:, None, :].expand_as(err)
    obj = m.clone()
    obj[..., :2] = False
    return {"layout_cm": float(err[m].mean()) if m.any() else math.nan,
            "layout_cm_objects": float(err[obj].mean()) if obj.any() else math.nan}
