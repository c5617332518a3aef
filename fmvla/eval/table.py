"""The paper's result tables from a sweep folder: Table 1 (success rates), the token ablation, Table 3 (latency).

    python -m fmvla.eval.table SWEEP_DIR [SWEEP_DIR ...] [--out DIR] [--latency bench.json]

Several folders (sweeps or single job folders) are pooled into one table, e.g. rows trained in different
sweeps; --out is then required. A metrics.json file named in their place is one job as it stands (e.g. an
`eval.py out_dir=<run>/<name>` evaluation; its job folder, for the config, is the one above it). Every
folder under each SWEEP_DIR (at any depth, hidden folders skipped) holding `eval/metrics.json` is one evaluated job:
{"task", "row", "trials", "successes", "success_rate", "by_target", "failure_reasons", "checkpoint"} and,
for VAE memories, "num_memory_tokens" (K). What is read, in order:
  row   metrics "row", else the job's `.hydra/config.yaml` `row` (the Table-1 row id, conf/experiment/paper/);
        a memory name in its place maps to the row its conf/memory/*.yaml names (none -> pi05, fm_vae -> fm_vla)
  task  metrics "task", else the job config's `task.name`
  K     metrics "num_memory_tokens", else a top-level `vae_k` in the job config (e.g. `+vae_k=16` beside
        `memory.vae_checkpoint=...`), else unknown
  seed  the job config's `seed`, else unknown
Table 1 pools each (row, task) over its seeds: one job per seed (the newest eval/metrics.json of that seed,
with a warning when a seed has several), successes and trials summed. VAE rows (fm_vla, force_only) with a K other than the paper's 8 are token-ablation jobs and stay
out of Table 1; the ablation plots fm_vla on wipe against K. Written into --out (default SWEEP_DIR):
table1.{md,csv,tex}, table1_significance.md (95% intervals, Fisher p vs pi0.5), table1_budget.md (each
cell's training steps and minutes, from the job's metrics.json), table1_vs_paper.md (each cell beside the
paper's), token_ablation.{png,md,csv}
(when K-tagged jobs exist), latency.{md,tex} (--latency).

`WriteTablesOnMultirunEnd` (registered in conf/hydra/default.yaml) does the same at the end of every multirun.
This module imports no torch or matplotlib at load time: Hydra imports it at every start.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import re
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

from hydra.experimental.callback import Callback
from omegaconf import OmegaConf

from fmvla.config import memory_rows
from fmvla.eval.stats import fisher_one_sided, wilson_interval
from fmvla.policy.config import BASELINE_ROW  # the memoryless policy every memory row is tested against
from fmvla.utils import atomic_path, write_text_atomic

DASH = "–"
TASKS = [("cups", "Task 1: Cups"), ("buttons", "Task 2: Buttons"), ("wipe", "Task 3: Wipe")]
MODALITY, ARCHITECTURE = "Modality ablation (VAE)", "Architecture ablation (Force + Short State History)"


@dataclass(frozen=True)
class Row:
    id: str
    label: str  # Markdown / plain text
    tex: str
    group: str | None = None  # the paper's section rule above a block of rows


# Table 1 of the paper, in its order
ROWS = [
    Row("pi05", "π0.5 (no history)", r"$\pi_{0.5}$ (no history)"),
    Row("ta_vla", "TA-VLA", "TA-VLA"),
    Row("pi_mem", "π-MEM", r"$\pi$-MEM"),
    Row("force_only", "Force history only", "Force history only", MODALITY),
    Row("state_only", "State history only", "State history only", MODALITY),
    Row("fm_gru", "FM-VLA (GRU)", "FM-VLA (GRU)", ARCHITECTURE),
    Row("fm_qformer", "FM-VLA (Q-Former)", "FM-VLA (Q-Former)", ARCHITECTURE),
    Row("fm_vla", "FM-VLA (VAE, ours)", "FM-VLA (VAE, ours)", ARCHITECTURE),
]
ROW_BY_ID = {r.id: r for r in ROWS}
# the paper's Table 1 (18 trials a cell on the real robot): row -> task -> successes
PAPER_TRIALS = 18
PAPER_SUCCESSES = {
    "pi05": {"cups": 13, "buttons": 2, "wipe": 0},
    "ta_vla": {"cups": 9, "buttons": 2, "wipe": 1},
    "pi_mem": {"cups": 14, "buttons": 6, "wipe": 9},
    "force_only": {"cups": 10, "buttons": 0, "wipe": 4},
    "state_only": {"cups": 18, "buttons": 2, "wipe": 2},
    "fm_gru": {"cups": 10, "buttons": 7, "wipe": 1},
    "fm_qformer": {"cups": 18, "buttons": 3, "wipe": 10},
    "fm_vla": {"cups": 18, "buttons": 13, "wipe": 14},
}
# rows the paper lacks that fmvla defines (conf/experiment/diagnostic/); other unknown rows show as their ids
DIAGNOSTIC_ROWS = {"event_oracle": Row("event_oracle", "True-progress oracle (diagnostic)",
                                       "True-progress oracle (diagnostic)", "Diagnostic (not in the paper)")}
PAPER_K = 8  # the VAE's K in Table 1
VAE_ROWS = {"fm_vla", "force_only"}  # rows whose K the token ablation varies
ABLATION_ROW, ABLATION_TASK, ABLATION_KS = "fm_vla", "wipe", (4, 8, 16, 32)


@dataclass(frozen=True)
class JobResult:
    job_dir: Path
    row: str | None
    task: str | None
    trials: int
    successes: int
    k: int | None
    mtime: float
    steps: int | None = None  # the training's global_step and seconds (the job's metrics.json), when recorded
    train_seconds: float | None = None
    seed: int | None = None

    @property
    def rate(self) -> float | None:
        return 100.0 * self.successes / self.trials if self.trials > 0 else None


@dataclass(frozen=True)
class Cell:
    """One table cell: the jobs of one (row, task) (or ablation K), one per seed, in seed order, pooled:
    successes and trials summed, so two 36-trial seeds make one 72-trial cell."""
    jobs: tuple[JobResult, ...]

    @property
    def successes(self) -> int:
        return sum(j.successes for j in self.jobs)

    @property
    def trials(self) -> int:
        return sum(j.trials for j in self.jobs)

    @property
    def rate(self) -> float | None:
        return 100.0 * self.successes / self.trials if self.trials > 0 else None

    @property
    def seeds(self) -> list[int | None]:
        return [j.seed for j in self.jobs]

    @property
    def job_dirs(self) -> str:
        return ";".join(str(j.job_dir) for j in self.jobs)


# ---------------------------------------------------------------------------------------------- scanning


def _job_config(job_dir: Path):
    path = job_dir / ".hydra" / "config.yaml"
    return OmegaConf.load(path) if path.is_file() else OmegaConf.create({})


def _select(cfg, key: str):
    try:  # the saved job config keeps its interpolations: a key that needs a live Hydra run is just unknown
        return OmegaConf.select(cfg, key, default=None)
    except Exception:
        return None


def _optional_int(value) -> int | None:
    try:
        return int(value) if value is not None else None
    except (TypeError, ValueError):
        return None


def load_job(metrics_path: Path) -> JobResult:
    """One evaluated job from its eval/metrics.json (+ its .hydra/config.yaml for what the metrics lack)."""
    job_dir = metrics_path.parent.parent
    m = json.loads(metrics_path.read_text())
    if not isinstance(m, dict) or "trials" not in m or "successes" not in m:
        raise ValueError(f"{metrics_path}: expected a JSON object with 'trials' and 'successes'")
    cfg = _job_config(job_dir)
    row = m.get("row") if m.get("row") is not None else _select(cfg, "row")
    task = m.get("task") if m.get("task") is not None else _select(cfg, "task.name")
    k = _optional_int(m.get("num_memory_tokens"))
    if k is None:
        k = _optional_int(_select(cfg, "vae_k"))
    # runs from before memories named their rows reported a memory name in its place
    row = None if row is None else memory_rows().get(str(row), str(row))
    steps, seconds = _training_budget(job_dir)
    return JobResult(job_dir=job_dir, row=row, task=None if task is None else str(task),
                     trials=int(m["trials"]), successes=int(m["successes"]), k=k,
                     mtime=metrics_path.stat().st_mtime, steps=steps, train_seconds=seconds,
                     seed=_optional_int(_select(cfg, "seed")))


def _training_budget(job_dir: Path) -> tuple[int | None, float | None]:
    """(global_step, train_seconds) from the job's training summary (fmvla.training), (None, None) without one."""
    try:
        summary = json.loads((job_dir / "metrics.json").read_text())
    except (OSError, ValueError):
        return None, None
    if not isinstance(summary, dict):
        return None, None
    seconds = summary.get("train_seconds")
    return _optional_int(summary.get("global_step")), float(seconds) if isinstance(seconds, (int, float)) else None


def _as_dirs(sweep_dirs) -> list[Path]:
    return [Path(sweep_dirs)] if isinstance(sweep_dirs, (str, Path)) else [Path(d) for d in sweep_dirs]


def scan(sweep_dirs) -> list[JobResult]:
    """Every job folder under `sweep_dirs` (one folder or several) with an eval/metrics.json, and each metrics
    file named in their place; a job reached twice counts once; unreadable ones warn and are skipped."""
    paths = {}  # resolved -> as found, first wins
    for d in _as_dirs(sweep_dirs):
        found = [d] if d.is_file() else sorted(  # "**" matches d too: a job folder works
            p for p in d.rglob("eval/metrics.json")
            if not any(part.startswith(".") for part in p.relative_to(d).parts))  # e.g. a cell being archived
        for path in found:
            paths.setdefault(path.resolve(), path)
    results = []
    for path in paths.values():
        try:
            results.append(load_job(path))
        except (OSError, ValueError, TypeError) as e:  # JSONDecodeError is a ValueError
            warnings.warn(f"skipping {path}: {e}", stacklevel=2)
    return results


def pool_seeds(results, key, what: str) -> dict:
    """{key(r): Cell of its jobs, one per seed}. Several jobs of one key and seed (re-evaluations, reruns)
    keep the newest, with a warning naming the others; jobs of unknown seed count as one seed."""
    groups: dict = {}
    for r in results:
        groups.setdefault(key(r), {}).setdefault(r.seed, []).append(r)
    cells = {}
    for k, by_seed in groups.items():
        chosen = []
        for seed, rs in by_seed.items():
            rs = sorted(rs, key=lambda r: r.mtime)
            chosen.append(rs[-1])
            if len(rs) > 1:
                others = ", ".join(str(r.job_dir) for r in rs[:-1])
                warnings.warn(f"{what} {k}, seed {seed}: {len(rs)} jobs, taking the newest {rs[-1].job_dir} "
                              f"(ignoring {others})", stacklevel=2)
        cells[k] = Cell(tuple(sorted(chosen, key=lambda r: (r.seed is None, r.seed or 0))))
    return cells


# ---------------------------------------------------------------------------------------------- Table 1


def _in_table1(r: JobResult) -> bool:
    # token-ablation jobs (a VAE row with a K other than the paper's) have their own figure
    return r.row is not None and r.task is not None and not (r.row in VAE_ROWS and r.k not in (None, PAPER_K))


def table1_cells(results) -> dict[tuple[str, str], Cell]:
    return pool_seeds([r for r in results if _in_table1(r)], lambda r: (r.row, r.task), "Table 1 cell")


def _table_rows(cells) -> list[Row]:
    # every paper row (missing ones show dashes), then rows the paper lacks (custom variants), by id
    extra = sorted({row for row, _ in cells} - set(ROW_BY_ID), key=lambda e: (e not in DIAGNOSTIC_ROWS, e))
    return ROWS + [DIAGNOSTIC_ROWS.get(e) or Row(e, e, _tex_escape(e), "Other variants") for e in extra]


def _average(cells, row: str) -> tuple[float | None, int]:
    rates = [cells[(row, t)].rate for t, _ in TASKS if (row, t) in cells and cells[(row, t)].rate is not None]
    return (sum(rates) / len(rates) if rates else None), len(rates)


def _best(values) -> float | None:
    present = [v for v in values if v is not None]
    # bold only when there is something to compare and one value stands out (all tied: nothing is best)
    return max(present) if len({_round(v) for v in present}) > 1 else None


def _round(v: float) -> float:
    return round(v, 1)


def table1_data(cells) -> list[dict]:
    """One dict per table row: {row: Row, cells: {task: Cell|None}, average, average_tasks, best: set}."""
    rows = [{"row": row, "cells": {t: cells.get((row.id, t)) for t, _ in TASKS}} for row in _table_rows(cells)]
    for d in rows:
        d["average"], d["average_tasks"] = _average(cells, d["row"].id)
    methods = [d for d in rows if d["row"].id not in DIAGNOSTIC_ROWS]  # an upper bound is not a contender
    best = {t: _best([d["cells"][t].rate if d["cells"][t] else None for d in methods]) for t, _ in TASKS}
    best["average"] = _best([d["average"] for d in methods])
    for d in methods:  # bold every row tied at the column's best (as the paper does), compared at display precision
        rates = {t: (d["cells"][t].rate if d["cells"][t] else None) for t, _ in TASKS} | {"average": d["average"]}
        d["best"] = {c for c, v in rates.items() if v is not None and best[c] is not None
                     and _round(v) == _round(best[c])}
    for d in rows:
        d.setdefault("best", set())
    return rows


def format_cell(r: Cell | None) -> str:
    if r is None or r.rate is None:
        return DASH
    return f"{r.rate:.1f} ({r.successes}/{r.trials})"


def _average_text(d) -> str:
    if d["average"] is None:
        return DASH
    partial = "*" if d["average_tasks"] < len(TASKS) else ""  # averaged over the tasks present only
    return f"{d['average']:.1f}{partial}"


def _has_partial(data) -> bool:
    return any(d["average"] is not None and d["average_tasks"] < len(TASKS) for d in data)


def table1_markdown(data) -> str:
    lines = ["| Method | " + " | ".join(label for _, label in TASKS) + " | Average |",
             "|---|" + "---:|" * (len(TASKS) + 1)]
    group = None
    for d in data:
        row = d["row"]
        if row.group != group and row.group is not None:
            lines.append(f"| *{row.group}* |" + " |" * (len(TASKS) + 1))
        group = row.group
        texts = [format_cell(d["cells"][t]) for t, _ in TASKS] + [_average_text(d)]
        texts = [f"**{x}**" if c in d["best"] else x for x, c in zip(texts, [t for t, _ in TASKS] + ["average"])]
        label = f"**{row.label}**" if row.id == "fm_vla" else row.label
        lines.append(f"| {label} | " + " | ".join(texts) + " |")
    if _has_partial(data):
        lines += ["", "\\* averaged over the tasks present only."]
    return "\n".join(lines) + "\n"


def _tex_escape(text: str) -> str:
    return re.sub(r"([_&%#$])", r"\\\1", text)


def table1_latex(data) -> str:
    ncol = len(TASKS) + 2
    lines = ["% Table 1 (fmvla.eval.table); needs \\usepackage{booktabs}",
             "\\begin{table}[t]", "\\centering",
             "\\caption{\\textbf{Main results.} Success rates (\\%) of different methods on all tasks.}",
             "\\label{tab:main}", "\\begin{tabular}{l" + "c" * len(TASKS) + "|c}", "\\toprule",
             "\\textbf{Method} & " + " & ".join(f"\\textbf{{{label}}}" for _, label in TASKS)
             + " & \\textbf{Average} \\\\", "\\midrule"]
    group = None
    for d in data:
        row = d["row"]
        if row.group != group and row.group is not None:
            lines += ["\\midrule", f"\\multicolumn{{{ncol}}}{{l}}{{\\emph{{{_tex_escape(row.group)}}}}} \\\\"]
        group = row.group
        texts = [format_cell(d["cells"][t]) for t, _ in TASKS] + [_average_text(d)]
        texts = [x.replace(DASH, "--").replace("*", "$^*$") for x in texts]
        texts = [f"\\textbf{{{x}}}" if c in d["best"] else x for x, c in zip(texts, [t for t, _ in TASKS] + ["average"])]
        label = f"\\textbf{{{row.tex}}}" if row.id == "fm_vla" else row.tex
        lines.append(f"{label} & " + " & ".join(texts) + " \\\\")
    lines += ["\\bottomrule", "\\end{tabular}"]
    if _has_partial(data):
        lines.append("\\par\\smallskip{\\footnotesize $^*$ averaged over the tasks present only.}")
    lines.append("\\end{table}")
    return "\n".join(lines) + "\n"


def table1_csv(data) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    fields = ("success_rate", "successes", "trials", "seeds", "job")
    w.writerow(["row", "method"] + [f"{t}_{x}" for t, _ in TASKS for x in fields] + ["average", "average_tasks"])
    for d in data:
        cells = []
        for t, _ in TASKS:
            r = d["cells"][t]
            cells += [""] * len(fields) if r is None else [
                _csv_rate(r.rate), r.successes, r.trials, ";".join("" if s is None else str(s) for s in r.seeds),
                r.job_dirs]
        w.writerow([d["row"].id, d["row"].label, *cells, _csv_rate(d["average"]), d["average_tasks"]])
    return buf.getvalue()


def _csv_rate(v: float | None) -> str:
    return "" if v is None else f"{v:.4f}"


def _pairs_per_task_markdown(data, heading: str, texts_for, footer: list[str], every_row: bool = False) -> str:
    """A Markdown table of two columns per task (`heading` names them) for every row with a cell (every row:
    all of them): `texts_for(d, task)` gives the pair of a table row `d` (table1_data) on a task."""
    lines = ["| Method | " + " | ".join(f"{label}: {heading}" for _, label in TASKS) + " |",
             "|---|" + "---:|---:|" * len(TASKS)]
    for d in data:
        if every_row or any(d["cells"].values()):
            lines.append(f"| {d['row'].label} | " + " | ".join(x for t, _ in TASKS for x in texts_for(d, t)) + " |")
    return "\n".join(lines + ["", *footer]) + "\n"


def table1_vs_paper_markdown(data) -> str:
    """Each cell beside the paper's (table1_vs_paper.md): rate (k/n) [95% interval] | the paper's rate (k/18)."""
    def texts(d, t):
        r = d["cells"][t]
        ours = DASH
        if r is not None and r.trials > 0:
            low, high = wilson_interval(r.successes, r.trials)
            ours = f"{format_cell(r)} [{100 * low:.1f}, {100 * high:.1f}]"
        paper = PAPER_SUCCESSES.get(d["row"].id, {}).get(t)
        return ours, DASH if paper is None else f"{100 * paper / PAPER_TRIALS:.1f} ({paper}/{PAPER_TRIALS})"

    return _pairs_per_task_markdown(data, "here [95% CI] | paper", texts, [
        f"paper: the paper's Table 1 ({PAPER_TRIALS} real-robot trials a cell); here: the cells read "
        "(seeds pooled), with Wilson intervals."], every_row=True)


def table1_budget_markdown(data) -> str:
    """Each Table-1 cell's training budget: steps and minutes (table1_budget.md), where the job recorded them."""
    def per_seed(values) -> str:
        return DASH if all(v is None for v in values) else " / ".join(DASH if v is None else v for v in values)

    def texts(d, t):
        r = d["cells"][t]
        if r is None:
            return DASH, DASH
        return (per_seed([None if j.steps is None else str(j.steps) for j in r.jobs]),
                per_seed([None if j.train_seconds is None else f"{j.train_seconds / 60:.1f}" for j in r.jobs]))

    return _pairs_per_task_markdown(data, "steps | min", texts, [
        "steps: the training's global_step; min: its fitting time (Lightning's Timer, resumed legs included), "
        "not counting the evaluation; one value per seed of a pooled cell, in seed order."])


def table1_significance_markdown(data) -> str:
    """Each Table-1 cell with its 95% Wilson interval and, for rows other than pi0.5, Fisher's exact
    one-sided p that the row beats pi0.5 on that task (table1_significance.md)."""
    base = next((d for d in data if d["row"].id == BASELINE_ROW), None)

    def texts(d, t):
        r = d["cells"][t]
        if r is None or r.trials <= 0:
            return DASH, DASH
        low, high = wilson_interval(r.successes, r.trials)
        b = base["cells"][t] if base is not None and d is not base else None
        p = None if b is None or b.trials <= 0 else fisher_one_sided(r.successes, r.trials, b.successes, b.trials)
        return f"{r.rate:.1f} [{100 * low:.1f}, {100 * high:.1f}]", DASH if p is None else f"{p:.3g}"

    return _pairs_per_task_markdown(data, "rate [95% CI] | p vs π0.5", texts, [
        "p: Fisher's exact test, one-sided (the row's successes at least as high as observed if its rate "
        "were pi0.5's); with 18 trials a 2/18 -> 7/18 gap gives p ~ 0.06."])


# ---------------------------------------------------------------------------------------------- token ablation


def token_ablation(sweep_dirs, out: str | Path | None = None, *, results=None, row: str = ABLATION_ROW,
                   task: str = ABLATION_TASK, ks=ABLATION_KS) -> list[dict]:
    """Success rate vs K (the paper: fm_vla on wipe, K in {4, 8, 16, 32}) -> token_ablation.{png,md,csv}.

    Returns one dict per K ({k, trials, successes, success_rate, job}; missing Ks have None); writes nothing
    and returns [] when no job of `row` on `task` carries a K."""
    results = scan(sweep_dirs) if results is None else results
    tagged = [r for r in results if r.row == row and r.task == task and r.k is not None]
    if not tagged:
        return []
    chosen = pool_seeds(tagged, lambda r: r.k, f"token ablation ({row}, {task}) K =")
    points = [_ablation_point(k, chosen.get(k)) for k in sorted(set(ks) | set(chosen))]
    out = Path(out if out is not None else _as_dirs(sweep_dirs)[0])
    out.mkdir(parents=True, exist_ok=True)
    _write(out / "token_ablation.md", _ablation_markdown(points, row, task))
    _write(out / "token_ablation.csv", _ablation_csv(points))
    _plot_ablation(points, out / "token_ablation.png", row, task)
    return points


def _ablation_point(k: int, r: Cell | None) -> dict:
    if r is None:
        return {"k": k, "trials": None, "successes": None, "success_rate": None, "job": None}
    return {"k": k, "trials": r.trials, "successes": r.successes, "success_rate": r.rate, "job": r.job_dirs}


def _ablation_markdown(points, row: str, task: str) -> str:
    lines = [f"Token count ablation: {ROW_BY_ID.get(row, Row(row, row, row)).label} on {task}", "",
             "| K (memory tokens) | Success rate (%) | Successes |", "|---:|---:|---:|"]
    for p in points:
        if p["success_rate"] is None:
            lines.append(f"| {p['k']} | {DASH} | {DASH} |")
        else:
            lines.append(f"| {p['k']} | {p['success_rate']:.1f} | {p['successes']}/{p['trials']} |")
    return "\n".join(lines) + "\n"


def _ablation_csv(points) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["k", "success_rate", "successes", "trials", "job"])
    for p in points:
        w.writerow([p["k"], _csv_rate(p["success_rate"]), p["successes"] if p["successes"] is not None else "",
                    p["trials"] if p["trials"] is not None else "", p["job"] or ""])
    return buf.getvalue()


def _plot_ablation(points, path: Path, row: str, task: str) -> None:
    # Figure + Agg canvas, not pyplot: no global backend state (works headless, beside other plotting code)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.2, 3.0), dpi=150)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    xs = list(range(len(points)))
    have = [(x, p) for x, p in zip(xs, points) if p["success_rate"] is not None]
    ax.plot([x for x, _ in have], [p["success_rate"] for _, p in have], "o-", color="tab:blue")
    for x, p in have:
        ax.annotate(f"{p['successes']}/{p['trials']}", (x, p["success_rate"]), textcoords="offset points",
                    xytext=(0, 6), ha="center", fontsize=8)
    ax.set_xticks(xs, [str(p["k"]) for p in points])  # equally spaced: the Ks double
    ax.set_xlabel("K (force memory tokens)")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.set_title(f"{ROW_BY_ID.get(row, Row(row, row, row)).label}, {task}", fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)


# ---------------------------------------------------------------------------------------------- Table 3 (latency)

_LATENCY_KEYS = ("variant", "preset", "device", "mean_ms", "std_ms")


def load_latency(json_path: str | Path) -> list[dict]:
    entries = json.loads(Path(json_path).read_text())
    if not isinstance(entries, list):
        raise ValueError(f"{json_path}: expected a JSON list of {{{', '.join(_LATENCY_KEYS)}}} objects")
    for i, e in enumerate(entries):
        missing = [k for k in _LATENCY_KEYS if not isinstance(e, dict) or k not in e]
        if missing:
            raise ValueError(f"{json_path}: entry {i} lacks {missing}")
    return entries


def _variant_k(entry: dict) -> int | None:
    for key in ("num_frames", "k", "K"):
        if entry.get(key) is not None:
            return int(entry[key])
    m = re.search(r"k[=_-]?(\d+)$", str(entry["variant"]), re.IGNORECASE)
    return int(m.group(1)) if m else None


def _latency_label(entry: dict) -> tuple[tuple, str, str]:
    """(sort key, Markdown label, LaTeX label): base first, then pi-MEM by K, other variants, FM-VLA, its
    full re-encode variant (the ids of experiments/bench_policy.py --json)."""
    v = str(entry["variant"]).lower()
    k = _variant_k(entry)
    if v in ("pi05", "base", "pi0.5"):
        return (0, 0, v), "π0.5 (base)", r"$\pi_{0.5}$ (base)"
    if v.startswith("pi_mem"):
        suffix, tex_suffix = (f" (K={k})", f" ($K{{=}}{k}$)") if k is not None else ("", "")
        return (1, k or 0, v), f"π-MEM{suffix}", rf"$\pi$-MEM{tex_suffix}"
    if v in ("fm_vla", "ours"):
        return (3, 0, v), "**FM-VLA (ours)**", r"\textbf{FM-VLA (ours)}"
    if v == "fm_vla_full_reencode":  # experiments/bench_policy.py: re-encoding the whole history every call
        return (4, 0, v), "FM-VLA (full re-encode)", "FM-VLA (full re-encode)"
    if v in ROW_BY_ID:
        return (2, 0, v), ROW_BY_ID[v].label, ROW_BY_ID[v].tex
    label = str(entry.get("label") or entry["variant"])
    return (2, 0, v), label, _tex_escape(label)


def _latency_groups(entries) -> dict[tuple[str, str], list[dict]]:
    groups: dict = {}
    for e in entries:
        groups.setdefault((str(e["preset"]), str(e["device"])), []).append(e)
    return {g: sorted(es, key=lambda e: _latency_label(e)[0]) for g, es in groups.items()}


def _deltas(entries) -> list[float | None]:
    base = [e for e in entries if _latency_label(e)[0][0] == 0]
    if not base:
        return [None] * len(entries)
    b = float(base[0]["mean_ms"])
    return [None if _latency_label(e)[0][0] == 0 else float(e["mean_ms"]) - b for e in entries]


def latency_markdown(entries) -> str:
    blocks = []
    for (preset, device), es in _latency_groups(entries).items():
        lines = [f"preset `{preset}`, device {device}", "",
                 "| Method | Latency (ms) | Δ vs. base (ms) |", "|---|---:|---:|"]
        for e, delta in zip(es, _deltas(es)):
            d = "—" if delta is None else f"{delta:+.1f}"
            lines.append(f"| {_latency_label(e)[1]} | {float(e['mean_ms']):.1f} ± {float(e['std_ms']):.1f} | {d} |")
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks) + "\n"


def latency_latex(entries) -> str:
    blocks = []
    for (preset, device), es in _latency_groups(entries).items():
        lines = [f"% Table 3 (fmvla.eval.table): preset {preset}, device {device}; needs booktabs",
                 "\\begin{tabular}{lcc}", "\\toprule",
                 "\\textbf{Method} & \\textbf{Latency (ms)} & \\textbf{$\\Delta$ vs.\\ base (ms)} \\\\", "\\midrule"]
        for e, delta in zip(es, _deltas(es)):
            d = "---" if delta is None else f"{delta:+.1f}"
            lines.append(f"{_latency_label(e)[2]} & {float(e['mean_ms']):.1f} $\\pm$ {float(e['std_ms']):.1f} & {d} \\\\")
        lines += ["\\bottomrule", "\\end{tabular}"]
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks) + "\n"


def latency_table(json_path: str | Path, out: str | Path | None = None) -> tuple[str, str]:
    """A latency benchmark JSON (list of {variant, preset, device, mean_ms, std_ms}) as the paper's Table 3:
    (Markdown, LaTeX), one table per (preset, device); Δ is against the pi05 entry of the same group.
    With `out`, also writes latency.md and latency.tex there."""
    entries = load_latency(json_path)
    md, tex = latency_markdown(entries), latency_latex(entries)
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        _write(out / "latency.md", md)
        _write(out / "latency.tex", tex)
    return md, tex


# ---------------------------------------------------------------------------------------------- writing


def _write(path: Path, text: str) -> None:
    write_text_atomic(path, text)  # a reader never sees half a file


def write_tables(sweep_dirs, out: str | Path | None = None) -> dict:
    """Table 1 (+ the token ablation when K-tagged jobs exist) from `sweep_dirs` (one folder or several) into
    `out` (default: the folder, when there is one).

    Returns {"jobs": n, "markdown": str | None, "files": [paths]}; writes nothing when no job was evaluated."""
    dirs = _as_dirs(sweep_dirs)
    if out is None and (len(dirs) != 1 or dirs[0].is_file()):
        raise ValueError(f"tables from {len(dirs)} folders or from metrics files need an output folder (--out / out=...)")
    results = scan(dirs)
    if not results:
        return {"jobs": 0, "markdown": None, "files": []}
    out = Path(out if out is not None else dirs[0])
    out.mkdir(parents=True, exist_ok=True)
    data = table1_data(table1_cells(results))
    md = table1_markdown(data)
    files = []
    for name, text in (("table1.md", md), ("table1.csv", table1_csv(data)), ("table1.tex", table1_latex(data)),
                       ("table1_significance.md", table1_significance_markdown(data)),
                       ("table1_budget.md", table1_budget_markdown(data)),
                       ("table1_vs_paper.md", table1_vs_paper_markdown(data))):
        _write(out / name, text)
        files.append(out / name)
    if token_ablation(dirs, out, results=results):
        files += [out / f"token_ablation.{ext}" for ext in ("png", "md", "csv")]
    return {"jobs": len(results), "markdown": md, "files": files}


class WriteTablesOnMultirunEnd(Callback):
    """Hydra callback: at the end of a multirun, write the tables into its sweep dir. Never fails the sweep."""

    def on_multirun_end(self, config, **kwargs) -> None:
        try:
            sweep_dir = Path(str(config.hydra.sweep.dir))
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                report = write_tables(sweep_dir)
            for w in caught:
                print(f"[fmvla.eval.table] warning: {w.message}")
        except Exception as e:  # a table is never worth a failed sweep
            print(f"[fmvla.eval.table] could not write the tables: {type(e).__name__}: {e}")
            return
        if not report["jobs"]:
            print(f"[fmvla.eval.table] no tables: no job under {sweep_dir} has eval/metrics.json (yet); "
                  f"after evaluating, run: python -m fmvla.eval.table {sweep_dir}")
            return
        print(f"[fmvla.eval.table] {report['jobs']} evaluated jobs -> {', '.join(str(f) for f in report['files'])}")
        print(report["markdown"])
        if (config.get("logger") or {}).get("wandb"):  # the rows log to wandb: the sweep's table goes beside them
            try:
                from fmvla.eval.wandb_log import log_table1_to_wandb
                from fmvla.resolvers import sweep_wandb_group

                run = log_table1_to_wandb(sweep_dir / "table1.csv", sweep_dir,
                                          sweep_wandb_group(config.hydra.sweep.dir))
                print(f"[fmvla.eval.table] Table 1 as a wandb table (offline): {run}")
            except Exception as e:
                print(f"[fmvla.eval.table] could not log Table 1 to wandb: {type(e).__name__}: {e}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m fmvla.eval.table", description=__doc__.split("\n\n")[0])
    p.add_argument("sweep_dirs", type=Path, nargs="+", metavar="SWEEP_DIR",
                   help="folders scanned recursively for <job>/eval/metrics.json (a job folder itself works too), "
                        "or one evaluation's metrics.json (e.g. eval.py's out_dir/metrics.json)")
    p.add_argument("--out", type=Path, default=None, help="where the tables go (default: SWEEP_DIR, when one)")
    p.add_argument("--latency", type=Path, default=None, help="a latency benchmark JSON to format as Table 3")
    args = p.parse_args(argv)
    for d in args.sweep_dirs:
        if not (d.is_dir() or (d.is_file() and d.suffix == ".json")):
            p.error(f"{d} is neither a folder nor a metrics .json file")
    try:
        report = write_tables(args.sweep_dirs, args.out)
    except ValueError as e:  # several folders and no --out
        p.error(str(e))
    if args.latency is not None:
        md, _ = latency_table(args.latency, args.out or args.sweep_dirs[0])
        print(md)
    if not report["jobs"]:
        print(f"no job under {', '.join(map(str, args.sweep_dirs))} has eval/metrics.json", file=sys.stderr)
        return 0 if args.latency is not None else 1
    print(report["markdown"])
    print("wrote: " + ", ".join(str(f) for f in report["files"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
