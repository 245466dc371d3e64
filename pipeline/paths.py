"""Where every generated artefact lives, and how a stage finds the one it needs. One data root,
`artifacts/` at the repository root by default; `ARTIFACTS=<dir>` (environment or make variable) or
`--artifacts <dir>` moves it.

    <root>/demos/<suite>/<task>_demo.hdf5                 scripted-expert demos (official LIBERO layout)
    <root>/demos/<suite>/views/<view>/<task>_demo.hdf5    re-rendered agentview images (make render)
    <root>/demos/<suite>/.parts/<task>/                   work folder of make demos (ledger, part files)
    <root>/features/<suite>/<store>.zarr                  feature stores (make features)
    <root>/runs/<run>/last.pt, metrics.jsonl, loss.png    training runs (make train)
    <root>/runs/<run>/eval/<name>/eval.json, results.md   evaluations of a run (make eval)
    <root>/reports/expert_coverage_<suite>.md|json        expert coverage (make coverage)
    <root>/reports/<name>/report.md, report.html, *.png   tables of many runs (make report)
    <root>/analysis/<suite>/<name>/analysis.json, *.png   view invariance of embeddings (make analyze)
    <root>/downloads/<source>/...                         downloaded official files (make download)
    <root>/learn-check/...                                the learning check (its own data root)
    <root>/smoke/...                                      make demo, the smoke run (its own data root)
"""
from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
Root = str | os.PathLike | None


def artifacts_root(override: Root = None) -> Path:
    root = override or os.environ.get("ARTIFACTS") or REPO_ROOT / "artifacts"
    return Path(root).expanduser().resolve()


def demos_dir(suite: str, root: Root = None) -> Path:
    return artifacts_root(root) / "demos" / suite


def demo_parts_dir(demos: Path, task: str) -> Path:
    """Work folder of make demos for one task (ledger, part files), inside the folder of the demo files."""
    return Path(demos) / ".parts" / task


def features_dir(suite: str, root: Root = None) -> Path:
    return artifacts_root(root) / "features" / suite


def store_path(suite: str, name: str, root: Root = None) -> Path:
    """A feature store of the suite by name (`<name>.zarr`; a name that ends in .zarr is kept as it is)."""
    return features_dir(suite, root) / (name if name.endswith(".zarr") else f"{name}.zarr")


def runs_dir(root: Root = None) -> Path:
    return artifacts_root(root) / "runs"


def run_dir(name: str, root: Root = None) -> Path:
    return runs_dir(root) / name


def eval_dir(run: Path, name: str) -> Path:
    """Results folder of one evaluation of the run whose folder (or checkpoint's folder) is `run`."""
    return Path(run) / "eval" / name


def reports_dir(root: Root = None) -> Path:
    return artifacts_root(root) / "reports"


def coverage_report_paths(suite: str, root: Root = None) -> tuple[Path, Path]:
    d = reports_dir(root)
    return d / f"expert_coverage_{suite}.md", d / f"expert_coverage_{suite}.json"


def analysis_root(root: Root = None) -> Path:
    return artifacts_root(root) / "analysis"


def analysis_dir(suite: str, name: str, root: Root = None) -> Path:
    return analysis_root(root) / suite / name


def downloads_dir(source: str, root: Root = None) -> Path:
    """Where make download keeps the official files of `source` (e.g. libero)."""
    return artifacts_root(root) / "downloads" / source


def report_dir(name: str, root: Root = None) -> Path:
    return reports_dir(root) / name


def learn_check_root(root: Root = None) -> Path:
    return artifacts_root(root) / "learn-check"


def smoke_root(root: Root = None) -> Path:
    return artifacts_root(root) / "smoke"


def relative(path: Path, root: Root = None) -> str:
    """`path` relative to the data root when it lies under it (for reports that move with the root)."""
    try:
        return str(Path(path).resolve().relative_to(artifacts_root(root)))
    except ValueError:
        return str(path)


def suite_stores(suite: str, root: Root = None) -> list[Path]:
    d = features_dir(suite, root)
    return sorted(d.glob("*.zarr"), key=lambda p: p.stat().st_mtime) if d.is_dir() else []


def find_store(suite: str, root: Root = None) -> Path:
    """The suite's only feature store; an error when there is none or several (choose with STORE=)."""
    stores = suite_stores(suite, root)
    if not stores:
        raise FileNotFoundError(f"no feature store under {features_dir(suite, root)}; "
                                f"run `make features SUITE={suite}` first")
    if len(stores) > 1:
        names = ", ".join(p.name for p in stores)
        raise ValueError(f"several feature stores under {features_dir(suite, root)} ({names}); choose one with STORE=<path>")
    return stores[0]


def find_ckpt(suite: str, root: Root = None) -> Path:
    """The newest run checkpoint trained on `suite` (read without torch)."""
    from policy.checkpoint import peek_checkpoint
    runs = runs_dir(root)
    cands = sorted(runs.glob("*/last.pt"), key=lambda p: p.stat().st_mtime, reverse=True) if runs.is_dir() else []
    for p in cands:
        if peek_checkpoint(p).get("suite") == suite:
            return p
    raise FileNotFoundError(f"no checkpoint of suite {suite!r} under {runs}; run `make train SUITE={suite}` or pass CKPT=")
