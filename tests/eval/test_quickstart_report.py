"""Which FM-VLA trial the quickstart's figure shows: a success first, then the trial with the most clicks."""

from __future__ import annotations

import json

from fmvla.eval.quickstart_report import trial_plot


def _write(eval_dir, records):
    (eval_dir / "plots").mkdir(parents=True, exist_ok=True)
    for r in records:
        if r.get("wrench_plot"):
            (eval_dir / r["wrench_plot"]).write_bytes(b"\x89PNG\r\n\x1a\n")
    (eval_dir / "trials.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))


def _trial(index, success, clicks, plotted=True):
    return {"index": index, "success": success, "events": {"click": clicks},
            "wrench_plot": f"plots/trial{index:03d}.png" if plotted else None}


def test_the_figure_shows_a_success_then_the_trial_with_most_clicks(tmp_path):
    _write(tmp_path, [_trial(0, False, 0), _trial(1, False, 2), _trial(2, False, 1), _trial(3, True, 3, plotted=False)])
    assert trial_plot(tmp_path) == tmp_path / "plots" / "trial001.png"  # the success has no plot
    _write(tmp_path, [_trial(0, False, 0), _trial(1, False, 2), _trial(2, True, 1)])
    assert trial_plot(tmp_path) == tmp_path / "plots" / "trial002.png"
    (tmp_path / "plots" / "trial002.png").unlink()  # a plot named but not on disk is not shown
    assert trial_plot(tmp_path) == tmp_path / "plots" / "trial001.png"
    (tmp_path / "trials.jsonl").unlink()
    assert trial_plot(tmp_path) is None
