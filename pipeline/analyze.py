"""`make analyze SUITE=object CKPT=a.pt[,b.pt] VIEWS=original,unseen [FRAMES=200] [SEED=0] [REFERENCE=auto]`

How far does each policy's visual embedding move when the camera moves? FRAMES demo frames (seeded,
spread over the demos and over time within each) are re-rendered at every requested view from their
stored simulator states, embedded by every checkpoint's visual encoder (the per-view vector the trunk
receives: GeoAware's projector output, BAKU's and Evo-0's encoder output, for the agentview camera,
the one a view moves) and, as a reference, by the raw backbone (each layer's tokens mean-pooled).
Against the same frame at the training view (`original`): cosine similarity, unit-normalised L2 and
the invariance ratio (pipeline/stats.py `invariance`: 0 = the view does not move the embedding, 1 =
moving the camera moves it as far as changing the scene; a collapsed encoder gets no ratio).

Output: `$ARTIFACTS/analysis/<suite>/<name>/analysis.json`
(`{"runs": {<run>: {"views": {<view>: {"cosine", "cosine_ci", "l2", "l2_ci", "ratio", "ratio_ci", ..}}}}}`),
results.md, similarity.png (cosine per run and view with intervals) and tsne.png (t-SNE of each run's
embeddings coloured by view, one panel per run, as the paper's figure).
"""
from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from formats.demos import DemoFile, list_demo_files
from common.files import write_json, write_text
from sims.suites import Task, get_suite, parse_tasks
from sims.views import View, resolve_views

from .config import parse
from .paths import analysis_dir, demos_dir, relative
from .results import invariance_lines, plot_similarity, plot_tsne
from .stats import invariance


@dataclass
class AnalyzeConfig:
    """View invariance of visual embeddings: re-rendered demo frames embedded by each checkpoint."""
    suite: str = field(default="object", metadata={"help": "suite: spatial, object, goal, long, 90"})
    ckpt: str | None = field(default=None, metadata={"help": "checkpoints, comma-separated (vision policies: geoaware, baku, evo0)"})
    backbone: str | None = field(default=None, metadata={"help": "the backbone weights file the token checkpoints' features came from (a checkpoint records the weights' hash, not the path; as make eval's BACKBONE); default: built from the checkpoint (random weights) or vggt-1b from the hub cache"})
    reference: str = field(default="auto", metadata={"help": "raw-backbone reference: auto (the first token checkpoint's backbone), none, vggt-1b, vggt-tiny or a weights path"})
    layers: str | None = field(default=None, metadata={"help": "reference layers (default: the checkpoint's, else even4)"})
    data: str | None = field(default=None, metadata={"help": "folder of *_demo.hdf5 with simulator states (default $ARTIFACTS/demos/<suite>)"})
    tasks: str = field(default="all", metadata={"help": "task indices or names (default: the tasks every checkpoint was trained on)"})
    views: str = field(default="original,unseen", metadata={"help": "views or sets (original is always included: the reference)"})
    frames: int = field(default=200, metadata={"help": "demo frames to embed"})
    seed: int = field(default=0, metadata={"help": "frame selection and t-SNE seed"})
    tsne: bool = field(default=True, metadata={"help": "draw tsne.png (scikit-learn)"})
    batch: int = field(default=16, metadata={"help": "frames per forward pass"})
    device: str = field(default="auto", metadata={"help": "auto, cpu or cuda"})
    name: str | None = field(default=None, metadata={"help": "output folder name (default: from runs, views, frames, seed)"})
    artifacts: str | None = field(default=None, metadata={"help": "data root"})


@dataclass(frozen=True)
class Frame:
    task: Task
    file: Path
    demo: str
    t: int


@dataclass
class Rendered:
    """The frames at every view: agentview per view, the wrist (no view moves it) and proprio."""
    agentview: dict[str, np.ndarray]
    wrist: np.ndarray
    proprio: np.ndarray
    seconds: float            # rendering, scene builds excluded
    scene_seconds: float = 0.0   # building and resetting one scene per task

    def observations(self, view: str) -> list[dict]:
        return [{"agentview": a, "wrist": w, "proprio": p} for a, w, p in zip(self.agentview[view], self.wrist, self.proprio)]


# ---- frames -----------------------------------------------------------------------------------------
def select_frames(files: dict[str, Path], tasks: list[Task], n: int, seed: int) -> list[Frame]:
    """`n` frames spread over every demo of `tasks` (round-robin over a seeded shuffle of the demos)
    and over time within each demo (stratified: the k frames of a demo fall in k equal time bins)."""
    if n < 2:
        raise ValueError(f"frames must be >= 2 (the invariance ratio compares different frames), got {n}")
    from formats.lerobot import no_states_reason
    rng = np.random.default_rng(seed)
    demos = []
    for task in tasks:
        if reason := no_states_reason(files[task.name]):
            raise ValueError(f"{files[task.name]}: {reason}; analyze re-renders frames from simulator states "
                             f"(demos made by `make demos` have them)")
        with DemoFile(files[task.name]) as df:
            for key in df.keys:
                demos.append((task, files[task.name], key, df.length(key)))
    order = rng.permutation(len(demos))
    per_demo = np.bincount(np.arange(n) % len(demos), minlength=len(demos))
    frames = []
    for slot, d in enumerate(order):
        k = int(per_demo[slot])
        task, path, key, length = demos[d]
        if k == 0:
            continue
        k_eff = min(k, length)
        bins = (np.arange(k_eff) + rng.uniform(size=k_eff)) / k_eff
        frames += [Frame(task, path, key, int(t)) for t in np.floor(bins * length).astype(int)]
    return frames


def render_frames(suite: str, frames: list[Frame], views: list[View], progress: bool = True) -> Rendered:
    """Every frame at every view, rendered from its stored simulator state (one scene per task; LIBERO
    or CALVIN, sims/suites.py make_env)."""
    from sims.suites import make_env
    t0 = time.perf_counter()
    scene = 0.0
    agentview = {v.name: [None] * len(frames) for v in views}
    wrist, proprio = [None] * len(frames), [None] * len(frames)
    by_task: dict[str, list[int]] = defaultdict(list)
    for i, f in enumerate(frames):
        by_task[f.task.name].append(i)
    bar = tqdm(total=len(frames) * len(views), desc="render", unit="img", disable=not progress)
    for idx in by_task.values():
        task, path = frames[idx[0]].task, frames[idx[0]].file
        with DemoFile(path) as df:
            size = df.frame_shape(frames[idx[0]].demo)[0]
            states = {i: df.states(frames[i].demo)[frames[i].t] for i in idx}
        t_scene = time.perf_counter()
        with make_env(suite, task, image_size=size) as env:
            env.reset(0)
            scene += time.perf_counter() - t_scene
            for view in views:
                env.set_view(view)
                for i in idx:
                    if view.is_original:
                        obs = env.render_state(states[i])
                        agentview[view.name][i], wrist[i], proprio[i] = obs["agentview"], obs["wrist"], obs["proprio"]
                    else:
                        agentview[view.name][i] = env.render_camera(states[i])
                    bar.update()
    bar.close()
    return Rendered({k: np.stack(v) for k, v in agentview.items()}, np.stack(wrist), np.stack(proprio),
                    time.perf_counter() - t0 - scene, scene)


# ---- embeddings -------------------------------------------------------------------------------------
def batched(fn, n: int, batch: int) -> np.ndarray:
    return np.concatenate([fn(slice(i, min(n, i + batch))) for i in range(0, n, batch)])


def embed_policy(policy, rendered: Rendered, views: list[View], names: list[str], batch: int) -> dict[str, np.ndarray]:
    """{view: [N, D]}: the agentview's trunk input vector of a RolloutPolicy at each view."""
    from common.conventions import VIEW_ORDER
    a = VIEW_ORDER.index("agentview")     # the store's and the policy's view order
    out = {}
    for v in views:
        obs = rendered.observations(v.name)
        out[v.name] = batched(lambda s: policy.view_embeddings(obs[s], names[s])[:, a], len(obs), batch)
    return out


def embed_backbone(embedder, rendered: Rendered, views: list[View], batch: int) -> dict[int, dict[str, np.ndarray]]:
    """{layer: {view: [N, C]}}: the agentview's tokens mean-pooled, per stored layer."""
    from common.conventions import VIEW_ORDER
    a = VIEW_ORDER.index("agentview")
    per_view = {v.name: batched(lambda s: embedder(rendered.agentview[v.name][s], rendered.wrist[s])[:, a],
                                len(rendered.wrist), batch) for v in views}
    return {layer: {v: e[:, k] for v, e in per_view.items()} for k, layer in enumerate(embedder.layers)}


# ---- driver -----------------------------------------------------------------------------------------
def load_runs(cfg: AnalyzeConfig, suite: str) -> list[tuple[str, Path, dict]]:
    """(run name, checkpoint path, checkpoint) of every vision checkpoint; others are skipped with a note."""
    from policy.checkpoint import load_checkpoint
    runs, seen = [], set()
    for part in [p.strip() for p in (cfg.ckpt or "").split(",") if p.strip()]:
        path = Path(part)
        if not path.is_file():
            raise FileNotFoundError(f"checkpoint {path} does not exist")
        ckpt = load_checkpoint(path)
        if ckpt.get("suite") != suite:
            raise ValueError(f"{path} was trained on suite {ckpt.get('suite')!r}, not {suite!r}")
        if not {"tokens", "images"} & set(ckpt["inputs"]):
            print(f"analyze: {path} observes {ckpt['inputs'] or 'no image'}: no visual embedding, skipped "
                  f"(its outputs cannot depend on the camera at all)")
            continue
        name = path.parent.name if path.name == "last.pt" else path.stem
        while name in seen:
            name += "'"
        seen.add(name)
        runs.append((name, path, ckpt))
    return runs


def common_tasks(cfg: AnalyzeConfig, suite: str, runs: list, files: dict[str, Path], data: Path) -> list[Task]:
    tasks = parse_tasks(suite, cfg.tasks)
    explicit = cfg.tasks not in ("all", "", None)
    for name, path, ckpt in runs:
        trained = {t["name"] for t in ckpt["tasks"]}
        if explicit and (missing := [t.name for t in tasks if t.name not in trained]):
            raise ValueError(f"{path}: the policy was not trained on task(s) {', '.join(missing)}")
        tasks = [t for t in tasks if t.name in trained]
    if explicit and (missing := [t.name for t in tasks if t.name not in files]):
        raise FileNotFoundError(f"{data}: no demo file for task(s) {', '.join(missing)}")
    tasks = [t for t in tasks if t.name in files]
    if not tasks:
        raise FileNotFoundError(f"{data}: no demo file of a task every checkpoint was trained on "
                                f"(files: {', '.join(sorted(files)) or 'none'})")
    return tasks


def reference_embedder(cfg: AnalyzeConfig, runs: list, device):
    """The raw backbone (BackboneEmbedder) for the reference rows, or None."""
    from policy.rollout import BackboneEmbedder
    from policy.preprocess import BACKBONE_IMAGE_SIZE
    if cfg.reference == "none":
        return None
    if cfg.reference == "auto":
        token_runs = [c for _, _, c in runs if "tokens" in c["inputs"]]
        if not token_runs:
            print("analyze: no checkpoint observes backbone tokens; no raw-backbone reference (REFERENCE=vggt-1b adds one)")
            return None
        from policy.backbones import backbone_from_fingerprint
        ck = token_runs[0]
        return BackboneEmbedder(backbone_from_fingerprint(ck["backbone"], ck["layers"], source=cfg.backbone, device=device),
                                ck["image_size"], device)
    return BackboneEmbedder.from_source(cfg.reference, cfg.layers, BACKBONE_IMAGE_SIZE, device)


def analyze(cfg: AnalyzeConfig, progress: bool = True) -> Path:
    from policy.backbones import weights_tag
    from policy.checkpoint import uses_random_backbone
    from policy.device import select_device
    from policy.rollout import RolloutPolicy
    suite = get_suite(cfg.suite).name
    if cfg.batch < 1:
        raise ValueError(f"batch must be >= 1, got {cfg.batch}")
    runs = load_runs(cfg, suite)
    if not runs and cfg.reference in ("auto", "none"):
        raise ValueError("nothing to analyze: give CKPT=<vision checkpoints> and / or REFERENCE=<backbone> "
                         "(vggt-1b, vggt-tiny or a weights path)")
    data = Path(cfg.data) if cfg.data else demos_dir(suite, cfg.artifacts)
    files = {f.name[: -len("_demo.hdf5")]: f for f in list_demo_files(data)}
    tasks = common_tasks(cfg, suite, runs, files, data)
    views = resolve_views(cfg.views, tasks[0].family)
    if not any(v.is_original for v in views):
        views = [View("original"), *views]
    views = sorted(views, key=lambda v: not v.is_original)        # the reference view first
    device = select_device(cfg.device)
    frames = select_frames(files, tasks, cfg.frames, cfg.seed)
    print(f"analyze: {len(frames)} frames of {len(tasks)} task(s) x {len(views)} views ({', '.join(v.name for v in views)}), "
          f"{len(runs)} checkpoint(s), reference {cfg.reference}")
    rendered = render_frames(suite, frames, views, progress)
    names = [f.task.name for f in frames]

    embeddings: dict[str, dict[str, np.ndarray]] = {}
    info: dict[str, dict] = {}
    embed_seconds: dict[str, float] = {}
    random_weights = False
    for name, path, ckpt in runs:
        t0 = time.perf_counter()
        policy = RolloutPolicy(ckpt, device, cfg.backbone if "tokens" in ckpt["inputs"] else None)
        embeddings[name] = embed_policy(policy, rendered, views, names, cfg.batch)
        embed_seconds[name] = time.perf_counter() - t0
        random_weights |= uses_random_backbone(ckpt)
        info[name] = {"kind": "policy", "ckpt": relative(path, cfg.artifacts), "policy": ckpt["policy_config"]["name"],
                      "head": ckpt["policy_config"]["head"], "step": ckpt["step"], "inputs": ckpt["inputs"],
                      "random_weights": uses_random_backbone(ckpt),
                      "backbone": ckpt["backbone"]["weights"] if "tokens" in ckpt["inputs"] else None}
    embedder = reference_embedder(cfg, runs, device)
    if embedder is not None:
        t0 = time.perf_counter()
        tag = weights_tag(embedder.weights_id)
        for layer, per_view in embed_backbone(embedder, rendered, views, cfg.batch).items():
            name = f"backbone:{tag}:layer{layer}"
            embeddings[name] = per_view
            info[name] = {"kind": "backbone", "weights": embedder.weights_id, "layer": layer,
                          "random_weights": embedder.weights_id.startswith("random:")}
        embed_seconds["backbone"] = time.perf_counter() - t0
        random_weights |= embedder.weights_id.startswith("random:")

    reference = views[0].name
    result = {"runs": {}, "meta": {
        "suite": suite, "frames": len(frames), "tasks": [t.name for t in tasks], "views": [v.name for v in views],
        "reference_view": reference, "seed": cfg.seed, "random_weights": random_weights,
        "frame_index": [[f.task.name, f.demo, f.t] for f in frames], "config": asdict(cfg),
        "timing": {"render_s_per_frame_view": rendered.seconds / (len(frames) * len(views)),
                   "scene_build_s": rendered.scene_seconds,
                   "embed_s_per_frame_view": {k: s / (len(frames) * len(views)) for k, s in embed_seconds.items()}}}}
    for name, per_view in embeddings.items():
        result["runs"][name] = {**info[name], "views": {
            v.name: invariance(per_view[reference], per_view[v.name], seed=cfg.seed) for v in views}}

    out = analysis_dir(suite, cfg.name or default_name(cfg, runs, views), cfg.artifacts)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "analysis.json", result)
    lines = invariance_lines(result)
    write_text(out / "results.md", "\n".join(lines) + "\n")
    plot_similarity(out / "similarity.png", result)
    if cfg.tsne:
        plot_tsne(out / "tsne.png", embeddings, [v.name for v in views], cfg.seed)
    print("\n".join(lines))
    t = result["meta"]["timing"]
    print(f"cost per frame and view: render {1e3 * t['render_s_per_frame_view']:.1f} ms, embed "
          + ", ".join(f"{k} {1e3 * s:.1f} ms" for k, s in t["embed_s_per_frame_view"].items()))
    return out


def default_name(cfg: AnalyzeConfig, runs: list, views: list[View]) -> str:
    who = "+".join(n for n, _, _ in runs) or "backbone"
    return f"{who}_{'+'.join(v.name for v in views)}_{cfg.frames}f_s{cfg.seed}"[:120].replace("/", "-")


def main(argv: list[str] | None = None) -> None:
    cfg = parse(AnalyzeConfig, argv, prog="make analyze")
    print(analyze(cfg) / "analysis.json")
