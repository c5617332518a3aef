"""experiments/bench_policy.py --quick: every training row and latency variant is timed and printed; and
experiments/bench_prefix.py times every layout x horizon x batch combination."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch

BENCH = Path(__file__).resolve().parents[1] / "experiments" / "bench_policy.py"


def load_bench(path: Path = BENCH):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(module)
    return module


@pytest.fixture()
def restore_threads():
    # main() sets torch's thread count (--threads 1: tiny matmuls on a shared machine); put it back after
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def _table_rows(text: str, header: str) -> list[list[str]]:
    """The cells of the Markdown table whose header line starts with `header`."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(header))
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip("|").split("|")])
    return rows


def test_quick_run_times_every_row_and_variant(restore_threads, tmp_path, capsys):
    bench = load_bench()
    out_json = tmp_path / "latency.json"
    out = bench.main(["--quick", "--threads", "1", "--json", str(out_json), "--presets", "sim", "pi05"])
    text = capsys.readouterr().out
    assert "pi05 preset is skipped" in text

    train = _table_rows(text, "| memory |")
    assert [(r[0], r[2]) for r in train] == bench.train_rows()
    assert ("pi_mem", "lowdim") in bench.train_rows() and ("pi_mem", "rgb") in bench.train_rows()
    assert {r[1] for r in train} == {"pi05", "ta_vla", "pi_mem", "force_only", "state_only", "fm_gru", "fm_qformer", "fm_vla"}
    assert all(int(r[3]) >= 1 and float(r[4]) > 0 for r in train)
    assert all(abs(float(r[6]) - 1000 * 2 / float(r[4])) < 0.1 * float(r[6]) for r in train)  # samples/s, batch 2
    assert {r[0]: r[5] for r in train if r[0] == "none"} == {"none": "1.00x"}  # both none rows are the reference
    assert all(r.ms > 0 and r.ratio > 0 for r in out["train"])

    latency = _table_rows(text, "| preset |")
    labels = [r[1] for r in latency]
    assert labels[0] == "none" and len(labels) == len(bench.VARIANTS)
    assert any(lbl.startswith("fm_vae (stream") for lbl in labels) and "pi_mem K=16" in labels
    assert all(float(r[5]) > 0 for r in latency)
    assert out["stream_ms"]["sim"] and all(ms > 0 for ms in out["stream_ms"]["sim"])

    entries = json.loads(out_json.read_text())
    assert [e["variant"] for e in entries] == list(bench.VARIANTS)
    for e in entries:
        assert {"variant", "preset", "device", "mean_ms", "std_ms", "overhead_pct"} <= set(e)
        assert e["preset"] == "sim" and e["device"] == "cpu" and e["mean_ms"] > 0 and e["std_ms"] >= 0
    assert entries[0]["overhead_pct"] == 0.0
    assert [e.get("num_frames") for e in entries if e["variant"].startswith("pi_mem")] == list(bench.PI_MEM_KS)

    breakdown = out["breakdown"]["sim"]
    assert set(breakdown.pieces) == {"prefix", "denoise_none", "denoise_joint", "memory_joint", "denoise_cached",
                                     "memory_cached"}
    assert breakdown.layouts == ["joint", "cached"]
    assert all(len(v) == 2 and all(ms > 0 for ms in v) for v in breakdown.pieces.values())
    assert breakdown.extra_tokens == 9 and breakdown.action_tokens == 30  # K = 8 memory tokens + the state window
    parts = _table_rows(text, "| part |")
    assert len(parts) == 6 and all(float(r[2]) > 0 for r in parts)
    assert "fm_vae (the paper's joint suffix) vs a none call" in text
    assert "fm_vae with memory.attention=cached vs a none call" in text


def test_breakdown_overhead_is_the_paired_token_cost_plus_the_encoder_over_a_none_call():
    bench = load_bench()
    b = bench.Breakdown("sim", {"prefix": [9.0, 10.0, 11.0], "denoise_none": [20.0, 20.0],
                                "denoise_joint": [23.0, 26.0], "memory_joint": [1.0, 2.0],
                                "denoise_cached": [20.3, 20.6], "memory_cached": [1.5, 1.5]},
                        action_tokens=30, extra_tokens=9)
    s = b.summary()
    assert s["none_ms"] == 30.0  # median prefix + median none Euler steps
    tokens, memory = b.per_round_pct("joint")
    assert tokens == pytest.approx([10.0, 20.0]) and memory == pytest.approx([100 / 30, 200 / 30])
    joint, cached = s["joint"], s["cached"]
    assert joint["overhead_pct"] == pytest.approx(20.0)  # median of the rounds' sums 13.3% and 26.7%
    assert joint["overhead_pct_p10_p90"][0] < joint["overhead_pct"] < joint["overhead_pct_p10_p90"][1]
    assert cached["euler_pct"] == pytest.approx(1.5) and cached["memory_pct"] == pytest.approx(5.0)
    assert cached["overhead_pct"] == pytest.approx(6.5)


def test_variant_models_share_the_base_weights_and_nothing_is_left_on_meta():
    bench = load_bench()
    sizes = bench.Sizes.quick()
    backbone = bench.backbone_preset("sim")
    base = bench.build_base(bench.policy_config("none", "rgb", sizes), backbone, "cpu", torch.float32)
    fm = bench.build_shared(base, bench.policy_config("fm_vae", "rgb", sizes), backbone, sizes.vae_net, "cpu",
                            torch.float32)
    assert fm.joint.lm_embed.weight is base.joint.lm_embed.weight  # the same tensor, not a copy
    assert fm.vision.blocks[0].attn.q_proj.weight.data_ptr() == base.vision.blocks[0].attn.q_proj.weight.data_ptr()
    for model in (base, fm):
        tensors = list(model.parameters()) + list(model.buffers())
        assert not any(t.is_meta for t in tensors) and all(torch.isfinite(t).all() for t in tensors)
    torch.testing.assert_close(fm.joint.rotary.inv_freq, bench.Rotary(backbone.lm.head_dim).inv_freq)


def test_a_row_over_its_budget_sits_out_the_remaining_rounds():
    bench = load_bench()
    calls = {"slow": 0, "fast": 0}

    def bump(name):
        return lambda: calls.__setitem__(name, calls[name] + 1)

    times = bench.take_turns({"slow": bump("slow"), "fast": bump("fast")}, repeats=10, warmup=1,
                             device=torch.device("cpu"), budget_s=0.0, min_calls=3)
    assert [len(times["slow"]), len(times["fast"])] == [3, 3] and calls == {"slow": 4, "fast": 4}
    times = bench.take_turns({"fast": bump("fast")}, repeats=5, warmup=0, device=torch.device("cpu"))
    assert len(times["fast"]) == 5


def test_the_gpu_check_runs_at_tiny_size_on_cpu(capsys):
    """experiments/gpu_check.py is what a session with a GPU runs first: its code path is checked here."""
    sys.path.insert(0, str(BENCH.parent))
    import gpu_check

    assert gpu_check.main(["--tiny", "--device", "cpu"]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith(("| none |", "| fm_vae |"))]
    assert len(rows) == 4 and all(float(row.split("|")[3]) > 0 for row in rows)  # samples/s of each setting
    assert "inference latency, preset sim" in out and "fm_vae overhead by part" in out


def test_rows_selection_and_the_compiled_table_pair_each_row_with_its_eager_step():
    bench = load_bench()
    assert bench.selected_rows(["fm_vae"]) == [("none", "lowdim"), ("fm_vae", "lowdim")]  # none: the reference
    assert bench.selected_rows(None) == bench.train_rows()
    # pi-MEM runs on both observations: each has its own pi0.5 reference
    assert bench.selected_rows(["pi_mem"]) == [("none", "lowdim"), ("pi_mem", "lowdim"), ("none", "rgb"),
                                               ("pi_mem", "rgb")]
    with pytest.raises(SystemExit, match="unknown memories.*fm_vea"):
        bench.selected_rows(["fm_vea"])
    rows = [bench.TrainRow("none", "lowdim", 100.0, 3, batch=16, ratio=1.0),
            bench.TrainRow("none", "lowdim", 50.0, 3, batch=16, ratio=1.0, compiled=True, speedup=2.0)]
    text = bench.format_train(rows)
    eager, compiled = _table_rows(text, "| memory | paper row | obs | steps | ms/step (median) | ratio"), \
        _table_rows(text, "| memory | paper row | obs | steps | ms/step (median) | samples/s | speed-up")
    assert eager == [["none", "pi05", "lowdim", "3", "100.0", "1.00x", "160.0"]]
    assert compiled == [["none", "pi05", "lowdim", "3", "50.0", "320.0", "2.00x"]]


def test_prefix_bench_times_every_horizon_and_batch_with_the_suffix_they_imply(restore_threads, capsys):
    bench = load_bench(BENCH.with_name("bench_prefix.py"))
    med = bench.main(["--rounds", "2", "--tasks", "wipe", "--layouts", "words+continuous",
                      "--horizons", "30", "8", "--batches", "2", "4"])
    assert set(med) == {("wipe", "words+continuous", h, b) for h in (30, 8) for b in (2, 4)}
    assert all(seconds > 0 for seconds in med.values())
    rows = _table_rows(capsys.readouterr().out, "| task | layout | horizon")
    assert [(r[2], r[3]) for r in rows] == [("30", "2"), ("30", "4"), ("8", "2"), ("8", "4")]
    assert rows[0][-1] == "1.00x"  # speed-ups are against the task's first combination
    # the suffix holds the horizon's action tokens: a model built for H = 8 takes 8-step chunks
    model = bench.policy("words+continuous", bench.OBJECT_STATE["wipe"], 8)
    loss, _ = model.loss(bench.batch("wipe", 2, 8))
    assert torch.isfinite(loss)


def test_drawn_histories_right_pad_each_item_to_its_drawn_length(restore_threads, capsys):
    bench = load_bench()
    sizes = bench.Sizes.quick()
    sizes.drawn_histories = True
    lengths = sizes.history_lengths()
    assert lengths.shape == (sizes.batch,) and 1 <= int(lengths.min()) <= int(lengths.max()) <= 30 + 40
    cfg = bench.policy_config("gru", "lowdim", sizes)
    batch = bench.make_batch(sizes.batch, cfg, bench.backbone_preset("sim"), sizes.history_frames, "cpu",
                             torch.float32, lengths=lengths)
    assert batch["force_history"].shape[1] == int(lengths.max())
    assert batch["force_history_mask"].sum(1).tolist() == lengths.tolist()
    assert batch["force_history_mask"][:, 0].all()  # valid frames first, padding after
    bench.main(["--quick", "--part", "train", "--rows", "gru", "--drawn-histories"])
    text = capsys.readouterr().out
    assert f"histories drawn as training's (valid frames mean {float(lengths.float().mean()):.0f}" in text
    assert [r[0] for r in _table_rows(text, "| memory |")] == ["none", "gru"]


def test_items_per_history_share_a_pre_pad_and_hold_prefixes_of_one_history(restore_threads, capsys):
    bench = load_bench()
    sizes = bench.Sizes.quick()
    sizes.drawn_histories, sizes.items_per_history = True, 2
    lengths, groups = sizes.history_lengths(), sizes.history_groups()
    assert groups.tolist() == [0, 0]  # the quick batch of 2: one history
    cfg = bench.policy_config("gru", "lowdim", sizes)
    batch = bench.make_batch(sizes.batch, cfg, bench.backbone_preset("sim"), sizes.history_frames, "cpu",
                             torch.float32, lengths=lengths, groups=groups)
    shorter = int(lengths.min())
    assert torch.equal(batch["force_history"][0, :shorter], batch["force_history"][1, :shorter])
    assert torch.equal(batch["history_group"], groups)
    bench.main(["--quick", "--part", "train", "--rows", "gru", "qformer", "--drawn-histories", "--items-per-history",
                "2", "--memory-set", "gru_frames_per_step=3", "qformer_frames_per_token=3"])
    text = capsys.readouterr().out
    assert "2 item(s) per history), memory settings {'gru_frames_per_step': 3, 'qformer_frames_per_token': 3}" in text
    assert [r[0] for r in _table_rows(text, "| memory |")] == ["none", "gru", "qformer"]
    with pytest.raises(SystemExit, match="KEY one of"):
        bench.main(["--quick", "--part", "train", "--memory-set", "gru_frames=3"])
    with pytest.raises(SystemExit, match="needs --drawn-histories"):
        bench.main(["--quick", "--part", "train", "--items-per-history", "2"])
