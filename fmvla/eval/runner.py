"""Roll a Stage-2 checkpoint out in its task env with the paper's protocol (Appendix A.2) and score it.

    evaluate("outputs/.../checkpoints/best.ckpt", out_dir="outputs/.../eval")

18 trials per task by default (the task config's `eval.trials`: buttons/wipe 6 per N in {1, 2, 3},
cups 9 with the block under the front cup (target 0) + 9 under the back (target 1)), on seeds disjoint
from every demo seed. Success and the failure reason are the env's ground truth (`env.outcome`:
undercount, overcount, timeout, ...). Trials run in spawned worker processes (robosuite's OpenGL state
must not cross a fork), each loading the policy and building its env once. A policy that raises or
emits a bad chunk fails its trial ("policy_error: ..."), a dying worker fails the trial it held
("worker_crash: ..."): the evaluation itself always finishes.

Outputs in `out_dir`: trials.jsonl (one line per finished trial, appended as trials finish),
metrics.json (the aggregate, read by fmvla.eval.table), videos/*.mp4 of the head camera and
plots/*.png of the right-wrist force with the memory events, for the first `videos` trials.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import time
from collections import Counter, deque
from multiprocessing.connection import wait
from pathlib import Path

import numpy as np
import torch
from torchmetrics import Metric
from torchmetrics.aggregation import MeanMetric, SumMetric
from tqdm.auto import tqdm

from fmvla.policy.ensemble import check_decay
from fmvla.shapes import ACTION_DIM
from fmvla.utils import atomic_path, exit_on_interrupt, exit_with_parent, write_json_atomic

DEMO_SEED_LIMIT = 1_000_000  # demo seeds count up from 0; evaluation seeds start here unless the data says otherwise
# in-training evaluations (callbacks=eval) pick the checkpoint: they roll out seeds from here, disjoint from the
# protocol's test seeds (task eval.seed_start, 1000000 and up), so the reported trials never chose the checkpoint
SELECTION_SEED_START = 1_500_000
VIDEO_CAMERA = "head"
VIDEO_SIZE = 128  # px; lowdim policies render no camera themselves, so videos need not be as small as rgb inputs
# compile=auto compiles from this many trials per worker: compiling costs about what one or two trials save
# (experiments/README.md, "Compiled denoising steps")
AUTO_COMPILE_TRIALS = 4
METRICS_FILE, TRIALS_FILE = "metrics.json", "trials.jsonl"


# ----------------------------------------------------------------------------- the trial plan
def normalize_trials(trials) -> dict[int, int]:
    """{target: count} with int keys (YAML and Hydra overrides may give strings or DictConfigs)."""
    out = {int(k): int(v) for k, v in dict(trials).items()}
    bad = {k: v for k, v in out.items() if v < 0}
    if bad or not sum(out.values()):
        raise ValueError(f"trials: need non-negative counts with at least one trial, got {out}")
    return out


def plan_trials(trials: dict[int, int], seed_start: int, videos: int) -> list[dict]:
    """Targets interleaved (1, 2, 3, 1, ...) so the first trials, the ones with videos, cover every target."""
    left, order = dict(trials), []
    while any(left.values()):
        for target in sorted(left):
            if left[target]:
                order.append(target)
                left[target] -= 1
    return [{"index": i, "seed": seed_start + i, "target": t, "video": i < videos} for i, t in enumerate(order)]


def _dataset_seeds(files) -> set[int] | None:
    """The demo seeds stored in the training datasets; None when any file cannot be read here."""
    import h5py

    if not files:
        return None
    seeds: set[int] = set()
    for path in files:
        if not Path(path).is_file():
            return None
        with h5py.File(path, "r") as f:
            data = f["data"]
            if "seeds" in data.attrs:
                seeds.update(int(s) for s in json.loads(data.attrs["seeds"]))
            else:
                seeds.update(int(data[k].attrs["seed"]) for k in data if k.startswith("demo_"))
    return seeds


def check_seeds_disjoint(seeds: list[int], data_files) -> None:
    """Evaluating on a demo's seed would replay a training layout: refuse it."""
    demo = _dataset_seeds(data_files)
    if demo is None:
        if min(seeds) < DEMO_SEED_LIMIT:
            raise ValueError(f"seed_start={min(seeds)}: the training data is not readable here to check the demo "
                             f"seeds, so evaluation seeds must start at >= {DEMO_SEED_LIMIT}")
        return
    shared = sorted(demo.intersection(seeds))
    if shared:
        raise ValueError(f"evaluation seeds {shared[:5]}... are demo seeds of the training data; "
                         f"use a seed_start past them (the task configs use {DEMO_SEED_LIMIT})")


# ----------------------------------------------------------------------------- checkpoint facts
def checkpoint_meta(path) -> dict:
    """The checkpoint's policy metadata (run config, data meta) without materialising its weights."""
    from fmvla.policy.checkpoint import CHECKPOINT_KEY

    ckpt = torch.load(path, map_location="cpu", weights_only=False, mmap=True)
    return ckpt.get(CHECKPOINT_KEY) or {}


def run_name(meta: dict) -> str | None:
    return (meta.get("run_config") or {}).get("name")


def task_protocol(policy) -> tuple[dict, dict]:
    """(env kwargs, eval protocol) of the task the policy was trained on; the repo's task config fills gaps."""
    from omegaconf import OmegaConf

    from fmvla.config import task_config

    own = policy.task_config
    if own.get("env") and own.get("eval"):
        return dict(own["env"]), dict(own["eval"])
    cfg = OmegaConf.to_container(task_config(policy.task), resolve=True)
    return dict(own.get("env") or cfg["env"]), dict(own.get("eval") or cfg["eval"])


def eval_env_kwargs(policy, env_kwargs: dict, videos: int, max_episode_s: float | None) -> dict:
    """Render only what is needed: the policy's cameras (rgb), the head camera only when videos are asked for."""
    rgb = policy.cfg.obs == "rgb"
    kwargs = dict(env_kwargs, cameras=list(policy.cfg.cameras) if rgb else [], render=rgb or videos > 0)
    # rgb: the vision tower takes exactly the training image size (videos then show what the policy saw)
    size = int(policy.model.backbone_cfg.vision.image_size) if rgb else VIDEO_SIZE
    if kwargs["render"]:
        kwargs.update(camera_height=size, camera_width=size)
    if max_episode_s is not None:
        kwargs["horizon_s"] = float(max_episode_s)
    return kwargs


def _facts(checkpoint: Path) -> dict:
    """Everything the parent needs from the policy, read once on the CPU (also validates the checkpoint)."""
    from fmvla.policy.runtime import load_policy

    policy = load_policy(checkpoint, "cpu")
    env_kwargs, protocol = task_protocol(policy)
    memory = policy.model.memory
    return {"policy": policy, "task": policy.task, "env_kwargs": env_kwargs, "protocol": protocol,
            "horizon": int(policy.cfg.horizon), "memory": policy.cfg.memory.name,
            "row": policy.run_config.get("row") or policy.cfg.memory.row or policy.cfg.memory.name,
            "num_memory_tokens": int(getattr(memory, "num_tokens", 0)) if memory is not None else 0,
            "data_files": policy.meta["data_meta"].get("files")}


# ----------------------------------------------------------------------------- one trial (worker side)
def _short(e: BaseException, limit: int = 160) -> str:
    msg = f"{type(e).__name__}: {e}".replace("\n", " ")
    return msg if len(msg) <= limit else msg[: limit - 3] + "..."


def check_chunk(chunk, horizon: int) -> np.ndarray:
    chunk = np.asarray(chunk, dtype=np.float64)
    if chunk.shape != (horizon, ACTION_DIM):
        raise ValueError(f"action chunk of shape {chunk.shape}, expected ({horizon}, {ACTION_DIM})")
    if not np.isfinite(chunk).all():
        raise ValueError("non-finite values (NaN/inf) in the action chunk")
    return chunk


class PolicyError(RuntimeError):
    """Anything the policy did wrong; the env is fine."""


def _policy_call(fn, *args):
    try:
        return fn(*args)
    except Exception as e:
        raise PolicyError(_short(e)) from e


def _video_frame(env, obs: dict) -> np.ndarray:
    """The head camera: taken from the obs when the policy sees it (rgb), else rendered for the video only."""
    frame = obs.get(f"{VIDEO_CAMERA}_rgb")
    return frame if frame is not None else env.render_view(VIDEO_CAMERA)


def _episode(policy, env, job: dict, execute_steps: int, horizon: int, frames: list | None) -> None:
    """Act with chunked execution until the env ends the episode; every step's obs reaches the policy once."""
    obs = env.reset(seed=job["seed"], target=job["target"])
    _policy_call(policy.reset, job["seed"])  # the flow's noise from the trial's seed: a trial replays alone
    if frames is not None:
        frames.append(_video_frame(env, obs))
    done = False
    while not done:
        chunk = _policy_call(lambda o: check_chunk(policy.act(o), horizon), obs)
        for k, row in enumerate(chunk[:execute_steps]):
            obs, _, done, _ = env.step(_policy_call(policy.env_action, row, obs))
            if frames is not None:
                frames.append(_video_frame(env, obs))
            if done:
                break
            if k < execute_steps - 1:  # the last obs of a chunk goes in through the next act()
                _policy_call(policy.observe, obs)


def _init_eval_worker(checkpoint: str, device: str, task: str, env_kwargs: dict, settings: dict) -> dict:
    # one torch thread per worker: parallelism is across workers, and spare threads only spin-wait (a 2-thread
    # tiny policy on a busy 2-core machine measured 15x slower per chunk than a 1-thread one)
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)  # subnormals are slow on CPU (fmvla.training) and change no rollout
    from fmvla.tasks.registry import make_env

    if settings.get("policy_server"):  # the same trials, with the policy behind a server (one connection each)
        from fmvla.serve.client import RemotePolicy

        policy = RemotePolicy(settings["policy_server"])
    else:
        from fmvla.policy.runtime import load_policy

        policy = load_policy(checkpoint, device, settings.get("temporal_ensemble"), settings.get("hold_latch_mm"),
                             settings.get("sample_temperature", 1.0), settings.get("gripper_temperature"),
                             settings.get("gripper_hold_s"), settings.get("unstick_s"))
        if settings.get("compile"):
            policy.model.compile_for_inference()
    return {"policy": policy, "env": make_env(task, **env_kwargs), "task": task, "env_kwargs": env_kwargs, **settings}


def _run_eval_trial(state: dict, job: dict) -> dict:
    start = time.monotonic()
    env, frames = state["env"], [] if job["video"] else None
    error = None
    try:
        _episode(state["policy"], env, job, state["execute_steps"], state["horizon"], frames)
    except PolicyError as e:
        error = f"policy_error: {e}"
    except Exception as e:  # the env itself broke: rebuild it for the next trial
        state["env"] = _rebuild_env(state)
        return _failed_record(job, f"env_error: {_short(e)}", time.monotonic() - start)
    success, reason = env.outcome if env.outcome else (False, "not finished")
    success = bool(success) and error is None
    record = {**_job_fields(job), "success": success, "reason": error or reason,
              "detail": None if success else env.failure_detail(),
              "events": {k: int(v) for k, v in env.task_event_counts().items()},
              "duration_s": float(env.episode_time), "steps": int(env.timestep), "instruction": env.instruction,
              "longest_still_s": float(env.longest_still_s), **env.trial_counts(),
              "video": None, "wrench_plot": None}
    # chunk_dual's relative share, hold_latch_mm's latched one, gripper_hold_s's replaced gripper commands,
    # unstick_s's re-plans out of a stall
    for key in ("hold_fraction", "latched_fraction", "gripper_held_fraction", "unstuck_fraction"):
        value = getattr(state["policy"], key, None)
        if value is not None:
            record[key] = float(value)
    if job["video"]:
        record.update(_write_media(env, state, job, frames, record))
    record["wall_s"] = time.monotonic() - start
    return record


def _rebuild_env(state: dict):
    from fmvla.tasks.registry import make_env

    try:
        state["env"].close()
    except Exception:  # closing a broken env may fail too; the new one is what matters
        pass
    return make_env(state["task"], **state["env_kwargs"])


def _job_fields(job: dict) -> dict:
    return {"index": job["index"], "seed": job["seed"], "target": job["target"]}


# ----------------------------------------------------------------------------- media (worker side)
def _media_name(job: dict) -> str:
    return f"trial{job['index']:03d}_seed{job['seed']}_target{job['target']}"


def write_video(frames: list, path: Path, fps: float) -> Path:
    """MP4 through imageio-ffmpeg; GIF where no ffmpeg backend is installed. Written to a temp file + renamed."""
    import imageio.v2 as imageio

    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        path = path.with_suffix(".gif")
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        if path.suffix == ".mp4":  # macro_block_size=1: small camera frames are not resized to multiples of 16
            with imageio.get_writer(tmp, fps=fps, macro_block_size=1, codec="libx264", quality=7) as writer:
                for frame in frames:
                    writer.append_data(frame)
        else:
            imageio.mimsave(tmp, frames, duration=1.0 / fps, loop=0)
    return path


def plot_trial_wrench(env, task: str, path: Path, title: str) -> Path:
    """Right-wrist force over the episode with the task's memory events (clicks, rounds, lifts) marked."""
    from matplotlib.figure import Figure

    from fmvla.tasks.registry import MEMORY_EVENT
    from fmvla.viz.wrench_plot import draw_events

    force, times = env.wrench_history("right")[:, :3], env.wrench_times()
    event = MEMORY_EVENT.get(task)
    events = {event: env.event_times().get(event, [])} if event else {}
    fig = Figure(figsize=(9, 3.5), layout="constrained")
    ax = fig.subplots()
    for i, axis in enumerate("xyz"):
        ax.plot(times, force[:, i], lw=0.8, label=f"F{axis}")
    draw_events(ax, events, label=True)
    ax.set(xlabel="time [s]", ylabel="right wrist force [N]", title=title)
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    return path


def _write_media(env, state: dict, job: dict, frames: list, record: dict) -> dict:
    out, name = Path(state["out_dir"]), _media_name(job)
    outcome = "success" if record["success"] else record["reason"]
    title = f"{record['instruction']} | seed {job['seed']} | {outcome}"[:110]
    media = {}
    try:
        video = write_video(frames, out / "videos" / f"{name}.mp4", env.control_freq)
        media["video"] = str(video.relative_to(out))
        media["wrench_plot"] = str(plot_trial_wrench(env, state["task"], out / "plots" / f"{name}.png",
                                                     title).relative_to(out))
    except Exception as e:  # media are a by-product: never fail a trial over them
        media["media_error"] = _short(e)
    return media


# ----------------------------------------------------------------------------- the worker pool
def _worker_main(conn, init_fn, init_args, run_fn) -> None:
    """Worker loop: init once, then run each job the parent sends (None: stop)."""
    exit_with_parent()  # also mid-trial, not only when blocked on the pipe
    exit_on_interrupt()
    try:
        state, init_error = init_fn(*init_args), None
    except Exception as e:
        state, init_error = None, f"worker_error: {_short(e)}"
    while True:
        try:
            job = conn.recv()
        except EOFError:  # the parent is gone
            return
        if job is None:
            return
        conn.send(("init_error", init_error) if init_error else ("ok", run_fn(state, job)))


class _Slot:
    """One worker process and the job it holds: the parent always knows which trial a dead worker had."""

    def __init__(self, ctx, init_fn, init_args, run_fn):
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_worker_main, args=(child, init_fn, init_args, run_fn), daemon=True)
        self.process.start()
        child.close()
        self.job = None

    def give(self, job) -> None:
        self.job, self.since = job, time.monotonic()
        self.conn.send(job)

    def reply(self):
        """('ok', result) or ('init_error', reason) when a reply is waiting, ('crash', reason) when the worker died."""
        if self.conn.poll():
            try:
                return self.conn.recv()
            except (EOFError, OSError):
                pass
        if self.process.is_alive():
            return None
        self.process.join()
        return "crash", f"worker_crash: exit code {self.process.exitcode}"

    def stop(self, timeout: float = 10.0) -> None:
        try:
            self.conn.send(None)
        except (BrokenPipeError, OSError):
            pass
        self.process.join(timeout)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(5)
        self.conn.close()


def run_pool(jobs: list, workers: int, init_fn, init_args: tuple, run_fn, on_done) -> None:
    """Run `run_fn(state, job)` for every job in spawned workers; `on_done(job, status, result_or_reason, wall_s)`
    is called in the parent as each finishes (status: ok, fail, crash). A crashed worker is replaced."""
    ctx = mp.get_context("spawn")
    pending = deque(jobs)
    slots = [_Slot(ctx, init_fn, init_args, run_fn) for _ in range(min(workers, len(jobs)))]
    try:
        for slot in slots:
            slot.give(pending.popleft())
        while any(s.job is not None for s in slots):
            busy = [s for s in slots if s.job is not None]
            wait([s.conn for s in busy] + [s.process.sentinel for s in busy], timeout=5.0)
            for slot in busy:
                reply = slot.reply()
                if reply is None:
                    continue
                if reply[0] == "init_error":  # e.g. the env cannot be built: no trial can run, so none is counted
                    raise RuntimeError(f"evaluation: a worker could not start: {reply[1]}")
                job, slot.job = slot.job, None
                on_done(job, *reply, time.monotonic() - slot.since)
                if reply[0] == "crash":  # a fresh worker takes the dead one's place
                    slot.stop(0)
                    fresh = _Slot(ctx, init_fn, init_args, run_fn)
                    slots[slots.index(slot)], slot = fresh, fresh
                if pending:
                    slot.give(pending.popleft())
    finally:
        for slot in slots:
            slot.stop()


# ----------------------------------------------------------------------------- aggregation
class SuccessRate(Metric):
    """Successes / trials (summed across processes if it is ever synced)."""

    full_state_update = False

    def __init__(self):
        super().__init__()
        self.add_state("successes", torch.tensor(0.0), dist_reduce_fx="sum")
        self.add_state("trials", torch.tensor(0.0), dist_reduce_fx="sum")

    def update(self, success: torch.Tensor) -> None:
        success = torch.as_tensor(success, dtype=torch.float32).flatten()
        self.successes += success.sum()
        self.trials += success.numel()

    def compute(self) -> torch.Tensor:
        return self.successes / self.trials.clamp(min=1.0)


def _rate_entry(metric: SuccessRate) -> dict:
    return {"trials": int(metric.trials), "successes": int(metric.successes),
            "success_rate": float(metric.compute())}


def aggregate(records: list[dict], *, task: str, row: str, memory: str, checkpoint: str, num_memory_tokens: int,
              execute_steps: int, compiled_policy: bool = False, temporal_ensemble: float | None = None,
              hold_latch_mm: float | None = None, sample_temperature: float = 1.0,
              gripper_temperature: float | None = None, gripper_hold_s: float | None = None,
              unstick_s: float | None = None) -> dict:
    """The metrics.json schema fmvla.eval.table reads."""
    overall, by_target, seconds, total = SuccessRate(), {}, MeanMetric(), SumMetric()
    for r in sorted(records, key=lambda r: r["index"]):
        ok = torch.tensor([float(r["success"])])
        overall.update(ok)
        by_target.setdefault(int(r["target"]), SuccessRate()).update(ok)
        seconds.update(float(r["duration_s"]))
        total.update(1.0)
    reasons = Counter(r["reason"] or "failed" for r in records if not r["success"])
    # how far the trials got: on the grasping tasks most failures share one reason (timeout)
    details = Counter(r["detail"] for r in records if not r["success"] and r.get("detail"))
    reached = Counter(name for r in records for name, n in (r.get("events") or {}).items() if n > 0)
    mean_s = float(seconds.compute()) if records else 0.0
    return {"task": task, "row": row, "memory": memory, "trials": int(total.compute()) if records else 0,
            "successes": int(overall.successes), "success_rate": float(overall.compute()),
            "by_target": {str(t): _rate_entry(m) for t, m in sorted(by_target.items())},
            "failure_reasons": dict(sorted(reasons.items())), "failure_details": dict(sorted(details.items())),
            "events_reached": dict(sorted(reached.items())), "checkpoint": checkpoint,
            "num_memory_tokens": int(num_memory_tokens), "execute_steps": int(execute_steps),
            "mean_episode_s": mean_s if math.isfinite(mean_s) else 0.0,
            "compiled_policy": bool(compiled_policy),  # the trials' wall times depend on it
            "temporal_ensemble": temporal_ensemble, "hold_latch_mm": hold_latch_mm,
            "sample_temperature": float(sample_temperature), "gripper_temperature": gripper_temperature,
            "gripper_hold_s": gripper_hold_s, "unstick_s": unstick_s,
            "noise_per_trial_seed": True}  # the flow noise of each trial seeded from its seed (fmvla.policy.noise_seed)


# ----------------------------------------------------------------------------- files
def append_jsonl(path: Path, record: dict) -> None:
    with open(path, "a") as fh:  # one line per write + fsync: a crash keeps every finished trial
        fh.write(json.dumps(record) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def _failed_record(job: dict, reason: str, wall_s: float) -> dict:
    return {**_job_fields(job), "success": False, "reason": reason, "detail": None, "events": {}, "duration_s": 0.0,
            "longest_still_s": 0.0, "steps": 0, "instruction": None, "video": None, "wrench_plot": None, "wall_s": wall_s}


# ----------------------------------------------------------------------------- the entry
def _validate(execute_steps: int, horizon: int, workers: int, videos: int) -> None:
    if not 1 <= execute_steps <= horizon:
        raise ValueError(f"execute_steps={execute_steps}: must be in [1, {horizon}] (the policy's chunk length)")
    if workers < 1 or videos < 0:
        raise ValueError(f"workers={workers} must be >= 1 and videos={videos} >= 0")


def _check_targets(task: str, env_kwargs: dict, trials: dict[int, int]) -> None:
    from fmvla.tasks.registry import env_class

    valid = set(int(t) for t in env_kwargs.get("targets") or env_class(task).targets)
    if set(trials) - valid:
        raise ValueError(f"trials: targets {sorted(set(trials) - valid)} not valid for task {task}; "
                         f"valid: {sorted(valid)}")


def compile_policy(compile: bool | str, trials: int, workers: int, policy_server: str | None) -> bool:
    """Whether the workers compile the policy's denoising step: `compile` true / false, or auto, which compiles
    when each worker has at least AUTO_COMPILE_TRIALS trials to pay the compilation back (a quick check with
    one or two trials starts sooner eager). A policy behind a server is the server's business."""
    if compile not in (True, False, "auto"):
        raise ValueError(f"compile={compile!r}: expected true, false or auto")
    if policy_server:
        return False
    from fmvla.policy.model import can_compile

    wanted = compile is True or (compile == "auto" and trials / max(min(workers, trials), 1) >= AUTO_COMPILE_TRIALS)
    return wanted and can_compile(f"compile={compile}")


def evaluate(checkpoint, *, out_dir, trials: dict | None = None, seed_start: int | None = None,
             execute_steps: int = 10, workers: int = 2, videos: int = 3, max_episode_s: float | None = None,
             device: str = "cpu", progress: bool = True, policy_server: str | None = None,
             compile: bool | str = "auto", temporal_ensemble: float | None = None,
             hold_latch_mm: float | None = None, sample_temperature: float = 1.0,
             gripper_temperature: float | None = None, gripper_hold_s: float | None = None,
             unstick_s: float | None = None) -> dict:
    """Evaluate a Stage-2 checkpoint; returns (and writes to out_dir/metrics.json) the aggregate metrics.
    `policy_server` (ws://host:port, serving this checkpoint): the trials' actions come over the network.
    `compile` (true | false | auto): run the denoising step through torch.compile in the workers.
    `temporal_ensemble` (null | m): execute each step's mean over the chunks predicted for it (fmvla.policy.ensemble).
    `hold_latch_mm` (null | mm; goal-chunk policies): a chunk whose goals move less than this starts at the last
    commanded goal (fmvla.policy.runtime.Policy).
    `sample_temperature` (>= 0): the scale of the flow's starting noise (1: as trained, 0: deterministic chunks);
    `gripper_temperature` (null | >= 0): that scale on the gripper channels alone (null: sample_temperature).
    `gripper_hold_s` (null | s > 0): a gripper keeps an executed change of its open/close command this long
    (fmvla.policy.gripper_hold).
    `unstick_s` (null | s > 0): once both hands have held still this long, re-plans sample at temperature 1
    until they move (fmvla.policy.stall)."""
    from fmvla.policy.gripper_hold import check_gripper_hold
    from fmvla.policy.runtime import check_temperature
    from fmvla.policy.stall import check_unstick

    checkpoint = Path(checkpoint).resolve()
    sample_temperature = check_temperature(sample_temperature)
    gripper_temperature = check_temperature(gripper_temperature, "gripper_temperature", none_ok=True)
    if (sample_temperature != 1.0 or gripper_temperature is not None) and policy_server:
        raise ValueError("sample_temperature / gripper_temperature with policy_server: the server samples the "
                         "chunks; start it with `fmvla serve ckpt=... sample_temperature=... gripper_temperature=...` "
                         "and leave them 1 / null here")
    gripper_hold_s = check_gripper_hold(gripper_hold_s)
    if gripper_hold_s is not None and policy_server:
        raise ValueError("gripper_hold_s with policy_server: the hold acts on the chunks as they execute here; "
                         "evaluate gripper_hold_s in process (policy_server=null)")
    unstick_s = check_unstick(unstick_s)
    if unstick_s is not None and policy_server:
        raise ValueError("unstick_s with policy_server: the server samples the chunks; evaluate unstick_s in "
                         "process (policy_server=null)")
    facts = _facts(checkpoint)
    trials = normalize_trials(trials if trials is not None else facts["protocol"]["trials"])
    seed_start = int(seed_start if seed_start is not None else facts["protocol"].get("seed_start", DEMO_SEED_LIMIT))
    _validate(int(execute_steps), facts["horizon"], int(workers), int(videos))
    temporal_ensemble = check_decay(temporal_ensemble)
    if temporal_ensemble is not None and policy_server:
        raise ValueError("temporal_ensemble with policy_server: the server ensembles its replies; start it with "
                         f"`fmvla serve ckpt=... temporal_ensemble={temporal_ensemble}` and leave it null here")
    if hold_latch_mm is not None and policy_server:
        raise ValueError("hold_latch_mm with policy_server: the served policy picks its chunks' origins; "
                         "evaluate hold_latch_mm in process (policy_server=null)")
    if hold_latch_mm is not None:  # refused here, not in every worker
        from fmvla.policy.runtime import check_hold_latch

        check_hold_latch(hold_latch_mm, facts["policy"].action_repr, temporal_ensemble)
        hold_latch_mm = float(hold_latch_mm)
    _check_targets(facts["task"], facts["env_kwargs"], trials)
    jobs = plan_trials(trials, seed_start, int(videos))
    compiled = compile_policy(compile, len(jobs), int(workers), policy_server)
    check_seeds_disjoint([j["seed"] for j in jobs], facts["data_files"])
    env_kwargs = eval_env_kwargs(facts.pop("policy"), facts["env_kwargs"], int(videos), max_episode_s)

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    trials_path = out_dir / TRIALS_FILE
    trials_path.unlink(missing_ok=True)  # a fresh evaluation: older lines would mix two runs
    (out_dir / METRICS_FILE).unlink(missing_ok=True)
    settings = {"execute_steps": int(execute_steps), "horizon": facts["horizon"], "out_dir": str(out_dir),
                "policy_server": policy_server, "compile": compiled, "temporal_ensemble": temporal_ensemble,
                "hold_latch_mm": hold_latch_mm, "sample_temperature": sample_temperature,
                "gripper_temperature": gripper_temperature, "gripper_hold_s": gripper_hold_s, "unstick_s": unstick_s}
    records = _run_trials(jobs, int(workers), (str(checkpoint), device, facts["task"], env_kwargs, settings),
                          trials_path, progress, facts["task"])
    metrics = aggregate(records, task=facts["task"], row=facts["row"], memory=facts["memory"],
                        checkpoint=str(checkpoint), num_memory_tokens=facts["num_memory_tokens"],
                        execute_steps=int(execute_steps), compiled_policy=compiled,
                        temporal_ensemble=temporal_ensemble, hold_latch_mm=hold_latch_mm,
                        sample_temperature=sample_temperature, gripper_temperature=gripper_temperature,
                        gripper_hold_s=gripper_hold_s, unstick_s=unstick_s)
    write_json_atomic(out_dir / METRICS_FILE, metrics, indent=2)
    return metrics


def _run_trials(jobs, workers, init_args, trials_path: Path, progress: bool, task: str) -> list[dict]:
    records = []
    bar = tqdm(total=len(jobs), desc=f"evaluate {task}", unit="trial", disable=not progress, dynamic_ncols=True)

    def on_done(job, status, payload, wall_s):
        record = payload if status == "ok" else _failed_record(job, payload, wall_s)
        records.append(record)
        append_jsonl(trials_path, record)
        bar.update(1)
        bar.set_postfix(success=sum(r["success"] for r in records))

    try:
        run_pool(jobs, workers, _init_eval_worker, init_args, _run_eval_trial, on_done)
    finally:
        bar.close()
    return sorted(records, key=lambda r: r["index"])


def summary_table(metrics: dict) -> str:
    """A short text table: overall and per-target success, failure reasons."""
    head = f"{metrics['task']} | {metrics['row']} (memory {metrics['memory']}, {metrics['num_memory_tokens']} tokens)"
    lines = [head, f"{'target':>8} {'success':>9} {'rate':>7}"]
    for target, entry in metrics["by_target"].items():
        lines.append(f"{target:>8} {entry['successes']:>4}/{entry['trials']:<4} {100 * entry['success_rate']:>6.1f}%")
    lines.append(f"{'all':>8} {metrics['successes']:>4}/{metrics['trials']:<4} {100 * metrics['success_rate']:>6.1f}%")
    reasons = ", ".join(f"{k}: {v}" for k, v in metrics["failure_reasons"].items()) or "none"
    lines.append(f"failures: {reasons}; mean episode {metrics['mean_episode_s']:.1f} s")
    if metrics.get("failure_details"):
        lines.append("failure details: " + ", ".join(f"{k}: {v}" for k, v in metrics["failure_details"].items()))
    if metrics.get("events_reached"):  # absent from metrics.json files written before it
        lines.append("trials with at least one: " + ", ".join(f"{k} {v}" for k, v in metrics["events_reached"].items()))
    return "\n".join(lines)
