"""SQP-only cold solves of the shared tracks with default settings (no IPOPT).

    python benchmarks/cold_sqp.py [--ds M] [--set KEY=VALUE ...] [TRACK ...]

All 23 shared tracks when none are given; ``--set`` overrides an ``SQPOptions`` field
(``--set penalty_init=100``; VALUE is read as JSON, else kept as a string).

devbot, double track, mu = 1, ds 3 m (or M), the default QP back end, from the default
initial guess: one line per track with the status, iterations, lap time (s) and
solve wall time (s, build excluded).  The quick way to see what a change to the SQP
does to every cold solve (``benchmarks/all_tracks.py`` also runs IPOPT, hours on
all 23).  Needs ``../shared/data``.
"""

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from seqlap.collocation import build_nlp
from seqlap.friction import FrictionMap
from seqlap.guess import initial_guess
from seqlap.model import build_model
from seqlap.planner import DEFAULT_QP
from seqlap.sqp.solver import SQPOptions, SQPSolver
from seqlap.track import Track
from seqlap.vehicle import load_vehicle

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "tracks"


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ds", type=float, default=3.0, help="grid step in metres (default 3)")
    parser.add_argument("tracks", nargs="*", help="track names (default: all shared tracks)")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override an SQPOptions field, e.g. --set penalty_init=100 (repeatable)",
    )
    args = parser.parse_args(argv)
    fields = {f.name for f in dataclasses.fields(SQPOptions)}
    overrides: dict[str, object] = {"qp": DEFAULT_QP}
    for item in args.set:
        key, sep, text = item.partition("=")
        if not sep or key not in fields:
            print(
                f"cold_sqp: --set {item!r}: give KEY=VALUE with an SQPOptions field",
                file=sys.stderr,
            )
            return 2
        try:
            overrides[key] = json.loads(text)
        except json.JSONDecodeError:
            overrides[key] = text
    names = args.tracks or sorted(p.stem for p in DATA.glob("*.csv"))
    if not names:
        print(f"cold_sqp: no tracks at {DATA}", file=sys.stderr)
        return 2
    vehicle = load_vehicle("devbot")
    for name in names:
        path = DATA / f"{name}.csv"
        if not path.is_file():
            print(f"cold_sqp: no track {path}", file=sys.stderr)
            return 2
        track = Track.from_csv(path, ds_m=args.ds)
        nlp = build_nlp(track, build_model(vehicle, "double_track"))
        params = nlp.fit_friction(track, FrictionMap.constant(1.0))[0]
        w0 = initial_guess(nlp, params)
        sqp = SQPSolver(nlp, SQPOptions(**overrides))
        t0 = time.perf_counter()
        res = sqp.solve(params, w0)
        t = time.perf_counter() - t0
        lap = nlp.lap_time(res.w, params)
        print(
            f"{name:18s} {res.status:14s} it {res.iterations:4d} lap {lap:.4f} t {t:6.1f}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
