"""`make eval SUITE=object [CKPT=..] VIEWS=original|unseen|all|sweep|<list> [TASKS=0,3] [EPISODES=10] [WORKERS=2] [VIDEO=1] [EXEC=aggregate|chunk]`

Rollouts in LIBERO with the backbone run live: the only place it runs outside `make features`.
For each task x view x episode (fixed init states 0..EPISODES-1): reset, apply the view, settle,
then query the policy every step, executing the temporal aggregate of all chunk predictions for the
current step (weights exp(-0.01 i), i = 0 the oldest; BAKU) or, with EXEC=chunk, whole chunks open
loop, until success or the suite's step limit.

The live path sees what the cache saw: the same preprocessing function (pipeline/preprocess.py),
the backbone recorded in the checkpoint (weights id, config, layers, image size; refused otherwise)
and the store's storage precision applied to the tokens (cache.store.storage_roundtrip).

Parallel: WORKERS environment processes step their episodes; the model runs once per step in this
process on the batch of all workers' observations (one forward for N environments, on the GPU when
there is one). Results go to `<run>/eval/<name>/`: eval.json (atomic, after every episode; a rerun
skips finished episodes), results.md, bars.png, sweep.png (for sweeps), videos/*.mp4 (VIDEO=1).
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from cache.store import storage_roundtrip
from sims.privileged import object_state
from sims.suites import get_suite, parse_tasks
from sims.views import resolve_views

from .config import parse
from .paths import artifacts_root
from .preprocess import prepare_views
from .train import build_from_checkpoint, load_checkpoint


@dataclass
class EvalConfig:
    """Evaluate a trained policy in LIBERO on the training view and unseen views."""
    suite: str = field(default="object", metadata={"help": "suite: spatial, object, goal, long, 90"})
    ckpt: str | None = field(default=None, metadata={"help": "checkpoint (default: the newest run of the suite)"})
    views: str = field(default="original", metadata={"help": "original, unseen, all, sweep, adapt3r, or a list"})
    tasks: str = field(default="all", metadata={"help": "task indices or names (must be tasks the policy was trained on)"})
    episodes: int = field(default=10, metadata={"help": "episodes per task and view: init states 0..N-1 (max 50)"})
    max_steps: int | None = field(default=None, metadata={"help": "step limit (default: the suite's convention)"})
    workers: int = field(default=1, metadata={"help": "environment worker processes"})
    exec: str = field(default="aggregate", metadata={"help": "aggregate (temporal aggregation) or chunk (open loop)"})
    video: bool = field(default=False, metadata={"help": "MP4 of the first episode per task and view"})
    sample: bool = field(default=False, metadata={"help": "VQ-BeT head: sample the codes (default: argmax)"})
    temperature: float = field(default=1.0, metadata={"help": "VQ-BeT head: softmax temperature when sampling"})
    backbone: str | None = field(default=None, metadata={"help": "checkpoint path of the real backbone weights (default: vggt-1b from the hub cache)"})
    device: str = field(default="auto", metadata={"help": "auto, cpu or cuda (the model's device)"})
    name: str | None = field(default=None, metadata={"help": "results folder name under <run>/eval (default: from views and exec)"})
    artifacts: str | None = field(default=None, metadata={"help": "data root"})


# ---- acting ---------------------------------------------------------------------------------------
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


class LivePolicy:
    """Checkpoint + the backbone it was trained on: observations -> action chunks, batched."""

    def __init__(self, ckpt: dict, device: torch.device, backbone_source: str | None = None):
        self.model = build_from_checkpoint(ckpt).to(device)
        self.device = device
        self.lang = {t["name"]: torch.as_tensor(ckpt["lang_emb"][i]) for i, t in enumerate(ckpt["tasks"])}
        self.chunk = self.model.cfg.chunk
        self.timings = {"backbone": 0.0, "policy": 0.0}
        self.privileged = self.model.obs_key == "state"
        if self.privileged:  # the diagnostic control observes object poses read from the simulator state
            print("NOTE: POLICY=state - a DIAGNOSTIC control on privileged object poses, not a vision policy")
            self.state_index = {t["name"]: t["object_state_index"] for t in ckpt["tasks"]}
            return
        from policy.backbones import load_backbone
        fp = ckpt["backbone"]
        weights = fp["weights"]
        if weights.startswith("random:"):
            _, config, seed = weights.split(":")
            source, seed = "random:" + config, int(seed)
            print(f"NOTE: backbone {weights}: RANDOM WEIGHTS - a smoke run, not a result")
        else:
            source, seed = backbone_source or "vggt-1b", 0
        self.backbone = load_backbone(source, ckpt["layers"], device=device, seed=seed)
        mine = self.backbone.fingerprint(ckpt["image_size"])
        for key in ("weights", "config", "layers", "image_size", "out_dim"):
            if mine[key] != fp[key]:
                raise ValueError(f"backbone {source}: {key} {mine[key]} differs from the checkpoint's {fp[key]}; "
                                 f"pass the backbone the policy was trained on")
        if mine["precision"] != fp["precision"]:
            print(f"note: backbone precision {mine['precision']} here, {fp['precision']} when the features were cached")
        self.image_size = ckpt["image_size"]
        self.dtype = ckpt["store_fingerprint"]["dtype"]

    @torch.inference_mode()
    def tokens(self, agentview: np.ndarray, wrist: np.ndarray) -> torch.Tensor:
        """[N, H, W, 3] x 2 upright uint8 -> tokens [N, V, L, P, C] as the store would serve them."""
        x = prepare_views(agentview, wrist, self.image_size).to(self.device)
        t = self.backbone(x).float().cpu().numpy()
        return torch.from_numpy(storage_roundtrip(t, self.dtype))

    @torch.inference_mode()
    def act(self, obs: list[dict], task_names: list[str]) -> np.ndarray:
        """Chunks [N, K, 7] for N observations."""
        t0 = time.perf_counter()
        if self.privileged:
            width = self.model.cfg.state_dim
            tok = torch.from_numpy(np.stack([object_state(o["state"], self.state_index[n], width)
                                             for o, n in zip(obs, task_names)]))
        else:
            tok = self.tokens(np.stack([o["agentview"] for o in obs]), np.stack([o["wrist"] for o in obs]))
        t1 = time.perf_counter()
        lang = torch.stack([self.lang[n] for n in task_names]).to(self.device)
        proprio = torch.from_numpy(np.stack([o["proprio"] for o in obs])).float().to(self.device)
        chunks = self.model.predict(tok.to(self.device), lang, proprio).float().cpu().numpy()
        self.timings["backbone"] += t1 - t0
        self.timings["policy"] += time.perf_counter() - t1
        return chunks


# ---- environment workers ----------------------------------------------------------------------------
def _import(spec: str):
    module, _, attr = spec.partition(":")
    import importlib
    return getattr(importlib.import_module(module), attr)


def _worker(suite: str, max_steps: int | None, inbox, outbox, env_factory: str = "sims.env:LiberoEnv",
            render: bool = True) -> None:
    """Runs episodes on request: ('reset', task, view, init) -> obs; ('step', action) -> obs, success, done."""
    torch.set_num_threads(1)  # the worker simulates and renders; it never computes with torch
    LiberoEnv = _import(env_factory)
    env, key = None, None
    while True:
        msg = inbox.get()
        if msg is None:
            break
        try:
            if msg[0] == "reset":
                _, task, view, init = msg
                t0 = time.perf_counter()
                if key != task:
                    if env is not None:
                        env.close()
                    env, key = LiberoEnv(suite, task, max_steps=max_steps, render=render), task
                env.set_view(view)
                obs = env.reset(init)
                env.timings = {"sim": 0.0, "render": 0.0, "reset": time.perf_counter() - t0}
                outbox.put(("obs", obs, False, False, None))
            else:
                obs, success, done = env.step(msg[1])
                outbox.put(("obs", obs, success, done, dict(env.timings) if done else None))
        except Exception as e:  # noqa: BLE001 - an episode's failure, reported and survived
            outbox.put(("error", f"{type(e).__name__}: {e}", False, True,
                        dict(env.timings) if env is not None else None))
            traceback.print_exc()
            if env is not None:
                try:
                    env.close()
                except Exception:  # noqa: BLE001
                    pass
            env, key = None, None
    if env is not None:
        env.close()


# ---- results -------------------------------------------------------------------------------------
def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def episode_key(task: str, view: str, episode: int) -> str:
    return f"{task}|{view}|{episode}"


def summarize(results: dict, tasks: list[str], views: list[str]) -> dict:
    """success rate per (task, view) and averages."""
    table = {}
    for t in tasks:
        for v in views:
            eps = [r for r in results.values() if r["task"] == t and r["view"] == v]
            if eps:
                table[(t, v)] = (sum(r["success"] for r in eps) / len(eps), len(eps))
    return table


def write_reports(out: Path, results: dict, tasks: list[str], views: list[str], meta: dict) -> None:
    table = summarize(results, tasks, views)
    unseen = [v for v in views if v != "original"]
    lines = [f"# Evaluation: {meta['suite']}, {meta['run']}", ""]
    if meta.get("random_weights"):
        lines += ["**Random backbone weights: a smoke run, not a result.**", ""]
    if meta.get("policy") == "state":
        lines += ["**POLICY=state: a diagnostic control on privileged object poses, not a vision policy.**", ""]
    lines += [f"Checkpoint `{meta['ckpt']}` (step {meta['step']}), exec {meta['exec']}, "
              f"{meta['episodes']} episodes per task and view (init states 0..{meta['episodes'] - 1}), "
              f"max steps {meta['max_steps']}.", ""]
    head = ["task", *views] + (["unseen avg"] if unseen else [])
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    col_tot = {v: [] for v in views}
    for t in tasks:
        cells = [t]
        for v in views:
            sr = table.get((t, v))
            cells.append("-" if sr is None else f"{100 * sr[0]:.0f}% ({sr[1]})")
            if sr is not None:
                col_tot[v].append(sr[0])
        us = [table[(t, v)][0] for v in unseen if (t, v) in table]
        if unseen:
            cells.append(f"{100 * np.mean(us):.0f}%" if us else "-")
        lines.append("| " + " | ".join(cells) + " |")
    avg = ["**average**"] + [f"{100 * np.mean(col_tot[v]):.1f}%" if col_tot[v] else "-" for v in views]
    if unseen:
        allu = [x for v in unseen for x in col_tot[v]]
        avg.append(f"{100 * np.mean(allu):.1f}%" if allu else "-")
    lines.append("| " + " | ".join(avg) + " |")
    if meta.get("timing"):
        tm = meta["timing"]
        lines += ["", "Per-step time: " + ", ".join(f"{k} {1e3 * v:.1f} ms" for k, v in tm.items())]
    _atomic_write(out / "results.md", "\n".join(lines) + "\n")

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(max(5, 1.2 * len(tasks)), 3.5))
    x = np.arange(len(tasks))
    o = [table.get((t, "original"), (np.nan, 0))[0] for t in tasks]
    u = [np.nanmean([table.get((t, v), (np.nan, 0))[0] for v in unseen]) if unseen else np.nan for t in tasks]
    ax.bar(x - 0.2, o, 0.4, label="original")
    if unseen:
        ax.bar(x + 0.2, u, 0.4, label="unseen (mean)")
    ax.set_xticks(x, [f"task {i}" for i in range(len(tasks))])
    ax.set_ylim(0, 1)
    ax.set_ylabel("success rate")
    ax.legend()
    fig.tight_layout()
    tmp = out / "bars.tmp.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, out / "bars.png")
    sweep = [v for v in views if v.startswith("yaw=") or v == "original"]
    if len(sweep) > 2:
        yaws = sorted((0.0 if v == "original" else float(v.split("=")[1]), v) for v in sweep)
        rate = [np.mean([table[(t, v)][0] for t in tasks if (t, v) in table]) for _, v in yaws]
        fig, ax = plt.subplots(figsize=(5, 3.5))
        ax.plot([y for y, _ in yaws], rate, "o-")
        ax.set_xlabel("agentview yaw about the scene (deg)")
        ax.set_ylabel("success rate (mean over tasks)")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / "sweep.tmp.png", dpi=110)
        plt.close(fig)
        os.replace(out / "sweep.tmp.png", out / "sweep.png")


def find_ckpt(suite: str, artifacts: str | None) -> Path:
    runs = artifacts_root(artifacts) / "runs"
    cands = sorted(runs.glob("*/last.pt"), key=lambda p: p.stat().st_mtime, reverse=True) if runs.is_dir() else []
    for p in cands:
        if load_checkpoint(p).get("suite") == suite:
            return p
    raise FileNotFoundError(f"no checkpoint of suite {suite!r} under {runs}; run `make train SUITE={suite}` or pass CKPT=")


def evaluate(cfg: EvalConfig, progress: bool = True, env_factory: str = "sims.env:LiberoEnv") -> Path:
    """Run the evaluation; returns the results folder. `env_factory` ('module:Class') builds the
    environments in the workers (tests substitute one that fails on purpose)."""
    suite = get_suite(cfg.suite)
    if cfg.exec not in ("aggregate", "chunk"):
        raise ValueError(f"exec must be 'aggregate' or 'chunk', got {cfg.exec!r}")
    if not 1 <= cfg.episodes <= 50:
        raise ValueError(f"episodes must be in 1..50 (LIBERO's fixed init states), got {cfg.episodes}")
    if cfg.workers < 1:
        raise ValueError(f"workers must be >= 1, got {cfg.workers}")
    ckpt_path = Path(cfg.ckpt) if cfg.ckpt else find_ckpt(suite.name, cfg.artifacts)
    ckpt = load_checkpoint(ckpt_path)
    if ckpt.get("suite") != suite.name:
        raise ValueError(f"{ckpt_path} was trained on suite {ckpt.get('suite')!r}, not {suite.name!r}")
    trained = {t["name"] for t in ckpt["tasks"]}
    tasks = [t for t in parse_tasks(suite.name, cfg.tasks) if cfg.tasks not in ("all", "") or t.name in trained]
    missing = [t.name for t in tasks if t.name not in trained]
    if missing:
        raise ValueError(f"{ckpt_path}: the policy was not trained on task(s) {', '.join(missing)}; "
                         f"trained: {', '.join(sorted(trained))}")
    views = resolve_views(cfg.views, tasks[0].family)
    view_names = [v.name for v in views]
    device = torch.device("cuda" if cfg.device == "auto" and torch.cuda.is_available() else
                          ("cpu" if cfg.device == "auto" else cfg.device))
    max_steps = cfg.max_steps or suite.max_steps
    name = cfg.name or (f"{cfg.views.replace(',', '+').replace('=', '')}_{cfg.exec}_{cfg.episodes}ep")[:80]
    out = ckpt_path.parent / "eval" / name
    out.mkdir(parents=True, exist_ok=True)
    results_path = out / "eval.json"
    results = json.loads(results_path.read_text())["episodes"] if results_path.exists() else {}
    todo = [(t, v, e) for t in tasks for v in views for e in range(cfg.episodes)
            if episode_key(t.name, v.name, e) not in results]
    print(f"eval: {ckpt_path} -> {out}\n  {len(tasks)} tasks x {len(views)} views x {cfg.episodes} episodes, "
          f"{len(results)} already done, {len(todo)} to run, {cfg.workers} worker(s), model on {device}")
    policy = LivePolicy(ckpt, device, cfg.backbone)
    if cfg.sample or cfg.temperature != 1.0:
        if not hasattr(policy.model.head.cfg, "sample"):
            raise ValueError(f"sample/temperature apply to the VQ-BeT head; {ckpt_path} has head {policy.model.cfg.head!r}")
        if not cfg.temperature > 0:
            raise ValueError(f"temperature must be > 0, got {cfg.temperature}")
        policy.model.head.cfg.sample, policy.model.head.cfg.temperature = cfg.sample, cfg.temperature
    meta = {"suite": suite.name, "run": ckpt_path.parent.name, "ckpt": str(ckpt_path), "step": ckpt["step"],
            "exec": cfg.exec, "episodes": cfg.episodes, "max_steps": max_steps, "views": view_names,
            "random_weights": not policy.privileged and ckpt["backbone"]["weights"].startswith("random:"),
            "policy": policy.model.cfg.name, "head": policy.model.cfg.head, "config": asdict(cfg)}
    timing = {"sim": 0.0, "render": 0.0, "reset": 0.0, "backbone": 0.0, "policy": 0.0}
    if device.type == "cpu":  # leave the workers their cores: oversubscribed OpenMP threads spin and stall
        torch.set_num_threads(max(1, (os.cpu_count() or 1) - min(cfg.workers, len(todo) or 1)))
    n_steps = 0

    render = not policy.privileged or cfg.video   # the state control needs no images (10x faster steps)
    ctx = mp.get_context("spawn")
    workers = []
    for _ in range(min(cfg.workers, max(1, len(todo)))):
        inbox, outbox = ctx.Queue(), ctx.Queue()
        p = ctx.Process(target=_worker, args=(suite.name, max_steps, inbox, outbox, env_factory, render), daemon=True)
        p.start()
        workers.append({"proc": p, "inbox": inbox, "outbox": outbox, "job": None})
    bar = tqdm(total=len(todo), unit="ep", desc="eval", disable=not progress)
    queue_ = list(todo)
    succ = 0
    t_loop0 = time.perf_counter()

    def start(w) -> None:
        t, v, e = queue_.pop(0)
        w["job"] = {"task": t.name, "view": v.name, "episode": e, "t": 0, "agg": TemporalAggregator(policy.chunk),
                    "plan": [], "t0": time.perf_counter(), "frames": [] if cfg.video and e == 0 else None}
        w["inbox"].put(("reset", t.index, v, e))

    def finish(w, success: bool, reason: str | None, env_timing: dict | None) -> None:
        nonlocal succ
        j = w["job"]
        results[episode_key(j["task"], j["view"], j["episode"])] = {
            "task": j["task"], "view": j["view"], "episode": j["episode"], "success": bool(success),
            "steps": j["t"], "failure": None if success else (reason or "step limit"),
            "seconds": round(time.perf_counter() - j["t0"], 2)}
        if env_timing:
            for k in ("sim", "render", "reset"):
                timing[k] += env_timing.get(k, 0.0)
        succ += bool(success)
        _atomic_write(results_path, json.dumps({"meta": meta, "episodes": results}, indent=1))
        if j["frames"]:
            _write_video(out / "videos" / f"{j['task']}__{j['view']}.mp4", j["frames"])
        w["job"] = None
        bar.update(1)
        bar.set_postfix(success=f"{succ}/{bar.n}")

    try:
        for w in workers:
            if queue_:
                start(w)
        while any(w["job"] for w in workers):
            active = [w for w in workers if w["job"]]
            replies = [w["outbox"].get() for w in active]
            need, obs_list = [], []
            for w, (kind, obs, success, done, env_timing) in zip(active, replies):
                j = w["job"]
                if kind == "error":
                    finish(w, False, obs, env_timing)
                elif success or done:
                    finish(w, success, None if success else "step limit", env_timing)
                else:
                    if j["frames"] is not None:
                        j["frames"].append(obs["agentview"])
                    if j["plan"]:                          # EXEC=chunk: keep executing the open-loop chunk
                        w["inbox"].put(("step", j["plan"].pop(0)))
                        j["t"] += 1
                        continue
                    need.append(w)
                    obs_list.append(obs)
            if need:
                chunks = policy.act(obs_list, [w["job"]["task"] for w in need])
                for w, chunk in zip(need, chunks):
                    j = w["job"]
                    if cfg.exec == "chunk":
                        j["plan"] = list(chunk[1:])
                        action = chunk[0]
                    else:
                        action = j["agg"](j["t"], chunk)
                    w["inbox"].put(("step", np.clip(action, -1.0, 1.0)))
                    j["t"] += 1
                    n_steps += 1
            for w in workers:
                if w["job"] is None and queue_:
                    start(w)
    except KeyboardInterrupt:
        print(f"\ninterrupted: {len(results)} finished episodes kept in {results_path}")
        raise
    finally:
        bar.close()
        for w in workers:
            w["inbox"].put(None)
        for w in workers:
            w["proc"].join(timeout=30)
            if w["proc"].is_alive():
                w["proc"].terminate()
    wall = time.perf_counter() - t_loop0
    timing["backbone"], timing["policy"] = policy.timings["backbone"], policy.timings["policy"]
    steps_total = max(n_steps, 1)
    if todo:
        parts = ("sim", "render", "reset", "backbone", "policy")  # reset: env build + reset + settle, per step
        per_step = {k: timing[k] / steps_total for k in parts}
        per_step["wall per env step"] = wall * len(workers) / steps_total
        if len(workers) == 1:  # serial: whatever the components do not explain is the loop's own cost
            per_step["loop overhead"] = per_step["wall per env step"] - sum(per_step[k] for k in parts)
        meta["timing"] = per_step
        print("per-step time: " + ", ".join(f"{k} {1e3 * v:.1f} ms" for k, v in per_step.items()))
    _atomic_write(results_path, json.dumps({"meta": meta, "episodes": results}, indent=1))
    write_reports(out, results, [t.name for t in tasks], view_names, meta)
    print((out / "results.md").read_text())
    return out


def _write_video(path: Path, frames: list[np.ndarray], fps: int = 20) -> None:
    import cv2
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.mp4")
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for f in frames:
        vw.write(np.ascontiguousarray(f[..., ::-1]))
    vw.release()
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> None:
    cfg = parse(EvalConfig, argv, prog="make eval")
    print(evaluate(cfg) / "results.md")
