"""Issue 3's "must show" numbers on Berlin with the IPOPT reference.

Items (``--only`` takes a comma-separated list of these numbers):

1. double track, mu = 1: status, max violation, forward-integration drift;
2. model study (paper Section 6.1): single_track, double_track_no_transfer and
   torque_vectoring against double_track;
3. Table 1: friction maps varmue09-11 and varmue08-12 against mu = 1;
4. the oil-spot scenario (mu = 0.1 spot after its update) and the same spot at mu = 0;
5. tum_racecar with its own [discretisation];
6. build and IPOPT time of case 1, and where IPOPT's time goes.

Run ``python benchmarks/paper.py`` (all items, about 10-15 minutes on 2 cores) or
``--quick`` (ds = 6 m instead of 3 m: a smoke run, numbers not comparable with the
paper's).  Every solve is a cold IPOPT start; one solve runs at a time.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from seqlap.friction import CirclePatch, FrictionBasis, load_friction_files, load_scenario
from seqlap.planner import Planner
from seqlap.solution import forward_check
from seqlap.track import Track
from seqlap.vehicle import load_vehicle

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
BERLIN = DATA / "tracks" / "berlin_2018.csv"
MAPS = DATA / "frictionmaps"
PAPER_MODEL_STUDY = {  # lap-time gains reported in the paper, Section 6.1 [s]
    "single_track": 4.57,
    "double_track_no_transfer": 3.60,
    "torque_vectoring": 1.27,
}

_TRACKS: dict[tuple[float, float | None], Track] = {}


def berlin(ds: float, smoothing: float | None = None) -> Track:
    """The prepared Berlin track (cached per ds and smoothing)."""
    key = (ds, smoothing)
    if key not in _TRACKS:
        _TRACKS[key] = Track.from_csv(BERLIN, ds_m=ds, smoothing=smoothing)
    return _TRACKS[key]


def solve(
    track,
    vehicle="devbot",
    friction=1.0,
    model="double_track",
    tyre_friction="reference",
    erode_m=0.0,
):
    """One cold IPOPT solve; returns (planner, solution)."""
    planner = Planner(
        track,
        vehicle,
        friction,
        model=model,
        solver="ipopt",
        tyre_friction=tyre_friction,
        basis=FrictionBasis(erode_m=erode_m),
    )
    return planner, planner.solve()


def line(sol, label: str) -> str:
    return (
        f"{label:34s} {sol.status:10s} lap {sol.lap_time_s:8.3f} s  it {sol.iterations:5d}  "
        f"solve {sol.solve_time_s:6.1f} s  build {sol.build_time_s:5.1f} s  "
        f"viol {sol.max_violation:.1e}"
    )


def item1(ds: float, cache: dict) -> None:
    print("\n## 1. Berlin, devbot, double track, mu = 1")
    planner, sol = solve(berlin(ds))
    cache["base"] = (planner, sol)
    print(line(sol, "double_track mu=1"))
    for every, label in ((None, "whole lap from X_0"), (1, "restarted at every s_k")):
        fc = forward_check(planner.nlp, planner._params, sol, planner.track, restart_every=every)
        print(
            f"forward check, {label}: {fc['message']}; lap {fc['lap_time_s']:.3f} s, drift "
            f"{fc['lap_time_drift_pct']:+.4f} %, max n drift {fc['max_n_drift_m']:.3g} m, "
            f"max v drift {fc['max_v_drift_mps']:.3g} m/s"
        )


def base(ds: float, cache: dict):
    if "base" not in cache:
        cache["base"] = solve(berlin(ds))
    return cache["base"]


def item2(ds: float, cache: dict) -> None:
    print("\n## 2. Model study (paper Section 6.1)")
    _, ref = base(ds, cache)
    print(line(ref, "double_track"))
    print(f"{'model':26s} {'status':10s} {'lap [s]':>9s} {'vs double [s]':>14s} {'paper [s]':>10s}")
    for model, paper in PAPER_MODEL_STUDY.items():
        _, sol = solve(berlin(ds), model=model)
        print(line(sol, model))
        print(
            f"{model:26s} {sol.status:10s} {sol.lap_time_s:9.3f} "
            f"{ref.lap_time_s - sol.lap_time_s:14.3f} {paper:10.2f}"
        )


def _deltas(sol, ref) -> str:
    dv = np.abs(sol.v_mps - ref.v_mps)
    dn = np.abs(sol.n_m - ref.n_m)
    return (
        f"dt {sol.lap_time_s - ref.lap_time_s:+7.3f} s  dv mean {dv.mean():.3f} max {dv.max():.3f} "
        f"m/s  dn mean {dn.mean():.3f} max {dn.max():.3f} m"
    )


def item3(ds: float, cache: dict) -> None:
    print("\n## 3. Table 1: variable friction maps against mu = 1")
    _, ref = base(ds, cache)
    tpamap = MAPS / "berlin_2018_tpamap.csv"
    for name in ("varmue09-11", "varmue08-12"):
        fmap = load_friction_files([tpamap, MAPS / f"berlin_2018_{name}_tpadata.json"])
        _, sol = solve(berlin(ds), friction=fmap)
        print(line(sol, name))
        print(f"{name:14s} {_deltas(sol, ref)}")


def _spot_report(sol, circle: CirclePatch, friction) -> str:
    """How close the wheels come to the spot, and the map's mu under them."""
    veh = load_vehicle(sol.vehicle)
    half_f, half_r = 0.5 * veh.track_width_front_m, 0.5 * veh.track_width_rear_m
    offsets = ((veh.lf_m, half_f), (veh.lf_m, -half_f), (-veh.lr_m, half_r), (-veh.lr_m, -half_r))
    c, s_ = np.cos(sol.psi_rad), np.sin(sol.psi_rad)
    gaps, mus = [], []
    for along, left in offsets:
        xw = sol.x_m + c * along - s_ * left
        yw = sol.y_m + s_ * along + c * left
        gaps.append(np.hypot(xw - circle.x_m, yw - circle.y_m) - circle.radius_m)
        mus.append(friction.mu(xw, yw))
    gap = float(np.min(gaps))
    verdict = "no wheel on the spot" if gap > 0 else "a wheel ON the spot"
    return (
        f"{verdict}: closest wheel {gap:+.2f} m from the spot's edge, lowest map mu under a "
        f"wheel {float(np.min(mus)):.3f} (fitted {float(np.min(sol.mu_wheel)):.3f})"
    )


def item4(ds: float, cache: dict) -> None:
    print("\n## 4. Oil spot (berlin_oil_spot) and the same spot at mu = 0")
    scen = load_scenario(DATA / "scenarios" / "berlin_oil_spot.json")
    circle = next(p for p in scen.update if isinstance(p, CirclePatch))
    track = berlin(ds)
    _, before = solve(track, friction=scen.friction)
    print(line(before, "tpamap, before the update"))
    zero = CirclePatch(circle.x_m, circle.y_m, circle.radius_m, 0.0)
    cases = (
        ("mu = 0.1 spot", scen.friction_updated),
        ("mu = 0 spot", scen.friction.patched((zero,))),
    )
    # the paper's formulation; then per-wheel tyre friction with a fit eroded by 1 m
    for mode, erode in (("reference", 0.0), ("wheel", 1.0)):
        print(f"tyre friction: {mode}, friction fit eroded by {erode:g} m")
        for label, friction in cases:
            _, sol = solve(track, friction=friction, tyre_friction=mode, erode_m=erode)
            print(line(sol, f"  {label}"))
            if sol.status in ("optimal", "acceptable"):
                print("     ", _spot_report(sol, circle, friction), "|", _deltas(sol, before))


def item5(ds: float, cache: dict, quick: bool) -> None:
    print("\n## 5. tum_racecar with its own [discretisation]")
    veh = load_vehicle("tum_racecar")
    disc = veh.discretisation
    ds_v = 2.0 * disc.ds_m if quick else disc.ds_m
    track = Track.from_csv(BERLIN, ds_m=ds_v, smoothing=disc.smoothing)
    print(f"ds = {track.ds_m:.3f} m, smoothing = {disc.smoothing}, {track.n_points} intervals")
    _, sol = solve(track, vehicle=veh)
    print(line(sol, "tum_racecar double_track mu=1"))


def item6(ds: float, cache: dict) -> None:
    print("\n## 6. Build and IPOPT time of case 1")
    t0 = time.perf_counter()
    planner, sol = solve(berlin(ds))
    total = time.perf_counter() - t0
    stats = planner._solver._solver(False).stats()
    print(line(sol, "double_track mu=1 (cold)"))
    print(
        f"build {planner.build_time_s:.2f} s, IPOPT {sol.solve_time_s:.2f} s, total {total:.1f} s"
    )
    t_fun = sum(
        float(v) for k, v in stats.items() if k.startswith("t_wall_nlp_") and k != "t_wall_nlp"
    )
    t_total = float(stats.get("t_wall_total", sol.solve_time_s))
    for key in ("nlp_f", "nlp_g", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l"):
        calls = stats.get(f"n_call_{key}", 0)
        wall = float(stats.get(f"t_wall_{key}", 0.0))
        print(f"  {key:11s} {calls:5d} calls {wall:7.2f} s")
    print(
        f"  function evaluations {t_fun:.2f} s, IPOPT itself (mostly MUMPS) "
        f"{t_total - t_fun:.2f} s of {t_total:.2f} s"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="ds = 6 m: a fast smoke run")
    parser.add_argument("--only", default="1,2,3,4,5,6", help="items to run, e.g. 1,6")
    args = parser.parse_args(argv)
    if not BERLIN.is_file():
        print(f"needs the shared data at {DATA}", file=sys.stderr)
        return 2
    items = {int(s) for s in args.only.split(",") if s.strip()}
    ds = 6.0 if args.quick else 3.0
    cache: dict = {}
    print(f"Berlin, devbot, IPOPT (MUMPS), ds = {ds} m{' (quick)' if args.quick else ''}")
    for item in sorted(items):
        if item == 5:
            item5(ds, cache, args.quick)
        else:
            {1: item1, 2: item2, 3: item3, 4: item4, 6: item6}[item](ds, cache)
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
