"""Cold solves and replans on generated circuits: the SQP against IPOPT off the shared data.

    python benchmarks/synthetic_circuits.py [--seeds 0-7] [--updates 4] [--out FILE.md]
        [--vehicle devbot] [--model double_track]

Each seed draws a closed circuit (a radius of 120-320 m modulated by random harmonics
2-10, corners down to a 14 m radius, clockwise or anticlockwise; widths 7-14 m
varying along the lap; 1-2.5 km), prepared at ds = 3 m.  devbot, double track
(or ``--vehicle``, ``--model``), mu = 1: the SQP (no IPOPT fallback) and IPOPT each
solve it cold from the default guess, one row per circuit with both laps and their
difference.  Then ``--updates`` random circles (radius 8-40 m, mu 0.3-1.2, near the
centre line) arrive one after the other and the SQP replans each with
``window="auto"``: one row per update.
With ``--check``, IPOPT then solves the map after the last update cold, from the
default guess, and a third table compares its lap with the replans' (the issue's
"within 0.01 s of a cold IPOPT check").  Writes the tables to ``--out`` (default
``benchmarks/results/synthetic_circuits.md``).  Needs no data files.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from seqlap import CirclePatch, Planner, Track
from seqlap.errors import InputError
from seqlap.model import MODELS

OUT = Path(__file__).resolve().parent / "results" / "synthetic_circuits.md"
#: Points of the drawn centre line (every fourth is handed to Track.from_points).
N_DRAW = 2000
#: Tightest corner radius [m] a drawn circuit may have.
MIN_RADIUS_M = 14.0


def circuit(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Centre line x, y [m] and widths right, left [m] (M,) of circuit ``seed``."""
    rng = np.random.default_rng(seed)
    theta = np.linspace(0.0, 2.0 * np.pi, N_DRAW, endpoint=False)
    for _ in range(200):
        radius_m = rng.uniform(120.0, 320.0)
        shape = np.ones_like(theta)
        for k in range(2, 11):
            shape += rng.uniform(0.0, 0.35 / k**0.9) * np.cos(k * theta + rng.uniform(0, 2 * np.pi))
        x, y = radius_m * shape * np.cos(theta), radius_m * shape * np.sin(theta)
        if rng.random() < 0.5:
            x = -x  # clockwise
        dx, dy = np.gradient(x), np.gradient(y)
        ddx, ddy = np.gradient(dx), np.gradient(dy)
        kappa = (dx * ddy - dy * ddx) / (dx**2 + dy**2) ** 1.5
        if np.max(np.abs(kappa)) > 1.0 / MIN_RADIUS_M or np.min(shape) < 0.3:
            continue  # too tight, or nearly through the centre
        w_right = rng.uniform(3.5, 7.0) + rng.uniform(0, 1) * np.sin(3 * theta + rng.uniform(0, 6))
        w_left = rng.uniform(3.5, 7.0) + rng.uniform(0, 1) * np.cos(2 * theta + rng.uniform(0, 6))
        keep = slice(None, None, 4)
        return x[keep], y[keep], w_right[keep], w_left[keep]
    raise RuntimeError(f"seed {seed}: no circuit within the limits in 200 draws")


def _where(sol) -> str:
    """Where a ``window="auto"`` replan was solved, from its ``stats["window"]``: the
    windows' lengths, or the full lap and why (no friction changed, the changes span
    too much, or the window did not converge, with its status and iterations)."""
    window = sol.stats.get("window") or {}
    if "full_lap" in window:
        tried = window.get("attempt")
        extra = f", {tried['iterations']} it" if tried else ""
        return f"full lap ({window['full_lap']}{extra})"
    return " + ".join(f"{w['length_m']:.0f} m" for w in sol.windows()) or "full lap"


def _seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out.extend(range(int(lo), int(hi or lo) + 1))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0-7", help="e.g. 0-7 or 1,3,5 (default 0-7)")
    parser.add_argument("--updates", type=int, default=4, help="friction updates per circuit")
    parser.add_argument(
        "--check", action="store_true", help="cold IPOPT on each circuit's last map"
    )
    parser.add_argument("--vehicle", default="devbot", help="preset name or TOML file")
    parser.add_argument("--model", default="double_track", choices=sorted(MODELS))
    parser.add_argument("--out", default=str(OUT))
    args = parser.parse_args(argv)
    try:
        seeds = _seeds(args.seeds)
    except ValueError:
        print(
            f"synthetic_circuits: --seeds {args.seeds!r}: give e.g. 0-7 or 1,3,5", file=sys.stderr
        )
        return 2
    cold = [
        "| seed | length (m) | N | SQP | SQP it | SQP lap (s) | IPOPT | IPOPT it | IPOPT lap (s) "
        "| SQP - IPOPT (s) | (%) |",
        "| --- " * 11 + "|",
    ]
    replans = [
        "| seed | update | radius (m) | mu | status | iterations | time (s) | lap (s) | window |",
        "| --- " * 9 + "|",
    ]
    checks = [
        "| seed | replans' lap (s) | cold IPOPT | IPOPT it | IPOPT lap (s) | replans - IPOPT (s) |",
        "| --- " * 6 + "|",
    ]
    car = {"vehicle": args.vehicle, "model": args.model}
    for seed in seeds:
        track = Track.from_points(*circuit(seed), ds_m=3.0, name=f"synthetic{seed}")
        try:
            planner = Planner(track, friction=1.0, solver="sqp", fallback=False, **car)
        except InputError as exc:
            print(f"synthetic_circuits: {exc}", file=sys.stderr)
            return 2
        sqp = planner.solve()
        ipopt = Planner(track, friction=1.0, solver="ipopt", **car).solve()
        gap = sqp.lap_time_s - ipopt.lap_time_s
        cold.append(
            f"| {seed} | {track.length_m:.0f} | {track.n_points} | {sqp.status} | {sqp.iterations} "
            f"| {sqp.lap_time_s:.4f} | {ipopt.status} | {ipopt.iterations} "
            f"| {ipopt.lap_time_s:.4f} | {gap:+.4f} | {100 * gap / ipopt.lap_time_s:+.3f} |"
        )
        print(cold[-1], flush=True)
        rng = np.random.default_rng(1000 + seed)
        for u in range(args.updates):
            k = int(rng.integers(track.n_points))
            patch = CirclePatch(
                float(track.x_m[k] + rng.normal(0.0, 3.0)),
                float(track.y_m[k] + rng.normal(0.0, 3.0)),
                float(rng.uniform(8.0, 40.0)),
                mu=float(rng.uniform(0.3, 1.2)),
            )
            sol = planner.replan([patch], window="auto")
            where = _where(sol)
            replans.append(
                f"| {seed} | {u} | {patch.radius_m:.0f} | {patch.mu:.2f} | {sol.status} "
                f"| {sol.iterations} | {sol.stats['total_time_s']:.2f} | {sol.lap_time_s:.4f} "
                f"| {where} |"
            )
            print(replans[-1], flush=True)
        if args.check and args.updates > 0:
            check = Planner(track, friction=planner.friction, solver="ipopt", **car).solve()
            checks.append(
                f"| {seed} | {sol.lap_time_s:.4f} | {check.status} | {check.iterations} "
                f"| {check.lap_time_s:.4f} | {sol.lap_time_s - check.lap_time_s:+.4f} |"
            )
            print(checks[-1], flush=True)
    flags = " --check" if args.check else ""
    for option, value in car.items():
        if value != parser.get_default(option):
            flags += f" --{option} {value}"
    text = (
        f"`python benchmarks/synthetic_circuits.py --seeds {args.seeds} --updates "
        f"{args.updates}{flags}`\n\nCold solves:\n\n" + "\n".join(cold) + "\n\nReplans (the SQP, "
        '`window="auto"`, one update after the other):\n\n' + "\n".join(replans) + "\n"
    )
    if len(checks) > 2:
        text += (
            "\nThe map after the last update, solved cold by IPOPT:\n\n" + "\n".join(checks) + "\n"
        )
    Path(args.out).write_text(text, encoding="utf-8")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
