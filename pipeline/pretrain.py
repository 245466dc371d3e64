"""`make pretrain-data` and `make pretrain-backbone [CONFIG=vggt-s] [STEPS=..] [NAME=..]`: a small VGGT
trained here on multi-view LIBERO renders with VGGT's own objectives.

    make pretrain-data       multi-view sets (sims/libero/multiview.py) of LIBERO scenes of every suite but the
                             held-out tasks, into $ARTIFACTS/pretrain/sets/<suite>/<task>_e<k>.npz (one
                             shard per episode, written atomically; a rerun makes only missing shards)
    make pretrain-backbone   the data (as above, when missing), then the training
                             (policy/backbones/pretrain_run.py) into $ARTIFACTS/backbones/<NAME>/;
                             a rerun resumes the training where it stopped

The learning check's two tasks (object 0 and 1) are held out of the data (`--held-out`), and no drawn
camera comes within 10 degrees of an evaluation view (sims/libero/multiview.py); `make backbone-eval` measures
on exactly those.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.files import atomic_path, write_json
from policy.preprocess import BACKBONE_IMAGE_SIZE

from .config import parse
from .paths import artifacts_root

SUITES = ("spatial", "object", "goal", "long")
HELD_OUT = "object:0,1"      # the learning check's default tasks (pipeline/learn_check.SUITE_DEFAULTS)
HELD_OUT_CALVIN = "calvin:open_drawer,move_slider_left"   # its CALVIN tasks (SUITES=calvin: a folder of its own)
SIZE = BACKBONE_IMAGE_SIZE   # the sets' default image size: the size features and rollouts feed the backbone (126 px)


@dataclass
class PretrainDataConfig:
    """Multi-view sets of LIBERO scenes for pretraining (sims/libero/multiview.py)."""
    suites: str = field(default=",".join(SUITES), metadata={"help": "LIBERO suites, comma-separated, or calvin (CALVIN env D's scene: sets of their own, in DATA or $ARTIFACTS/pretrain/sets_calvin)"})
    held_out: str | None = field(default=None, metadata={"help": f"tasks kept out, suite:i,j[;suite:k] (indices or names; default: the learning check's, {HELD_OUT}, with calvin {HELD_OUT_CALVIN})"})
    episodes: int = field(default=4, metadata={"help": "episodes (wide placements) per task"})
    states: int = field(default=6, metadata={"help": "sets per episode: the placement, then every STRIDE expert steps"})
    stride: int = field(default=20, metadata={"help": "expert steps between two sets of an episode"})
    views: int = field(default=4, metadata={"help": "views per set: agentview, wrist, then drawn cameras"})
    size: int = field(default=SIZE, metadata={"help": "image size (px), a multiple of 14"})
    seed: int = field(default=0, metadata={"help": "seed of the placements and cameras"})
    tasks: int = field(default=0, metadata={"help": "first N tasks of each suite only (0 = all)"})
    workers: int = field(default=2, metadata={"help": "simulator processes"})
    data: str | None = field(default=None, metadata={"help": "output folder (default $ARTIFACTS/pretrain/sets)"})
    artifacts: str | None = field(default=None, metadata={"help": "data root (default $ARTIFACTS or ./artifacts)"})
    progress: bool = field(default=True, metadata={"help": "progress bar"})
    retry_failed: bool = field(default=False, metadata={"help": "retry the episodes data.json lists as failed (their seeds are the same)"})


def parse_held_out(spec: str) -> dict[str, set[int | str]]:
    """{suite: task indices and names} of `suite:i,j[;suite:k]`."""
    out: dict[str, set[int | str]] = {}
    for part in filter(None, (p.strip() for p in spec.replace(";", " ").split())):
        suite, sep, idx = part.partition(":")
        names = [i.strip() for i in idx.split(",") if i.strip()]
        if not sep or not suite or not names:
            raise ValueError(f"held-out {spec!r}: expected suite:i,j (task indices or names, e.g. object:0,1)")
        out.setdefault(suite, set()).update(int(i) if i.isdigit() else i for i in names)
    return out


def held_out_indices(suite: str, tasks: set[int | str]) -> list[int]:
    """The task indices of parse_held_out's indices and names for `suite`, sorted; an unknown name: one line."""
    from sims.suites import list_tasks
    index = {t.name: t.index for t in list_tasks(suite)}
    unknown = sorted(str(t) for t in tasks if isinstance(t, str) and t not in index)
    if unknown:
        raise ValueError(f"held-out task {unknown[0]!r} of suite {suite!r}: unknown; its tasks: {', '.join(sorted(index))}")
    return sorted(index.get(t, t) for t in tasks)


def suite_list(cfg: PretrainDataConfig) -> list[str]:
    """The suites of cfg.suites: LIBERO's, or calvin alone (its classes are not LIBERO's: a folder of its own)."""
    suites = list(filter(None, (s.strip() for s in cfg.suites.split(","))))
    for suite in suites:
        if suite not in SUITES and suite not in ("90", "calvin"):
            raise ValueError(f"suite {suite!r}: pretraining sets come from LIBERO or CALVIN; valid: {', '.join(SUITES)}, 90, "
                             f"or calvin alone")
    if "calvin" in suites and len(suites) > 1:
        raise ValueError(f"suites {cfg.suites!r}: calvin sets go in a folder of their own (their classes are not "
                         f"LIBERO's); make them with --suites calvin")
    return suites


def family(cfg: PretrainDataConfig) -> str:
    """'calvin' or 'libero': the simulator the sets come from (sims/<family>/multiview.py)."""
    return "calvin" if suite_list(cfg) == ["calvin"] else "libero"


def data_family(categories) -> str:
    """'calvin' when a run's or a folder's class list is CALVIN's (sims/calvin/multiview.py), else 'libero'."""
    from sims.calvin.multiview import categories as calvin_categories
    return "calvin" if tuple(categories or ()) == calvin_categories() else "libero"


def held_out_of(cfg: PretrainDataConfig) -> str:
    return cfg.held_out if cfg.held_out is not None else HELD_OUT_CALVIN if family(cfg) == "calvin" else HELD_OUT


def data_dir(data: str | None, artifacts: str | None = None, family: str = "libero") -> Path:
    """DATA= if given, else $ARTIFACTS/pretrain/sets (LIBERO) or $ARTIFACTS/pretrain/sets_calvin."""
    if data:
        return Path(data).expanduser().resolve()
    return artifacts_root(artifacts) / "pretrain" / ("sets" if family == "libero" else f"sets_{family}")


def multiview(family: str):
    """The simulator's multi-view module: sims.libero.multiview or sims.calvin.multiview."""
    import importlib
    return importlib.import_module(f"sims.{family}.multiview")


def jobs_of(cfg: PretrainDataConfig) -> list[tuple]:
    from sims.suites import list_tasks
    held = parse_held_out(held_out_of(cfg))
    if cfg.size % 14 or cfg.size <= 0:
        raise ValueError(f"size {cfg.size}: must be a positive multiple of the patch size 14 (e.g. 126)")
    if cfg.views < 2:
        raise ValueError(f"views {cfg.views}: at least 2 (the agentview and wrist cameras)")
    jobs = []
    for suite in suite_list(cfg):
        tasks = list_tasks(suite)
        kept_out = held_out_indices(suite, held.get(suite, set()))
        n = len(tasks) if not cfg.tasks else min(cfg.tasks, len(tasks))
        for t in range(n):
            if t in kept_out:
                continue
            for e in range(cfg.episodes):
                jobs.append((suite, t, tasks[t].name, e, cfg.seed))
    return jobs


def shard_path(folder: Path, suite: str, task_name: str, episode: int) -> Path:
    return folder / suite / f"{task_name}_e{episode}.npz"


def make_shard(item: tuple) -> dict:
    """One episode's sets into its shard (a pool worker; the env is cached per task): item = (job, cfg, folder)."""
    job, cfg, folder = item
    from sims.pool import EnvSpec
    from sims.pool import env as pool_env
    suite, task, name, episode, seed = job
    mv = multiview("calvin" if suite == "calvin" else "libero")
    t0 = time.perf_counter()
    env = pool_env(EnvSpec(suite, task, image_size=cfg["size"], hard_reset=False, options=(("rgb", False),)))
    if env.camera_default is None:
        env.reset(0)
    ep_seed = _stable_seed(seed, name, episode)
    sets = mv.episode_sets(env, ep_seed, cfg["states"], cfg["stride"], cfg["views"], cfg["size"])
    path = shard_path(Path(folder), suite, name, episode)
    arrays = {k: np.stack([getattr(s, k) for s in sets]) for k in ("rgb", "depth", "seg", "K", "T")}
    arrays["views"] = np.array([s.views for s in sets])
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays, placement_seed=np.array(ep_seed))
    return {"sets": len(sets), "seconds": time.perf_counter() - t0, "path": str(path)}


def _stable_seed(seed: int, name: str, episode: int) -> int:
    import hashlib
    h = int.from_bytes(hashlib.sha256(f"{seed}/{name}/{episode}".encode()).digest()[:4], "little")
    return h % (2 ** 31)


def make_data(cfg: PretrainDataConfig) -> Path:
    from tqdm import tqdm

    from sims.pool import SimPool
    folder = data_dir(cfg.data, cfg.artifacts, family(cfg))
    mv = multiview(family(cfg))
    jobs = jobs_of(cfg)
    old = folder / "data.json"
    known_failed = json.loads(old.read_text()).get("failed", []) if old.exists() and not cfg.retry_failed else []
    failed_keys = {f.split(":")[0] for f in known_failed}   # "suite task t episode e" (deterministic: same seeds)
    todo = [j for j in jobs if not shard_path(folder, j[0], j[2], j[3]).exists()
            and f"{j[0]} task {j[1]} episode {j[3]}" not in failed_keys]
    folder.mkdir(parents=True, exist_ok=True)
    meta = {"suites": cfg.suites, "held_out": held_out_of(cfg), "episodes": cfg.episodes, "states": cfg.states,
            "stride": cfg.stride, "views": cfg.views, "size": cfg.size, "seed": cfg.seed, "tasks": cfg.tasks,
            "categories": list(mv.categories()), "min_angle_deg": mv.MIN_ANGLE_DEG}
    if old.exists():
        prev = json.loads(old.read_text())
        diff = [k for k in meta if k not in ("tasks", "episodes", "suites", "failed") and prev.get(k) != meta[k]]
        if diff:
            raise ValueError(f"{folder}: its sets were made with other options ({', '.join(f'{k}={prev.get(k)}' for k in diff)}); "
                             f"pass DATA=<another folder> or the same options")
    meta["failed"] = known_failed
    write_json(old, meta)
    if not todo:
        print(f"pretrain-data: {len(jobs)} shards complete in {folder}")
        return folder
    t0 = time.perf_counter()
    bar = tqdm(total=len(todo), desc="pretrain-data", unit="episode", disable=not cfg.progress, dynamic_ncols=True)
    n_sets, failed = 0, []
    job_cfg = {k: meta[k] for k in ("states", "stride", "views", "size")}
    with SimPool(cfg.workers, inline=cfg.workers <= 1) as pool:
        for job, kind, r in pool.map_unordered(make_shard, [(j, job_cfg, str(folder)) for j in todo]):
            if kind == "error":          # one episode's failure (a scene with no layout) skips it, noted
                failed.append(f"{job[0][0]} task {job[0][1]} episode {job[0][3]}: {str(r).splitlines()[0][:300]}")
                bar.write(f"pretrain-data: skipped {failed[-1]}")
                continue
            n_sets += r["sets"]
            bar.update(1)
            bar.set_postfix(sets=n_sets)
    bar.close()
    meta["failed"] = known_failed + failed
    write_json(old, meta)
    if failed and len(failed) == len(todo):
        raise RuntimeError(f"pretrain-data: every episode failed; the first: {failed[0]}")
    print(f"pretrain-data: {len(todo) - len(failed)} episodes, {n_sets} sets in {time.perf_counter() - t0:.0f} s -> {folder}"
          + (f"; {len(failed)} skipped (data.json lists them)" if failed else ""))
    return folder


# ---- training ------------------------------------------------------------------------------------------
@dataclass
class PretrainConfig(PretrainDataConfig):
    """Pretrain a small VGGT aggregator on multi-view simulator sets (data made first when missing)."""
    name: str | None = field(default=None, metadata={"help": "run name (default <config>-sim); folder $ARTIFACTS/backbones/<name>"})
    config: str = field(default="vggt-s", metadata={"help": "aggregator config: vggt-s (CPU default), vggt-m (GPU-sized), vggt-tiny (tests)"})
    steps: int = field(default=3000, metadata={"help": "optimiser steps"})
    batch: int = field(default=4, metadata={"help": "sets per step"})
    lr: float = field(default=3e-4, metadata={"help": "peak learning rate (AdamW; warm-up then cosine to 10%)"})
    seg_weight: float = field(default=1.0, metadata={"help": "weight of the segmentation loss (0: without the head's objective)"})
    seg_object_weight: float = field(default=1.0, metadata={"help": "> 1: the segmentation loss weighs each patch 1 + (w - 1) x its object pixels' fraction (objects count more than the table; 1: plain)"})
    point_weight: float = field(default=0.0, metadata={"help": "weight of VGGT's point-map loss (each pixel's 3-D point in the first camera's frame; 0, as VGGT's release: no point head)"})
    layout_weight: float = field(default=0.0, metadata={"help": "weight of the pooled object-layout loss (every class's centroid and presence from each view's pooled tokens, the projector's read-out shape; 0: no layout head)"})
    layout_width: int = field(default=256, metadata={"help": "the layout head's channels per stored layer before pooling (256: the policy's projector's D_conv)"})
    token_point_weight: float = field(default=0.0, metadata={"help": "weight of the per-token class-weighted point loss (each patch token, by one linear map per stored layer, to every class's share of its pixels x their mean 3-D point; 0: no such head)"})
    token_point_groups: str = field(default="classes", metadata={"help": "the token point head's groups: classes (every class) or roles (the scene, the robot, every object together)"})
    depth_head: str = field(default="dpt", metadata={"help": "depth head: dpt (a smaller DPT, as VGGT's) or patch (a per-patch MLP, the first runs')"})
    precision: str = field(default="fp32", metadata={"help": "fp32 or bf16 (autocast; `make bench-pretrain` measures both)"})
    freeze_aggregator: bool = field(default=False, metadata={"help": "train the heads only on the frozen random init (the baseline of make backbone-eval)"})
    init_from: str = field(default="", metadata={"help": "start from this aggregator file (a run's aggregator.safetensors) instead of the random init: fine-tune it, or with --freeze-aggregator 1 train new heads on it"})
    threads: int = field(default=0, metadata={"help": "torch threads (0 = torch's default)"})
    device: str = field(default="auto", metadata={"help": "auto (CUDA when there is one), cpu, cuda"})
    save_every: int = field(default=100, metadata={"help": "steps between two saved training states"})
    budget_s: float = field(default=0.0, metadata={"help": "stop after this many seconds of training, state saved (0 = no limit); a rerun continues"})
    val_every: int = field(default=250, metadata={"help": "steps between two validations"})


def run_dir(cfg: PretrainConfig) -> Path:
    return artifacts_root(cfg.artifacts) / "backbones" / (cfg.name or f"{cfg.config}-sim")


def pretrain(cfg: PretrainConfig) -> Path:
    import torch

    from policy.backbones.pretrain_run import PretrainSpec, Pretrainer, load_sets
    from policy.backbones.vggt import CONFIGS
    if cfg.config not in CONFIGS:
        raise ValueError(f"config {cfg.config!r}: unknown; valid: {', '.join(CONFIGS)}")
    for name in ("seg_weight", "point_weight", "layout_weight", "token_point_weight"):
        if not getattr(cfg, name) >= 0:
            raise ValueError(f"{name.replace('_', '-')} {getattr(cfg, name)!r}: a loss weight must be >= 0")
    from policy.backbones.pretraining import TOKEN_POINT_GROUPS
    if cfg.token_point_groups not in TOKEN_POINT_GROUPS:
        raise ValueError(f"token-point-groups {cfg.token_point_groups!r}: unknown; valid: {', '.join(TOKEN_POINT_GROUPS)}")
    if cfg.layout_width < 1:
        raise ValueError(f"layout-width {cfg.layout_width!r}: must be >= 1 (channels per layer)")
    if not cfg.seg_object_weight >= 1:
        raise ValueError(f"seg-object-weight {cfg.seg_object_weight!r}: must be >= 1 (1: every patch alike)")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    times = {}
    t0 = time.perf_counter()
    folder = make_data(cfg)
    times["data_s"] = time.perf_counter() - t0
    sets = load_sets(folder, cfg.views)
    spec = PretrainSpec(config=cfg.config, steps=cfg.steps, batch=cfg.batch, views=cfg.views, lr=cfg.lr,
                        seg_weight=cfg.seg_weight, seg_object_weight=cfg.seg_object_weight, point_weight=cfg.point_weight,
                        layout_weight=cfg.layout_weight, layout_width=cfg.layout_width,
                        token_point_weight=cfg.token_point_weight, token_point_groups=cfg.token_point_groups, depth_head=cfg.depth_head, seed=cfg.seed, precision=cfg.precision,
                        freeze_aggregator=cfg.freeze_aggregator, init_from=cfg.init_from, save_every=cfg.save_every, val_every=cfg.val_every)
    out = run_dir(cfg)
    print(f"pretrain-backbone: {cfg.config}, {len(sets)} sets of {cfg.views} views from {folder}, {cfg.steps} steps "
          f"at batch {cfg.batch} -> {out}")
    t1 = time.perf_counter()
    try:
        weights = Pretrainer(spec, sets, out, progress=cfg.progress, device=cfg.device).run(budget_s=cfg.budget_s)
    finally:   # a call stopped by SIGTERM or Ctrl-C counts too: the totals are every call's
        times["train_s_this_call"] = time.perf_counter() - t1
        prev = json.loads((out / "times.json").read_text()) if (out / "times.json").exists() else {}
        times["train_s_total"] = prev.get("train_s_total", 0.0) + times["train_s_this_call"]
        times["data_s_total"] = prev.get("data_s_total", 0.0) + times["data_s"]
        if out.exists():
            write_json(out / "times.json", times)
    if weights is None:
        print(f"pretrain-backbone: stopped after BUDGET_S={cfg.budget_s:g} s, state saved in {out}; rerun to continue")
        return out / "state.pt"
    print(f"pretrain-backbone: {weights} (load it with BACKBONE={weights})")
    return weights


def main(argv=None, stage: str = "pretrain-backbone") -> None:
    if stage == "pretrain-data":
        make_data(parse(PretrainDataConfig, argv, prog="make pretrain-data"))
    else:
        pretrain(parse(PretrainConfig, argv, prog="make pretrain-backbone"))


def main_data(argv=None) -> None:
    main(argv, "pretrain-data")
