"""`make eval SUITE=object [CKPT=..] VIEWS=original|unseen|all|sweep|<list> [TASKS=0,3] [EPISODES=10] [WORKERS=2] [VIDEO=1] [EXEC=aggregate|chunk|first]`

Rollouts in the suite's simulator (LIBERO, or CALVIN env D for SUITE=calvin) with the policy's inputs
computed live (policy/rollout.py: the backbone for a vision policy). For each task x view x episode
(LIBERO's fixed init states 0..EPISODES-1; PLACEMENT=sampled|wide and CALVIN: the seeded scenes from 100000 on,
disjoint from the demos', unless HELD_OUT=0):
reset, apply the view, settle, then query the policy every step, executing the temporal aggregate of
all chunk predictions for the current step (weights exp(-0.01 i), i = 0 the oldest; BAKU) or, with
EXEC=chunk, whole chunks open loop (EXEC=first: each step the newest chunk's first action), until
success or the suite's step limit (CALVIN: 360).

Parallel: WORKERS simulator processes (sims/pool.py) step their episodes; the model runs in this
process (on the GPU when there is one), one query per episode as soon as its worker has replied, so no
worker waits for the slowest one and an episode's actions never depend on which others were ready. Results go to `<run>/eval/<name>/`: eval.json (atomic, after every
episode; a rerun skips finished episodes), results.md, bars.png, sweep.png (for sweeps),
videos/*.mp4 (VIDEO=1). A rerun of a finished evaluation (the same request on the same checkpoint
file, every episode done) says so and stops before torch is imported.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
from tqdm import tqdm

from policy.checkpoint import load_checkpoint, uses_random_backbone
from common.conventions import EVAL_SEED_START, VIEW_ORDER
from common.files import atomic_path, file_stats, write_json
from sims.pool import EnvSpec, SimPool, reset_episode, step_episode
from sims.suites import (N_FIXED_INIT_STATES, Task, check_placement as check_suite_placement, default_placement,
                         Simulator, Suite, get_suite, parse_tasks, simulator)
from sims.threads import torch_threads
from sims.views import View, resolve_views

from .config import parse
from .paths import eval_dir, find_ckpt, relative
from .results import success_summary, write_reports

TIMING_PARTS = ("sim", "render", "reset", "backbone", "policy")   # reset: env build + reset + settle
# Options that do not change an evaluation's episodes: a finished one is complete whatever they are.
RERUN_FREE = ("ckpt", "workers", "device", "artifacts")


@dataclass
class EvalConfig:
    """Evaluate a trained policy in its simulator (LIBERO or CALVIN) on the training view and unseen views."""
    suite: str = field(default="object", metadata={"help": "suite: spatial, object, goal, long, 90, calvin"})
    ckpt: str | None = field(default=None, metadata={"help": "checkpoint (default: the newest run of the suite)"})
    views: str = field(default="original", metadata={"help": "original, unseen, all, sweep, adapt3r, or a list"})
    tasks: str = field(default="all", metadata={"help": "task indices or names (must be tasks the policy was trained on)"})
    episodes: Optional[int] = field(default=None, metadata={"help": f"episodes per task and view (default: LIBERO 10, init states 0..N-1, max {N_FIXED_INIT_STATES}; CALVIN 50)"})
    max_steps: int | None = field(default=None, metadata={"help": "step limit (default: the suite's convention)"})
    workers: int = field(default=2, metadata={"help": "environment worker processes"})
    exec: str = field(default="aggregate", metadata={"help": "aggregate (temporal aggregation), chunk (open loop) or first (each step the newest chunk's first action)"})
    video: bool = field(default=False, metadata={"help": "MP4 of the first episode per task and view"})
    sample: bool = field(default=False, metadata={"help": "VQ-BeT head: sample the codes (default: argmax)"})
    temperature: float = field(default=1.0, metadata={"help": "VQ-BeT head: softmax temperature when sampling"})
    placement: str | None = field(default=None, metadata={"help": "initial scenes: fixed (LIBERO's init states; its default), sampled (LIBERO's sampler), wide (widened regions); sims/libero/placement.py; CALVIN: seeded (its default) or wide (the task's fixture anywhere in its travel; sims/calvin/env.py)"})
    first: Optional[int] = field(default=None, metadata={"help": f"first init state (fixed) or placement seed (default: 0 for fixed, {EVAL_SEED_START} for sampled/wide, disjoint from demo seeds)"})
    held_out: bool = field(default=True, metadata={"help": "seeded placements (sampled, wide): refuse a seed a training demo started from (default); 0 allows them: `--first 0 --held-out 0` replays the training demos' own placements, a fit diagnostic the results and `make report` label as such (never pooled with held-out episodes)"})
    ablate: str = field(default="", metadata={"help": "zero:agentview, zero:wrist, shuffle:agentview or shuffle:wrist (a camera's tokens zeroed or taken from another episode)"})
    backbone: str | None = field(default=None, metadata={"help": "checkpoint path of the real backbone weights (default: vggt-1b from the hub cache)"})
    device: str = field(default="auto", metadata={"help": "auto, cpu or cuda (the model's device)"})
    name: str | None = field(default=None, metadata={"help": "results folder name under <run>/eval (default: from views and exec)"})
    artifacts: str | None = field(default=None, metadata={"help": "data root"})


@dataclass(frozen=True)
class Episode:
    task: Task
    view: View
    index: int          # fixed init state, or placement seed (sampled / wide)

    @property
    def key(self) -> str:
        return episode_key(self.task.name, self.view.name, self.index)


@dataclass
class Running:
    """An episode in progress on a worker."""
    episode: Episode
    policy: "EpisodePolicy"
    t0: float
    frames: list | None
    t: int = 0
    timings: dict = field(default_factory=dict)


def episode_key(task: str, view: str, episode: int) -> str:
    return f"{task}|{view}|{episode}"


# ---- setup ----------------------------------------------------------------------------------------
def resolved(cfg: EvalConfig) -> EvalConfig:
    """The config with the suite's defaults filled in (placement, episodes)."""
    import dataclasses
    sim = simulator(cfg.suite)
    return dataclasses.replace(cfg, placement=default_placement(cfg.suite, cfg.placement),
                               episodes=sim.eval_episodes if cfg.episodes is None else cfg.episodes)


def check_exec(cfg: EvalConfig) -> None:
    from policy.rollout import EpisodeActor
    if cfg.exec not in EpisodeActor.MODES:
        raise ValueError(f"exec must be one of {', '.join(EpisodeActor.MODES)}, got {cfg.exec!r}")


def check_config(cfg: EvalConfig) -> None:
    """The request's own checks (the exec mode: check_exec, which imports the rollout policy)."""
    check_suite_placement(cfg.suite, cfg.placement)
    if cfg.placement == "fixed" and not (0 <= first_index(cfg) and first_index(cfg) + cfg.episodes <= N_FIXED_INIT_STATES):
        raise ValueError(f"episodes must be in 1..{N_FIXED_INIT_STATES} (LIBERO's fixed init states) starting at "
                         f"--first {first_index(cfg)}, got {cfg.episodes}")
    if cfg.episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {cfg.episodes}")
    if not cfg.held_out and cfg.placement == "fixed":
        raise ValueError("--held-out 0 applies to seeded placements (sampled, wide; CALVIN's seeded, wide); fixed "
                         "init states are LIBERO's 50, which the demos share: they are never held out")
    if cfg.workers < 1:
        raise ValueError(f"workers must be >= 1, got {cfg.workers}")
    if cfg.ablate:   # the name, before anything loads (whether the policy can be ablated: RolloutPolicy)
        from policy.rollout import ablation_names
        if cfg.ablate not in ablation_names(VIEW_ORDER):
            raise ValueError(f"unknown ablation {cfg.ablate!r}; valid: {', '.join(ablation_names(VIEW_ORDER))} (or none)")


def first_index(cfg: EvalConfig) -> int:
    return cfg.first if cfg.first is not None else (0 if cfg.placement == "fixed" else EVAL_SEED_START)


def episode_indices(cfg: EvalConfig) -> range:
    return range(first_index(cfg), first_index(cfg) + cfg.episodes)


def finished(cfg: EvalConfig, ckpt_path: Path, out: Path) -> dict | None:
    """eval.json's content when an earlier call with this request (up to RERUN_FREE) on this very
    checkpoint file (path, size, mtime) ran every episode and wrote its reports; else None. No torch."""
    try:
        data = json.loads((out / "eval.json").read_text())
        meta, episodes = data["meta"], data["episodes"]
        request = lambda config: {k: v for k, v in config.items() if k not in RERUN_FREE}  # noqa: E731
        # an option added after the file was written counts at its default (older evaluations stay complete)
        recorded = {**asdict(EvalConfig()), **meta["config"]}
        same = (meta.get("complete") is True and meta["ckpt"] in (str(ckpt_path), relative(ckpt_path, cfg.artifacts))
                and meta["ckpt_stats"] == file_stats(ckpt_path) and request(recorded) == request(asdict(cfg)))
        planned = [episode_key(t, v, e) for t in meta["tasks"] for v in meta["views"] for e in episode_indices(cfg)]
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None
    return data if same and all(k in episodes for k in planned) and (out / "results.md").is_file() else None


def check_held_out(cfg: EvalConfig, ckpt: dict, tasks: list[Task]) -> str:
    """Refuse evaluation seeds that a training demo of the same placement started from; returns the
    sentence the report prints about where episodes start."""
    first, last = first_index(cfg), first_index(cfg) + cfg.episodes - 1
    if cfg.placement == "fixed":
        return (f"init states {first}..{last} of LIBERO's {N_FIXED_INIT_STATES} fixed ones; demos made on fixed "
                f"placements start from the same {N_FIXED_INIT_STATES}, so these episodes may start where a training demo started")
    names = {t.name for t in tasks}
    reused = []
    for t in ckpt["tasks"]:
        seeds = set(t.get("placement_seeds") or [])   # any placement's seeds: never reuse a demo's seed
        clash = sorted(seeds & set(range(first, last + 1))) if t["name"] in names else []
        if t["name"] in names:
            reused.append(f"{t['name']} {len(clash)}")
        if clash and cfg.held_out:
            raise ValueError(f"evaluation seeds {first}..{last} ({cfg.placement}) include {len(clash)} seed(s) a training "
                             f"demo of {t['name']} started from (first: {clash[0]}); choose --first above {max(seeds)}")
    if not cfg.held_out:
        return (f"{cfg.placement} placements, seeds {first}..{last}, NOT held out (--held-out 0; a fit diagnostic, not a "
                f"generalisation result): seeds a training demo started from, per task: {', '.join(reused)} of {cfg.episodes}")
    return (f"{cfg.placement} placements, seeds {first}..{last}, disjoint from every training demo's placement seed: "
            f"no episode starts where a training demo started")

def trained_tasks(cfg: EvalConfig, suite: Suite, sim: Simulator, ckpt: dict, ckpt_path: Path) -> list[Task]:
    """The requested tasks of `suite` (default: every task the policy was trained on); refuses untrained
    ones, and a policy of another simulator than `sim` (LIBERO on CALVIN or the reverse) in one line."""
    trained_on = ckpt.get("suite")
    try:
        theirs = simulator(trained_on)
    except ValueError:
        theirs = None
    if theirs is not None and theirs.name != sim.name:
        raise ValueError(f"{ckpt_path} is a {theirs.title} policy (suite {trained_on!r}); it cannot run in {sim.title} "
                         f"(SUITE={suite.name}): other robot, cameras and action space; pass a checkpoint trained on "
                         f"SUITE={suite.name} (make train SUITE={suite.name}) or SUITE={trained_on}")
    if trained_on != suite.name:
        raise ValueError(f"{ckpt_path} was trained on suite {ckpt.get('suite')!r}, not {suite.name!r}")
    trained = {t["name"] for t in ckpt["tasks"]}
    tasks = [t for t in parse_tasks(suite, cfg.tasks) if cfg.tasks not in ("all", "") or t.name in trained]
    missing = [t.name for t in tasks if t.name not in trained]
    if missing:
        raise ValueError(f"{ckpt_path}: the policy was not trained on task(s) {', '.join(missing)}; "
                         f"trained: {', '.join(sorted(trained))}")
    return tasks


def eval_views(cfg: EvalConfig, ckpt: dict, tasks: list[Task]) -> tuple[list[View], bool]:
    """(the views to run, whether the policy is view-independent and evaluated on the first only)."""
    views = resolve_views(cfg.views, tasks[0].family)
    blind_to_views = not set(ckpt["inputs"]) & {"tokens", "images"}
    if blind_to_views and not cfg.video:   # it renders nothing: every view would repeat the same episodes
        print(f"eval: the policy observes {ckpt['inputs'] or 'no image'}: view-independent, evaluated once (views "
              f"{', '.join(v.name for v in views)} would repeat the same episodes)")
        return views[:1], True
    return views, False


def make_policy(cfg: EvalConfig, ckpt: dict, ckpt_path: Path, device):
    """The RolloutPolicy (policy/rollout.py) of the checkpoint on `device`, with the sampling options."""
    from policy.rollout import RolloutPolicy
    policy = RolloutPolicy(ckpt, device, cfg.backbone, cfg.ablate or None)
    if cfg.sample or cfg.temperature != 1.0:
        if not hasattr(policy.model.head.cfg, "sample"):
            raise ValueError(f"sample/temperature apply to the VQ-BeT head; {ckpt_path} has head {policy.model.cfg.head!r}")
        if not cfg.temperature > 0:
            raise ValueError(f"temperature must be > 0, got {cfg.temperature}")
        policy.model.head.cfg.sample, policy.model.head.cfg.temperature = cfg.sample, cfg.temperature
    return policy


def default_name(cfg: EvalConfig) -> str:
    plain = cfg.placement == "fixed" or (cfg.placement == simulator(cfg.suite).placement and cfg.first is None)
    place = "" if plain else f"_{cfg.placement}{first_index(cfg)}" + ("" if cfg.held_out else "_fit")
    ablate = f"_ablate-{cfg.ablate.replace(':', '-')}" if cfg.ablate else ""
    return f"{cfg.views.replace(',', '+').replace('=', '')}_{cfg.exec}_{cfg.episodes}ep{place}{ablate}"[:100]


# ---- the rollout loop -----------------------------------------------------------------------------
class Rollouts:
    """Drives a SimPool: resets, one policy query per ready episode, per-episode action selection, recording."""

    def __init__(self, cfg: EvalConfig, policy, spec_of, record, progress: bool):
        self.cfg, self.policy, self.spec_of, self.record = cfg, policy, spec_of, record
        self.progress = progress
        self.steps = 0          # policy-chosen environment steps

    def start(self, pool: SimPool, w: int, ep: Episode, running: dict) -> None:
        from policy.rollout import EpisodePolicy
        frames = [] if self.cfg.video and ep.index == first_index(self.cfg) else None   # the run's first episode
        running[w] = Running(ep, EpisodePolicy(self.policy, self.cfg.exec), time.perf_counter(), frames)
        pool.send(w, reset_episode, self.spec_of(ep.task), ep.view, ep.index, self.cfg.placement)

    def run(self, todo: list[Episode], workers: int) -> None:
        queue = list(todo)
        bar = tqdm(total=len(todo), unit="ep", desc="eval", disable=not self.progress)
        wins = 0
        with SimPool(min(workers, len(todo))) as pool:
            running: dict[int, Running] = {}
            for w in range(pool.size):
                self.start(pool, w, queue.pop(0), running)
            while running:
                finished = self.round(pool, running)
                for w, (success, reason) in finished.items():
                    self.record(running.pop(w), success, reason)
                    wins += success
                    bar.update(1)
                    bar.set_postfix(success=f"{wins}/{bar.n}")
                    if queue:
                        self.start(pool, w, queue.pop(0), running)
        bar.close()

    def round(self, pool: SimPool, running: dict[int, Running]) -> dict[int, tuple[bool, str | None]]:
        """The replies of the running workers that have one (at least one, waiting if none has: no worker
        waits for the slowest one); returns the episodes that ended {worker: (success, reason)}."""
        finished = {}
        for w in pool.ready(running):
            kind, payload = pool.recv(w)
            r = running[w]
            if kind == "error":
                finished[w] = (False, payload)
                continue
            obs, success, done, r.timings = payload
            if success or done:
                finished[w] = (success, None if success else "step limit")
                continue
            if r.frames is not None:
                r.frames.append(obs["agentview"])
            # One query per episode, sent as soon as it is computed: an episode's actions never depend on
            # which others happened to be ready with it (batch composition changes float rounding), so a
            # rerun reproduces every episode whatever the timing, and its worker starts the step at once.
            # The episode's EpisodePolicy (policy/rollout.py) is the library's select_action.
            queries = r.policy.queries
            pool.send(w, step_episode, r.policy.act(obs, r.episode.task.name, r.episode.index))
            r.t += 1
            self.steps += r.policy.queries - queries
        return finished


# ---- driver ---------------------------------------------------------------------------------------
def evaluate(cfg: EvalConfig, progress: bool = True, env_factory: str | None = None) -> Path:
    """Run the evaluation; returns the results folder. `env_factory` ('module:Class') builds the
    environments in the workers (tests substitute one that fails on purpose)."""
    suite = get_suite(cfg.suite)     # resolved once: the suite and its simulator go down as objects
    sim = simulator(suite)
    cfg = resolved(cfg)
    check_config(cfg)
    ckpt_path = Path(cfg.ckpt) if cfg.ckpt else find_ckpt(suite.name, cfg.artifacts)
    out = eval_dir(ckpt_path.parent, cfg.name or default_name(cfg))
    results_path = out / "eval.json"
    if finished(cfg, ckpt_path, out) is not None:
        print(f"eval: {results_path} is complete for this request and checkpoint; nothing to do")
        print((out / "results.md").read_text())
        return out
    check_exec(cfg)
    ckpt = load_checkpoint(ckpt_path)
    tasks = trained_tasks(cfg, suite, sim, ckpt, ckpt_path)
    starts = check_held_out(cfg, ckpt, tasks)
    views, view_independent = eval_views(cfg, ckpt, tasks)
    from policy.device import select_device
    from policy.trunk_policy import PolicyConfig
    device = select_device(cfg.device)
    max_steps = cfg.max_steps or suite.max_steps
    out.mkdir(parents=True, exist_ok=True)
    results = json.loads(results_path.read_text())["episodes"] if results_path.exists() else {}
    todo = [Episode(t, v, e) for t in tasks for v in views for e in episode_indices(cfg)
            if episode_key(t.name, v.name, e) not in results]
    print(f"eval: {ckpt_path} -> {out}\n  {len(tasks)} tasks x {len(views)} views x {cfg.episodes} episodes, "
          f"{len(results)} already done, {len(todo)} to run, {cfg.workers} worker(s), model on {device}")
    pcfg = PolicyConfig.from_dict(ckpt["policy_config"])
    # paths relative to the data root (ARTIFACTS) where they lie under it: eval.json moves with the root
    config = {**asdict(cfg), "ckpt": relative(ckpt_path, cfg.artifacts)}
    meta = {"suite": suite.name, "run": ckpt_path.parent.name, "ckpt": relative(ckpt_path, cfg.artifacts), "step": ckpt["step"],
            "exec": cfg.exec, "episodes": cfg.episodes, "max_steps": max_steps, "views": [v.name for v in views],
            "random_weights": uses_random_backbone(ckpt), "policy": pcfg.name,
            "head": pcfg.head, "inputs": ckpt["inputs"], "placement": cfg.placement,
            "first": first_index(cfg), "starts": starts, "held_out": cfg.held_out, "view_independent": view_independent,
            "ablate": cfg.ablate or None, "config": config,
            "layers": list(ckpt["layers"]) if "tokens" in ckpt["inputs"] else None,
            "backbone": ckpt["backbone"]["weights"] if "tokens" in ckpt["inputs"] else None,
            "tasks": [t.name for t in tasks], "ckpt_stats": file_stats(ckpt_path)}
    if todo:   # the policy (and its backbone) is built only when there are episodes to run
        policy = make_policy(cfg, ckpt, ckpt_path, device)
        # the camera resolution the training demos were recorded at (the live frames go through the same resize)
        size = ckpt.get("store_fingerprint", {}).get("source_image_size") or sim.render_size
        render = policy.needs_images or cfg.video   # the state control needs no images (10x faster steps)
        options = policy.env_options(cfg.video)   # the oracle backbone's geometry (sims/geometry.py)
        spec_of = lambda task: EnvSpec(suite.name, task.index, image_size=size, render=render,  # noqa: E731
                                       max_steps=max_steps, factory=env_factory, options=options)
        meta["timing"] = run_episodes(cfg, policy, todo, spec_of, out, results, meta, progress, device)
    meta["complete"] = True   # written after the reports: a rerun trusts a complete eval.json
    write_reports(out, results, [t.name for t in tasks], meta["views"], meta)
    write_json(results_path, {"meta": meta, "summary": success_summary(results, meta["tasks"], meta["views"]),
                              "episodes": results})
    print((out / "results.md").read_text())
    return out


def run_episodes(cfg: EvalConfig, policy, todo: list[Episode], spec_of, out: Path, results: dict, meta: dict,
                 progress: bool, device) -> dict:
    """Run `todo` on a SimPool, recording each finished episode into `results` and eval.json at once;
    returns the per-step time breakdown."""
    timing = dict.fromkeys(TIMING_PARTS, 0.0)
    results_path = out / "eval.json"

    def record(r: Running, success: bool, reason: str | None) -> None:
        ep = r.episode
        results[ep.key] = {"task": ep.task.name, "view": ep.view.name, "episode": ep.index, "success": bool(success),
                           "steps": r.t, "failure": None if success else (reason or "step limit"),
                           "seconds": round(time.perf_counter() - r.t0, 2)}
        for k in ("sim", "render", "reset"):
            timing[k] += r.timings.get(k, 0.0)
        write_json(results_path, {"meta": meta, "episodes": results})
        if r.frames:
            write_video(out / "videos" / f"{ep.task.name}__{ep.view.name}.mp4", r.frames)

    workers = min(cfg.workers, len(todo))
    # on the CPU, leave the workers their cores: oversubscribed OpenMP threads spin and stall
    threads = max(1, (os.cpu_count() or 1) - workers) if device.type == "cpu" else None
    loop = Rollouts(cfg, policy, spec_of, record, progress)
    t0 = time.perf_counter()
    with torch_threads(threads):
        try:
            loop.run(todo, cfg.workers)
        except KeyboardInterrupt:
            print(f"\ninterrupted: {len(results)} finished episodes kept in {results_path}")
            raise
    per_step = step_breakdown(timing, policy.timings, loop.steps, time.perf_counter() - t0, workers)
    print("per-step time: " + ", ".join(f"{k} {1e3 * v:.1f} ms" for k, v in per_step.items()))
    return per_step


def step_breakdown(env_timing: dict, policy_timing: dict, steps: int, wall: float, workers: int) -> dict:
    """Seconds per environment step of each part, and the wall time per step."""
    total = {**env_timing, "backbone": policy_timing["backbone"], "policy": policy_timing["policy"]}
    per_step = {k: total[k] / max(steps, 1) for k in TIMING_PARTS}
    per_step["wall per env step"] = wall * workers / max(steps, 1)
    if workers == 1:  # serial: whatever the components do not explain is the loop's own cost
        per_step["loop overhead"] = per_step["wall per env step"] - sum(per_step[k] for k in TIMING_PARTS)
    return per_step


def write_video(path: Path, frames: list[np.ndarray], fps: int = 20) -> None:
    """An H.264 (yuv420p) MP4 through PyAV, which browsers and GitHub previews play (odd sizes padded by a
    pixel: yuv420p needs even ones); written under a temp name, then renamed."""
    import av
    h, w = frames[0].shape[:2]
    H, W = h + h % 2, w + w % 2
    with atomic_path(path) as tmp:
        with av.open(str(tmp), "w", format="mp4") as container:
            stream = container.add_stream("libx264", rate=fps)
            stream.height, stream.width, stream.pix_fmt = H, W, "yuv420p"
            stream.options = {"crf": "23", "preset": "veryfast"}
            for f in frames:
                f = np.pad(f, ((0, H - h), (0, W - w), (0, 0)), mode="edge") if (H, W) != (h, w) else f
                for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")):
                    container.mux(packet)
            for packet in stream.encode():
                container.mux(packet)


def main(argv: list[str] | None = None) -> None:
    cfg = parse(EvalConfig, argv, prog="make eval")
    print(evaluate(cfg) / "results.md")
