"""Training batches from the feature store: random timesteps sampled as BAKU samples them
(a task uniformly, then one of its demos, then a timestep), with the next K actions.

    batches = TimestepBatches(store_path, demos=train_ids, batch_size=64, chunk=10, seed=0)
    batch = batches.batch(step)        # deterministic in (seed, step): resuming reproduces it
    loader = DataLoader(batches, batch_size=None, num_workers=0)   # one whole batch per item

A batch (numpy; `to_torch` converts):
    tokens  [B, V, L, P, C]  storage dtype (float16 | uint16 bf16 bits | int8), `scales` for int8
    proprio [B, 8]  lang [B, 384]  task [B]  demo [B]  t [B]
    actions [B, K, 7]  (actions t .. t+K-1, zero past the episode end)  mask [B, K] (True = real)
    state   [B, S]  privileged object state, when the store has it (the POLICY=state control)
    images  [B, V, S, S, 3]  uint8 upright frames, views agentview first (only with `images=True`;
            for baselines that train their own image encoder; `to_torch` keeps them uint8)
With `tokens=False` the token shards are not read at all (the state control needs none; an
image-only store, built with backbone none, has none). Asking for an array the store lacks is an
error, never a silently missing key.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .reader import ChunkReader, TokenReader
from .store import IMAGES, FeatureStore


class TimestepBatches(torch.utils.data.IterableDataset):
    def __init__(self, store: str | Path | FeatureStore, demos: list[int] | np.ndarray | None = None,
                 batch_size: int = 64, chunk: int = 10, seed: int = 0, start_step: int = 0,
                 num_steps: int | None = None, threads: int = 16, tokens: bool = True, images: bool = False):
        super().__init__()
        self.store = store if isinstance(store, FeatureStore) else FeatureStore(store)
        if tokens and not self.store.has_tokens:
            raise ValueError(f"{self.store.path}: tokens=True, but this image-only store (backbone none) has no "
                             f"tokens; pass tokens=False")
        if images and not self.store.has_images:
            raise ValueError(f"{self.store.path}: images=True, but this store has no images; rebuild it with "
                             f"`make features IMAGES=1` or pass images=False")
        done = self.store.done_flags()
        ids = np.arange(len(done)) if demos is None else np.asarray(demos, dtype=np.int64)
        not_done = ids[~done[ids]]
        if len(not_done):
            raise ValueError(f"{self.store.path}: {len(not_done)} requested demo(s) are not complete "
                             f"(first: {int(not_done[0])}); finish `make features` first")
        if not len(ids):
            raise ValueError(f"{self.store.path}: no demos to sample from")
        self.ids = ids
        self.batch_size, self.chunk, self.seed = batch_size, chunk, seed
        self.start_step, self.num_steps = start_step, num_steps
        self.threads = threads
        self.with_tokens, self.with_images = tokens, images
        self._reader: TokenReader | None = None
        self._image_reader: ChunkReader | None = None
        s = self.store
        self.lengths = s.lengths
        # small per-step arrays live in memory: [D, T, 7] / [D, T, 8]
        self.actions = np.asarray(s.root["actions"][:], dtype=np.float32)
        self.proprio = np.asarray(s.root["proprio"][:], dtype=np.float32)
        self.lang = np.asarray(s.root["lang_emb"][:], dtype=np.float32)
        self.state = np.asarray(s.root["object_state"][:], dtype=np.float32) if s.state_dim else None
        tasks = s.task_index[ids]
        self.task_ids = np.unique(tasks)
        self.by_task = [ids[tasks == k] for k in self.task_ids]

    @property
    def reader(self) -> TokenReader:
        if self._reader is None:  # opened lazily: file descriptors and threads don't cross processes
            self._reader = TokenReader(self.store, threads=self.threads)
        return self._reader

    @property
    def image_reader(self) -> ChunkReader:
        if self._image_reader is None:  # lazily, as `reader`
            self._image_reader = ChunkReader(self.store, IMAGES, threads=self.threads)
        return self._image_reader

    def sample(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """(demo ids, timesteps) of batch `step`: task uniform, then demo uniform, then timestep uniform."""
        rng = np.random.default_rng([self.seed, step])
        k = rng.integers(len(self.task_ids), size=self.batch_size)
        demos = np.array([self.by_task[j][rng.integers(len(self.by_task[j]))] for j in k], dtype=np.int64)
        ts = (rng.random(self.batch_size) * self.lengths[demos]).astype(np.int64)
        return demos, ts

    def targets(self, demos: np.ndarray, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Next-K action chunks [B, K, 7], zero-padded past each episode's end, and their mask [B, K]."""
        idx = ts[:, None] + np.arange(self.chunk)[None, :]
        mask = idx < self.lengths[demos][:, None]
        acts = self.actions[demos[:, None], np.minimum(idx, self.actions.shape[1] - 1)]
        acts[~mask] = 0.0
        return acts, mask

    def batch(self, step: int) -> dict:
        demos, ts = self.sample(step)
        return self.batch_at(demos, ts)

    def batch_at(self, demos: np.ndarray, ts: np.ndarray) -> dict:
        actions, mask = self.targets(demos, ts)
        out = {"proprio": self.proprio[demos, ts], "lang": self.lang[self.store.task_index[demos]],
               "task": self.store.task_index[demos], "demo": demos, "t": ts, "actions": actions, "mask": mask}
        if self.state is not None:
            out["state"] = self.state[demos, ts]
        if self.with_tokens:
            out["tokens"], scales = self.reader.read(demos, ts)
            if scales is not None:
                out["scales"] = scales
        if self.with_images:
            out["images"] = self.image_reader.read(demos, ts)
        return out

    def __iter__(self):
        step = self.start_step
        while self.num_steps is None or step < self.start_step + self.num_steps:
            yield self.batch(step)
            step += 1


def to_torch(batch: dict, device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32) -> dict:
    """Move a batch to `device`, decoding tokens there: float16 / bf16 bits / int8 x scales -> `dtype`.
    Images stay uint8 [B, V, S, S, 3] (4x fewer bytes to move; the policy normalises on the device);
    other floating arrays become `dtype`, integer and bool arrays keep theirs."""
    out = {}
    for k, v in batch.items():
        if k in ("tokens", "scales"):
            continue
        t = torch.from_numpy(np.ascontiguousarray(v)).to(device, non_blocking=True)
        out[k] = t if k == IMAGES or not t.is_floating_point() else t.to(dtype)
    if "tokens" not in batch:
        return out
    tok = torch.from_numpy(batch["tokens"]).to(device, non_blocking=True)
    if batch["tokens"].dtype == np.uint16:  # bf16 bit patterns
        tok = tok.view(torch.bfloat16)
    if tok.dtype == torch.int8:
        scales = torch.from_numpy(batch["scales"]).to(device, non_blocking=True).to(dtype)
        tok = tok.to(dtype) * scales.unsqueeze(-2)
    out["tokens"] = tok.to(dtype)
    return out


class Prefetcher:
    """Produce `fn(step)` for steps start.. on a background thread, `depth` batches ahead.

    The shard reads release the GIL, so reading the next batch overlaps the current training step.
    """

    def __init__(self, fn, start: int, stop: int, depth: int = 2):
        import queue
        import threading
        self._q: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()

        def work():
            try:
                for step in range(start, stop):
                    if self._stop.is_set():
                        return
                    self._q.put((step, fn(step), None))
            except BaseException as e:  # noqa: BLE001 - re-raised in the consumer
                self._q.put((None, None, e))

        self._thread = threading.Thread(target=work, daemon=True, name="prefetch")
        self._thread.start()

    def get(self, step: int):
        got, value, err = self._q.get()
        if err is not None:
            raise err
        if got != step:
            raise RuntimeError(f"prefetcher out of order: wanted step {step}, got {got}")
        return value

    def close(self) -> None:
        self._stop.set()
        while not self._q.empty():
            self._q.get_nowait()
