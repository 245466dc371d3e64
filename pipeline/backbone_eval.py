"""`make backbone-eval BACKBONE=<run folder or aggregator file> [VIEWS=..] [N=..]`: what a pretrained backbone
knows of geometry, on scenes and cameras it never saw.

Held-out data (rendered once into $ARTIFACTS/pretrain/eval_sets/, atomic per scene, at the pretraining data's image
size: eval_sets_<size>px/ when it is not 126 px): the learning check's
two tasks (object 0 and 1, kept out of the pretraining sets) at N wide placements each; each scene a set
of 4 views: the agentview at `original`, the wrist camera, and two of the named evaluation views VIEWS
(default unseen_left, unseen_right, unseen_high, in turn), which no pretraining camera comes within 10
degrees of. Measured, beside (a) the same architecture at random init (its heads trained on the frozen
random aggregator: `make pretrain-backbone FREEZE_AGGREGATOR=1 NAME=<name>-random-init`; without that
run the untrained heads are reported, and say so) and (b) the trivial predictor (the training sets'
mean depth map per view slot, mean relative camera, the commonest class per patch):

    depth_absrel, depth_delta1     frames of every view, scene units (VGGT's normalisation of the truth)
    rot_err_deg, trans_err         cameras 1..3 relative to the first
    seg_acc, seg_acc_objects       patch class (majority) accuracy; over object patches
    layout_cm, layout_cm_objects   a run with the layout head (LAYOUT_WEIGHT > 0): its own centroid error on the
                                   held-out sets (cm; every present class, the objects'), beside the trivial row's
                                   (each class's mean centroid of the pretraining sets)
    token_point_cm,                a run with the token point head (TOKEN_POINT_WEIGHT > 0): its own per-patch error
    token_layout_cm_objects[_true_share]  on the held-out sets (cm), and each object's centroid per view read from its
                                   pooled output (divided by the segmentation head's class shares, or by the true
                                   ones), beside the trivial row's (the all-zero guess; each class's mean centroid)
    probe_err_cm                   the projector-shaped probe (policy/backbones/probe.py) on the frozen
                                   tokens of the policy's two views, regressing the target's table (x, y),
                                   trained on 2/3 of the scenes, error on the rest; also for the oracle
writes backbone_eval.json and backbone_eval.png (input / true depth / predicted depth) in the run folder
(or OUT=). A run pretrained on CALVIN sets (`make pretrain-data SUITES=calvin`; known by its classes) is
measured the same way on the CALVIN learning check's tasks (open_drawer, move_slider_left) at wide placements,
in eval_sets_calvin/, its probe regressing the task's fixture link (the drawer, the slider).
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.files import atomic_path, write_json

from .config import parse
from .paths import artifacts_root, relative
from .pretrain import HELD_OUT, HELD_OUT_CALVIN, SIZE, data_dir, data_family, held_out_indices, parse_held_out

DEFAULT_VIEWS = "unseen_left,unseen_right,unseen_high"


@dataclass
class BackboneEvalConfig:
    """Depth, camera, segmentation and probe errors of a pretrained backbone on held-out scenes and views."""
    backbone: str = field(default="", metadata={"help": "a make pretrain-backbone folder, or its aggregator.safetensors"})
    views: str = field(default=DEFAULT_VIEWS, metadata={"help": "held-out named views, used two per scene in turn"})
    held_out: str | None = field(default=None, metadata={"help": f"held-out tasks, suite:i,j (default: the learning check's, {HELD_OUT}; for a backbone pretrained on CALVIN sets {HELD_OUT_CALVIN})"})
    n: int = field(default=40, metadata={"help": "wide placements per held-out task"})
    first: int = field(default=100000, metadata={"help": "first placement seed"})
    random_init: str | None = field(default=None, metadata={"help": "heads-only run on the frozen random init (default <folder>-random-init beside it)"})
    data: str | None = field(default=None, metadata={"help": "the pretraining sets (for the trivial predictor; default $ARTIFACTS/pretrain/sets, or sets_calvin for a CALVIN backbone)"})
    out: str | None = field(default=None, metadata={"help": "output folder (default: the run folder)"})
    workers: int = field(default=2, metadata={"help": "simulator processes for the held-out scenes"})
    artifacts: str | None = field(default=None, metadata={"help": "data root (default $ARTIFACTS or ./artifacts)"})
    progress: bool = field(default=True, metadata={"help": "progress bar"})


# ---- held-out scenes -------------------------------------------------------------------------------------
def eval_scene(item: tuple) -> dict:
    """One held-out scene (pool worker): its set, the target's (x, y), the oracle's tokens. LIBERO: the target
    is the task's first object of interest; CALVIN: the task's fixture link (the drawer, the slider, ..)."""
    (suite, task, name, seed, pair), folder, size = item
    from policy.backbones.oracle import VERSION, oracle_tokens
    from sims.pool import EnvSpec
    from sims.pool import env as pool_env
    env = pool_env(EnvSpec(suite, task, image_size=size, hard_reset=False, options=(("rgb", False),)))
    if suite == "calvin":
        from sims.calvin import multiview as mv
        from sims.calvin.env import TARGET_LINKS
        state = env.reset(env.initial_state(seed, placement="wide"))["state"]
        s = mv.render_set(env, state, ["original", mv.WRIST, *pair], size)
        xy = np.array(env.link_pose(TARGET_LINKS[name])[0][:2], dtype=np.float32)
    else:
        from sims.geometry import owner_of
        from sims.libero import multiview as mv
        from sims.libero.placement import reset
        reset(env, "wide", seed)
        state = env.sim_state().copy()
        s = mv.render_set(env, state, ["original", mv.WRIST, *pair], size)
        inner = env._env.env                   # the target's table position: its body's (x, y)
        owner = owner_of(env.objects_of_interest[0], list(inner.objects_dict) + list(inner.fixtures_dict))
        xy = np.array(env.sim.data.body_xpos[inner.obj_body_id[owner]][:2], dtype=np.float32)
    oracle = oracle_tokens(env.render_geometry(state, size))
    path = Path(folder) / suite / f"{name}_{seed}.npz"
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, rgb=s.rgb, depth=s.depth, seg=s.seg, K=s.K, T=s.T, views=np.array(s.views), xy=xy,
                     oracle=oracle, oracle_version=np.int64(VERSION))
    return {"path": str(path)}


def parse_views(spec: str, family: str | None = None) -> list[str]:
    from sims.views import get_view
    views = [v.strip() for v in spec.split(",") if v.strip()]
    if len(views) < 2:
        raise ValueError(f"views {spec!r}: at least two held-out named views")
    for v in views:
        if v == "original" or "=" in v:
            raise ValueError(f"view {v!r}: backbone-eval measures on named evaluation views other than original")
        get_view(v, family)   # one-line error for an unknown view
    return views


def data_size(data: str | Path) -> int:
    """The image size of a pretraining data folder (its data.json; SIZE when it has none): the held-out scenes
    are rendered at the size the model trained at."""
    meta = Path(data) / "data.json"
    return int(json.loads(meta.read_text()).get("size", SIZE)) if meta.exists() else SIZE


def eval_folder(artifacts: str | None, size: int, family: str = "libero") -> Path:
    """$ARTIFACTS/pretrain/eval_sets (SIZE, 126 px) or eval_sets_<size>px (eval_sets_calvin[_<size>px] for
    CALVIN): scenes of two sizes or simulators never mix."""
    root = artifacts_root(artifacts) / "pretrain"
    return root / ("eval_sets" + ("" if family == "libero" else f"_{family}") + ("" if size == SIZE else f"_{size}px"))


def held_out_spec(cfg: BackboneEvalConfig, family: str) -> str:
    return cfg.held_out if cfg.held_out is not None else HELD_OUT_CALVIN if family == "calvin" else HELD_OUT


def held_out_scenes(cfg: BackboneEvalConfig, size: int = SIZE, family: str = "libero") -> list[Path]:
    from tqdm import tqdm

    from sims.pool import SimPool
    from sims.suites import list_tasks
    views = parse_views(cfg.views, family)
    pairs = [(views[i % len(views)], views[(i + 1) % len(views)]) for i in range(len(views))]
    folder = eval_folder(cfg.artifacts, size, family)
    jobs = []
    for suite, tasks in parse_held_out(held_out_spec(cfg, family)).items():
        if (suite == "calvin") != (family == "calvin"):
            raise ValueError(f"held-out {held_out_spec(cfg, family)!r}: a backbone pretrained on {family} sets is measured "
                             f"on {family} scenes")
        names = list_tasks(suite)
        for t in held_out_indices(suite, tasks):
            for i in range(cfg.n):
                seed = cfg.first + i
                jobs.append(((suite, t, names[t].name, seed, pairs[i % len(pairs)]), str(folder), size))
    paths = [folder / j[0][0] / f"{j[0][2]}_{j[0][3]}.npz" for j in jobs]
    todo = [j for j, p in zip(jobs, paths) if not current(p)]
    if todo:
        bar = tqdm(total=len(todo), desc="held-out scenes", unit="scene", disable=not cfg.progress, dynamic_ncols=True)
        with SimPool(cfg.workers, inline=cfg.workers <= 1) as pool:
            for job, kind, r in pool.map_unordered(eval_scene, todo):
                if kind == "error":
                    raise RuntimeError(f"backbone-eval scene {job[0][:4]}: {r}")
                bar.update(1)
        bar.close()
    return paths


def current(path: Path) -> bool:
    """A scene file made by this code: present, and its oracle tokens of this oracle version (a file of an
    older version, or of none, is made again: its tokens have another layout)."""
    from policy.backbones.oracle import VERSION
    if not path.exists():
        return False
    with np.load(path) as z:
        return "oracle_version" in z.files and int(z["oracle_version"]) == VERSION


def load_scenes(paths: list[Path]) -> dict:
    keys = ("rgb", "depth", "seg", "K", "T", "views", "xy", "oracle")
    out = {k: [] for k in keys}
    for p in paths:
        with np.load(p) as z:
            for k in keys:
                out[k].append(z[k])
    return {k: np.stack(v) for k, v in out.items()}


# ---- the measurements -----------------------------------------------------------------------------------
def resolve_run(spec: str) -> Path:
    if not spec:
        raise ValueError("BACKBONE=: pass a make pretrain-backbone folder ($ARTIFACTS/backbones/<name>) or its aggregator.safetensors")
    p = Path(spec).expanduser()
    if p.is_file():
        p = p.parent
    if not p.is_dir():
        raise FileNotFoundError(f"backbone {spec}: no such run folder or file")
    return p


def predict(model, scenes: dict, n_classes: int, batch: int = 4) -> dict:
    """The model's outputs and the normalised truth over every held-out scene (numpy)."""
    import torch

    from policy.backbones.pretrain_run import Sets, batch_tensors
    sets = Sets(scenes["rgb"], scenes["depth"], scenes["seg"], scenes["K"], scenes["T"], np.arange(len(scenes["rgb"])),
                scenes["views"], "", ())
    keep = {k: [] for k in ("pose", "depth", "seg", "gt_pose", "gt_depth", "valid", "gt_seg", "tokens")}
    layers = [model.layers.index(i) for i in model.cfg.even4]
    with torch.no_grad():
        for i in range(0, len(sets), batch):
            idx = np.arange(i, min(i + batch, len(sets)))
            images, target = batch_tensors(sets, idx, n_classes, model.cfg.patch_size)
            out = model(images)
            keep["pose"].append(out["pose"][-1])
            keep["depth"].append(out["depth"])
            keep["seg"].append(out["seg"])
            keep["gt_pose"].append(target.pose)
            keep["gt_depth"].append(target.depth)
            keep["valid"].append(target.valid)
            keep["gt_seg"].append(target.seg)
            keep["tokens"].append(out["tokens"][:, :2][:, :, layers].numpy())   # the policy's two views, even4
            if "layout" in out:                                                 # a run with the layout head
                for k, v in (("layout", out["layout"]), ("gt_layout", target.layout), ("present", target.present)):
                    keep.setdefault(k, []).append(v)
            if "token_points" in out:                                           # a run with the token point head
                for k, v in (("token_points", out["token_points"].mean(dim=2)), ("gt_class_points", target.class_points)):
                    keep.setdefault(k, []).append(v)
            if "layout" in out or "token_points" in out:                        # scene units -> metres, for both
                keep.setdefault("scale", []).append(target.scale)
    pred = {k: (np.concatenate(v) if k == "tokens" else torch.cat(v)) for k, v in keep.items()}
    if "token_points" in pred:
        pred["token_roles"] = pred["token_points"].shape[-2] != n_classes     # a head of the 3 roles
    return pred


def measure(pred: dict, view_names: np.ndarray) -> dict:
    from policy.backbones.pretraining import camera_metrics, depth_metrics, layout_metrics, seg_metrics, token_point_metrics
    m = {**depth_metrics(pred["depth"], pred["gt_depth"], pred["valid"]), **camera_metrics(pred["pose"], pred["gt_pose"]),
         **seg_metrics(pred["seg"], pred["gt_seg"])}
    if "layout" in pred:
        m.update(layout_metrics(pred["layout"], pred["gt_layout"], pred["present"], pred["scale"]))
    if "gt_class_points" in pred:          # the token point head's own read of held-out scenes (or the trivial row's guess)
        H, W = pred["gt_depth"].shape[-2:]
        m.update(token_point_metrics(pred.get("token_points"), pred["seg"], pred["gt_class_points"], pred["gt_seg"],
                                     pred["scale"], H * W // pred["gt_seg"].shape[2], guess=pred.get("centroid_guess"),
                                     roles=pred["token_roles"]))
    per_view = {}
    for name in sorted(set(view_names.reshape(-1)) - {"wrist"}):
        sel = view_names == name                           # [N, S]
        per_view[name] = round(depth_metrics(pred["depth"][sel], pred["gt_depth"][sel], pred["valid"][sel])["depth_absrel"], 4)
    m["depth_absrel_by_view"] = per_view
    return m


def trivial(train_data: str | Path, scenes: dict, n_classes: int, patch: int) -> dict:
    """The trivial predictor's outputs on the held-out scenes, from the pretraining sets' statistics."""
    import torch

    from policy.backbones.pretrain_run import batch_tensors, load_sets
    sets = load_sets(train_data, scenes["rgb"].shape[1])
    depth_sum, valid_sum, pose_sum, seg_sum, n = 0.0, 0.0, 0.0, 0.0, 0
    layout_sum, layout_n = 0.0, 0.0
    for i in range(0, len(sets), 64):
        idx = np.arange(i, min(i + 64, len(sets)))
        _, t = batch_tensors(sets, idx, n_classes, patch)
        depth_sum = depth_sum + (t.depth * t.valid).sum(0)
        valid_sum = valid_sum + t.valid.sum(0)
        pose_sum = pose_sum + t.pose.sum(0)
        seg_sum = seg_sum + t.seg.sum(0)
        layout_sum = layout_sum + (t.layout * t.present[..., None]).sum(0)
        layout_n = layout_n + t.present.sum(0)
        n += len(idx)
    N = len(scenes["rgb"])
    mean_depth = (depth_sum / valid_sum.clamp(min=1)).clamp(min=1e-3)
    pose = pose_sum / n
    pose[..., 3:7] = torch.nn.functional.normalize(pose[..., 3:7], dim=-1)
    seg = torch.log((seg_sum / n).clamp(min=1e-6))
    layout = layout_sum / layout_n.clamp(min=1)[:, None]            # each class's mean centroid [n, 3]
    S = scenes["rgb"].shape[1]
    return {"pose": pose.expand(N, *pose.shape), "depth": mean_depth.expand(N, *mean_depth.shape),
            "seg": seg.expand(N, *seg.shape), "layout": layout.expand(N, S, *layout.shape)}


def plot(path: Path, scenes: dict, preds: dict, k: int = 4) -> None:
    from common.files import pyplot, save_figure
    plt = pyplot()
    idx = np.linspace(0, len(scenes["rgb"]) - 1, k).astype(int)
    cols = 2 + len(preds)
    fig, axes = plt.subplots(k, cols, figsize=(2.2 * cols, 2.2 * k))
    for r, i in enumerate(idx):
        f = 2 + r % 2                                       # a held-out named view
        gt = preds["_truth"][i, f]
        vmax = float(gt.max())
        axes[r, 0].imshow(scenes["rgb"][i, f])
        axes[r, 0].set_title(str(scenes["views"][i, f]), fontsize=7)
        axes[r, 1].imshow(gt, vmin=0, vmax=vmax, cmap="viridis")
        axes[r, 1].set_title("true depth", fontsize=7)
        for c, (label, d) in enumerate((l, d) for l, d in preds.items() if l != "_truth"):
            axes[r, 2 + c].imshow(d[i, f], vmin=0, vmax=vmax, cmap="viridis")
            axes[r, 2 + c].set_title(label, fontsize=7)
    for ax in axes.flat:
        ax.axis("off")
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def run(cfg: BackboneEvalConfig) -> Path:
    from policy.backbones.pretrain_run import build_model, load_pretrained
    from policy.backbones.probe import probe_error
    t0 = time.perf_counter()
    try:                                   # before anything is loaded: a view of LIBERO's or CALVIN's family
        parse_views(cfg.views)
    except ValueError:
        parse_views(cfg.views, "calvin")
    folder = resolve_run(cfg.backbone)
    model, spec = load_pretrained(folder)
    family = data_family(spec.categories)
    parse_views(cfg.views, family)
    data = data_dir(cfg.data, cfg.artifacts, family)
    size = data_size(data)
    paths = held_out_scenes(cfg, size, family)
    scenes = load_scenes(paths)
    N = len(paths)
    rng = np.random.default_rng(0)
    order = rng.permutation(N)
    train_idx, test_idx = np.sort(order[: 2 * N // 3]), np.sort(order[2 * N // 3:])
    result = {"model": {}, "random_init": {}, "trivial": {}, "oracle": {}}
    pred = predict(model, scenes, spec.n_classes)
    result["model"] = {**measure(pred, scenes["views"]), **probe_error(pred["tokens"], scenes["xy"], train_idx, test_idx)}
    truth = pred["gt_depth"].numpy()
    depths = {"pretrained": pred["depth"].numpy()}
    ri_dir = Path(cfg.random_init).expanduser() if cfg.random_init else folder.parent / f"{folder.name}-random-init"
    if (ri_dir / "heads.pt").exists():
        ri, _ = load_pretrained(ri_dir)
        note = f"heads trained on the frozen random aggregator ({ri_dir.name})"
    else:
        ri = build_model(spec).eval()
        note = "untrained: random aggregator and random heads (no heads-only run found at " + str(ri_dir) + ")"
    ri.freeze_aggregator = True
    rpred = predict(ri, scenes, spec.n_classes)
    result["random_init"] = {**measure(rpred, scenes["views"]), **probe_error(rpred["tokens"], scenes["xy"], train_idx, test_idx),
                             "note": note}
    depths["random init"] = rpred["depth"].numpy()
    triv = trivial(data, scenes, spec.n_classes, model.cfg.patch_size)
    tpred = {**{k: pred[k] for k in ("gt_pose", "gt_depth", "valid", "gt_seg")}, **triv}
    if "gt_layout" in pred:                # the layout's trivial row: each class's mean centroid of the pretraining sets
        tpred.update({k: pred[k] for k in ("gt_layout", "present", "scale")})
    else:
        tpred.pop("layout")
    if "gt_class_points" in pred:          # the token points' trivial row: the all-zero guess; each class's mean centroid
        tpred.update({k: pred[k] for k in ("gt_class_points", "scale", "token_roles")})
        if not pred["token_roles"]:
            tpred["centroid_guess"] = triv["layout"]
    result["trivial"] = {**measure(tpred, scenes["views"]), "probe_err_cm": result["model"]["probe_mean_cm"],
                         "note": "mean depth map and mean relative camera per view slot, commonest class per patch, "
                                 "of the pretraining sets; its probe_err_cm is the mean target position's"}
    depths["trivial"] = triv["depth"].numpy()
    result["oracle"] = {**probe_error(scenes["oracle"], scenes["xy"], train_idx, test_idx),
                        "note": "the oracle backbone's tokens (simulator geometry, privileged) through the same probe"}
    result["meta"] = {"backbone": relative(folder, cfg.artifacts), "config": spec.config, "steps": spec.steps, "data_digest": spec.data_digest,
                      "scenes": N, "size": size, "probe_train": len(train_idx), "probe_test": len(test_idx), "views": cfg.views,
                      "held_out": held_out_spec(cfg, family), "family": family, "seconds": round(time.perf_counter() - t0, 1),
                      "units": "depth and translation in scene units (mean point distance 1, as VGGT), probe in cm"}
    out = Path(cfg.out).expanduser() if cfg.out else folder
    write_json(out / "backbone_eval.json", result)
    plot(out / "backbone_eval.png", scenes, {"_truth": truth, **depths})
    print(summary(result))
    print(f"backbone-eval: {out / 'backbone_eval.json'}, {out / 'backbone_eval.png'}")
    return out / "backbone_eval.json"


def summary(result: dict) -> str:
    keys = ("depth_absrel", "depth_delta1", "rot_err_deg", "trans_err", "seg_acc", "seg_acc_objects", "probe_err_cm", "layout_cm_objects")
    lines = ["| | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
    for row in ("model", "random_init", "trivial", "oracle"):
        r = result[row]
        lines.append(f"| {row} | " + " | ".join(f"{r[k]:.3f}" if isinstance(r.get(k), float) else "-" for k in keys) + " |")
    return "\n".join(lines)


def main(argv=None) -> None:
    run(parse(BackboneEvalConfig, argv, prog="make backbone-eval"))
