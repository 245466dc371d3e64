"""Frozen vision backbones. `load_backbone(source, layers)` -> VGGTBackbone (see loading.py)."""

from .loading import (
    HEAD_PREFIXES,
    LAYER_PRESETS,
    backbone_from_fingerprint,
    CheckpointMismatchError,
    file_sha256,
    load_backbone,
    parse_weights_id,
    random_state_dict,
    read_checkpoint,
    resolve_layers,
    resolve_vggt_1b,
    weights_tag,
)
from .oracle import CHANNELS as ORACLE_CHANNELS, OracleBackbone, oracle_tokens
from .vggt import CONFIGS, VGGT_1B, VGGT_TINY, VGGTBackbone, VGGTConfig, count_parameters, gflops_per_timestep

__all__ = [
    "CONFIGS", "HEAD_PREFIXES", "ORACLE_CHANNELS", "OracleBackbone", "oracle_tokens", "LAYER_PRESETS", "VGGT_1B", "VGGT_TINY", "CheckpointMismatchError",
    "VGGTBackbone", "VGGTConfig", "backbone_from_fingerprint", "parse_weights_id", "weights_tag", "count_parameters", "file_sha256", "gflops_per_timestep", "load_backbone",
    "random_state_dict", "read_checkpoint", "resolve_layers", "resolve_vggt_1b",
]
