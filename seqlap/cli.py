"""The ``seqlap`` command line.

Each subcommand is a small function ``_cmd_<name>(args) -> int``.  Errors a user can
cause (:class:`seqlap.errors.InputError`) end with a one-line message on stderr and
exit code 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from seqlap.errors import InputError, SeqlapError

if TYPE_CHECKING:  # the solver stack is imported on first use (a fast --help)
    from seqlap.solution import Solution


def write_summary(summary: dict[str, Any], target: str | None) -> None:
    """Write a JSON summary to ``target`` (a path, or ``-`` for stdout); nothing if None."""
    if target is None:
        return
    text = json.dumps(summary, indent=2, sort_keys=False)
    if target == "-":
        sys.stdout.write(text + "\n")
        return
    try:
        Path(target).write_text(text + "\n")
    except OSError as exc:
        raise InputError(f"--summary {target}: cannot write the summary ({exc})") from None


def _check_outputs(args: argparse.Namespace) -> None:
    """Refuse output options that could not be written, before any solve runs: a
    folder that does not exist, an unknown file format, a spacing that is not > 0."""
    out_ds = getattr(args, "out_ds", None)
    if out_ds is not None and not (0.0 < out_ds < float("inf")):
        raise InputError(f"--out-ds {out_ds}: the spacing must be a positive number of metres")
    for option, target in (
        ("--summary", args.summary),
        ("--out", getattr(args, "out", None)),
        ("--out-full", getattr(args, "out_full", None)),
        ("--plot", getattr(args, "plot", None)),
    ):
        if target is None or (option == "--summary" and target == "-"):
            continue
        path = Path(target)
        folder = path.parent
        if not folder.is_dir():
            raise InputError(
                f"{option} {target}: the folder {str(folder)!r} does not exist; create it or "
                "give another path"
            )
        if path.is_dir():
            raise InputError(f"{option} {target}: is a folder; give a file name")
    if getattr(args, "out_full", None) is not None:
        suffix = Path(args.out_full).suffix.lower()
        if suffix not in (".csv", ".npz"):
            raise InputError(
                f"--out-full {args.out_full}: unknown format {suffix or '(none)'!r}; name the "
                "file .csv (comma separated) or .npz (NumPy archive)"
            )
    if getattr(args, "plot", None) is not None:
        from matplotlib.figure import Figure

        formats = Figure().canvas.get_supported_filetypes()
        suffix = Path(args.plot).suffix.lower().lstrip(".")
        if suffix and suffix not in formats:
            raise InputError(
                f"--plot {args.plot}: unknown image format {suffix!r}; use one of "
                f"{', '.join(sorted(formats))} (e.g. FILE.png)"
            )


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="seqlap",
        description="Time-optimal race-car trajectories on wheel-specific friction maps.",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_track_parser(sub)
    _add_plan_parser(sub)
    _add_replan_parser(sub)
    return parser


def _add_problem_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by ``plan`` and ``replan``: vehicle, model, grid and solver."""
    from seqlap.collocation import TYRE_FRICTION
    from seqlap.model import MODELS, TYRE_MODELS
    from seqlap.planner import DEFAULT_QP, DEFAULT_SOLVER, QP_BACKENDS, SOLVERS

    p.add_argument(
        "--vehicle",
        default="devbot",
        metavar="devbot|tum_racecar|FILE.toml",
        help="vehicle preset or TOML file (default devbot)",
    )
    p.add_argument("--model", default="double_track", choices=list(MODELS), help="vehicle model")
    p.add_argument("--tyres", default="extended", choices=list(TYRE_MODELS), help="tyre model")
    p.add_argument(
        "--friction-erode",
        type=float,
        default=0.0,
        metavar="M",
        help="fit each wheel's friction to the minimum within +-M metres across the track "
        "(keeps the smooth fit off the edges of low-friction patches; default 0)",
    )
    p.add_argument(
        "--tyre-friction",
        default="reference",
        choices=list(TYRE_FRICTION),
        help="mu in the lateral tyre force: along the reference line (paper) or per wheel",
    )
    p.add_argument("--ds", type=float, default=None, help="grid step in metres (default 3.0)")
    p.add_argument(
        "--solver",
        default=DEFAULT_SOLVER,
        choices=list(SOLVERS),
        help=f"NLP solver (default {DEFAULT_SOLVER})",
    )
    p.add_argument(
        "--qp",
        default=DEFAULT_QP,
        choices=list(QP_BACKENDS),
        help=f"QP back end of the SQP (default {DEFAULT_QP})",
    )
    p.add_argument(
        "--no-fallback",
        action="store_true",
        help="with --solver sqp: report the SQP's own failure instead of solving again with IPOPT",
    )
    p.add_argument("--summary", metavar="PATH|-", help="write the JSON summary here")
    p.add_argument(
        "--out",
        metavar="FILE.csv",
        help="race trajectory in TUM's format (s_m; x_m; y_m; psi_rad; kappa_radpm; vx_mps; "
        "ax_mps2)",
    )
    p.add_argument(
        "--out-ds",
        type=float,
        default=2.0,
        metavar="M",
        help="spacing of --out along the driven line, at most this (default 2.0 m)",
    )
    p.add_argument(
        "--out-full",
        metavar="FILE.csv|FILE.npz",
        help="every state, control and force over s and t",
    )
    p.add_argument("--plot", metavar="FILE.png", help="figure of the plan")
    loud = p.add_mutually_exclusive_group()
    loud.add_argument("--quiet", action="store_true", help="no progress on stderr")
    loud.add_argument("--verbose", action="store_true", help="full iteration log on stderr")


def _add_plan_parser(sub: Any) -> None:
    p = sub.add_parser("plan", help="plan the time-optimal lap")
    p.add_argument(
        "track",
        nargs="?",
        help="track CSV (x_m,y_m,w_tr_right_m,w_tr_left_m); default: the built-in example",
    )
    fric = p.add_mutually_exclusive_group()
    fric.add_argument("--mu", type=float, default=None, help="constant friction coefficient")
    fric.add_argument(
        "--friction",
        nargs="+",
        metavar="FILE",
        help="friction map: TPAMAP.csv TPADATA.json, or MAP.csv (x_m,y_m,mu)",
    )
    _add_problem_arguments(p)
    p.set_defaults(func=_cmd_plan)


def _add_replan_parser(sub: Any) -> None:
    p = sub.add_parser(
        "replan", help="plan with a scenario's first friction, apply its update, replan"
    )
    p.add_argument("scenario", help="scenario JSON (format: shared/data/scenarios/README.md)")
    p.add_argument(
        "--cold",
        action="store_true",
        help="solve the updated problem from scratch instead of warm-starting (a check)",
    )
    p.add_argument(
        "--window",
        nargs="+",
        metavar="S LENGTH | auto",
        help="replan only the stretch from S over LENGTH metres, entry and exit pinned "
        "(S is taken around the lap: -100 starts 100 m before the line); "
        "'auto': a stretch around where the friction changed, placed by the planner "
        "(the full lap where that does not converge)",
    )
    p.add_argument(
        "--no-window-first",
        action="store_true",
        help="a full-lap SQP replan starts from the plan itself, not from a replan of the "
        "window around a local change that the plan no longer meets (the default)",
    )
    _add_problem_arguments(p)
    p.set_defaults(func=_cmd_replan, vehicle=None)


def _window_option(values: list[str] | None) -> tuple[float, float] | str | None:
    """``--window S LENGTH`` or ``--window auto`` as :meth:`Planner.replan` takes it."""
    if values is None:
        return None
    if values == ["auto"]:
        return "auto"
    try:
        if len(values) == 2:
            return float(values[0]), float(values[1])
    except ValueError:
        pass
    raise InputError(
        f"--window {' '.join(values)}: give a start and a length in metres "
        "(--window 1200 500) or --window auto"
    )


def _cmd_replan(args: argparse.Namespace) -> int:
    from seqlap.friction import load_scenario

    window = _window_option(args.window)
    if window is not None and args.cold:
        raise InputError("--window and --cold exclude each other: a window starts from the plan")
    _check_outputs(args)
    scenario = load_scenario(args.scenario)
    if args.vehicle is None:
        args.vehicle = scenario.vehicle
    planner = _make_planner(args, str(scenario.track_path), scenario.friction)
    for warning in patches_off_track(planner.track, scenario.update):
        print(f"seqlap replan: warning: {scenario.source}: {warning}", file=sys.stderr)
    if not scenario.update:
        print(
            f"seqlap replan: warning: {scenario.source}: no 'update' (or an empty one), so "
            "the replan has the first friction and repeats the plan; give the update as a "
            "list of patches",
            file=sys.stderr,
        )
    # the update's map is fitted once now, so that an update the fit refuses (a scale
    # that multiplies mu past its limit) is an error before the first plan, not after it
    try:
        planner.nlp.fit_friction(
            planner.track, planner.friction.patched(tuple(scenario.update)), planner.basis
        )
    except InputError as exc:
        raise InputError(f"{scenario.source}: its update: {exc}") from None
    if isinstance(window, tuple):  # refused now rather than after the first plan
        from seqlap.window import window_span

        try:
            window_span(planner.nlp, *window)
        except InputError as exc:
            raise InputError(f"--window {' '.join(args.window)}: {exc}") from None
    with _solver_output():
        first = planner.solve()
    if not args.quiet:
        print(
            f"seqlap: initial plan {first.status}, lap time {first.lap_time_s:.3f} s; "
            f"applying {len(scenario.update)} friction patch(es)",
            file=sys.stderr,
        )
    friction_before = planner.friction
    if first.status in ("optimal", "acceptable"):
        with _solver_output():
            sol = planner.replan(list(scenario.update), cold=args.cold, window=window)
    else:
        sol = None
    initial = first.summary()
    summary: dict[str, Any] = {"scenario": scenario.name, "initial": initial}
    statuses = [first.status]
    if sol is not None:
        replan = sol.summary()
        # from the update's arrival to the new solution: patching, fitting, solving
        replan["solve_time_s"] = float(sol.stats["total_time_s"])
        replan["fit_time_s"] = float(sol.stats["fit_time_s"])
        replan["optimiser_time_s"] = float(sol.solve_time_s)
        replan["warm_start"] = not args.cold
        replan["lap_time_change_s"] = sol.lap_time_s - first.lap_time_s
        for key in ("window", "window_first"):
            if key in sol.stats:
                replan[key] = sol.stats[key]
        summary["replan"] = replan
        statuses.append(sol.status)
        if not args.quiet:
            print(
                f"seqlap: replan {sol.status}, lap time {sol.lap_time_s:.3f} s "
                f"({sol.lap_time_s - first.lap_time_s:+.3f} s), {sol.iterations} iterations"
                + (_window_first_note(sol) if "window_first" in sol.stats else ", ")
                + f"{replan['solve_time_s']:.2f} s from update to solution",
                file=sys.stderr,
            )
        _write_outputs(args, planner, sol, before=(first, friction_before))
    return _finish(summary, args, statuses)


def patches_off_track(track: Any, patches: Sequence[Any]) -> list[str]:
    """One message per circle or polygon patch that covers no grid point of ``track``
    anywhere across its width: the planner sees friction there only, so such a patch
    changes nothing (most likely its coordinates are off, or it is for another track)."""
    import numpy as np

    share = np.linspace(0.0, 1.0, 11)
    n = -track.width_right_m[:, None] + (track.width_left_m + track.width_right_m)[:, None] * share
    x = track.x_m[:, None] + track.normal_left[:, 0, None] * n
    y = track.y_m[:, None] + track.normal_left[:, 1, None] * n
    messages = []
    for index, patch in enumerate(patches):
        if patch.extent() is None:  # a scale changes every point
            continue
        if not np.any(np.isfinite(patch.apply(x, y, np.full(x.shape, np.nan)))):
            x0, x1, y0, y1 = patch.extent()
            messages.append(
                f"update entry {index} ({type(patch).__name__} over x {x0:.1f}..{x1:.1f} m, "
                f"y {y0:.1f}..{y1:.1f} m) covers no grid point of the track (ds = "
                f"{track.ds_m:.2f} m) across its width, so it changes nothing; the track "
                f"spans x {track.x_m.min():.1f}..{track.x_m.max():.1f} m, y "
                f"{track.y_m.min():.1f}..{track.y_m.max():.1f} m"
            )
    return messages


def _friction_argument(args: argparse.Namespace):
    from seqlap.friction import FrictionMap, load_friction_files

    if args.friction is not None:
        return load_friction_files(list(args.friction))
    from seqlap.friction import MU_MAX

    mu = 1.0 if args.mu is None else args.mu
    if not (0.0 <= mu <= MU_MAX):
        raise InputError(
            f"--mu {mu}: the friction coefficient must be a number in [0, {MU_MAX:g}] "
            "(dry asphalt about 1; 0 for oil or ice)"
        )
    return FrictionMap.constant(mu)


def _progress(args: argparse.Namespace):
    """Callback printing SQP iterations on stderr (None when --quiet)."""
    if args.quiet:
        return None

    def show(record: dict[str, Any]) -> None:
        line = (
            f"{record['iter']:4d}  f {record['objective']:.6f}  inf_pr {record['inf_pr']:.1e}  "
            f"inf_du {record['inf_du']:.1e}  compl {record['compl']:.1e}"
        )
        if args.verbose:
            line += (
                f"  |d| {record['step']:.1e}  radius {record['radius']:.1e}  "
                f"ratio {record['ratio']:+.2f}  elastic {record.get('elastic', 0)}  "
                f"qp {record['qp_iter']} it "
                f"{1e3 * record['qp_time_s']:.0f} ms {record['qp_status']} {record['note']}"
            )
        print(line, file=sys.stderr, flush=True)

    return show


def _make_planner(args: argparse.Namespace, track_path: str | None, friction: Any):
    from seqlap.friction import FrictionBasis
    from seqlap.planner import Planner, track_for_vehicle
    from seqlap.vehicle import load_vehicle

    vehicle = load_vehicle(args.vehicle)
    try:
        basis = FrictionBasis(erode_m=args.friction_erode)
    except InputError as exc:
        raise InputError(f"--friction-erode {args.friction_erode}: {exc}") from None
    track = track_for_vehicle(track_path, vehicle, args.ds, ds_name="--ds")
    if args.solver == "sqp":
        options: dict[str, Any] = {"callback": _progress(args)}
    else:
        # IPOPT's own iteration table is the progress; _solver_output sends it to stderr
        options = {"print_level": 0 if args.quiet else 5}
        if args.verbose:
            options["print_timing_statistics"] = "yes"
    if not args.quiet:
        print(
            f"seqlap: {track.name} ({track.length_m:.0f} m, {track.n_points} intervals), "
            f"{vehicle.name}, {args.model}, solver {args.solver}"
            + (f"/{args.qp}" if args.solver == "sqp" else ""),
            file=sys.stderr,
        )
    return Planner(
        track,
        vehicle,
        friction,
        model=args.model,
        solver=args.solver,
        qp=args.qp,
        tyres=args.tyres,
        solver_options=options,
        tyre_friction=args.tyre_friction,
        basis=basis,
        fallback=not args.no_fallback,
        window_first=not getattr(args, "no_window_first", False),
    )


def _window_first_note(sol: Solution) -> str:
    """How many iterations the windows first took, for the replan's message."""
    k = len(sol.windows("window_first"))
    where = "the window around the change" if k == 1 else f"{k} windows around the changes"
    return f" after {sol.stats['window_first']['iterations']} on {where}, "


def _finish(summary: dict[str, Any], args: argparse.Namespace, statuses: list[str]) -> int:
    """Write the summary; exit code 0 only if every solve is optimal or acceptable."""
    write_summary(summary, args.summary)
    bad = [s for s in statuses if s not in ("optimal", "acceptable")]
    if bad:
        parts = [summary, *(v for v in summary.values() if isinstance(v, dict))]
        reason = next((p["reason"] for p in parts if p.get("reason")), None)
        why = f" ({reason})" if reason else ""
        print(
            f"seqlap {args.command}: solver status {bad[0]}: no optimal plan{why}",
            file=sys.stderr,
        )
        return 1
    return 0


@contextlib.contextmanager
def _solver_output() -> Iterator[None]:
    """Send what compiled solvers print (IPOPT writes to file descriptor 1) to stderr,
    so that stdout carries results only (``--summary -``)."""
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:  # no real stdout (embedded interpreter): leave it alone
        yield
        return
    try:
        os.dup2(2, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def _cmd_plan(args: argparse.Namespace) -> int:
    _check_outputs(args)
    friction = _friction_argument(args)
    planner = _make_planner(args, args.track, friction)
    with _solver_output():
        sol = planner.solve()
    summary = sol.summary()
    if not args.quiet:
        print(
            f"seqlap: {sol.status}, lap time {sol.lap_time_s:.3f} s, {sol.iterations} iterations, "
            f"solve {sol.solve_time_s:.1f} s, build {sol.build_time_s:.1f} s",
            file=sys.stderr,
        )
    _write_outputs(args, planner, sol)
    return _finish(summary, args, [sol.status])


def _write_outputs(args: argparse.Namespace, planner: Any, sol: Any, before: Any = None) -> None:
    """The files asked for with --out, --out-full and --plot."""
    if args.out is not None:
        from seqlap.output import write_trajectory_csv

        write_trajectory_csv(sol, args.out, ds_m=args.out_ds)
    if args.out_full is not None:
        from seqlap.output import write_full

        write_full(sol, args.out_full)
    if args.plot is not None:
        from seqlap import plotting

        try:
            if before is None:
                plotting.plot_solution(sol, planner.track, args.plot, friction=planner.friction)
            else:
                plotting.plot_replan(
                    before[0], sol, planner.track, args.plot,
                    friction_before=before[1], friction_after=planner.friction,
                )  # fmt: skip
        except (OSError, ValueError) as exc:
            raise InputError(f"--plot {args.plot}: cannot write the figure ({exc})") from None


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

    _check_outputs(args)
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
