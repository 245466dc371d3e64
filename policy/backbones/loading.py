"""load_backbone: weights source -> frozen VGGTBackbone; layer presets; weight fingerprints.

Sources
- a checkpoint path: `.pt` state dict as published (`aggregator.*` keys plus head keys, which are
  ignored) or `.safetensors` with the same keys. The config is picked by the checkpoint's embed dim
  (1024 -> vggt-1b, 64 -> vggt-tiny) unless `config=` is given; aggregator keys load strictly.
- `vggt-1b`: `model.pt` of the hub repo facebook/VGGT-1B via huggingface_hub's cache
  (HF_HUB_OFFLINE honoured). Never falls back to random weights.
- `vggt-tiny`, `random:vggt-tiny`, `random:vggt-1b`: random weights (seeded) of that config.
- `oracle`: no weights, no pixels: the simulator's geometry as tokens (oracle.py; a DIAGNOSTIC).

Memory: the module is built on the meta device and the checkpoint tensors are assigned in place
(`load_state_dict(assign=True)`) from an mmap-ed `torch.load(weights_only=True)`: one copy at most.
"""

from __future__ import annotations

import logging
import os
import pickle
from collections import Counter
from pathlib import Path
from typing import Iterable, Sequence

import torch

from common.files import sha256_file

from ..weights_id import parse_weights_id, weights_tag  # noqa: F401 (re-exported by policy.backbones)

from ..device import select_device
from .oracle import check_oracle_fingerprint, is_oracle_source, load_oracle
from .vggt import CONFIGS, VGGT_1B, VGGTBackbone, VGGTConfig

log = logging.getLogger("policy.backbones")

HUB_REPO = "facebook/VGGT-1B"
HUB_FILENAME = "model.pt"
HEAD_PREFIXES = ("camera_head.", "depth_head.", "point_head.", "track_head.")
LAYER_PRESETS = ("even4", "last4", "last1", "all")


class CheckpointMismatchError(ValueError):
    """The checkpoint's aggregator keys do not match the config's layout."""

    def __init__(self, message: str, missing: list, unexpected: list, mismatched: list):
        super().__init__(message)
        self.missing, self.unexpected, self.mismatched = missing, unexpected, mismatched


# ---------------------------------------------------------------------------------------------
# Layer selection
# ---------------------------------------------------------------------------------------------
def resolve_layers(spec: str | int | Iterable[int] | None, cfg: VGGTConfig = VGGT_1B) -> tuple[int, ...]:
    """Layer indices (0-based trunk block pairs), in the order given.

    Presets: `even4` = cfg.even4 ([4, 11, 17, 23] for vggt-1b: the layers VGGT's own dense heads read;
    [0, 1, 2, 3] for the 4-deep vggt-tiny), `last4` = the last four (20..23), `last1` = the final layer
    (23; Evo-0 BAKU's input), `all` = 0..depth-1.
    Also "4,11,17,23", a single int, or a sequence of ints. None means even4.
    """
    depth = cfg.depth
    if spec is None:
        spec = "even4"
    if isinstance(spec, str):
        name = spec.strip().lower()
        if name == "even4":
            layers = list(cfg.even4)
        elif name == "last4":
            layers = list(range(max(0, depth - 4), depth))
        elif name == "last1":   # the final layer only: what Evo-0 BAKU fuses (policy/baku.py)
            layers = [depth - 1]
        elif name == "all":
            layers = list(range(depth))
        else:
            try:
                layers = [int(part) for part in name.split(",") if part.strip()]
            except ValueError:
                raise ValueError(f"layers {spec!r}: expected a preset ({', '.join(LAYER_PRESETS)}) "
                                 f"or comma-separated ints in 0..{depth - 1}") from None
    elif isinstance(spec, int):
        layers = [spec]
    else:
        layers = [int(i) for i in spec]
    if not layers:
        raise ValueError(f"layers {spec!r}: empty selection; valid layers are 0..{depth - 1}")
    bad = [i for i in layers if not 0 <= i < depth]
    if bad:
        raise ValueError(f"layers {bad} out of range: {cfg.name} has layers 0..{depth - 1} "
                         f"(presets: {', '.join(LAYER_PRESETS)})")
    if len(set(layers)) != len(layers):
        raise ValueError(f"layers {layers}: each layer may appear once")
    return tuple(layers)


# ---------------------------------------------------------------------------------------------
# Weights
# ---------------------------------------------------------------------------------------------
def random_state_dict(cfg: VGGTConfig, seed: int = 0) -> dict[str, torch.Tensor]:
    """Seeded random weights in the published key layout (`aggregator.*`), fp32 on the CPU.

    Weights, tokens and position embeddings ~ N(0, 0.02); biases 0; norm weights 1; mask token 0;
    LayerScale gammas = cfg.patch_embed_layerscale (DINOv2 blocks) / cfg.trunk_layerscale (trunk)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.device("meta"):
        layout = VGGTBackbone(cfg).state_dict()
    state = {}
    for key, meta in layout.items():
        t = torch.empty(meta.shape, dtype=torch.float32)
        leaf = key.rsplit(".", 2)
        if key.endswith(".bias") or key.endswith("mask_token"):
            t.zero_()
        elif key.endswith(".weight") and "norm" in leaf[-2]:
            t.fill_(1.0)
        elif key.endswith(".gamma"):
            t.fill_(cfg.patch_embed_layerscale if ".patch_embed." in key else cfg.trunk_layerscale)
        else:
            t.normal_(0.0, 0.02, generator=gen)
        state[key] = t
    return state


def read_checkpoint(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """State dict from `.safetensors` or a torch `.pt` (mmap-ed, weights_only=True)."""
    path = Path(path)
    if path.suffix == ".safetensors":
        try:
            from safetensors.torch import load_file
        except ImportError:
            raise ImportError(f"{path}: reading .safetensors needs the `safetensors` package") from None
        state = load_file(str(path), device="cpu")
    else:
        try:
            state = torch.load(path, map_location="cpu", mmap=True, weights_only=True)
        except RuntimeError as e:
            if "mmap" not in str(e):  # legacy (non-zip) files cannot be mmap-ed: plain load, still one copy
                raise
            state = torch.load(path, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as e:
            raise ValueError(f"{path}: not a plain tensor state dict (weights_only load failed: {e})") from None
    if isinstance(state, dict) and not any(isinstance(v, torch.Tensor) for v in state.values()):
        for wrapper in ("model", "state_dict"):  # training checkpoints that wrap the state dict
            if isinstance(state.get(wrapper), dict):
                state = state[wrapper]
                break
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{path}: expected a state dict of tensors (as facebook/VGGT-1B model.pt), "
                         f"got {type(state).__name__}")
    return state


def file_sha256(path: str | os.PathLike, use_cache: bool = True) -> str:
    """Hex sha256 of a checkpoint file (common.files.sha256_file: cached in a `<path>.sha256` sidecar)."""
    return sha256_file(path, use_cache)


def hub_cache_dir() -> Path:
    """The Hugging Face hub cache, read from the environment at call time (HF_HUB_CACHE, HF_HOME, XDG)."""
    if os.environ.get("HF_HUB_CACHE"):
        return Path(os.environ["HF_HUB_CACHE"]).expanduser()
    if os.environ.get("HF_HOME"):
        return Path(os.environ["HF_HOME"]).expanduser() / "hub"
    xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(xdg) / "huggingface" / "hub"


def resolve_vggt_1b() -> Path:
    """Path of facebook/VGGT-1B model.pt in the hub cache (downloaded there unless HF_HUB_OFFLINE is set)."""
    offline = os.environ.get("HF_HUB_OFFLINE", "").strip().upper() in {"1", "ON", "YES", "TRUE"}
    cache_dir = hub_cache_dir()
    hint = (f"download {HUB_FILENAME} from https://huggingface.co/{HUB_REPO} "
            f"(`hf download {HUB_REPO} {HUB_FILENAME}` on a machine with internet) "
            f"and pass its path: load_backbone('/path/to/{HUB_FILENAME}')")
    try:
        import huggingface_hub
    except ImportError:
        raise FileNotFoundError(f"vggt-1b: huggingface_hub is not installed; {hint}") from None
    if offline:
        found = huggingface_hub.try_to_load_from_cache(HUB_REPO, HUB_FILENAME, cache_dir=str(cache_dir))
        if isinstance(found, str) and os.path.isfile(found):
            return Path(found)
        raise FileNotFoundError(f"vggt-1b: {HUB_FILENAME} is not in the Hugging Face cache {cache_dir} "
                                f"and HF_HUB_OFFLINE is set; {hint}")
    try:
        return Path(huggingface_hub.hf_hub_download(HUB_REPO, HUB_FILENAME, cache_dir=str(cache_dir)))
    except Exception as e:  # network, auth, missing file: all end the same way for the user
        raise FileNotFoundError(f"vggt-1b: could not get {HUB_FILENAME} from the Hugging Face hub "
                                f"({type(e).__name__}); {hint}") from None


def guess_config(state: dict[str, torch.Tensor]) -> VGGTConfig:
    """The known config whose embed dim matches the checkpoint's camera token (default vggt-1b)."""
    token = state.get("aggregator.camera_token")
    if token is None:
        return VGGT_1B  # the strict check will report what is missing
    dim = token.shape[-1]
    for cfg in CONFIGS.values():
        if cfg.embed_dim == dim:
            return cfg
    known = ", ".join(f"{c.name} (dim {c.embed_dim})" for c in CONFIGS.values())
    raise ValueError(f"checkpoint embed dim {dim} matches no known config ({known}); pass config=VGGTConfig(...)")


def random_twin(source: str | os.PathLike) -> str:
    """'random:<config>' for a checkpoint file: the same architecture at random init (seed 0), the floor a
    pretrained backbone is measured against. A random source is its own twin."""
    name = str(source)
    if name == "vggt-tiny" or name.startswith("random:"):
        return "random:vggt-tiny" if name == "vggt-tiny" else name
    if is_oracle_source(name):
        raise ValueError("the oracle backbone has no weights, so no random-init twin")
    path = resolve_vggt_1b() if name == "vggt-1b" else Path(source).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint file at {path}: a random-init twin needs the pretrained file "
                                f"(e.g. artifacts/backbones/<name>/aggregator.safetensors)")
    return f"random:{guess_config(read_checkpoint(path)).name}"


def check_layout(state: dict[str, torch.Tensor], model: VGGTBackbone, origin: str) -> None:
    """Raise CheckpointMismatchError listing missing, unexpected and shape-mismatched keys."""
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    missing = sorted(expected.keys() - state.keys())
    unexpected = sorted(state.keys() - expected.keys())
    mismatched = [(k, tuple(state[k].shape), expected[k]) for k in sorted(expected.keys() & state.keys())
                  if tuple(state[k].shape) != expected[k]]
    if not (missing or unexpected or mismatched):
        return

    def listing(items, limit=6):
        shown = ", ".join(items[:limit])
        return shown + (f", ... ({len(items) - limit} more)" if len(items) > limit else "")

    parts = []
    if missing:
        parts.append(f"{len(missing)} missing: {listing(missing)}")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected: {listing(unexpected)}")
    if mismatched:
        parts.append(f"{len(mismatched)} shape-mismatched: "
                     + listing([f"{k} {list(got)} (expected {list(want)})" for k, got, want in mismatched]))
    hint = ""
    if not any(k.startswith("aggregator.") for k in state):
        hint = " (keys must carry the `aggregator.` prefix, as in facebook/VGGT-1B model.pt)"
    raise CheckpointMismatchError(
        f"{origin} does not match the {model.config.name} aggregator layout{hint}: " + "; ".join(parts),
        missing, unexpected, mismatched)


def split_heads(state: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], Counter]:
    """(aggregator + unknown keys, count of ignored head tensors per head)."""
    heads = Counter(k.split(".", 1)[0] for k in state if k.startswith(HEAD_PREFIXES))
    kept = {k: v for k, v in state.items() if not k.startswith(HEAD_PREFIXES)}
    return kept, heads


def build_from_state_dict(state: dict[str, torch.Tensor], cfg: VGGTConfig, layers: tuple[int, ...],
                          precision: str, weights_id: str, origin: str) -> VGGTBackbone:
    """Meta-device construction, strict layout check, tensors assigned in place (no second copy)."""
    with torch.device("meta"):
        model = VGGTBackbone(cfg, layers, precision=precision, weights_id=weights_id)
    check_layout(state, model, origin)
    # fp16 / bf16 checkpoints: cast to fp32 (only those tensors are copied); autocast handles bf16 compute.
    state = {k: v if v.dtype == torch.float32 else v.float() for k, v in state.items()}
    model.load_state_dict(state, strict=True, assign=True)
    return model.freeze()


# ---------------------------------------------------------------------------------------------
# Entry point
# ---------------------------------------------------------------------------------------------
def load_backbone(source: str | os.PathLike = "vggt-1b", layers: str | int | Sequence[int] | None = "even4", *,
                  device: str | torch.device | None = None, precision: str = "auto", seed: int = 0,
                  config: VGGTConfig | str | None = None) -> VGGTBackbone:
    """Frozen VGGT aggregator returning the tokens of `layers`.

    source:    checkpoint path (.pt / .safetensors), "vggt-1b" (hub cache), "vggt-tiny" or
               "random:<config>" (seeded random weights), or "oracle" (an OracleBackbone: simulator geometry).
    layers:    preset ("even4", "last4", "all"), "4,11,17,23", or ints; see resolve_layers.
    device:    default CUDA if available, else CPU.
    precision: "auto" (bf16 autocast on CUDA, fp32 on CPU), "fp32", or "bf16" (autocast on any device).
               Weights stay fp32 either way.
    config:    VGGTConfig or config name for a checkpoint path (default: guessed from its embed dim).

    model.weights_id is "sha256:<hex of the checkpoint file>" or "random:<config>:<seed>";
    model.fingerprint((H, W)) adds config, layers, image size and precision.
    """
    if device is None:
        device = select_device("auto")
    if isinstance(config, str):
        if config not in CONFIGS:
            raise ValueError(f"unknown config {config!r}; known: {', '.join(CONFIGS)}")
        config = CONFIGS[config]

    name = str(source)
    if is_oracle_source(name):
        return load_oracle(layers)
    if name == "vggt-tiny":
        name = "random:vggt-tiny"  # the tiny config only exists with random weights
    if name.startswith("random:"):
        random_name = name[len("random:"):]
        if random_name not in CONFIGS:
            raise ValueError(f"unknown config {random_name!r} in {name!r}; known: {', '.join(CONFIGS)}")
        cfg = CONFIGS[random_name]
        model = build_from_state_dict(random_state_dict(cfg, seed), cfg, resolve_layers(layers, cfg), precision,
                                      weights_id=f"random:{cfg.name}:{seed}", origin=f"random {cfg.name}")
        return model.to(device)

    if name == "vggt-1b":
        path = resolve_vggt_1b()
    else:
        path = Path(source).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"no checkpoint file at {path}; sources are a .pt/.safetensors path, "
                                    f"'vggt-1b', 'vggt-tiny' or 'random:<{'|'.join(CONFIGS)}>'")
    state = read_checkpoint(path)
    state, heads = split_heads(state)
    cfg = config or guess_config(state)
    model = build_from_state_dict(state, cfg, resolve_layers(layers, cfg), precision,
                                  weights_id=f"sha256:{file_sha256(path)}", origin=str(path))
    head_note = ", ".join(f"{h}: {n}" for h, n in sorted(heads.items())) or "none"
    log.info("loaded %d aggregator tensors (%s) from %s; ignored %d head tensors (%s)",
             len(state), cfg.name, path, sum(heads.values()), head_note)
    return model.to(device)


# ---------------------------------------------------------------------------------------------
# Rebuilding the backbone a feature store (or a policy trained on one) recorded
# ---------------------------------------------------------------------------------------------
def backbone_from_fingerprint(fp: dict, layers: Sequence[int] | None = None, *, source: str | os.PathLike | None = None,
                              device: str | torch.device | None = None, precision: str = "auto") -> VGGTBackbone:
    """The backbone a store's fingerprint `fp` (VGGTBackbone.fingerprint) describes, checked against it.

    Random weights are rebuilt from their seed. Real weights come from `source` (a checkpoint path;
    default: 'vggt-1b' from the hub cache) and must hash to the recorded id. Config, layers and output
    width must match too; a different precision is allowed and reported."""
    kind, config, seed = parse_weights_id(fp["weights"])
    layers = fp["layers"] if layers is None else layers
    if kind == "oracle":
        if source is not None and not is_oracle_source(source):
            raise ValueError(f"backbone {source}: these features were made by the oracle backbone (simulator geometry), "
                             f"which needs no weights; drop BACKBONE= (or pass BACKBONE=oracle)")
        return check_oracle_fingerprint(fp)
    if source is not None and is_oracle_source(source):
        raise ValueError(f"BACKBONE=oracle: these features were made by {fp['config']} ({fp['weights']}), not the oracle; "
                         f"pass the backbone they were made with, or rebuild them with `make features BACKBONE=oracle`")
    if kind == "random":
        model = load_backbone("random:" + config, layers, device=device, precision=precision, seed=seed)
    else:
        model = load_backbone(source or "vggt-1b", layers, device=device, precision=precision)
    mine = {"weights": model.weights_id, "config": model.config.name, "layers": list(model.layers),
            "out_dim": model.out_dim}
    for key, value in mine.items():
        if value != fp[key]:
            raise ValueError(f"backbone {source or fp['weights']}: {key} {value} differs from the recorded {fp[key]}; "
                             f"pass the backbone the features were made with")
    return model
