"""`make analyze` cost per frame and view, split into rendering and embedding.

Rendering: pipeline.analyze.render_frames (set the stored state, forward kinematics, render the
moved agentview) per image, against the bare MuJoCo render of the same camera (the limit). Embedding:
per frame, the raw-backbone reference with vggt-tiny and with the full VGGT-1B architecture (random
weights: the cost is the architecture's, the numbers are not VGGT's), and a GeoAware policy's visual
embedding (backbone + projector) from a 2-step run.

    python -m benchmarks.bench_analyze [--frames 8] [--full 1]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--full", type=int, default=1, help="1: also time the full VGGT-1B architecture")
    args = p.parse_args(argv)
    import torch

    from benchmarks.bench_eval import _tiny_checkpoint
    from pipeline.analyze import Rendered, embed_backbone, embed_policy, render_frames, select_frames
    from policy.checkpoint import load_checkpoint
    from policy.rollout import BackboneEmbedder, RolloutPolicy
    from formats.demos import list_demo_files
    from sims.libero.env import LiberoEnv
    from sims.suites import get_task
    from sims.views import View, get_view

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        ckpt_path = _tiny_checkpoint(root)
        task = get_task("object", 0)
        files = {task.name: list_demo_files(root / "demos")[0]}
        frames = select_frames(files, [task], args.frames, seed=0)
        views = [View("original"), get_view("unseen_left", task.family)]
        render_frames("object", frames[:2], views, progress=False)            # warm-up: GL, scene caches
        rendered = render_frames("object", frames, views, progress=False)
        with LiberoEnv("object", task, image_size=128) as env:               # the bare render, same camera
            env.reset(0)
            env.set_view(views[1])
            for _ in range(3):
                env._render("agentview")
            t0 = time.perf_counter()
            for _ in range(len(frames)):
                env._render("agentview")
            bare = (time.perf_counter() - t0) / len(frames)
        scene = rendered.scene_seconds
        per_image = rendered.seconds / (len(frames) * len(views))
        rows = [("render (state + forward + render), per image", per_image, f"{per_image / bare:.2f}x the bare render ({1e3 * bare:.1f} ms)"),
                ("scene build, once per task", scene, "")]

        device = torch.device("cpu")
        ck = load_checkpoint(ckpt_path)
        names = [f.task.name for f in frames]

        def timed(fn, repeat=1):
            fn()
            t = time.perf_counter()
            for _ in range(repeat):
                fn()
            return (time.perf_counter() - t) / repeat

        policy = RolloutPolicy(ck, device)
        one = Rendered({k: v for k, v in rendered.agentview.items()}, rendered.wrist, rendered.proprio, 0.0)
        s = timed(lambda: embed_policy(policy, one, views, names, 16)) / (len(frames) * len(views))
        rows.append(("embed: GeoAware policy (vggt-tiny + projector), per image", s, ""))
        tiny = BackboneEmbedder(policy.backbone, ck["image_size"], device)
        s_tiny = timed(lambda: embed_backbone(tiny, one, views, 16)) / (len(frames) * len(views))
        rows.append(("embed: raw backbone vggt-tiny, per image", s_tiny, ""))
        if args.full:
            full = BackboneEmbedder.from_source("random:vggt-1b", "even4", ck["image_size"], device)
            few = Rendered({k: v[:2] for k, v in rendered.agentview.items()}, rendered.wrist[:2], rendered.proprio[:2], 0.0)
            s_full = timed(lambda: embed_backbone(full, few, views[:1], 2)) / 2
            rows.append(("embed: raw backbone VGGT-1B architecture (random weights), per image", s_full,
                         f"{s_full / per_image:.0f}x the render"))
    print(f"bench_analyze: {len(frames)} frames x {len(views)} views, {os.cpu_count()} CPU cores, torch threads "
          f"{torch.get_num_threads()}")
    for name, sec, note in rows:
        print(f"  {name:<72} {1e3 * sec:9.1f} ms  {note}")


if __name__ == "__main__":
    main()
