"""`fmvla` command line: inspect, plot and re-render datasets.

    fmvla inspect data/buttons.hdf5            validate a dataset and print a summary
    fmvla plot data/buttons.hdf5 --demo 3      one demo's wrench with its events, to PNG
    fmvla rerender data/buttons.hdf5 --out data/buttons_128.hdf5 --size 128
    fmvla serve ckpt=outputs/.../best.ckpt port=8000   serve a policy over websockets (openpi's protocol)
"""

from __future__ import annotations

import argparse
import json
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


SERVE_KEYS = {"ckpt": None, "host": "127.0.0.1", "port": "8000", "device": "cpu"}


def _serve(args) -> None:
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
    print(f"serving {opts['ckpt']} on ws://{opts['host']}:{opts['port']} (health: /healthz); Ctrl-C stops", flush=True)
    try:
        serve(opts["ckpt"], host=opts["host"], port=int(opts["port"]), device=opts["device"])
    except KeyboardInterrupt:
        print("stopped")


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
    p.add_argument("settings", nargs="+", metavar="key=value", help="ckpt=PATH [port=8000] [host=127.0.0.1] [device=cpu]")
    p.set_defaults(func=_serve)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "demo", None) is not None and str(args.demo).isdigit():
        args.demo = int(args.demo)
    try:
        args.func(args)
    except (DatasetError, ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
