"""Replans on circuits and friction updates outside the shared benchmark.

``benchmarks/scenarios/*.json`` (the format of ``shared/data/scenarios/README.md``)
were written to check the planner where the shared scenarios do not reach: a wet
circle at the tightest corner of five other circuits, a circle over the start line,
a polygon across the track together with a small change of every mu, a patch on
a friction map, and (since stop 35) two circles on opposite sides of Berlin.
For each scenario the SQP plans the first friction cold (default settings,
ds = 3 m), then replans the update on the full lap (the planner's default: the
window around each local change first where the plan breaks the new rows,
``window_first``), from the same plan on the full lap from the plan itself
(``window_first`` off), and with ``window="auto"``; ``--cold-check`` also solves
the updated problem cold with IPOPT (minutes per long circuit) and prints the laps'
differences to it.

Prints one Markdown table row per scenario; times run from the update's arrival to
the finished solution.  Needs ``../shared/data``.

    python benchmarks/other_scenarios.py [--cold-check] [NAME ...]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from seqlap.friction import load_scenario
from seqlap.planner import Planner

HERE = Path(__file__).resolve().parent / "scenarios"
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _replan_cell(sol) -> str:
    windows = sol.windows()
    where = "full lap"
    if windows:
        where = " + ".join(f"window {w['length_m']:.0f} m" for w in windows)
    if "window_first" in sol.stats:
        first = sol.stats["window_first"]
        k = len(sol.windows("window_first"))
        where += f" after {first['iterations']} it on " + (
            "the window" if k == 1 else f"{k} windows"
        )
    time_s = sol.stats["total_time_s"]
    return f"{sol.status}, {sol.iterations} it, {time_s:.2f} s, {sol.lap_time_s:.4f} s ({where})"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("names", nargs="*", help="scenario file stems (default: all)")
    parser.add_argument("--cold-check", action="store_true", help="also solve cold with IPOPT")
    args = parser.parse_args()
    if not DATA.is_dir():
        print(f"other_scenarios: {DATA} not found (the shared tracks)", file=sys.stderr)
        return 2
    paths = sorted(HERE.glob("*.json"))
    if args.names:
        paths = [p for p in paths if p.stem in set(args.names)]
    print(
        "| scenario | first plan (s) | full lap | full lap from the plan | automatic window "
        "| cold IPOPT (s) | full - cold, window - cold (s) |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for path in paths:
        sc = load_scenario(path)
        planner = Planner(sc.track_path, sc.vehicle, sc.friction)
        first = planner.solve()
        before = planner.friction
        full = planner.replan(list(sc.update))
        # back to the first plan with its friction known (a solve of no change)
        planner.adopt(first)
        planner.replan(before)
        planner.window_first = False
        direct = planner.replan(list(sc.update))
        planner.window_first = True
        planner.adopt(first)
        planner.replan(before)
        auto = planner.replan(list(sc.update), window="auto")
        cold = gaps = "-"
        if args.cold_check:
            ref = Planner(sc.track_path, sc.vehicle, before.patched(tuple(sc.update)),
                          solver="ipopt").solve()  # fmt: skip
            cold = f"{ref.status}, {ref.lap_time_s:.4f}"
            lap = ref.lap_time_s
            gaps = f"{full.lap_time_s - lap:+.4f}, {auto.lap_time_s - lap:+.4f}"
        print(
            f"| {sc.name} | {first.status}, {first.lap_time_s:.3f} | {_replan_cell(full)} "
            f"| {_replan_cell(direct)} | {_replan_cell(auto)} | {cold} | {gaps} |",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
