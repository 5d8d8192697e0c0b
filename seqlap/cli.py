"""The ``seqlap`` command line.

Each subcommand is a small function ``_cmd_<name>(args) -> int``.  Errors a user can
cause (:class:`seqlap.errors.InputError`) end with a one-line message on stderr and
exit code 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from seqlap.errors import InputError, SeqlapError


def write_summary(summary: dict[str, Any], target: str | None) -> None:
    """Write a JSON summary to ``target`` (a path, or ``-`` for stdout); nothing if None."""
    if target is None:
        return
    text = json.dumps(summary, indent=2, sort_keys=False)
    if target == "-":
        sys.stdout.write(text + "\n")
    else:
        Path(target).write_text(text + "\n")


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="seqlap",
        description="Time-optimal race-car trajectories on wheel-specific friction maps.",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_track_parser(sub)
    return parser


def _add_track_parser(sub: Any) -> None:
    p = sub.add_parser("track", help="prepare a track and summarise it")
    p.add_argument("track", help="track CSV (x_m,y_m,w_tr_right_m,w_tr_left_m)")
    p.add_argument("--ds", type=float, default=3.0, help="grid step in metres (default 3.0)")
    p.add_argument(
        "--smoothing",
        type=float,
        default=None,
        help="spline smoothing factor in m^2 (default 10, TUM's value)",
    )
    p.add_argument("--plot", metavar="FILE.png", help="draw the track to this image file")
    p.add_argument(
        "--friction",
        nargs="+",
        metavar="FILE",
        help="friction map drawn under the track in --plot: TPAMAP.csv TPADATA.json, or MAP.csv",
    )
    p.add_argument("--summary", metavar="PATH|-", help="write the JSON summary here")
    p.set_defaults(func=_cmd_track)


def _cmd_track(args: argparse.Namespace) -> int:
    from seqlap.track import Track

    if args.friction is not None and args.plot is None:
        raise InputError("--friction is only used with --plot FILE.png; add --plot")
    if args.friction is not None and len(args.friction) > 2:
        raise InputError(
            f"--friction takes TPAMAP.csv TPADATA.json or one MAP.csv, got "
            f"{len(args.friction)} files"
        )
    track = Track.from_csv(args.track, ds_m=args.ds, smoothing=args.smoothing)
    if args.plot is not None:
        from seqlap.plotting import plot_track

        friction = None
        if args.friction is not None:
            from seqlap.friction import load_friction_files

            friction = load_friction_files(list(args.friction))
        try:
            plot_track(track, args.plot, friction=friction)
        except (OSError, ValueError) as exc:
            raise InputError(f"--plot {args.plot}: cannot write the figure ({exc})") from None
    summary = track.summary()
    write_summary(summary, args.summary)
    if args.summary != "-":
        print(
            f"{summary['name']}: {summary['length_m']:.1f} m, {summary['n_points']} points "
            f"(ds {summary['ds_m']:.3f} m), max |kappa| {summary['kappa_max']:.4f} rad/m, "
            f"width {summary['width_min_m']:.2f}..{summary['width_max_m']:.2f} m"
        )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``seqlap`` console script; returns the exit code."""
    parser = _build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except SeqlapError as exc:
        if args.debug:
            raise
        print(f"seqlap {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
