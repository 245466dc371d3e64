"""`make coverage SUITE=object [TASKS=0,3] [EPISODES=50] [WORKERS=2]`: how often the scripted expert
(sims/expert.py) solves each task, over the fixed init states 0..EPISODES-1, without noise.

Prints a Markdown table (task, success rate, mean steps of the successful episodes, main failure
reason) and keeps it in `$ARTIFACTS/reports/expert_coverage_<suite>.md` (+ `.json`). A run over some
tasks updates their rows and keeps the others'. Episodes run without rendering (the expert reads
privileged state only, so rendering does not change what it does) in spawned worker processes.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import time
from collections import Counter
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from sims.suites import get_suite, parse_tasks

from .config import parse
from .paths import reports_dir


@dataclass
class CoverageConfig:
    """Scripted-expert success rate per task over the fixed init states."""
    suite: str = field(default="object", metadata={"help": "suite: spatial, object, goal, long, 90"})
    tasks: str = field(default="all", metadata={"help": "task indices or names, comma-separated, or all"})
    episodes: int = field(default=50, metadata={"help": "init states 0..episodes-1 per task (max 50)"})
    first: int = field(default=0, metadata={"help": "first init state (init states first..first+episodes-1)"})
    workers: int = field(default=2, metadata={"help": "parallel simulator processes (1 = in this process)"})
    artifacts: str | None = field(default=None, metadata={"help": "data root (default $ARTIFACTS or ./artifacts)"})


# ---- worker side -------------------------------------------------------------------------------
_ENV = {}


def _episode(job: tuple[str, int, int]) -> dict:
    """Run one expert episode (suite, task index, init state) in this process; env cached per task."""
    from sims.env import LiberoEnv
    from sims.expert import run_episode
    suite, task, init = job
    if _ENV.get("key") != (suite, task):
        if "env" in _ENV:
            _ENV.pop("env").close()
        _ENV["env"] = LiberoEnv(suite, task, render=False, hard_reset=False)
        _ENV["key"] = (suite, task)
    t0 = time.perf_counter()
    ok, steps, _, reason = run_episode(_ENV["env"], init, record=False)
    return {"task": task, "init_state": init, "success": bool(ok), "steps": int(steps), "reason": reason,
            "seconds": time.perf_counter() - t0}


def _worker_init() -> None:
    import logging
    import os
    import warnings
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    warnings.filterwarnings("ignore")
    logging.getLogger("robosuite_logs").setLevel(logging.ERROR)


def run_jobs(jobs: list, fn, workers: int, desc: str, postfix=None):
    """Yield fn(job) results as they complete, in `workers` spawned processes (1 = inline)."""
    bar = tqdm(total=len(jobs), desc=desc, unit="ep", dynamic_ncols=True)
    try:
        if workers <= 1:
            for job in jobs:
                r = fn(job)
                bar.update()
                if postfix:
                    bar.set_postfix_str(postfix(r))
                yield r
            return
        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                 initializer=_worker_init) as ex:
            pending = set()
            it = iter(jobs)
            for job in it:
                pending.add(ex.submit(fn, job))
                if len(pending) >= workers:
                    break
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in done:
                    r = f.result()
                    bar.update()
                    if postfix:
                        bar.set_postfix_str(postfix(r))
                    yield r
                    nxt = next(it, None)
                    if nxt is not None:
                        pending.add(ex.submit(fn, nxt))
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
    if states == list(range(states[0], states[-1] + 1)):
        return f"{states[0]}-{states[-1]}"
    return ",".join(map(str, states))


def markdown(suite: str, rows: list[dict], threshold: float = 0.8) -> str:
    rows = sorted(rows, key=lambda r: r["index"])
    lines = ["| # | task | success | mean steps | init states | main failure |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        steps = f"{r['mean_steps']:.0f}" if r["mean_steps"] is not None else "-"
        fail = next(iter(r["failure_reasons"]), "") if r["failure_reasons"] else ""
        lines.append(f"| {r['index']} | {r['task']} | {r['successes']}/{r['episodes']} ({100 * r['success_rate']:.0f}%) "
                     f"| {steps} | {_span(r['init_states'])} | {fail} |")
    good = sum(r["success_rate"] >= threshold for r in rows)
    tot_s = sum(r["successes"] for r in rows)
    tot_e = sum(r["episodes"] for r in rows)
    lines.append("")
    lines.append(f"{suite}: {good}/{len(rows)} tasks at >= {100 * threshold:.0f}% expert success; "
                 f"{tot_s}/{tot_e} episodes overall ({100 * tot_s / max(1, tot_e):.0f}%).")
    return "\n".join(lines)


def report_paths(suite: str, artifacts: str | None) -> tuple[Path, Path]:
    d = reports_dir(artifacts)
    return d / f"expert_coverage_{suite}.md", d / f"expert_coverage_{suite}.json"


def coverage(suite: str, tasks: str = "all", episodes: int = 50, first: int = 0, workers: int = 2,
             artifacts: str | None = None) -> list[dict]:
    suite = get_suite(suite).name
    task_list = parse_tasks(suite, tasks)
    if not 1 <= episodes or first < 0 or first + episodes > 50:
        raise ValueError(f"init states {first}..{first + episodes - 1} out of range; valid: 0..49")
    jobs = [(suite, t.index, i) for t in task_list for i in range(first, first + episodes)]
    by_task: dict[int, list[dict]] = {t.index: [] for t in task_list}
    wins = [0, 0]

    def postfix(r):
        wins[0] += r["success"]
        wins[1] += 1
        return f"success {wins[0]}/{wins[1]} ({100 * wins[0] / wins[1]:.0f}%)"

    t0 = time.perf_counter()
    for r in run_jobs(jobs, _episode, workers, f"coverage {suite}", postfix):
        by_task[r["task"]].append(r)
    wall = time.perf_counter() - t0
    rows = [summarize(t, by_task[t.index]) for t in task_list]

    md_path, json_path = report_paths(suite, artifacts)
    md_path.parent.mkdir(parents=True, exist_ok=True)
    merged = {}
    if json_path.is_file():
        try:
            merged = {r["task"]: r for r in json.loads(json_path.read_text())["tasks"]}
        except (ValueError, KeyError):
            merged = {}
    for r in rows:
        merged[r["task"]] = r
    all_rows = sorted(merged.values(), key=lambda r: r["index"])
    json_path.write_text(json.dumps({"suite": suite, "tasks": all_rows, "last_run_wall_s": wall,
                                     "last_run_workers": workers}, indent=1))
    text = (f"# Scripted-expert coverage: {suite}\n\n" + markdown(suite, all_rows)
            + f"\n\nLast run: {len(jobs)} episodes in {wall:.0f} s with {workers} worker(s).\n"
            + f"Command: `make coverage SUITE={suite}"
            + (f" TASKS={tasks}" if tasks not in ("all", "", None) else "") + f" EPISODES={episodes}`\n")
    md_path.write_text(text)
    print(markdown(suite, rows))
    print(f"\n{len(jobs)} episodes in {wall:.0f} s; report: {md_path}")
    return rows


def main(argv: list[str] | None = None) -> None:
    cfg = parse(CoverageConfig, argv, prog="make coverage")
    coverage(cfg.suite, cfg.tasks, cfg.episodes, cfg.first, cfg.workers, cfg.artifacts)
