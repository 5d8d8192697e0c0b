"""Many local friction updates in a row, each replanned from the previous plan.

Berlin (or ``--track``), ``devbot`` (or ``--vehicle``), double track (or ``--model``).
The first plan is a cold IPOPT solve on mu = 1 (or ``--friction``, as the CLI's),
adopted by the replanner.  Then ``--updates`` random circles arrive one after the
other (centre uniform on the track surface, radius 3..15 m, mu uniform in 0.3..1.2),
each applied on top of the map so far and replanned warm from the previous plan with
``--solver`` (a full-lap SQP replan through the window around the change first where
the plan violates the new rows, ``Planner(window_first=True)``;
``--no-window-first`` starts it from the plan itself).
Every ``--check-every``-th update is also solved cold with IPOPT, and the lap-time
difference to the warm replan is reported (goal: within 0.01 s; counted both ways,
and as "not slower than cold by more than 0.01 s", since a warm start that beats
the cold solve found the better local optimum).

Prints one line per update and the distribution of replan times (update to
solution: patching, refitting and solving).  Seeded (``--seed``), so a run can be
repeated.

With ``--window LENGTH`` each update is replanned by a window of that length
instead of the full lap, starting a random distance (uniform in 10-90 % of the
length) before the point of the track nearest the circle's centre: the same
circles as the full-lap run with the same seed, at window placements that no
benchmark chose.  The cold IPOPT check is then of the full lap, so its gap also
holds what the window's pinned ends cost.  A window that is refused (the update
reaches beyond it) or ends ``infeasible`` (its pinned exit cannot be reached) is
followed by a full-lap replan, as a planning stack would do; both are counted, and
the time reported for that update is the two together.

With ``--circles K`` each update is K such circles at once (drawn one after the
other from the same random stream, so ``--circles 1`` is the default run): changes
in places far apart, which a full-lap replan meets with a window around each
first (:func:`seqlap.window.windows_around`).

With ``--window auto`` the planner places each window itself
(``Planner.replan(..., window="auto")``: from 150 m before the intervals whose
friction changed to at least 300 m after them) and replans the full lap when that
window does not converge or its line slides; the line says which was done.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import numpy as np

from seqlap.errors import InputError
from seqlap.friction import CirclePatch, load_friction_files
from seqlap.model import MODELS
from seqlap.planner import CONVERGED, DEFAULT_QP, DEFAULT_SOLVER, Planner
from seqlap.track import Track

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def random_patch(track: Track, rng: np.random.Generator) -> CirclePatch:
    """A circle centred somewhere on the drivable surface."""
    k = int(rng.integers(track.n_points))
    n = rng.uniform(-track.width_right_m[k], track.width_left_m[k])
    x = track.x_m[k] + n * track.normal_left[k, 0]
    y = track.y_m[k] + n * track.normal_left[k, 1]
    return CirclePatch(
        float(x), float(y), float(rng.uniform(3.0, 15.0)), float(rng.uniform(0.3, 1.2))
    )


def _window_arg(text: str) -> float | str:
    """``--window``: ``auto`` or a length in metres (0: the full lap)."""
    if text == "auto":
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give a length in m or 'auto'") from None
    if not value >= 0.0:
        raise argparse.ArgumentTypeError(f"{text!r}: give a length >= 0 m or 'auto'")
    return value


def _window_label(window: float | str) -> str:
    return "automatic windows" if window == "auto" else f"{window:g} m windows"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--track", default=str(DATA / "tracks" / "berlin_2018.csv"))
    parser.add_argument("--ds", type=float, default=3.0)
    parser.add_argument("--vehicle", default="devbot", help="preset name or TOML file")
    parser.add_argument("--model", default="double_track", choices=sorted(MODELS))
    parser.add_argument(
        "--friction",
        nargs="+",
        default=["1.0"],
        metavar="MU|FILE",
        help="the first plan's map, as seqlap plan's --friction (default: mu 1)",
    )
    parser.add_argument("--updates", type=int, default=50)
    parser.add_argument("--solver", default=DEFAULT_SOLVER, choices=["ipopt", "sqp"])
    parser.add_argument("--qp", default=DEFAULT_QP)
    parser.add_argument("--check-every", type=int, default=10)
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--tyre-friction", default="reference", choices=["reference", "wheel"])
    parser.add_argument(
        "--window",
        type=_window_arg,
        default=0.0,
        metavar="LENGTH_M|auto",
        help="replan each update by a window of this length around it (0: the full lap), "
        "or by the planner's own window placement (auto)",
    )
    parser.add_argument(
        "--no-window-first",
        action="store_true",
        help="full-lap replans start from the plan itself (Planner(window_first=False)), "
        "not from a replan of the window around the change first",
    )
    parser.add_argument(
        "--circles",
        type=int,
        default=1,
        metavar="K",
        help="random circles per update (default 1); with K > 1 not with --window LENGTH",
    )
    parser.add_argument(
        "--fallback",
        action="store_true",
        help="let a failed SQP replan fall back to IPOPT (counted separately); default off, "
        "so the SQP's own failures show",
    )
    args = parser.parse_args(argv)
    if not Path(args.track).is_file():
        print(f"random_updates: {args.track} not found", file=sys.stderr)
        return 2
    if args.circles < 1 or (args.circles > 1 and args.window not in (0.0, "auto")):
        print(
            f"random_updates: --circles {args.circles}: give K >= 1, and K = 1 with "
            "--window LENGTH (its window is placed around one circle)",
            file=sys.stderr,
        )
        return 2
    rng = np.random.default_rng(args.seed)
    rng_lead = np.random.default_rng(args.seed + 1)  # window placements: the same circles
    try:
        track = Track.from_csv(args.track, ds_m=args.ds)
        base = load_friction_files(args.friction)
        options = {"model": args.model, "tyre_friction": args.tyre_friction}
        planner = Planner(
            track,
            args.vehicle,
            base,
            solver=args.solver,
            qp=args.qp,
            fallback=args.fallback,
            window_first=not args.no_window_first,
            **options,
        )
        checker = Planner(track, args.vehicle, base, solver="ipopt", **options)
    except InputError as exc:
        print(f"random_updates: {exc}", file=sys.stderr)
        return 2
    # the first plan is a cold IPOPT solve, handed to the replanner
    first = checker.solve()
    planner.adopt(first)
    print(f"first plan: {first.status}, lap {first.lap_time_s:.3f} s, {first.solve_time_s:.1f} s")
    if first.status not in ("optimal", "acceptable"):
        return 1
    times, failures, fallbacks, gaps = [], 0, 0, []
    windows_unused = 0  # refused, infeasible or sliding: replanned on the full lap
    for i in range(1, args.updates + 1):
        patches = [random_patch(track, rng) for _ in range(args.circles)]
        patch = patches[0]
        window = None
        if args.window == "auto":
            window = "auto"
        elif args.window > 0:
            lead = rng_lead.uniform(0.1, 0.9) * args.window
            window = (track.nearest_s(patch.x_m, patch.y_m) - lead, args.window)
        sol = planner.replan(patches, window=window)
        t = float(sol.stats["total_time_s"])
        note = ""
        if window == "auto":
            auto = sol.stats["window"]
            if "full_lap" in auto:
                windows_unused += "attempt" in auto
                tried = auto.get("attempt")
                note = f" (full lap: {auto['full_lap']}"
                note += f", {tried['iterations']} it)" if tried else ")"
            else:
                note = (
                    " ("
                    + ", ".join(
                        f"window from s = {w['s_start_m']:.0f} m, {w['length_m']:.0f} m"
                        for w in sol.windows()
                    )
                    + ")"
                )
        elif window is not None and sol.status not in CONVERGED:
            # the map holds the patch already: the full lap from the last plan
            refused = sol
            sol = planner.replan(None)
            t += float(sol.stats["total_time_s"])
            windows_unused += 1
            note = f" after the window's {refused.status} ({refused.iterations} it)"
        times.append(t)
        ok = sol.status in CONVERGED
        failures += not ok
        fallbacks += "fallback_from" in sol.stats
        circles = ", ".join(
            f"({c.x_m:7.1f}, {c.y_m:7.1f}) r {c.radius_m:4.1f} m mu {c.mu:.2f}" for c in patches
        )
        line = (
            f"{i:3d} circle{'s' if len(patches) > 1 else ''} {circles}: {sol.solver:5s} "
            f"{sol.status:14s} lap {sol.lap_time_s:8.3f} s {sol.iterations:4d} it {t:6.2f} s"
        )
        if "window_first" in sol.stats:
            first_win = sol.stats["window_first"]
            k = len(sol.windows("window_first"))
            where = "the window" if k == 1 else f"{k} windows"
            line += f" (after {first_win['iterations']} it on {where}, {first_win['status']})"
        if window == "auto":
            line += note
        elif window is not None:
            line += f" (window from {lead:.0f} m before it){note}"
        if args.check_every > 0 and i % args.check_every == 0:
            cold = checker.replan(planner.friction, cold=True)
            gap = sol.lap_time_s - cold.lap_time_s
            gaps.append(gap)
            line += f" | cold IPOPT {cold.status} {cold.lap_time_s:.3f} s, warm - cold {gap:+.4f} s"
        print(line, flush=True)
    q = np.percentile(times, [50, 90, 100])
    print(
        f"\n{args.updates} updates, solver {args.solver}"
        + (f"/{args.qp}" if args.solver == "sqp" else "")
        + (
            f", {_window_label(args.window)} ({windows_unused} refused, infeasible or "
            "sliding, then replanned on the full lap)"
            if args.window
            else ""
        )
        + f": failures {failures}, IPOPT fallbacks {fallbacks}; "
        f"replan time median {q[0]:.2f} s, p90 {q[1]:.2f} s, "
        f"max {q[2]:.2f} s, mean {statistics.mean(times):.2f} s"
    )
    if gaps:
        print(
            f"cold IPOPT checks: {len(gaps)}; warm - cold lap time: "
            + ", ".join(f"{g:+.4f}" for g in gaps)
            + f" s; within 0.01 s: {sum(abs(g) <= 0.01 for g in gaps)}/{len(gaps)}"
            # the worry behind the goal is a warm start stuck in a worse optimum
            + f"; not slower than cold by more than 0.01 s: {sum(g <= 0.01 for g in gaps)}"
            + f"/{len(gaps)}"
        )
    return 0 if failures == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
