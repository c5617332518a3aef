"""What the quickstart shows at its end: two rows (pi0.5, FM-VLA) on buttons, success per N with 95%
Wilson intervals and Fisher's one-sided p, as markdown, a PNG (bars per N beside one FM-VLA trial's wrench
trace with its clicks) and a JSON summary (wall time per stage, each row's successes and trials, p).

Reads the rows' `<run>/eval/metrics.json` and `trials.jsonl` (fmvla.eval.runner) and FM-VLA's trial plots."""

from __future__ import annotations

import json
from pathlib import Path

from fmvla.eval.stats import fisher_one_sided, wilson_interval
from fmvla.utils import atomic_path, write_json_atomic, write_text_atomic

BASELINE, METHOD = "pi05", "fm_vla"


def load_row(run_dir: Path) -> dict:
    path = Path(run_dir) / "eval" / "metrics.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no evaluation of this row (its Stage-2 run did not finish)")
    return json.loads(path.read_text())


def trial_plot(eval_dir: Path) -> Path | None:
    """The wrench plot to show of an evaluation's plotted trials (the first `videos` ones): a success
    before a failure, then the trial with the most memory events (clicks), then the first."""
    records = []
    trials = eval_dir / "trials.jsonl"
    if trials.is_file():
        for line in trials.read_text().splitlines():
            r = json.loads(line) if line.strip() else {}
            if r.get("wrench_plot") and (eval_dir / r["wrench_plot"]).is_file():
                records.append(r)
    if not records:
        return None
    best = min(records, key=lambda r: (not r.get("success"), -sum((r.get("events") or {}).values()), r["index"]))
    return eval_dir / best["wrench_plot"]


def _cell(successes: int, trials: int) -> str:
    if trials <= 0:
        return "–"
    low, high = wilson_interval(successes, trials)
    return f"{100 * successes / trials:.1f}% ({successes}/{trials}) [{100 * low:.0f}, {100 * high:.0f}]"


def summary(rows: dict[str, dict]) -> dict:
    """{row: {successes, trials, by_n}} and Fisher's one-sided p of FM-VLA above pi0.5."""
    out = {"rows": {}}
    for row, m in rows.items():
        out["rows"][row] = {"successes": int(m["successes"]), "trials": int(m["trials"]),
                            "by_n": {n: {"successes": int(e["successes"]), "trials": int(e["trials"])}
                                     for n, e in m["by_target"].items()}}
    a, b = out["rows"].get(METHOD), out["rows"].get(BASELINE)
    out["fisher_p"] = (fisher_one_sided(a["successes"], a["trials"], b["successes"], b["trials"])
                       if a and b and a["trials"] and b["trials"] else None)
    return out


def markdown(s: dict, labels: dict[str, str]) -> str:
    ns = sorted({n for r in s["rows"].values() for n in r["by_n"]}, key=int)
    lines = ["| row | " + " | ".join(f"N = {n}" for n in ns) + " | all: rate (k/n) [95% CI] |",
             "|---|" + "---:|" * (len(ns) + 1)]
    for row, r in s["rows"].items():
        per_n = [f"{r['by_n'][n]['successes']}/{r['by_n'][n]['trials']}" if n in r["by_n"] else "–" for n in ns]
        lines.append(f"| {labels.get(row, row)} | " + " | ".join(per_n) + f" | {_cell(r['successes'], r['trials'])} |")
    p = s["fisher_p"]
    lines += ["", f"FM-VLA above pi0.5, Fisher's exact test (one-sided): p = {p:.3g}" if p is not None
              else "FM-VLA vs pi0.5: no p (a row has no trials)"]
    return "\n".join(lines) + "\n"


def figure(s: dict, labels: dict[str, str], wrench_png: Path | None, path: Path) -> Path:
    """Success per N (bars with Wilson intervals) for both rows, beside one FM-VLA trial's wrench plot."""
    import matplotlib.image as mpimg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(13, 4.2), layout="constrained")
    left, right = fig.subplots(1, 2, width_ratios=[1, 1.6])
    ns = sorted({n for r in s["rows"].values() for n in r["by_n"]}, key=int)
    width = 0.8 / max(len(s["rows"]), 1)
    for i, (row, r) in enumerate(s["rows"].items()):
        rates, errs = [], [[], []]
        for n in ns:
            e = r["by_n"].get(n, {"successes": 0, "trials": 0})
            rate = e["successes"] / e["trials"] if e["trials"] else 0.0
            low, high = wilson_interval(e["successes"], e["trials"]) if e["trials"] else (0.0, 0.0)
            rates.append(100 * rate)
            errs[0].append(100 * (rate - low))
            errs[1].append(100 * (high - rate))
        xs = [j + (i - (len(s["rows"]) - 1) / 2) * width for j in range(len(ns))]
        left.bar(xs, rates, width, yerr=errs, capsize=4, label=f"{labels.get(row, row)} ({r['successes']}/{r['trials']})")
    left.set_xticks(range(len(ns)), [f"N = {n}" for n in ns])
    left.set_ylim(0, 105)
    left.set_ylabel("success rate (%), 95% Wilson interval")
    p = s["fisher_p"]
    left.set_title("buttons: press the button N times" + (f"  (FM-VLA > pi0.5: p = {p:.2g})" if p is not None else ""),
                   fontsize=10)
    left.legend(fontsize=8, loc="upper right")
    left.grid(axis="y", alpha=0.3)
    right.axis("off")
    if wrench_png is not None and Path(wrench_png).is_file():
        right.imshow(mpimg.imread(str(wrench_png)))
        right.set_title(f"one FM-VLA trial: right-wrist force, clicks marked ({Path(wrench_png).stem})", fontsize=9)
    else:
        right.text(0.5, 0.5, "no FM-VLA trial plot (evaluation.videos=0)", ha="center", va="center")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    return path


def write_report(run_dirs: dict[str, Path], labels: dict[str, str], out: Path, stages: dict, **extra) -> dict:
    """quickstart.md, quickstart.png and quickstart.json (+ `extra` entries) into `out`; returns the summary."""
    s = summary({row: load_row(d) for row, d in run_dirs.items()})
    s.update(extra)
    plot = trial_plot(Path(run_dirs[METHOD]) / "eval") if METHOD in run_dirs else None
    s["stages"] = stages
    s["wall_s"] = round(sum(v["wall_s"] for v in stages.values()), 1)
    s["files"] = {"table": str(out / "quickstart.md"), "figure": str(out / "quickstart.png")}
    write_text_atomic(out / "quickstart.md", markdown(s, labels))
    figure(s, labels, plot, out / "quickstart.png")
    write_json_atomic(out / "quickstart.json", s, indent=2)
    return s
