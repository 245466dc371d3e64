"""`make report [RUNS="<run dirs, analysis dirs or globs>"] [OUT=name]`: the paper's tables from many runs.

Collects every `eval.json` (make eval) and `analysis.json` (make analyze) under the given paths
(default: every run and analysis under the data root) and writes, to `$ARTIFACTS/reports/<OUT>/`:

* report.md and report.html:
  - Table 1 per placement protocol: policy x suite, original view and unseen views (pooled over the
    `unseen_*` views: their average when every view has the same episodes);
  - per-view tables (the CALVIN table's layout): every evaluated view of a suite as a column;
  - the layer ablation: GeoAware runs by backbone layers, one table per suite, placement protocol, head
    and backbone (random weights apart from pretrained), with the view-independent controls (blind,
    state) of the same suite and placement as rows: the floor every preset must beat;
  - success per camera-shift level (views `level<L><v>`, sims/views.py), level 0 = original, per
    placement protocol;
  - evaluation-time ablations (ABLATE=), as their own rows;
  - the embedding analysis (cosine, invariance ratio per run and view);
* table1.png (bars), levels.png (success per shift level of every policy on one plot).

Every cell is `rate (successes/episodes, Wilson 95% interval)`; a cell with no episodes is `-`, never 0.
Runs with the same label (policy, head, backbone layers, backbone; seeds or repeats) are pooled, and the
row says how many runs. Runs of one policy and head that differ in backbone layers (the layer ablation's
presets) are never pooled: their rows name the layers. Every row names its backbone (eval.json's
`meta.backbone`: `vggt-tiny (random weights, seed 0)`, `vggt-1b (sha256:..)`, `none (raw frames)`), and
the header lists every backbone the report's runs used.
A control that sees no image (POLICY=blind, POLICY=state) is evaluated once, on one view: its result
is every view's result, so it fills the unseen columns too (marked *), the floor every vision policy
must beat on the same episodes.
"""
from __future__ import annotations

import glob
import html
import json
import re
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from policy.weights_id import parse_weights_id
from common.files import pyplot, save_figure, write_text
from sims.views import view_level

from .config import parse
from .paths import analysis_root, relative, report_dir, runs_dir
from .results import invariance_cell, rate_cell
from .stats import paired_difference, wilson

POLICY_NAMES = {("geoaware", "mlp"): "GeoAware BAKU", ("geoaware", "vqbet"): "GeoAware VQ-BeT",
                ("baku", "mlp"): "BAKU", ("baku", "vqbet"): "VQ-BeT BAKU", ("evo0", "mlp"): "Evo-0 BAKU",
                ("evo0", "vqbet"): "Evo-0 VQ-BeT", ("blind", "mlp"): "blind control (no image)",
                ("blind", "vqbet"): "blind control (no image, VQ-BeT)", ("state", "mlp"): "state control (privileged)",
                ("state", "vqbet"): "state control (privileged, VQ-BeT)"}
ROW_ORDER = ("geoaware", "baku", "evo0", "blind", "state")
CONTROL_MARK = "*"


@dataclass
class ReportConfig:
    """Tables and plots of many runs' evaluations and embedding analyses."""
    runs: str | None = field(default=None, metadata={"help": "run folders, analysis folders or globs, space- or comma-separated (default: all under the data root)"})
    out: str = field(default="report", metadata={"help": "output folder name under $ARTIFACTS/reports (or a path)"})
    artifacts: str | None = field(default=None, metadata={"help": "data root"})


@dataclass
class Evaluation:
    """One eval.json, with what the report groups it by."""
    path: Path
    meta: dict
    episodes: dict
    label: str
    policy: str
    layers: str | None
    backbone: str = "not recorded"

    @property
    def suite(self) -> str:
        return self.meta["suite"]

    @property
    def head(self) -> str:
        return self.meta.get("head", "mlp")

    @property
    def name(self) -> str:
        return POLICY_NAMES.get((self.policy, self.head), f"{self.policy} ({self.head})")

    @property
    def random_weights(self) -> bool:
        return bool(self.meta.get("random_weights"))

    @property
    def protocol(self) -> str:
        place = self.meta.get("placement", "fixed")
        if place == "fixed":
            return "LIBERO's fixed init states"
        held_out = self.meta.get("held_out", True)
        return f"{place} placements ({'held-out seeds' if held_out else 'training-demo seeds: a fit diagnostic'})"

    @property
    def view_independent(self) -> bool:
        return bool(self.meta.get("view_independent"))


# ---- collecting --------------------------------------------------------------------------------------
def expand(spec: str | None, root) -> list[Path]:
    """Paths from a space/comma-separated list of paths or globs (default: runs/ and analysis/)."""
    if not spec or not spec.strip():
        return [p for p in (runs_dir(root), analysis_root(root)) if p.is_dir()]
    out = []
    for part in [p for p in re.split(r"[,\s]+", spec.strip()) if p]:
        hits = sorted(glob.glob(str(Path(part).expanduser()), recursive=True))
        if not hits:
            raise FileNotFoundError(f"RUNS: {part!r} matches no file or folder")
        out += [Path(h) for h in hits]
    return out


def find_files(paths: list[Path], name: str) -> list[Path]:
    found = set()
    for p in paths:
        if p.is_file() and p.name == name:
            found.add(p.resolve())
        elif p.is_dir():
            found |= {q.resolve() for q in p.rglob(name)}
    return sorted(found)


def checkpoint_facts(meta: dict, cache: dict) -> dict:
    """Layers, backbone weights id and inputs of the evaluated checkpoint (eval.json's meta; older
    files without them: the checkpoint file, when it still exists)."""
    if "layers" in meta and "backbone" in meta:      # eval.json records them
        return {"layers": meta["layers"], "backbone": meta["backbone"], "inputs": meta.get("inputs")}
    path = meta.get("ckpt")
    if path not in cache:
        cache[path] = {}
        if path and Path(path).is_file():
            from policy.checkpoint import load_checkpoint
            ck = load_checkpoint(path)
            tokens = "tokens" in ck["inputs"]
            cache[path] = {"layers": ck.get("layers") if tokens else None, "inputs": list(ck["inputs"]),
                           "backbone": ck["backbone"]["weights"] if tokens else None}
    facts = dict(cache[path])
    for key in ("layers", "backbone", "inputs"):
        if meta.get(key) is not None:
            facts[key] = meta[key]
    return facts


def backbone_name(weights: str | None, inputs, random_weights: bool = False, source: str | None = None) -> str:
    """What produced a run's visual features, for a reader: 'vggt-tiny (random weights, seed 0)',
    'vggt-1b (sha256:<12 hex>)' (or the weights file's name when one was given), 'none (raw frames)',
    'none (no image)'."""
    if weights:
        try:
            kind, value, seed = parse_weights_id(weights)
        except ValueError:
            return weights
        if kind == "random":
            return f"{value} (random weights, seed {seed})"
        return f"{Path(source).name if source else 'vggt-1b'} (sha256:{value[:12]})"
    if inputs is not None:
        if "tokens" in inputs:
            return "random weights (which not recorded)" if random_weights else "not recorded"
        if "images" in inputs:
            return "none (raw frames)"
        return "none (privileged state)" if "state" in inputs else "none (no image)"
    return "random weights (which not recorded)" if random_weights else "not recorded"


def layers_text(layers: str) -> str:
    """'4,11,17,23'; runs of three or more consecutive layers as ranges: '0-23', '20-23'."""
    ks = [int(x) for x in layers.split(",")]
    parts, i = [], 0
    while i < len(ks):
        j = i
        while j + 1 < len(ks) and ks[j + 1] == ks[j] + 1:
            j += 1
        parts += [f"{ks[i]}-{ks[j]}"] if j - i >= 2 else [str(k) for k in ks[i:j + 1]]
        i = j + 1
    return ",".join(parts)


def layer_key(layers: str | None) -> tuple[int, list[int]]:
    """Sort key of a layer set: fewer layers first (even4 and last4 before all), then by index."""
    ks = [int(x) for x in layers.split(",")] if layers else []
    return len(ks), ks


def load_evaluation(path: Path, cache: dict) -> Evaluation:
    try:
        data = json.loads(path.read_text())
        meta, episodes = data["meta"], data["episodes"]
        meta["suite"], meta["policy"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not an eval.json written by make eval ({type(e).__name__}: {e})") from None
    policy, head = meta.get("policy", "geoaware"), meta.get("head", "mlp")
    facts = checkpoint_facts(meta, cache)
    layers = facts.get("layers")
    inputs = facts.get("inputs")
    if inputs is None and policy in ("blind", "state"):
        inputs = [] if policy == "blind" else ["state"]
    backbone = backbone_name(facts.get("backbone"), inputs, bool(meta.get("random_weights")),
                             (meta.get("config") or {}).get("backbone"))
    label = POLICY_NAMES.get((policy, head), f"{policy} ({head})")
    if meta.get("random_weights"):
        label += " [random weights]"
    return Evaluation(path, meta, episodes, label, policy, ",".join(map(str, layers)) if layers else None, backbone)


def label_rows(evals: list[Evaluation]) -> None:
    """Row labels that keep apart what must not be pooled: runs of one policy and head with different
    backbone layers get the layers in their label (`GeoAware BAKU, layers 20-23`), and runs that differ
    in backbone the backbone too; runs alike in all of these (seeds, repeats) share a label and pool."""
    by_name: dict[tuple, list[Evaluation]] = defaultdict(list)
    for e in evals:
        by_name[(e.name, e.random_weights)].append(e)
    for (name, random_weights), es in by_name.items():
        several_layers = len({e.layers for e in es}) > 1
        several_backbones = len({e.backbone for e in es}) > 1
        for e in es:
            label = name + (f", layers {layers_text(e.layers)}" if several_layers and e.layers else "")
            label += f", {e.backbone}" if several_backbones else ""
            e.label = label + (" [random weights]" if random_weights else "")


def collect(cfg: ReportConfig) -> tuple[list[Evaluation], list[tuple[Path, dict]]]:
    paths = expand(cfg.runs, cfg.artifacts)
    cache: dict = {}
    evals = [load_evaluation(p, cache) for p in find_files(paths, "eval.json")]
    label_rows(evals)
    analyses = []
    for p in find_files(paths, "analysis.json"):
        try:
            analyses.append((p, json.loads(p.read_text())))
        except json.JSONDecodeError as e:
            raise ValueError(f"{p}: not valid JSON ({e})") from None
    if not evals and not analyses:
        raise FileNotFoundError(f"no eval.json or analysis.json under {', '.join(str(p) for p in paths) or 'the data root'}; "
                                f"run `make eval` or `make analyze` first")
    return evals, analyses


# ---- counting ----------------------------------------------------------------------------------------
def counts(evals: list[Evaluation], views) -> tuple[int, int]:
    """(successes, episodes) over every episode of `evals` at a view in `views` (a set of names or a
    predicate). A view-independent control's episodes count for every view."""
    match = views if callable(views) else (lambda v: v in views)
    eps = [r for e in evals for r in e.episodes.values() if e.view_independent or match(r["view"])]
    return sum(bool(r["success"]) for r in eps), len(eps)


def is_unseen(view: str) -> bool:
    return view.startswith("unseen")


def is_level(view: str) -> bool:
    return view_level(view) not in (None, 0)


def cell(evals: list[Evaluation], views) -> str:
    text = rate_cell(*counts(evals, views))
    return text + CONTROL_MARK if text != "-" and any(e.view_independent for e in evals) else text


def rows_by_label(evals: list[Evaluation]) -> dict[str, list[Evaluation]]:
    rows: dict[str, list[Evaluation]] = defaultdict(list)
    for e in sorted(evals, key=lambda e: (ROW_ORDER.index(e.policy) if e.policy in ROW_ORDER else 99, e.name,
                                          e.random_weights, layer_key(e.layers), e.label)):
        rows[e.label].append(e)
    return rows


def backbone_cell(evals: list[Evaluation]) -> str:
    return ", ".join(sorted({e.backbone for e in evals}))


def row_name(label: str, evals: list[Evaluation]) -> str:
    runs = {e.meta.get("run") for e in evals}
    return label + (f" ({len(runs)} runs pooled)" if len(runs) > 1 else "")


# ---- tables ------------------------------------------------------------------------------------------
def md_table(head: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + ["| " + " | ".join(r) + " |" for r in rows]


def table1(evals: list[Evaluation]) -> list[str]:
    """Policy x suite, original and unseen (pooled) columns, per placement protocol."""
    lines = []
    for protocol in sorted({e.protocol for e in evals}):
        group = [e for e in evals if e.protocol == protocol]
        suites = sorted({e.suite for e in group})
        head = ["policy", "backbone"] + [f"{s} {c}" for s in suites for c in ("original", "unseen")]
        rows = []
        for label, es in rows_by_label(group).items():
            row = [row_name(label, es), backbone_cell(es)]
            for s in suites:
                mine = [e for e in es if e.suite == s]
                row += [cell(mine, {"original"}), cell(mine, is_unseen)]
            rows.append(row)
        lines += [f"### Table 1 - {protocol}", ""] + md_table(head, rows) + [""]
    return lines


def per_view_tables(evals: list[Evaluation]) -> list[str]:
    lines = []
    for protocol in sorted({e.protocol for e in evals}):
        for suite in sorted({e.suite for e in evals if e.protocol == protocol}):
            group = [e for e in evals if e.protocol == protocol and e.suite == suite]
            views = sorted({r["view"] for e in group for r in e.episodes.values() if not is_level(r["view"])},
                           key=lambda v: (v != "original", not is_unseen(v), v))
            if len(views) < 2:
                continue
            rows = [[row_name(label, es), backbone_cell(es)] + [cell(es, {v}) for v in views]
                    for label, es in rows_by_label(group).items()]
            lines += [f"### {suite}, every view - {protocol}", ""] + md_table(["policy", "backbone", *views], rows) + [""]
    return lines


def layer_table(evals: list[Evaluation]) -> list[str]:
    """One table per suite, placement protocol, head and backbone (random weights apart from pretrained)
    with GeoAware runs of two or more layer presets: a row per preset (seeds pooled), then the
    view-independent controls (blind, state) of the same suite and protocol."""
    groups: dict[tuple, list[Evaluation]] = defaultdict(list)
    for e in evals:
        if e.policy == "geoaware" and e.layers and not e.meta.get("ablate"):
            groups[(e.suite, e.protocol, e.head, e.random_weights, e.backbone)].append(e)
    lines = []
    for (suite, protocol, head, _, backbone), geo in sorted(groups.items()):
        by_layers: dict[str, list[Evaluation]] = defaultdict(list)
        for e in geo:
            by_layers[e.layers].append(e)
        if len(by_layers) < 2:
            continue
        rows = [[row_name(f"layers {layers_text(k)}", es), cell(es, {"original"}), cell(es, is_unseen)]
                for k, es in sorted(by_layers.items(), key=lambda kv: layer_key(kv[0]))]
        controls = [e for e in evals if e.suite == suite and e.protocol == protocol and e.policy in ("blind", "state")
                    and not e.meta.get("ablate")]
        rows += [[row_name(label, es), cell(es, {"original"}), cell(es, is_unseen)]
                 for label, es in rows_by_label(controls).items()]
        name = POLICY_NAMES.get(("geoaware", head), f"geoaware ({head})")
        lines += [f"### Layer ablation, {suite} - {protocol}: {name}, backbone {backbone}", ""] \
            + md_table(["backbone layers", "original", "unseen"], rows) + [""]
    return lines


def level_rates(evals: list[Evaluation]) -> dict[str, dict[int, tuple[int, int]]]:
    """{row label: {level: (successes, episodes)}} for rows evaluated at camera-shift levels."""
    rows = rows_by_label(evals)
    with_levels = {label for label, es in rows.items() if not any(e.view_independent for e in es)
                   and any(is_level(r["view"]) for e in es for r in e.episodes.values())}
    if not with_levels:          # a control alone (evaluated once) draws no curve
        return {}
    return {label: {L: counts(es, (lambda v, L=L: view_level(v) == L)) for L in range(0, 6)}
            for label, es in rows.items() if label in with_levels or any(e.view_independent for e in es)}


def level_groups(evals: list[Evaluation]) -> list[tuple[str, str, list[Evaluation]]]:
    """(suite, placement protocol, evaluations) of every suite and protocol with camera-shift levels."""
    keys = sorted({(e.suite, e.protocol) for e in evals})
    groups = [(s, p, [e for e in evals if (e.suite, e.protocol) == (s, p)]) for s, p in keys]
    return [g for g in groups if level_rates(g[2])]


def levels_table(evals: list[Evaluation]) -> list[str]:
    lines = []
    for suite, protocol, group in level_groups(evals):
        rates = level_rates(group)
        rows = rows_by_label(group)
        table = [[row_name(label, rows[label]), backbone_cell(rows[label])] + [rate_cell(*rates[label][L]) for L in range(6)]
                 for label in rates]
        lines += [f"### Success per camera-shift level, {suite} - {protocol}", ""] \
            + md_table(["policy", "backbone", "original", *(f"level {L}" for L in range(1, 6))], table) + [""]
    return lines


def same_checkpoint(a: Evaluation, b: Evaluation) -> bool:
    """The same trained policy (run folder, checkpoint step) evaluated on the same suite and placements."""
    keys = ("run", "step", "suite", "placement")
    return all(a.meta.get(k) == b.meta.get(k) for k in keys)


def paired_cell(e: Evaluation, bases: list[Evaluation], views) -> str:
    """'-50 (-74 to -19, 10 pairs)': e's success minus its unablated evaluations' on the same (task, view,
    episode), in points, with the paired 95% interval (stats.paired_difference); '-' without pairs."""
    wanted = views if callable(views) else (lambda v: v in views)
    base = {k: r for b in bases for k, r in b.episodes.items()}
    keys = sorted(k for k, r in e.episodes.items() if wanted(r["view"]) and k in base)
    if not keys:
        return "-"
    d, lo, hi = paired_difference([bool(e.episodes[k]["success"]) for k in keys], [bool(base[k]["success"]) for k in keys])
    return f"{100 * d:+.0f} ({100 * lo:+.0f} to {100 * hi:+.0f}, {len(keys)} pairs)"


def ablation_table(evals: list[Evaluation]) -> list[str]:
    """Each ablated evaluation as its own row, with its difference to the same checkpoint unablated on the
    same episodes (paired)."""
    abl = [e for e in evals if e.meta.get("ablate")]
    if not abl:
        return []
    rows = []
    for e in abl:
        bases = [b for b in evals if not b.meta.get("ablate") and same_checkpoint(e, b)]
        rows.append([f"{e.label} [{e.meta['ablate']}]", e.backbone, e.suite, cell([e], {"original"}), cell([e], is_unseen),
                     paired_cell(e, bases, {"original"}), paired_cell(e, bases, is_unseen)])
    return ["### Evaluation-time ablations", "",
            "Change: the ablated evaluation minus the same checkpoint unablated, on the same episodes, in points "
            "(paired 95% interval).", ""] \
        + md_table(["policy [ablation]", "backbone", "suite", "original", "unseen", "change, original", "change, unseen"], rows) + [""]


def analysis_backbone(run: dict) -> str:
    """The backbone of one analysis.json run: a policy's (`backbone`), or the raw reference's (`weights`)."""
    return backbone_name(run.get("backbone") or run.get("weights"), run.get("inputs"), bool(run.get("random_weights")))


def backbone_lines(evals: list[Evaluation], analyses: list[tuple[Path, dict]]) -> list[str]:
    """The header's list of every backbone behind the report's numbers."""
    used: dict[str, list[int]] = defaultdict(lambda: [0, 0])
    for e in evals:
        used[e.backbone][0] += 1
    for _, a in analyses:
        for b in {analysis_backbone(r) for r in a["runs"].values()}:
            used[b][1] += 1
    if not used:
        return []
    parts = [f"{b}: {', '.join(x for x in (f'{n} evaluation(s)' if n else '', f'{k} analysis(es)' if k else '') if x)}"
             for b, (n, k) in sorted(used.items())]
    return ["Backbones: " + "; ".join(parts) + ".", ""]


def analysis_tables(analyses: list[tuple[Path, dict]], root) -> list[str]:
    lines = []
    for path, a in analyses:
        meta = a["meta"]
        views = [v for v in meta["views"] if v != meta["reference_view"]]
        note = " (random backbone weights)" if meta.get("random_weights") else ""
        lines += [f"### Embedding invariance, {meta['suite']}: `{relative(path.parent, root)}`{note}", "",
                  f"{meta['frames']} frames; cells: cosine with `{meta['reference_view']}` / invariance ratio, 95% intervals.", ""]
        rows = [[run, analysis_backbone(r)] + [f"{invariance_cell(r['views'].get(v), 'cosine')} / "
                                               f"{invariance_cell(r['views'].get(v), 'ratio')}" for v in views]
                for run, r in a["runs"].items()]
        lines += md_table(["run", "backbone", *views], rows) + [""]
    return lines


# ---- plots -------------------------------------------------------------------------------------------
def error_bars(rate: np.ndarray, ci: np.ndarray) -> np.ndarray:
    """[2, n] non-negative distances from each rate to its interval's ends (rounding can cross 0); 0 for
    a missing rate (no bar is drawn there). The plots pass it as lists: matplotlib warns on a [2, 1] array
    (one bar) in its type check."""
    return np.nan_to_num(np.clip(np.stack([rate - ci[:, 0], ci[:, 1] - rate]), 0, None), nan=0.0)


def plot_table1(path: Path, evals: list[Evaluation]) -> bool:
    plt = pyplot()
    keys = sorted({(e.protocol, e.suite) for e in evals if not e.meta.get("ablate")})
    if not keys:
        return False
    fig, axes = plt.subplots(1, len(keys), figsize=(4.5 * len(keys), 3.8), squeeze=False)
    for ax, (protocol, suite) in zip(axes[0], keys):
        rows = rows_by_label([e for e in evals if (e.protocol, e.suite) == (protocol, suite) and not e.meta.get("ablate")])
        x = np.arange(len(rows))
        for k, (name, sel) in enumerate((("original", {"original"}), ("unseen", is_unseen))):
            c = [counts(es, sel) for es in rows.values()]
            rate = np.array([w / n if n else np.nan for w, n in c])
            ci = np.array([wilson(w, n) if n else (np.nan, np.nan) for w, n in c])
            ax.bar(x + (k - 0.5) * 0.4, rate, 0.4, yerr=error_bars(rate, ci).tolist(), capsize=3, label=name)
        ax.set_xticks(x, [label.replace(" [random weights]", "*") for label in rows], rotation=25, ha="right", fontsize=7)
        ax.set_ylim(0, 1)
        ax.set_title(f"{suite} - {protocol}", fontsize=8)
        ax.set_ylabel("success rate")
        ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)
    return True


def plot_levels(path: Path, evals: list[Evaluation]) -> bool:
    plt = pyplot()
    groups = level_groups(evals)
    if not groups:
        return False
    fig, axes = plt.subplots(1, len(groups), figsize=(5 * len(groups), 3.8), squeeze=False)
    for ax, (suite, protocol, group) in zip(axes[0], groups):
        for label, per in level_rates(group).items():
            L = [k for k in range(6) if per[k][1]]
            rate = np.array([per[k][0] / per[k][1] for k in L])
            ci = np.array([wilson(*per[k]) for k in L])
            ax.errorbar(L, rate, yerr=error_bars(rate, ci).tolist(), marker="o", capsize=3, label=label)
        ax.set_xlabel("camera-shift level (0 = training view)")
        ax.set_ylabel("success rate")
        ax.set_ylim(0, 1)
        ax.set_xticks(range(6))
        ax.set_title(f"{suite} - {protocol}", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)
    return True


def to_html(markdown: str, title: str) -> str:
    """The report's markdown (headings, paragraphs, pipe tables, images) as a standalone page."""
    out, table = [], []

    def flush():
        if table:
            rows = [r for r in table if not re.fullmatch(r"\|(-+\|)+", r)]
            cells = [[html.escape(c.strip()) for c in r.strip("|").split("|")] for r in rows]
            out.append("<table><tr>" + "".join(f"<th>{c}</th>" for c in cells[0]) + "</tr>"
                       + "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in cells[1:]) + "</table>")
            table.clear()
    for line in markdown.splitlines():
        if line.startswith("|"):
            table.append(line)
            continue
        flush()
        if m := re.fullmatch(r"(#+) (.*)", line):
            out.append(f"<h{len(m.group(1))}>{html.escape(m.group(2))}</h{len(m.group(1))}>")
        elif m := re.fullmatch(r"!\[(.*)\]\((.*)\)", line):
            out.append(f'<img src="{html.escape(m.group(2))}" alt="{html.escape(m.group(1))}">')
        elif line.strip():
            out.append(f"<p>{html.escape(line)}</p>")
    flush()
    style = ("body{font-family:sans-serif;max-width:1200px;margin:auto}table{border-collapse:collapse;margin:8px 0}"
             "td,th{border:1px solid #ccc;padding:3px 8px;font-size:13px}img{max-width:100%}")
    return f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title><style>{style}</style></head><body>{''.join(out)}</body></html>\n"


# ---- driver ------------------------------------------------------------------------------------------
def report(cfg: ReportConfig) -> Path:
    evals, analyses = collect(cfg)
    out = Path(cfg.out) if ("/" in cfg.out or cfg.out.startswith(".")) else report_dir(cfg.out, cfg.artifacts)
    out.mkdir(parents=True, exist_ok=True)
    lines = ["# GeoAware-VLA report", ""]
    if any(e.meta.get("random_weights") for e in evals) or any(a["meta"].get("random_weights") for _, a in analyses):
        lines += ["**Rows marked [random weights] used a random-weight backbone: they test the machinery, "
                  "they are not results about VGGT.**", ""]
    lines += backbone_lines(evals, analyses)
    lines += [f"{len(evals)} evaluation(s), {len(analyses)} embedding analysis(es). Cells: success rate "
              f"(successes/episodes, Wilson 95% interval); `-`: not evaluated. {CONTROL_MARK}: a control that sees no "
              f"image, evaluated once; its result holds for every view. Runs of one policy with different backbone "
              f"layers are separate rows, never pooled.", ""]
    plain = [e for e in evals if not e.meta.get("ablate")]
    if plain:
        lines += ["## Success rates", ""] + table1(plain)
        if plot_table1(out / "table1.png", plain):
            lines += ["![Table 1](table1.png)", ""]
        lines += per_view_tables(plain) + layer_table(plain) + levels_table(plain)
        if plot_levels(out / "levels.png", plain):
            lines += ["![success per camera-shift level](levels.png)", ""]
    lines += ablation_table(evals)
    if analyses:
        lines += ["## Embedding analysis", ""] + analysis_tables(analyses, cfg.artifacts)
    lines += ["## Sources", ""] + [f"- `{relative(e.path, cfg.artifacts)}`" for e in evals] \
        + [f"- `{relative(p, cfg.artifacts)}`" for p, _ in analyses]
    md = "\n".join(lines) + "\n"
    write_text(out / "report.md", md)
    write_text(out / "report.html", to_html(md, "GeoAware-VLA report"))
    print(md)
    return out


def main(argv: list[str] | None = None) -> None:
    cfg = parse(ReportConfig, argv, prog="make report")
    print(report(cfg) / "report.md")
