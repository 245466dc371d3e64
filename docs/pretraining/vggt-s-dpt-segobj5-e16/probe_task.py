# Diagnostic beside notes.md (not project code): both held-out tasks' scenes hold both targets (the alphabet soup and
# the cream cheese are in every scene of LIBERO-Object tasks 0 and 1; only salad dressing vs orange juice tells the tasks
# apart), so backbone-eval's probe must first tell which task a scene is before it can regress that task's target:
# the policy has the instruction for that, the probe does not. Here the same probe (policy/backbones/probe.py, the same
# split, steps and seed) (a) as backbone-eval runs it, (b) fitted per task (two probes, each on its task's training
# scenes), (c) given the task as input (its one-hot as two more channels of every token), for the model,
# its random init and the oracle. Run: PYTHONPATH=. python docs/pretraining/vggt-s-dpt-segobj5-e16/probe_task.py A/backbones/<run>
import sys, json, numpy as np, torch
run = sys.argv[1]; sys.argv = sys.argv[:1]
torch.set_num_threads(1)
from pathlib import Path
from pipeline.backbone_eval import BackboneEvalConfig, held_out_scenes, load_scenes, predict
from policy.backbones import probe as P
from policy.backbones.pretrain_run import load_pretrained

run = Path(run)
cfg = BackboneEvalConfig(backbone=str(run), n=150, workers=1, artifacts=str(run.parent.parent), progress=False)
paths = held_out_scenes(cfg)
scenes = load_scenes(paths)
task = np.array([0 if "alphabet_soup" in p.name else 1 for p in paths])
N = len(paths)
order = np.random.default_rng(0).permutation(N)                 # backbone-eval's split
train_idx, test_idx = np.sort(order[: 2 * N // 3]), np.sort(order[2 * N // 3:])


def with_task(tokens):
    """The task's one-hot as two more channels of every token, before the probe's pointwise map + ReLU (so it can gate
    which patches count, as the policy's instruction can; appended after the pooling it could only shift the output)."""
    t = np.asarray(tokens, dtype=np.float32)
    onehot = np.eye(2, dtype=np.float32)[task][:, None, None, None, :]
    return np.concatenate([t, np.broadcast_to(onehot, (*t.shape[:-1], 2))], axis=-1)


def rows(tokens):
    a = P.probe_error(tokens, scenes["xy"], train_idx, test_idx)
    per = []
    for t in (0, 1):
        tri, tei = train_idx[task[train_idx] == t], test_idx[task[test_idx] == t]
        r = P.probe_error(tokens, scenes["xy"], tri, tei)
        per.append((r["probe_err_cm"], r["probe_mean_cm"], len(tei)))
    n = sum(p[2] for p in per)
    b = {"probe_err_cm": sum(p[0] * p[2] for p in per) / n, "probe_mean_cm": sum(p[1] * p[2] for p in per) / n,
         "by_task": [{"task": t, "err_cm": round(p[0], 3), "mean_cm": round(p[1], 3), "test": p[2]} for t, p in enumerate(per)]}
    c = P.probe_error(with_task(tokens), scenes["xy"], train_idx, test_idx)
    return {"as_backbone_eval": {k: round(v, 3) for k, v in a.items()},
            "per_task": {k: (round(v, 3) if isinstance(v, float) else v) for k, v in b.items()},
            "task_input": {k: round(v, 3) for k, v in c.items()}}


model, spec = load_pretrained(run); model.eval()
ri, _ = load_pretrained(run.parent / "vggt-s-dpt-random-init"); ri.eval(); ri.freeze_aggregator = True
res = {"run": run.name, "scenes": N, "train": len(train_idx), "test": len(test_idx),
       "model": rows(predict(model, scenes, spec.n_classes)["tokens"]),
       "random_init": rows(predict(ri, scenes, spec.n_classes)["tokens"]),
       "oracle": rows(scenes["oracle"])}
print(json.dumps(res, indent=1))
out = Path(__file__).with_name("probe_task.json")
json.dump({**(json.loads(out.read_text()) if out.exists() else {}), run.name: res}, open(out, "w"), indent=1)
