"""`make train HEAD=vqbet`: two stages in one run, resumable in either, and `make eval` on the result."""
import json

import pytest
import torch

import policy.training as training
from conftest import train_run
from policy.checkpoint import build_from_checkpoint, load_checkpoint

VQ = dict(head="vqbet", vq_steps=40, vq_batch=64, steps=12, batch=8, log_every=5, val_every=20, ckpt_every=20,
          threads=2, head_options="codebook_size=8")


def vq_run(store, run_dir, **kw):
    return train_run(store, run_dir, **{**VQ, **kw})


def test_two_stages_report_held_out_reconstruction(tiny_store, tmp_path):
    ckpt = vq_run(tiny_store, tmp_path / "vq")
    ck = load_checkpoint(ckpt)
    assert ck["stage"] == 2 and ck["step"] == 12
    assert ck["policy_config"]["head_config"]["codebook_size"] == 8
    vq = ck["vqvae"]
    rows = [json.loads(x) for x in (ckpt.parent / "vqvae.jsonl").read_text().splitlines()]
    assert [r["vq_step"] for r in rows] == [5, 10, 15, 20, 25, 30, 35, 40]
    assert rows[-1]["recon_l1"] < rows[0]["recon_l1"]                    # stage 1 learns
    # held out, measured at steps 20 and 40: it improves, and beats a decoder that outputs zeros (the chunks'
    # mean |a| is about (6 x 0.25 + 1) / 7 = 0.36: uniform(-0.5, 0.5) on 6 dimensions, gripper +-1)
    assert vq["steps"] == 40 and vq["val_recon_l1"] == pytest.approx(rows[-1]["val_recon_l1"])
    assert vq["val_recon_l1"] < rows[3]["val_recon_l1"] and vq["val_recon_l1"] < 0.3
    model = build_from_checkpoint(ck)
    assert bool(model.head.vq_trained) and not any(p.requires_grad for p in model.head.vqvae.parameters())
    out = model.predict({"tokens": torch.randn(3, 2, 4, 86, 128), "lang": torch.randn(3, 384),
                         "proprio": torch.randn(3, 8)})
    assert out.shape == (3, 10, 7) and float(out.abs().max()) <= 1.0


class Stop(Exception):
    pass


@pytest.mark.parametrize("stop_stage", [1, 2])
def test_resume_in_either_stage_reproduces_the_uninterrupted_run(tiny_store, tmp_path, monkeypatch, stop_stage):
    ref = load_checkpoint(vq_run(tiny_store, tmp_path / "ref", steps=24))
    real_save = training.save_checkpoint

    def save_then_die(obj, path):
        real_save(obj, path)
        if obj["stage"] == stop_stage and (obj.get("vq_step") == 20 if stop_stage == 1 else obj["step"] == 20):
            raise Stop

    monkeypatch.setattr(training, "save_checkpoint", save_then_die)
    with pytest.raises(Stop):
        vq_run(tiny_store, tmp_path / "cut", steps=24)
    monkeypatch.setattr(training, "save_checkpoint", real_save)
    partial = load_checkpoint(tmp_path / "cut" / "last.pt")
    assert partial["stage"] == stop_stage
    got = load_checkpoint(vq_run(tiny_store, tmp_path / "cut", steps=24, resume=True))
    assert got["step"] == ref["step"] == 24
    for k, v in ref["model"].items():
        assert torch.equal(v, got["model"][k]), k


def test_bad_head_option_is_refused(tiny_store, tmp_path):
    with pytest.raises(ValueError, match="primary_weight"):
        vq_run(tiny_store, tmp_path / "bad", head_options="nonsense=3")


def test_eval_runs_a_vqbet_checkpoint_unchanged(tiny_store, tmp_path):
    from pipeline.eval import EvalConfig, evaluate
    ckpt = vq_run(tiny_store, tmp_path / "vq", vq_steps=10, steps=4)
    out = evaluate(EvalConfig(suite="object", ckpt=str(ckpt), views="original", episodes=1, max_steps=3, workers=1,
                              sample=True, temperature=0.5, name="vq"), progress=False)
    eps = json.loads((out / "eval.json").read_text())["episodes"]
    assert len(eps) == 1 and next(iter(eps.values()))["steps"] == 3
