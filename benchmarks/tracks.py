"""Prepare every shared track with the default settings and print one table.

Run ``python benchmarks/tracks.py``.  Columns: length (m), grid points N, max |kappa|
(rad/m), min/max total width (m), median/max distance of the reconstructed
boundaries to the original ones (m), load time (s).  Needs ``../shared/data``
(relative to the repository); says so and exits 0 when it is absent.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def main() -> int:
    """Print the table; returns the exit code (0, also when the data is absent)."""
    tracks_dir = SHARED_DATA / "tracks"
    paths = sorted(tracks_dir.glob("*.csv"))
    if not paths:
        print(f"no shared tracks at {tracks_dir}; skipping the track benchmark")
        return 0
    from seqlap.errors import InputError
    from seqlap.track import Track

    header = (
        f"{'track':<18} {'length_m':>9} {'N':>5} {'kappa_max':>9} {'w_min_m':>7} "
        f"{'w_max_m':>7} {'dev_med_m':>9} {'dev_max_m':>9} {'load_s':>7}"
    )
    print(header)
    print("-" * len(header))
    failures = 0
    for path in paths:
        start = time.perf_counter()
        try:
            track = Track.from_csv(path)
        except InputError as exc:
            failures += 1
            print(f"{path.stem:<18} FAILED: {exc}")
            continue
        load_s = time.perf_counter() - start
        s = track.summary()
        print(
            f"{path.stem:<18} {s['length_m']:9.1f} {s['n_points']:5d} {s['kappa_max']:9.4f} "
            f"{s['width_min_m']:7.2f} {s['width_max_m']:7.2f} "
            f"{s['boundary_deviation_median_m']:9.4f} {s['boundary_deviation_max_m']:9.3f} "
            f"{load_s:7.3f}"
        )
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
