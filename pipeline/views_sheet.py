"""`make views`: a contact sheet of every named view for the first task of every suite (PNG).

Rows: suites; columns: views (original, unseen views, Adapt3R presets). Written atomically.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from sims.libero.env import LiberoEnv
from sims.suites import SUITES, get_suite
from sims.views import named_views, resolve_views

from common.files import atomic_path

from .config import parse
from .paths import REPO_ROOT


@dataclass
class ViewsConfig:
    """Render every named view of each suite's first task into one PNG."""
    suites: str = field(default=",".join(SUITES), metadata={"help": "comma-separated suites"})
    task: int = field(default=0, metadata={"help": "task index within each suite"})
    size: int = field(default=160, metadata={"help": "image size of each tile"})
    out: str = field(default=str(REPO_ROOT / "docs" / "views.png"), metadata={"help": "output PNG"})


def _label(img: np.ndarray, text: str, scale: float = 0.4) -> np.ndarray:
    img = img.copy()
    cv2.rectangle(img, (0, 0), (img.shape[1], 14), (0, 0, 0), -1)
    cv2.putText(img, text, (3, 11), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def contact_sheet(suites: list[str], task: int, size: int) -> np.ndarray:
    rows = []
    for suite in suites:
        with LiberoEnv(suite, task, image_size=size) as env:
            state = env.reset(0)["state"]
            tiles = []
            for view in resolve_views(",".join(named_views(env.family)), env.family):
                env.set_view(view)
                text = f"{suite} ({env.family})" if view.is_original else view.name
                tiles.append(_label(env.render_camera(state), text))
            tiles.append(_label(env.render_camera(state, "robot0_eye_in_hand"), "wrist (fixed)"))
            rows.append(np.concatenate(tiles, axis=1))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows]
    return np.concatenate(rows, axis=0)


def main(argv: list[str] | None = None) -> None:
    cfg = parse(ViewsConfig, argv, prog="make views")
    suites = [get_suite(s).name for s in cfg.suites.split(",") if s.strip()]
    sheet = contact_sheet(suites, cfg.task, cfg.size)
    out = Path(cfg.out)
    with atomic_path(out) as tmp:
        if not cv2.imwrite(str(tmp), sheet[..., ::-1]):
            raise ValueError(f"cannot write {out}")
    print(out)
