"""`make coverage SUITE=object [TASKS=0,3] [EPISODES=50] [FIRST=0] [WORKERS=2] [PLACEMENT=..]`: how often the
scripted expert (sims/libero/expert/; CALVIN: sims/calvin/expert.py) solves each task, over the fixed init states
FIRST..FIRST+EPISODES-1 (PLACEMENT=sampled|wide, and CALVIN: the placement seeds of that range), without noise.

Prints a Markdown table (task, success rate, mean steps of the successful episodes, main failure
reason) and keeps it in `$ARTIFACTS/reports/expert_coverage_<suite>.md` (+ `.json`). A run over some
tasks updates their rows and keeps the others'. Episodes run without rendering (the expert reads
privileged state only, so rendering does not change what it does) in spawned worker processes.
"""
from __future__ import annotations

import json
import time
from collections import Counter
from dataclasses import dataclass, field

from tqdm import tqdm

from cache.store import code_version, now_iso
from common.files import write_json, write_text
from sims.pool import EnvSpec, SimPool
from sims.pool import env as pool_env
from sims.suites import N_FIXED_INIT_STATES, check_placement, default_placement, get_suite, load, parse_tasks, scenes, simulator

from .config import parse
from .paths import coverage_report_paths


@dataclass
class CoverageConfig:
    """Scripted-expert success rate per task over fixed init states or placement seeds."""
    suite: str = field(default="object", metadata={"help": "suite: spatial, object, goal, long, 90, calvin"})
    tasks: str = field(default="all", metadata={"help": "task indices or names, comma-separated, or all"})
    episodes: int = field(default=N_FIXED_INIT_STATES, metadata={"help": f"init states 0..episodes-1 per task (max {N_FIXED_INIT_STATES})"})
    first: int = field(default=0, metadata={"help": "first init state or placement seed (first..first+episodes-1)"})
    placement: str | None = field(default=None, metadata={"help": "fixed (LIBERO's init states, its default), sampled or wide (sims/libero/placement.py); CALVIN: seeded (its default) or wide (the task's fixture anywhere in its travel; sims/calvin/env.py)"})
    workers: int = field(default=2, metadata={"help": "parallel simulator processes (1 = in this process)"})
    artifacts: str | None = field(default=None, metadata={"help": "data root (default $ARTIFACTS or ./artifacts)"})


# ---- worker side -------------------------------------------------------------------------------
def run_one(job: tuple[str, int, int, str]) -> dict:
    """One expert episode (suite, task index, init state or placement seed, placement) in a pool worker
    (env cached per task)."""
    import numpy as np

    suite, task, init, placement = job
    run_episode = load(simulator(suite).expert)
    env = pool_env(EnvSpec(suite, task, render=False, hard_reset=False))
    t0 = time.perf_counter()
    if placement == "fixed":
        ok, steps, _, reason = run_episode(env, init, record=False)
    else:   # a seed: the suite's simulator draws the scene
        start = scenes(suite).initial_state(env, placement, init)
        ok, steps, _, reason = run_episode(env, start, rng=np.random.default_rng(init), record=False)
    return {"task": task, "init_state": init, "success": bool(ok), "steps": int(steps), "reason": reason,
            "seconds": time.perf_counter() - t0}


def run_jobs(jobs: list, workers: int, desc: str):
    """Yield run_one(job) results as they complete, in `workers` pool processes (1 = inline), with a
    progress bar showing the success rate so far."""
    wins = 0
    bar = tqdm(total=len(jobs), desc=desc, unit="ep", dynamic_ncols=True)
    try:
        with SimPool(workers, inline=workers <= 1) as pool:
            for job, kind, r in pool.map_unordered(run_one, jobs):
                if kind == "error":
                    raise RuntimeError(f"coverage episode {job}: {r}")
                wins += r["success"]
                bar.update()
                bar.set_postfix_str(f"success {wins}/{bar.n} ({100 * wins / bar.n:.0f}%)")
                yield r
    finally:
        bar.close()


# ---- report ------------------------------------------------------------------------------------
def summarize(task, results: list[dict]) -> dict:
    ok = [r for r in results if r["success"]]
    reasons = Counter(_short_reason(r["reason"]) for r in results if not r["success"])
    return {"index": task.index, "task": task.name, "episodes": len(results), "successes": len(ok),
            "success_rate": len(ok) / max(1, len(results)),
            "mean_steps": (sum(r["steps"] for r in ok) / len(ok)) if ok else None,
            "init_states": sorted(r["init_state"] for r in results),
            "failed_init_states": sorted(r["init_state"] for r in results if not r["success"]),
            "failure_reasons": dict(reasons.most_common()),
            "seconds": sum(r["seconds"] for r in results)}


def _short_reason(reason: str | None) -> str:
    if not reason:
        return "?"
    return reason.split(" in phase ")[0].split(":")[0] if reason.startswith("timeout") else reason[:80]


def _span(states: list[int]) -> str:
    if not states:
        return "-"
    if len(states) > 1 and states == list(range(states[0], states[-1] + 1)):
        return f"{states[0]}-{states[-1]}"
    return ",".join(map(str, states))


def markdown(suite: str, rows: list[dict], threshold: float = 0.8) -> str:
    rows = sorted(rows, key=lambda r: r["index"])
    lines = ["| # | task | success | mean steps | s / episode | init states | main failure | code, date |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        steps = f"{r['mean_steps']:.0f}" if r["mean_steps"] is not None else "-"
        secs = f"{r['seconds'] / r['episodes']:.1f}" if r.get("seconds") and r["episodes"] else "-"
        fail = next(iter(r["failure_reasons"]), "") if r["failure_reasons"] else ""
        made = f"{r['code_version']}, {r['measured'][:10]}" if r.get("code_version") else "-"
        lines.append(f"| {r['index']} | {r['task']} | {r['successes']}/{r['episodes']} ({100 * r['success_rate']:.0f}%) "
                     f"| {steps} | {secs} | {_span(r['init_states'])} | {fail} | {made} |")
    good = sum(r["success_rate"] >= threshold for r in rows)
    tot_s = sum(r["successes"] for r in rows)
    tot_e = sum(r["episodes"] for r in rows)
    lines.append("")
    lines.append(f"{suite}: {good}/{len(rows)} tasks at >= {100 * threshold:.0f}% expert success; "
                 f"{tot_s}/{tot_e} episodes overall ({100 * tot_s / max(1, tot_e):.0f}%).")
    return "\n".join(lines)


def merge_rows(json_path, rows: list[dict]) -> list[dict]:
    """This run's rows over the earlier report's (a run over some tasks keeps the others' rows)."""
    merged = {}
    if json_path.is_file():
        try:
            merged = {r["task"]: r for r in json.loads(json_path.read_text())["tasks"]}
        except (ValueError, KeyError):
            merged = {}
    merged.update({r["task"]: r for r in rows})
    return sorted(merged.values(), key=lambda r: r["index"])


def coverage(suite: str, tasks: str = "all", episodes: int = N_FIXED_INIT_STATES, first: int = 0, workers: int = 2,
             artifacts: str | None = None, placement: str | None = None) -> list[dict]:
    suite = get_suite(suite).name
    task_list = parse_tasks(suite, tasks)
    placement = check_placement(suite, default_placement(suite, placement))
    default = placement == simulator(suite).placement   # the suite's default scenes: the report keeps the plain name
    if episodes < 1 or first < 0 or (placement == "fixed" and first + episodes > N_FIXED_INIT_STATES):
        raise ValueError(f"init states {first}..{first + episodes - 1} out of range; valid: 0..{N_FIXED_INIT_STATES - 1}")
    jobs = [(suite, t.index, i, placement) for t in task_list for i in range(first, first + episodes)]
    by_task: dict[int, list[dict]] = {t.index: [] for t in task_list}
    t0 = time.perf_counter()
    for r in run_jobs(jobs, workers, f"coverage {suite}"):
        by_task[r["task"]].append(r)
    wall = time.perf_counter() - t0
    version, measured = code_version(), now_iso()   # each row says which expert measured it, and when
    rows = [{**summarize(t, by_task[t.index]), "code_version": version, "measured": measured} for t in task_list]

    md_path, json_path = coverage_report_paths(suite if default else f"{suite}_{placement}", artifacts)
    all_rows = merge_rows(json_path, rows)
    write_json(json_path, {"suite": suite, "tasks": all_rows, "last_run_wall_s": wall, "last_run_workers": workers})
    write_text(md_path, f"# Scripted-expert coverage: {suite}\n\n" + markdown(suite, all_rows)
               + f"\n\nLast run: {len(jobs)} episodes in {wall:.0f} s with {workers} worker(s).\n"
               + f"Command: `make coverage SUITE={suite}"
               + (f" TASKS={tasks}" if tasks not in ("all", "", None) else "") + f" EPISODES={episodes}"
               + ("" if default else f" PLACEMENT={placement} FIRST={first}") + "`\n")
    print(markdown(suite, rows))
    print(f"\n{len(jobs)} episodes in {wall:.0f} s; report: {md_path}")
    return rows


def main(argv: list[str] | None = None) -> None:
    cfg = parse(CoverageConfig, argv, prog="make coverage")
    coverage(cfg.suite, cfg.tasks, cfg.episodes, cfg.first, cfg.workers, cfg.artifacts, cfg.placement)
