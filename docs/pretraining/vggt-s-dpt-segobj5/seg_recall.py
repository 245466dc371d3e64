# Diagnostic beside notes.md (not project code): is the head's miss of the small targets a generalisation gap (found in
# the pretraining scenes, missed in held-out ones) or a failure to fit them at all? Per object class, over the agentview
# (view 0) of (a) the pretraining sets of LIBERO-Object (the fitted data; 32 of the 788 sets are validation) and (b) the
# N = 150 held-out scenes of backbone-eval: soft recall (sum of min(predicted, true fraction) over patches / sum of the true
# fractions; "chance": the same for the class's mean predicted probability everywhere), the share of the predicted mass on
# patches that hold the object, the predicted / true mass, and the argmax recall on patches >= 25% that object.
# Run: PYTHONPATH=. python docs/pretraining/vggt-s-dpt-segobj5/seg_recall.py A/backbones/<run>   (A=/work/ptart)
import sys, glob, json, numpy as np, torch
run = sys.argv[1]; sys.argv = sys.argv[:1]
torch.set_num_threads(1)
from pathlib import Path
from pipeline.backbone_eval import BackboneEvalConfig, held_out_scenes, load_scenes, predict
from policy.backbones.pretrain_run import load_pretrained
model, spec = load_pretrained(Path(run)); model.eval()
cats = list(spec.categories)
CLASSES = ("alphabet_soup", "cream_cheese", "tomato_sauce", "ketchup", "butter", "milk", "basket")


def stats(pred, view=0):
    p = torch.softmax(pred["seg"][:, view].float(), -1).numpy(); g = pred["gt_seg"][:, view].numpy()   # [N, P, classes]
    am = p.argmax(-1)
    out = {}
    for c in CLASSES:
        k = cats.index(c)
        pk, gk = p[..., k], g[..., k]
        if gk.sum() == 0:
            continue
        maj = gk >= 0.25
        out[c] = {"soft_recall": round(float(np.minimum(pk, gk).sum() / gk.sum()), 3),
                  "soft_recall_chance": round(float(np.minimum(pk.mean(), gk).sum() / gk.sum()), 3),
                  "mass_on_object": round(float(pk[gk > 0].sum() / pk.sum()), 3),
                  "mass_ratio": round(float(pk.sum() / gk.sum()), 3),
                  "patches_25pct": int(maj.sum()),
                  "argmax_recall_25pct": round(float((am[maj] == k).mean()), 3) if maj.any() else None}
    return out


res = {"run": Path(run).name}
shards = sorted(glob.glob(str(Path(run).parent.parent / "pretrain" / "sets" / "object" / "*.npz")))
fit = {k: np.concatenate([np.load(f)[k] for f in shards]) for k in ("rgb", "depth", "seg", "K", "T", "views")}
res["pretraining_object_sets"] = {"sets": len(fit["rgb"]), **stats(predict(model, fit, spec.n_classes))}
cfg = BackboneEvalConfig(backbone=run, n=150, workers=1, artifacts=str(Path(run).parent.parent), progress=False)
held = load_scenes(held_out_scenes(cfg))
res["held_out_scenes"] = {"sets": len(held["rgb"]), **stats(predict(model, held, spec.n_classes))}
print(json.dumps(res, indent=1))
out = Path(__file__).with_name("seg_recall.json")
json.dump({**(json.loads(out.read_text()) if out.exists() else {}), Path(run).name: res}, open(out, "w"), indent=1)
