"""Where one SQP replan's time goes: pyinstrument profile of a warm Berlin replan.

The first plan is a cold IPOPT solve of the scenario's first friction (not profiled),
handed to an SQP planner with ``Planner.adopt``, which first solves that plan's own
problem (not profiled, so that its QP layer holds the plan's active set, as in a
stream of replans); the SQP replan after the scenario's update is profiled.
Prints the SQP's per-phase timings, the active-set statistics of the QP layer and
the pyinstrument tree, and writes them to ``benchmarks/results/profile_berlin_sqp.txt``.

    python benchmarks/profile_sqp.py [--scenario PATH] [--qp piqp]

Needs ``pip install -e ".[dev]"`` (pyinstrument) and ``../shared/data``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from seqlap.friction import load_scenario
from seqlap.planner import DEFAULT_QP, Planner

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
OUT = Path(__file__).resolve().parent / "results" / "profile_berlin_sqp.txt"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default=str(DATA / "scenarios" / "berlin_wet_apex.json"))
    parser.add_argument("--qp", default=DEFAULT_QP)
    parser.add_argument("--ds", type=float, default=3.0)
    args = parser.parse_args(argv)
    try:
        from pyinstrument import Profiler
    except ImportError:
        print("profile_sqp: needs pyinstrument (pip install -e '.[dev]')", file=sys.stderr)
        return 2
    if not Path(args.scenario).is_file():
        print(f"profile_sqp: {args.scenario} not found", file=sys.stderr)
        return 2
    sc = load_scenario(args.scenario)
    first = Planner(sc.track_path, sc.vehicle, sc.friction, ds=args.ds, solver="ipopt")
    plan = first.solve()
    sqp = Planner(first.track, sc.vehicle, sc.friction, solver="sqp", qp=args.qp)
    # as in a stream of replans (and in compare.py): the plan's own problem solved
    # first, unprofiled, so the QP layer holds the plan's active set
    sqp.adopt(plan)
    sqp.replan(None)
    sqp.adopt(plan)
    profiler = Profiler()
    profiler.start()
    sol = sqp.replan(list(sc.update))
    profiler.stop()
    stats = sol.stats
    n_it = max(sol.iterations, 1)
    lines = [
        f"{sc.name}: SQP ({args.qp}) warm replan, {first.nlp.n_intervals} intervals",
        f"status {sol.status}, {sol.iterations} iterations, solve {sol.solve_time_s:.2f} s "
        f"({sol.solve_time_s / n_it:.3f} s per iteration), update to solution "
        f"{stats['total_time_s']:.2f} s (fit {stats['fit_time_s']:.3f} s)",
        "phases (s, summed): " + ", ".join(f"{k} {v:.3f}" for k, v in stats["timings"].items()),
        f"QP layer: {stats.get('qp_layer', {})}",
        "",
        profiler.output_text(unicode=False, color=False),
    ]
    text = "\n".join(lines)
    OUT.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
