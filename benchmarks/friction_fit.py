"""Benchmark of the per-wheel friction fit on Berlin (paper Section 4.3).

Run ``python benchmarks/friction_fit.py``.  Prints the time to load the Berlin
friction maps, the time of sampling + fitting (median of several runs) with Gaussian
and linear bases, and the fit errors, against the goal of <= 0.3 s for the Gaussian
fit on the replanning path; then the refit of each scenario's update by a fitter that
holds the plan's map (a replan's case: only the new patches are applied and
refitted).  Skips with a message if ``../shared/data`` is absent.
"""

from __future__ import annotations

import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
GOAL_S = 0.3
FIT_RUNS = 7
LOAD_RUNS = 3
MAPS = ("berlin_2018_varmue09-11", "berlin_2018_varmue08-12")


def median_time(func: Callable[[], Any], runs: int) -> tuple[float, Any]:
    """Median wall time (s) of ``runs`` calls of ``func`` and the last result."""
    times = []
    result = None
    for _ in range(runs):
        start = time.perf_counter()
        result = func()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


def main() -> int:
    if not DATA.is_dir():
        print(f"skipped: the shared data folder {DATA} is absent")
        return 0
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from seqlap.friction import (
        FrictionBasis,
        FrictionMap,
        WheelFrictionFitter,
        fit_wheel_friction,
        load_scenario,
    )
    from seqlap.track import Track
    from seqlap.vehicle import load_vehicle

    track = Track.from_csv(DATA / "tracks" / "berlin_2018.csv", ds_m=3.0)
    vehicle = load_vehicle("devbot")
    n_lo, n_hi = track.lateral_bounds(vehicle.width_m / 2 + vehicle.safety_margin_m)
    print(
        f"Berlin 2018, ds = 3 m: N = {track.x_m.size} grid points, CoG range "
        f"{(n_hi - n_lo).min():.1f}..{(n_hi - n_lo).max():.1f} m wide; vehicle devbot"
    )
    bases = {"gaussian": FrictionBasis(), "linear": FrictionBasis("linear")}
    gauss = bases["gaussian"]
    print(
        f"Gaussian basis: n_gauss = {gauss.n_gauss}, sigma = {gauss.sigma_scale} x centre "
        f"spacing, dn = {gauss.dn_m} m; timings: median of {FIT_RUNS} runs\n"
    )

    verdicts = []
    maps = DATA / "frictionmaps"
    for name in MAPS:
        load_s, fmap = median_time(
            lambda name=name: FrictionMap.from_tpa(
                maps / "berlin_2018_tpamap.csv", maps / f"{name}_tpadata.json"
            ),
            LOAD_RUNS,
        )
        print(f"{name}: map load {load_s:.3f} s (median of {LOAD_RUNS})")
        for kind, basis in bases.items():
            fit_s, fit = median_time(
                lambda fmap=fmap, basis=basis: fit_wheel_friction(track, vehicle, fmap, basis),
                FIT_RUNS,
            )
            rms = " ".join(f"{e:.5f}" for e in fit.rms_error)
            worst = " ".join(f"{e:.4f}" for e in fit.max_error)
            print(
                f"  {kind:8s} sampling+fit {fit_s:.3f} s   RMS error (fl fr rl rr) {rms}   "
                f"max error {worst}"
            )
            if kind == "gaussian":
                verdicts.append((f"{name} gaussian", fit_s))

    scenario = load_scenario(DATA / "scenarios" / "berlin_oil_spot.json")
    updated = scenario.friction_updated
    fit_s, fit = median_time(lambda: fit_wheel_friction(track, vehicle, updated), FIT_RUNS)
    print(
        f"{scenario.name} (tpamap + circle patch): gaussian sampling+fit {fit_s:.3f} s, "
        f"max error {fit.max_error.max():.3f} (a 6 m spot of mu 0.1 is a step across the width)"
    )
    verdicts.append((f"{scenario.name} gaussian", fit_s))
    # a replan's refit: the planner's fitter holds the plan's map, the update adds patches
    for path in sorted((DATA / "scenarios").glob("*.json")):
        sc = load_scenario(path)
        fitter = WheelFrictionFitter(track, vehicle, gauss)
        times = []
        for _ in range(FIT_RUNS):
            fitter.fit(sc.friction)
            start = time.perf_counter()
            fitter.fit(sc.friction.patched(sc.update))
            times.append(time.perf_counter() - start)
        print(
            f"{sc.name}: refit of the update by a fitter holding the plan's map "
            f"{statistics.median(times) * 1e3:.1f} ms"
        )

    print(f"\ngoal: Gaussian sampling + fit <= {GOAL_S} s")
    for label, seconds in verdicts:
        print(f"  {'PASS' if seconds <= GOAL_S else 'MISS'}  {label}: {seconds:.3f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
