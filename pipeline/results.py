"""Success tables and plots of evaluation episodes (eval.json's `episodes`), with their statistics.

Every success rate is reported with its episode count and a Wilson 95% interval (stats.wilson):
`70% (14/20, 48-85)`.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from common.files import pyplot, save_figure, write_text

from .stats import wilson


def summarize(results: dict, tasks: list[str], views: list[str]) -> dict:
    """{(task, view): (success rate, episodes, successes)} for the pairs that have episodes."""
    table = {}
    for t in tasks:
        for v in views:
            eps = [r for r in results.values() if r["task"] == t and r["view"] == v]
            if eps:
                wins = sum(bool(r["success"]) for r in eps)
                table[(t, v)] = (wins / len(eps), len(eps), wins)
    return table


def rate_entry(wins: int, n: int) -> dict:
    """{"successes", "episodes", "rate", "ci95": [lo, hi]}: one success rate as eval.json stores it."""
    lo, hi = wilson(wins, n) if n else (0.0, 1.0)
    return {"successes": wins, "episodes": n, "rate": wins / n if n else None, "ci95": [round(lo, 4), round(hi, 4)]}


def success_summary(results: dict, tasks: list[str], views: list[str]) -> dict:
    """eval.json's `summary`: each view's success over all tasks and each (task, view), every rate with
    its episode count and Wilson 95% interval; with unseen views, their pooled rate too."""
    table = summarize(results, tasks, views)
    out = {"views": {v: rate_entry(*pooled(results, [v])) for v in views},
           "tasks": {t: {v: rate_entry(table[(t, v)][2], table[(t, v)][1]) for v in views if (t, v) in table}
                     for t in tasks},
           "interval": "Wilson 95%"}
    unseen = [v for v in views if v != "original"]
    if unseen:
        out["unseen_pooled"] = rate_entry(*pooled(results, unseen))
    return out


def rate_cell(wins: int, n: int) -> str:
    """'70% (14/20, 48-85)': rate, successes / episodes, Wilson 95% interval in percent."""
    if n == 0:
        return "-"
    lo, hi = wilson(wins, n)
    return f"{100 * wins / n:.0f}% ({wins}/{n}, {100 * lo:.0f}-{100 * hi:.0f})"


def pooled(results: dict, views: list[str]) -> tuple[int, int]:
    """(successes, episodes) over every episode at `views`."""
    eps = [r for r in results.values() if r["view"] in views]
    return sum(bool(r["success"]) for r in eps), len(eps)


def table_lines(results: dict, tasks: list[str], views: list[str]) -> list[str]:
    table = summarize(results, tasks, views)
    unseen = [v for v in views if v != "original"]
    head = ["task", *views] + (["unseen (pooled)"] if unseen else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for t in tasks:
        cells = [t] + [rate_cell(table[(t, v)][2], table[(t, v)][1]) if (t, v) in table else "-" for v in views]
        if unseen:
            cells.append(rate_cell(*pooled({k: r for k, r in results.items() if r["task"] == t}, unseen)))
        lines.append("| " + " | ".join(cells) + " |")
    total = ["**all tasks**"] + [rate_cell(*pooled(results, [v])) for v in views]
    if unseen:
        total.append(rate_cell(*pooled(results, unseen)))
    lines.append("| " + " | ".join(total) + " |")
    return lines


def write_reports(out: Path, results: dict, tasks: list[str], views: list[str], meta: dict) -> None:
    """results.md (table with intervals), bars.png and, for a yaw sweep, sweep.png."""
    lines = [f"# Evaluation: {meta['suite']}, {meta['run']}", ""]
    if meta.get("random_weights"):
        lines += ["**Random backbone weights: a smoke run, not a result.**", ""]
    if meta.get("policy") == "state":
        lines += ["**POLICY=state: a diagnostic control on privileged object poses, not a vision policy.**", ""]
    if meta.get("view_independent"):
        lines += ["**The policy renders nothing: its episodes are view-independent, evaluated once (the column "
                  "is every view's result).**", ""]
    if meta.get("ablate"):
        lines += [f"**Ablation `{meta['ablate']}`:** that camera's input replaced (policy/rollout.py, Ablation).", ""]
    starts = meta.get("starts") or f"init states 0..{meta['episodes'] - 1}"
    lines += [f"Checkpoint `{meta['ckpt']}` (step {meta['step']}), exec {meta['exec']}, "
              f"{meta['episodes']} episodes per task and view; {starts}; max steps {meta['max_steps']}. "
              f"Cells: success rate (successes/episodes, Wilson 95% interval).", ""]
    lines += table_lines(results, tasks, views)
    if meta.get("timing"):
        lines += ["", "Per-step time: " + ", ".join(f"{k} {1e3 * v:.1f} ms" for k, v in meta["timing"].items())]
    write_text(out / "results.md", "\n".join(lines) + "\n")
    table = summarize(results, tasks, views)
    plot_bars(out / "bars.png", table, tasks, views)
    plot_sweep(out / "sweep.png", table, tasks, views)


def plot_bars(path: Path, table: dict, tasks: list[str], views: list[str]) -> None:
    plt = pyplot()
    unseen = [v for v in views if v != "original"]
    fig, ax = plt.subplots(figsize=(max(5, 1.2 * len(tasks)), 3.5))
    x = np.arange(len(tasks))
    o = [table.get((t, "original"), (np.nan,))[0] for t in tasks]
    u = [np.nanmean([table.get((t, v), (np.nan,))[0] for v in unseen]) if unseen else np.nan for t in tasks]
    ax.bar(x - 0.2, o, 0.4, label="original")
    if unseen:
        ax.bar(x + 0.2, u, 0.4, label="unseen (mean)")
    ax.set_xticks(x, [f"task {i}" for i in range(len(tasks))])
    ax.set_ylim(0, 1)
    ax.set_ylabel("success rate")
    ax.legend()
    fig.tight_layout()
    save_figure(fig, path)


def plot_sweep(path: Path, table: dict, tasks: list[str], views: list[str]) -> None:
    """Success against the agentview's yaw, when the views are a yaw sweep."""
    sweep = [v for v in views if v.startswith("yaw=") or v == "original"]
    if len(sweep) <= 2:
        return
    plt = pyplot()
    yaws = sorted((0.0 if v == "original" else float(v.split("=")[1].split(",")[0]), v) for v in sweep)
    rate = [np.mean([table[(t, v)][0] for t in tasks if (t, v) in table]) for _, v in yaws]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot([y for y, _ in yaws], rate, "o-")
    ax.set_xlabel("agentview yaw about the scene (deg)")
    ax.set_ylabel("success rate (mean over tasks)")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path)


# ---- view invariance of embeddings (make analyze) ----------------------------------------------------
def _num(x, digits: int = 3) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def invariance_cell(stats: dict | None, key: str) -> str:
    """'0.912 (0.90-0.92)' for a statistic with its interval; '-' when missing; 'collapsed' for a ratio
    of an encoder that maps every frame to one point."""
    if not stats:
        return "-"
    if key == "ratio" and stats.get("collapsed"):
        return "collapsed"
    ci = stats.get(f"{key}_ci")
    return _num(stats.get(key)) + (f" ({_num(ci[0])}-{_num(ci[1])})" if ci else "")


def invariance_lines(result: dict) -> list[str]:
    """Markdown: one table per statistic (cosine, L2, ratio), runs x views, with 95% intervals."""
    meta = result["meta"]
    views = [v for v in meta["views"] if v != meta["reference_view"]]
    lines = [f"# View invariance of visual embeddings: {meta['suite']}", ""]
    if meta.get("random_weights"):
        lines += ["**Random backbone weights: these numbers describe an untrained backbone, not VGGT.**", ""]
    lines += [f"{meta['frames']} demo frames of {len(meta['tasks'])} task(s), re-rendered from their simulator "
              f"states at each view and compared with the same frame at `{meta['reference_view']}` "
              f"(the training view). Cells: mean (95% interval).", ""]
    for key, title in (("cosine", "Cosine similarity (1 = unchanged)"),
                       ("l2", "Unit-normalised L2 distance (0 = unchanged, 2 = opposite)"),
                       ("ratio", "Invariance ratio: across-view distance / distance between different frames "
                                 "(0 = invariant, 1 = the view moves it as much as the scene)")):
        lines += [f"## {title}", "", "| run | " + " | ".join(views) + " |", "|" + "---|" * (len(views) + 1)]
        for run, r in result["runs"].items():
            lines.append(f"| {run} | " + " | ".join(invariance_cell(r["views"].get(v), key) for v in views) + " |")
        lines.append("")
    return lines


def plot_similarity(path: Path, result: dict) -> None:
    """Bars: cosine similarity with the training view per run (groups) and view (bars), with intervals."""
    plt = pyplot()
    meta = result["meta"]
    views = [v for v in meta["views"] if v != meta["reference_view"]]
    runs = list(result["runs"])
    if not views or not runs:
        return
    fig, ax = plt.subplots(figsize=(max(5, 1.0 * len(runs) * max(1, len(views)) / 2 + 2), 3.8))
    width = 0.8 / len(views)
    x = np.arange(len(runs))
    for k, v in enumerate(views):
        m = np.array([result["runs"][r]["views"][v]["cosine"] for r in runs])
        ci = np.array([result["runs"][r]["views"][v]["cosine_ci"] for r in runs])
        ax.bar(x + (k - (len(views) - 1) / 2) * width, m, width, yerr=[m - ci[:, 0], ci[:, 1] - m], capsize=2, label=v)
    ax.set_xticks(x, [r if len(r) < 28 else r[:25] + "..." for r in runs], rotation=20, ha="right", fontsize=7)
    ax.set_ylabel(f"cosine with {meta['reference_view']}")
    ax.set_ylim(min(0.0, ax.get_ylim()[0]), 1.05)
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)


def plot_tsne(path: Path, embeddings: dict, views: list[str], seed: int = 0) -> None:
    """t-SNE of each run's embeddings of every frame at every view, coloured by view, one panel per run."""
    plt = pyplot()
    from sklearn.manifold import TSNE
    runs = list(embeddings)
    cols = min(4, len(runs))
    rows = -(-len(runs) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.0 * rows), squeeze=False)
    for ax, run in zip(axes.flat, runs):
        x = np.concatenate([embeddings[run][v] for v in views]).astype(np.float64)
        labels = np.repeat(np.arange(len(views)), [len(embeddings[run][v]) for v in views])
        perplexity = float(max(2.0, min(30.0, (len(x) - 1) / 3)))
        if np.ptp(x, axis=0).max() < 1e-9:            # a collapsed encoder: every point is the same
            y = np.zeros((len(x), 2))
        else:
            y = TSNE(2, perplexity=perplexity, init="pca", random_state=seed).fit_transform(x)
        for k, v in enumerate(views):
            ax.scatter(*y[labels == k].T, s=6, label=v)
        ax.set_title(run if len(run) < 34 else run[:31] + "...", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    for ax in list(axes.flat)[len(runs):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=6, markerscale=2)
    fig.tight_layout()
    save_figure(fig, path)
