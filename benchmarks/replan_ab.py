"""Side-by-side replans with two or more SQP settings, alternating in one process.

For each scenario in ``../shared/data/scenarios`` (or those given), the SQP plans the
first friction cold with the default settings; then every setting replans the
updated problem from that plan, the settings taking turns in each of ``--repeats``
rounds so that they share the machine's noise.  Before each run the QP layer is
emptied (its first QP's active set is guessed from the plan's multipliers, as in
``benchmarks/compare.py``).  Prints a Markdown table: median time, iterations, lap
time, how the QPs were solved, and each setting's time over the first setting's.

Example (the local QPs of :mod:`seqlap.sqp.local_qp` on and off)::

    python benchmarks/replan_ab.py --settings '{"default": {}, "no local QPs": {"local_qp": false}}'
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

from seqlap.collocation import build_nlp
from seqlap.friction import FrictionBasis, load_scenario
from seqlap.guess import initial_guess
from seqlap.model import build_model
from seqlap.sqp.solver import SQPOptions, SQPSolver
from seqlap.track import Track
from seqlap.vehicle import load_vehicle

SCENARIOS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "scenarios"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--settings",
        default='{"default": {}, "no local QPs": {"local_qp": false}}',
        help="JSON object: label -> SQPOptions fields",
    )
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--ds", type=float, default=3.0, help="grid step (m), default 3")
    parser.add_argument("scenarios", nargs="*", help="scenario JSON files (default: all shared)")
    args = parser.parse_args(argv)
    settings = json.loads(args.settings)
    files = [Path(f) for f in args.scenarios] or sorted(SCENARIOS.glob("*.json"))
    if not files:
        print(f"no scenarios given and none in {SCENARIOS}", file=sys.stderr)
        return 2
    lines = [
        "| scenario | setting | status | time (s) | / first | iterations | lap (s) | QPs |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for path in files:
        sc = load_scenario(path)
        track = Track.from_csv(sc.track_path, ds_m=args.ds)
        nlp = build_nlp(track, build_model(load_vehicle(sc.vehicle), "double_track"))
        basis = FrictionBasis()
        p0 = nlp.fit_friction(track, sc.friction, basis)[0]
        p1 = nlp.fit_friction(track, sc.friction.patched(sc.update), basis)[0]
        first = SQPSolver(nlp, SQPOptions()).solve(p0, initial_guess(nlp, p0))
        solvers = {k: SQPSolver(nlp, SQPOptions(**v)) for k, v in settings.items()}
        times: dict[str, list[float]] = {k: [] for k in settings}
        last = {}
        for _ in range(args.repeats):
            for label, solver in solvers.items():
                solver.forget_active_set()
                t0 = time.perf_counter()
                last[label] = solver.solve(p1, first.w, first.lam_g)
                times[label].append(time.perf_counter() - t0)
        base = statistics.median(next(iter(times.values())))
        for label, r in last.items():
            t = statistics.median(times[label])
            qps = ", ".join(f"{k} {v}" for k, v in r.qp_layer.items() if v)
            lines.append(
                f"| {sc.name} | {label} | {r.status} | {t:.2f} | {t / base:.2f} | "
                f"{r.iterations} | {nlp.lap_time(r.w, p1):.4f} | {qps} |"
            )
    print("\n".join(lines))
    print(
        f"\nds {args.ds} m, median of {args.repeats} alternating runs; replans from the "
        "SQP's own cold plan of the first friction. Command: python benchmarks/replan_ab.py"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
