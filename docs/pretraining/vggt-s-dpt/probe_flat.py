# Diagnostic beside notes.md (not project code): does a probe that keeps each patch's position read the can
# from the frozen tokens, where the projector-shaped probe (average pooling) does not? The N = 150 held-out
# scenes and split of backbone-eval; per patch a linear map to 4 channels + ReLU, flattened over patches,
# views and layers, then a linear map to (x, y); 600 AdamW steps as policy/backbones/probe.py.
# Run: PYTHONPATH=. python docs/pretraining/vggt-s-dpt/probe_flat.py (after the N = 150 backbone-eval).
import sys, json, time, numpy as np, torch
sys.argv = sys.argv[:1]
torch.set_num_threads(1)
from pathlib import Path
from pipeline.backbone_eval import BackboneEvalConfig, held_out_scenes, load_scenes, predict
from policy.backbones.pretrain_run import load_pretrained
from policy.backbones.probe import probe_error
cfg = BackboneEvalConfig(backbone="/work/ptart/backbones/vggt-s-dpt", n=150, workers=1, artifacts="/work/ptart", progress=False)
paths = held_out_scenes(cfg); scenes = load_scenes(paths); N = len(paths)
order = np.random.default_rng(0).permutation(N); tr, te = np.sort(order[:2*N//3]), np.sort(order[2*N//3:])
def flat_probe(tokens, xy, tr, te, steps=600, lr=3e-3, wd=1e-3, width=4, seed=0):
    torch.manual_seed(seed)
    x = torch.as_tensor(tokens, dtype=torch.float32)          # N V L P C
    mu = x[tr].mean(dim=(0, 3), keepdim=True); sd = x[tr].std(dim=(0, 3), keepdim=True).clamp(min=1e-6)
    x = (x - mu) / sd
    y = torch.as_tensor(xy); ym, ys = y[tr].mean(0), y[tr].std(0)
    Nn, V, L, P, C = x.shape
    conv = torch.nn.Linear(C, width); out = torch.nn.Linear(V * L * P * width, 2)
    opt = torch.optim.AdamW([*conv.parameters(), *out.parameters()], lr=lr, weight_decay=wd)
    f = lambda idx: out(torch.relu(conv(x[idx])).reshape(len(idx), -1))
    for _ in range(steps):
        loss = ((f(torch.as_tensor(tr)) - (y[tr] - ym) / ys) ** 2).mean(); opt.zero_grad(); loss.backward(); opt.step()
    with torch.no_grad():
        p = f(torch.arange(Nn)) * ys + ym
    e = lambda idx: float((p[idx] - y[idx]).norm(dim=-1).mean() * 100)
    return {"flat_err_cm": e(te), "flat_train_cm": e(tr)}
res = {}
for name, path in (("vggt-s-dpt", "/work/ptart/backbones/vggt-s-dpt"), ("random init", "/work/ptart/backbones/vggt-s-dpt-random-init")):
    t = time.time()
    model, spec = load_pretrained(Path(path)); model.eval()
    tok = predict(model, scenes, spec.n_classes)["tokens"]
    P = tok.shape[3]; patches = tok[:, :, :, P - 81:]           # the 81 patch tokens (special tokens first)
    res[name] = {**flat_probe(patches, scenes["xy"], tr, te), "pooled_patches": probe_error(patches, scenes["xy"], tr, te)["probe_err_cm"]}
    print(name, res[name], round(time.time() - t), flush=True)
o = scenes["oracle"]
res["oracle"] = flat_probe(o, scenes["xy"], tr, te)
print("oracle", res["oracle"]); json.dump(res, open("/tmp/pp/probe2.json", "w"), indent=1)
