"""`fmvla` command line: inspect, plot and re-render datasets.

    fmvla inspect data/buttons.hdf5            validate a dataset and print a summary
    fmvla plot data/buttons.hdf5 --demo 3      one demo's wrench with its events, to PNG
    fmvla rerender data/buttons.hdf5 --out data/buttons_128.hdf5 --size 128
    fmvla serve ckpt=outputs/.../best.ckpt port=8000   serve a policy over websockets (openpi's protocol)
    fmvla export-lerobot data/buttons.hdf5 --out data/buttons_lerobot   a LeRobot v3 dataset, wrench kept whole
    fmvla import-lerobot data/buttons_lerobot --out data/buttons_back.hdf5
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from fmvla.data.store import DatasetError


def _inspect(args) -> None:
    from fmvla.data.store import format_summary, validate_dataset

    summary = validate_dataset(args.path)
    print(json.dumps(summary, indent=2, default=str) if args.json else format_summary(summary))


def _plot(args) -> None:
    from fmvla.viz.wrench_plot import plot_demo_wrench

    print(plot_demo_wrench(args.path, args.demo, channel=args.channel, arm=args.arm, out=args.out))


def _rerender(args) -> None:
    from fmvla.data.rerender import rerender_dataset

    height = args.height or args.size
    width = args.width or args.size
    print(rerender_dataset(args.path, args.out, height=height, width=width, cameras=args.cameras,
                           render_geoms=args.geoms))


SERVE_KEYS = {"ckpt": None, "host": "127.0.0.1", "port": "8000", "device": "cpu", "temporal_ensemble": "null",
              "sample_temperature": "1.0", "gripper_temperature": "null"}


def _serve(args) -> None:
    from fmvla.policy.runtime import check_temperature
    from fmvla.serve.server import serve

    opts = dict(SERVE_KEYS)
    for item in args.settings:
        key, sep, value = item.partition("=")
        if not sep or key not in SERVE_KEYS:
            raise ValueError(f"serve: expected key=value with key one of {sorted(SERVE_KEYS)}, got {item!r}")
        opts[key] = value
    if not opts["ckpt"]:
        raise ValueError("serve: ckpt=<Stage-2 checkpoint> is required")
    if not opts["port"].isdigit():
        raise ValueError(f"serve: port={opts['port']!r}: expected an integer")
    try:
        ensemble = None if opts["temporal_ensemble"] == "null" else float(opts["temporal_ensemble"])
    except ValueError:
        raise ValueError(f"serve: temporal_ensemble={opts['temporal_ensemble']!r}: expected null or a number") from None
    temperature = check_temperature(opts["sample_temperature"])
    gripper = opts["gripper_temperature"]
    gripper = check_temperature(None if gripper == "null" else gripper, "gripper_temperature", none_ok=True)
    print(f"serving {opts['ckpt']} on ws://{opts['host']}:{opts['port']} (health: /healthz); Ctrl-C stops", flush=True)
    try:
        serve(opts["ckpt"], host=opts["host"], port=int(opts["port"]), device=opts["device"],
              temporal_ensemble=ensemble, sample_temperature=temperature, gripper_temperature=gripper)
    except KeyboardInterrupt:
        print("stopped")


LEROBOT_COMMANDS = ("export-lerobot", "import-lerobot")
IN_LEROBOT_ENV = "FMVLA_IN_LEROBOT_ENV"  # set in the re-run: it reports a broken LeRobot venv instead of re-running again


def _export_lerobot(args) -> None:
    from fmvla.data.lerobot import export_lerobot

    print(json.dumps(export_lerobot(args.path, args.out, repo_id=args.repo_id, images=args.images,
                                    overwrite=args.overwrite, progress=not args.quiet), indent=2))


def _import_lerobot(args) -> None:
    from fmvla.data.lerobot import import_lerobot

    print(json.dumps(import_lerobot(args.path, args.out, task=args.task, valid_fraction=args.valid_fraction,
                                    overwrite=args.overwrite), indent=2))


def _in_lerobot_env(argv: list[str]) -> int:
    """Run this command in the Python that has LeRobot's dataset code (its torch pins clash with ours)."""
    from fmvla.data.lerobot import lerobot_python
    from fmvla.paths import REPO_ROOT

    python = lerobot_python()
    if not python.is_file():
        print(f"error: {argv[0]} needs LeRobot's dataset code, which is not in this Python nor at {python}: "
              "run `make lerobot-env` (or set FMVLA_LEROBOT_PYTHON)", file=sys.stderr)
        return 2
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO_ROOT), os.environ.get("PYTHONPATH")])),
           "HF_HUB_OFFLINE": "1", IN_LEROBOT_ENV: "1"}
    return subprocess.run([str(python), "-m", "fmvla.cli", *argv], env=env).returncode


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fmvla", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("inspect", help="validate a dataset file and print a summary")
    p.add_argument("path")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_inspect)

    p = sub.add_parser("plot", help="plot one demo's wrench with its ground-truth events")
    p.add_argument("path")
    p.add_argument("--demo", default="0", help="demo index or name (default 0)")
    p.add_argument("--channel", default="fnorm", help="fx fy fz tx ty tz fnorm tnorm (default fnorm)")
    p.add_argument("--arm", default="right", choices=["right", "left"])
    p.add_argument("--out", default=None, help="PNG path (default: next to the dataset)")
    p.set_defaults(func=_plot)

    p = sub.add_parser("rerender", help="render camera images from the stored states at any resolution")
    p.add_argument("path")
    p.add_argument("--out", required=True)
    p.add_argument("--size", type=int, default=64, help="square image size (default 64)")
    p.add_argument("--height", type=int, default=None)
    p.add_argument("--width", type=int, default=None)
    p.add_argument("--cameras", nargs="+", default=None, help="subset of: head right_wrist left_wrist")
    p.add_argument("--geoms", default=None, choices=["visual", "collision"], help="which geoms to render")
    p.set_defaults(func=_rerender)

    p = sub.add_parser("serve", help="serve a Stage-2 checkpoint over websockets (openpi's wire format)")
    p.add_argument("settings", nargs="+", metavar="key=value", help="ckpt=PATH [port=8000] [host=127.0.0.1] [device=cpu] "
                   "[temporal_ensemble=null|m] [sample_temperature=1.0] [gripper_temperature=null|t]")
    p.set_defaults(func=_serve)

    p = sub.add_parser("export-lerobot", help="write a dataset as a LeRobot v3 dataset (runs in .venv-lerobot)")
    p.add_argument("path")
    p.add_argument("--out", required=True, help="the LeRobot dataset folder to create")
    p.add_argument("--repo-id", default=None, help="LeRobot repo id in the metadata (default fmvla/<task>)")
    p.add_argument("--images", default="png", choices=["png", "video"],
                   help="camera frames as LeRobot images (lossless, default) or AV1 mp4 videos")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=_export_lerobot)

    p = sub.add_parser("import-lerobot", help="turn a LeRobot v3 dataset into an fmvla HDF5 dataset (runs in .venv-lerobot)")
    p.add_argument("path", help="the LeRobot dataset folder (with meta/info.json)")
    p.add_argument("--out", required=True, help="the HDF5 file to write")
    p.add_argument("--task", default=None, help="the dataset's task name (default: from an fmvla export, else robot_type)")
    p.add_argument("--valid-fraction", type=float, default=0.1, help="valid split when the dataset names none")
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(func=_import_lerobot)
    return parser


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    if args.command in LEROBOT_COMMANDS:
        from fmvla.data.lerobot import lerobot_here

        if not lerobot_here() and not os.environ.get(IN_LEROBOT_ENV):
            return _in_lerobot_env(argv)
    if getattr(args, "demo", None) is not None and str(args.demo).isdigit():
        args.demo = int(args.demo)
    try:
        args.func(args)
    except (DatasetError, ValueError, FileNotFoundError, FileExistsError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
