"""`make features SUITE=long [DATA=..] [BACKBONE=vggt-1b|vggt-tiny|<path>] [LAYERS=even4] [DTYPE=fp16] [BATCH=16] [SHARD=i/n]`

Runs the frozen backbone once over every demo frame (both views together, agentview first) and
stores the selected layers' tokens in a zarr feature store under `$ARTIFACTS/features/<suite>/`.
Reading + preprocessing the next demo and writing the previous one run on their own threads,
overlapped with the backbone's forward passes. Resumable: demos whose `done` flag is set are skipped.

Distributed: `--shard i/n` (or torchrun's RANK / WORLD_SIZE) processes demos with index % n == i;
every process writes its own demos' shards into the one store (created once, atomically).
"""
from __future__ import annotations

import hashlib
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from cache.store import DemoRef, FeatureStore, code_version, now_iso
from sims.conventions import VIEW_ORDER
from sims.demos import DemoFile, list_demo_files
from sims.privileged import object_state, task_layout
from sims.suites import get_suite, list_tasks, parse_tasks

from .config import parse
from .language import LANG_MODEL, embed_instructions
from .paths import artifacts_root, demos_dir
from .preprocess import BACKBONE_IMAGE_SIZE, PREPROCESS_ID, prepare_views


@dataclass
class FeaturesConfig:
    """Cache frozen-backbone tokens of every demo frame in a zarr feature store."""
    suite: str = field(default="object", metadata={"help": "suite: spatial, object, goal, long, 90"})
    data: str | None = field(default=None, metadata={"help": "folder of *_demo.hdf5 (default $ARTIFACTS/demos/<suite>)"})
    tasks: str = field(default="all", metadata={"help": "task indices or names, or all"})
    backbone: str = field(default="vggt-1b", metadata={"help": "vggt-1b (real weights), vggt-tiny (random, smoke runs) or a checkpoint path"})
    layers: str = field(default="even4", metadata={"help": "even4, last4, all, or 4,11,17,23"})
    dtype: str = field(default="fp16", metadata={"help": "fp16, bf16 or int8"})
    batch: int = field(default=16, metadata={"help": "frames per backbone forward"})
    image_size: int = field(default=BACKBONE_IMAGE_SIZE, metadata={"help": "backbone input size (multiple of 14)"})
    shard: str | None = field(default=None, metadata={"help": "i/n: this process's share of the demos (default RANK/WORLD_SIZE or 0/1)"})
    device: str = field(default="auto", metadata={"help": "auto, cpu or cuda"})
    out: str | None = field(default=None, metadata={"help": "store path (default $ARTIFACTS/features/<suite>/<name>.zarr)"})
    artifacts: str | None = field(default=None, metadata={"help": "data root (default $ARTIFACTS or ./artifacts)"})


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


def sha256_file(path: Path, block: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


def store_name(backbone_fp: dict, layers: tuple[int, ...], image_size: int, dtype: str) -> str:
    w = backbone_fp["weights"]  # "sha256:<hex>" or "random:<config>:<seed>"
    weights = f"random-s{w.rsplit(':', 1)[1]}" if w.startswith("random:") else w.replace("sha256:", "")[:12]
    presets = {(4, 11, 17, 23): "even4", (20, 21, 22, 23): "last4", tuple(range(24)): "all"}
    ltag = presets.get(tuple(layers), "L" + "-".join(map(str, layers)))
    return f"{backbone_fp['config']}-{weights}_{ltag}_{image_size}px_{dtype}.zarr"


@dataclass
class SourceDemos:
    files: list[Path]
    demos: list[DemoRef]
    tasks: list[dict]
    source_image_size: int


def collect_demos(suite: str, data: Path, tasks_spec: str) -> SourceDemos:
    files = list_demo_files(data)
    tasks = parse_tasks(suite, tasks_spec)
    wanted = {t.name: t for t in tasks}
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
            task_meta.append({"name": t.name, "instruction": df.language or t.language, "suite_index": t.index,
                              "file": f.name})
            for key in df.keys:
                T = df.length(key)
                if T == 0:
                    raise ValueError(f"{f}: demo {key} is empty (0 steps)")
                img = df._group(key)["obs/agentview_rgb"]
                if size is None:
                    size = int(img.shape[1])
                if tuple(img.shape[1:]) != (size, size, 3):
                    raise ValueError(f"{f}: {key}/obs/agentview_rgb has frames {tuple(img.shape[1:])}, "
                                     f"expected ({size}, {size}, 3) like the other demos")
                refs.append(DemoRef(task_index=ti, file=f.name, key=key, length=T))
        chosen.append(f)
    if not refs:
        raise FileNotFoundError(f"{data}: no demo files for the requested tasks ({tasks_spec})")
    return SourceDemos(chosen, refs, task_meta, size)


def _load_demo(folder: Path, ref: DemoRef, image_size: int, source_size: int, task: dict, state_dim: int):
    """Read and validate one demo; returns (frames [T,2,3,S,S] float32, actions, proprio, object state)."""
    path = folder / ref.file
    with DemoFile(path) as df:
        d = df.demo(ref.key)
    where = f"{path}: {ref.key}"
    if len(d) != ref.length:
        raise ValueError(f"{where} has {len(d)} steps, the store expects {ref.length} (file changed?)")
    if not np.isfinite(d.actions).all():
        raise ValueError(f"{where}/actions contains NaN or inf")
    if d.actions.shape[1:] != (7,):
        raise ValueError(f"{where}/actions has shape {d.actions.shape}, expected (T, 7)")
    for name, imgs in (("agentview_rgb", d.agentview), ("eye_in_hand_rgb", d.wrist)):
        if imgs.shape[1:] != (source_size, source_size, 3):
            raise ValueError(f"{where}/obs/{name} has frames {imgs.shape[1:]}, expected "
                             f"({source_size}, {source_size}, 3)")
    if not np.isfinite(d.proprio).all():
        raise ValueError(f"{where}/obs/ee_states or gripper_states contains NaN or inf")
    if d.states.shape[1] != task["state_size"]:
        raise ValueError(f"{where}/states has {d.states.shape[1]} values per step, but task {task['name']}'s "
                         f"MuJoCo model has {task['state_size']} (1 + nq + nv): recorded with another model?")
    obj = object_state(d.states, task["object_state_index"], state_dim)
    return prepare_views(d.agentview, d.wrist, image_size), d.actions, d.proprio, obj


@torch.inference_mode()
def encode_frames(model, frames: torch.Tensor, batch: int, device: torch.device) -> np.ndarray:
    """frames [T, V, 3, S, S] -> tokens [T, V, L, P, C] float32 (numpy), `batch` timesteps per forward."""
    outs = []
    for s in range(0, len(frames), batch):
        x = frames[s:s + batch].to(device, non_blocking=True)
        outs.append(model(x).float().cpu())
    return torch.cat(outs).numpy()


@dataclass
class FeaturesResult:
    path: Path
    demos: int        # demos encoded by this call
    timesteps: int
    wall_s: float     # encode phase: read + preprocess + forward + write, overlapped
    forward_s: float  # of which in the backbone's forward


def run(cfg: FeaturesConfig, progress: bool = True) -> FeaturesResult:
    suite = get_suite(cfg.suite).name
    if cfg.dtype not in ("fp16", "bf16", "int8"):
        raise ValueError(f"unknown dtype {cfg.dtype!r}; valid: fp16, bf16, int8")
    if cfg.image_size % 14:
        raise ValueError(f"image size {cfg.image_size} is not a multiple of 14 (VGGT's patch size)")
    if cfg.batch < 1:
        raise ValueError(f"batch must be >= 1, got {cfg.batch}")
    rank, world = parse_shard(cfg.shard)
    data = Path(cfg.data) if cfg.data else demos_dir(suite, cfg.artifacts)
    src = collect_demos(suite, data, cfg.tasks)

    from policy.backbones import load_backbone
    device = torch.device("cuda" if cfg.device == "auto" and torch.cuda.is_available() else
                          ("cpu" if cfg.device == "auto" else cfg.device))
    model = load_backbone(cfg.backbone, cfg.layers, device=device)
    if str(cfg.backbone) in ("vggt-tiny",) or model.weights_id.startswith("random:"):
        print(f"NOTE: backbone {model.weights_id}: RANDOM WEIGHTS - a smoke run, not pretrained features")
    bfp = model.fingerprint(cfg.image_size)
    V, L = len(VIEW_ORDER), len(model.layers)
    P, C = model.num_tokens(cfg.image_size, cfg.image_size), model.out_dim

    fingerprint = {
        "suite": suite, "backbone": bfp, "layers": list(model.layers), "image_size": cfg.image_size,
        "source_image_size": src.source_image_size, "views": list(VIEW_ORDER), "dtype": cfg.dtype,
        "preprocess": PREPROCESS_ID, "channels": C, "tokens_per_view": P, "language_model": LANG_MODEL,
        "sources": {f.name: sha256_file(f) for f in src.files},
        "code_version": code_version(), "created": now_iso(),
    }
    out = Path(cfg.out) if cfg.out else (artifacts_root(cfg.artifacts) / "features" / suite /
                                         store_name(bfp, model.layers, cfg.image_size, cfg.dtype))
    lang = embed_instructions([t["instruction"] for t in src.tasks])
    for t in src.tasks:  # privileged object-state layout, for the POLICY=state control (sims/privileged.py)
        index, size, pos = task_layout(suite, t["suite_index"])
        t["object_state_index"], t["state_size"], t["object_pos_offsets"] = list(index), size, list(pos)
    state_dim = max(len(t["object_state_index"]) for t in src.tasks)
    store = FeatureStore.create_or_open(out, fingerprint, src.demos, src.tasks, lang, (V, L, P, C), state_dim)

    done = store.done_flags()
    mine = [i for i in range(len(src.demos)) if i % world == rank]
    todo = [i for i in mine if not done[i]]
    total_steps = int(sum(src.demos[i].length for i in todo))
    print(f"features: {out}\n  {len(src.demos)} demos ({len(mine)} in shard {rank}/{world}, "
          f"{len(mine) - len(todo)} already done), {total_steps} timesteps to encode, "
          f"{V} views x {L} layers x {P} tokens x {C} channels, {cfg.dtype}, device {device}")

    # reader thread -> [frames] -> backbone (this thread) -> [tokens] -> writer thread
    to_encode: queue.Queue = queue.Queue(maxsize=2)
    to_write: queue.Queue = queue.Queue(maxsize=2)
    errors: list[BaseException] = []
    stop = threading.Event()

    def reader():
        try:
            for i in todo:
                if stop.is_set():
                    break
                ref = src.demos[i]
                to_encode.put((i, *_load_demo(data, ref, cfg.image_size, src.source_image_size,
                                              src.tasks[ref.task_index], store.state_dim)))
        except BaseException as e:  # noqa: BLE001 - re-raised in the main thread
            errors.append(e)
        finally:
            to_encode.put(None)

    def writer():
        try:
            while (item := to_write.get()) is not None:
                store.write_demo(*item)  # demos read before a bad one are still written
        except BaseException as e:  # noqa: BLE001
            errors.append(e)
            stop.set()
            while to_write.get() is not None:  # drain so the producer never blocks
                pass

    threads = [threading.Thread(target=reader, daemon=True), threading.Thread(target=writer, daemon=True)]
    for t in threads:
        t.start()
    bar = tqdm(total=total_steps, unit="ts", desc="encode", disable=not progress, smoothing=0.1)
    t0, n_done, forward_s = time.perf_counter(), 0, 0.0
    try:
        while (item := to_encode.get()) is not None:
            if stop.is_set():  # the writer failed
                break
            i, frames, actions, proprio, obj = item
            tf = time.perf_counter()
            tokens = encode_frames(model, frames, cfg.batch, device)
            forward_s += time.perf_counter() - tf
            to_write.put((i, tokens, actions, proprio, obj))
            n_done += 1
            bar.update(len(frames))
            bar.set_postfix(demos=f"{n_done}/{len(todo)}")
    finally:
        to_write.put(None)
        threads[1].join()
        bar.close()
    if errors:
        raise errors[0]
    wall = time.perf_counter() - t0
    complete = int(store.done_flags().sum())
    print(f"features: {n_done} demos, {total_steps} timesteps in {wall:.1f} s ({total_steps / max(wall, 1e-9):.1f} ts/s; "
          f"backbone {forward_s:.1f} s); store {complete}/{len(src.demos)} demos done, "
          f"{store.disk_bytes() / 2**20:.1f} MiB on disk")
    return FeaturesResult(out, n_done, total_steps, wall, forward_s)


def main(argv: list[str] | None = None) -> None:
    cfg = parse(FeaturesConfig, argv, prog="make features")
    print(run(cfg).path)
