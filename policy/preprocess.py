"""The one image preprocessing shared by feature extraction and live evaluation.

Input: upright uint8 images `[..., H, W, 3]` as `sims` returns them (the OpenGL flip is already
undone in `common.conventions.upright`; nothing here flips). Output: float32 `[..., 3, S, S]` in [0, 1]
at the backbone's input size (126 = 9 x 14 for VGGT at LIBERO's 128 px), resized with OpenCV's
INTER_AREA (pixel-area averaging: the standard, alias-free choice for a small downscale). Views are
stacked agentview first, wrist second (VGGT's frame 0 is its reference frame).
"""
from __future__ import annotations

# torch and cv2 are imported where they are used: importing this module stays cheap (make features
# reads BACKBONE_IMAGE_SIZE before it knows whether there is any work to do).

import numpy as np

from common.conventions import VIEW_ORDER

BACKBONE_IMAGE_SIZE = 126
INTERPOLATION = "cv2.INTER_AREA"
PREPROCESS_ID = f"upright uint8 -> {INTERPOLATION} resize -> float32 /255, views {','.join(VIEW_ORDER)}"
# The frames of policies that train their own image encoder (BAKU): stored by `make features IMAGES=1`
# and computed live at evaluation by the same function, policy_frames.
POLICY_IMAGE_SIZE = 128
IMAGE_PREPROCESS_ID = f"upright uint8 -> {INTERPOLATION} resize (resize_frames), uint8 HWC, views {','.join(VIEW_ORDER)}"


def resize_frames(images: np.ndarray, size: int = BACKBONE_IMAGE_SIZE) -> np.ndarray:
    """uint8 `[N, H, W, 3]` -> uint8 `[N, size, size, 3]`."""
    import cv2
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise ValueError(f"expected uint8 images [N, H, W, 3], got {images.dtype} {images.shape}")
    if images.shape[1:3] == (size, size):
        return images
    return np.stack([cv2.resize(im, (size, size), interpolation=cv2.INTER_AREA) for im in images])


def prepare_views(agentview: np.ndarray, wrist: np.ndarray, size: int = BACKBONE_IMAGE_SIZE):
    """Upright uint8 agentview and wrist images `[T, H, W, 3]` (or one frame `[H, W, 3]`) ->
    float32 torch tensor `[T, 2, 3, size, size]` in [0, 1] (no T axis for a single frame)."""
    import torch
    single = np.asarray(agentview).ndim == 3
    a = resize_frames(np.asarray(agentview)[None] if single else agentview, size)
    w = resize_frames(np.asarray(wrist)[None] if single else wrist, size)
    if a.shape != w.shape:
        raise ValueError(f"agentview {a.shape} and wrist {w.shape} frames differ")
    x = torch.from_numpy(np.stack([a, w], axis=1)).permute(0, 1, 4, 2, 3).float().div_(255.0)
    return x[0] if single else x


def policy_frames(agentview: np.ndarray, wrist: np.ndarray, size: int = POLICY_IMAGE_SIZE) -> np.ndarray:
    """Upright uint8 [T, H, W, 3] per view -> uint8 [T, V, size, size, 3] in VIEW_ORDER (agentview
    first), each resized with resize_frames (INTER_AREA): what the store holds and the policy sees."""
    return np.stack([resize_frames(agentview, size), resize_frames(wrist, size)], axis=1)
