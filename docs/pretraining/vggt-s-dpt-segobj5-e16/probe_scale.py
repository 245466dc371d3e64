# Diagnostic beside notes.md (not project code): is backbone-eval's probe limited by the backbone or by its 200
# training scenes? (At N = 150 per task its training error is 0.79 cm against 7.27 cm held out: it overfits.)
# The same probe (policy/backbones/probe.py, its steps, lr, width and seed) fitted on 100, 200, 400 and 800 held-out
# scenes (wide placements of the learning check's two tasks, seeds 100000.., views as backbone-eval's) and measured on
# the same 400 other scenes, for the model, its random init and the oracle. The learning check's policy sees 50
# placements per task (100 scenes' worth of object positions), so the 100-scene row is the policy's regime.
# Run: PYTHONPATH=. python docs/pretraining/vggt-s-dpt-segobj5-e16/probe_scale.py A/backbones/<run> [N per task]
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

run = Path(sys.argv[1])
n_task = int(sys.argv[2]) if len(sys.argv) > 2 else 600
sys.argv = sys.argv[:1]
torch.set_num_threads(2)
from pipeline.backbone_eval import BackboneEvalConfig, held_out_scenes, load_scenes, predict  # noqa: E402
from policy.backbones import probe as P  # noqa: E402
from policy.backbones.pretrain_run import load_pretrained  # noqa: E402

t0 = time.time()
cfg = BackboneEvalConfig(backbone=str(run), n=n_task, workers=1, artifacts=str(run.parent.parent), progress=True)
paths = held_out_scenes(cfg)
t_render = time.time() - t0
scenes = load_scenes(paths)
N = len(paths)
order = np.random.default_rng(0).permutation(N)
test_idx = np.sort(order[-400:])
pool = order[:-400]
sizes = [s for s in (100, 200, 400, 800) if s <= len(pool)]


def curve(tokens):
    out = []
    for s in sizes:
        r = P.probe_error(tokens, scenes["xy"], np.sort(pool[:s]), test_idx)
        out.append({"train_scenes": s, **{k: round(v, 3) for k, v in r.items()}})
        print(s, out[-1], flush=True)
    return out


model, spec = load_pretrained(run)
model.eval()
ri, _ = load_pretrained(run.parent / "vggt-s-dpt-random-init")
ri.eval()
res = {"run": run.name, "scenes": N, "test": len(test_idx), "render_s": round(t_render, 1)}
for name, m in (("model", model), ("random_init", ri)):
    t = time.time()
    tok = predict(m, scenes, spec.n_classes)["tokens"]
    res[f"{name}_tokens_s"] = round(time.time() - t, 1)
    print(name, flush=True)
    res[name] = curve(tok)
    del tok
print("oracle", flush=True)
res["oracle"] = curve(scenes["oracle"])
res["ratio_model_over_random_init"] = [round(a["probe_err_cm"] / b["probe_err_cm"], 3)
                                       for a, b in zip(res["model"], res["random_init"])]
res["seconds"] = round(time.time() - t0, 1)
print(json.dumps(res, indent=1))
out = Path(__file__).with_name("probe_scale.json")
tmp = out.with_suffix(".tmp")
tmp.write_text(json.dumps(res, indent=1))
tmp.rename(out)
