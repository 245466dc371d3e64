"""Usage: python head_comparison.py STEPS patch,dpt [DATA_ROOT]. Heads-only on the frozen vggt-s-sim
aggregator: the patch depth head against the DPT head, same steps, then held-out depth (the backbone-eval scenes). Measures whether the head or the tokens limit depth."""
import json, sys, time
from pathlib import Path
import torch
sys.path.insert(0, str(Path(__file__).resolve().parents[3]))   # the repository
from policy.backbones.pretrain_run import PretrainSpec, Pretrainer, load_sets, load_pretrained
from pipeline.backbone_eval import load_scenes, predict, measure
torch.set_num_threads(1)
steps = int(sys.argv[1]); heads = sys.argv[2].split(",")
A = Path(sys.argv[3] if len(sys.argv) > 3 else "/work/ptart")   # the data root of the vggt-s-sim run
agg = A / "backbones/vggt-s-sim/aggregator.safetensors"
sets = load_sets(A / "pretrain/sets", 4)
scenes = load_scenes(sorted((A / "pretrain/eval_sets").rglob("*.npz")))
res = {}
for head in heads:
    out = A / "backbones" / f"heads-{head}_{steps}"
    t = time.perf_counter()
    spec = PretrainSpec(config="vggt-s", steps=steps, batch=4, views=4, lr=3e-4, warmup=50, depth_head=head,
                        freeze_aggregator=True, init_from=str(agg), val_sets=32, val_every=10**9, save_every=100, log_every=10)
    Pretrainer(spec, sets, out, progress=False).run()
    took = time.perf_counter() - t
    model, s = load_pretrained(out)
    pred = predict(model, scenes, s.n_classes)
    m = measure(pred, scenes["views"])
    res[head] = {"depth_absrel": m["depth_absrel"], "depth_delta1": m["depth_delta1"], "by_view": m["depth_absrel_by_view"],
                 "train_min": took / 60}
    print(head, json.dumps(res[head]), flush=True)
json.dump(res, open(Path(__file__).with_name("head_comparison.json"), "w"), indent=1)
