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


# A checkpoint written by `make pretrain-backbone` records the input size it was trained at under this key of its
# safetensors metadata; `make features` feeds the backbone that size unless --image-size says otherwise.
INPUT_SIZE_KEY = "image_size"


def checkpoint_input_size(source) -> int | None:
    """The input size (px) a `.safetensors` checkpoint file records, read from its header alone (no torch, no
    tensors); None for anything else (a `.pt` file, 'vggt-1b', 'random:<config>', 'oracle', a file without it)."""
    import json
    import struct
    from pathlib import Path
    path = Path(str(source)).expanduser()
    if path.suffix != ".safetensors" or not path.is_file():
        return None
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) < 8:
            raise ValueError(f"{path}: not a safetensors file (shorter than its 8-byte header length)")
        n = struct.unpack("<Q", head)[0]
        if n > 100 * 2**20:
            raise ValueError(f"{path}: not a safetensors file (header length {n} bytes)")
        try:
            meta = json.loads(f.read(n)).get("__metadata__") or {}
        except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
            raise ValueError(f"{path}: not a safetensors file (its header is not JSON)") from None
    value = meta.get(INPUT_SIZE_KEY)
    if value is None:
        return None
    if not str(value).isdigit() or int(value) % 14 or int(value) < 14:
        raise ValueError(f"{path}: metadata {INPUT_SIZE_KEY}={value!r} is not a positive multiple of 14")
    return int(value)
