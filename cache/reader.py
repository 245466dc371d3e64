"""Fast random-timestep reads from the feature store, straight from the shard files.

The store stays a standard zarr v3 store (any zarr reader can open it); this reader only skips
zarr's per-chunk Python overhead (~6x below raw `pread` on this machine, see cache.md). For each demo
it reads the shard's index once (the `sharding_indexed` codec's (offset, nbytes) table at the end
of the shard file, little-endian uint64, with its crc32c checked), then serves each requested
timestep as one `os.preadv` of exactly that inner chunk, many in flight at once on a thread pool
(the system call releases the GIL). int8 chunks are zstd-compressed and decoded after the read.
"""
from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from .store import FeatureStore

_EMPTY = np.uint64(2**64 - 1)


class ShardedArrayReader:
    """Reader for an array sharded as (1, T, rest...) with one inner chunk per (demo, timestep)."""

    def __init__(self, store: FeatureStore, name: str, pool: ThreadPoolExecutor):
        self.store = store
        self.array = store.root[name]
        cfg = self.array.metadata.to_dict()["codecs"][0]
        if cfg["name"] != "sharding_indexed" or cfg["configuration"].get("index_location", "end") != "end":
            raise ValueError(f"{store.path}/{name}: expected a sharded array with its index at the end")
        inner = [c["name"] for c in cfg["configuration"]["codecs"]]
        self.compressed = "zstd" in inner
        self.chunk_shape = tuple(self.array.shape[2:])
        self.dtype = np.dtype(self.array.dtype.to_native_dtype() if hasattr(self.array.dtype, "to_native_dtype")
                              else self.array.dtype)
        self.chunk_nbytes = int(np.prod(self.chunk_shape)) * self.dtype.itemsize
        self.T = self.array.shape[1]
        self.pool = pool
        self._index: dict[int, tuple[int, np.ndarray, np.ndarray]] = {}
        self._lock = threading.Lock()
        if self.compressed:
            from numcodecs import Zstd
            self._zstd = Zstd()

    def _demo_index(self, i: int) -> tuple[int, np.ndarray, np.ndarray]:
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
            entry = (fd, idx[:, 0].astype(np.int64, copy=False), idx[:, 1])
            if (idx[: int(self.store.lengths[i]), 0] == _EMPTY).any():
                os.close(fd)
                raise ValueError(f"{path}: shard is missing timesteps of a demo marked done")
            self._index[i] = entry
            return entry

    def read_into(self, out: np.ndarray, demos: np.ndarray, ts: np.ndarray) -> np.ndarray:
        """Fill `out` [B, *chunk_shape] with the chunks of (demos[b], ts[b])."""
        flat = out.reshape(len(demos), -1).view(np.uint8)

        def one(b: int) -> None:
            fd, offsets, nbytes = self._demo_index(int(demos[b]))
            t = int(ts[b])
            if offsets[t] == -1:  # uint64 max: chunk absent
                raise ValueError(f"demo {demos[b]} timestep {t}: chunk absent")
            if self.compressed:
                raw = os.pread(fd, int(nbytes[t]), int(offsets[t]))
                self._zstd.decode(raw, out=flat[b])
            else:
                got = os.preadv(fd, [memoryview(flat[b])], int(offsets[t]))
                if got != self.chunk_nbytes:
                    raise ValueError(f"demo {demos[b]} timestep {t}: short read ({got} of {self.chunk_nbytes} bytes)")

        list(self.pool.map(one, range(len(demos))))
        return out

    def close(self) -> None:
        for fd, _, _ in self._index.values():
            os.close(fd)
        self._index.clear()


class TokenReader:
    """`read(demos, ts)` -> tokens [B, V, L, P, C] in the store's storage dtype
    (float16; uint16 bf16 bits; int8) and, for int8, scales [B, V, L, C] float16.

    Only demos whose done flag is set are served (checked when the reader is built and per call).
    """

    def __init__(self, store: FeatureStore, threads: int = 16):
        self.store = store
        self.done = store.done_flags()
        self.pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="token-read")
        self.tokens = ShardedArrayReader(store, "tokens", self.pool)
        self.scales = ShardedArrayReader(store, "scales", self.pool) if store.dtype == "int8" else None

    def read(self, demos: np.ndarray, ts: np.ndarray, out: np.ndarray | None = None):
        demos = np.asarray(demos, dtype=np.int64)
        ts = np.asarray(ts, dtype=np.int64)
        if not self.done[demos].all():
            bad = int(demos[~self.done[demos]][0])
            raise ValueError(f"{self.store.path}: demo {bad} is not complete; it cannot be served")
        if (ts < 0).any() or (ts >= self.store.lengths[demos]).any():
            raise IndexError("timestep outside its demo")
        if out is None:
            out = np.empty((len(demos),) + self.tokens.chunk_shape, dtype=self.tokens.dtype)
        self.tokens.read_into(out, demos, ts)
        if self.scales is None:
            return out, None
        scales = np.empty((len(demos),) + self.scales.chunk_shape, dtype=np.float16)
        self.scales.read_into(scales, demos, ts)
        return out, scales

    def close(self) -> None:
        self.tokens.close()
        if self.scales is not None:
            self.scales.close()
        self.pool.shutdown(wait=False)
