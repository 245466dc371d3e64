"""A diagnostic beside backbone-eval's probe (not its protocol): the held-out probe error against the number of
training scenes, and over probe seeds, for runs and their random init.

    PYTHONPATH=. python docs/pretraining/probe_curve.py OUT.json A/backbones/<run> [A/backbones/<run> ...] [--extra 150]

backbone-eval (N = 150 per task, 126 px) fits the projector-shaped probe (policy/backbones/probe.py) on 200 of its
300 held-out scenes and tests it on the other 100. Here: the same 100 test scenes and the same probe, fitted on the
first 50, 100 and 200 of the same training scenes (`--sizes`), and with `--extra k` on those 200 plus the next k placement seeds
of each task (scenes backbone-eval at N = 150 + k renders; never a test scene), probe seeds 0, 1, 2 (`--seeds`). Does the
model's advantage over its random init grow with the probe's data (the tokens carry more than 200 scenes can fit)
or stay (the tokens are the limit)? The random init is each run's `<run>-random-init` beside it, else
vggt-s-dpt-random-init, unless a folder named *random-init* is given. Rows already in OUT.json with every size
are kept, not redone.
"""
import argparse
import json
from pathlib import Path

import numpy as np
import torch

from pipeline.backbone_eval import BackboneEvalConfig, held_out_scenes, load_scenes
from policy.backbones.pretrain_run import Sets, batch_tensors, load_pretrained
from policy.backbones.probe import probe_error

ap = argparse.ArgumentParser()
ap.add_argument("out", type=Path)
ap.add_argument("runs", type=Path, nargs="+")
ap.add_argument("--n", type=int, default=150, help="backbone-eval's placements per task (its protocol)")
ap.add_argument("--extra", type=int, default=0, help="more placements per task for the probe's training only")
ap.add_argument("--sizes", default="50,100,200", help="training-scene counts from the protocol's 200 (with --extra, also 200 + 2 x extra)")
ap.add_argument("--seeds", default="0,1,2", help="probe seeds (0: backbone-eval's)")
ap.add_argument("--threads", type=int, default=1)
a = ap.parse_args()
torch.set_num_threads(a.threads)
art = str(a.runs[0].parent.parent)
scenes = load_scenes(held_out_scenes(BackboneEvalConfig(backbone="-", n=a.n + a.extra, artifacts=art, progress=False)))
per_task = a.n + a.extra
tasks = len(scenes["rgb"]) // per_task
proto = np.concatenate([t * per_task + np.arange(a.n) for t in range(tasks)])        # backbone-eval's scenes, its order
extra = np.concatenate([t * per_task + np.arange(a.n, per_task) for t in range(tasks)]).astype(int)
N = len(proto)
order = np.random.default_rng(0).permutation(N)                                        # backbone-eval's split
train, test = proto[order[: 2 * N // 3]], np.sort(proto[order[2 * N // 3:]])
extra = extra[np.random.default_rng(1).permutation(len(extra))]
sizes = [int(n) for n in a.sizes.split(",")] + ([200 + len(extra)] if len(extra) else [])
train_sets = {n: np.sort(np.concatenate([train, extra])[:n]) for n in sizes}


def tokens_of(model) -> np.ndarray:
    """The frozen aggregator's tokens of the policy's two views at the stored layers (what backbone-eval probes)."""
    sets = Sets(scenes["rgb"], scenes["depth"], scenes["seg"], scenes["K"], scenes["T"], np.arange(len(scenes["rgb"])),
                scenes["views"], "", ())
    layers = [model.layers.index(i) for i in model.cfg.even4]
    keep = []
    with torch.no_grad():
        for i in range(0, len(sets), 4):
            images, _ = batch_tensors(sets, np.arange(i, min(i + 4, len(sets))), model.n_classes, model.cfg.patch_size)
            keep.append(model.aggregator(images, model.layers)[:, :2][:, :, layers].numpy())
    return np.concatenate(keep)


ri = a.runs[0].parent / f"{a.runs[0].name}-random-init"
folders = {("random_init" if "random-init" in r.name else r.name): r for r in a.runs}
if "random_init" not in folders:
    folders["random_init"] = ri if ri.exists() else a.runs[0].parent / "vggt-s-dpt-random-init"
result = {"protocol_scenes": N, "test": len(test), "extra_train_scenes": len(extra), "sizes": sizes, "seeds": [int(s) for s in a.seeds.split(",")],
          "rows": {}}
if a.out.exists():
    result["rows"] = json.loads(a.out.read_text())["rows"]
for label, folder in folders.items():
    if label in result["rows"] and all(str(n) in result["rows"][label] for n in sizes):
        continue
    model, spec = load_pretrained(folder)
    tokens = tokens_of(model)
    row = {}
    for n in sizes:
        errs = [probe_error(tokens, scenes["xy"], train_sets[n], test, seed=s) for s in result["seeds"]]
        row[str(n)] = {"probe_err_cm": [round(e["probe_err_cm"], 2) for e in errs],
                       "probe_train_cm": [round(e["probe_train_cm"], 2) for e in errs],
                       "mean_cm": round(errs[0]["probe_mean_cm"], 2)}
    result["rows"][label] = {"folder": str(folder), **row}
    print(label, {n: (round(float(np.mean(v["probe_err_cm"])), 2), v["mean_cm"]) for n, v in row.items()}, flush=True)
    tmp = a.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=1) + "\n")
    tmp.replace(a.out)
