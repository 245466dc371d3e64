"""Backbone weights ids, torch-free (the report stage reads them without importing torch):
'random:<config>:<seed>' for architecture-exact random weights, 'sha256:<hex>' for a checkpoint file,
'oracle:v<version>' for the oracle backbone (simulator geometry, no weights: policy/backbones/oracle.py)."""
from __future__ import annotations


def parse_weights_id(weights_id: str) -> tuple[str, str, int]:
    """'random:<config>:<seed>' -> ('random', config, seed); 'sha256:<hex>' -> ('sha256', hex, 0)."""
    kind, _, rest = weights_id.partition(":")
    if kind == "random":
        config, _, seed = rest.rpartition(":")
        if config and seed.isdigit():
            return kind, config, int(seed)
    elif kind == "sha256" and rest:
        return kind, rest, 0
    elif kind == "oracle" and rest.startswith("v"):
        return kind, rest, 0
    raise ValueError(f"unknown backbone weights id {weights_id!r}: expected 'random:<config>:<seed>', 'sha256:<hex>' "
                     f"or 'oracle:v<n>'")


def weights_tag(weights_id: str) -> str:
    """Short readable tag for names: 'random-s<seed>' or the first 12 hex digits of the checkpoint hash."""
    kind, value, seed = parse_weights_id(weights_id)
    return f"random-s{seed}" if kind == "random" else value if kind == "oracle" else value[:12]
