"""The quickstart (`make run`) runs every one of its stages at tiny scale: data -> VAE -> two policies ->
evaluation -> report; a re-run continues from the finished stages; a failing stage names itself and its log."""

from __future__ import annotations

import json

import pytest

from fmvla.quickstart import main


def test_quickstart_runs_every_step_at_tiny_scale_then_resumes_from_what_is_done(tmp_path, capsys):
    out = tmp_path / "qs"
    record = tmp_path / "not" / "yet" / "quickstart.json"  # as on a fresh clone: no experiments/tables
    assert main(["--tiny", "--out", str(out), "--record", str(record)]) == 0
    assert json.loads(record.read_text()) == json.loads((out / "quickstart.json").read_text())
    assert (out / "data" / "buttons.hdf5").is_file() and (out / "checkpoints" / "force_vae.ckpt").is_file()
    for row in ("pi05", "fm_vla"):
        metrics = json.loads((out / "table" / row / "eval" / "metrics.json").read_text())
        assert metrics["row"] == row and metrics["trials"] == 3 and set(metrics["by_target"]) == {"1", "2", "3"}
    table = (out / "table" / "table1.md").read_text()
    rows = {line.split("|")[1].strip(): line for line in table.splitlines() if line.startswith("|")}
    fm = next(v for k, v in rows.items() if "FM-VLA (VAE, ours)" in k)
    pi = next(v for k, v in rows.items() if "0.5 (no history)" in k)
    assert "/3)" in fm and "/3)" in pi  # evaluated cells, e.g. "33.3 (1/3)", not "–"
    overrides = (out / "table" / "fm_vla" / ".hydra" / "overrides.yaml").read_text()
    assert "data.memory_cache_draws=2" in overrides and "backbone.tokenizer=words" in overrides  # the tiny budget's

    # the report: the two rows with intervals and p, a figure, a summary with the time per stage
    summary = json.loads((out / "quickstart.json").read_text())
    assert set(summary["rows"]) == {"pi05", "fm_vla"} and summary["rows"]["fm_vla"]["trials"] == 3
    assert set(summary["stages"]) == {"demonstrations", "training", "tables"}
    assert all(v["wall_s"] > 0 and not v["skipped"] for v in summary["stages"].values())
    training = summary["stages"]["training"]["jobs"]
    assert set(training) == {"force_vae", "pi05", "fm_vla"} and all(v["wall_s"] > 0 for v in training.values())
    assert 0 <= summary["fisher_p"] <= 1 and summary["budget"]["name"] == "tiny"
    md = (out / "quickstart.md").read_text()
    assert "FM-VLA (force memory)" in md and "pi0.5 (no memory)" in md and "p = " in md and "[" in md
    assert (out / "quickstart.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    screen = capsys.readouterr().out
    assert str(out / "quickstart.png") in screen and "wandb sync" in screen and "~" in screen  # progress lines

    # the folder holds the tiny budget's stages: another budget is refused instead of reusing them
    assert main(["--quick", "--out", str(out)]) == 2
    assert "holds a quickstart run of budget 'tiny', not 'quick'" in capsys.readouterr().err

    # interrupted after FM-VLA trained but before its evaluation finished: only that is redone
    (out / "table" / "fm_vla" / "eval" / "metrics.json").unlink()
    pi05_log = (out / "logs" / "2_pi05.log").stat().st_size
    assert main(["--tiny", "--out", str(out)]) == 0
    again = json.loads((out / "quickstart.json").read_text())["stages"]
    assert again["demonstrations"]["skipped"] and not again["training"]["skipped"]
    jobs = again["training"]["jobs"]
    assert jobs["force_vae"]["skipped"] and jobs["pi05"]["skipped"] and not jobs["fm_vla"]["skipped"]
    log = (out / "logs" / "2_fm_vla.log").read_text()
    assert "ckpt_path" in (out / "table" / "fm_vla" / ".hydra" / "overrides.yaml").read_text()  # resumed, not restarted
    assert "Traceback" not in log
    assert (out / "logs" / "2_pi05.log").stat().st_size == pi05_log  # pi0.5's finished row was not run again


def test_a_failing_stage_stops_the_quickstart_naming_the_stage_and_its_log(tmp_path, capsys):
    out = tmp_path / "qs"
    (out / "data").mkdir(parents=True)
    (out / "data" / "buttons.hdf5").write_bytes(b"not an HDF5 file")  # the demonstrations stage counts as done
    assert main(["--tiny", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "stage 2/3 'Stage 1 (the Force-VAE" in err and "job force_vae (exit" in err
    assert str(out / "logs" / "2_force_vae.log") in err
    assert "buttons.hdf5" in err  # the log's last lines carry the cause
    assert not (out / "table" / "fm_vla").exists() and not (out / "table" / "pi05").exists()  # they come after it
    assert not (out / "table" / "table1.md").exists()  # nor any later stage


def test_a_resized_budget_scales_its_expected_times_and_bad_sizes_are_refused(tmp_path, capsys):
    from fmvla.quickstart import FULL

    bigger = FULL.resized(policy_steps=2 * FULL.policy_steps, demos=None)
    assert bigger.name == "full-custom" and bigger.policy_steps == 2 * FULL.policy_steps
    assert bigger.demos == FULL.demos and bigger.expected("demonstrations") == FULL.expected("demonstrations")
    assert bigger.expected("fm_vla") == 2 * FULL.expected("fm_vla") and bigger.expected("pi05") == 2 * FULL.expected("pi05")
    assert FULL.resized(policy_steps=FULL.policy_steps) is FULL  # the same sizes are the same budget

    assert main(["--tiny", "--policy-steps", "0", "--out", str(tmp_path / "qs")]) == 2
    assert "--policy-steps=0: expected a positive integer" in capsys.readouterr().err
    assert main(["--tiny", "--near-event-weight", "0.5", "--out", str(tmp_path / "qs")]) == 2
    assert "--near-event-weight=0.5: expected a number >= 1" in capsys.readouterr().err
    assert not (tmp_path / "qs").exists()


def test_near_event_sampling_and_the_seed_reach_both_rows_and_compose(tmp_path):
    from hydra import compose, initialize_config_dir

    from fmvla.quickstart import FULL, REPO_ROOT, Budget, StageFailed, check_budget, stages

    repeat = FULL.resized(near_event_weight=3.0, seed=1)
    assert repeat.name == "full-custom" and repeat.expected_s == FULL.expected_s  # neither changes the work
    jobs = {j.key: j for stage in stages(tmp_path / "qs", repeat) for j in stage.jobs()}
    for row in ("pi05", "fm_vla"):
        argv = jobs[row].argv()
        assert "seed=1" in argv and "data.near_event_weight=3.0" in argv
        overrides = argv[argv.index("train.py") + 1:]
        with initialize_config_dir(str(REPO_ROOT / "conf"), version_base=None):
            cfg = compose("train", overrides=overrides)
        assert cfg.seed == 1 and cfg.data.near_event_weight == 3.0

    # a folder whose budget.json predates these fields ran their defaults: it is FULL's, not another budget's
    out = tmp_path / "old"
    check_budget(out, FULL)
    held = json.loads((out / "budget.json").read_text())
    for key in ("near_event_weight", "seed"):
        assert held.pop(key) == getattr(Budget, key)
    (out / "budget.json").write_text(json.dumps(held))
    check_budget(out, FULL)
    with pytest.raises(StageFailed, match="holds a quickstart run of budget 'full'"):
        check_budget(out, repeat)  # a near-event budget must not reuse a uniform run's folder


def test_the_pace_of_finished_jobs_scales_the_expected_time_of_later_ones(tmp_path, capsys):
    import sys

    from fmvla.quickstart import Job, Pace, Stage, run_stage

    pace = Pace()
    assert pace.factor == 1.0  # nothing measured yet: the budget's own times

    def job(key, seconds, expected_s, after=()):
        done = tmp_path / f"{key}.done"
        argv = [sys.executable, "-c", f"import time, pathlib; time.sleep({seconds}); pathlib.Path({str(done)!r}).touch()"]
        return Job(key, lambda: argv, tmp_path / f"{key}.log", lambda: float(done.is_file()), done.is_file,
                   expected_s, after=after)

    # a real job that takes >= 1 s where the budget expected 0.1 s: this machine is slower than the budget's
    first = run_stage(Stage("first", "first", lambda: [job("a", 1.0, 0.1)]), 1, 2, poll_s=0.05, pace=pace)
    assert first["jobs"]["a"]["wall_s"] >= 1.0 and pace.factor >= 5.0 - 1e-9  # clamped at 5x
    capsys.readouterr()
    run_stage(Stage("second", "second", lambda: [job("b", 0.0, 60.0)]), 2, 2, poll_s=0.05, pace=pace)
    assert "expected ~5 min, at 5.0x the budget's times" in capsys.readouterr().out  # 60 s at 5x
    assert pace.factor == 0.2  # b took seconds of its expected minute: the pace comes down (clamped at 0.2x)
