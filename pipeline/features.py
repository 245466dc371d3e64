"""`make features SUITE=long [DATA=..] [BACKBONE=vggt-1b|vggt-tiny|<path>|oracle|none] [LAYERS=even4] [DTYPE=fp16] [BATCH=16] [SHARD=i/n] [IMAGES=1]`

Runs the frozen backbone once over every demo frame (both views together, agentview first) and
stores the selected layers' tokens in a zarr feature store under `$ARTIFACTS/features/<suite>/`.
`--images 1` also stores both views' uint8 frames at `--policy-image-size` (default: the simulator's
render size, BAKU's input: LIBERO 128, CALVIN 200), resized with `policy.preprocess.resize_frames` (INTER_AREA), for
baselines that train their own image encoder; `--backbone none --images 1` stores only the frames
(no backbone is built, no tokens: `images_<S>px.zarr`). `--backbone oracle` reads no pixels: it re-renders
each stored simulator state's depth and segmentation at the backbone input size (one simulator per task,
in this process) and stores the oracle's geometry tokens (policy/backbones/oracle.py, a DIAGNOSTIC).
Reading + preprocessing the next demo and writing the previous one run on their own threads,
overlapped with the backbone's forward passes. Resumable: demos whose `done` flag is set are skipped.

A rerun on a finished store is cheap: before anything heavy is built (torch, the backbone, the
language model, a simulator per task, the sha256 of every source file), the request and the source
files' sizes and mtimes are compared with what the store recorded; when they agree and every demo is
done, the stage says so and stops.

Distributed: `--shard i/n` (or torchrun's RANK / WORLD_SIZE) processes demos with index % n == i;
every process writes its own demos' shards into the one store (created once, atomically).
"""
from __future__ import annotations

import os
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
from tqdm import tqdm

from cache.store import DemoRef, FeatureStore, code_version, now_iso
from formats.demos import DemoFile, list_demo_files, view_frames, view_path
from common.files import file_stats, sha256_file
from sims.suites import get_suite, list_tasks, parse_tasks, simulator

from policy.weights_id import checkpoint_input_size
from policy.preprocess import BACKBONE_IMAGE_SIZE, IMAGE_PREPROCESS_ID, POLICY_IMAGE_SIZE, policy_frames
from common.conventions import ACTION_DIM, HDF5_IMAGE_KEY, VIEW_ORDER

from .config import parse
from .paths import demos_dir, store_path, suite_stores

NO_BACKBONE = "none"     # --backbone none: an image-only store (needs --images 1)
# Request-record fields newer than some stores: what such a store was built with.
REQUEST_DEFAULTS = {"images": None, "weights": None, "extra_views": None}


@dataclass
class FeaturesConfig:
    """Cache frozen-backbone tokens of every demo frame in a zarr feature store."""
    suite: str = field(default="object", metadata={"help": "suite: spatial, object, goal, long, 90, calvin"})
    data: str | None = field(default=None, metadata={"help": "folder of *_demo.hdf5 (default $ARTIFACTS/demos/<suite>)"})
    tasks: str = field(default="all", metadata={"help": "task indices or names, or all"})
    backbone: str = field(default="vggt-1b", metadata={"help": "vggt-1b (real weights), vggt-tiny (random, smoke runs), a checkpoint path, oracle (the simulator's geometry as tokens: a DIAGNOSTIC ceiling, re-rendered from the demos' states), or none (no tokens: an image-only store, needs --images 1)"})
    layers: str = field(default="even4", metadata={"help": "even4, last4, last1, all, or 4,11,17,23"})
    dtype: str = field(default="fp16", metadata={"help": "fp16, bf16 or int8"})
    batch: int = field(default=16, metadata={"help": "frames per backbone forward"})
    image_size: Optional[int] = field(default=None, metadata={"help": f"backbone input size (multiple of 14; default: the size a backbone of make pretrain-backbone learnt at, else the simulator's, LIBERO {BACKBONE_IMAGE_SIZE}, CALVIN 196)"})
    images: bool = field(default=False, metadata={"help": "1: also store both views' uint8 frames at --policy-image-size (baselines that train their own image encoder)"})
    policy_image_size: Optional[int] = field(default=None, metadata={"help": f"size of the stored frames with --images 1 (default: the simulator's render size, BAKU's input: LIBERO {POLICY_IMAGE_SIZE}, CALVIN 200)"})
    extra_views: str = field(default="", metadata={"help": "views whose re-rendered agentview frames (make render VIEWS=..) join the store as more demos: every demo again, seen from each (view augmentation: the baku_views baseline); empty: none"})
    shard: str | None = field(default=None, metadata={"help": "i/n: this process's share of the demos (default RANK/WORLD_SIZE or 0/1)"})
    device: str = field(default="auto", metadata={"help": "auto, cpu or cuda"})
    out: str | None = field(default=None, metadata={"help": "store path (default $ARTIFACTS/features/<suite>/<name>.zarr)"})
    artifacts: str | None = field(default=None, metadata={"help": "data root (default $ARTIFACTS or ./artifacts)"})


@dataclass
class FeaturesResult:
    path: Path
    demos: int        # demos encoded by this call
    timesteps: int
    wall_s: float     # encode phase: read + preprocess + forward + write, overlapped
    forward_s: float  # of which in the backbone's forward


@dataclass
class SourceDemos:
    files: list[Path]
    demos: list[DemoRef]
    tasks: list[dict]
    source_image_size: int


def wants_tokens(cfg: FeaturesConfig) -> bool:
    """False for --backbone none (an image-only store)."""
    return str(cfg.backbone).strip().lower() != NO_BACKBONE


def resolved(cfg: FeaturesConfig) -> FeaturesConfig:
    """The config with the suite's simulator's default sizes filled in (backbone input, stored frames)."""
    import dataclasses
    sim = simulator(cfg.suite)
    size = cfg.image_size
    if size is None and wants_tokens(cfg):
        size = checkpoint_input_size(cfg.backbone)   # a backbone pretrained here: the size it learnt at
    return dataclasses.replace(cfg, image_size=sim.backbone_size if size is None else size,
                               policy_image_size=sim.frame_size if cfg.policy_image_size is None else cfg.policy_image_size)


def extra_view_names(cfg: FeaturesConfig) -> list[str]:
    """The names of cfg.extra_views (named or parametric views, sims/views.py), in order; [] for none."""
    if not str(cfg.extra_views or "").strip():
        return []
    from sims.views import resolve_views
    views = resolve_views(cfg.extra_views)
    if any(v.is_original for v in views):
        raise ValueError(f"extra_views {cfg.extra_views!r}: 'original' is the demos' own view, not an extra one")
    return [v.name for v in views]


def check_config(cfg: FeaturesConfig) -> None:
    if extra_view_names(cfg) and str(cfg.backbone).strip().lower() == "oracle":
        raise ValueError("extra_views with backbone oracle: the oracle re-renders the demos' states at the original camera "
                         "and reads no frames; extra views need a backbone that reads pixels, or none (IMAGES=1)")
    if not wants_tokens(cfg) and not cfg.images:
        raise ValueError(f"backbone {cfg.backbone!r} stores nothing without --images 1 (IMAGES=1: an image-only store); "
                         f"valid: --backbone none --images 1, or a backbone (vggt-1b, vggt-tiny, a checkpoint path)")
    if cfg.images and cfg.policy_image_size < 1:
        raise ValueError(f"policy image size {cfg.policy_image_size}: must be >= 1 (default {POLICY_IMAGE_SIZE})")
    if not wants_tokens(cfg):
        return  # the token settings below mean nothing without a backbone
    if cfg.dtype not in ("fp16", "bf16", "int8"):
        raise ValueError(f"unknown dtype {cfg.dtype!r}; valid: fp16, bf16, int8")
    if cfg.image_size % 14:
        raise ValueError(f"image size {cfg.image_size} is not a multiple of 14 (VGGT's patch size)")
    if cfg.batch < 1:
        raise ValueError(f"batch must be >= 1, got {cfg.batch}")


def parse_shard(spec: str | None) -> tuple[int, int]:
    if spec is None or not str(spec).strip():
        return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))
    try:
        i, n = (int(x) for x in str(spec).split("/"))
    except ValueError:
        raise ValueError(f"shard {spec!r}: expected i/n, e.g. 0/2") from None
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"shard {spec!r}: need 0 <= i < n")
    return i, n


def store_name(backbone_fp: dict | None, layers: tuple[int, ...] | None, image_size: int | None, dtype: str | None,
               frames: int | None = None, extra_views: list[str] = ()) -> str:
    """`<config>-<weights>_<layers>_<size>px_<dtype>[_img<S>px][_xv<n>-<hash>].zarr`; image-only (no backbone):
    `images_<S>px[_xv<n>-<hash>].zarr`. `frames` = S of the stored frames, None without; `extra_views` the
    re-rendered views whose copies of the demos it holds (`_xv<n>-<8 hex of their names>`)."""
    xv = ""
    if extra_views:
        import hashlib
        xv = f"_xv{len(extra_views)}-" + hashlib.sha256("\n".join(extra_views).encode()).hexdigest()[:8]
    if backbone_fp is None:
        return f"images_{frames}px{xv}.zarr"
    from policy.backbones import weights_tag
    img = f"_img{frames}px" if frames else ""
    if backbone_fp["config"] == "oracle":   # one layer, no weights: `oracle-v2_126px_fp16.zarr`
        return f"oracle-{weights_tag(backbone_fp['weights'])}_{image_size}px_{dtype}{img}.zarr"
    presets = {(4, 11, 17, 23): "even4", (20, 21, 22, 23): "last4", (23,): "last1", tuple(range(24)): "all"}
    ltag = presets.get(tuple(layers), "L" + "-".join(map(str, layers)))
    return f"{backbone_fp['config']}-{weights_tag(backbone_fp['weights'])}_{ltag}_{image_size}px_{dtype}{img}{xv}.zarr"


# ---- sources --------------------------------------------------------------------------------------
def collect_demos(suite: str, data: Path, tasks_spec: str, extra_views: list[str] = ()) -> SourceDemos:
    """The requested tasks' demos, then (`extra_views`) every one of them again per view, seen from the
    view's re-rendered agentview file (formats/demos.view_path), which must exist."""
    files = list_demo_files(data)
    wanted = {t.name: t for t in parse_tasks(suite, tasks_spec)}
    known = {t.name for t in list_tasks(suite)}
    chosen, refs, task_meta, size = [], [], [], None
    for f in files:
        name = f.name[: -len("_demo.hdf5")]
        if name not in known:
            raise ValueError(f"{f}: task {name!r} is not in suite {suite!r}")
        if name not in wanted:
            continue
        t = wanted[name]
        with DemoFile(f) as df:
            ti = len(task_meta)
            meta = {"name": t.name, "instruction": df.language or t.language, "suite_index": t.index, "file": f.name}
            meta.update(demo_placements(df))
            task_meta.append(meta)
            for key in df.keys:
                T = df.length(key)
                if T == 0:
                    raise ValueError(f"{f}: demo {key} is empty (0 steps)")
                shape = df.frame_shape(key)
                size = shape[0] if size is None else size
                if shape != (size, size, 3):
                    raise ValueError(f"{f}: {key}/obs/{HDF5_IMAGE_KEY['agentview']} has frames {shape}, "
                                     f"expected ({size}, {size}, 3) like the other demos")
                refs.append(DemoRef(task_index=ti, file=f.name, key=key, length=T))
        chosen.append(f)
    if not refs:
        raise FileNotFoundError(f"{data}: no demo files for the requested tasks ({tasks_spec})")
    own = list(refs)
    for view in extra_views:
        for f in chosen:
            if not view_path(f, view).is_file():
                raise FileNotFoundError(f"{view_path(f, view)}: no re-rendered view {view!r} of {f.name} "
                                        f"(make render VIEWS={view} writes it)")
        refs += [DemoRef(r.task_index, r.file, r.key, r.length, view=view) for r in own]
    return SourceDemos(chosen, refs, task_meta, size)


def demo_placements(df: DemoFile) -> dict:
    """How the file's demos started: {"placement": fixed | sampled | wide | mixed, "placement_seeds":
    [...] (sampled / wide)}, from the demo attributes make demos writes (files without them: fixed)."""
    kinds, seeds = set(), []
    for key in df.keys:
        a = df.attrs(key)
        kinds.add(str(a.get("expert_placement", "fixed")))
        if "expert_placement_seed" in a:
            seeds.append(int(a["expert_placement_seed"]))
    return {"placement": kinds.pop() if len(kinds) == 1 else "mixed", "placement_seeds": sorted(seeds)}


def request_record(cfg: FeaturesConfig, data: Path) -> dict:
    """What the user asked for and which source files it read (cheap identities): a rerun with the
    same record on a complete store has nothing to do. Token settings are None without a backbone;
    `images` is the stored frame size (None: no frames)."""
    files = list_demo_files(data)
    tok = wants_tokens(cfg)
    views = extra_view_names(cfg)
    extra = {v: {f.name: file_stats(view_path(f, v)) for f in files if view_path(f, v).is_file()} for v in views} or None
    return {"extra_views": extra, "backbone": str(cfg.backbone) if tok else NO_BACKBONE, "weights": backbone_identity(cfg) if tok else None,
            "layers": str(cfg.layers) if tok else None,
            "dtype": cfg.dtype if tok else None, "image_size": cfg.image_size if tok else None,
            "images": cfg.policy_image_size if cfg.images else None,
            "tasks": str(cfg.tasks), "data": str(data.resolve()), "files": {f.name: file_stats(f) for f in files}}


def backbone_identity(cfg: FeaturesConfig) -> str | dict | None:
    """What the backbone's name alone does not say, cheaply: the oracle's version (its channels change with
    the code: a store of an older oracle is not this request's) or a weights file's size and time."""
    if str(cfg.backbone).strip().lower() == "oracle":      # (policy.backbones imports torch: only for the oracle)
        from policy.backbones.oracle import WEIGHTS_ID
        return WEIGHTS_ID
    path = Path(str(cfg.backbone))
    return file_stats(path) if path.is_file() else None


def recorded_request(store: FeatureStore) -> dict | None:
    """The request a store recorded, fields it predates filled with what it was built with."""
    rec = store.fingerprint.get("request")
    return None if rec is None else {**REQUEST_DEFAULTS, **rec}


def finished_store(cfg: FeaturesConfig, suite: str, data: Path) -> FeatureStore | None:
    """A complete store recorded with this exact request (no torch, no backbone, no hashing)."""
    if not data.is_dir():
        return None
    request = request_record(cfg, data)
    candidates = [Path(cfg.out)] if cfg.out else suite_stores(suite, cfg.artifacts)
    for path in candidates:
        if not (path / "zarr.json").is_file():
            continue
        store = FeatureStore(path)
        if recorded_request(store) == request and store.done_flags().all():
            return store
    return None


# ---- encoding -------------------------------------------------------------------------------------
@dataclass
class LoadedDemo:
    """One demo, read, validated and prepared for the store."""
    frames: object | None      # backbone input, torch float32 [T, V, 3, s, s] in [0, 1]; None without a backbone
    images: np.ndarray | None  # stored frames, uint8 [T, V, S, S, 3]; None without --images 1
    actions: np.ndarray
    proprio: np.ndarray
    object_state: np.ndarray | None
    states: np.ndarray | None = None   # the simulator states (the oracle backbone re-renders them)


def load_demo(folder: Path, ref: DemoRef, image_size: int | None, source_size: int, task: dict, state_dim: int,
              frame_size: int | None = None, states: bool = False) -> LoadedDemo:
    """Read and validate one demo. `image_size`: backbone input size (None: no backbone frames);
    `frame_size`: size of the uint8 frames to store (None: none); `states`: keep the simulator states
    (checked finite: demos imported without states cannot be re-rendered)."""
    from sims.libero.privileged import object_state
    path = folder / ref.file
    with DemoFile(path) as df:
        d = df.demo(ref.key)
    where = f"{path}: {ref.key}"
    if ref.view:      # the same demo seen from a re-rendered view: its agentview frames replaced
        seen = view_frames(path, ref.view, ref.key)
        if seen.shape != d.agentview.shape:
            raise ValueError(f"{view_path(path, ref.view)}: {ref.key} has frames {seen.shape}, the demo's agentview "
                             f"{d.agentview.shape}; render it again (make render) at the demos' size")
        d.agentview = seen
    if len(d) != ref.length:
        raise ValueError(f"{where} has {len(d)} steps, the store expects {ref.length} (file changed?)")
    if not np.isfinite(d.actions).all():
        raise ValueError(f"{where}/actions contains NaN or inf")
    if d.actions.shape[1:] != (ACTION_DIM,):
        raise ValueError(f"{where}/actions has shape {d.actions.shape}, expected (T, {ACTION_DIM})")
    for view, imgs in (("agentview", d.agentview), ("wrist", d.wrist)):
        if imgs.shape[1:] != (source_size, source_size, 3):
            raise ValueError(f"{where}/obs/{HDF5_IMAGE_KEY[view]} has frames {imgs.shape[1:]}, expected "
                             f"({source_size}, {source_size}, 3)")
    if not np.isfinite(d.proprio).all():
        raise ValueError(f"{where}/obs/ee_states or gripper_states contains NaN or inf")
    if d.states.shape[1] != task["state_size"]:
        raise ValueError(f"{where}/states has {d.states.shape[1]} values per step, but task {task['name']}'s "
                         f"MuJoCo model has {task['state_size']} (1 + nq + nv): recorded with another model?")
    obj = object_state(d.states, task["object_state_index"], state_dim)
    frames = None
    if image_size is not None:
        from policy.preprocess import prepare_views
        frames = prepare_views(d.agentview, d.wrist, image_size)
    images = None if frame_size is None else policy_frames(d.agentview, d.wrist, frame_size)
    if states and not np.isfinite(d.states).all():
        raise ValueError(f"{where}/states is not finite (a demo imported without simulator states?): the oracle "
                         f"backbone re-renders each step's state and cannot use it")
    return LoadedDemo(frames, images, d.actions, d.proprio, obj, d.states if states else None)


def encode_frames(model, frames, batch: int, device) -> np.ndarray:
    """frames [T, V, 3, S, S] -> tokens [T, V, L, P, C] float32 (numpy), `batch` timesteps per forward."""
    import torch
    outs = []
    with torch.inference_mode():
        for s in range(0, len(frames), batch):
            x = frames[s:s + batch].to(device, non_blocking=True)
            outs.append(model(x).float().cpu())
    return torch.cat(outs).numpy()


def is_oracle(model) -> bool:
    return getattr(model, "is_oracle", False)


def token_fingerprint(cfg: FeaturesConfig, model) -> dict:
    """The fingerprint fields describing the tokens; all None without a backbone (`model` None)."""
    if model is None:
        return dict.fromkeys(("backbone", "layers", "image_size", "dtype", "preprocess", "channels", "tokens_per_view"))
    from policy.preprocess import PREPROCESS_ID
    preprocess = f"simulator geometry at {cfg.image_size} px (depth, segmentation, cameras)" if is_oracle(model) else PREPROCESS_ID
    return {"backbone": model.fingerprint(cfg.image_size), "layers": list(model.layers), "image_size": cfg.image_size,
            "dtype": cfg.dtype, "preprocess": preprocess, "channels": model.out_dim,
            "tokens_per_view": model.num_tokens(cfg.image_size, cfg.image_size)}


def image_fingerprint(cfg: FeaturesConfig) -> dict | None:
    """The fingerprint's `images`: {"size": S, "views": [...], "preprocess": id}, None without --images 1."""
    if not cfg.images:
        return None
    return {"size": cfg.policy_image_size, "views": list(VIEW_ORDER), "preprocess": IMAGE_PREPROCESS_ID}


def open_store(cfg: FeaturesConfig, suite: str, data: Path, src: SourceDemos, model) -> FeatureStore:
    """Create (or reopen, after checking its fingerprint) the store for these demos and this backbone
    (`model` None: an image-only store)."""
    from policy.language import LANG_MODEL, embed_instructions
    from sims.suites import task_layout
    tok = token_fingerprint(cfg, model)
    fingerprint = {
        "suite": suite, **tok, "source_image_size": src.source_image_size, "views": list(VIEW_ORDER),
        "images": image_fingerprint(cfg), "language_model": LANG_MODEL,
        "sources": {f.name: sha256_file(f) for f in src.files}, "request": request_record(cfg, data),
        "code_version": code_version(), "created": now_iso(),
    }
    frames = cfg.policy_image_size if cfg.images else None
    name = store_name(tok["backbone"], tok["layers"], tok["image_size"], tok["dtype"], frames, extra_view_names(cfg))
    out = Path(cfg.out) if cfg.out else store_path(suite, name, cfg.artifacts)
    lang = embed_instructions([t["instruction"] for t in src.tasks])
    for t in src.tasks:  # privileged object-state layout, for the POLICY=state control (sims/libero/privileged.py)
        index, size, pos = task_layout(suite, t["suite_index"])
        t["object_state_index"], t["state_size"], t["object_pos_offsets"] = list(index), size, list(pos)
    state_dim = max(len(t["object_state_index"]) for t in src.tasks)
    shape = None if model is None else (len(VIEW_ORDER), len(model.layers), tok["tokens_per_view"], model.out_dim)
    return FeatureStore.create_or_open(out, fingerprint, src.demos, src.tasks, lang, shape, state_dim)


class Pipeline:
    """reader thread -> [frames] -> backbone (the calling thread) -> [tokens] -> writer thread.
    Without a backbone (`model` None) the frames to store pass straight through."""

    def __init__(self, cfg: FeaturesConfig, data: Path, src: SourceDemos, store: FeatureStore, model, device):
        self.cfg, self.data, self.src, self.store, self.model, self.device = cfg, data, src, store, model, device
        self.to_encode: queue.Queue = queue.Queue(maxsize=2)
        self.to_write: queue.Queue = queue.Queue(maxsize=2)
        self.errors: list[BaseException] = []
        self.stop = threading.Event()

    def reader(self, todo: list[int]) -> None:
        try:
            for i in todo:
                if self.stop.is_set():
                    break
                ref = self.src.demos[i]
                frames = self.model is not None and not is_oracle(self.model)
                self.to_encode.put((i, load_demo(self.data, ref, self.cfg.image_size if frames else None,
                                                 self.src.source_image_size, self.src.tasks[ref.task_index],
                                                 self.store.state_dim, self.store.image_size, states=is_oracle(self.model))))
        except BaseException as e:  # noqa: BLE001 - re-raised in the main thread
            self.errors.append(e)
        finally:
            self.to_encode.put(None)

    def writer(self) -> None:
        try:
            while (item := self.to_write.get()) is not None:
                i, tokens, d = item
                # demos read before a bad one are still written
                self.store.write_demo(i, tokens, d.actions, d.proprio, d.object_state, images=d.images)
        except BaseException as e:  # noqa: BLE001
            self.errors.append(e)
            self.stop.set()
            while self.to_write.get() is not None:  # drain so the producer never blocks
                pass

    def run(self, todo: list[int], total_steps: int, progress: bool) -> tuple[int, float]:
        """Encode the demos `todo`; returns (demos encoded, seconds in the backbone)."""
        self.geometry = OracleRenderer(self.cfg.suite, self.cfg.image_size, self.src.source_image_size) \
            if is_oracle(self.model) else None
        threads = [threading.Thread(target=self.reader, args=(todo,), daemon=True),
                   threading.Thread(target=self.writer, daemon=True)]
        for t in threads:
            t.start()
        bar = tqdm(total=total_steps, unit="ts", desc="encode", disable=not progress, smoothing=0.1)
        n_done, forward_s = 0, 0.0
        try:
            while (item := self.to_encode.get()) is not None:
                if self.stop.is_set():  # the writer failed
                    break
                i, d = item
                tokens = None
                if self.model is not None:
                    tf = time.perf_counter()
                    if is_oracle(self.model):
                        tokens = self.geometry.tokens(self.src.tasks[self.src.demos[i].task_index], d.states)
                    else:
                        tokens = encode_frames(self.model, d.frames, self.cfg.batch, self.device)
                    forward_s += time.perf_counter() - tf
                self.to_write.put((i, tokens, d))
                n_done += 1
                bar.update(len(d.actions))
                bar.set_postfix(demos=f"{n_done}/{len(todo)}")
        finally:
            self.to_write.put(None)
            threads[1].join()
            bar.close()
            if self.geometry is not None:
                self.geometry.close()
        if self.errors:
            raise self.errors[0]
        return n_done, forward_s


class OracleRenderer:
    """The oracle backbone's input for stored demos: each state re-rendered as geometry (sims/geometry.py)
    by a simulator of the demo's task (one at a time, kept while consecutive demos share the task)."""

    def __init__(self, suite: str, size: int, source_size: int, factory=None):
        self.suite, self.size, self.source_size = suite, size, source_size
        self.factory = factory    # (suite, task, **options) -> environment; default sims.suites.make_env
        self.env, self.task = None, None

    def tokens(self, task: dict, states: np.ndarray) -> np.ndarray:
        """[T, V, 1, P, C] float32 oracle tokens of the demo's states."""
        from policy.backbones.oracle import oracle_tokens
        from sims.suites import make_env
        if self.task != task["suite_index"]:
            self.close()
            self.env = (self.factory or make_env)(self.suite, task["suite_index"], image_size=self.source_size,
                                                  geometry=self.size, rgb=False)
            if not hasattr(self.env, "render_geometry"):
                name = type(self.env).__name__
                self.close()
                raise ValueError(f"suite {self.suite}: its simulator ({name}) renders no geometry (depth, segmentation, "
                                 f"cameras); BACKBONE=oracle needs one that does (LIBERO, CALVIN: sims/geometry.py)")
            self.env.reset(0)   # builds the scene (LIBERO: the model, its cameras)
            self.task = task["suite_index"]
        return np.stack([oracle_tokens(self.env.render_geometry(s, self.size)) for s in states])

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
        self.env, self.task = None, None


def run(cfg: FeaturesConfig, progress: bool = True) -> FeaturesResult:
    suite = get_suite(cfg.suite).name
    cfg = resolved(cfg)
    check_config(cfg)
    rank, world = parse_shard(cfg.shard)
    data = Path(cfg.data) if cfg.data else demos_dir(suite, cfg.artifacts)
    done_store = finished_store(cfg, suite, data)
    if done_store is not None:
        print(f"features: {done_store.path} is complete ({len(done_store.lengths)} demos, "
              f"{int(done_store.lengths.sum())} timesteps) for this request; nothing to do")
        return FeaturesResult(done_store.path, 0, 0, 0.0, 0.0)
    src = collect_demos(suite, data, cfg.tasks, extra_view_names(cfg))
    model, device = build_backbone(cfg) if wants_tokens(cfg) else (None, "none (image-only store)")
    if model is not None and not is_oracle(model) and cfg.image_size > src.source_image_size:
        print(f"NOTE: the backbone reads {cfg.image_size} px, the demos were rendered at {src.source_image_size} px: "
              f"their frames are upsampled (render demos at >= {cfg.image_size} px, or pass --image-size)")
    store = open_store(cfg, suite, data, src, model)
    done = store.done_flags()
    mine = [i for i in range(len(src.demos)) if i % world == rank]
    todo = [i for i in mine if not done[i]]
    total_steps = int(sum(src.demos[i].length for i in todo))
    print(f"features: {store.path}\n  {len(src.demos)} demos ({len(mine)} in shard {rank}/{world}, "
          f"{len(mine) - len(todo)} already done), {total_steps} timesteps to encode, {describe(store)}, device {device}")
    t0 = time.perf_counter()
    n_done, forward_s = Pipeline(cfg, data, src, store, model, device).run(todo, total_steps, progress)
    wall = time.perf_counter() - t0
    print(f"features: {n_done} demos, {total_steps} timesteps in {wall:.1f} s ({total_steps / max(wall, 1e-9):.1f} ts/s; "
          f"backbone {forward_s:.1f} s); store {int(store.done_flags().sum())}/{len(src.demos)} demos done, "
          f"{store.disk_bytes() / 2**20:.1f} MiB on disk")
    return FeaturesResult(store.path, n_done, total_steps, wall, forward_s)


def build_backbone(cfg: FeaturesConfig):
    """(model, device) for cfg.backbone, on the chosen device."""
    from policy.backbones import load_backbone
    from policy.device import select_device
    device = select_device(cfg.device)
    model = load_backbone(cfg.backbone, cfg.layers, device=device)
    if is_oracle(model):
        print("NOTE: backbone oracle: the simulator's geometry as tokens (privileged, a DIAGNOSTIC ceiling, never a baseline)")
        return model, "none (oracle: simulator geometry, re-rendered from the demos' states)"
    if model.weights_id.startswith("random:"):
        print(f"NOTE: backbone {model.weights_id}: RANDOM WEIGHTS - a smoke run, not pretrained features")
    return model, device


def describe(store: FeatureStore) -> str:
    """What one timestep holds, e.g. `2 views x 4 layers x 86 tokens x 128 channels, fp16; frames 2 x 128 px uint8`."""
    parts = []
    if store.has_tokens:
        parts.append(f"{store.V} views x {store.L} layers x {store.P} tokens x {store.C} channels, {store.dtype}")
    if store.has_images:
        parts.append(f"frames {store.V} x {store.image_size} px uint8")
    return "; ".join(parts)


def main(argv: list[str] | None = None) -> None:
    cfg = parse(FeaturesConfig, argv, prog="make features")
    print(run(cfg).path)

