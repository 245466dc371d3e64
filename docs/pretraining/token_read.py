# Diagnostic beside the token point runs' notes (not project code, not backbone-eval's protocol): does the token point
# head's where carry over from the sets it trained on to the held-out scenes? For a run with the head (TOKEN_POINT_WEIGHT > 0;
# classes or roles), over (a) 32 of its training sets, (b) its 32 validation sets (the pretraining data's, seeded split) and
# (c) the N = 150 held-out scenes per task of backbone-eval (at N, their cached files): the head's per-patch error on patches
# that show an object (token_point_cm, the stored layers' mean) against the all-zero guess's; the same for the scene's and the
# robot's channels alone; on object patches, the norm of what the head puts on the shown objects' own channels (the truth's
# mean norm beside it); and on held-out scenes, by view. Writes OUT.json.
# Run: PYTHONPATH=. python docs/pretraining/token_read.py A/backbones/<run> OUT.json [--n 150]   (A=/work/ptart)
import argparse
import json
import sys
from pathlib import Path

import torch

from pipeline.backbone_eval import BackboneEvalConfig, held_out_scenes, load_scenes, predict
from policy.backbones.pretrain_run import batch_tensors, load_pretrained, load_sets, split_val
from policy.backbones.pretraining import role_groups, token_point_truth

ap = argparse.ArgumentParser()
ap.add_argument("run")
ap.add_argument("out")
ap.add_argument("--n", type=int, default=150)
ap.add_argument("--threads", type=int, default=1)
a = ap.parse_args()
torch.set_num_threads(a.threads)
artifacts = Path(a.run).resolve().parent.parent
model, spec = load_pretrained(Path(a.run))
model.eval()
if model.token_point_head is None:
    sys.exit(f"{a.run}: no token point head (TOKEN_POINT_WEIGHT=0)")


def read(tp, cp_classes, frac_classes, scale):
    """tp [N, S, hw, g, 3] (layer mean), the truth in classes -> the numbers, in cm (scene units / scale x 100)."""
    g = tp.shape[-2]
    cp = token_point_truth(cp_classes, g).double()
    frac = (frac_classes if g == frac_classes.shape[-1] else role_groups(frac_classes, -1)).double()
    tp, sc = tp.double(), scale.double()[:, None, None]
    out = {}
    obj = frac[..., 2:]
    m = obj.sum(-1) > 0
    err = (tp[..., 2:, :] - cp[..., 2:, :]).norm(dim=-1).sum(-1) / sc * 100
    zero = cp[..., 2:, :].norm(dim=-1).sum(-1) / sc * 100
    own = (tp[..., 2:, :].norm(dim=-1) * (obj > 0)).sum(-1) / sc * 100
    out["objects"] = {"model_cm": err[m].mean().item(), "zero_cm": zero[m].mean().item(),
                      "own_channels_norm_cm": own[m].mean().item(), "patches": int(m.sum())}
    for c, name in ((0, "scene"), (1, "robot")):
        mc = frac[..., c] > 0
        out[name] = {"model_cm": ((tp[..., c, :] - cp[..., c, :]).norm(dim=-1) / sc * 100)[mc].mean().item(),
                     "zero_cm": (cp[..., c, :].norm(dim=-1) / sc * 100)[mc].mean().item()}
    out["objects"]["ratio"] = out["objects"]["model_cm"] / out["objects"]["zero_cm"]
    return out


result = {"run": Path(a.run).name, "groups": spec.token_point_groups}
sets = load_sets(artifacts / "pretrain" / "sets", spec.views)
tr, va = split_val(sets, spec.val_sets, spec.seed)
for name, idx in (("train32", tr[:32]), ("val", va)):
    keep = {k: [] for k in ("tp", "cp", "frac", "scale")}
    with torch.no_grad():
        for i in range(0, len(idx), 4):
            images, t = batch_tensors(sets, idx[i:i + 4], spec.n_classes, model.cfg.patch_size)
            out = model(images)
            for k, v in (("tp", out["token_points"].mean(2)), ("cp", t.class_points), ("frac", t.seg), ("scale", t.scale)):
                keep[k].append(v)
    k = {n: torch.cat(v) for n, v in keep.items()}
    result[name] = read(k["tp"], k["cp"], k["frac"], k["scale"])
    print(name, json.dumps(result[name]))
cfg = BackboneEvalConfig(backbone=a.run, n=a.n, workers=1, artifacts=str(artifacts), progress=False)
scenes = load_scenes(held_out_scenes(cfg))
pred = predict(model, scenes, spec.n_classes)
result["held_out"] = read(pred["token_points"], pred["gt_class_points"], pred["gt_seg"], pred["scale"])
print("held_out", json.dumps(result["held_out"]))
views = scenes["views"]
by_view = {}
for v in sorted(set(views.reshape(-1))):
    sel = torch.as_tensor(views == v)
    sc = pred["scale"][:, None].expand(*sel.shape)[sel]
    by_view[v] = read(pred["token_points"][sel][:, None], pred["gt_class_points"][sel][:, None], pred["gt_seg"][sel][:, None], sc)["objects"]
result["held_out_by_view"] = by_view
print("by view", json.dumps({v: round(r["ratio"], 3) for v, r in by_view.items()}))
Path(a.out).write_text(json.dumps(result, indent=1))
