"""`make experiment PLAN=paper SUITE=object [SEEDS=0] (e.g. SEEDS=0,1,2) [SHARD=i/n] [DRY=1]` and
`make ablation SUITE=object [LAYERS=even4,last4,all] [DTYPE=int8]`: a grid of runs, then the report.

A plan is a list of runs; each run is features (its store, shared with every run that needs the same
one) -> train -> eval -> done. Every step resumes: a finished store is kept, training continues from
the run's last checkpoint, evaluation skips finished episodes, a run with a `done.json` is skipped.
`SHARD=i/n` takes whole runs i, i+n, i+2n, ... of the plan, so n machines split a grid without
talking to each other (their stores are built where they are needed); the report of the whole grid
is `make report RUNS='$ARTIFACTS/runs/<plan>_*'` once every shard has finished (each shard also
writes the report of what it sees).

Plans (sims and policies as the paper, arXiv 2509.14117):
* `paper`: GeoAware BAKU (MLP and VQ-BeT heads, VGGT layers `LAYERS`' first preset, default even4), BAKU and
  VQ-BeT BAKU (ResNet-18 + FiLM on raw frames), Evo-0 BAKU (frames + the backbone's final layer), and
  the blind control (no image: the floor), per seed;
* `layers`: GeoAware BAKU (MLP) per backbone-layer preset (`LAYERS`, default even4,last4,all): the
  paper's layer ablation.

Before any store is built, the disk it needs is computed from the demos' timesteps and the store
layout (cache/store.py `nominal_bytes_per_timestep`); a plan that does not fit is refused with the
numbers, and with what DTYPE=int8 would need. Without pretrained weights (BACKBONE=vggt-tiny or
random:..) every line of the output and the report says that a random-weight backbone was used.
"""
from __future__ import annotations

import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional

from common.files import write_json

from .config import parse
from .paths import demos_dir, features_dir, run_dir, store_path

PLANS = ("paper", "layers")


@dataclass
class ExperimentConfig:
    """A grid of runs (features -> train -> eval), resumable and shardable, then the report."""
    plan: str = field(default="paper", metadata={"help": "paper (policies x heads + blind control) or layers (the layer ablation)"})
    suite: str = field(default="object", metadata={"help": "suite"})
    tasks: str = field(default="all", metadata={"help": "task indices or names"})
    seeds: str = field(default="0", metadata={"help": "training seeds, comma-separated (one run per seed)"})
    layers: str = field(default="even4,last4,all", metadata={"help": "backbone layer presets (plan layers; plan paper uses the first)"})
    backbone: str = field(default="vggt-1b", metadata={"help": "vggt-1b (pretrained), a weights path, or vggt-tiny (random weights: the machinery only)"})
    dtype: str = field(default="fp16", metadata={"help": "store precision: fp16, bf16 or int8 (~2x smaller)"})
    steps: Optional[int] = field(default=None, metadata={"help": "training steps per run (default: make train's)"})
    batch: Optional[int] = field(default=None, metadata={"help": "training batch (default: make train's)"})
    vq_steps: Optional[int] = field(default=None, metadata={"help": "VQ-BeT stage-1 steps (default: make train's)"})
    views: str = field(default="all", metadata={"help": "evaluation views"})
    episodes: Optional[int] = field(default=None, metadata={"help": "evaluation episodes per task and view (default: the simulator's, LIBERO 10, CALVIN 50)"})
    max_steps: Optional[int] = field(default=None, metadata={"help": "evaluation step limit (default: the suite's)"})
    placement: Optional[str] = field(default=None, metadata={"help": "evaluation placements (default: the simulator's: LIBERO fixed, CALVIN seeded)"})
    workers: int = field(default=2, metadata={"help": "evaluation simulator processes"})
    shard: str = field(default="0/1", metadata={"help": "i/n: this machine's runs are i, i+n, ... of the plan"})
    dry: bool = field(default=False, metadata={"help": "1: print the plan and the disk it needs, run nothing"})
    data: Optional[str] = field(default=None, metadata={"help": "demo folder (default $ARTIFACTS/demos/<suite>)"})
    artifacts: Optional[str] = field(default=None, metadata={"help": "data root"})


@dataclass(frozen=True)
class StoreSpec:
    """A feature store a run trains from: backbone tokens of `layers` (None: no tokens) and / or frames."""
    layers: Optional[str]
    images: bool

    @property
    def name(self) -> str:
        parts = ([f"tokens-{self.layers}"] if self.layers else []) + (["frames"] if self.images else [])
        return "_".join(parts)


@dataclass(frozen=True)
class RunSpec:
    policy: str
    head: str
    seed: int
    store: StoreSpec

    def name(self, plan: str, suite: str) -> str:
        layers = f"_{self.store.layers}" if self.store.layers and self.policy == "geoaware" else ""
        return f"{plan}_{suite}_{self.policy}-{self.head}{layers}_s{self.seed}"


def plan_runs(cfg: ExperimentConfig) -> list[RunSpec]:
    if cfg.plan not in PLANS:
        raise ValueError(f"unknown plan {cfg.plan!r}; valid: {', '.join(PLANS)}")
    try:
        seeds = [int(s) for s in cfg.seeds.split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"seeds must be comma-separated integers, got {cfg.seeds!r}") from None
    presets = [p.strip() for p in cfg.layers.split(",") if p.strip()]
    if not seeds or not presets:
        raise ValueError("seeds and layers must name at least one value each")
    runs = []
    for seed in seeds:
        if cfg.plan == "paper":
            tokens, frames = StoreSpec(presets[0], False), StoreSpec(None, True)
            runs += [RunSpec("geoaware", "mlp", seed, tokens), RunSpec("geoaware", "vqbet", seed, tokens),
                     RunSpec("baku", "mlp", seed, frames), RunSpec("baku", "vqbet", seed, frames),
                     RunSpec("evo0", "mlp", seed, StoreSpec("last1", True)),
                     RunSpec("blind", "mlp", seed, frames)]
        else:
            runs += [RunSpec("geoaware", "mlp", seed, StoreSpec(p, False)) for p in presets]
    return runs


def parse_shard(spec: str) -> tuple[int, int]:
    try:
        i, n = (int(x) for x in spec.split("/"))
    except ValueError:
        raise ValueError(f"shard must be i/n (e.g. 0/4), got {spec!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"shard {spec!r}: need 0 <= i < n")
    return i, n


def demo_timesteps(data: Path, suite: str, tasks: str) -> int:
    from formats.demos import DemoFile, list_demo_files
    from sims.suites import parse_tasks
    names = {t.name for t in parse_tasks(suite, tasks)}
    files = [f for f in list_demo_files(data) if f.name[: -len("_demo.hdf5")] in names]
    if not files:
        raise FileNotFoundError(f"{data}: no demo files of the plan's tasks; run `make demos SUITE={suite}` "
                                f"(or `make download`) first")
    total = 0
    for f in files:
        with DemoFile(f) as df:
            total += sum(df.length(k) for k in df.keys)
    return total


def store_bytes(spec: StoreSpec, backbone: str, dtype: str, timesteps: int, suite: str = "object") -> int:
    """Nominal size of a store for `timesteps` (the layout of cache/store.py, the suite's image sizes)."""
    from cache.store import nominal_bytes_per_timestep
    from policy.backbones import CONFIGS, VGGT_1B, resolve_layers
    from sims.suites import simulator
    sim = simulator(suite)
    name = backbone[len("random:"):] if backbone.startswith("random:") else backbone
    config = CONFIGS.get(name, VGGT_1B)                       # a weights path: VGGT-1B's layout
    layers = len(resolve_layers(spec.layers, config)) if spec.layers else 0
    tokens = (sim.backbone_size // config.patch_size) ** 2 + config.patch_start_idx
    return timesteps * nominal_bytes_per_timestep(2, layers, tokens, config.out_dim, dtype,
                                                  sim.frame_size if spec.images else None)


def free_bytes(path: Path) -> int:
    p = path
    while not p.exists():
        p = p.parent
    return shutil.disk_usage(p).free


def check_disk(cfg: ExperimentConfig, stores: list[StoreSpec], timesteps: int) -> dict[str, int]:
    """{store name: bytes} of the stores still to build; refuses when they do not fit the disk."""
    fdir = features_dir(cfg.suite, cfg.artifacts)
    paths = {s.name: store_path(cfg.suite, s.name, cfg.artifacts) for s in stores}
    todo = [s for s in stores if not (paths[s.name] / "zarr.json").is_file() or not store_complete(paths[s.name])]
    need = {s.name: store_bytes(s, cfg.backbone, cfg.dtype, timesteps, cfg.suite) for s in todo}
    free = free_bytes(fdir)
    total = sum(need.values())
    if total > 0.95 * free:
        int8 = sum(store_bytes(s, cfg.backbone, "int8", timesteps, cfg.suite) for s in todo)
        raise ValueError(f"the plan's feature stores need {total / 1e9:.1f} GB ({', '.join(f'{k} {v / 1e9:.1f} GB' for k, v in need.items())}) "
                         f"for {timesteps} timesteps, and {fdir} has {free / 1e9:.1f} GB free; "
                         + (f"DTYPE=int8 would need {int8 / 1e9:.1f} GB" if cfg.dtype != "int8" else "free some space")
                         + " (or SHARD=i/n across machines)")
    return need


def store_complete(path: Path) -> bool:
    try:
        from cache.store import FeatureStore
        store = FeatureStore(path)
        return bool(store.root["done"][:].all())
    except Exception:          # an unreadable or partial store is rebuilt / resumed by make features
        return False


def random_backbone(backbone: str) -> bool:
    return backbone == "vggt-tiny" or backbone.startswith("random:")


def check_backbone(backbone: str) -> None:
    """Refuse, before any store is built, a plan whose pretrained weights cannot be found (vggt-1b:
    the Hugging Face cache, downloaded there unless HF_HUB_OFFLINE is set; else a weights file)."""
    if random_backbone(backbone):
        return
    if backbone == "vggt-1b":
        from policy.backbones import resolve_vggt_1b
        try:
            resolve_vggt_1b()
        except FileNotFoundError as e:
            raise FileNotFoundError(f"experiment: BACKBONE=vggt-1b: {e}. Nothing was run: pass "
                                    f"BACKBONE=/path/to/model.pt, or BACKBONE=vggt-tiny to run the machinery "
                                    f"with random weights (not results about VGGT)") from None
    elif not Path(backbone).expanduser().is_file():
        raise FileNotFoundError(f"experiment: BACKBONE={backbone}: no such weights file. Nothing was run: pass "
                                f"a .pt / .safetensors path, vggt-1b (the Hugging Face cache) or vggt-tiny "
                                f"(random weights: the machinery only)")


def execute(cfg: ExperimentConfig, run: RunSpec, store: Path, data: Path, progress: bool) -> Path:
    """features -> train -> eval of one run (each resumes); returns the run folder."""
    from policy.training import TrainConfig, train

    from .eval import EvalConfig, evaluate
    from .features import FeaturesConfig, run as build_store
    out = run_dir(run.name(cfg.plan, cfg.suite), cfg.artifacts)
    if (out / "done.json").is_file():
        print(f"experiment: {out.name} is done, skipped")
        return out
    build_store(FeaturesConfig(suite=cfg.suite, data=str(data), tasks=cfg.tasks,
                               backbone=cfg.backbone if run.store.layers else "none",
                               layers=run.store.layers or "even4", dtype=cfg.dtype, images=run.store.images,
                               out=str(store), artifacts=cfg.artifacts), progress=progress)
    overrides = {k: v for k, v in (("steps", cfg.steps), ("batch", cfg.batch), ("vq_steps", cfg.vq_steps)) if v is not None}
    tcfg = TrainConfig(policy=run.policy, head=run.head, seed=run.seed, resume=(out / "last.pt").exists(), **overrides)
    ckpt = train(tcfg, store, out, progress=progress)
    evaluate(EvalConfig(suite=cfg.suite, ckpt=str(ckpt), views=cfg.views, tasks=cfg.tasks, episodes=cfg.episodes,
                        max_steps=cfg.max_steps, placement=cfg.placement, workers=cfg.workers,
                        name=f"experiment_{cfg.views.replace(',', '+')}_{cfg.placement}_{cfg.episodes}ep",
                        artifacts=cfg.artifacts), progress=progress)
    write_json(out / "done.json", {"run": asdict(run), "plan": cfg.plan, "config": asdict(cfg)})
    return out


def experiment(cfg: ExperimentConfig, progress: bool = True) -> Path | None:
    from sims.suites import get_suite, simulator

    from .report import ReportConfig, report
    cfg.suite = get_suite(cfg.suite).name
    sim = simulator(cfg.suite)
    cfg.placement = cfg.placement or sim.placement
    cfg.episodes = cfg.episodes or sim.eval_episodes
    runs = plan_runs(cfg)
    i, n = parse_shard(cfg.shard)
    mine = runs[i::n]
    data = Path(cfg.data) if cfg.data else demos_dir(cfg.suite, cfg.artifacts)
    timesteps = demo_timesteps(data, cfg.suite, cfg.tasks)
    stores = list(dict.fromkeys(r.store for r in mine))
    need = check_disk(cfg, stores, timesteps)
    weights = "RANDOM WEIGHTS (" + cfg.backbone + "): the machinery, not the method" if random_backbone(cfg.backbone) \
        else f"backbone {cfg.backbone}"
    print(f"experiment {cfg.plan} on {cfg.suite}: {len(runs)} runs, shard {i}/{n} takes {len(mine)}; {weights}; "
          f"{timesteps} demo timesteps")
    for r in mine:
        print(f"  {r.name(cfg.plan, cfg.suite):<48} store {r.store.name}"
              + (f" (to build: {need[r.store.name] / 1e9:.2f} GB)" if r.store.name in need else " (built)"))
    if cfg.dry:
        return None
    if any(r.store.layers for r in mine):        # this shard builds or reads backbone tokens
        check_backbone(cfg.backbone)
    for r in mine:
        execute(cfg, r, store_path(cfg.suite, r.store.name, cfg.artifacts), data, progress)
    done = [run_dir(r.name(cfg.plan, cfg.suite), cfg.artifacts) for r in runs]
    present = [str(d) for d in done if d.is_dir()]
    out = report(ReportConfig(runs=" ".join(present), out=f"{cfg.plan}_{cfg.suite}" + (f"_shard{i}of{n}" if n > 1 else ""),
                              artifacts=cfg.artifacts))
    missing = [d.name for d in done if not (d / "done.json").is_file()]
    if missing:
        print(f"experiment: {len(missing)} run(s) of the plan are not done here (other shards?): {', '.join(missing)}")
    return out


def main(argv: list[str] | None = None) -> None:
    cfg = parse(ExperimentConfig, argv, prog="make experiment")
    out = experiment(cfg)
    if out is not None:
        print(out / "report.md")


def ablation_main(argv: list[str] | None = None) -> None:
    """`make ablation`: the `layers` plan."""
    cfg = parse(ExperimentConfig, ["--plan", "layers", *(argv or [])], prog="make ablation")
    out = experiment(cfg)
    if out is not None:
        print(out / "report.md")
