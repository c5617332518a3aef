"""fmvla.eval.outcomes: per-trial outcomes, arms pooled over folders on shared seeds, the table and its errors.
(Reading a real eval.py folder is tested in test_evaluation.py's end-to-end test.)"""

from __future__ import annotations

import json

import pytest

from fmvla.eval.outcomes import compare, format_table, join_evaluations, load_evaluation, main, trial_outcomes
from fmvla.eval.stats import fisher_one_sided


def _write(folder, records, task="wipe"):
    folder.mkdir(parents=True)
    (folder / "trials.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    (folder / "metrics.json").write_text(json.dumps({"task": task}))
    return folder


def _trial(seed, target, rounds, success=False, detail=None):
    return {"index": seed - 1_000_000, "seed": seed, "target": target, "success": success,
            "reason": None if success else "timeout", "detail": detail,
            "events": {"round": rounds, "stroke": 2 * rounds}}


def test_trial_outcomes_name_what_the_trial_reached():
    assert trial_outcomes(_trial(1_000_000, 2, 2), "wipe") == {
        "success": False, "round >= 1": True, "stroke >= 1": True, "count = N": True}
    over = trial_outcomes(_trial(1_000_001, 1, 3), "wipe")
    assert over["count = N"] is False  # past the target is not the count reached
    never = trial_outcomes(_trial(1_000_002, 1, 0, detail="sponge never grasped"), "wipe")
    assert never["sponge never grasped"] and not never["round >= 1"]
    cups = trial_outcomes({"seed": 1, "target": 1, "success": False, "detail": "no cup lifted",
                           "events": {"lift": 0, "return": 0}}, "cups")
    assert cups == {"success": False, "lift >= 1": False, "return >= 1": False, "no cup lifted": True}


def test_arms_pool_their_folders_on_the_seeds_every_folder_has(tmp_path):
    a = _write(tmp_path / "a", [_trial(1_000_000, 1, 1), _trial(1_000_001, 2, 0, detail="sponge never grasped"),
                                _trial(1_000_002, 3, 3, success=True)])
    b = _write(tmp_path / "b", [_trial(1_000_000, 1, 0, detail="sponge never grasped"),
                                _trial(1_000_001, 2, 2)])  # stopped after two trials
    c = _write(tmp_path / "c", [_trial(s, t, 0, detail="sponge never grasped")
                                for s, t in ((1_000_000, 1), (1_000_001, 2), (1_000_002, 3))])
    arms, seeds = compare({"ab": [load_evaluation(a), load_evaluation(b)], "c": [load_evaluation(c)]})
    assert seeds == [1_000_000, 1_000_001]  # seed 1000002 is missing from b
    ab, cc = arms
    assert (ab.trials, ab.counts["round >= 1"], ab.counts["sponge never grasped"], ab.counts["count = N"]) == (4, 2, 2, 2)
    assert (cc.trials, cc.counts["sponge never grasped"], cc.counts["round >= 1"]) == (2, 2, 0)
    assert "count = N" in cc.counts and "success" in cc.counts  # a column even where no trial has it

    table = format_table(arms).splitlines()
    assert table[0].startswith("| arm | trials | success |") and table[0].rstrip(" |").endswith("count = N")
    p = fisher_one_sided(2, 2, 2, 4)  # c never grasped more often than ab
    assert f"2 (> p={p:.2g})" in table[3] and f"0 (< p={fisher_one_sided(2, 4, 0, 2):.2g})" in table[3]

    all_arms, _ = compare({"ab": [load_evaluation(a), load_evaluation(b)]}, common_seeds=False)
    assert all_arms[0].trials == 5 and all_arms[0].counts["success"] == 1


def test_bad_folders_are_named(tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match="trials.jsonl"):
        load_evaluation(tmp_path / "nothing")
    bad = _write(tmp_path / "bad", [_trial(1_000_000, 1, 1)])
    with open(bad / "trials.jsonl", "a") as f:
        f.write('{"seed": 1000001, "target"\n')  # a line cut off by a kill
    with pytest.raises(ValueError, match=r"bad/trials.jsonl:2: not a trial record"):
        load_evaluation(bad)
    no_metrics = tmp_path / "stopped"
    no_metrics.mkdir()
    (no_metrics / "trials.jsonl").write_text(json.dumps(_trial(1_000_000, 1, 1)) + "\n")
    with pytest.raises(FileNotFoundError, match="pass --task"):
        load_evaluation(no_metrics)
    assert load_evaluation(no_metrics, task="wipe").trials[1_000_000]["target"] == 1
    cups = _write(tmp_path / "cups", [_trial(1_000_005, 1, 1)], task="cups")
    with pytest.raises(ValueError, match="different tasks"):
        compare({"w": [load_evaluation(no_metrics, "wipe")], "c": [load_evaluation(cups)]})
    other = _write(tmp_path / "other", [_trial(1_000_009, 1, 1)])
    assert main([f"w={no_metrics}", f"o={other}", "--task", "wipe"]) == 2
    assert "share no seed" in capsys.readouterr().err
    assert main(["no-equals-sign"]) == 2 and "label=FOLDER" in capsys.readouterr().err


def test_folders_of_one_checkpoint_join_into_one_evaluation(tmp_path, capsys):
    first = _write(tmp_path / "eval18", [_trial(1_000_000, 1, 1), _trial(1_000_001, 2, 2)])
    rest = _write(tmp_path / "eval18b", [_trial(1_000_002, 3, 0, detail="sponge never grasped")])
    other = _write(tmp_path / "other", [_trial(s, t, 1) for s, t in ((1_000_000, 1), (1_000_001, 2), (1_000_002, 3))])
    joined = join_evaluations([load_evaluation(first), load_evaluation(rest)])
    assert sorted(joined.trials) == [1_000_000, 1_000_001, 1_000_002]
    assert main([f"joined={first}+{rest}", f"other={other}"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("3 shared seeds") and "| joined | 3 |" in out and "| other | 3 |" in out
    with pytest.raises(ValueError, match="also in an earlier folder"):
        join_evaluations([load_evaluation(first), load_evaluation(first)])
