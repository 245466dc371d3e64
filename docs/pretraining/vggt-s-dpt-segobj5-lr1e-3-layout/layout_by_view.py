"""Where the layout head's held-out error is: by view slot, and on the two held-out tasks' targets.

    PYTHONPATH=. python docs/pretraining/vggt-s-dpt-segobj5-lr1e-3-layout/layout_by_view.py A/backbones/<run> [A]

The run's own layout head on backbone-eval's 300 held-out scenes (N = 150 per task, 126 px), each view's
estimate of every present object's centroid (camera 0's frame, cm), against the trivial estimate (each class's
mean centroid over the pretraining sets, the same for every view). Writes layout_by_view.json beside this file.
"""
import json
import sys
from pathlib import Path

import numpy as np
import torch

from pipeline.backbone_eval import BackboneEvalConfig, held_out_scenes, load_scenes, predict, trivial
from pipeline.pretrain import data_dir
from policy.backbones.pretrain_run import load_pretrained

run = Path(sys.argv[1])
art = sys.argv[2] if len(sys.argv) > 2 else str(run.parent.parent)
model, spec = load_pretrained(run)
scenes = load_scenes(held_out_scenes(BackboneEvalConfig(backbone=str(run), n=150, artifacts=art, progress=False)))
torch.set_num_threads(2)
pred = predict(model, scenes, spec.n_classes)
triv = trivial(data_dir(None, art, "libero"), scenes, spec.n_classes, model.cfg.patch_size)["layout"]
cats = list(spec.categories)
err = lambda xyz: ((xyz.double() - pred["gt_layout"][:, None].double()).norm(dim=-1)
                   / pred["scale"][:, None, None].double() * 100)            # [N, S, n] cm
e_model, e_triv = err(pred["layout"]), err(triv)
present = pred["present"][:, None, :].expand_as(e_model).clone()
present[..., :2] = False                                                      # objects only
out = {"run": run.name, "scenes": len(scenes["rgb"]), "by_slot": {}, "targets": {}}
for s, name in enumerate(["original", "wrist", "unseen (1st)", "unseen (2nd)"]):
    m = present[:, s]
    out["by_slot"][name] = {"model_cm": round(float(e_model[:, s][m].mean()), 2), "trivial_cm": round(float(e_triv[:, s][m].mean()), 2)}
for target in ("alphabet_soup", "cream_cheese"):
    c = cats.index(target)
    m = pred["present"][:, c]
    out["targets"][target] = {"present_in": int(m.sum()),
                              "model_original_cm": round(float(e_model[m, 0, c].mean()), 2),
                              "trivial_cm": round(float(e_triv[m, 0, c].mean()), 2)}
print(json.dumps(out, indent=1))
(Path(__file__).parent / "layout_by_view.json").write_text(json.dumps(out, indent=1) + "\n")
