"""The feature store: frozen-backbone tokens of every demo frame, in one zarr v3 group per
(suite, backbone fingerprint, layers, image size, dtype).

Layout (D demos, T = longest demo, V views, L layers, P tokens per view, C channels)::

    tokens     [D, T, V, L, P, C]  fp16 | bf16 (stored as uint16 bits) | int8
               one shard per demo, one inner chunk per timestep; raw bytes (fp16/bf16) or zstd (int8)
    scales     [D, T, V, L, C]     float16, int8 only: per-channel absmax / 127 per (timestep, view, layer)
    actions    [D, T, 7]  float32  proprio [D, T, 8] float32   (one chunk per demo)
    object_state [D, T, S] float32 privileged object poses (sims/privileged.py), zero-padded to the
               widest task; only for the diagnostic POLICY=state control (absent when S = 0)
    lengths    [D] int32   task_index [D] int32   done [D] bool   (one chunk per demo)
    lang_emb   [n_tasks, 384] float32   (all-MiniLM-L6-v2 of each task's instruction)
    attrs: fingerprint (what the store was built from), demos (file, key per row), tasks (name,
           instruction), layout facts

Rules that keep it correct (see ../shared/docs/cache.md for the measurements behind them):
* A demo is written by exactly one process, in whole-demo calls (a shard is never shared, never
  written a timestep at a time), and its `done` flag is set last. A killed writer leaves the demo
  not done; readers never serve it and a rerun rewrites it.
* Everything global (metadata, lengths, tasks, language) is written once, at creation, into a temp
  folder that is renamed into place: concurrent writers either create the store or find it complete.
* A store whose fingerprint differs from the request is never reused: the error names the field.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import ZstdCodec

SCHEMA = 1
DTYPES = ("fp16", "bf16", "int8")
_STORAGE = {"fp16": "float16", "bf16": "uint16", "int8": "int8"}
FP16_MAX = 65504.0
# Fingerprint keys that must match for a store to be reused (code version and time are recorded only).
MATCH_KEYS = ("schema", "suite", "backbone", "layers", "image_size", "source_image_size", "views", "dtype",
              "preprocess", "sources", "channels", "tokens_per_view")


class StoreMismatchError(ValueError):
    pass


def code_version() -> str:
    root = Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return (rev + ("-dirty" if dirty else "")) if rev else "unknown"
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"


@dataclass(frozen=True)
class DemoRef:
    task_index: int
    file: str    # demo file name (inside the source folder)
    key: str     # demo_<i>
    length: int


def bf16_bits(x: np.ndarray) -> np.ndarray:
    """float32 -> bfloat16 bit patterns (uint16), round to nearest even."""
    u = np.ascontiguousarray(x, dtype=np.float32).view(np.uint32)
    rounded = u + 0x7FFF + ((u >> 16) & 1)
    return (rounded >> 16).astype(np.uint16)


def bf16_to_f32(bits: np.ndarray) -> np.ndarray:
    return (bits.astype(np.uint32) << 16).view(np.float32)


def quantize_int8(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x [..., P, C] float -> (int8 [..., P, C], scales [..., C] float16), per-channel absmax over tokens."""
    absmax = np.abs(x).max(axis=-2)
    scales = (absmax / 127.0).astype(np.float16)
    s = np.where(scales > 0, scales.astype(np.float32), 1.0)[..., None, :]
    q = np.clip(np.rint(x / s), -127, 127).astype(np.int8)
    return q, scales


def dequantize_int8(q: np.ndarray, scales: np.ndarray) -> np.ndarray:
    return q.astype(np.float32) * scales.astype(np.float32)[..., None, :]


class FeatureStore:
    def __init__(self, path: str | Path, mode: str = "r"):
        self.path = Path(path)
        if not (self.path / "zarr.json").is_file():
            raise FileNotFoundError(f"feature store {self.path} does not exist (run `make features` first)")
        self.root = zarr.open_group(str(self.path), mode=mode)
        a = self.root.attrs
        if a.get("schema") != SCHEMA or "fingerprint" not in a:
            raise ValueError(f"{self.path}: not a feature store of schema {SCHEMA} (attrs: {sorted(a)})")
        self.fingerprint: dict = dict(a["fingerprint"])
        self.demos = [DemoRef(**d) for d in a["demos"]]
        self.tasks: list[dict] = list(a["tasks"])
        self.dtype: str = self.fingerprint["dtype"]
        self.tokens = self.root["tokens"]
        self.scales = self.root["scales"] if self.dtype == "int8" else None
        D, self.T_max, self.V, self.L, self.P, self.C = self.tokens.shape
        self.lengths = np.asarray(self.root["lengths"][:], dtype=np.int64)
        self.task_index = np.asarray(self.root["task_index"][:], dtype=np.int64)

    # ---- creation -------------------------------------------------------------------------------
    @classmethod
    def create_or_open(cls, path: str | Path, fingerprint: dict, demos: list[DemoRef], tasks: list[dict],
                       lang_emb: np.ndarray, shape: tuple[int, int, int, int],
                       state_dim: int = 0) -> "FeatureStore":
        """Open the store at `path` if it matches `fingerprint`, else create it (atomically).

        `shape` = (V, L, P, C) of one timestep's tokens; `state_dim` the object-state width (0: none).
        """
        path = Path(path)
        fingerprint = {"schema": SCHEMA, **fingerprint}
        if fingerprint["dtype"] not in DTYPES:
            raise ValueError(f"unknown dtype {fingerprint['dtype']!r}; valid: {', '.join(DTYPES)}")
        if not (path / "zarr.json").is_file():
            tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
            shutil.rmtree(tmp, ignore_errors=True)
            try:
                cls._create(tmp, fingerprint, demos, tasks, lang_emb, shape, state_dim)
                path.parent.mkdir(parents=True, exist_ok=True)
                os.rename(tmp, path)  # atomic; fails if another process got there first
            except OSError:
                if not (path / "zarr.json").is_file():
                    raise
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
        store = cls(path, mode="r+")
        store.check_matches(fingerprint, demos)
        return store

    @staticmethod
    def _create(path: Path, fp: dict, demos: list[DemoRef], tasks: list[dict], lang_emb: np.ndarray,
                shape: tuple[int, int, int, int], state_dim: int = 0) -> None:
        V, L, P, C = shape
        D, T = len(demos), max(d.length for d in demos)
        root = zarr.open_group(str(path), mode="w")
        kw = dict(fill_value=0, config={"write_empty_chunks": True})
        dtype = fp["dtype"]
        root.create_array("tokens", shape=(D, T, V, L, P, C), dtype=_STORAGE[dtype],
                          chunks=(1, 1, V, L, P, C), shards=(1, T, V, L, P, C),
                          compressors=ZstdCodec(level=1) if dtype == "int8" else None, **kw)
        if dtype == "int8":
            root.create_array("scales", shape=(D, T, V, L, C), dtype="float16", chunks=(1, 1, V, L, C),
                              shards=(1, T, V, L, C), compressors=None, **kw)
        for name, width in (("actions", 7), ("proprio", 8)) + ((("object_state", state_dim),) if state_dim else ()):
            root.create_array(name, shape=(D, T, width), dtype="float32", chunks=(1, T, width), compressors=None, **kw)
        for name, dt, values in (("lengths", "int32", [d.length for d in demos]),
                                 ("task_index", "int32", [d.task_index for d in demos])):
            arr = root.create_array(name, shape=(D,), dtype=dt, chunks=(D,), compressors=None, **kw)
            arr[:] = np.asarray(values, dtype=dt)
        root.create_array("done", shape=(D,), dtype="bool", chunks=(1,), compressors=None, fill_value=False)
        lang = root.create_array("lang_emb", shape=lang_emb.shape, dtype="float32", chunks=lang_emb.shape,
                                 compressors=None, **kw)
        lang[:] = lang_emb.astype(np.float32)
        root.attrs.update({"schema": SCHEMA, "fingerprint": fp, "tasks": tasks,
                           "demos": [d.__dict__ for d in demos],
                           "layout": {"tokens": "[demo, timestep, view, layer, token, channel]",
                                      "bf16": "stored as uint16 bit patterns" if dtype == "bf16" else None}})

    def check_matches(self, fingerprint: dict, demos: list[DemoRef] | None = None) -> None:
        diffs = []
        for k in MATCH_KEYS:
            mine, theirs = self.fingerprint.get(k), fingerprint.get(k)
            if json.dumps(mine, sort_keys=True, default=str) != json.dumps(theirs, sort_keys=True, default=str):
                if k == "sources" and isinstance(mine, dict) and isinstance(theirs, dict):
                    changed = sorted(set(mine.items()) ^ set(theirs.items()))
                    names = sorted({c[0] for c in changed})
                    diffs.append(f"sources differ ({', '.join(names[:3])}{', ...' if len(names) > 3 else ''})")
                else:
                    diffs.append(f"{k}: store has {_short(mine)}, request has {_short(theirs)}")
        if demos is not None and [d.__dict__ for d in demos] != [d.__dict__ for d in self.demos]:
            diffs.append("the demo list differs")
        if diffs:
            raise StoreMismatchError(f"feature store {self.path} was built from something else: " + "; ".join(diffs)
                                     + ". Delete it or choose another --out.")

    # ---- per-demo access ------------------------------------------------------------------------
    def done_flags(self) -> np.ndarray:
        return np.asarray(self.root["done"][:], dtype=bool)

    @property
    def state_dim(self) -> int:
        """Width of the privileged object state (0 when the store has none)."""
        return int(self.root["object_state"].shape[-1]) if "object_state" in self.root else 0

    def write_demo(self, i: int, tokens: np.ndarray, actions: np.ndarray, proprio: np.ndarray,
                   object_state: np.ndarray | None = None) -> None:
        """Write demo `i` whole (tokens [T, V, L, P, C] float32/float16), then set its done flag."""
        T = int(self.lengths[i])
        if tokens.shape != (T, self.V, self.L, self.P, self.C):
            raise ValueError(f"demo {i}: tokens {tokens.shape} != expected {(T, self.V, self.L, self.P, self.C)}")
        if self.dtype == "fp16":
            amax = float(np.abs(tokens).max())
            if not np.isfinite(amax) or amax > FP16_MAX:
                raise OverflowError(f"demo {i} ({self.demos[i].file} {self.demos[i].key}): token absmax {amax:.4g} "
                                    f"does not fit fp16 (max {FP16_MAX}); rerun with DTYPE=bf16 (or int8)")
            self.tokens[i, :T] = tokens.astype(np.float16)
        elif self.dtype == "bf16":
            self.tokens[i, :T] = bf16_bits(tokens)
        else:
            q, s = quantize_int8(np.asarray(tokens, dtype=np.float32))
            self.tokens[i, :T] = q
            self.scales[i, :T] = s
        self.root["actions"][i, :T] = np.asarray(actions, np.float32)
        self.root["proprio"][i, :T] = np.asarray(proprio, np.float32)
        if self.state_dim:
            if object_state is None or object_state.shape != (T, self.state_dim):
                got = None if object_state is None else object_state.shape
                raise ValueError(f"demo {i}: object_state {got} != expected {(T, self.state_dim)}")
            self.root["object_state"][i, :T] = np.asarray(object_state, np.float32)
        self.root["done"][i] = True  # last: the demo is served only once everything above landed

    def read_demo_tokens(self, i: int) -> np.ndarray:
        """All tokens of a done demo as float32 [T, V, L, P, C] (the plain zarr path; for checks)."""
        self._check_done(i)
        T = int(self.lengths[i])
        raw = self.tokens[i, :T]
        if self.dtype == "fp16":
            return raw.astype(np.float32)
        if self.dtype == "bf16":
            return bf16_to_f32(raw)
        return dequantize_int8(raw, self.scales[i, :T])

    def _check_done(self, i: int) -> None:
        if not bool(self.root["done"][i]):
            raise ValueError(f"{self.path}: demo {i} ({self.demos[i].file} {self.demos[i].key}) is not complete")

    @property
    def bytes_per_timestep(self) -> int:
        b = self.V * self.L * self.P * self.C * (1 if self.dtype == "int8" else 2)
        return b + (self.V * self.L * self.C * 2 if self.dtype == "int8" else 0)

    def disk_bytes(self) -> int:
        return sum(f.stat().st_size for f in self.path.rglob("*") if f.is_file())


def _short(v) -> str:
    s = json.dumps(v, sort_keys=True, default=str)
    return s if len(s) <= 80 else s[:77] + "..."


def now_iso() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def storage_roundtrip(tokens: np.ndarray, dtype: str) -> np.ndarray:
    """What the store would serve for `tokens` (float32 [..., P, C]) stored as `dtype`: live
    evaluation applies this so the policy sees tokens of the precision it was trained on."""
    x = np.asarray(tokens, dtype=np.float32)
    if dtype == "fp16":
        return x.astype(np.float16).astype(np.float32)
    if dtype == "bf16":
        return bf16_to_f32(bf16_bits(x))
    if dtype == "int8":
        return dequantize_int8(*quantize_int8(x))
    raise ValueError(f"unknown dtype {dtype!r}; valid: {', '.join(DTYPES)}")
