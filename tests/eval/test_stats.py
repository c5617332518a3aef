"""Success-rate statistics the tables print: checked against values worked out by hand."""

from __future__ import annotations

import math

import pytest

from fmvla.eval import table
from fmvla.eval.stats import fisher_one_sided, wilson_interval


def test_wilson_interval_at_the_edges_and_in_the_middle():
    low, high = wilson_interval(0, 18)  # upper bound z^2 / (n + z^2)
    assert low == 0.0 and high == pytest.approx(1.959964**2 / (18 + 1.959964**2), abs=1e-12)
    low, high = wilson_interval(18, 18)
    assert high == 1.0 and low == pytest.approx(18 / (18 + 1.959964**2), abs=1e-12)
    low, high = wilson_interval(9, 18)
    assert low == pytest.approx(1 - high, abs=1e-12) and 0.28 < low < 0.30  # symmetric about 0.5
    with pytest.raises(ValueError, match="3/2"):
        wilson_interval(3, 2)


def test_fisher_one_sided_matches_the_hypergeometric_tail():
    # 3/3 vs 0/3: the only table at least this extreme, 1 of C(6, 3)
    assert fisher_one_sided(3, 3, 0, 3) == pytest.approx(1 / 20)
    # 7/18 vs 2/18: P(X >= 7), X ~ Hypergeometric(36 trials, 9 successes, 18 drawn)
    tail = sum(math.comb(18, x) * math.comb(18, 9 - x) for x in range(7, 10)) / math.comb(36, 9)
    assert fisher_one_sided(7, 18, 2, 18) == pytest.approx(tail) and 0.05 < tail < 0.07
    assert fisher_one_sided(2, 18, 7, 18) > 0.9  # the other direction is not significant
    assert fisher_one_sided(0, 18, 0, 18) == 1.0
    with pytest.raises(ValueError, match="cell b"):
        fisher_one_sided(1, 18, 2, 0)


def test_significance_table_tests_every_row_against_pi05(tmp_path):
    import json

    for name, row, successes in (("a", "pi05", 2), ("b", "fm_vla", 7), ("c", "ta_vla", 0)):
        (tmp_path / name / "eval").mkdir(parents=True)
        (tmp_path / name / "eval" / "metrics.json").write_text(json.dumps(
            {"task": "buttons", "row": row, "trials": 18, "successes": successes}))
    table.write_tables(tmp_path)
    lines = (tmp_path / "table1_significance.md").read_text().splitlines()
    fm = next(line for line in lines if line.startswith("| FM-VLA (VAE, ours)"))
    cells = [c.strip() for c in fm.strip("|").split("|")]
    low, high = wilson_interval(7, 18)
    assert cells[3] == f"38.9 [{100 * low:.1f}, {100 * high:.1f}]"
    assert cells[4] == f"{fisher_one_sided(7, 18, 2, 18):.3g}"
    base = next(line for line in lines if line.startswith("| π0.5"))
    assert [c.strip() for c in base.strip("|").split("|")][3:5] == ["11.1 [3.1, 32.8]", "–"]
    assert not any(line.startswith("| π-MEM") for line in lines)  # rows without results are left out
