"""Where generated artefacts live. One data root, `artifacts/` at the repository root by default;
`ARTIFACTS=<dir>` (environment or make variable) or `--artifacts <dir>` moves it.

    <root>/demos/<suite>/<task>_demo.hdf5          scripted-expert demos (official layout)
    <root>/demos/<suite>/views/<view>/<task>_demo.hdf5   re-rendered agentview images
    <root>/features/  <root>/runs/  <root>/reports/
"""
from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent


def artifacts_root(override: str | os.PathLike | None = None) -> Path:
    root = override or os.environ.get("ARTIFACTS") or REPO_ROOT / "artifacts"
    return Path(root).expanduser().resolve()


def demos_dir(suite: str, root: str | os.PathLike | None = None) -> Path:
    return artifacts_root(root) / "demos" / suite


def reports_dir(root: str | os.PathLike | None = None) -> Path:
    return artifacts_root(root) / "reports"
