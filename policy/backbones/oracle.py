"""`BACKBONE=oracle`: the simulator's own geometry as tokens, in the store's layout. A DIAGNOSTIC, never a baseline.

It needs no weights and sees no pixels: for each view it reads the depth buffer, the segmentation
render and the camera (sims/geometry.py: `Geometry`, from the same simulator state as the images) and
emits one token per 14 x 14 patch of the policy's view (LIBERO 126 px: 9 x 9 = 81 tokens; CALVIN
196 px: 14 x 14), one layer, no camera or register tokens (patch_start_idx 0), so the store, the
sampler, the projector (per-layer conv over tokens, pooling, MLP) and the live evaluation are the
ones the VGGT tokens go through. Channels of each token (`CHANNELS`, C = 37):

  0-2   world_x/y/z     the world point (decimetres, clipped to +-WORLD_CLIP_DM) under the patch's
                        centre pixel: its depth lifted through the intrinsics, then the camera pose;
  3     depth           that pixel's depth along the optical axis (metres, clipped at 8 m);
  4-5   u, v            the patch centre's image position, -1 (left / top) .. +1;
  6-10  frac_<role>     the fraction of the patch's pixels that belong to each role (sims/geometry.ROLES:
                        scene, robot, target, container, other), from the segmentation render;
  11-13 target_x/y/z    frac_target x the mean world point (dm) of the patch's target pixels;
  14-16 container_x/y/z the same for the container;
  17-20 view_target_x/y/z, view_target_area   (version 2) the target's centroid over the whole view (dm:
                        sum of frac x point / sum of frac) and its visible area (fraction of the view's
                        pixels), the same in every token of the view; 0 where the target is not visible;
  21-24 view_container_x/y/z, view_container_area   the same for the container.
  25-30 hand_target_x/y/z, hand_container_x/y/z   (version 3) each centroid's offset from the gripper's grasp
                        point (Geometry.hand: LIBERO's end-effector site, CALVIN's TCP), dm, in every token;
  31-36 fine_target_x/y/z, fine_container_x/y/z   tanh(that offset / FINE_SCALE_M): 1 cm resolution, the state
                        control's fine channels (policy/controls.py); 0 where the role is not visible.

Why these: world coordinates do not depend on the camera, so a policy on them has a perfect 3-D
prior (the **geometry ceiling**): what is left of its unseen-view drop is occlusion, the framing of
the moved camera and the wrist view. The roles say what a point belongs to (the target against the
distractors, as a semantic backbone would); the role-weighted points survive the projector's average
pooling as (visible target area) x (target centroid), so a pooled vector still says where the target
is, but only up to that area (the can covers ~0.6% of the agentview): nothing after the projector's
ReLU conv and average pool divides by it. Version 1 (channels 0-16) stopped there and its policy placed
the target to ~1 cm (docs/learn-check/wide_oracle_n50/notes.md); version 2 adds each view's centroids
and areas, broadcast to every token so that the average pool returns them unchanged (VGGT's camera
token plays that view-level role). Depth and (u, v) keep what the camera sees, as VGGT's tokens would.
Version 2's policy reached the can and then, in most failed episodes, held still beside it with the gripper
open: the grasp decision depends on the target's offset from the hand at millimetres, which v2 leaves to
the trunk (a world centroid minus the z-scored proprio, then a sharp threshold) and which the state control
is given as tanh(offset / 1 cm); version 3 gives the oracle the same relation, from the visible centroid
(docs/learn-check/wide_oracle2_n50/notes.md). The target's offset from the hand is what a geometric
backbone that sees the gripper and the object provides (both are in the view, in one 3-D frame).

It is privileged simulator information, like the state control: every report labels it so.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from policy.configs import FINE_SCALE_M   # the fine channels' scale, the state control's default
from sims.geometry import ROLE_CODE, ROLES, Geometry

ORACLE = "oracle"
VERSION = 3
WEIGHTS_ID = f"oracle:v{VERSION}"      # what a store or a checkpoint records as the backbone's weights
PATCH = 14
UNIT_M = 0.1                           # world coordinates in decimetres
WORLD_CLIP_DM = 20.0                   # +-2 m: far walls and the floor beyond the workspace saturate
WEIGHTED_ROLES = ("target", "container")
CHANNELS = ("world_x", "world_y", "world_z", "depth", "u", "v", *(f"frac_{r}" for r in ROLES),
            *(f"{r}_{a}" for r in WEIGHTED_ROLES for a in "xyz"),
            *(f"view_{r}_{a}" for r in WEIGHTED_ROLES for a in ("x", "y", "z", "area")),
            *(f"hand_{r}_{a}" for r in WEIGHTED_ROLES for a in "xyz"),
            *(f"fine_{r}_{a}" for r in WEIGHTED_ROLES for a in "xyz"))
LAYER_NAMES = ("even4", "last4", "last1", "all", "0")   # the oracle has one layer: every preset is layer 0


class OracleConfig:
    """What the backbone loaders and reports read of a config: a name, one layer, the channels."""
    name = ORACLE
    depth = 1
    even4 = (0,)
    patch_size = PATCH
    out_dim = len(CHANNELS)
    patch_start_idx = 0


def oracle_tokens(views: Sequence[Geometry]) -> np.ndarray:
    """The one function from geometry to tokens, for the store and the live evaluation alike:
    one Geometry per view (VIEW_ORDER) -> tokens [V, 1, P, C] float32 (CHANNELS)."""
    out = []
    for g in views:
        S = g.depth.shape[0]
        if g.depth.shape != (S, S) or S % PATCH:
            raise ValueError(f"oracle: geometry of {g.camera.name} is {g.depth.shape}; expected a square multiple "
                             f"of the patch size {PATCH} (LIBERO 126, CALVIN 196)")
        if g.hand is None:
            raise ValueError(f"oracle: geometry of {g.camera.name} has no hand position (Geometry.hand): the "
                             f"simulator must report its gripper's grasp point with the geometry")
        h = S // PATCH
        pts = np.clip(g.world_points() / UNIT_M, -WORLD_CLIP_DM, WORLD_CLIP_DM)          # [S, S, 3] dm
        c = PATCH // 2
        centre = pts[c::PATCH, c::PATCH]                                               # [h, h, 3]
        depth = g.depth[c::PATCH, c::PATCH].astype(np.float64)[..., None]
        grid = (np.arange(h) + 0.5) / h * 2 - 1
        uv = np.stack(np.meshgrid(grid, grid, indexing="xy"), axis=-1)                  # [h, h, 2]: u = column
        onehot = (g.roles[..., None] == np.arange(len(ROLES))).astype(np.float64)        # [S, S, R]
        frac = onehot.reshape(h, PATCH, h, PATCH, -1).mean(axis=(1, 3))                 # [h, h, R]
        weighted = [(pts * onehot[..., ROLE_CODE[r], None]).reshape(h, PATCH, h, PATCH, 3).mean(axis=(1, 3))
                    for r in WEIGHTED_ROLES]
        view, coarse, fine = [], [], []
        hand_dm = np.asarray(g.hand, dtype=np.float64) / UNIT_M
        for r in WEIGHTED_ROLES:                       # per view: the centroid (the division pooling cannot do)
            mask = onehot[..., ROLE_CODE[r]]
            area = mask.mean()
            centroid = (pts * mask[..., None]).sum(axis=(0, 1)) / mask.sum() if area > 0 else np.zeros(3)
            view.append(np.broadcast_to(np.append(centroid, area), (h, h, 4)))
            offset = centroid - hand_dm if area > 0 else np.zeros(3)                    # dm, from the hand
            coarse.append(np.broadcast_to(offset, (h, h, 3)))
            fine.append(np.broadcast_to(np.tanh(offset * UNIT_M / FINE_SCALE_M), (h, h, 3)))
        tok = np.concatenate([centre, depth, uv, frac, *weighted, *view, *coarse, *fine], axis=-1)   # [h, h, C]
        out.append(tok.reshape(1, h * h, len(CHANNELS)))
    return np.stack(out).astype(np.float32)


class OracleBackbone:
    """The oracle in the place of a VGGTBackbone: the fingerprint, sizes and precision the store,
    the trainer and the rollout read. It computes tokens from geometry (`tokens`), never from images."""

    is_oracle = True
    config = OracleConfig()
    weights_id = WEIGHTS_ID
    layers = (0,)
    out_dim = len(CHANNELS)
    patch_start_idx = 0
    patch_size = PATCH
    precision = "fp32"

    def num_tokens(self, height: int, width: int) -> int:
        return (height // PATCH) * (width // PATCH)

    def resolved_precision(self, device=None) -> str:
        return "fp32"

    def fingerprint(self, image_size: tuple[int, int] | int) -> dict:
        hw = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
        return {"backbone": ORACLE, "config": ORACLE, "weights": WEIGHTS_ID, "layers": [0],
                "image_size": [int(hw[0]), int(hw[1])], "precision": "fp32", "out_dim": self.out_dim,
                "patch_start_idx": 0, "channels": list(CHANNELS), "roles": list(ROLES)}

    def to(self, device):
        return self

    def tokens(self, views: Sequence[Geometry]) -> np.ndarray:
        return oracle_tokens(views)

    def __call__(self, images, *args, **kwargs):
        raise ValueError("the oracle backbone reads the simulator's geometry (depth, segmentation, cameras), not "
                         "images: it runs inside `make features BACKBONE=oracle` and `make eval`, on a simulator")


def is_oracle_source(source) -> bool:
    return str(source).strip().lower() == ORACLE


def load_oracle(layers=None) -> OracleBackbone:
    """The oracle for `layers` (any preset or "0": it has one layer)."""
    if layers is not None and str(layers).strip().lower() not in LAYER_NAMES and list(np.atleast_1d(layers)) != [0]:
        raise ValueError(f"layers {layers!r}: the oracle backbone has one layer (0); valid: {', '.join(LAYER_NAMES)}")
    return OracleBackbone()


def check_oracle_fingerprint(fp: dict) -> OracleBackbone:
    """The oracle a store or checkpoint recorded, checked against this code's version and channels."""
    model = OracleBackbone()
    mine = model.fingerprint(fp.get("image_size", [0, 0]))
    for key in ("weights", "channels", "out_dim"):
        if fp.get(key) != mine[key]:
            raise ValueError(f"oracle backbone: the recorded {key} {fp.get(key)} differs from this code's {mine[key]}; "
                             f"rebuild the store with `make features BACKBONE=oracle`")
    return model
