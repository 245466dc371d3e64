"""Policy networks and the trainer on a tiny feature store (vggt-tiny, six short demos)."""
import shutil

import numpy as np
import pytest
import torch

from cache.store import FeatureStore
from conftest import metrics_rows as rows
from conftest import small_policy, train_run
from policy.checkpoint import build_from_checkpoint, load_checkpoint
from policy.heads import MLPHead, MLPHeadConfig


def test_policy_overfits_a_handful_of_demos(tiny_store, tmp_path):
    ckpt = train_run(tiny_store, tmp_path / "overfit", steps=150, batch=16, val_frac=0.0, log_every=10,
                     val_every=1000, ckpt_every=1000)
    r = rows(ckpt.parent)
    first, last = r[0]["train_loss"], r[-1]["train_loss"]
    assert last < first / 10, (first, last)
    assert (ckpt.parent / "loss.png").stat().st_size > 1000
    ck = load_checkpoint(ckpt)
    for key in ("policy_config", "backbone", "layers", "image_size", "views", "normalization", "lang_emb",
                "tasks", "code_version", "preprocess", "inputs"):
        assert key in ck, key
    assert ck["format"] == 2 and ck["inputs"] == ["tokens"] and ck["ddp"] is None
    assert ck["views"] == ["agentview", "wrist"] and ck["layers"] == [0, 1, 2, 3] and ck["image_size"] == 126
    assert ck["backbone"]["weights"] == "random:vggt-tiny:0" and ck["lang_emb"].shape == (1, 384)
    # the saved policy predicts the training chunks it fitted
    model = build_from_checkpoint(ck)
    from cache.dataset import TimestepBatches, to_torch
    b = to_torch(TimestepBatches(tiny_store, batch_size=32, chunk=10).batch(5))
    pred = model.predict(b)
    err = (((pred - b["actions"]) ** 2).mean(-1) * b["mask"]).sum() / b["mask"].sum()
    assert float(err) < first / 10


def test_padded_chunk_positions_do_not_contribute():
    head = MLPHead(MLPHeadConfig(d_in=16, hidden=16, chunk=4))
    h = torch.randn(3, 16, requires_grad=True)
    target = torch.rand(3, 4, 7) * 2 - 1
    mask = torch.tensor([[1, 1, 1, 1], [1, 1, 0, 0], [1, 0, 0, 0]], dtype=torch.bool)
    loss_a, _ = head.loss(h, target, mask)
    (ga,) = torch.autograd.grad(loss_a, h)
    target_b = target.clone()
    target_b[~mask] = 123.0                      # garbage where the episode has ended
    loss_b, _ = head.loss(h, target_b, mask)
    (gb,) = torch.autograd.grad(loss_b, h)
    assert torch.equal(loss_a, loss_b) and torch.equal(ga, gb)
    pred = head(h).detach()
    manual = ((pred - target) ** 2).mean(-1)[mask].mean()
    assert torch.allclose(loss_a, manual)


def test_l1_head_fits_the_median_where_mse_fits_the_mean():
    """Two demos disagree at one state (0.9 and -0.9) and a third agrees with the first: MSE settles at
    their mean (0.3), L1 at their median (0.9, one of the demos' actions), which is why ACT uses it."""
    from policy.training import parse_head_options
    assert parse_head_options("mlp", "loss=l1") == {"loss": "l1"}
    with pytest.raises(ValueError, match="valid: mse, nll, l1"):
        MLPHead(MLPHeadConfig(d_in=4, hidden=8, chunk=1, loss="huber"))
    target = torch.tensor([0.9, -0.9, 0.9]).view(3, 1, 1).expand(3, 1, 7)
    mask = torch.ones(3, 1, dtype=torch.bool)
    fitted = {}
    for loss in ("mse", "l1"):
        torch.manual_seed(0)
        head = MLPHead(MLPHeadConfig(d_in=4, hidden=8, chunk=1, loss=loss))
        h = torch.ones(3, 4)                     # one state, three labels
        opt = torch.optim.Adam(head.parameters(), lr=1e-2)
        for _ in range(1500):
            opt.zero_grad()
            value, info = head.loss(h, target, mask)
            value.backward()
            opt.step()
        assert loss in info
        fitted[loss] = head(h[:1]).mean().item()
    assert abs(fitted["mse"] - 0.3) < 0.03, fitted
    assert abs(fitted["l1"] - 0.9) < 0.03, fitted


def test_resume_reproduces_the_uninterrupted_losses_exactly(tiny_store, tmp_path):
    full = train_run(tiny_store, tmp_path / "full")
    part = train_run(tiny_store, tmp_path / "part", steps=6)
    assert load_checkpoint(part)["step"] == 6
    resumed = train_run(tiny_store, tmp_path / "part", resume=True)
    a, b = rows(full.parent), rows(resumed.parent)
    assert [x["step"] for x in b] == list(range(1, 13))
    assert [x["train_loss"] for x in a] == [x["train_loss"] for x in b]
    assert [x["val_loss"] for x in a] == [x["val_loss"] for x in b]
    sa, sb = load_checkpoint(full)["model"], load_checkpoint(resumed)["model"]
    assert all(torch.equal(sa[k], sb[k]) for k in sa)


def test_causal_mask_hides_the_action_token_from_earlier_tokens():
    model = small_policy()
    batch = {"tokens": torch.randn(2, 2, 4, 86, 128), "lang": torch.randn(2, 384), "proprio": torch.randn(2, 8)}
    seq = model.sequence(batch)                                   # [lang, agent, wrist, proprio, ACTION]
    assert seq.shape == (2, 5, 512)
    out = model.trunk(seq)
    seq2 = seq.clone()
    seq2[:, -1] += 5.0                                            # change only the ACTION token
    out2 = model.trunk(seq2)
    assert torch.equal(out[:, :-1], out2[:, :-1]) and not torch.allclose(out[:, -1], out2[:, -1])
    seq3 = seq.clone()
    seq3[:, 0] += 5.0                                             # the ACTION token sees the language token
    assert not torch.allclose(model.trunk(seq3)[:, -1], out[:, -1])


def test_projector_shared_or_per_view():
    shared, per_view = small_policy(), small_policy()
    per_view.cfg.projector.shared = False
    from policy.projector import Projector
    p = Projector(per_view.cfg.projector, 2)
    assert len(shared.projector.views) == 1 and len(p.views) == 2
    x = torch.randn(3, 2, 4, 86, 128)
    y = shared.projector(x)
    assert y.shape == (3, 2, 512)
    swapped = shared.projector(x.flip(1))                         # shared weights: views are symmetric
    assert torch.allclose(y.flip(1), swapped, atol=1e-6)
    with pytest.raises(ValueError, match="expects 4 layers x 128 channels"):
        shared.projector(torch.randn(1, 2, 3, 86, 128))


def test_incomplete_store_and_bad_configs_are_refused(tiny_store, tmp_path):
    broken = tmp_path / "broken.zarr"
    shutil.copytree(tiny_store, broken)
    s = FeatureStore(broken, mode="r+")
    s.root["done"][2] = False
    with pytest.raises(ValueError, match="is incomplete: 1 of 6 demos not done"):
        train_run(broken, tmp_path / "t")
    with pytest.raises(ValueError, match="unknown head 'diffusion'; valid: mlp"):
        train_run(tiny_store, tmp_path / "t", head="diffusion")
    with pytest.raises(ValueError, match="unknown policy 'oracle'; valid: geoaware"):
        train_run(tiny_store, tmp_path / "t", policy="oracle")
    with pytest.raises(ValueError, match="steps must be >= 1"):
        train_run(tiny_store, tmp_path / "t", steps=0)
    with pytest.raises(FileNotFoundError, match="--resume: no checkpoint"):
        train_run(tiny_store, tmp_path / "never", resume=True)
    from pipeline.train import TrainStageConfig, run      # the stage checks the store's suite
    with pytest.raises(ValueError, match="is for suite 'object', not 'spatial'"):
        run(TrainStageConfig(suite="spatial", store=str(tiny_store), artifacts=str(tmp_path)), progress=False)


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(tiny_store, tmp_path, monkeypatch):
    import policy.training as T
    real = T.to_torch
    calls = {"n": 0}

    def poisoned(batch, device="cpu", dtype=torch.float32):
        out = real(batch, device, dtype)
        calls["n"] += 1
        if calls["n"] == 9:                                       # step 9: NaN features
            out["tokens"] = out["tokens"] * float("nan")
        return out

    monkeypatch.setattr(T, "to_torch", poisoned)
    with pytest.raises(FloatingPointError, match=r"non-finite loss nan at step 8.*step 6\) is kept"):
        train_run(tiny_store, tmp_path / "nan", ckpt_every=3, val_every=100)
    assert load_checkpoint(tmp_path / "nan" / "last.pt")["step"] == 6


def test_torchrun_two_ranks_train_with_ddp(tiny_store, tmp_path):
    import subprocess
    import sys
    from pathlib import Path
    torchrun = Path(sys.executable).parent / "torchrun"
    r = subprocess.run([str(torchrun), "--standalone", "--nproc_per_node=2", "-m", "pipeline", "train", "--suite", "object",
                        "--store", str(tiny_store), "--steps", "4", "--batch", "4", "--log-every", "2", "--val-every", "4",
                        "--run-name", "ddp", "--artifacts", str(tmp_path)],
                       cwd=Path(__file__).resolve().parent.parent, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    ckpt = tmp_path / "runs" / "ddp" / "last.pt"
    assert r.stdout.strip().splitlines()[-1] == str(ckpt)           # printed once, by rank 0
    assert load_checkpoint(ckpt)["step"] == 4
    assert [x["step"] for x in rows(ckpt.parent)] == [2, 4]
    ck = load_checkpoint(ckpt)
    assert not any(k.startswith("module.") for k in ck["model"])
    # the ranks sampled different batches, yet DDP kept their weights identical, and they moved
    sums = ck["ddp"]["weight_checksums"]
    assert ck["ddp"]["world"] == 2 and len(sums) == 2 and sums[0] == sums[1]
    from policy.checkpoint import build_from_checkpoint
    from policy.factory import build_policy
    from policy.trunk_policy import PolicyConfig
    from policy.training import weights_checksum
    assert weights_checksum(build_from_checkpoint(ck)) == pytest.approx(sums[0], rel=1e-12)
    torch.manual_seed(0)                                              # the weights every rank started from
    start = dict(build_policy(PolicyConfig.from_dict(ck["policy_config"])).named_parameters())
    moved = [k for k, w in start.items() if not torch.equal(w.detach(), ck["model"][k])]
    assert len(moved) > len(start) // 2, f"only {len(moved)} of {len(start)} parameter tensors changed"
    assert weights_checksum(build_policy(PolicyConfig.from_dict(ck["policy_config"]))) != sums[0]


def _run_cli_fresh(code: str, timeout: int = 120):
    """`code` in a fresh interpreter at the repository root; (completed process, wall seconds)."""
    import subprocess
    import sys
    import time
    from pathlib import Path
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parent.parent,
                       capture_output=True, text=True, timeout=timeout)
    return r, time.perf_counter() - t0


def test_peek_reads_a_checkpoint_without_torch_as_load_does(tiny_ckpt, tmp_path):
    from policy.checkpoint import TensorPlaceholder, peek_checkpoint
    full, peek = load_checkpoint(tiny_ckpt), peek_checkpoint(tiny_ckpt)
    assert set(peek) == set(full)
    for k in ("format", "stage", "step", "suite", "train_config", "policy_config", "inputs", "tasks", "layers", "store"):
        assert peek[k] == full[k], k
    assert np.array_equal(peek["lang_emb"], full["lang_emb"])
    assert all(isinstance(v, TensorPlaceholder) for v in peek["model"].values())
    code = ("import sys; from policy.checkpoint import peek_checkpoint; "
            f"ck = peek_checkpoint({str(tiny_ckpt)!r}); assert 'torch' not in sys.modules; print(ck['step'])")
    r, _ = _run_cli_fresh(code)
    assert r.returncode == 0 and r.stdout.split() == ["4"], r.stderr[-2000:]
    (tmp_path / "junk.pt").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        peek_checkpoint(tmp_path / "junk.pt")


def test_rerun_on_a_finished_run_stops_before_building_anything(tiny_store, tmp_path, monkeypatch):
    """A complete run: train() returns its last.pt without opening the store's batches or building the
    model (RESUME=1, or the very same settings); the stage says so without importing torch."""
    import policy.training as T
    ckpt = train_run(tiny_store, tmp_path / "runs" / "r", steps=4, val_every=2, ckpt_every=2)
    before = {p.name: p.stat().st_mtime_ns for p in ckpt.parent.iterdir()}

    def no(*a, **k):
        raise AssertionError("built on a finished run")
    monkeypatch.setattr(T.Trainer, "__init__", no)
    assert train_run(tiny_store, ckpt.parent, steps=4, val_every=2, ckpt_every=2) == ckpt           # same settings
    assert train_run(tiny_store, ckpt.parent, steps=3, lr=5e-4, resume=True) == ckpt                # resume, fewer steps
    with pytest.raises(AssertionError, match="built on a finished run"):                          # more steps: train
        train_run(tiny_store, ckpt.parent, steps=6, resume=True)
    with pytest.raises(AssertionError, match="built on a finished run"):                          # other settings, no
        train_run(tiny_store, ckpt.parent, steps=4, val_every=2, ckpt_every=2, lr=5e-4)            # resume: the loop refuses
    monkeypatch.undo()
    with pytest.raises(ValueError, match="already has a checkpoint; pass --resume 1"):
        train_run(tiny_store, ckpt.parent, steps=4, val_every=2, ckpt_every=2, lr=5e-4)
    args = ["train", "--suite", "object", "--store", str(tiny_store), "--steps", "4", "--batch", "8", "--log-every", "1",
            "--val-every", "2", "--ckpt-every", "2", "--val-batches", "1", "--run-name", "r", "--artifacts", str(tmp_path)]
    code = ("import sys; from pipeline.__main__ import main; "
            f"rc = main({args!r}); assert rc == 0, rc; "
            "heavy = [m for m in ('torch', 'mujoco', 'robosuite') if m in sys.modules]; assert not heavy, heavy; "
            "print('early exit ok')")
    r, took = _run_cli_fresh(code)
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"{ckpt} is complete (4 steps, 4 asked); nothing to do" in r.stdout and "early exit ok" in r.stdout
    assert {p.name: p.stat().st_mtime_ns for p in ckpt.parent.iterdir()} == before                  # nothing rewritten
    print(f"train rerun on a finished run: {took:.2f} s wall (fresh interpreter)")


def test_a_sigterm_stops_after_the_step_in_flight_with_its_checkpoint_and_resume_loses_nothing(tiny_store, tmp_path,
                                                                                                 monkeypatch):
    import os
    import signal

    import policy.training as T
    full = train_run(tiny_store, tmp_path / "full", val_every=100)
    real, calls = T.to_torch, {"n": 0}

    def signalled(batch, device="cpu", dtype=torch.float32):
        calls["n"] += 1
        if calls["n"] == 8:                                          # a scheduler's SIGTERM during step 8
            os.kill(os.getpid(), signal.SIGTERM)
        return real(batch, device, dtype)

    monkeypatch.setattr(T, "to_torch", signalled)
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(T.TrainingStopped, match=r"stopped by SIGTERM after step 8 of 12; .*last.pt holds step 8") as e:
        train_run(tiny_store, tmp_path / "part", val_every=100, log_every=5)   # checkpoints every 6: 8 is the signal's
    assert e.value.signum == signal.SIGTERM and signal.getsignal(signal.SIGTERM) is before   # the handler is restored
    assert load_checkpoint(tmp_path / "part" / "last.pt")["step"] == 8
    assert [x["step"] for x in rows(tmp_path / "part")] == [5, 8]             # the stop step is logged too
    monkeypatch.undo()
    resumed = train_run(tiny_store, tmp_path / "part", val_every=100, log_every=5, resume=True)
    per_step = {x["step"]: x["train_loss"] for x in rows(full.parent)}        # logged every step
    got = {x["step"]: x["train_loss"] for x in rows(resumed.parent)}
    assert list(got) == [5, 8, 10, 12]
    assert got[8] == pytest.approx(np.mean([per_step[k] for k in (6, 7, 8)]), rel=1e-12)
    assert got[10] == pytest.approx(np.mean([per_step[k] for k in (9, 10)]), rel=1e-12)   # resumed: the same losses
    sa, sb = load_checkpoint(full)["model"], load_checkpoint(resumed)["model"]
    assert all(torch.equal(sa[k], sb[k]) for k in sa)


def test_stop_signal_takes_the_first_signal_and_lets_the_second_through():
    import os
    import signal
    import time

    from policy.training import StopSignal
    started_with = signal.signal(signal.SIGINT, signal.default_int_handler)   # as in a terminal, even when this runs
    try:                                                                     # as a background job (SIGINT ignored)
        with StopSignal() as stop:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)
            assert stop.requested == signal.SIGINT                       # noted, the loop goes on
            with pytest.raises(KeyboardInterrupt):                        # a second Ctrl-C: at once
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(1)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        signal.signal(signal.SIGINT, signal.SIG_IGN)                     # a shell's background job ignores SIGINT
        with StopSignal() as stop:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)
            assert stop.requested is None
    finally:
        signal.signal(signal.SIGINT, started_with)


def rank_pid(launcher: int, rank: int) -> int:
    """The pid of torchrun's worker process of `rank` (read from /proc: children and their RANK)."""
    from pathlib import Path
    kids = [int(k) for t in Path(f"/proc/{launcher}/task").iterdir() for k in (t / "children").read_text().split()]
    for k in kids:
        env = Path(f"/proc/{k}/environ").read_bytes().split(b"\0")
        if f"RANK={rank}".encode() in env:
            return k
    raise AssertionError(f"no worker of rank {rank} among {kids}")


@pytest.mark.parametrize("ranks", [1, 2])
def test_sigterm_to_the_cli_or_to_one_ddp_rank_stops_every_rank_at_one_checkpointed_step(tiny_store, tmp_path, ranks):
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path
    launcher = ([str(Path(sys.executable).parent / "torchrun"), "--standalone", f"--nproc_per_node={ranks}"]
                if ranks > 1 else [sys.executable])
    run = tmp_path / "runs" / "stop"
    p = subprocess.Popen(launcher + ["-m", "pipeline", "train", "--suite", "object", "--store", str(tiny_store),
                                     "--steps", "100000", "--batch", "4", "--log-every", "1", "--val-every", "100000",
                                     "--ckpt-every", "100000", "--run-name", "stop", "--artifacts", str(tmp_path)],
                         cwd=Path(__file__).resolve().parent.parent, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    deadline = time.time() + 240
    metrics = run / "metrics.jsonl"      # counted in finished lines: a row may be mid-write when it is read
    while not (metrics.exists() and metrics.read_text().count("\n") >= 3) and time.time() < deadline and p.poll() is None:
        time.sleep(0.5)
    if ranks == 1:
        p.send_signal(signal.SIGTERM)
    else:                                  # one rank only: the other stops at the same step, or it would hang
        os.kill(rank_pid(p.pid, 1), signal.SIGTERM)
    try:
        out, err = p.communicate(timeout=120)
    finally:
        p.kill()
    assert p.returncode != 0 and "training stopped by SIGTERM after step" in err, err[-2000:]
    step = load_checkpoint(run / "last.pt")["step"]
    assert 3 <= step < 100000 and rows(run)[-1]["step"] == step            # the step in flight, written before exit
    assert err.count(f"interrupted: training stopped by SIGTERM after step {step} of 100000") == ranks   # ranks agree
    if ranks == 1:
        assert p.returncode == 128 + signal.SIGTERM


def test_a_control_resumes_from_any_store_of_its_demos_a_token_policy_only_from_its_own(tiny_store, cache_demo_dir,
                                                                                          tmp_path):
    """The controls read actions, proprio and state, no tokens: a learning check with another backbone in the
    same folder resumes (or finds finished) the controls trained from the first backbone's store, with the
    losses of the uninterrupted run; a GeoAware run refuses the other backbone's store, and a control refuses
    a store of other demo files."""
    import zarr

    from pipeline.features import FeaturesConfig, run
    other = run(FeaturesConfig(suite="object", data=str(cache_demo_dir), backbone="vggt-tiny", layers="0,1",
                               out=str(tmp_path / "layers01.zarr"), batch=5), progress=False).path
    assert FeatureStore(other).fingerprint["layers"] != FeatureStore(tiny_store).fingerprint["layers"]
    full = train_run(tiny_store, tmp_path / "full", policy="state")
    train_run(tiny_store, tmp_path / "part", policy="state", steps=6)
    resumed = train_run(other, tmp_path / "part", policy="state", resume=True)
    assert [x["train_loss"] for x in rows(full.parent)] == [x["train_loss"] for x in rows(resumed.parent)]
    assert load_checkpoint(resumed)["step"] == 12
    train_run(tiny_store, tmp_path / "geo", steps=6)
    with pytest.raises(ValueError, match="trained on another feature store .another backbone or layers"):
        train_run(other, tmp_path / "geo", resume=True)
    moved = tmp_path / "other_demos.zarr"
    shutil.copytree(tiny_store, moved)
    g = zarr.open_group(str(moved), mode="r+")
    fp = dict(g.attrs["fingerprint"])
    fp["sources"] = {k: "0" * 64 for k in fp["sources"]}
    g.attrs["fingerprint"] = fp
    with pytest.raises(ValueError, match="trained on another feature store .other demo files"):
        train_run(moved, tmp_path / "part", policy="state", resume=True)
