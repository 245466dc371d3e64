# Diagnostic beside notes.md (not project code): do the frozen tokens know where the target is, read through the
# pretraining's own segmentation head (a linear map per last-layer patch token) instead of the projector-shaped probe?
# The N = 150 held-out scenes and split of backbone-eval; in the agentview (`original`, view 0) the target class's
# patch probabilities give a centroid on the 9 x 9 patch grid; a quadratic least-squares map of the centroid to the
# target's table (x, y), fitted on the 200 training scenes, is scored on the 100 others. The same readout of the true
# segmentation is this readout's ceiling (patch quantisation, perspective).
# Run: PYTHONPATH=. python docs/pretraining/vggt-s-dpt-point-6k/seg_readout.py A/backbones/<run> ... (A=/work/ptart)
import sys, json, time, numpy as np, torch
runs = sys.argv[1:]
sys.argv = sys.argv[:1]
torch.set_num_threads(1)
from pathlib import Path
from pipeline.backbone_eval import BackboneEvalConfig, held_out_scenes, load_scenes, predict
from policy.backbones.pretrain_run import load_pretrained
cfg = BackboneEvalConfig(backbone=runs[0], n=150, workers=1, artifacts=str(Path(runs[0]).parent.parent), progress=False)
paths = held_out_scenes(cfg); scenes = load_scenes(paths); N = len(paths)
order = np.random.default_rng(0).permutation(N); tr, te = np.sort(order[:2*N//3]), np.sort(order[2*N//3:])  # backbone-eval's split
TARGET = {"pick_up_the_alphabet_soup": "alphabet_soup", "pick_up_the_cream_cheese": "cream_cheese"}
xy = scenes["xy"]


def readout(prob):
    """prob [N, 81] of the target class per patch -> held-out error (cm) of the quadratic map from its centroid."""
    r, c = np.divmod(np.arange(81), 9)
    m = prob.sum(1)
    cu = np.where(m > 1e-6, (prob * c).sum(1) / np.maximum(m, 1e-6), 4.0)
    cv = np.where(m > 1e-6, (prob * r).sum(1) / np.maximum(m, 1e-6), 4.0)
    F = np.stack([np.ones(N), cu, cv, cu * cu, cv * cv, cu * cv], 1)
    w, *_ = np.linalg.lstsq(F[tr], xy[tr], rcond=None)
    e = lambda idx: float(np.linalg.norm(F[idx] @ w - xy[idx], axis=1).mean() * 100)
    return {"err_cm": e(te), "fit_cm": e(tr), "missed": int((m[te] < 0.5).sum())}


res = {}
for run in runs:
    t = time.time()
    model, spec = load_pretrained(Path(run)); model.eval()
    cls = np.array([spec.categories.index(next(v for k, v in TARGET.items() if p.name.startswith(k))) for p in paths])
    pred = predict(model, scenes, spec.n_classes)
    prob = torch.softmax(pred["seg"][:, 0].float(), -1).numpy()           # [N, 81, classes], view 0
    gt = pred["gt_seg"][:, 0].numpy()
    res[Path(run).name] = readout(prob[np.arange(N), :, cls])
    res.setdefault("true segmentation", readout(gt[np.arange(N), :, cls]))
    print(Path(run).name, res[Path(run).name], round(time.time() - t), "s", flush=True)
print("true segmentation", res["true segmentation"])
print("mean predictor", float(np.linalg.norm(xy[te] - xy[tr].mean(0), axis=1).mean() * 100))
out = Path(__file__).with_name("seg_readout.json")          # earlier runs' rows kept, these runs' replaced
json.dump({**(json.loads(out.read_text()) if out.exists() else {}), **res}, open(out, "w"), indent=1)
