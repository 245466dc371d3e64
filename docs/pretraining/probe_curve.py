"""A diagnostic beside backbone-eval's probe (not its protocol): the held-out probe error against the number of
training scenes, and over probe seeds, for runs and their random init.

    PYTHONPATH=. python docs/pretraining/probe_curve.py OUT.json A/backbones/<run> [A/backbones/<run> ...]

backbone-eval fits the projector-shaped probe (policy/backbones/probe.py) on 200 of its 300 held-out scenes
(N = 150 per task, 126 px) and tests it on the other 100. Here the same 100 test scenes and the same probe, fitted
on the first 50, 100 and 200 of the same training scenes, probe seeds 0, 1, 2: does the model's advantage over
its random init grow with the probe's data (the tokens carry more than 200 scenes can fit) or stay (the tokens
are the limit)? The random init is each run's `<run>-random-init` beside it, else vggt-s-dpt-random-init, unless
a folder named *random-init* is given. Rows already in OUT.json are kept and not redone.
"""
import json
import sys
from pathlib import Path

import numpy as np
import torch

from pipeline.backbone_eval import BackboneEvalConfig, held_out_scenes, load_scenes, predict
from policy.backbones.pretrain_run import load_pretrained
from policy.backbones.probe import probe_error

torch.set_num_threads(1)
out_path, runs = Path(sys.argv[1]), [Path(p) for p in sys.argv[2:]]
art = str(runs[0].parent.parent)
scenes = load_scenes(held_out_scenes(BackboneEvalConfig(backbone=str(runs[0]), n=150, artifacts=art, progress=False)))
N = len(scenes["rgb"])
order = np.random.default_rng(0).permutation(N)             # backbone-eval's split
train, test = order[: 2 * N // 3], np.sort(order[2 * N // 3:])
ri = runs[0].parent / f"{runs[0].name}-random-init"
folders = {("random_init" if "random-init" in r.name else r.name): r for r in runs}
if "random_init" not in folders:
    folders["random_init"] = ri if ri.exists() else runs[0].parent / "vggt-s-dpt-random-init"
result = {"scenes": N, "test": len(test), "sizes": [50, 100, 200], "seeds": [0, 1, 2], "rows": {}}
if out_path.exists():
    result["rows"] = json.loads(out_path.read_text())["rows"]
for label, folder in folders.items():
    if label in result["rows"]:
        continue
    model, spec = load_pretrained(folder)
    tokens = predict(model, scenes, spec.n_classes)["tokens"]
    row = {}
    for n in result["sizes"]:
        errs = [probe_error(tokens, scenes["xy"], np.sort(train[:n]), test, seed=s) for s in result["seeds"]]
        row[str(n)] = {"probe_err_cm": [round(e["probe_err_cm"], 2) for e in errs],
                       "probe_train_cm": [round(e["probe_train_cm"], 2) for e in errs],
                       "mean_cm": round(errs[0]["probe_mean_cm"], 2)}
    result["rows"][label] = {"folder": str(folder), **row}
    print(label, {n: (np.mean(v["probe_err_cm"]), v["mean_cm"]) for n, v in row.items()}, flush=True)
    tmp = out_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=1) + "\n")
    tmp.replace(out_path)
