"""The checkpoint schema: one file restores a policy for evaluation, analysis or more training.

A checkpoint is a dict saved with torch.save (atomically: temp name, then rename):

    format            CKPT_FORMAT (2); format-1 files (before `inputs` was recorded) are read too
    stage, step       1 = VQ-BeT's VQ-VAE stage (step 0), 2 = policy training at `step`
    model, optimizer  state dicts (optimizer None in stage 1)
    policy_config     PolicyConfig.to_dict(): rebuilds the network with policy.factory.build_policy
    inputs            what the policy observes besides language and proprio ("tokens", "state", ...):
                      evaluation computes exactly these live, and refuses what it cannot feed
    normalization     statistics of the training split (proprio, object state)
    train_config      the training settings; rng: torch (and CUDA) RNG states for an exact resume
    store, store_fingerprint, suite, tasks, lang_emb
                      the feature store it was trained on: backbone fingerprint, layers, image size,
                      storage precision, preprocessing; the tasks with their instruction embeddings
    backbone, layers, image_size, views, preprocess   copied out of the fingerprint for readers
    vqvae             VQ-BeT stage-1 summary (steps, reconstruction errors), else None
    code_version      git revision that wrote it

`peek_checkpoint` reads the same dict without torch (tensors come back as placeholders): what a
stage needs to decide that there is nothing to do (the step, the suite, the settings) in a
fraction of a second, before torch is imported.
"""
from __future__ import annotations

import pickle
import zipfile
from pathlib import Path

from common.files import atomic_path

CKPT_FORMAT = 2
READABLE_FORMATS = (1, 2)


def save_checkpoint(ckpt: dict, path: str | Path) -> Path:
    import torch
    with atomic_path(path) as tmp:
        torch.save({"format": CKPT_FORMAT, **ckpt}, tmp)
    return Path(path)


def load_checkpoint(path: str | Path) -> dict:
    """Read and validate a checkpoint (on the CPU); a format-1 file gets its `inputs` filled in."""
    import torch
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001 - a torn or foreign file
        raise ValueError(f"{path}: not a readable checkpoint ({type(e).__name__}: {e})") from None
    return _checked(ckpt, path)


def _checked(ckpt, path: Path) -> dict:
    if not isinstance(ckpt, dict) or ckpt.get("format") not in READABLE_FORMATS:
        raise ValueError(f"{path}: not a checkpoint of format {' or '.join(map(str, READABLE_FORMATS))}")
    if "inputs" not in ckpt:   # format 1: the state control observed "state", every other policy "tokens"
        ckpt["inputs"] = ["state"] if ckpt["policy_config"]["name"] == "state" else ["tokens"]
    return ckpt


class TensorPlaceholder:
    """What `peek_checkpoint` returns in place of a tensor, a storage, a dtype or any other torch object."""

    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state) -> None:
        pass

    def __repr__(self) -> str:
        return "<tensor, not read>"


class _Peeker(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if module == "torch" or module.startswith("torch."):
            return TensorPlaceholder
        return super().find_class(module, name)

    def persistent_load(self, pid):   # a tensor's storage: a separate zip member, never read
        return None


def peek_checkpoint(path: str | Path) -> dict:
    """The checkpoint dict without torch and without reading a tensor (each one is a TensorPlaceholder):
    its pickle alone, read from the zip file torch.save writes. Validated as load_checkpoint does."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        with zipfile.ZipFile(path) as z:
            name = next(n for n in z.namelist() if n == "data.pkl" or n.endswith("/data.pkl"))
            with z.open(name) as f:
                ckpt = _Peeker(f).load()
    except Exception as e:  # noqa: BLE001 - a torn or foreign file
        raise ValueError(f"{path}: not a readable checkpoint ({type(e).__name__}: {e})") from None
    return _checked(ckpt, path)


def build_from_checkpoint(ckpt: dict):
    """The policy network (an nn.Module) with the checkpoint's weights, in eval mode, on the CPU."""
    from .factory import build_policy
    from .trunk_policy import PolicyConfig
    model = build_policy(PolicyConfig.from_dict(ckpt["policy_config"]))
    model.load_state_dict(ckpt["model"])
    return model.eval()


def uses_random_backbone(ckpt: dict) -> bool:
    return "tokens" in ckpt["inputs"] and ckpt["backbone"]["weights"].startswith("random:")
