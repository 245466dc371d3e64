# Diagnostic beside notes.md (not project code): of the held-out depth error, how much is the scene's scale (one number
# per set, which the model must infer from its 4 views because VGGT's normalisation makes depth relative to the set's
# mean point distance) and how much is shape? AbsRel of the model, its random init and the trivial predictor (a) as
# backbone-eval reports it (no alignment), (b) after one scale per set (the median of gt/pred over the set's valid
# pixels), (c) after one scale per frame; per view, on the N = 150 held-out scenes and on 150 pretraining
# sets of the data the run fitted (LIBERO-Object shards; fitted data).
# Run: PYTHONPATH=. python docs/pretraining/vggt-s-dpt-segobj5-e16/depth_align.py A/backbones/<run> [sets folder]
import sys, glob, json, numpy as np, torch
run = sys.argv[1]; sets_dir = sys.argv[2] if len(sys.argv) > 2 else None; sys.argv = sys.argv[:1]
torch.set_num_threads(1)
from pathlib import Path
from pipeline.backbone_eval import BackboneEvalConfig, held_out_scenes, load_scenes, predict, trivial
from policy.backbones.pretrain_run import load_pretrained

run = Path(run)
model, spec = load_pretrained(run); model.eval()
ri, _ = load_pretrained(run.parent / "vggt-s-dpt-random-init"); ri.eval(); ri.freeze_aggregator = True
sets_dir = Path(sets_dir) if sets_dir else run.parent.parent / "pretrain" / "sets"


def absrel(p, g, v, mode):
    return view_absrel(p, g, v, mode, torch.ones(v.shape[:2], dtype=torch.bool))


def table(preds, gt, valid, views):
    out = {}
    for name, d in preds.items():
        row = {}
        for mode in ("none", "set", "frame"):
            row[mode] = round(absrel(d, gt, valid, mode), 4)
            for vname in sorted(set(views.reshape(-1))):
                sel = torch.from_numpy(views == vname)
                row[f"{mode}:{vname}"] = round(view_absrel(d, gt, valid, mode, sel), 4)
        out[name] = row
    return out


def view_absrel(p, g, v, mode, sel):
    p = p.double().clamp(min=1e-6); g = g.double()
    if mode != "none":
        ratio = torch.where(v, g / p, torch.nan)
        s = ratio.flatten(1).nanmedian(-1).values[:, None, None, None] if mode == "set" else ratio.flatten(2).nanmedian(-1).values[:, :, None, None]
        p = p * s
    m = v & sel[..., None, None]
    return float(((p - g).abs() / g)[m].mean())


res = {"run": run.name}
cfg = BackboneEvalConfig(backbone=str(run), n=150, workers=1, artifacts=str(run.parent.parent), progress=False)
held = load_scenes(held_out_scenes(cfg))
pm, pr = predict(model, held, spec.n_classes), predict(ri, held, spec.n_classes)
tv = trivial(sets_dir, held, spec.n_classes, model.cfg.patch_size)
res["held_out"] = {"sets": len(held["rgb"]), **table({"model": pm["depth"], "random_init": pr["depth"], "trivial": tv["depth"]},
                                                     pm["gt_depth"], pm["valid"], held["views"])}
shards = sorted(glob.glob(str(sets_dir / "object" / "*.npz")))
fit = {k: np.concatenate([np.load(f)[k] for f in shards]) for k in ("rgb", "depth", "seg", "K", "T", "views")}
pick = np.random.default_rng(0).choice(len(fit["rgb"]), size=min(150, len(fit["rgb"])), replace=False)
fit = {k: v[np.sort(pick)] for k, v in fit.items()}
fm, fr = predict(model, fit, spec.n_classes), predict(ri, fit, spec.n_classes)
ft = trivial(sets_dir, fit, spec.n_classes, model.cfg.patch_size)
names = fit["views"].astype(str)
views = np.where(np.isin(names, ["original", "wrist"]), names, "random")   # the parametric cameras are named by their pose
res["fitted_object_sets"] = {"sets": len(fit["rgb"]), **table({"model": fm["depth"], "random_init": fr["depth"], "trivial": ft["depth"]},
                                                             fm["gt_depth"], fm["valid"], views)}
print(json.dumps(res, indent=1))
out = Path(__file__).with_name("depth_align.json")
json.dump({**(json.loads(out.read_text()) if out.exists() else {}), run.name: res}, open(out, "w"), indent=1)
