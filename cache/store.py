"""The feature store: frozen-backbone tokens (and, optionally, the raw frames) of every demo frame,
in one zarr v3 group per (suite, backbone fingerprint, layers, image size, dtype, stored frames).

Layout (D demos, T = longest demo, V views, L layers, P tokens per view, C channels, S frame size)::

    tokens     [D, T, V, L, P, C]  fp16 | bf16 (stored as uint16 bits) | int8
               one shard per demo, one inner chunk per timestep; raw bytes (fp16/bf16) or zstd (int8)
               (absent in an image-only store: backbone none)
    scales     [D, T, V, L, C]     float16, int8 only: per-channel absmax / 127 per (timestep, view, layer)
    images     [D, T, V, S, S, 3]  uint8 upright RGB frames at the policy's input size (only when the
               fingerprint's `images` is set: baselines that train their own image encoder); one shard
               per demo, one inner chunk per timestep (V x S x S x 3 bytes: 96 KiB at 2 x 128 px), raw
               bytes (zstd level 1 measured: 1.41x smaller on LIBERO frames, but its decode, ~0.3 GB/s on
               one core here, is ~35x a memcpy and would cap random batches far below the disk)
    actions    [D, T, 7]  float32  proprio [D, T, 8] float32   (one chunk per demo; common/conventions.py)
    object_state [D, T, S] float32 privileged object poses (sims/libero/privileged.py), zero-padded to the
               widest task; only for the diagnostic POLICY=state control (absent when S = 0)
    lengths    [D] int32   task_index [D] int32   done [D] bool   (one chunk per demo)
    lang_emb   [n_tasks, 384] float32   (all-MiniLM-L6-v2 of each task's instruction)
    attrs: fingerprint (what the store was built from), demos (file, key per row), tasks (name,
           instruction), layout facts

Rules that keep it correct (docs/cache.md has the measurements behind them):
* A demo is written by exactly one process, in whole-demo calls (a shard is never shared, never
  written a timestep at a time), and its `done` flag is set last. A killed writer leaves the demo
  not done; readers never serve it and a rerun rewrites it.
* Everything global (metadata, lengths, tasks, language) is written once, at creation, into a temp
  folder that is renamed into place: concurrent writers either create the store or find it complete.
* A store whose fingerprint differs from the request is never reused: the error names the field
  (`images` is one of the fields: a store with frames is never reused for a request without, or back).
"""
from __future__ import annotations

import hashlib
import json
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import ZstdCodec

from common.conventions import ACTION_DIM, PROPRIO_DIM
from common.files import atomic_path

SCHEMA = 1
DTYPES = ("fp16", "bf16", "int8")
_STORAGE = {"fp16": "float16", "bf16": "uint16", "int8": "int8"}
FP16_MAX = 65504.0
# Fingerprint keys that must match for a store to be reused (code version and time are recorded only).
# `images` is absent (None) in stores made before frames could be stored: they match requests without.
MATCH_KEYS = ("schema", "suite", "backbone", "layers", "image_size", "source_image_size", "views", "dtype",
              "preprocess", "sources", "channels", "tokens_per_view", "images")
IMAGES = "images"   # the frames array; its fingerprint entry: {"size": S, "views": [...], "preprocess": id}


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
    view: str = ""   # "": the demo as recorded; else the name of a re-rendered agentview (make render) it is seen from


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
        self.dtype: str | None = self.fingerprint["dtype"]          # None in an image-only store
        self.tokens = self.root["tokens"] if "tokens" in self.root else None
        self.scales = self.root["scales"] if self.tokens is not None and self.dtype == "int8" else None
        self.images = self.root[IMAGES] if IMAGES in self.root else None
        if self.tokens is None and self.images is None:
            raise ValueError(f"{self.path}: a feature store needs a tokens or an images array; it has neither")
        self.T_max = int(self.root["actions"].shape[1])
        # token geometry; None each in an image-only store
        self.L = self.P = self.C = None
        if self.tokens is not None:
            _, _, self.V, self.L, self.P, self.C = self.tokens.shape
        else:
            self.V = int(self.images.shape[2])
        self.lengths = np.asarray(self.root["lengths"][:], dtype=np.int64)
        self.task_index = np.asarray(self.root["task_index"][:], dtype=np.int64)

    # ---- creation -------------------------------------------------------------------------------
    @classmethod
    def create_or_open(cls, path: str | Path, fingerprint: dict, demos: list[DemoRef], tasks: list[dict],
                       lang_emb: np.ndarray, shape: tuple[int, int, int, int] | None,
                       state_dim: int = 0) -> "FeatureStore":
        """Open the store at `path` if it matches `fingerprint`, else create it (atomically).

        `shape` = (V, L, P, C) of one timestep's tokens, or None for an image-only store (no tokens,
        `fingerprint["dtype"]` None); `state_dim` the object-state width (0: none). The images array
        exists iff `fingerprint["images"]` = {"size": S, "views": [...], "preprocess": id} is set.
        """
        path = Path(path)
        fingerprint = {"schema": SCHEMA, "images": None, **fingerprint}
        _check_layout_request(fingerprint, shape)
        if not (path / "zarr.json").is_file():
            try:   # the rename fails if another process got there first (a non-empty folder): use theirs
                with atomic_path(path) as tmp:
                    cls._create(tmp, fingerprint, demos, tasks, lang_emb, shape, state_dim)
            except OSError:
                if not (path / "zarr.json").is_file():
                    raise
        store = cls(path, mode="r+")
        store.check_matches(fingerprint, demos)
        return store

    @staticmethod
    def _create(path: Path, fp: dict, demos: list[DemoRef], tasks: list[dict], lang_emb: np.ndarray,
                shape: tuple[int, int, int, int] | None, state_dim: int = 0) -> None:
        D, T = len(demos), max(d.length for d in demos)
        root = zarr.open_group(str(path), mode="w")
        kw = dict(fill_value=0, config={"write_empty_chunks": True})
        dtype = fp["dtype"]
        if shape is not None:
            V, L, P, C = shape
            _per_timestep_array(root, "tokens", (D, T), (V, L, P, C), _STORAGE[dtype],
                                ZstdCodec(level=1) if dtype == "int8" else None)
            if dtype == "int8":
                _per_timestep_array(root, "scales", (D, T), (V, L, C), "float16", None)
        if fp["images"]:
            S = int(fp["images"]["size"])
            _per_timestep_array(root, IMAGES, (D, T), (len(fp["images"]["views"]), S, S, 3), "uint8", None)
        widths = (("actions", ACTION_DIM), ("proprio", PROPRIO_DIM)) + ((("object_state", state_dim),) if state_dim else ())
        for name, width in widths:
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
                           "layout": {"tokens": "[demo, timestep, view, layer, token, channel]" if shape else None,
                                      "bf16": "stored as uint16 bit patterns" if dtype == "bf16" else None,
                                      IMAGES: "[demo, timestep, view, row, column, rgb] uint8, upright"
                                      if fp["images"] else None}})

    def check_matches(self, fingerprint: dict, demos: list[DemoRef] | None = None) -> None:
        diffs = []
        for k in MATCH_KEYS:
            mine, theirs = self.fingerprint.get(k), fingerprint.get(k)
            if _json(mine) != _json(theirs):
                if k == "sources" and isinstance(mine, dict) and isinstance(theirs, dict):
                    changed = sorted(set(mine.items()) ^ set(theirs.items()))
                    names = sorted({c[0] for c in changed})
                    diffs.append(f"sources differ ({', '.join(names[:3])}{', ...' if len(names) > 3 else ''})")
                elif isinstance(mine, dict) and isinstance(theirs, dict):  # name the nested field: images.size
                    diffs += [f"{k}.{sub}: store has {_short(mine.get(sub))}, request has {_short(theirs.get(sub))}"
                              for sub in sorted(set(mine) | set(theirs)) if _json(mine.get(sub)) != _json(theirs.get(sub))]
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
    def has_tokens(self) -> bool:
        """False for an image-only store (built with backbone none)."""
        return self.tokens is not None

    @property
    def has_images(self) -> bool:
        """True when the store holds the frames (`images [D, T, V, S, S, 3]` uint8)."""
        return self.images is not None

    def inputs_digest(self) -> str:
        """16 hex digits of sha256 over what every policy trains on besides tokens and frames (lengths,
        task index, actions, proprio, object state): two stores with the same digest give the controls
        the same data."""
        h = hashlib.sha256()
        for name in ("lengths", "task_index", "actions", "proprio", "object_state"):
            if name in self.root:
                h.update(name.encode())
                h.update(np.ascontiguousarray(self.root[name][:]).tobytes())
        return h.hexdigest()[:16]

    @property
    def image_size(self) -> int | None:
        """S of the stored frames (the policy's input size), None when the store has none."""
        return int(self.images.shape[3]) if self.images is not None else None

    @property
    def state_dim(self) -> int:
        """Width of the privileged object state (0 when the store has none)."""
        return int(self.root["object_state"].shape[-1]) if "object_state" in self.root else 0

    def write_demo(self, i: int, tokens: np.ndarray | None, actions: np.ndarray, proprio: np.ndarray,
                   object_state: np.ndarray | None = None, images: np.ndarray | None = None) -> None:
        """Write demo `i` whole, then set its done flag: tokens [T, V, L, P, C] float32/float16 (None in
        an image-only store), images [T, V, S, S, 3] uint8 (required iff the store has images)."""
        T = int(self.lengths[i])
        if self.has_tokens:
            self._write_tokens(i, T, tokens)
        elif tokens is not None:
            raise ValueError(f"demo {i}: got tokens, but {self.path} is an image-only store (no tokens array)")
        if self.has_images:
            self._write_images(i, T, images)
        elif images is not None:
            raise ValueError(f"demo {i}: got images, but {self.path} has no images array (fingerprint images: null)")
        self.root["actions"][i, :T] = np.asarray(actions, np.float32)
        self.root["proprio"][i, :T] = np.asarray(proprio, np.float32)
        if self.state_dim:
            if object_state is None or object_state.shape != (T, self.state_dim):
                got = None if object_state is None else object_state.shape
                raise ValueError(f"demo {i}: object_state {got} != expected {(T, self.state_dim)}")
            self.root["object_state"][i, :T] = np.asarray(object_state, np.float32)
        self.root["done"][i] = True  # last: the demo is served only once everything above landed

    def _write_tokens(self, i: int, T: int, tokens: np.ndarray | None) -> None:
        want = (T, self.V, self.L, self.P, self.C)
        if tokens is None or tokens.shape != want:
            raise ValueError(f"demo {i}: tokens {None if tokens is None else tokens.shape} != expected {want}")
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

    def _write_images(self, i: int, T: int, images: np.ndarray | None) -> None:
        want = (T, self.V, self.image_size, self.image_size, 3)
        if images is None or images.shape != want or images.dtype != np.uint8:
            got = None if images is None else f"{images.dtype} {images.shape}"
            raise ValueError(f"demo {i}: images {got} != expected uint8 {want}")
        self.images[i, :T] = images

    def read_demo_tokens(self, i: int) -> np.ndarray:
        """All tokens of a done demo as float32 [T, V, L, P, C] (the plain zarr path; for checks)."""
        if not self.has_tokens:
            raise ValueError(f"{self.path}: an image-only store has no tokens (read_demo_images instead)")
        self._check_done(i)
        T = int(self.lengths[i])
        raw = self.tokens[i, :T]
        if self.dtype == "fp16":
            return raw.astype(np.float32)
        if self.dtype == "bf16":
            return bf16_to_f32(raw)
        return dequantize_int8(raw, self.scales[i, :T])

    def read_demo_images(self, i: int) -> np.ndarray:
        """All frames of a done demo, uint8 [T, V, S, S, 3] (the plain zarr path; for checks)."""
        if not self.has_images:
            raise ValueError(f"{self.path}: this store has no images (build it with `make features IMAGES=1`)")
        self._check_done(i)
        return np.asarray(self.images[i, : int(self.lengths[i])])

    def _check_done(self, i: int) -> None:
        if not bool(self.root["done"][i]):
            raise ValueError(f"{self.path}: demo {i} ({self.demos[i].file} {self.demos[i].key}) is not complete")

    @property
    def bytes_per_timestep(self) -> int:
        """Nominal bytes of one timestep's per-timestep arrays (tokens, scales, images)."""
        return nominal_bytes_per_timestep(self.V, self.L if self.has_tokens else 0, self.P, self.C, self.dtype,
                                          self.image_size if self.has_images else None)

    def disk_bytes(self) -> int:
        return sum(f.stat().st_size for f in self.path.rglob("*") if f.is_file())


def nominal_bytes_per_timestep(views: int, layers: int, tokens: int, channels: int, dtype: str,
                               image_size: int | None = None) -> int:
    """Bytes one timestep takes in a store: tokens [V, L, P, C] at `dtype` (int8 adds fp16 scales
    [V, L, C]; layers=0: no tokens) and, with `image_size`, uint8 frames [V, S, S, 3]."""
    b = views * layers * tokens * channels * (1 if dtype == "int8" else 2)
    b += views * layers * channels * 2 if dtype == "int8" else 0
    return b + (views * image_size ** 2 * 3 if image_size else 0)


def _per_timestep_array(root, name: str, lead: tuple[int, int], rest: tuple[int, ...], dtype: str, compressor) -> None:
    """[D, T, *rest]: one shard per demo, one inner chunk per timestep (what cache/reader.py reads)."""
    D, T = lead
    root.create_array(name, shape=(D, T, *rest), dtype=dtype, chunks=(1, 1, *rest), shards=(1, T, *rest),
                      compressors=compressor, fill_value=0, config={"write_empty_chunks": True})


def _check_layout_request(fp: dict, shape) -> None:
    """A store holds tokens (shape given, dtype valid), images (fp["images"] set), or both."""
    if shape is not None and fp["dtype"] not in DTYPES:
        raise ValueError(f"unknown dtype {fp['dtype']!r}; valid: {', '.join(DTYPES)}")
    if shape is None and fp["dtype"] is not None:
        raise ValueError(f"an image-only store (no token shape) records dtype null, got {fp['dtype']!r}")
    if shape is None and not fp["images"]:
        raise ValueError("a store without tokens needs images (fingerprint images: {size, views, preprocess})")
    if fp["images"] and set(fp["images"]) != {"size", "views", "preprocess"}:
        raise ValueError(f"fingerprint images {fp['images']!r}: expected keys size, views, preprocess")


def _json(v) -> str:
    return json.dumps(v, sort_keys=True, default=str)


def _short(v) -> str:
    s = _json(v)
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
