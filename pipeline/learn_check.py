"""`make learn-check [PROTOCOL=wide|fixed] [POLICY=state,blind,geoaware[,oracle]] [STEPS=8000] [SEED=0] [EPISODES=20] [RW_EPISODES=..] [WORKERS=2]`

Does the whole loop learn, and does the vision policy use its images? Unit tests prove the parts; a
misaligned observation/action index, a flip or resize that differs between the cache and the live
path, a normalisation saved but not applied, or a wrong gripper sign all train happily and then
succeed 0% of the time. This experiment runs the real loop on the CPU and reports success in the
simulator, next to two controls:

  scripted demos (N per task, two LIBERO-Object tasks) -> features with a small RANDOM-WEIGHT VGGT
  (`vggt-tiny`: the pretrained weights are not available here) -> train -> evaluate;
  * `geoaware`: the vision policy (MLP head);
  * `state`: a DIAGNOSTIC control whose vision tokens are replaced by the simulator's object poses:
    it separates "the pipeline is wrong" from "the features are weak";
  * `blind`: the same language, proprio, trunk and head with no observation at all: what the tasks
    allow without seeing. A vision policy uses its images only if it beats the blind control on the
    same episodes (paired 95% interval of the difference above 0);
  * `baku` (opt-in: `POLICY=state,blind,geoaware,baku`): the BAKU baseline, its ResNet-18 + FiLM encoder
    trained from scratch on the demos' frames (a second, image-only store at `--baku-image-size`), so
    it needs no pretrained weights at all: the one vision policy here whose images can carry
    information without VGGT's weights;
  * `evo0` (opt-in): Evo-0 BAKU, BAKU's encoder with the random-weight backbone's final-layer tokens
    fused in by cross-attention (a third store: those tokens and the frames); BAKU's steps and batch;
  * `baku_views` (opt-in, LIBERO): BAKU trained on the demos seen from `--baku-extra-views` more cameras too
    (drawn once like the pretraining cameras, none within 10 degrees of an evaluation view; the demos'
    states re-rendered there, `make render`): the data-augmentation answer to a moving camera; BAKU's
    recipe, steps and batch;
  * `oracle` (opt-in): the GeoAware policy on the ORACLE backbone (policy/backbones/oracle.py: the
    simulator's depth, segmentation and cameras as tokens, re-rendered from the demos' states and
    rendered live in evaluation): the geometry ceiling of the token path, a DIAGNOSTIC like the state
    control. Target: it beats the blind control and comes within 15 points of the state control.

Budgets: every policy (all of them train the same trunk) gets `--steps` and `--batch` unless
`--state-steps` (the controls), `--baku-steps` or `--baku-batch` (the frame policies) override them;
the report lists each policy's steps and batch.

Protocol `wide` (default): demos start from `wide` placements (sims/libero/placement.py: objects and the
basket spread over +-10 cm), evaluation from held-out `wide` placements (seeds from 100000, never a
demo's). Protocol `fixed`: LIBERO's 50 fixed init states for demos and evaluation (the previous
protocol, where the scenes barely differ and a blind policy can pass).

`SUITE=calvin`: the same check on two CALVIN env D tasks (open the drawer, move the slider left),
noise-free demos, 196 px backbone input. Protocol `wide` (default): the task's door starts anywhere in
its travel from which the task is possible (sims/calvin/env.py, WIDE_RANGES; demo try k on seed k,
evaluation from seed 100000); `seeded`: near the end of its travel, where a blind policy passes.

Everything lives under `$ARTIFACTS/learn-check/<protocol>/` (CALVIN: `learn-check/calvin_<protocol>/`); every stage resumes. Output: `report.md`
(tables with intervals, verdicts, command, seed, stage times), `curves.png`, `summary.json`.
"""
from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional

from common.files import write_json, write_text
from sims.threads import run_alone

from .config import parse
from .paths import learn_check_root, relative, run_dir
from .stats import paired_difference, unpaired_difference, wilson

BACKBONE_POLICIES = ("geoaware", "evo0")   # the policies whose features come from --backbone


def is_random_backbone(backbone: str) -> bool:
    return str(backbone) == "vggt-tiny" or str(backbone).startswith("random:")


def banner(backbone: str, policies) -> str:
    """What the check's backbone is, for the log and the report's first line: RANDOM WEIGHTS where a policy
    runs on a random-weight backbone (its numbers then test the pipeline, not the method)."""
    used = [p for p in policies if p in BACKBONE_POLICIES]
    floor = (" geoaware_random is the same architecture at random init (the method's floor, RANDOM WEIGHTS)."
             if "geoaware_random" in policies else "")
    if not used:
        return ("No policy of this check runs on the VGGT backbone." + floor) if floor else \
            "No policy of this check runs on a VGGT backbone (--backbone is unused)."
    name = str(backbone)
    if is_random_backbone(name):
        return (f"RANDOM WEIGHTS: the backbone of {', '.join(used)} is {name} with random weights (no pretrained "
                "VGGT here); its numbers test the pipeline, not the method.")
    return f"The backbone of {', '.join(used)}: {name} (weights from that file, frozen)." + floor
CONTROLS = ("state", "blind")
# Success targets on the original view (issues 14, 15). The random-weight vision policy has none: its
# numbers are reported with their intervals, whatever they are. The oracle's target is relative: within
# ORACLE_GAP of the state control (and above the blind control), issue 37.
TARGETS = {"state": 0.80, "baku": 0.50}
ORACLE_GAP = 0.15
POLICIES = ("state", "blind", "geoaware", "geoaware_random", "oracle", "baku", "evo0", "baku_views")
# the oracle row is the GeoAware policy on the oracle backbone's store; geoaware_random the GeoAware policy on
# the random-init twin of --backbone (same architecture, random weights: the method's floor)
TRAINS_AS = {"oracle": "geoaware", "geoaware_random": "geoaware", "baku_views": "baku"}


def random_weight_policies(cfg) -> tuple[str, ...]:
    """The policies whose VGGT has random weights in this check (no success target; RW_EPISODES applies)."""
    return ("geoaware_random",) + (BACKBONE_POLICIES if is_random_backbone(cfg.backbone) else ())


def policy_label(policy: str, backbone: str) -> str:
    if policy == "geoaware":
        return (f"GeoAware (vision, random-weight {backbone})" if is_random_backbone(backbone)
                else f"GeoAware (vision, pretrained {Path(str(backbone)).parent.name or backbone})")
    if policy == "evo0" and not is_random_backbone(backbone):
        return f"Evo-0 BAKU (BAKU's encoder + pretrained {Path(str(backbone)).parent.name} final-layer tokens, cross-attention)"
    return POLICY_LABEL[policy]
FRAME_POLICIES = ("baku", "evo0", "baku_views")   # train their own image encoder: BAKU's steps, batch and frame size
POLICY_LABEL = {"geoaware": "GeoAware (vision, random-weight vggt-tiny)",
                "baku": "BAKU (ResNet-18 + FiLM trained from scratch on frames)",
                "baku_views": "BAKU trained on the demos seen from extra drawn cameras too (view augmentation)",
                "evo0": "Evo-0 BAKU (BAKU's encoder + random-weight vggt-tiny final-layer tokens, cross-attention)",
                "geoaware_random": "GeoAware on the backbone's random-init twin (RANDOM WEIGHTS: the method's floor)",
                "oracle": "oracle (GeoAware on the oracle backbone: privileged simulator geometry, the geometry ceiling, DIAGNOSTIC)",
                "state": "state control (privileged poses of the task's objects, DIAGNOSTIC)",
                "blind": "blind control (no observation)"}
PROTOCOLS = ("wide", "fixed")
# Per suite: its protocols (the first is the default), default tasks, demo noise and how the report names
# them. CALVIN's demos are noise-free: with DART noise 0.1 its expert dithers to the 360-step limit
# (80 steps without noise; README, CALVIN), and its `seeded` scenes leave the handles where a blind
# policy finds them (docs/learn-check/calvin_small_noise0): `wide` spreads the task's fixture.
SUITE_DEFAULTS = {"object": {"protocols": PROTOCOLS, "tasks": "0,1", "noise": 0.1, "title": "LIBERO-Object"},
                  "calvin": {"protocols": ("wide", "seeded"), "tasks": "open_drawer,move_slider_left", "noise": 0.0,
                             "title": "CALVIN env D"}}
KEEP_RECORDED_BELOW_S = 10.0   # a stage that finds its outputs complete takes seconds: keep the time it ran


SCHEDULES = ("constant", "cosine")   # learning-rate schedules of the frame policies in the check


@dataclass
class LearnCheckConfig:
    """Learning check: demos -> features -> train -> eval on two LIBERO-Object (or CALVIN) tasks, with controls."""
    suite: str = field(default="object", metadata={"help": "object (LIBERO-Object) or calvin (CALVIN env D)"})
    protocol: Optional[str] = field(default=None, metadata={"help": "object: wide (held-out wide placements, default) or fixed (LIBERO's 50 init states); calvin: wide (the task's door anywhere in its travel, default) or seeded"})
    tasks: Optional[str] = field(default=None, metadata={"help": "tasks (default: object 0,1; calvin open_drawer,move_slider_left)"})
    n: int = field(default=50, metadata={"help": "scripted demos per task (50: after the reset fix, with the 8,000-step controls, the state control solved 90% of the held-out wide placements with 50; README)"})
    noise: Optional[float] = field(default=None, metadata={"help": "demo action noise (DART: executed, the expert's correction is the label; default: object 0.1, calvin 0)"})
    demo_size: Optional[int] = field(default=None, metadata={"help": "demo render size (default: the simulator's, LIBERO 128, CALVIN 200): a backbone pretrained at a larger input (its file records it; make features feeds it that) needs demos at least that large; a folder holds one size"})
    policies: str = field(default="state,blind,geoaware", metadata={"help": "comma-separated: state and blind (controls, quick: no tokens read), geoaware, geoaware_random (GeoAware on the random-init twin of a pretrained --backbone: the method's floor), oracle (GeoAware on the oracle backbone: the geometry ceiling, DIAGNOSTIC), baku, evo0"})
    steps: int = field(default=8000, metadata={"help": "training steps of every policy, unless --state-steps / --baku-steps override them (8000: the controls' budget since the reset fix; every trunk-based policy gets the same)"})
    baku_steps: Optional[int] = field(default=None, metadata={"help": "training steps of BAKU and Evo-0 BAKU (default: --steps; BAKU at 64 px and batch 32: 10000 steps in 69 min on 2 cores, 30% of the held-out wide placements; README)"})
    baku_batch: Optional[int] = field(default=None, metadata={"help": "training batch of BAKU and Evo-0 BAKU (default: --batch; their encoder trains: the costly step)"})
    baku_aug: str = field(default="none", metadata={"help": "image augmentation of BAKU and Evo-0 BAKU in training: none (BAKU's loader has none) or shift (DrQ random shift, +-4 px)"})
    baku_lr: Optional[float] = field(default=None, metadata={"help": "peak learning rate of BAKU and Evo-0 BAKU (default: lr)"})
    baku_schedule: str = field(default="constant", metadata={"help": "learning-rate schedule of BAKU and Evo-0 BAKU: constant (BAKU's) or cosine (linear warm-up over baku_warmup steps, then cosine decay to 0)"})
    baku_warmup: int = field(default=500, metadata={"help": "warm-up steps of baku_schedule cosine"})
    baku_extra_views: int = field(default=4, metadata={"help": "baku_views: how many extra cameras the demos are re-rendered at (drawn once, seeded, like the pretraining cameras: sims/multiview.draw_views, none within 10 degrees of an evaluation view)"})
    baku_image_size: int = field(default=64, metadata={"help": "frame size of BAKU and Evo-0 BAKU (64: a step costs 0.42 s at batch 32 on 2 cores against 1.3 s at the paper's 128, so 3.3x the steps fit the budget; README)"})
    state_steps: Optional[int] = field(default=None, metadata={"help": "training steps of each control (default: --steps; at 4000 the state control solved 70% of the held-out wide placements after the reset fix, at 8000 95%; README)"})
    proj_norm: str = field(default="none", metadata={"help": "token normalisation before the projector's conv of the token policies (geoaware, oracle): none (the paper's) or layernorm (per layer, as VGGT's own heads)"})
    batch: int = field(default=64, metadata={"help": "training batch"})
    loss: str = field(default="l1", metadata={"help": "MLP head loss of every policy (one loss for every trunk in a check): l1 (ACT's; README, learning check), mse, or nll (upstream BAKU's Gaussian NLL, 50 x MSE + a constant; make train's default for baku/evo0)"})
    lr: float = field(default=1e-4, metadata={"help": "learning rate"})
    views: str = field(default="original,unseen_left", metadata={"help": "evaluation views"})
    episodes: int = field(default=20, metadata={"help": "evaluation episodes per task and view"})
    fit_episodes: int = field(default=0, metadata={"help": "also evaluate each vision policy (not the controls) on the first view from placement seeds 0..N-1, the training demos' own scenes (a failed try has none; the results count them; `make eval HELD_OUT=0`): the fit diagnostic beside the held-out rate tells under-fitting from poor generalisation (0: skip)"})
    random_weight_episodes: Optional[int] = field(default=None, metadata={"help": "evaluation episodes per task and view of the random-weight vision policies (geoaware, evo0), their first seeds, paired with the controls' same episodes (default: all `episodes`; fewer shortens their rendered evaluation, the check's largest stage, on a slower machine)"})
    max_steps: Optional[int] = field(default=None, metadata={"help": "evaluation step limit (default: the suite's: LIBERO-Object 280, CALVIN 360)"})
    workers: int = field(default=2, metadata={"help": "simulator processes (demos and evaluation)"})
    seed: int = field(default=0, metadata={"help": "training seed"})
    backbone: str = field(default="vggt-tiny", metadata={"help": "backbone of the vision policy's features"})
    analyze_frames: int = field(default=200, metadata={"help": "demo frames `make analyze` re-renders at every evaluation view for each vision policy trained here: the cosine and invariance ratio of its visual embedding against `original`, with 95% intervals, in the report (0: skip)"})
    controls_from: Optional[str] = field(default=None, metadata={"help": "reuse the state and blind controls of an earlier check on the SAME demos instead of training them again: its folder (a learn-check protocol folder, or a committed copy such as docs/learn-check/wide_n50 with summary.json and eval_<policy>.json); refused unless its demo digests, seed, steps, batch, loss, views and episodes equal this run's; the report names the folder"})
    artifacts: Optional[str] = field(default=None, metadata={"help": "data root (the check uses <root>/learn-check/<protocol>)"})


def machine() -> str:
    """'2 CPU cores (torch kernels: AVX2), no GPU' or '16 CPU cores (...: AVX512), GPU <name>': what the
    stages ran on. The kernels' instruction set is named because it changes float rounding: runs on
    machines of different sets train and roll out differently (README, learning check)."""
    import torch
    gpu = f"GPU {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else "no GPU"
    return f"{os.cpu_count()} CPU cores (torch kernels: {torch.backends.cpu.get_cpu_capability()}), {gpu}"


def _rows(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


class Stages:
    """Runs named stages and keeps their wall times in `<root>/times.json` (the chain shared by the
    learn-check and the smoke run). A stage that finds its outputs complete keeps the time recorded
    when it did the work; a stage interrupted (error, Ctrl-C) keeps the time it had run in
    `times_partial.json`, added to its time when a later run completes it."""

    def __init__(self, tag: str, root: Path, placement: str = "fixed", suite: str = "object"):
        self.tag, self.root, self.placement, self.suite = tag, root, placement, suite
        self.path, self.partial_path = root / "times.json", root / "times_partial.json"
        self.times = json.loads(self.path.read_text()) if self.path.is_file() else {}
        self.partial = json.loads(self.partial_path.read_text()) if self.partial_path.is_file() else {}

    def __call__(self, name: str, fn):
        t = time.perf_counter()
        try:
            out = fn()
        except BaseException:
            self.partial[name] = self.partial.get(name, 0.0) + time.perf_counter() - t
            write_json(self.partial_path, self.partial)
            raise
        took = time.perf_counter() - t
        if not (took < KEEP_RECORDED_BELOW_S and name in self.times):
            took += self.partial.pop(name, 0.0)
            self.times[name] = took
            write_json(self.partial_path, self.partial)
        write_json(self.path, self.times)
        print(f"{self.tag}: {name} took {took / 60:.1f} min")
        return out

    def demos(self, tasks: str, n: int, noise: float, workers: int, size: int | None = None) -> None:
        from .demos import DemosConfig, generate
        self("demos", lambda: generate(DemosConfig(suite=self.suite, tasks=tasks, n=n, noise=noise, workers=workers,
                                                   placement=self.placement, image_size=size, artifacts=str(self.root))))

    def features(self, tasks: str, backbone: str, progress: bool, name: str = "features") -> Path:
        from .features import FeaturesConfig, run
        return self(name, lambda: run(FeaturesConfig(suite=self.suite, tasks=tasks, backbone=backbone,
                                                           artifacts=str(self.root)), progress=progress).path)

    def frames(self, tasks: str, size: int, progress: bool, extra_views: str = "") -> Path:
        """An image-only store (both views' frames at `size`) for policies that train their encoder; with
        `extra_views`, every demo again as seen from each of those re-rendered views (`views`)."""
        from .features import FeaturesConfig, run
        return self("frames views" if extra_views else "frames",
                    lambda: run(FeaturesConfig(suite=self.suite, tasks=tasks, backbone="none", images=True,
                                               policy_image_size=size, extra_views=extra_views, artifacts=str(self.root)),
                                progress=progress).path)

    def views(self, tasks: str, views: list) -> str:
        """The demos' agentview re-rendered at `views` (make render: one file per task and view, next to the
        demos; finished files are kept); returns their names for `frames(extra_views=)`."""
        from formats.demos import demo_path
        from sims.suites import parse_tasks
        from .paths import demos_dir
        from .render import render_file

        def run():
            for t in parse_tasks(self.suite, tasks):
                render_file(demo_path(demos_dir(self.suite, self.root), t.name), self.suite, views, progress=False)
        self("render views", run)
        return ",".join(v.name for v in views)

    def oracle(self, tasks: str, progress: bool) -> Path:
        """The oracle backbone's store: the demos' states re-rendered as geometry tokens (a DIAGNOSTIC)."""
        from .features import FeaturesConfig, run
        return self("features oracle", lambda: run(FeaturesConfig(suite=self.suite, tasks=tasks, backbone="oracle",
                                                                  artifacts=str(self.root)), progress=progress).path)

    def fused(self, tasks: str, backbone: str, size: int, progress: bool) -> Path:
        """Evo-0's store: the backbone's final-layer tokens and both views' frames at `size`."""
        from .features import FeaturesConfig, run
        return self("features evo0", lambda: run(FeaturesConfig(suite=self.suite, tasks=tasks, backbone=backbone,
                                                                layers="last1", images=True, policy_image_size=size,
                                                                artifacts=str(self.root)), progress=progress).path)

    def train(self, name: str, cfg, store: Path, run: Path, progress: bool) -> Path:
        """Train (resuming a run that has a checkpoint) into `run`, in a process of its own whose OpenMP
        threads spin: nothing else computes meanwhile (sims/threads.py, run_alone); returns last.pt."""
        from policy.training import train
        cfg.resume = (run / "last.pt").exists()
        return self(name, lambda: run_alone(train, cfg, store, run, progress=progress))

    def eval(self, name: str, cfg, progress: bool) -> Path:
        from .eval import evaluate
        return self(name, lambda: evaluate(cfg, progress=progress))

    def analysis(self, name: str, cfg, progress: bool) -> Path:
        """`make analyze` of one checkpoint into <root>/analysis/<suite>/<cfg.name>; an analysis.json made
        with the same config after the checkpoint was written is kept (resumable)."""
        from .analyze import analyze
        from .paths import analysis_dir
        out = analysis_dir(self.suite, cfg.name, self.root)
        done = out / "analysis.json"

        def run():
            if (done.is_file() and done.stat().st_mtime >= Path(cfg.ckpt).stat().st_mtime
                    and json.loads(done.read_text())["meta"]["config"] == asdict(cfg)):
                return out
            return analyze(cfg, progress=progress)
        return self(name, run)


def head_tag(cfg: LearnCheckConfig) -> str:
    """The head in run names: 'mlp' (MSE, the runs before the loss option), 'mlp-l1'."""
    return "mlp" if cfg.loss == "mse" else f"mlp-{cfg.loss}"


def episodes_of(cfg: LearnCheckConfig, policy: str) -> int:
    """Evaluation episodes per task and view: for the random-weight vision policies at most
    `random_weight_episodes`, their first seeds (a seed is the same scene for every policy, so they pair
    with the controls' same episodes)."""
    if policy not in random_weight_policies(cfg) or cfg.random_weight_episodes is None:
        return cfg.episodes
    return min(cfg.random_weight_episodes, cfg.episodes)


def check_config(cfg: LearnCheckConfig) -> list[str]:
    """Validates the config and fills the suite's defaults (protocol, tasks); returns the policies."""
    if cfg.suite not in SUITE_DEFAULTS:
        raise ValueError(f"learn-check runs on suite {cfg.suite!r}? valid: {', '.join(SUITE_DEFAULTS)}")
    d = SUITE_DEFAULTS[cfg.suite]
    cfg.protocol = cfg.protocol or d["protocols"][0]
    cfg.tasks = cfg.tasks or d["tasks"]
    cfg.noise = d["noise"] if cfg.noise is None else cfg.noise
    if cfg.protocol not in d["protocols"]:
        raise ValueError(f"unknown protocol {cfg.protocol!r} for suite {cfg.suite}; valid: {', '.join(d['protocols'])}")
    from policy.heads import MLP_LOSSES
    if cfg.loss not in MLP_LOSSES:
        raise ValueError(f"unknown loss {cfg.loss!r}; valid: {', '.join(MLP_LOSSES)}")
    from policy.configs import AUGS
    if cfg.baku_aug not in AUGS:
        raise ValueError(f"unknown baku_aug {cfg.baku_aug!r}; valid: {', '.join(AUGS)}")
    if cfg.baku_schedule not in SCHEDULES:
        raise ValueError(f"unknown baku_schedule {cfg.baku_schedule!r}; valid: {', '.join(SCHEDULES)}")
    if cfg.baku_lr is not None and not cfg.baku_lr > 0:
        raise ValueError(f"baku_lr must be > 0, got {cfg.baku_lr}")
    baku_steps = budget(cfg, "baku")[0]
    if cfg.baku_schedule == "cosine" and not 0 <= cfg.baku_warmup < baku_steps:
        raise ValueError(f"baku_warmup must be in [0, baku_steps={baku_steps}), got {cfg.baku_warmup}")
    from policy.projector import PROJ_NORMS
    if cfg.proj_norm not in PROJ_NORMS:
        raise ValueError(f"unknown proj_norm {cfg.proj_norm!r}; valid: {', '.join(PROJ_NORMS)}")
    for name in ("steps", "batch", "state_steps", "baku_steps", "baku_batch"):
        if getattr(cfg, name) is not None and getattr(cfg, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(cfg, name)}")
    if not 0 <= cfg.fit_episodes <= cfg.n:
        raise ValueError(f"fit_episodes must be in 0..n={cfg.n} (the demos' seeds), got {cfg.fit_episodes}")
    if cfg.fit_episodes and cfg.protocol == "fixed":
        raise ValueError("fit_episodes needs a seeded protocol (wide, seeded): LIBERO's fixed init states are the demos' own")
    for name in ("episodes", "random_weight_episodes"):
        if getattr(cfg, name) is not None and getattr(cfg, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(cfg, name)}")
    policies = [p.strip() for p in cfg.policies.split(",") if p.strip()]
    if not policies or any(p not in POLICIES for p in policies):
        raise ValueError(f"policies {cfg.policies!r}: valid entries are {', '.join(POLICIES)}")
    if "baku_views" in policies and cfg.suite != "object":
        raise ValueError(f"policy baku_views draws its cameras from LIBERO's orbit family (sims/libero/multiview.py); "
                         f"suite {cfg.suite!r} has none: valid suites for it: object")
    if "baku_views" in policies and cfg.baku_extra_views < 1:
        raise ValueError(f"baku_extra_views must be >= 1 for policy baku_views, got {cfg.baku_extra_views}")
    if "geoaware_random" in policies and is_random_backbone(cfg.backbone):
        raise ValueError(f"policy geoaware_random (the random-init twin of --backbone) needs a pretrained --backbone "
                         f"file; {cfg.backbone!r} has random weights already (that is the geoaware row)")
    return policies


TOKEN_POLICIES = ("geoaware", "geoaware_random", "oracle")   # read backbone tokens through the projector (--proj-norm applies)
FRAME_NAME_BATCH = 32   # frame-policy run names carry `_b<batch>` when it differs from this (their folders' convention)


def budget(cfg: LearnCheckConfig, policy: str) -> tuple[int, int]:
    """(training steps, batch) of `policy`: --steps and --batch, unless --state-steps (the controls),
    --baku-steps or --baku-batch (the frame policies) override them: one budget for every trunk."""
    steps = cfg.steps
    if policy in CONTROLS and cfg.state_steps is not None:
        steps = cfg.state_steps
    elif policy in FRAME_POLICIES and cfg.baku_steps is not None:
        steps = cfg.baku_steps
    batch = cfg.baku_batch if policy in FRAME_POLICIES and cfg.baku_batch is not None else cfg.batch
    return steps, batch


def recipe_tag(aug: str, lr: float, default_lr: float, warmup: int, cosine: bool, size: int | None = None,
               batch: int | None = None, proj_norm: str = "none") -> str:
    """The run-name part of a training recipe that differs from the check's default ('' when none does):
    `_shift`, `_lr0.0003`, `_cos500` (cosine decay after 500 warm-up steps), and for the frame policies
    `_128px` and `_b16` (frame size and batch other than LearnCheckConfig's), so runs of different recipes
    never share a run folder: a 128 px run never resumes a 64 px checkpoint (README, learning check);
    `_ln` for token policies with --proj-norm layernorm."""
    defaults = LearnCheckConfig()
    return (("" if aug == "none" else f"_{aug}") + ("" if lr == default_lr else f"_lr{lr:g}")
            + (f"_cos{warmup}" if cosine else "")
            + ("" if size in (None, defaults.baku_image_size) else f"_{size}px")
            + ("" if batch in (None, FRAME_NAME_BATCH) else f"_b{batch}")
            + ("_ln" if proj_norm == "layernorm" else ""))


def train_recipe(cfg: LearnCheckConfig, policy: str) -> dict:
    """The optimiser and augmentation settings `policy` trains with: the frame policies take the baku_*
    recipe, the controls and GeoAware `lr`, constant, no augmentation (one place for the run and its report)."""
    if policy not in FRAME_POLICIES:
        return {"aug": "none", "lr": cfg.lr, "warmup": 0, "cosine": False}
    cosine = cfg.baku_schedule == "cosine"
    return {"aug": cfg.baku_aug, "lr": cfg.lr if cfg.baku_lr is None else cfg.baku_lr,
            "warmup": cfg.baku_warmup if cosine else 0, "cosine": cosine}


def analyze_config(cfg: LearnCheckConfig, policy: str, ckpt: Path, root: Path):
    """make analyze's config for one vision policy's checkpoint (its backbone file as eval_config's)."""
    from .analyze import AnalyzeConfig
    from .paths import demos_dir
    backbone = cfg.backbone if policy in BACKBONE_POLICIES and not is_random_backbone(cfg.backbone) else None
    return AnalyzeConfig(suite=cfg.suite, ckpt=str(ckpt), backbone=backbone, reference="none", data=str(demos_dir(cfg.suite, root)),
                         tasks=cfg.tasks, views=cfg.views, frames=cfg.analyze_frames, tsne=False,
                         name=f"learncheck_{cfg.protocol}_{policy}_{cfg.analyze_frames}f", artifacts=str(root))


def eval_config(cfg: LearnCheckConfig, policy: str, ckpt: Path, episodes: int):
    """make eval's config for one policy's checkpoint: the policies whose features came from a pretrained
    --backbone file evaluate with that file (their checkpoint records its weights' hash, not its path)."""
    from .eval import EvalConfig
    backbone = cfg.backbone if policy in BACKBONE_POLICIES and not is_random_backbone(cfg.backbone) else None
    return EvalConfig(suite=cfg.suite, ckpt=str(ckpt), tasks=cfg.tasks, views=cfg.views, episodes=episodes,
                      max_steps=cfg.max_steps, workers=cfg.workers, placement=cfg.protocol, backbone=backbone,
                      name=f"learncheck_{cfg.protocol}_{episodes}ep")


def run_check(cfg: LearnCheckConfig, argv: list[str] | None = None, progress: bool = True) -> Path:
    from policy.training import TrainConfig, plot_losses
    policies = check_config(cfg)
    root = learn_check_root(cfg.artifacts) / (cfg.protocol if cfg.suite == "object" else f"{cfg.suite}_{cfg.protocol}")
    root.mkdir(parents=True, exist_ok=True)
    print(f"learn-check: {banner(cfg.backbone, policies)}\nlearn-check: {cfg.suite}, protocol {cfg.protocol}, everything under {root}")
    stages = Stages("learn-check", root, cfg.protocol, cfg.suite)
    stages.demos(cfg.tasks, cfg.n, cfg.noise, cfg.workers, cfg.demo_size)
    reused = reused_controls(cfg, policies, root) if cfg.controls_from else {}   # checked before anything is built
    store = stages.features(cfg.tasks, cfg.backbone, progress)
    stores = {p: store for p in policies}
    if "baku" in policies:
        stores["baku"] = stages.frames(cfg.tasks, cfg.baku_image_size, progress)
    if "baku_views" in policies:
        names = stages.views(cfg.tasks, drawn_views(cfg, root))
        stores["baku_views"] = stages.frames(cfg.tasks, cfg.baku_image_size, progress, extra_views=names)
    if "evo0" in policies:
        stores["evo0"] = stages.fused(cfg.tasks, cfg.backbone, cfg.baku_image_size, progress)
    if "oracle" in policies:
        stores["oracle"] = stages.oracle(cfg.tasks, progress)
    if "geoaware_random" in policies:
        from policy.backbones.loading import random_twin
        stores["geoaware_random"] = stages.features(cfg.tasks, random_twin(cfg.backbone), progress, "features random init")
    runs, evals, fits = {}, {}, {}
    for policy in policies:
        if policy in reused:   # an earlier check's control on the same demos (checked): not trained again
            runs[policy], evals[policy] = reused[policy]
            continue
        steps, batch = budget(cfg, policy)
        recipe = train_recipe(cfg, policy)
        norm = cfg.proj_norm if policy in TOKEN_POLICIES else "none"
        tag = recipe_tag(recipe["aug"], recipe["lr"], cfg.lr, recipe["warmup"], recipe["cosine"],
                         *((cfg.baku_image_size, batch) if policy in FRAME_POLICIES else (None, None)), proj_norm=norm)
        tc = TrainConfig(policy=TRAINS_AS.get(policy, policy), head="mlp", head_options=f"loss={cfg.loss}", steps=steps,
                         batch=batch, **recipe, proj_norm=norm,
                         seed=cfg.seed, val_every=max(1, min(500, steps)), ckpt_every=max(1, min(1000, steps)),
                         log_every=max(1, min(100, steps)))
        ckpt = stages.train(f"train {policy}", tc, stores[policy],
                            run_dir(f"learncheck_{policy}_{head_tag(cfg)}{tag}_s{cfg.seed}_{steps}", root),
                            progress)
        runs[policy] = ckpt.parent
        episodes = episodes_of(cfg, policy)
        ec = eval_config(cfg, policy, ckpt, episodes)
        evals[policy] = stages.eval(f"eval {policy}", ec, progress)
        if cfg.fit_episodes and policy not in CONTROLS:
            fc = dataclasses.replace(ec, views=cfg.views.split(",")[0].strip(), episodes=cfg.fit_episodes, first=0,
                                     held_out=False, name=f"learncheck_{cfg.protocol}_{cfg.fit_episodes}ep_fit")
            fits[policy] = stages.eval(f"fit {policy}", fc, progress)
    unseen = [v for v in cfg.views.split(",") if v.strip() and v.strip() != "original"]   # nothing to compare without
    analyses = {p: stages.analysis(f"analyze {p}", analyze_config(cfg, p, runs[p] / "last.pt", root), progress)
                for p in runs if cfg.analyze_frames and unseen and p not in CONTROLS and p not in reused}
    plot_losses({p: d / "metrics.jsonl" for p, d in runs.items() if (d / "metrics.jsonl").is_file()}, root / "curves.png",
                "learn-check training curves")
    return write_report(cfg, root, store, runs, evals, stages.times, argv, fits, analyses)


def drawn_views(cfg: LearnCheckConfig, root: Path) -> list:
    """baku_views' `baku_extra_views` cameras: drawn once, seeded (`--seed`), from the pretraining cameras' orbit
    family with its held-out rule (sims/multiview.draw_views: none within 10 degrees of a named
    evaluation view), in the first task's scene; kept in <root>/extra_views.json so every later stage and
    rerun uses the same cameras."""
    import numpy as np
    from sims.views import View
    path = root / "extra_views.json"
    if path.is_file():
        rec = json.loads(path.read_text())
        if rec["n"] == cfg.baku_extra_views and rec["seed"] == cfg.seed:
            return [View(**v) for v in rec["views"]]
    from sims.multiview import draw_views
    from sims.suites import make_env, parse_tasks
    with make_env(cfg.suite, parse_tasks(cfg.suite, cfg.tasks)[0], rgb=False) as env:
        env.reset(0)
        views = draw_views(env, np.random.default_rng([cfg.seed, 17]), cfg.baku_extra_views)
    write_json(path, {"n": cfg.baku_extra_views, "seed": cfg.seed, "views": [asdict(v) for v in views],
                      "rule": "sims/multiview.draw_views: the orbit family of the pretraining cameras, none within "
                              "10 degrees (azimuth and elevation) of a named evaluation view"})
    return views


REUSE_MUST_MATCH = ("seed", "loss", "lr", "batch", "views", "episodes", "max_steps", "suite", "protocol", "tasks", "n", "noise")


def reused_controls(cfg: LearnCheckConfig, policies: list[str], root: Path) -> dict:
    """{control: (folder standing for its run, its eval.json)} from --controls-from, after checking that the
    earlier check trained on the same demos (digests) with the same recipe and evaluated the same episodes."""
    src = Path(cfg.controls_from)
    summary_path = src / "summary.json"
    if not summary_path.is_file():
        raise FileNotFoundError(f"--controls-from {src}: no summary.json there (a learn-check folder or a committed copy)")
    theirs = json.loads(summary_path.read_text())
    from sims.suites import parse_tasks
    tasks = [t.name for t in parse_tasks(cfg.suite, cfg.tasks)]
    from .paths import demos_dir
    from formats.demos import demo_path, trajectory_digest
    mine = {t: trajectory_digest(demo_path(demos_dir(cfg.suite, root), t)) for t in tasks}
    if theirs.get("digests", {}).get("demos") != mine:
        raise ValueError(f"--controls-from {src}: its demos {theirs.get('digests', {}).get('demos')} are not this run's "
                         f"{mine}; the controls must have trained on the same demos")
    old = theirs["config"]
    for key in REUSE_MUST_MATCH:
        if key in old and old[key] != getattr(cfg, key):
            raise ValueError(f"--controls-from {src}: its {key} {old[key]!r} differs from this run's {getattr(cfg, key)!r}")
    out = {}
    for policy in (p for p in policies if p in CONTROLS):
        steps = old.get("state_steps") or old.get("steps")
        if steps != budget(cfg, policy)[0]:
            raise ValueError(f"--controls-from {src}: its {policy} control trained {steps} steps, this run's budget is "
                             f"{budget(cfg, policy)[0]}")
        entry = theirs.get("policies", {}).get(policy)
        ev = next((q for q in (src / f"eval_{policy}.json", src / entry["eval"] / "eval.json") if q.is_file()),
                  None) if entry else None
        if ev is None:
            raise FileNotFoundError(f"--controls-from {src}: no evaluation of the {policy} control there "
                                    f"(eval_{policy}.json)")
        run = src / entry["run"]
        # a live check's run folder, else (a committed copy) a stand-in whose summary.json describes the run
        out[policy] = (run if (run / "metrics.jsonl").is_file() else src / "runs" / policy, ev)
    return out


# ---- the report ---------------------------------------------------------------------------------
def eval_json(path: Path) -> Path:
    """An evaluation's eval.json: `path` itself (a copied file) or the file in that folder."""
    return path if path.is_file() else path / "eval.json"


def outcomes(eval_dir: Path, views: list[str]) -> dict[str, dict[tuple[str, int], bool]]:
    """{view: {(task, episode): success}}; a view-independent evaluation stands for every view."""
    data = json.loads(eval_json(eval_dir).read_text())
    eps = data["episodes"].values()
    if data["meta"].get("view_independent"):
        one = {(r["task"], r["episode"]): bool(r["success"]) for r in eps}
        return {v: one for v in views}
    return {v: {(r["task"], r["episode"]): bool(r["success"]) for r in eps if r["view"] == v} for v in views}


def cell(results: dict[tuple[str, int], bool], task: str | None = None) -> tuple[str, float, int]:
    """('70% (14/20, 48-85)', rate, n) over one task's episodes (or all)."""
    got = [s for (t, _), s in results.items() if task is None or t == task]
    if not got:
        return "-", float("nan"), 0
    k, n = sum(got), len(got)
    lo, hi = wilson(k, n)
    return f"{100 * k / n:.0f}% ({k}/{n}, {100 * lo:.0f}-{100 * hi:.0f})", k / n, n


def paired(a: dict, b: dict) -> tuple[float, float, float, int]:
    """Difference a - b of two policies on their common episodes, with the paired 95% interval."""
    keys = sorted(set(a) & set(b))
    if not keys:
        return float("nan"), float("nan"), float("nan"), 0
    d, lo, hi = paired_difference([a[k] for k in keys], [b[k] for k in keys])
    return d, lo, hi, len(keys)


def verdicts(res: dict, views: list[str], backbone: str = "vggt-tiny") -> list[str]:
    """Lines computed from the numbers: does each vision policy beat blind; does the protocol discriminate."""
    lines = []
    for policy in (p for p in res if p not in CONTROLS):
        if "blind" not in res:
            lines.append(f"* {policy_label(policy, backbone)}: no blind control in this run, so no verdict on vision.")
            continue
        for v in views:
            d, lo, hi, n = paired(res[policy][v], res["blind"][v])
            seen = "its geometry tokens" if policy == "oracle" else "its images"
            word = f"BEATS the blind control: it uses {seen}" if lo > 0 else \
                "does NOT beat the blind control (the paired interval includes 0 or lies below it)"
            lines.append(f"* {policy_label(policy, backbone)} on `{v}`: {100 * d:+.1f} points vs blind over {n} paired episodes "
                         f"(95% interval {100 * lo:+.1f} to {100 * hi:+.1f}): {word}.")
    if "geoaware" in res and "geoaware_random" in res:
        for v in views:
            d, lo, hi, n = paired(res["geoaware"][v], res["geoaware_random"][v])
            word = "the pretraining helps" if lo > 0 else "no paired evidence that the pretraining helps (the interval includes 0 or lies below it)"
            lines.append(f"* GeoAware on the pretrained backbone - on its random-init twin, `{v}`: {100 * d:+.1f} points over {n} paired "
                         f"episodes (95% interval {100 * lo:+.1f} to {100 * hi:+.1f}): {word}.")
    if "oracle" in res and "state" in res:
        v = views[0]
        d, lo, hi, n = paired(res["oracle"][v], res["state"][v])
        ok = d >= -ORACLE_GAP
        lines.append(f"* Geometry ceiling: oracle - state control on `{v}` = {100 * d:+.1f} points ({n} paired episodes, "
                     f"95% interval {100 * lo:+.1f} to {100 * hi:+.1f}); target within {100 * ORACLE_GAP:.0f} points: "
                     f"{'met' if ok else 'NOT met'}.")
    if "state" in res and "blind" in res:
        v = views[0]
        d, lo, hi, n = paired(res["state"][v], res["blind"][v])
        ok = d >= 0.30
        lines.append(f"* Protocol: state control - blind control = {100 * d:+.1f} points ({n} paired episodes, 95% "
                     f"interval {100 * lo:+.1f} to {100 * hi:+.1f}); target >= +30: {'met' if ok else 'NOT met'} "
                     f"({'the protocol discriminates seeing from not seeing' if ok else 'a blind policy does nearly as well'}).")
    return lines


def view_drops(res: dict, views: list[str], backbone: str = "vggt-tiny") -> list[str]:
    """Per vision policy and unseen view: success on views[0] minus success there, on the same (task,
    episode) pairs, with the paired interval. The controls render nothing: no drop to report."""
    lines = []
    for policy in (p for p in res if p not in CONTROLS):
        for v in views[1:]:
            d, lo, hi, n = paired(res[policy][views[0]], res[policy][v])
            lines.append(f"* {policy_label(policy, backbone)}: `{views[0]}` - `{v}` = {100 * d:+.1f} points over {n} paired "
                         f"episodes (95% interval {100 * lo:+.1f} to {100 * hi:+.1f})")
    return lines


def write_report(cfg: LearnCheckConfig, root: Path, store: Path, runs: dict, evals: dict, times: dict,
                 argv: list[str] | None, fits: dict | None = None, analyses: dict | None = None) -> Path:
    from sims.suites import parse_tasks
    tasks = [t.name for t in parse_tasks(cfg.suite, cfg.tasks)]
    views = [v.strip() for v in cfg.views.split(",")]
    res = {p: outcomes(out, views) for p, out in evals.items()}
    meta = {p: json.loads(eval_json(out).read_text())["meta"] for p, out in evals.items()}
    starts = next(iter(meta.values()))["starts"]
    lines = [f"# Learning check (protocol `{cfg.protocol}`): does the loop learn, and does the policy see?", "",
             f"**{banner(cfg.backbone, evals)}** The state control is a DIAGNOSTIC on privileged simulator state and the blind control "
             "sees nothing: controls, never baselines."
             + (" The oracle row is the GeoAware policy on the oracle backbone, privileged simulator geometry "
                "(world points, depth, segmentation roles) as tokens: the geometry ceiling of the token path, a "
                "DIAGNOSTIC, never a baseline." if "oracle" in evals else ""), "",
             f"Command: `python -m pipeline learn-check {' '.join(argv or [])}`".rstrip() + "  (`make learn-check`)",
             f"Seed {cfg.seed}; {cfg.n} scripted demos per task ({cfg.protocol} placements) for {SUITE_DEFAULTS[cfg.suite]['title']} tasks "
             f"{cfg.tasks}; evaluation: {episodes_line(cfg, list(evals))}, {starts}; features "
             f"`{relative(store, root)}`. Cells: success (successes/episodes, Wilson 95% interval).", ""]
    if cfg.controls_from:
        lines += [f"**Controls reused** (`--controls-from {cfg.controls_from}`): the state and blind rows are the episodes of "
                  "that earlier check, on the same demos (equal digests, checked), the same recipe and the same held-out "
                  "seeds; they were not retrained in this run, so their stage times are not listed here.", ""]
    head = ["policy", "task", *views]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    summary = {"config": asdict(cfg), "store": relative(store, root), "starts": starts,
               "minutes": {k: round(v / 60, 2) for k, v in times.items()}, "policies": {}}
    for policy in evals:
        note = " (renders nothing: one evaluation, every view)" if meta[policy].get("view_independent") else ""
        for t in [*tasks, None]:
            cells = [cell(res[policy][v], t)[0] for v in views]
            label = f"**{policy_label(policy, cfg.backbone)}**{note}" if t is None else policy_label(policy, cfg.backbone)
            lines.append(f"| {label} | {'**all**' if t is None else t} | " + " | ".join(cells) + " |")
        summary["policies"][policy] = policy_summary(policy, res[policy], views, runs[policy], evals[policy], root)
    lines += ["", "Verdicts (computed from the episodes above):", "", *verdicts(res, views, cfg.backbone), ""]
    for policy, s in summary["policies"].items():
        target = TARGETS.get(policy)
        r = train_recipe(cfg, policy)
        batch = budget(cfg, policy)[1]
        recipe = (f", {cfg.baku_image_size} px, lr {r['lr']:g} "
                  + (f"(warm-up {r['warmup']}, cosine to 0)" if r["cosine"] else "constant")
                  + f", augmentation {r['aug']}") if policy in FRAME_POLICIES else ""
        if policy in TOKEN_POLICIES:
            recipe += f", projector token norm {cfg.proj_norm}"
        if policy == "baku_views":
            extra = json.loads((root / "extra_views.json").read_text())["views"]
            s["extra_views"] = [v["name"] for v in extra]
            recipe += (f", trained on the demos at `original` and at {len(extra)} extra cameras ("
                       + "; ".join(f"`{v['name']}`" for v in extra) + ": `extra_views.json`)")
        s["batch"] = batch
        lines.append(f"* {policy_label(policy, cfg.backbone)}: {s['steps']} steps, batch {batch}{recipe}, MLP head ({cfg.loss.upper()} loss), train loss {s['train_loss_first']:.4f} -> "
                     f"{s['train_loss_last']:.4f}" + (f", validation {s['val_loss_last']:.4f}" if s["val_loss_last"] else "")
                     + (f"; target >= {100 * target:.0f}% on `{views[0]}`: {'met' if s['success'][views[0]] >= target else 'NOT met'}"
                        if target is not None else "; no target (random weights)" if policy in random_weight_policies(cfg)
                        else f"; target: above blind, within {100 * ORACLE_GAP:.0f} points of the state control (verdicts)"
                        if policy == "oracle" else "")
                     + f"; run `{s['run']}`")
    fit_lines = fit_diagnostic(res, fits or {}, views[0], summary, root, cfg.backbone)
    if fit_lines:
        fit_starts = json.loads((next(iter(fits.values())) / "eval.json").read_text())["meta"]["starts"]
        lines += ["", f"Fit diagnostic (`{views[0]}`, the training demos' own scenes: {fit_starts}) against the "
                  "held-out episodes above, unpaired 95% interval:", "", *fit_lines]
    drops = view_drops(res, views, cfg.backbone)
    if drops:
        lines += ["", f"Unseen-view drop (`{views[0]}` minus each other view, same tasks and episodes, paired 95% interval):", "",
                  *drops]
    emb = embedding_lines(analyses or {}, views, summary, root, cfg.backbone)
    if emb:
        n = json.loads((next(iter(analyses.values())) / "analysis.json").read_text())["meta"]["frames"]
        lines += ["", f"Visual embedding against `{views[0]}` (`make analyze`: {n} demo frames re-rendered at each view, "
                  "the agentview's vector the trunk receives; cosine 1 and invariance ratio 0 = the view does not move it, "
                  "ratio 1 = it moves as far as another scene; 95% intervals: the cosine's over frames, the ratio's by bootstrap):", "",
                  "| policy | view | cosine | invariance ratio |", "|---|---|---|---|", *emb]
    host = machine()
    random_seen = [p for p in res if p in random_weight_policies(cfg)]
    if random_seen and len(views) > 1:
        lines += ["", "Unseen-view numbers are reported as they come: random weights carry no geometric prior, so no "
                  f"view invariance is expected from them ({', '.join(random_seen)})."]
    lines += ["", "Stage times (of the run that did the work; a stage found complete keeps them): "
              + ", ".join(f"{k} {v / 60:.1f} min" for k, v in times.items())
              + f" (total {sum(times.values()) / 60:.1f} min, {host}).", "", "Training curves: `curves.png`.", ""]
    summary["machine"] = host
    summary["digests"] = digests(cfg.suite, tasks, root, store)
    lines += ["Digests (two runs with equal digests trained on equal data; tokens and frames not included): demos "
              + ", ".join(f"{t[:40]} `{d}`" for t, d in summary["digests"]["demos"].items())
              + f"; store inputs `{summary['digests']['store']}`.", ""]
    summary["verdicts"] = verdicts(res, views, cfg.backbone)
    summary["view_drops"] = drops
    write_json(root / "summary.json", summary)
    return write_text(root / "report.md", "\n".join(lines))


def embedding_lines(analyses: dict, views: list[str], summary: dict, root: Path, backbone: str) -> list[str]:
    """Table rows (policy x unseen view: cosine and invariance ratio with intervals) from each policy's
    analysis.json; the numbers also go to summary["policies"][policy]["embedding"]."""
    def ci(x):
        return f" ({x[0]:.3f} to {x[1]:.3f})" if x and None not in x else ""
    lines = []
    for policy, out in analyses.items():
        run = next(iter(json.loads((out / "analysis.json").read_text())["runs"].values()))
        keep = {}
        for v in views[1:]:
            r = run["views"][v]
            keep[v] = {k: r.get(k) for k in ("cosine", "cosine_ci", "ratio", "ratio_ci")}
            ratio = "-" if r.get("ratio") is None else f"{r['ratio']:.3f}{ci(r.get('ratio_ci'))}"
            lines.append(f"| {policy_label(policy, backbone)} | `{v}` | {r['cosine']:.3f}{ci(r.get('cosine_ci'))} | {ratio} |")
        summary["policies"][policy]["embedding"] = {"views": keep, "analysis": relative(out, root)}
    return lines


def fit_diagnostic(res: dict, fits: dict, view: str, summary: dict, root: Path, backbone: str = "vggt-tiny") -> list[str]:
    """Per policy with a fit evaluation: success on its training demos' placements vs held-out (unpaired:
    different scenes). High fit and low held-out: it generalises poorly; both low: it under-fits."""
    lines = []
    for policy, out in fits.items():
        fit, held = outcomes(out, [view])[view], res[policy][view]
        k1, n1, k2, n2 = sum(fit.values()), len(fit), sum(held.values()), len(held)
        d, lo, hi = unpaired_difference(k1, n1, k2, n2)
        summary["policies"][policy]["fit"] = {"success": k1 / n1, "episodes": n1, "ci": list(wilson(k1, n1)),
                                              "minus_held_out": d, "minus_held_out_ci": [lo, hi], "eval": relative(out, root)}
        per_task = ", ".join(f"{t} {cell(fit, t)[0]}" for t in sorted({t for t, _ in fit}))
        lines.append(f"* {policy_label(policy, backbone)}: training placements {cell(fit)[0]} vs held-out {cell(held)[0]}: "
                     f"{100 * d:+.1f} points (95% interval {100 * lo:+.1f} to {100 * hi:+.1f}); per task: {per_task}")
    return lines


def episodes_line(cfg: LearnCheckConfig, policies: list[str]) -> str:
    """'20 episodes per task and view (geoaware: the first 10 of each task, `--random-weight-episodes`)'."""
    fewer = [p for p in policies if episodes_of(cfg, p) < cfg.episodes]
    return f"{cfg.episodes} episodes per task and view" + (
        f" ({', '.join(fewer)}: the first {cfg.random_weight_episodes} of each task, `--random-weight-episodes`)"
        if fewer else "")


def digests(suite: str, tasks: list[str], root: Path, store: Path) -> dict:
    """What the trainings read, as digests: each task's demo file (actions, states) and the store's inputs."""
    from cache.store import FeatureStore
    from formats.demos import demo_path, trajectory_digest

    from .paths import demos_dir
    return {"demos": {t: trajectory_digest(demo_path(demos_dir(suite, root), t)) for t in tasks},
            "store": FeatureStore(store).inputs_digest()}


def policy_summary(policy: str, res: dict, views: list[str], run: Path, out: Path, root: Path) -> dict:
    rates = {"success": {v: cell(res[v])[1] for v in views}, "episodes": {v: cell(res[v])[2] for v in views},
             "ci": {v: list(wilson(sum(res[v].values()), len(res[v]))) for v in views if res[v]}}
    if not (run / "metrics.jsonl").is_file() and (run.parent.parent / "summary.json").is_file():   # --controls-from
        earlier = json.loads((run.parent.parent / "summary.json").read_text())["policies"][policy]
        return {**earlier, **rates, "run": f"{run.parent.parent} (an earlier check on the same demos: --controls-from)",
                "eval": str(out)}
    metrics = _rows(run / "metrics.jsonl")
    val = [m["val_loss"] for m in metrics if m.get("val_loss") is not None]
    return {**rates, "train_loss_first": metrics[0]["train_loss"], "train_loss_last": metrics[-1]["train_loss"],
            "val_loss_last": val[-1] if val else None, "steps": metrics[-1]["step"],
            "run": relative(run, root), "eval": relative(out, root)}


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[2:] if argv is None else argv
    cfg = parse(LearnCheckConfig, argv, prog="make learn-check")
    report = run_check(cfg, argv)
    print(report.read_text())
    print(report)
