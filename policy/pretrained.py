"""A trained policy as a library object: `from_pretrained`, `reset`, `select_action`, `save_pretrained`.

    from policy import from_pretrained
    policy = from_pretrained("artifacts/runs/<run>")          # a run folder, a .pt checkpoint or a saved folder
    obs, info = env.reset(seed=100000)                        # sims/gym_env.py (or any env with these keys)
    policy.reset()
    action = policy.select_action(obs)                        # (7,) float32, chunking + temporal aggregation inside

Whatever the kind (geoaware, baku, evo0, state, blind; the oracle backbone too, given `geometry` in the
observation), it reads the observation as the gymnasium environment gives it: `agentview`, `wrist`
(upright uint8), `proprio`, `instruction`, and `state` for the state control. The instruction may be any
string: a trained task's own instruction uses that task's stored embedding, any other is embedded once
(policy/language.py) and cached. Each action comes from `policy.rollout.EpisodePolicy`, the object
`make eval` steps its episodes with, so the library and the command line share one rollout loop.

`save_pretrained(dir)` writes `model.safetensors` (the weights, normalisation buffers included),
`language.safetensors` (the trained tasks' instruction embeddings), `config.json` (what the policy is,
observes and was trained on: no code) and `normalization.json` (the statistics); `from_pretrained` reads
them without unpickling anything. The project's `.pt` checkpoints still load.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from .checkpoint import load_checkpoint
from .rollout import EpisodePolicy, RolloutPolicy

CONFIG = "config.json"
WEIGHTS = "model.safetensors"
LANGUAGE = "language.safetensors"
NORMALIZATION = "normalization.json"
FORMAT = "geoaware-policy-v1"
# checkpoint entries a rollout needs besides the weights and the language embeddings (all JSON)
CONFIG_KEYS = ("policy_config", "inputs", "tasks", "suite", "views", "step", "normalization", "backbone", "layers",
               "image_size", "store_fingerprint", "store")


class Policy:
    """A trained policy driven one observation at a time (see the module docstring)."""

    def __init__(self, ckpt: dict, device: str | torch.device = "cpu", backbone_source: str | None = None,
                 exec: str = "aggregate"):
        self.ckpt = ckpt
        self.device = torch.device(device)
        self.rollout = RolloutPolicy(ckpt, self.device, backbone_source)
        self.kind = ckpt["policy_config"]["name"]
        self.instructions = {t.get("instruction") or t["name"]: t["name"] for t in ckpt["tasks"]}
        self._embedded: dict[str, torch.Tensor] = {}
        self.episode = EpisodePolicy(self.rollout, exec)

    def __repr__(self) -> str:
        return (f"Policy({self.kind}, head {self.ckpt['policy_config']['head']}, inputs {self.rollout.inputs}, "
                f"{len(self.ckpt['tasks'])} task(s), step {self.ckpt.get('step')})")

    def reset(self) -> None:
        """Forget the episode (its chunks and aggregation history): call at every env.reset()."""
        self.episode.reset()

    def _language(self, instruction: str) -> tuple[str, torch.Tensor | None]:
        """(task name the rollout looks up, embedding override or None for a trained instruction)."""
        if instruction in self.instructions:
            return self.instructions[instruction], None
        if "state" in self.rollout.inputs and len(self.instructions) > 1:
            raise ValueError(f"the state control reads a trained task's object layout; instruction {instruction!r} "
                             f"is none of its tasks' ({'; '.join(self.instructions)})")
        if instruction not in self._embedded:
            from .language import embed_instructions
            self._embedded[instruction] = torch.from_numpy(embed_instructions([instruction]))
        return next(iter(self.instructions.values())), self._embedded[instruction]

    def select_action(self, observation: dict) -> np.ndarray:
        """The action (7,) float32 to execute for `observation` (a dict with the keys above)."""
        if not isinstance(observation, dict) or "instruction" not in observation or "proprio" not in observation:
            keys = sorted(observation) if isinstance(observation, dict) else type(observation).__name__
            raise ValueError(f"observation must be a dict with 'instruction', 'proprio' and the cameras "
                             f"('agentview', 'wrist'), as sims.gym_env gives it; got {keys}")
        task, lang = self._language(str(observation["instruction"]))
        return np.asarray(self.episode.act(observation, task, lang=lang), dtype=np.float32)

    def save_pretrained(self, directory: str | os.PathLike) -> Path:
        return save_pretrained(self.ckpt, directory)


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.generic,)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, torch.Tensor):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    return x


def save_pretrained(ckpt: dict, directory: str | os.PathLike) -> Path:
    """Write `ckpt` (a loaded checkpoint) as model.safetensors + language.safetensors + config.json +
    normalization.json into `directory`, under a temp name, renamed when complete."""
    from safetensors.torch import save_file

    from common.files import atomic_path
    directory = Path(directory)
    with atomic_path(directory) as tmp:
        tmp.mkdir(parents=True)
        save_file({k: v.detach().cpu().contiguous() for k, v in ckpt["model"].items()}, str(tmp / WEIGHTS))
        save_file({"lang_emb": torch.as_tensor(np.asarray(ckpt["lang_emb"]), dtype=torch.float32).contiguous()},
                  str(tmp / LANGUAGE))
        config = {"format": FORMAT, **{k: _jsonable(ckpt.get(k)) for k in CONFIG_KEYS}}
        (tmp / CONFIG).write_text(json.dumps(config, indent=1))
        (tmp / NORMALIZATION).write_text(json.dumps(_jsonable(ckpt.get("normalization")), indent=1))
    return directory


def read_pretrained(directory: Path) -> dict:
    """The checkpoint dict a saved folder describes (no pickle)."""
    from safetensors.torch import load_file
    config = json.loads((directory / CONFIG).read_text())
    if config.get("format") != FORMAT:
        raise ValueError(f"{directory / CONFIG}: format {config.get('format')!r}, expected {FORMAT!r} "
                         f"(written by save_pretrained)")
    missing = [n for n in (WEIGHTS, LANGUAGE) if not (directory / n).is_file()]
    if missing:
        raise FileNotFoundError(f"{directory}: {', '.join(missing)} missing (save_pretrained writes {WEIGHTS}, {LANGUAGE}, "
                                f"{CONFIG}, {NORMALIZATION})")
    ckpt = {k: config.get(k) for k in CONFIG_KEYS}
    ckpt["model"] = load_file(str(directory / WEIGHTS))
    ckpt["lang_emb"] = load_file(str(directory / LANGUAGE))["lang_emb"]
    return ckpt


def from_pretrained(path: str | os.PathLike, device: str | torch.device = "cpu", backbone: str | None = None,
                    exec: str = "aggregate") -> Policy:
    """The trained policy at `path`: a folder written by save_pretrained (config.json), a run folder
    (its last.pt), or a `.pt` checkpoint. `backbone`: the real VGGT weights' path for a policy on them."""
    path = Path(path)
    if path.is_dir() and (path / WEIGHTS).is_file():
        ckpt = read_pretrained(path)
    elif path.is_dir() and (path / "last.pt").is_file():      # a training run (its config.json is the trainer's)
        ckpt = load_checkpoint(path / "last.pt")
    elif path.is_dir() and (path / CONFIG).is_file():
        ckpt = read_pretrained(path)                            # says what is missing
    elif path.is_file():
        ckpt = load_checkpoint(path)
    elif path.is_dir():
        raise FileNotFoundError(f"{path}: neither {CONFIG} with {WEIGHTS} (save_pretrained) nor last.pt (a training run) "
                                f"is there")
    else:
        raise FileNotFoundError(f"{path} does not exist; pass a folder written by save_pretrained, a run folder or a .pt")
    return Policy(ckpt, device, backbone, exec)
