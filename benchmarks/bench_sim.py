"""Simulator wrapper overhead: `sims.libero.env.LiberoEnv` vs bare LIBERO/robosuite on the same scene.

Measures, interleaved in one process (so machine noise hits both alike):
  * step time with two 128x128 cameras, and without rendering;
  * reset time (hard reset + set_init_state; the wrapper's settle steps are excluded here).
The bare side is LIBERO's own env (`OffScreenRenderEnv` with camera observables, or `ControlEnv`
without a renderer), i.e. robosuite's step. Target: the wrapper adds at most 10%.

    python -m benchmarks.bench_sim [--suite object] [--task 0] [--steps 60] [--rounds 3]
"""
from __future__ import annotations

import argparse
import platform
import time

import numpy as np

from sims.libero.env import LiberoEnv
from common.files import write_json
from sims.gl import configure_gl
from sims.suites import get_task


def _bare_env(task, render: bool, size: int):
    from libero.libero.envs.env_wrapper import ControlEnv
    return ControlEnv(bddl_file_name=str(task.bddl_file), camera_names=["agentview", "robot0_eye_in_hand"],
                      camera_heights=size, camera_widths=size, use_camera_obs=render,
                      has_offscreen_renderer=render, has_renderer=False)


def _time_steps(step, actions) -> float:
    t = time.perf_counter()
    for a in actions:
        step(a)
    return (time.perf_counter() - t) / len(actions)


def bench(suite: str, task_i: int, steps: int, rounds: int, size: int = 128) -> dict:
    configure_gl()
    task = get_task(suite, task_i)
    rng = np.random.default_rng(0)
    actions = np.c_[rng.uniform(-0.3, 0.3, (steps, 6)), -np.ones(steps)]
    init = task.init_states()[0]
    results = {}
    for render in (True, False):
        ours = LiberoEnv(suite, task, image_size=size, render=render)
        bare = _bare_env(task, render, size)
        rows = {"ours_step": [], "bare_step": [], "ours_reset": [], "bare_reset": []}
        for _ in range(rounds):
            t = time.perf_counter(); ours.reset(0, settle_steps=0); rows["ours_reset"].append(time.perf_counter() - t)
            rows["ours_step"].append(_time_steps(ours.step, actions))
            t = time.perf_counter(); bare.reset(); bare.set_init_state(init); rows["bare_reset"].append(time.perf_counter() - t)
            rows["bare_step"].append(_time_steps(bare.step, actions))
        ours.close()
        bare.close()
        key = "2 cams %dx%d" % (size, size) if render else "no render"
        results[key] = {k: float(np.median(v)) for k, v in rows.items()}
    return results


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--suite", default="object")
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--json", default=None, help="also write the numbers to this JSON file")
    a = p.parse_args(argv)
    res = bench(a.suite, a.task, a.steps, a.rounds)
    print(f"suite {a.suite} task {a.task}, {a.steps} steps x {a.rounds} rounds (medians), "
          f"{platform.processor() or platform.machine()}, MUJOCO_GL={__import__('os').environ.get('MUJOCO_GL')}")
    print("| case | bare step (ms) | wrapper step (ms) | overhead | bare reset (s) | wrapper reset (s) |")
    print("|---|---|---|---|---|---|")
    for case, r in res.items():
        over = r["ours_step"] / r["bare_step"] - 1
        print(f"| {case} | {1e3 * r['bare_step']:.1f} | {1e3 * r['ours_step']:.1f} | {100 * over:+.1f}% "
              f"| {r['bare_reset']:.2f} | {r['ours_reset']:.2f} |")
    if a.json:
        write_json(a.json, res, indent=2)


if __name__ == "__main__":
    main()
