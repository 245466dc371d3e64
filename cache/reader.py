"""Fast random-timestep reads from the feature store, straight from the shard files.

The store stays a standard zarr v3 store (any zarr reader can open it); this reader only skips
zarr's per-chunk Python overhead (~6x below raw `pread` on this machine, see docs/cache.md, "Indexing and the direct shard reader"). For each demo
it reads the shard's index once (the `sharding_indexed` codec's (offset, nbytes) table at the end
of the shard file, little-endian uint64, with its crc32c checked), then serves each requested
timestep as one `os.preadv` of exactly that inner chunk, many in flight at once on a thread pool
(the system call releases the GIL). int8 chunks are zstd-compressed and decoded after the read.

Any array laid out as [demo, timestep, ...] with one shard per demo and one inner chunk per
timestep is read the same way: `ChunkReader(store, name)` (tokens, scales, images). `TokenReader`
pairs the tokens with the int8 scales, the form training and rollouts use.
"""
from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from .store import FeatureStore

_EMPTY = 2**64 - 1  # offset and nbytes of an absent inner chunk in a shard index


class ShardedArrayReader:
    """Reader for an array sharded as (1, T, rest...) with one inner chunk per (demo, timestep).

    A batch's chunks are located on the calling thread (index entries kept as Python lists: no numpy
    scalar work per chunk), then read by `workers` pool tasks of contiguous slices of the batch (one
    task per chunk cost more than a 96 KiB read from the page cache)."""

    def __init__(self, store: FeatureStore, name: str, pool: ThreadPoolExecutor, workers: int = 16):
        self.store = store
        self.array = store.root[name]
        cfg = self.array.metadata.to_dict()["codecs"][0]
        if cfg["name"] != "sharding_indexed" or cfg["configuration"].get("index_location", "end") != "end":
            raise ValueError(f"{store.path}/{name}: expected a sharded array with its index at the end")
        inner_shape = tuple(cfg["configuration"]["chunk_shape"])
        if inner_shape != (1, 1, *self.array.shape[2:]):
            raise ValueError(f"{store.path}/{name}: inner chunks {inner_shape}, expected one per timestep "
                             f"{(1, 1, *self.array.shape[2:])}")
        inner = [c["name"] for c in cfg["configuration"]["codecs"]]
        self.compressed = "zstd" in inner
        self.chunk_shape = tuple(self.array.shape[2:])
        self.dtype = np.dtype(self.array.dtype.to_native_dtype() if hasattr(self.array.dtype, "to_native_dtype")
                              else self.array.dtype)
        self.chunk_nbytes = int(np.prod(self.chunk_shape)) * self.dtype.itemsize
        self.T = self.array.shape[1]
        self.pool, self.workers = pool, max(1, workers)
        self._index: dict[int, tuple[int, list[int], list[int]]] = {}
        self._lock = threading.Lock()
        if self.compressed:
            from numcodecs import Zstd
            self._zstd = Zstd()

    def _demo_index(self, i: int) -> tuple[int, list[int], list[int]]:
        """(fd, offsets, nbytes) of demo i's shard: its index read once, crc32c checked."""
        hit = self._index.get(i)
        if hit is not None:
            return hit
        with self._lock:
            if i in self._index:
                return self._index[i]
            key = self.array.metadata.encode_chunk_key((i,) + (0,) * (self.array.ndim - 1))
            path = self.store.path / self.array.path / key
            fd = os.open(path, os.O_RDONLY)
            size = os.fstat(fd).st_size
            n = self.T * 16 + 4
            tail = os.pread(fd, n, size - n)
            table, crc = tail[:-4], tail[-4:]
            import google_crc32c
            if google_crc32c.value(table).to_bytes(4, "little") != crc:
                os.close(fd)
                raise ValueError(f"{path}: shard index checksum mismatch (corrupt file)")
            idx = np.frombuffer(table, dtype="<u8").reshape(self.T, 2)
            entry = (fd, idx[:, 0].tolist(), idx[:, 1].tolist())
            if (idx[: int(self.store.lengths[i]), 0] == _EMPTY).any():
                os.close(fd)
                raise ValueError(f"{path}: shard is missing timesteps of a demo marked done")
            self._index[i] = entry
            return entry

    def _locate(self, demos: list[int], ts: list[int]) -> list[tuple[int, int, int]]:
        """(fd, offset, nbytes) of each (demo, timestep) chunk; shard indexes not yet read are read in parallel."""
        missing = [d for d in set(demos) if d not in self._index]
        if missing:
            list(self.pool.map(self._demo_index, missing))
        where = []
        for d, t in zip(demos, ts):
            fd, offsets, nbytes = self._index[d]
            if offsets[t] == _EMPTY:
                raise ValueError(f"{self.store.path}/{self.array.path}: demo {d} timestep {t}: chunk absent")
            where.append((fd, offsets[t], nbytes[t]))
        return where

    def read_into(self, out: np.ndarray, demos: np.ndarray, ts: np.ndarray) -> np.ndarray:
        """Fill `out` [B, *chunk_shape] (C-contiguous) with the chunks of (demos[b], ts[b])."""
        B = len(demos)
        if B == 0:
            return out
        flat = out.reshape(B, -1).view(np.uint8)
        where = self._locate(np.asarray(demos).tolist(), np.asarray(ts).tolist())

        def read_slice(lo: int, hi: int) -> None:
            for b in range(lo, hi):
                fd, offset, nbytes = where[b]
                if self.compressed:
                    self._zstd.decode(os.pread(fd, nbytes, offset), out=flat[b])
                    continue
                got = os.preadv(fd, [memoryview(flat[b])], offset)
                if got != self.chunk_nbytes:
                    raise ValueError(f"{self.store.path}/{self.array.path}: demo {demos[b]} timestep {ts[b]}: "
                                     f"short read ({got} of {self.chunk_nbytes} bytes)")

        k = min(self.workers, B)
        bounds = [(j * B // k, (j + 1) * B // k) for j in range(k)]
        list(self.pool.map(lambda lh: read_slice(*lh), bounds))
        return out

    def close(self) -> None:
        for fd, _, _ in self._index.values():
            os.close(fd)
        self._index.clear()


def per_timestep_arrays(store: FeatureStore) -> list[str]:
    """Names of the store's arrays chunked one inner chunk per (demo, timestep)."""
    return [n for n in ("tokens", "scales", "images") if n in store.root]


class ChunkReader:
    """`read(demos, ts)` -> array `name`'s chunks [B, *chunk_shape] in its storage dtype, for any
    array chunked one inner chunk per (demo, timestep) in one shard per demo (`tokens`, `scales`,
    `images`: uint8 [B, V, S, S, 3]). Bytes are exactly zarr's (`store.root[name][d, t]`).

    Only demos whose done flag is set are served (the flags are read when the reader is built;
    every call checks its demos against them, and its timesteps against the demos' lengths).
    `pool`: share another reader's thread pool of `threads` workers (then `close` leaves it running).
    """

    def __init__(self, store: FeatureStore, name: str, threads: int = 16, pool: ThreadPoolExecutor | None = None):
        if name not in store.root:
            raise ValueError(f"{store.path}: no array {name!r}; per-timestep arrays in this store: "
                             f"{', '.join(per_timestep_arrays(store)) or 'none'}")
        self.store, self.name = store, name
        self.done = store.done_flags()
        self._own_pool = pool is None
        self.pool = pool or ThreadPoolExecutor(max_workers=threads, thread_name_prefix=f"{name}-read")
        self._shards = ShardedArrayReader(store, name, self.pool, workers=threads)
        self.chunk_shape: tuple[int, ...] = self._shards.chunk_shape
        self.dtype: np.dtype = self._shards.dtype

    def check(self, demos, ts) -> tuple[np.ndarray, np.ndarray]:
        """(demos, ts) as int64 arrays; ValueError for a demo not done, IndexError past a demo's end."""
        demos = np.asarray(demos, dtype=np.int64)
        ts = np.asarray(ts, dtype=np.int64)
        if not self.done[demos].all():
            bad = int(demos[~self.done[demos]][0])
            raise ValueError(f"{self.store.path}: demo {bad} is not complete; it cannot be served")
        if (ts < 0).any() or (ts >= self.store.lengths[demos]).any():
            raise IndexError("timestep outside its demo")
        return demos, ts

    def read(self, demos, ts, out: np.ndarray | None = None) -> np.ndarray:
        demos, ts = self.check(demos, ts)
        if out is None:
            out = np.empty((len(demos),) + self.chunk_shape, dtype=self.dtype)
        elif out.shape != (len(demos),) + self.chunk_shape or out.dtype != self.dtype or not out.flags.c_contiguous:
            raise ValueError(f"out {out.dtype} {out.shape}: expected C-contiguous {self.dtype} "
                             f"{(len(demos),) + self.chunk_shape}")
        return self._shards.read_into(out, demos, ts)

    def close(self) -> None:
        self._shards.close()
        if self._own_pool:
            self.pool.shutdown(wait=False)


class TokenReader:
    """`read(demos, ts)` -> tokens [B, V, L, P, C] in the store's storage dtype
    (float16; uint16 bf16 bits; int8) and, for int8, scales [B, V, L, C] float16 (else None).

    Only demos whose done flag is set are served (checked when the reader is built and per call).
    """

    def __init__(self, store: FeatureStore, threads: int = 16):
        if not store.has_tokens:
            raise ValueError(f"{store.path}: an image-only store (backbone none) has no tokens; "
                             f"read its frames with ChunkReader(store, 'images')")
        self.store = store
        self.tokens = ChunkReader(store, "tokens", threads)
        self.scales = ChunkReader(store, "scales", threads, pool=self.tokens.pool) if store.dtype == "int8" else None
        self.done, self.pool = self.tokens.done, self.tokens.pool

    def read(self, demos: np.ndarray, ts: np.ndarray, out: np.ndarray | None = None):
        out = self.tokens.read(demos, ts, out)
        return out, (None if self.scales is None else self.scales.read(demos, ts))

    def close(self) -> None:
        if self.scales is not None:
            self.scales.close()
        self.tokens.close()
