"""Evaluation: real tiny Stage-2 checkpoints rolled out in the real buttons env through spawned workers.

The trial plan and seed guards, eval.py end to end (metrics.json schema, trials.jsonl, video + plot,
wandb offline), a NaN policy failing its trials instead of the evaluation, a dying worker failing
only its trial, the training callback (fm_vla: the streaming VAE memory) and the after-training hook.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import os
from pathlib import Path

import pytest

from fmvla.config import compose_config, compose_train_config
from fmvla.eval.outcomes import compare, load_evaluation

ROOT = Path(__file__).resolve().parents[2]
SCHEMA = {"task", "row", "memory", "trials", "successes", "success_rate", "by_target", "failure_reasons", "checkpoint",
          "num_memory_tokens", "execute_steps", "mean_episode_s", "compiled_policy", "temporal_ensemble", "hold_latch_mm",
          "sample_temperature", "gripper_temperature", "gripper_hold_s", "unstick_s", "noise_per_trial_seed",
          "failure_details", "events_reached"}
TRIAL_KEYS = {"seed", "target", "success", "reason", "detail", "events", "duration_s", "longest_still_s", "steps",
              "wall_s", "video"}
# the Stage-2 pattern of tests/lit/test_vla_stage2.py, shrunk to seconds (no evaluation after training)
SMALL = ["+preset=sim", "logger=csv", "data.num_workers=0", "data.batch_size=2", "data.val_batch_size=2",
         "data.val_items=4", "data.prepad_max_frames=30", "evaluation.enabled=false"]


def stage2_config(row, data_path, tmp_path, *extra, vaes=None):
    paths = [f"paths.force_vae_ckpt={vaes['force']}", f"paths.state_vae_ckpt={vaes['state']}"] if vaes else []
    return compose_train_config([f"+experiment=paper/{row}", "task=buttons", "obs=lowdim", *SMALL,
                                 f"data.files=[{data_path}]", *paths, *extra], tmp_path)


@pytest.fixture(scope="module")
def pi05_ckpt(tiny_dataset, tmp_path_factory):
    from fmvla.training import run_training

    cfg = stage2_config("pi05", tiny_dataset[0], tmp_path_factory.mktemp("pi05"), "trainer.max_steps=3",
                        "data.steps_per_epoch=3")
    return Path(run_training(cfg)["last_checkpoint"])


def _lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


# ----------------------------------------------------------------------------- no rollouts
def test_trial_plan_seed_guards_and_aggregate_schema(tiny_dataset):
    from fmvla.config import task_config
    from fmvla.eval.runner import aggregate, check_seeds_disjoint, normalize_trials, plan_trials, summary_table

    plan = plan_trials(normalize_trials({"1": 2, 2: 1, 3: 2}), 1_000_000, videos=3)
    assert [j["target"] for j in plan] == [1, 2, 3, 1, 3]  # interleaved: the videos cover every target
    assert [j["seed"] for j in plan] == list(range(1_000_000, 1_000_005))
    assert [j["video"] for j in plan] == [True, True, True, False, False]
    cups = plan_trials(normalize_trials(task_config("cups").eval.trials), 1_000_000, 0)
    assert len(cups) == 18 and sum(j["target"] == 0 for j in cups) == 9  # the paper: 9 front + 9 back
    assert sum(normalize_trials(task_config("buttons").eval.trials).values()) == 18
    with pytest.raises(ValueError, match="at least one trial"):
        normalize_trials({1: 0})

    check_seeds_disjoint([5000, 5001], [tiny_dataset[0]])  # the data is readable: below 1e6 is fine if disjoint
    with pytest.raises(ValueError, match="demo seeds"):
        check_seeds_disjoint([0, 1], [tiny_dataset[0]])
    with pytest.raises(ValueError, match=">= 1000000"):
        check_seeds_disjoint([0, 1], ["/nonexistent/buttons.hdf5"])

    records = [{"index": i, "target": t, "success": ok, "reason": None if ok else r, "duration_s": d, "detail": det,
                "events": {"grasp": g, "round": n}}
               for i, (t, ok, r, d, det, g, n) in enumerate([(1, True, None, 10.0, None, 1, 1),
                                                             (1, False, "overcount", 20.0, None, 1, 2),
                                                             (2, False, "timeout", 30.0, "never grasped", 0, 0)])]
    m = aggregate(records, task="buttons", row="fm_vla", memory="fm_vae", checkpoint="x.ckpt", num_memory_tokens=8,
                  execute_steps=10)
    assert set(m) == SCHEMA
    assert m["by_target"] == {"1": {"trials": 2, "successes": 1, "success_rate": 0.5},
                              "2": {"trials": 1, "successes": 0, "success_rate": 0.0}}
    assert m["failure_reasons"] == {"overcount": 1, "timeout": 1}
    assert m["failure_details"] == {"never grasped": 1} and m["events_reached"] == {"grasp": 2, "round": 2}
    assert "never grasped: 1" in summary_table(m) and "grasp 2, round 2" in summary_table(m)
    assert m["success_rate"] == pytest.approx(1 / 3) and m["mean_episode_s"] == pytest.approx(20.0)


# ----------------------------------------------------------------------------- rollouts
def _eval_entry():
    spec = importlib.util.spec_from_file_location("fmvla_eval_entry", ROOT / "eval.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_eval_entry_rolls_out_the_protocol_and_writes_every_output(pi05_ckpt, tmp_path):
    out = tmp_path / "eval"
    cfg = compose_config("eval", [f"ckpt={pi05_ckpt}", "trials={1: 1, 2: 1}", "max_episode_s=3", "workers=2",
                                  "execute_steps=10", "videos=1", "progress=false", f"out_dir={out}", "compile=true"])
    rate = _eval_entry().run(cfg)

    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) == SCHEMA and rate == metrics["success_rate"]
    assert (metrics["task"], metrics["row"], metrics["memory"], metrics["num_memory_tokens"]) == \
        ("buttons", "pi05", "none", 0)
    assert metrics["trials"] == 2 and metrics["execute_steps"] == 10
    assert metrics["compiled_policy"] is True  # compile=true: the workers ran the compiled denoising step
    assert {t: v["trials"] for t, v in metrics["by_target"].items()} == {"1": 1, "2": 1}
    assert sum(metrics["failure_reasons"].values()) == 2 - metrics["successes"]
    assert metrics["mean_episode_s"] <= 3.0 + 1e-6  # max_episode_s overrides the task's 45 s horizon

    trials = sorted(_lines(out / "trials.jsonl"), key=lambda r: r["index"])
    assert len(trials) == 2 and all(TRIAL_KEYS <= set(r) for r in trials)
    assert [(r["seed"], r["target"]) for r in trials] == [(1_000_000, 1), (1_000_001, 2)]
    assert all(set(r["events"]) == {"click"} and r["steps"] > 0 for r in trials)
    assert all(r["success"] or r["reason"] in ("timeout", "undercount", "overcount") for r in trials)
    # buttons: a failure says whether the cap was pushed at all (a few seconds of a tiny policy rarely do)
    assert all(r["detail"] in (None, "button never pressed", "a press stopped short of the click") for r in trials)
    assert all(r["detail"] is None for r in trials if r["success"])
    assert all(r["short_presses"] >= 0 for r in trials)  # counted in every trial, successes too
    assert all(r["short_presses"] > 0 for r in trials if r["detail"] == "a press stopped short of the click")
    assert all(0.0 <= r["longest_still_s"] <= r["duration_s"] for r in trials)
    # the trial records are what fmvla.eval.outcomes reads to compare arms of runs
    (arm,), seeds = compare({"pi05": [load_evaluation(out)]})
    assert seeds == [1_000_000, 1_000_001] and arm.trials == 2
    assert arm.counts["success"] == metrics["successes"]
    assert arm.counts["click >= 1"] == metrics["events_reached"].get("click", 0)
    first, second = trials
    assert (out / first["video"]).stat().st_size > 0 and first["video"].endswith(".mp4")
    assert (out / first["wrench_plot"]).stat().st_size > 0
    assert second["video"] is None  # videos=1: only the first trial renders the head camera
    runs = list((out / "wandb").glob("offline-run-*"))
    assert runs and list(runs[0].rglob("*.mp4")) and list(runs[0].rglob("*.png"))


def test_nan_policy_fails_its_trials_and_the_evaluation_finishes(pi05_ckpt, tmp_path):
    import torch

    from fmvla.eval.runner import evaluate

    broken = tmp_path / "nan.ckpt"
    ckpt = torch.load(pi05_ckpt, map_location="cpu", weights_only=False)
    ckpt["state_dict"]["policy.action_out_proj.bias"].fill_(float("nan"))  # every action becomes NaN
    torch.save(ckpt, broken)
    metrics = evaluate(broken, out_dir=tmp_path / "eval", trials={1: 1, 3: 1}, workers=1, videos=0,
                       max_episode_s=3, progress=False)
    assert metrics["trials"] == 2 and metrics["successes"] == 0
    (reason, count), = metrics["failure_reasons"].items()
    assert count == 2 and reason.startswith("policy_error: ") and "non-finite" in reason
    trials = _lines(tmp_path / "eval" / "trials.jsonl")
    assert len(trials) == 2 and all(r["steps"] == 0 and not r["success"] for r in trials)


def _crash_init(tag):
    return {"tag": tag}


def _crash_run(state, job):
    if job == 1:
        os._exit(3)  # a hard death (like a segfault in MuJoCo or OpenGL): no exception reaches the parent
    return f"{state['tag']}{job}"


def test_a_dying_worker_fails_only_the_trial_it_held():
    from fmvla.eval.runner import run_pool

    done = {}
    run_pool([0, 1, 2, 3], 2, _crash_init, ("ok",), _crash_run,
             lambda job, status, payload, wall_s: done.setdefault(job, (status, payload)))
    assert done[1] == ("crash", "worker_crash: exit code 3")
    assert {j: done[j] for j in (0, 2, 3)} == {0: ("ok", "ok0"), 2: ("ok", "ok2"), 3: ("ok", "ok3")}


def _broken_init(tag):
    raise TypeError("ButtonsEnv: unknown env options ['rim_zone']")


def test_workers_that_cannot_start_stop_the_evaluation_instead_of_failing_trials():
    """An env that cannot be built used to fail every trial with rc 0: a plausible 0% row in a sweep."""
    from fmvla.eval.runner import run_pool

    done = {}
    with pytest.raises(RuntimeError, match="could not start: .*unknown env options \\['rim_zone'\\]"):
        run_pool([0, 1, 2], 2, _broken_init, ("x",), _crash_run,
                 lambda job, status, payload, wall_s: done.setdefault(job, status))
    assert done == {}  # no trial was counted


# ----------------------------------------------------------------------------- training integration
def test_callback_logs_success_rate_and_checkpoint_keeps_the_best(tiny_dataset, tiny_vae_checkpoints, tmp_path):
    import fmvla.eval.runner as runner
    from fmvla.training import run_training

    cfg = stage2_config("fm_vla", tiny_dataset[0], tmp_path, "callbacks=eval", "callbacks.evaluation.every_n_steps=2",
                        "callbacks.evaluation.trials={1: 1}", "callbacks.evaluation.workers=1",
                        "callbacks.evaluation.max_episode_s=2", "callbacks.evaluation.videos=1", "trainer.max_steps=2",
                        "data.steps_per_epoch=2", "logger=default", vaes=tiny_vae_checkpoints)
    assert cfg.callbacks.model_checkpoint.monitor == "eval/success_rate" and cfg.callbacks.model_checkpoint.mode == "max"
    result = run_training(cfg)
    assert 0.0 <= result["metrics"]["eval/success_rate"] <= 1.0
    assert Path(result["best_checkpoint"]).name == "best.ckpt" and Path(result["best_checkpoint"]).is_file()

    step_dir = tmp_path / "eval_step2"
    metrics = json.loads((step_dir / "metrics.json").read_text())
    assert (metrics["row"], metrics["memory"], metrics["num_memory_tokens"], metrics["trials"]) == \
        ("fm_vla", "fm_vae", 8, 1)  # the streaming VAE memory ran in the worker
    # the checkpoint is chosen on selection seeds, not on the protocol's test seeds (1000000 and up)
    assert [r["seed"] for r in _lines(step_dir / "trials.jsonl")] == [runner.SELECTION_SEED_START]
    assert not list(step_dir.glob("*.ckpt"))  # the temporary checkpoint is gone
    (log,) = (tmp_path / "csv").glob("version_*/metrics.csv")
    with open(log) as fh:
        rows = [r for r in csv.DictReader(fh) if r.get("eval/success_rate")]
    assert rows and float(rows[0]["eval/success_rate"]) == result["metrics"]["eval/success_rate"]
    # the training run's own wandb record holds the in-training evaluation's table, video and wrench plot
    (run,) = (tmp_path / "wandb").glob("offline-run-*")
    media = run / "files" / "media"
    assert list((media / "table" / "eval").glob("trials_table_*.table.json"))
    assert list((media / "videos" / "eval").glob("videos_*.mp4")) and list((media / "images" / "eval").glob("wrench_*.png"))


def test_evaluate_run_follows_the_evaluation_block(tmp_path, monkeypatch):
    import fmvla.eval.runner as runner
    from fmvla.eval.after_training import evaluate_run

    assert compose_train_config(["+experiment=paper/fm_vla"], tmp_path).evaluation.enabled  # Stage 2 evaluates
    cfg = compose_train_config(["+experiment=paper/pi05", "evaluation.trials={2: 3}", "evaluation.videos=0",
                                "logger=csv"], tmp_path)
    calls = []
    monkeypatch.setattr(runner, "evaluate", lambda ckpt, **kw: calls.append((ckpt, kw)) or {"success_rate": 0.5,
                        **dict.fromkeys(SCHEMA - {"success_rate", "by_target", "failure_reasons"}, 0),
                        "by_target": {}, "failure_reasons": {}})
    result = {"best_checkpoint": None, "last_checkpoint": "last.ckpt"}
    assert evaluate_run(cfg, result)["success_rate"] == 0.5
    ckpt, kw = calls[0]
    assert ckpt == "last.ckpt" and kw["out_dir"] == tmp_path / "eval"
    assert kw["trials"] == {2: 3} and kw["videos"] == 0 and kw["execute_steps"] == 10
    assert kw["temporal_ensemble"] is None and kw["sample_temperature"] == 1.0  # off unless asked for
    assert kw["gripper_temperature"] is None
    assert kw["hold_latch_mm"] is None and kw["gripper_hold_s"] is None and kw["unstick_s"] is None
    cups = compose_train_config(["+experiment=paper/pi05", "task=cups", "+preset=sim_cups", "evaluation.videos=0",
                                 "evaluation.gripper_hold_s=0.4", "logger=csv"], tmp_path)
    evaluate_run(cups, result)  # the cups preset's evaluation samples out of a stall; the rest pass through
    assert calls[1][1]["unstick_s"] == 3.5 and calls[1][1]["gripper_hold_s"] == 0.4
    assert calls[1][1]["trials"] == {0: 18, 1: 18} and calls[1][1]["execute_steps"] == 3
    cfg.evaluation.enabled = False
    assert evaluate_run(cfg, result) is None and len(calls) == 2


def test_a_stage2_run_logs_its_evaluation_and_parameter_counts_to_wandb_offline(tiny_dataset, tmp_path):
    """The after-training evaluation (not only eval.py) logs its trial table, a video and the wrench plot into
    the run's wandb group; the run's hyperparameters carry its parameter counts."""
    import yaml

    from fmvla.training import run_training

    cfg = compose_train_config(["+experiment=paper/pi05", "task=buttons", "obs=lowdim", "+preset=sim",
                                "data.num_workers=0", "data.batch_size=2", "data.val_batch_size=2", "data.val_items=4",
                                "trainer.max_steps=2", "data.steps_per_epoch=2", f"data.files=[{tiny_dataset[0]}]",
                                "evaluation.trials={1: 1}", "evaluation.videos=1", "evaluation.workers=1",
                                "evaluation.max_episode_s=2"], tmp_path)
    run_training(cfg)
    runs = list((tmp_path / "eval" / "wandb").glob("offline-run-*"))
    assert len(runs) == 1
    files = [p.name for p in runs[0].rglob("*")]
    assert any(n.endswith(".mp4") for n in files) and any(n.endswith(".png") for n in files)
    assert any(n.startswith("trials_table") and n.endswith(".table.json") for n in files)  # the trials table
    assert any(n.endswith(".wandb") for n in files)  # the run record `wandb sync` uploads
    hparams = yaml.safe_load(next((tmp_path / "csv").rglob("hparams.yaml")).read_text())
    assert hparams["params_trainable"] == hparams["params_total"] > 100_000


def test_compile_auto_compiles_only_when_each_worker_has_trials_to_pay_it_back():
    from fmvla.eval.runner import AUTO_COMPILE_TRIALS, compile_policy

    assert compile_policy("auto", 36, 2, None) and compile_policy("auto", AUTO_COMPILE_TRIALS, 1, None)
    assert not compile_policy("auto", 2 * AUTO_COMPILE_TRIALS - 1, 2, None)
    assert not compile_policy("auto", 0, 2, None)
    assert compile_policy(True, 1, 2, None) and not compile_policy(False, 36, 1, None)
    assert not compile_policy(True, 36, 1, "ws://localhost:8000")  # the server runs the policy
    with pytest.raises(ValueError, match="compile='yes'"):
        compile_policy("yes", 36, 1, None)
