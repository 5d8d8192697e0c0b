"""Cold solves of every shared track with default settings: SQP against IPOPT.

    python benchmarks/all_tracks.py [--qp piqp] [--ds 3] [--tracks A,B,...]
                                    [--max-length-m L] [--out FILE.md]
    python benchmarks/all_tracks.py --merge A.md,B.md --out FILE.md

For each track (shortest first): devbot, double track, mu = 1, the track's default
preparation at ``--ds``; IPOPT and the SQP each solve from the same initial guess.
One row per track with the length, both lap times and their difference (s and %),
iterations, solve wall times (builds excluded) and the time ratio SQP / IPOPT.  Rows
are printed and written to ``benchmarks/results/all_tracks.md`` as they finish, so a
partial run still leaves its table.  Needs ``../shared/data``.

``--merge`` joins the tables of runs made in parallel (one per core, each with its
own ``--tracks`` and ``--out``) into one, sorted by length; where a track is in more
than one table, the last one given wins.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from reference.ipopt import IpoptSolver
from seqlap.collocation import build_nlp
from seqlap.friction import FrictionMap
from seqlap.guess import initial_guess
from seqlap.model import build_model
from seqlap.planner import DEFAULT_QP
from seqlap.sqp.solver import SQPOptions, SQPSolver
from seqlap.track import Track
from seqlap.vehicle import load_vehicle

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
OUT = Path(__file__).resolve().parent / "results" / "all_tracks.md"
HEAD = (
    "| track | length (m) | N | IPOPT status | IPOPT lap (s) | SQP status | SQP lap (s) "
    "| SQP - IPOPT (s) | (%) | iterations IPOPT / SQP | time IPOPT (s) | time SQP (s) "
    "| SQP / IPOPT |\n" + "| --- " * 13 + "|"
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--qp", default=DEFAULT_QP)
    parser.add_argument("--ds", type=float, default=3.0)
    parser.add_argument("--tracks", default="", help="comma-separated track names (stems)")
    parser.add_argument("--max-length-m", type=float, default=float("inf"))
    parser.add_argument("--out", default=str(OUT), help=f"Markdown table (default {OUT})")
    parser.add_argument("--merge", default="", help="comma-separated tables to join into --out")
    args = parser.parse_args(argv)
    if args.merge:
        return merge([Path(f) for f in args.merge.split(",") if f], Path(args.out))
    paths = sorted((DATA / "tracks").glob("*.csv"))
    if not paths:
        print(f"all_tracks: no tracks at {DATA / 'tracks'}", file=sys.stderr)
        return 2
    wanted = {t for t in args.tracks.split(",") if t}
    tracks = []  # (length [m], track)
    for path in paths:
        if wanted and path.stem not in wanted:
            continue
        track = Track.from_csv(path, ds_m=args.ds)
        length = track.summary()["length_m"]
        if length <= args.max_length_m:
            tracks.append((length, track))
    tracks.sort(key=lambda lt: lt[0])
    vehicle = load_vehicle("devbot")
    rows = [HEAD]
    print(HEAD, flush=True)
    for length, track in tracks:
        nlp = build_nlp(track, build_model(vehicle, "double_track"))
        params = nlp.fit_friction(track, FrictionMap.constant(1.0))[0]
        w0 = initial_guess(nlp, params)
        ipopt = IpoptSolver(nlp)  # builds (and JIT-compiles) outside the timing
        t0 = time.perf_counter()
        ref = ipopt.solve(params, w0)
        t_ipopt = time.perf_counter() - t0
        sqp = SQPSolver(nlp, SQPOptions(qp=args.qp))
        t0 = time.perf_counter()
        res = sqp.solve(params, w0)
        t_sqp = time.perf_counter() - t0
        lap_i, lap_s = nlp.lap_time(ref.w, params), nlp.lap_time(res.w, params)
        row = (
            f"| {track.name} | {length:.0f} | {nlp.n_intervals} | {ref.status} | {lap_i:.3f} "
            f"| {res.status} | {lap_s:.3f} | {lap_s - lap_i:+.4f} | "
            f"{100 * (lap_s - lap_i) / lap_i:+.3f} | {ref.iterations} / {res.iterations} "
            f"| {t_ipopt:.1f} | {t_sqp:.1f} | {t_sqp / t_ipopt:.2f} |"
        )
        rows.append(row)
        print(row, flush=True)
        note = (
            f"\ndevbot, double track, mu = 1, ds {args.ds} m, SQP back end {args.qp}; "
            f"{len(rows) - 1} of {len(tracks)} tracks done. Command: python "
            "benchmarks/all_tracks.py"
            + (f" --tracks {args.tracks}" if wanted else "")
            + (f" --max-length-m {args.max_length_m:g}" if args.max_length_m < 1e9 else "")
            + "\n"
        )
        Path(args.out).write_text("\n".join(rows) + "\n" + note)
    return 0


def merge(tables: list[Path], out: Path) -> int:
    """Join the rows of ``tables`` (this script's Markdown output) into ``out``, by length."""
    rows: dict[str, str] = {}
    for table in tables:
        if not table.is_file():
            print(f"all_tracks: --merge: no table at {table}", file=sys.stderr)
            return 2
        for line in table.read_text().splitlines():
            cells = [c.strip() for c in line.strip("|").split("|")]
            if line.startswith("| ") and len(cells) == 13 and cells[1].isdigit():
                rows[cells[0]] = line
    ordered = sorted(rows.values(), key=lambda line: int(line.split("|")[2]))
    sources = ", ".join(t.name for t in tables)
    note = f"\n{len(ordered)} tracks, merged from {sources} (see each for its command).\n"
    out.write_text("\n".join([HEAD, *ordered]) + "\n" + note)
    print(f"all_tracks: {len(ordered)} rows -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
