"""Sweeps end to end: real `train.py -m` multiruns (a failing job, resume), the paper's tables from job folders,
the launcher/trainer configs, a submitit-local and a joblib sweep, and 2-process CPU DDP."""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from fmvla.eval import table
from fmvla.paths import CONF_DIR, REPO_ROOT
from fmvla.sweep import MAX_DIRNAME, job_dirname

PY = sys.executable
TINY_EXPERIMENT = """\
# @package _global_
# the cheapest real Stage-1 job: a 32-wide VAE, 2 optimizer steps on the tiny dataset
defaults:
  - vae_stage1_cpu
  - override /logger: csv
name: tiny_sweep
publish_to: null
data:
  files: [tiny.hdf5]
  num_workers: 0
  batch_size: 2
  val_batch_size: 2
  prepad_max: 20
  steps_per_epoch: 1
model:
  decode_frames: 16
  net: {width: 32, self_blocks: 1, self_heads: 2, self_head_dim: 16, enc_cross_head_dim: 16, dec_heads: 2,
        latent_dim: 8, num_latents: 4}
trainer:
  max_steps: 2
  enable_progress_bar: false
"""


def _env() -> dict:
    return {**os.environ, "MUJOCO_GL": "egl", "WANDB_MODE": "offline", "MPLBACKEND": "Agg", "PYTHONUNBUFFERED": "1"}


def _run(args, cwd, timeout=240) -> subprocess.CompletedProcess:
    proc = subprocess.run([PY, *args], cwd=cwd, env=_env(), capture_output=True, text=True, timeout=timeout)
    proc.out = proc.stdout + proc.stderr
    return proc


def _metrics(job_dir: Path, row, task, successes, trials=18, **extra) -> None:
    """An eval/metrics.json in the evaluation's documented schema."""
    (job_dir / "eval").mkdir(parents=True, exist_ok=True)
    m = {"task": task, "row": row, "trials": trials, "successes": successes, "success_rate": successes / trials,
         "by_target": {"1": {"trials": trials, "successes": successes}}, "failure_reasons": {"timeout": trials - successes},
         "checkpoint": str(job_dir / "checkpoints" / "last.ckpt"), **extra}
    (job_dir / "eval" / "metrics.json").write_text(json.dumps(m))


# ---------------------------------------------------------------------------------------------- a real multirun


@pytest.fixture(scope="module")
def sweep(tiny_dataset, tmp_path_factory):
    """`train.py -m` over two tiny Stage-1 jobs, one of which fails at runtime (its data file is missing)."""
    tmp = tmp_path_factory.mktemp("sweep")
    (tmp / "extra" / "experiment").mkdir(parents=True)
    (tmp / "extra" / "experiment" / "tiny_sweep.yaml").write_text(TINY_EXPERIMENT)
    shutil.copy(tiny_dataset[0], tmp / "tiny.hdf5")
    cmd = [str(REPO_ROOT / "train.py"), "-m", "+experiment=tiny_sweep", "data.files=[tiny.hdf5],[late.hdf5]",
           f"hydra.searchpath=[file://{tmp / 'extra'}]", f"hydra.sweep.dir={tmp / 'multirun'}"]
    proc = _run(cmd, cwd=tmp)
    return {"tmp": tmp, "cmd": cmd, "proc": proc, "dir": tmp / "multirun",
            "ok": tmp / "multirun" / "+experiment=tiny_sweep,data.files=[tiny.hdf5]",
            "bad": tmp / "multirun" / "+experiment=tiny_sweep,data.files=[late.hdf5]"}


def test_a_failing_job_does_not_stop_the_sweep(sweep):
    proc, ok, bad = sweep["proc"], sweep["ok"], sweep["bad"]
    # every job ran, and the sweep's exit status says one failed (it was 0: a script could not tell)
    assert proc.returncode == 1, proc.out[-4000:]
    assert "[fmvla.sweep] 1 of 2 jobs FAILED" in proc.stderr
    assert f"  {bad.name}: FileNotFoundError: data: dataset file" in proc.stderr
    assert sorted(p.name for p in sweep["dir"].iterdir() if p.is_dir()) == sorted([ok.name, bad.name])
    done = json.loads((ok / "DONE").read_text())
    assert done["result"]["global_step"] == 2 and done["override_dirname"] == ok.name
    assert (ok / "checkpoints" / "last.ckpt").is_file() and not (ok / "FAILED").exists()
    failed = (bad / "FAILED").read_text()
    assert "FileNotFoundError" in failed and "late.hdf5" in failed and "Traceback" in failed
    assert not (bad / "DONE").exists()
    assert "job FAILED, sweep continues" in proc.out
    # the multirun-end callback ran on the real sweep and, with no evaluated job, only left a note
    assert "[fmvla.eval.table] no tables" in proc.out and not (sweep["dir"] / "table1.md").exists()


def test_tables_from_the_real_sweep_job_folders(sweep):
    ok, bad = sweep["ok"], sweep["bad"]
    tables = sweep["tmp"] / "tables"
    _metrics(ok, "fm_vla", None, 13)  # no "task": read from the job's .hydra/config.yaml (task.name: buttons)
    _metrics(bad, "pi05", "cups", 13)
    dup = sweep["dir"] / "older" / "pi05_cups"  # a second (row, task) job of the same seed, older: warned, ignored
    _metrics(dup, "pi05", "cups", 1)
    shutil.copytree(bad / ".hydra", dup / ".hydra")
    os.utime(dup / "eval" / "metrics.json", (time.time() - 100, time.time() - 100))
    _metrics(sweep["dir"] / "k16", "fm_vla", "wipe", 11, num_memory_tokens=16)  # token ablation: not in Table 1
    _metrics(sweep["dir"] / "k8", "fm_vla", "wipe", 14, num_memory_tokens=8)

    with pytest.warns(UserWarning, match="Table 1 cell .*pi05.*cups.*seed .*2 jobs"):
        report = table.write_tables(sweep["dir"], tables)
    assert report["jobs"] == 5
    md = (tables / "table1.md").read_text()
    lines = md.splitlines()
    assert lines[0] == "| Method | Task 1: Cups | Task 2: Buttons | Task 3: Wipe | Average |"
    assert "| π0.5 (no history) | 72.2 (13/18) | – | – | 72.2* |" in lines  # a lone value is not bolded
    assert "| **FM-VLA (VAE, ours)** | – | 72.2 (13/18) | 77.8 (14/18) | **75.0*** |" in lines
    assert "| TA-VLA | – | – | – | – |" in lines and "averaged over the tasks present only" in md
    order = [line.split(" | ")[0].strip("| *") for line in lines[2:] if line.startswith("| ")]
    assert order == ["π0.5 (no history)", "TA-VLA", "π-MEM", "Modality ablation (VAE)", "Force history only",
                     "State history only", "Architecture ablation (Force + Short State History)", "FM-VLA (GRU)",
                     "FM-VLA (Q-Former)", "FM-VLA (VAE, ours)"]
    tex = (tables / "table1.tex").read_text()
    assert "\\toprule" in tex and "\\bottomrule" in tex and "\\begin{tabular}{lccc|c}" in tex
    assert "$\\pi_{0.5}$ (no history) & 72.2 (13/18) & -- & -- & 72.2$^*$ \\\\" in tex
    rows = list(csv.reader((tables / "table1.csv").read_text().splitlines()))
    assert rows[0][:5] == ["row", "method", "cups_success_rate", "cups_successes", "cups_trials"]
    assert rows[1][:5] == ["pi05", "π0.5 (no history)", "72.2222", "13", "18"] and rows[1][6] == str(bad)

    ablation = (tables / "token_ablation.md").read_text()
    assert "| 8 | 77.8 | 14/18 |" in ablation and "| 16 | 61.1 | 11/18 |" in ablation and "| 4 | – | – |" in ablation
    assert (tables / "token_ablation.png").stat().st_size > 1000
    assert (tables / "token_ablation.csv").read_text().splitlines()[0] == "k,success_rate,successes,trials,job"

    # the CLI prints the same Markdown (and writes into SWEEP_DIR by default)
    proc = _run(["-m", "fmvla.eval.table", str(sweep["dir"])], cwd=REPO_ROOT, timeout=60)
    assert proc.returncode == 0, proc.out
    assert "| π0.5 (no history) | 72.2 (13/18) |" in proc.stdout and (sweep["dir"] / "table1.tex").is_file()
    # the Hydra callback writes the same tables and never raises, even on a missing folder
    cb = table.WriteTablesOnMultirunEnd()
    cb.on_multirun_end(OmegaConf.create({"hydra": {"sweep": {"dir": str(sweep["dir"])}}}))
    cb.on_multirun_end(OmegaConf.create({"hydra": {"sweep": {"dir": str(sweep["tmp"] / "nowhere")}}}))
    cb.on_multirun_end(OmegaConf.create({}))
    for p in [ok, bad]:
        shutil.rmtree(p / "eval")
    for p in ["older", "k16", "k8"]:
        shutil.rmtree(sweep["dir"] / p)
    assert "| FM-VLA (VAE, ours) | – | – | 72.2 [" in (tables / "table1_significance.md").read_text()
    # each cell's training budget, from the job's own metrics.json (the real job trained 2 steps in well under a
    # minute); the cells without a training summary show dashes
    budget = (tables / "table1_budget.md").read_text()
    assert "| FM-VLA (VAE, ours) | – | – | 2 | 0.0 | – | – |" in budget, budget
    for name in ["table1.md", "table1.csv", "table1.tex", "table1_significance.md", "table1_budget.md",
                 "table1_vs_paper.md"] + [
            f"token_ablation.{e}" for e in ("png", "md", "csv")]:
        (sweep["dir"] / name).unlink()


def test_resume_skips_done_jobs_and_reruns_the_failed_one(sweep):
    ok, bad = sweep["ok"], sweep["bad"]
    done_before = (ok / "DONE").stat().st_mtime_ns
    ckpt_before = (ok / "checkpoints" / "last.ckpt").stat().st_mtime_ns
    shutil.copy(sweep["tmp"] / "tiny.hdf5", sweep["tmp"] / "late.hdf5")  # fix the failed job's cause
    _metrics(ok, "fm_vla", "buttons", 13)  # so the callback has something to aggregate this time

    proc = _run(sweep["cmd"], cwd=sweep["tmp"])
    assert proc.returncode == 0, proc.out[-4000:]
    assert f"skipping {ok}: DONE" in proc.out
    assert (ok / "DONE").stat().st_mtime_ns == done_before  # not re-run: no new marker, no new checkpoint
    assert (ok / "checkpoints" / "last.ckpt").stat().st_mtime_ns == ckpt_before
    assert json.loads((bad / "DONE").read_text())["result"]["global_step"] == 2 and not (bad / "FAILED").exists()
    assert "| **FM-VLA (VAE, ours)** | – | 72.2 (13/18) | – | 72.2* |" in (sweep["dir"] / "table1.md").read_text()


def test_single_run_errors_propagate(tmp_path):
    from hydra.core.hydra_config import HydraConfig

    from fmvla.config import compose_train_config
    from fmvla.sweep import run_job

    cfg = compose_train_config(["trainer=cpu"], tmp_path)
    assert not HydraConfig.get().mode or HydraConfig.get().mode.name == "RUN"

    def boom(_):
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        run_job(cfg, boom)
    assert not (tmp_path / "FAILED").exists()
    assert run_job(cfg, lambda c: {"x": 1}) == {"x": 1} and json.loads((tmp_path / "DONE").read_text())["result"] == {
        "x": 1}


# ---------------------------------------------------------------------------------------------- units


def test_job_dirname_is_readable_safe_and_unique():
    assert job_dirname("+experiment=paper/fm_vla,task=cups", 3) == "+experiment=paper-fm_vla,task=cups"
    assert job_dirname("", 3) == "3"
    assert job_dirname("data.files=['a b.hdf5']") == "data.files=[_a_b.hdf5_]"
    long_a = "model.net.width=32," * 20 + "seed=0"
    long_b = "model.net.width=32," * 20 + "seed=1"
    a, b = job_dirname(long_a), job_dirname(long_b)
    assert len(a) == MAX_DIRNAME and a != b and a.startswith("model.net.width=32,")


def test_rows_from_memory_names_and_k_from_the_job_config(tmp_path):
    _metrics(tmp_path / "a", "none", "wipe", 0)  # the runner's fallback: the memory's name
    _metrics(tmp_path / "b", None, None, 6)  # row, task and K from .hydra/config.yaml
    (tmp_path / "b" / ".hydra").mkdir()
    (tmp_path / "b" / ".hydra" / "config.yaml").write_text("row: fm_vla\nvae_k: 4\ntask: {name: wipe}\n")
    results = table.scan(tmp_path)
    assert [(r.row, r.task, r.k) for r in results] == [("pi05", "wipe", None), ("fm_vla", "wipe", 4)]
    assert list(table.table1_cells(results)) == [("pi05", "wipe")]  # K=4 is an ablation job
    points = table.token_ablation(tmp_path)
    assert [(p["k"], p["successes"]) for p in points] == [(4, 6), (8, None), (16, None), (32, None)]


def test_one_table_from_jobs_of_several_sweeps(tmp_path):
    # rows trained in different sweeps (or run alone) pooled into one table; a job reached twice counts once
    _metrics(tmp_path / "sweep_a" / "pi05", "pi05", "buttons", 3, trials=36)
    _metrics(tmp_path / "sweep_b" / "jobs" / "fm_vla", "fm_vla", "buttons", 18, trials=36)
    single = tmp_path / "alone" / "ta_vla"
    _metrics(single, "ta_vla", "buttons", 2, trials=36)
    out = tmp_path / "pooled"
    dirs = [tmp_path / "sweep_a", tmp_path / "sweep_b", single, tmp_path / "sweep_b" / "jobs"]
    assert len(table.scan(dirs)) == 3
    cmd = [sys.executable, "-m", "fmvla.eval.table", *map(str, dirs)]
    refused = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO_ROOT)
    assert refused.returncode != 0 and "--out" in refused.stderr and not out.exists()
    proc = subprocess.run([*cmd, "--out", str(out)], capture_output=True, text=True, cwd=REPO_ROOT)
    assert proc.returncode == 0, proc.stderr
    md = (out / "table1.md").read_text()
    assert "| π0.5 (no history) | – | 8.3 (3/36) | – |" in md
    assert "| TA-VLA | – | 5.6 (2/36) | – |" in md and "50.0 (18/36)" in md
    significance = (out / "table1_significance.md").read_text()
    assert "| FM-VLA (VAE, ours) | – | – | 50.0 [34.5, 65.5] | 9.12e-05 |" in significance  # vs the other sweep's pi0.5
    assert not (tmp_path / "sweep_a" / "table1.md").exists()
    with pytest.raises(ValueError, match="output folder"):
        table.write_tables(dirs)


def test_evaluations_named_by_their_metrics_file_and_the_oracle_diagnostic_row(tmp_path):
    # eval.py out_dir=<run>/<name> evaluations (not <run>/eval) pooled by naming their metrics.json; the
    # true-progress oracle gets its own labelled row after the paper's
    run = tmp_path / "pi05_cups"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "config.yaml").write_text("row: pi05\ntask: {name: cups}\n")
    (run / "eval36_unstick").mkdir()
    m = {"trials": 36, "successes": 15, "success_rate": 15 / 36}  # row and task from the run's config
    (run / "eval36_unstick" / "metrics.json").write_text(json.dumps(m))
    _metrics(tmp_path / "sweep" / "oracle", "event_oracle", "cups", 27, trials=36)
    out = tmp_path / "table"
    args = [str(run / "eval36_unstick" / "metrics.json"), str(tmp_path / "sweep")]
    assert table.main([*args, "--out", str(out)]) == 0
    md = (out / "table1.md").read_text()
    _metrics(tmp_path / "sweep" / "ta_vla", "ta_vla", "cups", 10, trials=36)
    assert table.main([*args, "--out", str(out)]) == 0
    md = (out / "table1.md").read_text()
    assert "| π0.5 (no history) | **41.7 (15/36)** | – | – |" in md  # the best method; the oracle is not one
    assert "| TA-VLA | 27.8 (10/36) |" in md
    assert md.index("*Diagnostic (not in the paper)*") < md.index("| True-progress oracle (diagnostic) | 75.0 (27/36) |")
    rows = list(csv.DictReader(io.StringIO((out / "table1.csv").read_text())))
    oracle = next(r for r in rows if r["row"] == "event_oracle")
    assert (oracle["cups_successes"], oracle["cups_trials"], oracle["buttons_trials"]) == ("27", "36", "")
    assert next(r for r in rows if r["row"] == "pi05")["cups_job"] == str(run)  # the job folder above the file
    with pytest.raises(ValueError, match="output folder"):  # no folder of its own to write into
        table.write_tables(run / "eval36_unstick" / "metrics.json")
    with pytest.raises(SystemExit):
        table.main([str(run / ".hydra" / "config.yaml"), "--out", str(out)])  # neither a folder nor a .json


def _seeded(job_dir: Path, row, task, seed, successes, trials=36, steps=None) -> None:
    _metrics(job_dir, row, task, successes, trials=trials)
    (job_dir / ".hydra").mkdir(exist_ok=True)
    (job_dir / ".hydra" / "config.yaml").write_text(f"row: {row}\nseed: {seed}\ntask: {{name: {task}}}\n")
    if steps is not None:
        (job_dir / "metrics.json").write_text(json.dumps({"global_step": steps, "train_seconds": 3600.0}))


def test_a_cell_pools_its_seeds_and_keeps_the_newest_job_of_each_seed(tmp_path):
    _seeded(tmp_path / "oracle_seed0", "event_oracle", "cups", 0, 30, steps=48000)
    _seeded(tmp_path / "oracle_seed1", "event_oracle", "cups", 1, 33, steps=51000)
    _seeded(tmp_path / "pi05_seed0", "pi05", "cups", 0, 20)
    _seeded(tmp_path / "pi05_seed1_first", "pi05", "cups", 1, 1)
    os.utime(tmp_path / "pi05_seed1_first" / "eval" / "metrics.json", (1e9, 1e9))  # older: the rerun replaces it
    _seeded(tmp_path / "pi05_seed1_rerun", "pi05", "cups", 1, 7)
    with pytest.warns(UserWarning, match=r"seed 1: 2 jobs, taking the newest .*pi05_seed1_rerun"):
        cells = table.table1_cells(table.scan(tmp_path))
    oracle, pi05 = cells[("event_oracle", "cups")], cells[("pi05", "cups")]
    assert (oracle.successes, oracle.trials, oracle.seeds) == (63, 72, [0, 1])
    assert (pi05.successes, pi05.trials, [j.job_dir.name for j in pi05.jobs]) == (27, 72, ["pi05_seed0", "pi05_seed1_rerun"])
    out = tmp_path / "table"
    with pytest.warns(UserWarning):
        table.write_tables(tmp_path, out)
    assert "| True-progress oracle (diagnostic) | 87.5 (63/72) |" in (out / "table1.md").read_text()
    assert "| π0.5 (no history) | 37.5 (27/72) |" in (out / "table1.md").read_text()
    assert "| True-progress oracle (diagnostic) | 48000 / 51000 | 60.0 / 60.0 |" in (out / "table1_budget.md").read_text()
    p = table.fisher_one_sided(63, 72, 27, 72)  # the pooled cells are what the significance compares
    assert f"87.5 [77.9, 93.3] | {p:.3g} |" in (out / "table1_significance.md").read_text()
    vs_paper = (out / "table1_vs_paper.md").read_text()
    assert "| π0.5 (no history) | 37.5 (27/72) [27.2, 49.0] | 72.2 (13/18) | – | 11.1 (2/18) | – | 0.0 (0/18) |" in vs_paper
    assert "| FM-VLA (VAE, ours) | – | 100.0 (18/18) | – | 72.2 (13/18) | – | 77.8 (14/18) |" in vs_paper  # no cell yet
    assert "| True-progress oracle (diagnostic) | 87.5 (63/72) [77.9, 93.3] | – |" in vs_paper
    rows = {r["row"]: r for r in csv.DictReader(io.StringIO((out / "table1.csv").read_text()))}
    assert (rows["event_oracle"]["cups_successes"], rows["event_oracle"]["cups_trials"]) == ("63", "72")
    assert rows["event_oracle"]["cups_seeds"] == "0;1"
    assert rows["pi05"]["cups_job"] == f"{tmp_path / 'pi05_seed0'};{tmp_path / 'pi05_seed1_rerun'}"


def test_a_column_of_ties_bolds_nothing(tmp_path):
    _metrics(tmp_path / "a", "pi05", "buttons", 0, trials=36)
    _metrics(tmp_path / "b", "pi_mem", "buttons", 0, trials=36)
    md = table.table1_markdown(table.table1_data(table.table1_cells(table.scan(tmp_path))))
    assert "| π0.5 (no history) | – | 0.0 (0/36) | – | 0.0* |" in md and "| π-MEM | – | 0.0 (0/36) | – | 0.0* |" in md
    _metrics(tmp_path / "c", "fm_vla", "buttons", 1, trials=36)
    md = table.table1_markdown(table.table1_data(table.table1_cells(table.scan(tmp_path))))
    assert "| **FM-VLA (VAE, ours)** | – | **2.8 (1/36)** | – | **2.8*** |" in md and "| π-MEM | – | 0.0 (0/36) |" in md


def test_latency_table_in_the_paper_layout(tmp_path):
    entries = [{"variant": v, "preset": "pi05", "device": "RTX 4090", "mean_ms": m, "std_ms": s}
               for v, m, s in [("fm_vla", 64.0, 0.4), ("pi_mem_k16", 190.0, 1.0), ("pi05", 60.7, 0.3),
                               ("pi_mem_k5", 99.8, 0.4), ("fm_vla_full_reencode", 130.0, 2.0)]]
    entries.append({"variant": "pi05", "preset": "sim", "device": "cpu", "mean_ms": 12.0, "std_ms": 1.0})
    path = tmp_path / "latency.json"
    path.write_text(json.dumps(entries))
    md, tex = table.latency_table(path, tmp_path / "out")
    block = md.split("\n\n")[1].splitlines()
    assert block == ["| Method | Latency (ms) | Δ vs. base (ms) |", "|---|---:|---:|", "| π0.5 (base) | 60.7 ± 0.3 | — |",
                     "| π-MEM (K=5) | 99.8 ± 0.4 | +39.1 |", "| π-MEM (K=16) | 190.0 ± 1.0 | +129.3 |",
                     "| **FM-VLA (ours)** | 64.0 ± 0.4 | +3.3 |", "| FM-VLA (full re-encode) | 130.0 ± 2.0 | +69.3 |"]
    assert "preset `sim`, device cpu" in md
    assert "$\\pi$-MEM ($K{=}5$) & 99.8 $\\pm$ 0.4 & +39.1 \\\\" in tex and "---" in tex
    assert (tmp_path / "out" / "latency.tex").read_text() == tex
    path.write_text(json.dumps([{"variant": "pi05"}]))
    with pytest.raises(ValueError, match="entry 0 lacks"):
        table.latency_table(path)


# ---------------------------------------------------------------------------------------------- configs, launchers


def _compose_with_hydra(overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        return compose("train", overrides=overrides, return_hydra_config=True)


@pytest.mark.filterwarnings(r"ignore:\s*'hydra/launcher/joblib' is validated")
def test_launcher_and_trainer_configs_compose():
    from hydra.utils import instantiate

    cfg = _compose_with_hydra(["hydra/launcher=slurm", "trainer=ddp", "trainer.devices=4", "hydra.launcher.partition=gpu"])
    launcher = OmegaConf.to_container(cfg.hydra.launcher, resolve=True)
    assert launcher["_target_"].endswith("SlurmLauncher") and launcher["partition"] == "gpu"
    assert launcher["tasks_per_node"] == launcher["gpus_per_node"] == 4 and launcher["nodes"] == 1
    assert cfg.trainer.strategy == "ddp" and cfg.trainer.sync_batchnorm is False and cfg.trainer.max_steps == 100000

    cfg = _compose_with_hydra(["hydra/launcher=joblib", "hydra.launcher.n_jobs=3", "trainer=ddp_spawn"])
    assert cfg.hydra.launcher._target_.endswith("JoblibLauncher") and cfg.hydra.launcher.n_jobs == 3
    assert cfg.trainer.strategy == "ddp_spawn" and cfg.trainer.devices == 2

    cfg = _compose_with_hydra(["+experiment=paper/fm_vla", "trainer=fsdp"])
    assert cfg.row == "fm_vla" and cfg.backbone.lm.width == 2048 and cfg.trainer.precision == "bf16-mixed"
    strategy = instantiate(cfg.trainer.strategy)  # builds on CPU; FSDP itself needs GPUs to run
    from fmvla.modules.pi05.siglip import SiglipBlock

    assert type(strategy).__name__ == "FSDPStrategy" and strategy.kwargs["auto_wrap_policy"]._module_classes == {
        SiglipBlock}
    assert _compose_with_hydra([]).row is None


TRIVIAL_APP = """\
import hydra
from fmvla.sweep import run_job  # module level, as train.py (workers unpickle `main`, importing it)


def fake_training(cfg):
    return {{"output_dir": cfg.paths.output_dir, "metrics": {{}}, "seed": int(cfg.seed)}}


@hydra.main(version_base="1.3", config_path="{conf}", config_name="train")
def main(cfg):
    result = run_job(cfg, fake_training)
    print("RESULT", result["seed"])


if __name__ == "__main__":
    main()
"""


@pytest.mark.parametrize("launcher", ["submitit_local", "joblib"])
def test_trivial_sweep_through_a_launcher(launcher, tmp_path):
    """Jobs in other processes (submitit's local executor, the same code path as SLURM; joblib's loky workers):
    the folder-name resolver, DONE markers and the tables callback work there too."""
    (tmp_path / "app.py").write_text(TRIVIAL_APP.format(conf=CONF_DIR))
    cmd = ["app.py", "-m", f"hydra/launcher={launcher}", "seed=0,1", f"hydra.sweep.dir={tmp_path / 'sweep'}"]
    if launcher == "submitit_local":
        cmd.append("hydra.launcher.timeout_min=2")
    proc = _run(cmd, cwd=tmp_path, timeout=120)
    assert proc.returncode == 0, proc.out[-4000:]
    for seed in (0, 1):
        assert json.loads((tmp_path / "sweep" / f"seed={seed}" / "DONE").read_text())["result"]["seed"] == seed
    assert "[fmvla.eval.table] no tables" in proc.out
    if launcher == "submitit_local":
        assert any((tmp_path / "sweep" / ".submitit").rglob("*_result.pkl"))


GROUP_APP = """\
import hydra
from hydra.core.hydra_config import HydraConfig
import fmvla.sweep  # noqa: F401  (the resolvers, as train.py)


@hydra.main(version_base="1.3", config_path="{conf}", config_name="train")
def main(cfg):
    print("JOB", cfg.name, HydraConfig.get().sweep.dir, cfg.logger.wandb.group, cfg.paths.output_dir)


if __name__ == "__main__":
    main()
"""


def test_the_jobs_of_a_sweep_with_different_names_share_its_folder_and_wandb_group(tmp_path):
    # the default sweep folder: jobs whose `name` differs (e.g. +experiment=glob(paper/*)) stay in one sweep
    (tmp_path / "app.py").write_text(GROUP_APP.format(conf=CONF_DIR))
    proc = _run(["app.py", "-m", "name=fm_vla_buttons,pi05_wipe"], cwd=tmp_path, timeout=120)
    assert proc.returncode == 0, proc.out[-4000:]
    jobs = [line.split()[1:] for line in proc.stdout.splitlines() if line.startswith("JOB ")]
    assert sorted(j[0] for j in jobs) == ["fm_vla_buttons", "pi05_wipe"]
    assert len({j[1] for j in jobs}) == 1 and len({j[2] for j in jobs}) == 1  # one sweep folder, one group
    assert jobs[0][2] == f"sweep:{jobs[0][1]}"
    sweep_dir = (tmp_path / jobs[0][1]).resolve()
    assert all(Path(j[3]).resolve().parent == sweep_dir for j in jobs)  # both job folders inside it


# ---------------------------------------------------------------------------------------------- DDP


def test_two_process_cpu_ddp_spawn_trains_and_checkpoints(sweep):
    """trainer=ddp_spawn with 2 gloo ranks on CPU: the tiny Stage-1 job trains 2 steps and checkpoints."""
    run_dir = sweep["tmp"] / "ddp_run"
    proc = _run([str(REPO_ROOT / "train.py"), "+experiment=tiny_sweep", "trainer=ddp_spawn", "trainer.devices=2",
                 "trainer.accelerator=cpu", "trainer.max_time=00:00:10:00",
                 f"hydra.searchpath=[file://{sweep['tmp'] / 'extra'}]", f"hydra.run.dir={run_dir}"], cwd=sweep["tmp"])
    assert proc.returncode == 0, proc.out[-4000:]
    import torch

    result = json.loads((run_dir / "metrics.json").read_text())
    assert result["best_checkpoint"] == str(run_dir / "checkpoints" / "best.ckpt") and (run_dir / "DONE").is_file()
    assert "valid/recon" in result["metrics"]
    # the spawned ranks trained: the checkpoint says 2 steps, and metrics.json reads it back from there
    # (the main process's own trainer never sees the children's steps under ddp_spawn)
    ckpt = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["global_step"] == 2 == result["global_step"]
    assert 0 < result["train_seconds"] < 600  # the children's clock, from the checkpoint (the parent's never ran)
    assert result["last_checkpoint"] == str(run_dir / "checkpoints" / "last.ckpt")
    assert "distributed_backend=gloo" in proc.out and "All distributed processes registered" in proc.out


def test_flush_denormal_bench_on_a_real_sweep_job(sweep, capsys, monkeypatch):
    # experiments/bench_flush_denormal.py rebuilds a finished job (config + last.ckpt) and times its step
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_flush_denormal",
                                                  REPO_ROOT / "experiments" / "bench_flush_denormal.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    monkeypatch.chdir(sweep["tmp"])  # the job's data path is relative to where it ran
    threads = torch.get_num_threads()
    try:
        assert bench.main([str(sweep["ok"]), "--repeats", "1"]) == 0
    finally:
        torch.set_num_threads(threads)
        torch.set_flush_denormal(False)
    rows = [line.strip("|").split("|") for line in capsys.readouterr().out.splitlines() if line.startswith(f"| {sweep['ok'].name}")]
    assert [r[1].strip() for r in rows] == ["init", "trained (last.ckpt)"]
    for r in rows:
        kept, flushed, ratio = float(r[2]), float(r[3]), float(r[4].strip().rstrip("x"))
        assert kept > 0 and flushed > 0 and ratio == pytest.approx(kept / flushed, rel=0.02, abs=0.01)
    assert not (sweep["ok"] / "bench_flush_denormal").exists()  # it writes nothing into the job


def test_a_sweep_shares_one_wandb_group_and_logs_its_table1_as_a_wandb_table(tmp_path):
    from fmvla.config import compose_train_config
    from fmvla.resolvers import wandb_group

    # every job of a multirun resolves the same group (its sweep folder); a single run keeps its own name
    assert wandb_group("RunMode.MULTIRUN", "multirun/t1", "fm_vla_buttons") == "sweep:multirun/t1"
    assert wandb_group("RunMode.MULTIRUN", "multirun/t1", "pi05_wipe") == "sweep:multirun/t1"
    assert wandb_group("RunMode.RUN", "multirun/t1", "fm_vla_buttons") == "fm_vla_buttons"
    logger = compose_train_config(["+experiment=paper/fm_vla", "+preset=sim"]).logger.wandb
    assert logger.group == "fm_vla_buttons"  # composed outside a multirun

    sweep_dir = tmp_path / "multirun"
    _metrics(sweep_dir / "a", "pi05", "buttons", 2, trials=36)
    _metrics(sweep_dir / "b", "fm_vla", "buttons", 18, trials=36)
    config = OmegaConf.create({"hydra": {"sweep": {"dir": str(sweep_dir)}}, "logger": {"wandb": {"project": "fmvla"}}})
    table.WriteTablesOnMultirunEnd().on_multirun_end(config)
    runs = list((sweep_dir / "wandb").glob("offline-run-*"))
    assert len(runs) == 1 and any(p.suffix == ".wandb" for p in runs[0].iterdir())
    logged = json.loads(next(runs[0].rglob("table1_*.table.json")).read_text())  # the table as wandb stored it
    rows = {r[0]: r for r in logged["data"]}
    assert logged["columns"][:2] == ["row", "method"] and set(rows) >= {"pi05", "fm_vla"}
    assert rows["fm_vla"][logged["columns"].index("buttons_successes")] in ("18", 18)
