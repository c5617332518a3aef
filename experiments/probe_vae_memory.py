"""Does the Force-VAE latent carry the memory? A linear probe on frozen posterior means.

It probes a State-VAE (joint-state stream) the same way: how much of the count the joint history holds.

On held-out episodes (the files' mask/valid: never seen in Stage-1 training), cut every episode every
`--stride-s` seconds, encode the history up to the cut with the checkpoint's frozen encoder, and fit a
multinomial logistic-regression probe that predicts the number of memory events so far (clicks for
buttons, rounds for wipe, cup lifts for cups). Accuracy is 5-fold cross-validated over EPISODES (no
episode is in both the probe's train and test part), averaged over 10 random splits of the episodes: with ~35
held-out episodes one split moves the length baseline by up to 12 points (experiments/README.md, session 46),
so the VAE is compared with it per split (a paired difference). `--folds 2 --repeats 1`: the probe before.
Baselines, same probe and folds:
  length   the history length alone (frames, and its log): what a length-leaking encoder could use
  vae+len  the Force-VAE latent plus the length: does the latent add anything beyond elapsed time?
  random   a randomly initialised encoder of the same architecture and normaliser
  majority always the most frequent count
It also scores whether the decoder draws the contacts (fmvla.lit.recon_metrics): the share of the
frames around each event that the reconstruction of the whole held-out episode explains.

Wipe and cups have 15 held-out episodes: cross-validated over them, a 768-feature probe overfits (the Force-VAE +
length probe fell 11 points below the length alone; experiments/README.md, session 47). Stage 1 never sees the
counts, so its training episodes can train the probe:
  --fit-split train   one probe fitted on the training episodes, tested on the held-out ones (no test episode
                      seen by the VAE or the probe); spread from bootstrap resamples of the test episodes
  --split train       cross-validation over the training episodes (9x the episodes on wipe and cups)

  python experiments/probe_vae_memory.py --ckpt outputs/vae_stage1_cpu/<run>/checkpoints/last.ckpt
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from fmvla.data.history_dataset import pad_collate  # noqa: E402
from fmvla.data.vla_dataset import frames_at  # noqa: E402
from fmvla.lit.history_datamodule import memory_event_frames  # noqa: E402
from fmvla.lit.recon_metrics import event_recon_scores  # noqa: E402
from fmvla.modules.force_vae import ForceVAE  # noqa: E402
from fmvla.modules.history_encoder import FrozenHistoryEncoder, load_history_encoder  # noqa: E402
from fmvla.tasks.registry import MEMORY_EVENT  # noqa: E402


def probe_samples(enc: FrozenHistoryEncoder, files, split: str, stride_s: float):
    """(processed prefix list, events-so-far labels, episode ids, task names) over every cut."""
    p = enc.pipeline
    prefixes, labels, episodes, tasks = [], [], [], []
    for path in files:
        with h5py.File(path, "r") as f:
            task = str(f["data"].attrs["task"])
            control = float(f["data"].attrs["control_freq"])
            event = MEMORY_EVENT[task]
            for demo in (d.decode() for d in f[f"mask/{split}"][()]):
                g = f["data"][demo]
                raw, newest = raw_stream(g, p)
                full = enc.process(raw, task)  # causal: a prefix of it = processing the prefix
                counts = g[f"events/{event}"][()]
                n_frames = frames_at(newest, p["in_rate"], p["rate"])
                for t in range(0, len(counts), max(int(round(stride_s * control)), 1)):
                    prefixes.append(full[: n_frames[t]])
                    labels.append(int(counts[t]))
                    episodes.append(f"{path}:{demo}")
                    tasks.append(task)
    return prefixes, np.array(labels), np.array(episodes), np.array(tasks)


def raw_stream(g: h5py.Group, pipeline: dict) -> tuple[np.ndarray, np.ndarray]:
    """The demo's raw stream the encoder reads (the wrist wrench, or the joint state of a State-VAE) and,
    per control step, the index of its newest sample at that observation."""
    if pipeline["stream"] == "wrench":
        return g[f"wrench/{pipeline['arm']}"][()], g["wrench/obs_index"][()]
    if pipeline["stream"] == "joint_state":
        states = g["obs/joint_state"][()]
        return states, np.arange(len(states))
    raise SystemExit(f"unknown stream {pipeline['stream']!r} in the checkpoint's pipeline")


@torch.no_grad()
def contact_scores(enc: FrozenHistoryEncoder, files, split: str) -> dict[str, float]:
    """Per task: event_recon_explained of whole held-out episodes decoded from their posterior means."""
    p, out = enc.pipeline, {}
    for path in files:
        with h5py.File(path, "r") as f:
            task = str(f["data"].attrs["task"])
            examples, recons = [], []
            for demo in (d.decode() for d in f[f"mask/{split}"][()]):
                g = f["data"][demo]
                x = torch.from_numpy(enc.process(raw_stream(g, p)[0], task)).float()[None]
                recons.append(enc.vae.decode(enc.vae.encode(x)[0], torch.arange(x.shape[1])[None])[0].numpy())
                examples.append(SimpleNamespace(frames=x[0].numpy(), event_frames=memory_event_frames(g, task, p["rate"])))
            out[task] = event_recon_scores(examples, recons, p["rate"]).get("event_recon_explained", float("nan"))
    return out


@torch.no_grad()
def encode_all(enc: FrozenHistoryEncoder, prefixes, batch_size: int = 32) -> np.ndarray:
    out = []
    order = np.argsort([len(x) for x in prefixes])  # similar lengths together: less padding
    for i in range(0, len(order), batch_size):
        idx = order[i: i + batch_size]
        frames, mask = pad_collate([torch.from_numpy(prefixes[j]).float() for j in idx])
        out.append((idx, enc.encode_frames(frames, mask).flatten(1).numpy()))
    feats = np.zeros((len(prefixes), out[0][1].shape[1]))
    for idx, f in out:
        feats[idx] = f
    return feats


def fit_logistic(x: np.ndarray, y: np.ndarray, classes: int, l2: float = 1e-2, iters: int = 300):
    """Multinomial logistic regression on standardised features (full-batch L-BFGS)."""
    mean, std = x.mean(0), x.std(0) + 1e-6
    xt = torch.tensor((x - mean) / std, dtype=torch.float64)
    yt = torch.tensor(y)
    w = torch.zeros(x.shape[1], classes, dtype=torch.float64, requires_grad=True)
    b = torch.zeros(classes, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=iters, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.cross_entropy(xt @ w + b, yt) + l2 * w.pow(2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return lambda z: ((torch.tensor((z - mean) / std) @ w + b).argmax(1)).numpy()


def cross_validated_predictions(x, y, episodes, folds: int = 5, seed: int = 0) -> np.ndarray:
    """Each cut's predicted count from the probe fitted on the other folds' episodes."""
    unique = np.unique(episodes)
    rng = np.random.default_rng(seed)
    fold_of = dict(zip(rng.permutation(unique), np.arange(len(unique)) % folds))
    fold = np.array([fold_of[e] for e in episodes])
    classes = int(y.max()) + 1
    predicted = np.zeros_like(y)
    for k in range(folds):
        train, test = fold != k, fold == k
        if test.any():
            predicted[test] = fit_logistic(x[train], y[train], classes)(x[test])
    return predicted


def accuracy_per_count(predicted: np.ndarray, y: np.ndarray) -> dict[int, float]:
    """Per true count so far: the share of its cuts the probe got right (where a policy must tell 1 from 2)."""
    return {int(c): float((predicted[y == c] == c).mean()) for c in np.unique(y)}


def length_features(prefixes) -> np.ndarray:
    n = np.array([len(x) for x in prefixes], dtype=float)
    return np.stack([n, np.log(n)], axis=1)


def random_encoder_like(enc: FrozenHistoryEncoder, seed: int) -> FrozenHistoryEncoder:
    torch.manual_seed(seed)
    return FrozenHistoryEncoder(ForceVAE(enc.vae.cfg), enc.pipeline, "random")


def bootstrap_accuracies(correct: np.ndarray, episodes: np.ndarray, repeats: int, seed: int) -> list[float]:
    """Accuracy over `repeats` resamples (with replacement) of the test episodes, seeds seed .. seed + repeats - 1:
    the same draws for every feature set, so differences between them are paired."""
    unique = np.unique(episodes)
    cuts = {e: np.flatnonzero(episodes == e) for e in unique}
    out = []
    for r in range(repeats):
        drawn = np.random.default_rng(seed + r).choice(unique, size=len(unique), replace=True)
        out.append(float(correct[np.concatenate([cuts[e] for e in drawn])].mean()))
    return out


def features(enc: FrozenHistoryEncoder, prefixes, seed: int) -> dict[str, np.ndarray]:
    feats = {"force_vae": encode_all(enc, prefixes), "random_encoder": encode_all(random_encoder_like(enc, seed),
                                                                                prefixes),
             "length": length_features(prefixes)}
    feats["force_vae+length"] = np.concatenate([feats["force_vae"], feats["length"]], axis=1)
    return feats


def run(ckpt, files=None, split="valid", stride_s=0.5, seed=0, folds: int = 5, repeats: int = 10,
        fit_split: str | None = None) -> dict:
    """fit_split None: cross-validation over `split`'s episodes. fit_split given: one probe fitted on that split's
    episodes, tested on `split`'s (no episode in both), its spread from bootstrap resamples of the test episodes."""
    if fit_split == split:
        raise ValueError(f"fit_split and split are both {split!r}: the probe would be tested on its training cuts")
    enc = load_history_encoder(ckpt)
    files = files or enc.pipeline["files"]
    prefixes, labels, episodes, tasks = probe_samples(enc, files, split, stride_s)
    feats = features(enc, prefixes, seed)
    if fit_split is not None:
        fit_prefixes, fit_labels, fit_episodes, fit_tasks = probe_samples(enc, files, fit_split, stride_s)
        fit_feats = features(enc, fit_prefixes, seed)
    results = {"checkpoint": str(ckpt), "split": split, "fit_split": fit_split, "stride_s": stride_s,
               "folds": folds, "repeats": repeats, "tasks": {}}
    drawn = contact_scores(enc, files, split)
    for task in sorted(set(tasks)):
        sel = tasks == task
        y, ep = labels[sel], episodes[sel]
        row = {"samples": int(sel.sum()), "episodes": int(len(np.unique(ep))),
               "majority": float(np.bincount(y).max() / len(y)), "contacts_drawn": drawn.get(task, float("nan"))}
        row["per_count"], row["per_repeat"] = {}, {}
        if fit_split is not None:
            fit_sel = fit_tasks == task
            if not fit_sel.any():
                raise ValueError(f"no {fit_split!r} episodes of task {task!r} in {files} to fit the probe on")
            row["fit_episodes"] = int(len(np.unique(fit_episodes[fit_sel])))
            classes = int(max(y.max(), fit_labels[fit_sel].max())) + 1
        for name, x in feats.items():
            if fit_split is None:
                # the same episode splits for every feature set (seed + r), so the differences below are paired
                predicted = [cross_validated_predictions(x[sel], y, ep, folds, seed + r) for r in range(repeats)]
                row["per_repeat"][name] = [float((p == y).mean()) for p in predicted]
                row["per_count"][name] = accuracy_per_count(np.concatenate(predicted), np.tile(y, repeats))
                row[name] = float(np.mean(row["per_repeat"][name]))
            else:  # one probe fitted on every cut of the other split's episodes
                predicted = fit_logistic(fit_feats[name][fit_sel], fit_labels[fit_sel], classes)(x[sel])
                row["per_repeat"][name] = bootstrap_accuracies(predicted == y, ep, repeats, seed)
                row["per_count"][name] = accuracy_per_count(predicted, y)
                row[name] = float((predicted == y).mean())
        row["vs_length"] = {name: paired_difference(row["per_repeat"][name], row["per_repeat"]["length"])
                            for name in ("force_vae", "force_vae+length", "random_encoder")}
        # what training added: an untrained encoder of the same architecture also beats the length on some tasks
        row["vs_random"] = paired_difference(row["per_repeat"]["force_vae"], row["per_repeat"]["random_encoder"])
        results["tasks"][task] = row
    return results


def paired_difference(a, b) -> dict:
    """accuracy a - b over the same splits: mean, standard deviation and the splits where a is ahead."""
    d = np.asarray(a) - np.asarray(b)
    return {"mean": float(d.mean()), "sd": float(d.std(ddof=1)) if len(d) > 1 else 0.0,
            "ahead": int((d > 0).sum()), "repeats": len(d)}


def format_table(results: dict) -> str:
    if results.get("fit_split"):
        head = (f"probe fitted on the {results['fit_split']} episodes, tested on the {results['split']} ones; "
                "Force-VAE - length (- random encoder): paired differences over "
                f"{results['repeats']} bootstrap resamples of the test episodes (mean +- sd, resamples ahead)")
    else:
        head = (f"{results.get('folds', 2)}-fold probe over episodes, mean of {results.get('repeats', 1)} splits; "
                "Force-VAE - length (- random encoder): paired differences over the same splits (mean +- sd, "
                "splits ahead)")
    lines = [head, "",
             "| task | episodes | cuts | Force-VAE probe | history length | Force-VAE + length | random encoder "
             "| majority | contacts drawn | Force-VAE - length | Force-VAE - random |", "| --- |" + " --- |" * 10]

    def diff(d):
        return f"{100 * d['mean']:+.1f} +- {100 * d['sd']:.1f} ({d['ahead']}/{d['repeats']})"

    for task, r in results["tasks"].items():
        lines.append(f"| {task} | {r['episodes']} | {r['samples']} | {100 * r['force_vae']:.1f}% | "
                     f"{100 * r['length']:.1f}% | {100 * r['force_vae+length']:.1f}% | "
                     f"{100 * r['random_encoder']:.1f}% | {100 * r['majority']:.1f}% | "
                     f"{100 * r['contacts_drawn']:.1f}% | {diff(r['vs_length']['force_vae'])} | "
                     f"{diff(r['vs_random'])} |")
    for task, r in results["tasks"].items():
        counts = sorted(r["per_count"]["force_vae"])
        lines += ["", f"{task}: right per true count so far (cuts of each count)", "",
                  "| probe | " + " | ".join(f"{c} so far" for c in counts) + " |",
                  "| --- |" + " --- |" * len(counts)]
        for name in ("force_vae", "length", "force_vae+length"):
            lines.append(f"| {name} | " + " | ".join(f"{100 * r['per_count'][name][c]:.1f}%" for c in counts) + " |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ckpt", required=True, help="Stage-1 checkpoint (train.py +experiment=vae_stage1*)")
    ap.add_argument("--files", nargs="*", help="datasets (default: the files the VAE was trained on)")
    ap.add_argument("--split", default="valid", help="mask/<split> episodes to probe (default: held out; train: Stage 1's own, more of them)")
    ap.add_argument("--stride-s", type=float, default=0.5, help="seconds between cut points")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--folds", type=int, default=5, help="folds over episodes (sessions before 46: 2)")
    ap.add_argument("--repeats", type=int, default=10,
                    help="episode splits averaged, seeds seed .. seed + repeats - 1 (sessions before 46: 1)")
    ap.add_argument("--fit-split", help="fit the probe on these episodes (e.g. train) and test it on --split's: "
                                       "no cross-validation; --repeats bootstrap resamples of the test episodes")
    ap.add_argument("--out", help="also write the results JSON here")
    args = ap.parse_args(argv)
    torch.set_num_threads(max(torch.get_num_threads(), 1))
    results = run(args.ckpt, args.files, args.split, args.stride_s, args.seed, args.folds, args.repeats,
                  args.fit_split)
    print(format_table(results))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
