"""The policy at rollout time: a checkpoint turned into actions, one batched call for many environments.

    policy = RolloutPolicy(load_checkpoint(path), device)
    chunks = policy.act(observations, task_names)        # [N, K, 7]
    actor = EpisodeActor(policy.chunk, "aggregate")      # per episode: which action to execute now
    action = actor.action(t, chunks[i]) ...

The live path sees what training saw: the same preprocessing function (policy/preprocess.py), the
backbone recorded in the checkpoint (rebuilt and checked by policy.backbones.backbone_from_fingerprint)
and the store's storage precision applied to the live tokens (cache.store.storage_roundtrip). What is
computed live follows the checkpoint's `inputs`: "tokens" runs the backbone on the rendered views (the
oracle backbone: on the geometry the environment renders, obs["geometry"], through the same
oracle_tokens function as `make features BACKBONE=oracle`), "state" reads the privileged object state
(the diagnostic control, no rendering needed).
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from cache.store import storage_roundtrip
from sims.libero.privileged import object_state

from .checkpoint import build_from_checkpoint
from .preprocess import policy_frames, prepare_views

LIVE_INPUTS = ("tokens", "images", "state")   # inputs this module can compute during a rollout
ABLATIONS = ("zero", "shuffle")      # evaluation-time ablations of one camera's input (see Ablation)


def ablation_names(views) -> list[str]:
    """Every valid ABLATE value for these views: 'zero:agentview', ..., 'shuffle:wrist'."""
    return [f"{m}:{v}" for m in ABLATIONS for v in views]


class Ablation:
    """`zero:<view>`: the view's tokens (and frames) replaced by zeros; `shuffle:<view>`: by what the
    store holds for the same step of another episode of the same task (a training demo picked by the
    episode's seed), so the policy sees a real but wrong observation. Everything else is left as it is."""

    def __init__(self, spec: str, views: tuple[str, ...], store_path: str | None):
        mode, _, view = spec.partition(":")
        valid = ablation_names(views)
        if mode not in ABLATIONS or view not in views:
            raise ValueError(f"unknown ablation {spec!r}; valid: {', '.join(valid)} (or none)")
        self.spec, self.mode, self.view = spec, mode, views.index(view)
        self.store = self.reader = self.frames = None
        if mode == "shuffle":
            from cache.reader import ChunkReader, TokenReader
            from cache.store import FeatureStore
            if not store_path or not (Path(store_path) / "zarr.json").is_file():
                raise FileNotFoundError(f"ablation {spec}: the policy's feature store {store_path} is needed for "
                                        f"other episodes' tokens and is not there")
            self.store = FeatureStore(store_path)
            self.reader = TokenReader(self.store, threads=4) if self.store.has_tokens else None
            self.frames = ChunkReader(self.store, "images", threads=4) if self.store.has_images else None

    def other_steps(self, task_index: list[int], steps: list[int], episodes: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """(demo, timestep) of the stand-in for each observation: a demo of its task, chosen by its episode."""
        demos, ts = [], []
        for k, t, e in zip(task_index, steps, episodes):
            pool = np.flatnonzero(self.store.task_index == k)
            d = int(pool[np.random.default_rng([e, 17]).integers(len(pool))])
            demos.append(d)
            ts.append(min(t, int(self.store.lengths[d]) - 1))
        return np.asarray(demos), np.asarray(ts)

    def apply(self, obs: dict, task_index: list[int], steps: list[int], episodes: list[int]) -> dict:
        """The observation inputs with the ablated view replaced ("tokens" and / or "images")."""
        obs = {k: v.clone() for k, v in obs.items()}
        if self.mode == "zero":
            for v in obs.values():
                v[:, self.view] = 0
            return obs
        from cache.dataset import to_torch
        demos, ts = self.other_steps(task_index, steps, episodes)
        if "tokens" in obs:
            raw, scales = self.reader.read(demos, ts)
            other = to_torch({"tokens": raw, **({"scales": scales} if scales is not None else {})})["tokens"]
            obs["tokens"][:, self.view] = other[:, self.view]
        if "images" in obs:
            frames = torch.from_numpy(self.frames.read(demos, ts))
            obs["images"][:, self.view] = frames[:, self.view]
        return obs


class TemporalAggregator:
    """BAKU's temporal ensembling: the action for step t is the weighted mean of every stored chunk's
    prediction for t, weights exp(-decay * i) with i = 0 the oldest prediction."""

    def __init__(self, chunk: int, decay: float = 0.01):
        self.chunk, self.decay = chunk, decay
        self.history: list[tuple[int, np.ndarray]] = []  # (step the chunk was predicted at, [K, 7])

    def reset(self) -> None:
        self.history.clear()

    def __call__(self, t: int, chunk: np.ndarray) -> np.ndarray:
        self.history.append((t, np.asarray(chunk, dtype=np.float64)))
        self.history = [(s, c) for s, c in self.history if t - s < self.chunk]
        preds = np.stack([c[t - s] for s, c in self.history])       # oldest first
        w = np.exp(-self.decay * np.arange(len(preds)))
        return (w[:, None] * preds).sum(0) / w.sum()


class EpisodeActor:
    """Per-episode action selection: `aggregate` (query every step, execute the temporal aggregate),
    `chunk` (query once per chunk, execute it open loop) or `first` (query every step, execute the
    newest chunk's first action: closed loop, no lag; the aggregate of a 10-step chunk with BAKU's
    decay 0.01 is a near-even mean of predictions made up to 9 steps ago). Actions are clipped to [-1, 1]."""

    MODES = ("aggregate", "chunk", "first")

    def __init__(self, chunk: int, mode: str = "aggregate"):
        if mode not in self.MODES:
            raise ValueError(f"exec must be one of {', '.join(self.MODES)}, got {mode!r}")
        self.mode = mode
        self.aggregator = TemporalAggregator(chunk)
        self.plan: list[np.ndarray] = []

    def needs_query(self) -> bool:
        """False while an open-loop chunk still has actions to execute."""
        return not self.plan

    def planned(self) -> np.ndarray:
        return np.clip(self.plan.pop(0), -1.0, 1.0)

    def action(self, t: int, chunk: np.ndarray) -> np.ndarray:
        if self.mode == "chunk":
            self.plan = list(chunk[1:])
            return np.clip(chunk[0], -1.0, 1.0)
        if self.mode == "first":
            return np.clip(chunk[0], -1.0, 1.0)
        return np.clip(self.aggregator(t, chunk), -1.0, 1.0)


class RolloutPolicy:
    """Checkpoint + whatever its inputs need live (the backbone for tokens): observations -> chunks."""

    def __init__(self, ckpt: dict, device: torch.device, backbone_source: str | None = None,
                 ablate: str | None = None):
        self.inputs = list(ckpt["inputs"])
        unknown = [k for k in self.inputs if k not in LIVE_INPUTS]
        if unknown:
            raise ValueError(f"the checkpoint's policy observes {', '.join(unknown)}, which a rollout cannot "
                             f"compute yet (live inputs: {', '.join(LIVE_INPUTS)})")
        self.model = build_from_checkpoint(ckpt).to(device)
        self.device = device
        self.lang = {t["name"]: torch.as_tensor(ckpt["lang_emb"][i]) for i, t in enumerate(ckpt["tasks"])}
        self.chunk = self.model.cfg.chunk
        self.timings = {"backbone": 0.0, "policy": 0.0}
        self.needs_images = bool({"tokens", "images"} & set(self.inputs))   # False: it sees no image (views cannot matter)
        if "state" in self.inputs:   # the diagnostic control observes object poses read from the simulator state
            print("NOTE: POLICY=state - a DIAGNOSTIC control on privileged object poses, not a vision policy")
            self.state_index = {t["name"]: t["object_state_index"] for t in ckpt["tasks"]}
        if "tokens" in self.inputs:
            self._load_backbone(ckpt, backbone_source)
        if "images" in self.inputs:
            self.frame_size = self.model.baku.image_size
        self.task_index = {t["name"]: i for i, t in enumerate(ckpt["tasks"])}
        self.ablation = None
        if ablate:
            if not self.needs_images:
                raise ValueError(f"ablation {ablate!r}: the policy observes {self.inputs or 'no image'}, so a "
                                 f"camera cannot be ablated")
            self.ablation = Ablation(ablate, tuple(ckpt["views"]), ckpt.get("store"))

    def _load_backbone(self, ckpt: dict, source: str | None) -> None:
        from .backbones import backbone_from_fingerprint
        fp = ckpt["backbone"]
        if fp["weights"].startswith("random:"):
            print(f"NOTE: backbone {fp['weights']}: RANDOM WEIGHTS - a smoke run, not a result")
        self.backbone = backbone_from_fingerprint(fp, ckpt["layers"], source=source, device=self.device)
        if self.backbone.resolved_precision() != fp.get("precision", "fp32"):
            print(f"note: backbone precision {self.backbone.resolved_precision()} here, {fp['precision']} "
                  f"when the features were cached")
        self.image_size = ckpt["image_size"]
        self.dtype = ckpt["store_fingerprint"]["dtype"]
        if self.oracle:
            print("NOTE: backbone oracle: privileged simulator geometry (a DIAGNOSTIC ceiling, never a baseline)")

    @property
    def oracle(self) -> bool:
        """True when the tokens come from the oracle backbone (simulator geometry, no pixels)."""
        return getattr(getattr(self, "backbone", None), "is_oracle", False)

    def env_options(self, video: bool = False) -> tuple:
        """Build options (sims.pool.EnvSpec.options) the environments need for this policy's inputs: the
        oracle's geometry at its size, and no RGB unless a video is recorded or another input reads it."""
        if not self.oracle:
            return ()
        return (("geometry", int(self.image_size)), ("rgb", bool(video or "images" in self.inputs)))

    def oracle_tokens(self, obs: list[dict]) -> torch.Tensor:
        """Oracle tokens [N, V, 1, P, C] of N observations' geometry, as the store would serve them."""
        from .backbones.oracle import oracle_tokens
        if any("geometry" not in o for o in obs):
            raise ValueError("the policy reads oracle tokens, but the observation has no `geometry`: build the "
                             "environment with geometry=<size> (make eval does; sims/geometry.py)")
        t = np.stack([oracle_tokens(o["geometry"]) for o in obs])
        return torch.from_numpy(storage_roundtrip(t, self.dtype))

    @torch.inference_mode()
    def tokens(self, agentview: np.ndarray, wrist: np.ndarray) -> torch.Tensor:
        """[N, H, W, 3] x 2 upright uint8 -> tokens [N, V, L, P, C] as the store would serve them."""
        x = prepare_views(agentview, wrist, self.image_size).to(self.device)
        t = self.backbone(x).float().cpu().numpy()
        return torch.from_numpy(storage_roundtrip(t, self.dtype))

    def observe(self, obs: list[dict], task_names: list[str], steps: list[int] | None = None,
                episodes: list[int] | None = None) -> dict:
        """The policy's observation inputs for N simulator observations, on the CPU (ablated if asked:
        `steps` and `episodes` say which step of which episode each observation is)."""
        out = {}
        if "tokens" in self.inputs and self.oracle:
            out["tokens"] = self.oracle_tokens(obs)
        elif "tokens" in self.inputs:
            out["tokens"] = self.tokens(np.stack([o["agentview"] for o in obs]), np.stack([o["wrist"] for o in obs]))
        if "images" in self.inputs:   # the frames as the store holds them: uint8 [N, V, S, S, 3]
            out["images"] = torch.from_numpy(policy_frames(np.stack([o["agentview"] for o in obs]),
                                                           np.stack([o["wrist"] for o in obs]), self.frame_size))
        if self.ablation is not None:
            n = len(obs)
            out = self.ablation.apply(out, [self.task_index[t] for t in task_names], steps or [0] * n,
                                      episodes or [0] * n)
        if "state" in self.inputs:
            width = self.model.cfg.state_dim
            out["state"] = torch.from_numpy(np.stack([object_state(o["state"], self.state_index[n], width)
                                                      for o, n in zip(obs, task_names)]))
        return out

    @torch.inference_mode()
    def view_embeddings(self, obs: list[dict], task_names: list[str]) -> np.ndarray:
        """The per-view vectors the trunk receives, [N, V, D] float32 (GeoAware: the projector's output;
        BAKU and Evo-0 BAKU: the encoder's output), for N simulator observations of the named tasks."""
        if not self.needs_images:
            raise ValueError(f"the policy observes {self.inputs or 'no image'}: it has no visual embedding")
        batch = {k: v.to(self.device) for k, v in self.observe(obs, task_names).items()}
        lang = torch.stack([self.lang[n] for n in task_names]).to(self.device)
        proprio = torch.from_numpy(np.stack([o["proprio"] for o in obs])).float().to(self.device)
        views = self.model.observation({k: batch[k] for k in self.model.obs_keys}, lang, proprio)
        return views.float().cpu().numpy()

    @torch.inference_mode()
    def act(self, obs: list[dict], task_names: list[str], steps: list[int] | None = None,
            episodes: list[int] | None = None, lang: torch.Tensor | None = None) -> np.ndarray:
        """Chunks [N, K, 7] for N observations of the named tasks (`lang` [N, 384]: instruction embeddings
        in place of the tasks' own)."""
        t0 = time.perf_counter()
        batch = {k: v.to(self.device) for k, v in self.observe(obs, task_names, steps, episodes).items()}
        t1 = time.perf_counter()
        batch["lang"] = (torch.stack([self.lang[n] for n in task_names]) if lang is None else lang).to(self.device)
        batch["proprio"] = torch.from_numpy(np.stack([o["proprio"] for o in obs])).float().to(self.device)
        chunks = self.model.predict(batch).float().cpu().numpy()
        self.timings["backbone"] += t1 - t0
        self.timings["policy"] += time.perf_counter() - t1
        return chunks


class EpisodePolicy:
    """One episode's action selection on a RolloutPolicy, the one used by `make eval` and by the library's
    `select_action` (policy/pretrained.py): query the policy (or follow an open-loop chunk), then the
    EpisodeActor's choice (temporal aggregate, chunk or first), clipped to [-1, 1]."""

    def __init__(self, rollout: RolloutPolicy, mode: str = "aggregate"):
        self.rollout, self.mode = rollout, mode
        self.reset()

    def reset(self) -> None:
        self.actor = EpisodeActor(self.rollout.chunk, self.mode)
        self.t = 0
        self.queries = 0

    def act(self, obs: dict, task: str, episode: int = 0, lang: torch.Tensor | None = None) -> np.ndarray:
        """The action (7,) to execute now for `obs` of `task` (episode index: for ablations)."""
        if not self.actor.needs_query():              # EXEC=chunk: keep executing the open-loop chunk
            action = self.actor.planned()
        else:
            chunk, = self.rollout.act([obs], [task], [self.t], [episode], lang=lang)
            action = self.actor.action(self.t, chunk)
            self.queries += 1
        self.t += 1
        # float32, the action space's type: the temporal aggregate is float64, and `make eval` stepping its
        # workers with it while select_action returns it rounded gave two trajectories (~1e-9 of state)
        return np.asarray(action, dtype=np.float32)


class BackboneEmbedder:
    """The raw backbone as a reference encoder: each stored layer's tokens mean-pooled over patches."""

    def __init__(self, backbone, image_size: int, device: torch.device):
        self.backbone, self.image_size, self.device = backbone, image_size, device
        self.layers = tuple(backbone.layers)

    @classmethod
    def from_source(cls, source: str, layers: str | None, image_size: int, device: torch.device) -> "BackboneEmbedder":
        from .backbones import load_backbone
        return cls(load_backbone(source, layers or "even4", device=device), image_size, device)

    @property
    def weights_id(self) -> str:
        return self.backbone.weights_id

    @torch.inference_mode()
    def __call__(self, agentview: np.ndarray, wrist: np.ndarray) -> np.ndarray:
        """[N, H, W, 3] x 2 upright uint8 -> [N, V, L, C] float32 (mean over each frame's tokens)."""
        x = prepare_views(agentview, wrist, self.image_size).to(self.device)
        return self.backbone(x).float().mean(dim=3).cpu().numpy()
