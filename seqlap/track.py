"""Race tracks: reading, smoothing and the curvilinear description of the reference line.

A track is a closed reference line with track widths to the left and right of it.
The preparation follows Section 3.3 of Christ et al. (2019) and TUM's open-source
optimiser:

1. read the centre line ``x, y`` and the widths to the right and left (TUM's CSV
   format, or arrays), build the original left/right boundary polylines from them;
2. interpolate the centre line linearly to a step of about 1 m;
3. smooth it by approximate spline regression: a periodic cubic smoothing spline
   (:func:`scipy.interpolate.splprep` with ``per=1, k=3, s=smoothing``);
4. re-parametrise the spline by arc length and sample it on a uniform grid
   ``s_k = k * ds_m`` whose step divides the lap length exactly;
5. re-measure the track widths from the smoothed line along its normals by
   intersecting them with the original boundary polylines, so the boundaries stay
   where they were although the reference line moved;
6. where the line still bends too tightly for the track (``1 - n*kappa < 0.1`` at
   the inner boundary, typically at hairpins whose inner boundary is nearly a
   point), low-pass filter the interpolated points locally (Gaussian, 4 m) and
   repeat from step 3, up to 10 times; refuse the track if ``1 - n*kappa <= 0``
   remains anywhere inside it.

Conventions (SI units throughout): ``s`` is the arc length along the reference line in
metres, the heading ``theta`` is the angle of the tangent to the x axis in radians
(unwrapped, continuous along the lap), the curvature ``kappa = dtheta/ds`` in rad/m is
positive when the line turns left, the lateral coordinate ``n`` is positive to the
left of the driving direction.  A point at ``(s, n)`` is ``r(s) + n * normal_left(s)``;
the curvilinear coordinates are valid where ``1 - n * kappa(s) > 0``.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import interpolate, spatial

from seqlap.errors import InputError

__all__ = ["DEFAULT_SMOOTHING", "Track", "TrackPoints"]

#: Default smoothing factor ``s`` of :func:`scipy.interpolate.splprep`: the allowed sum
#: of squared distances (m^2) between the smoothed line and the 1 m-interpolated one
#: (TUM's value; hairpins too tight for it are smoothed further locally, see above).
DEFAULT_SMOOTHING = 10.0

_INTERP_STEP_M = 1.0  # step of the linear interpolation before the spline regression
_MIN_GRID_INTERVALS = 20  # fewest grid intervals accepted for a lap
# most grid intervals accepted for a lap: a guard against a mistyped ds (0.003 for 3).
# Berlin at ds 0.5 m, 4,653 intervals, builds its planner in 5 s and 0.75 GB, and the
# NLP grows with the intervals
_MAX_GRID_INTERVALS = 10_000
_MIN_RAW_POINTS = 4  # fewest distinct raw points of a closed centre line
_SAME_POINT_TOL_M = 1e-6  # points closer than this are "the same point"
_ARC_SUBSTEPS = 4  # arc-length table intervals per interpolated point
_METRIC_OVERSAMPLING = 4  # 1 - n*kappa is checked on a grid this much finer than ds
_METRIC_TARGET = 0.1  # smooth more locally where 1 - n*kappa at the inner boundary is lower
_ADAPT_ROUNDS = 10  # at most this many rounds of local pre-filtering
_ADAPT_SIGMA_M = 4.0  # standard deviation (m) of the Gaussian pre-filter
_ADAPT_RADIUS_M = 25.0  # pre-filter the points within this arc length (m) of tight places
_GRAZE_M = 2.0  # a normal missing the boundary by at most this much (m) still measures it
_EXAMPLE_SMOOTHING = 0.1  # the example is exact geometry: fit it closely (m^2)
# a smoothed line shorter than this share of the raw one has collapsed (to a point)
_COLLAPSED_SHARE = 1e-3
# a closing segment longer than this many median spacings, and than this many times the
# longest other segment, means the file is open (cut short), not a closed circuit
_OPEN_GAP_MEDIANS = 10.0
_OPEN_GAP_LONGEST = 2.0
_CSV_COLUMNS = "x_m,y_m,w_tr_right_m,w_tr_left_m"
_COLUMN_NAMES = ("x_m", "y_m", "w_tr_right_m", "w_tr_left_m")

FloatArray = NDArray[np.float64]
_Where = Callable[[int], str]  # raw point index -> "line 17" / "point 16"


@dataclass(frozen=True, eq=False)
class TrackPoints:
    """The reference line evaluated at arbitrary arc lengths (see :meth:`Track.at`).

    Every array has the shape ``S`` of the queried ``s_m``; ``normal_left`` has shape
    ``S + (2,)``.

    Attributes:
        x_m, y_m: position of the reference line (m).
        heading_rad: tangent angle to the x axis (rad), continuous along the lap.
        kappa_radpm: curvature (rad/m), positive when turning left.
        normal_left: unit normal pointing to the left of the driving direction.
    """

    x_m: FloatArray
    y_m: FloatArray
    heading_rad: FloatArray
    kappa_radpm: FloatArray
    normal_left: FloatArray


@dataclass(frozen=True, eq=False)
class _ArcLengthSpline:
    """The smoothing spline ``r(u)`` plus the map from arc length to its parameter.

    ``u(s) = s / length + correction(s)`` with a periodic cubic ``correction``
    interpolating an accurate arc-length table, so ``r(u(s))`` is parametrised by arc
    length to far better than a millimetre.
    """

    tck: tuple
    length_m: float
    correction: interpolate.CubicSpline

    def param(self, s_m: FloatArray) -> FloatArray:
        """Spline parameter in [0, 1) of arc lengths ``s_m`` (m, any shape, wrapped)."""
        s_mod = np.mod(s_m, self.length_m)
        return np.mod(s_mod / self.length_m + self.correction(s_mod), 1.0)

    def derivatives(self, s_m: FloatArray) -> tuple[FloatArray, ...]:
        """``x, y, x', y', x'', y''`` (derivatives with respect to u) at ``s_m``."""
        u = self.param(np.ravel(s_m))
        x, y = interpolate.splev(u, self.tck)
        dx, dy = interpolate.splev(u, self.tck, der=1)
        ddx, ddy = interpolate.splev(u, self.tck, der=2)
        shape = np.shape(s_m)
        return tuple(np.reshape(a, shape) for a in (x, y, dx, dy, ddx, ddy))


@dataclass(frozen=True, eq=False)
class Track:
    """A closed race track on a uniform arc-length grid (build it with a classmethod).

    ``N`` is the number of grid points; grid point ``N`` (at ``s = length_m``) is grid
    point 0.  ``M`` is the number of original (raw) centre-line points.  Arrays are
    read-only.

    Attributes:
        name: short name (the file stem for CSV files).
        source: the file path, ``"arrays"`` or ``"built-in example"``.
        ds_m: grid step (m), ``length_m / N`` exactly.
        length_m: lap length of the smoothed reference line (m).
        smoothing: the spline smoothing factor used (m^2, see :data:`DEFAULT_SMOOTHING`).
        s_m: (N,) arc length of the grid points, ``k * ds_m`` (m).
        x_m, y_m: (N,) reference line (m).
        heading_rad: (N,) tangent angle (rad), unwrapped.
        kappa_radpm: (N,) curvature (rad/m), positive turning left.
        normal_left: (N, 2) unit normal to the left of the driving direction.
        width_left_m, width_right_m: (N,) distance (m, > 0) from the reference line to
            the left boundary along ``normal_left`` and to the right boundary along
            ``-normal_left``.
        raw_left_m, raw_right_m: (M, 2) the original boundary polylines (m), closed
            (the last vertex connects to the first).
    """

    name: str
    source: str
    ds_m: float
    length_m: float
    smoothing: float
    s_m: FloatArray
    x_m: FloatArray
    y_m: FloatArray
    heading_rad: FloatArray
    kappa_radpm: FloatArray
    normal_left: FloatArray
    width_left_m: FloatArray
    width_right_m: FloatArray
    raw_left_m: FloatArray
    raw_right_m: FloatArray
    _line: _ArcLengthSpline = field(repr=False)

    @property
    def n_points(self) -> int:
        """Number ``N`` of grid points (= number of grid intervals of the closed lap)."""
        return int(self.s_m.size)

    # ------------------------------------------------------------------ evaluation
    def at(self, s_m: ArrayLike) -> TrackPoints:
        """Evaluate the smoothed reference line at arc lengths ``s_m`` (m, any shape).

        ``s_m`` wraps around the lap (``s`` and ``s + length_m`` are the same place);
        the heading continues across the start line (it grows by the total turning
        angle, +-2*pi, per lap), so it equals :attr:`heading_rad` on the grid of the
        first lap.  Results agree with the grid arrays at grid points.
        """
        s = np.asarray(s_m, dtype=float)
        x, y, dx, dy, ddx, ddy = self._line.derivatives(s)
        speed = np.hypot(dx, dy)
        kappa = (dx * ddy - dy * ddx) / speed**3
        normal = np.stack((-dy / speed, dx / speed), axis=-1)
        total_turn = _total_turn(self.heading_rad, self.kappa_radpm, self.ds_m)
        s_closed = np.append(self.s_m, self.length_m)
        heading_closed = np.append(self.heading_rad, self.heading_rad[0] + total_turn)
        laps = np.floor(s / self.length_m)
        reference = np.interp(s - laps * self.length_m, s_closed, heading_closed)
        heading = reference + _wrap_angle(np.arctan2(dy, dx) - reference)
        return TrackPoints(
            x_m=x,
            y_m=y,
            heading_rad=heading + laps * total_turn,
            kappa_radpm=kappa,
            normal_left=normal,
        )

    def nearest_s(self, x_m: float, y_m: float) -> float:
        """Arc length [m] of the grid point nearest to the point (x_m, y_m) [m], e.g.
        where a friction patch lies along the lap (to place a window around it)."""
        return float(self.s_m[int(np.argmin(np.hypot(self.x_m - x_m, self.y_m - y_m)))])

    def boundaries(self) -> tuple[FloatArray, FloatArray]:
        """The left and right boundary on the grid: two (N, 2) arrays of x, y (m)."""
        centre = np.column_stack((self.x_m, self.y_m))
        left = centre + self.normal_left * self.width_left_m[:, None]
        right = centre - self.normal_left * self.width_right_m[:, None]
        return left, right

    def lateral_bounds(self, half_width_m: float) -> tuple[FloatArray, FloatArray]:
        """Bounds ``n_lo <= n <= n_hi`` (m, two (N,) arrays) for a car's centre.

        ``half_width_m`` is half the car's width plus any safety margin (m):
        ``n_lo = -width_right_m + half_width_m`` and ``n_hi = width_left_m - half_width_m``.

        Raises:
            InputError: ``half_width_m`` is negative or not finite, or the track is
                narrower than ``2 * half_width_m`` somewhere (names the narrowest place).
        """
        if not math.isfinite(half_width_m) or half_width_m < 0.0:
            raise InputError(
                f"half width of the car plus safety margins must be a finite number >= 0 m, "
                f"got {half_width_m!r}"
            )
        n_lo = -self.width_right_m + half_width_m
        n_hi = self.width_left_m - half_width_m
        if np.any(n_lo > n_hi):
            total = self.width_left_m + self.width_right_m
            k = int(np.argmin(total))
            raise InputError(
                f"track {self.name!r} is {total[k]:.2f} m wide at s={self.s_m[k]:.1f} m, "
                f"(x, y) = ({self.x_m[k]:.1f}, {self.y_m[k]:.1f}) m, narrower than the car "
                f"plus safety margins {2.0 * half_width_m:.2f} m; use a narrower car or "
                f"smaller margins, or widen the track there"
            )
        return n_lo, n_hi

    def boundary_deviation(self) -> tuple[float, float]:
        """Median and maximum distance (m) of the reconstructed boundaries to the originals.

        The reconstructed boundaries are what an optimiser sees: the smoothed line
        :meth:`at` ``s`` plus the grid widths interpolated linearly in ``s``.  They are
        evaluated half-way between the grid points (at the grid points they lie on the
        original polylines by construction) and compared with the original left and
        right boundary polylines respectively.
        """
        s_mid = self.s_m + 0.5 * self.ds_m
        pts = self.at(s_mid)
        centre = np.column_stack((pts.x_m, pts.y_m))
        w_left = 0.5 * (self.width_left_m + np.roll(self.width_left_m, -1))
        w_right = 0.5 * (self.width_right_m + np.roll(self.width_right_m, -1))
        d_left = _distance_to_polyline(centre + pts.normal_left * w_left[:, None], self.raw_left_m)
        d_right = _distance_to_polyline(
            centre - pts.normal_left * w_right[:, None], self.raw_right_m
        )
        d = np.concatenate((d_left, d_right))
        return float(np.median(d)), float(np.max(d))

    def summary(self) -> dict[str, float | int | str]:
        """Key numbers of the prepared track as a JSON-ready dict (lengths in m, kappa in rad/m)."""
        total = self.width_left_m + self.width_right_m
        dev_median, dev_max = self.boundary_deviation()
        return {
            "name": self.name,
            "source": self.source,
            "length_m": float(self.length_m),
            "n_points": self.n_points,
            "ds_m": float(self.ds_m),
            "smoothing": float(self.smoothing),
            "kappa_max": float(np.max(np.abs(self.kappa_radpm))),
            "width_min_m": float(np.min(total)),
            "width_max_m": float(np.max(total)),
            "boundary_deviation_median_m": dev_median,
            "boundary_deviation_max_m": dev_max,
        }

    # ---------------------------------------------------------------- construction
    @classmethod
    def from_csv(cls, path: str | Path, ds_m: float = 3.0, smoothing: float | None = None) -> Track:
        """Read and prepare a track from TUM's CSV format.

        The file has a header line starting with ``#`` (``# x_m,y_m,w_tr_right_m,
        w_tr_left_m``) and one comma-separated row per centre-line point of a closed
        circuit: x, y (m), width to the right and to the left (m, > 0).  A last row
        repeating the first is dropped.

        Args:
            path: the CSV file.
            ds_m: wanted grid step (m); adjusted so that it divides the lap length.
            smoothing: spline smoothing factor (m^2); None uses :data:`DEFAULT_SMOOTHING`.

        Raises:
            InputError: the file is missing or malformed, or the track cannot be
                prepared (the message names the file, the line and the fix).
        """
        path = Path(path)
        rows, line_numbers = _read_track_csv(path)
        return _build_track(
            rows[:, 0],
            rows[:, 1],
            rows[:, 2],
            rows[:, 3],
            ds_m=ds_m,
            smoothing=smoothing,
            name=path.stem,
            source=str(path),
            where=lambda i: f"line {line_numbers[i]}",
        )

    @classmethod
    def from_points(
        cls,
        x_m: ArrayLike,
        y_m: ArrayLike,
        width_right_m: ArrayLike,
        width_left_m: ArrayLike,
        *,
        ds_m: float = 3.0,
        smoothing: float | None = None,
        name: str = "track",
        source: str = "arrays",
    ) -> Track:
        """Prepare a track from (M,) arrays of a closed centre line and its widths (m).

        The widths are measured from the given points along their normals (right and
        left of the driving direction), as in TUM's CSV files.  A last point repeating
        the first is dropped.  Other arguments as in :meth:`from_csv`.
        """
        columns = []
        for label, values in zip(
            _COLUMN_NAMES, (x_m, y_m, width_right_m, width_left_m), strict=True
        ):
            try:
                arr = np.asarray(values, dtype=float)
            except (TypeError, ValueError) as exc:
                raise InputError(f"{source}: {label} must be numbers ({exc})") from None
            if arr.ndim != 1:
                raise InputError(f"{source}: {label} must be a 1-D array, got shape {arr.shape}")
            columns.append(arr)
        sizes = {arr.size for arr in columns}
        if len(sizes) != 1:
            raise InputError(
                f"{source}: x_m, y_m, width_right_m and width_left_m must have the same "
                f"length, got {[arr.size for arr in columns]}"
            )
        for label, arr in zip(_COLUMN_NAMES, columns, strict=True):
            bad = np.flatnonzero(~np.isfinite(arr))
            if bad.size:
                raise InputError(
                    f"{source}: {label} is {arr[bad[0]]} at point {bad[0]}; every value "
                    f"must be a finite number"
                )
        return _build_track(
            *columns,
            ds_m=ds_m,
            smoothing=smoothing,
            name=name,
            source=source,
            where=lambda i: f"point {i}",
        )

    @classmethod
    def example(cls, ds_m: float = 3.0) -> Track:
        """A built-in circuit of about 1.3 km, generated in code (no data files).

        Anticlockwise, with a 350 m main straight, a 20 m-radius hairpin, a medium
        right-hander (50 m), a medium left-hander (35 m) and a fast 110 m sweeper, all
        with clothoid entries and exits; the total width varies smoothly between about
        8 and 14 m.
        """
        x, y, w_right, w_left = _example_points()
        return cls.from_points(
            x,
            y,
            w_right,
            w_left,
            ds_m=ds_m,
            smoothing=_EXAMPLE_SMOOTHING,
            name="example",
            source="built-in example",
        )


# ---------------------------------------------------------------------- reading
def _read_track_csv(path: Path) -> tuple[FloatArray, NDArray[np.int_]]:
    """Rows (M, 4) of a TUM track CSV and their 1-based line numbers (M,)."""
    if not path.exists():
        raise InputError(
            f"{path}: no such track file; give the path of a CSV with columns {_CSV_COLUMNS}"
        )
    if not path.is_file():
        raise InputError(f"{path}: is not a file; give a track CSV with columns {_CSV_COLUMNS}")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read the track file as text ({exc})") from None
    rows: list[list[float]] = []
    line_numbers: list[int] = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        fields = [f.strip() for f in stripped.split(",")]
        if len(fields) != 4:
            raise InputError(
                f"{path}, line {line_no}: expected 4 comma-separated values "
                f"({_CSV_COLUMNS}), found {len(fields)}: {stripped[:60]!r}"
            )
        values = []
        for label, token in zip(_COLUMN_NAMES, fields, strict=True):
            try:
                value = float(token)
            except ValueError:
                header = "" if rows else " (a header line must start with '#')"
                raise InputError(
                    f"{path}, line {line_no}: {label} is {token!r}, not a number; "
                    f"every row must hold 4 numbers ({_CSV_COLUMNS}){header}"
                ) from None
            if not math.isfinite(value):
                raise InputError(
                    f"{path}, line {line_no}: {label} is {token!r}; every value must be "
                    f"a finite number"
                )
            values.append(value)
        rows.append(values)
        line_numbers.append(line_no)
    if not rows:
        raise InputError(
            f"{path}: no data rows (empty file or only a header); expected rows of "
            f"{_CSV_COLUMNS} after a '#' header line"
        )
    return np.array(rows, dtype=float), np.array(line_numbers)


# ---------------------------------------------------------------- preparation
def _build_track(
    x: FloatArray,
    y: FloatArray,
    w_right: FloatArray,
    w_left: FloatArray,
    *,
    ds_m: float,
    smoothing: float | None,
    name: str,
    source: str,
    where: _Where,
) -> Track:
    """Validate raw points, smooth the line, sample the grid and re-measure the widths."""
    try:
        smoothing = DEFAULT_SMOOTHING if smoothing is None else float(smoothing)
    except (TypeError, ValueError):
        raise InputError(
            f"{source}: smoothing must be a number (m^2, default {DEFAULT_SMOOTHING:g}), "
            f"got {smoothing!r}"
        ) from None
    if not math.isfinite(smoothing) or smoothing < 0.0:
        raise InputError(
            f"{source}: smoothing must be a finite number >= 0 (m^2), got {smoothing!r}"
        )
    try:
        ds_m = float(ds_m)
    except (TypeError, ValueError):
        raise InputError(
            f"{source}: grid step ds must be a number of metres, got {ds_m!r}"
        ) from None
    if not math.isfinite(ds_m) or ds_m <= 0.0:
        raise InputError(f"{source}: grid step ds must be a positive number of metres, got {ds_m}")

    points, w_right, w_left = _check_raw(x, y, w_right, w_left, source, where)
    seg_len = np.hypot(*(np.roll(points, -1, axis=0) - points).T)
    raw_length = float(seg_len.sum())
    n_grid = round(raw_length / ds_m)
    if n_grid < _MIN_GRID_INTERVALS:
        raise InputError(
            f"{source}: grid step ds={ds_m:g} m is too large for a {raw_length:.0f} m lap "
            f"({n_grid} grid intervals, at least {_MIN_GRID_INTERVALS} needed); use "
            f"ds <= {math.floor(100.0 * raw_length / _MIN_GRID_INTERVALS) / 100.0:.2f} m"
        )
    if n_grid > _MAX_GRID_INTERVALS:
        raise InputError(
            f"{source}: grid step ds={ds_m:g} m is too small for a {raw_length:.0f} m lap "
            f"({n_grid} grid intervals, at most {_MAX_GRID_INTERVALS} accepted, a guard "
            f"against a mistyped ds); use ds >= "
            f"{math.ceil(100.0 * raw_length / _MAX_GRID_INTERVALS) / 100.0:.2f} m (3 m is the "
            "default)"
        )
    crossing = _first_self_intersection(points)
    if crossing is not None:
        i, j = crossing
        raise InputError(
            f"{source}: the centre line crosses itself: the segment from {where(i)} to "
            f"{where((i + 1) % len(points))} crosses the one from {where(j)} to "
            f"{where((j + 1) % len(points))} near (x, y) = ({points[i, 0]:.1f}, "
            f"{points[i, 1]:.1f}) m; a track must be a simple closed loop in driving order"
        )
    normals = _raw_normals(points, source, where)
    raw_left = points + normals * w_left[:, None]
    raw_right = points - normals * w_right[:, None]

    cum_raw = np.concatenate(([0.0], np.cumsum(seg_len)))
    if smoothing == 0.0:
        # an exact centre line: the spline interpolates the raw points themselves.
        # Through the 1 m linear interpolation it would follow the chords, with a kink
        # at each raw point (measured on a 40 m circle given by 400 points: curvature
        # 0.0225-0.0309 1/m instead of 0.025)
        s_interp, xy_interp = cum_raw, np.vstack((points, points[:1]))
    else:
        s_interp, xy_interp = _interpolate_closed(points, cum_raw)
    step_m = s_interp[1] - s_interp[0]
    window_m = 10.0 + 2.0 * float(max(w_left.max(), w_right.max()))
    for round_no in range(_ADAPT_ROUNDS + 1):
        try:
            track, s_raw_fine, metric = _fit_track(
                s_interp, xy_interp, cum_raw, raw_left, raw_right, window_m, ds_m,
                smoothing, name, source,
            )  # fmt: skip
        except InputError:
            if round_no == 0:
                raise
            break  # the local filtering went too far: keep the previous round's line
        tight = metric < _METRIC_TARGET
        if not np.any(tight) or round_no == _ADAPT_ROUNDS:
            break
        xy_interp = _smooth_locally(xy_interp, s_raw_fine[tight] / step_m)
    k = int(np.argmin(metric))
    if metric[k] <= 0.0:
        s_fine = np.arange(metric.size) * (track.ds_m / _METRIC_OVERSAMPLING)
        pt = track.at(s_fine[k])
        kappa = float(pt.kappa_radpm)
        inner = (1.0 - metric[k]) / abs(kappa)
        side = "left" if kappa > 0.0 else "right"
        raise InputError(
            f"{source}: the reference line bends with radius {1.0 / abs(kappa):.2f} m at "
            f"s={s_fine[k]:.1f} m, (x, y) = ({float(pt.x_m):.1f}, {float(pt.y_m):.1f}) m, but "
            f"the track extends {inner:.2f} m to its {side} (the inside), so 1 - n*kappa <= 0 "
            f"there and the curvilinear coordinates break down; use a larger smoothing "
            f"value (now {smoothing:g}, try {4.0 * max(smoothing, 25.0):g}) or check the "
            f"widths there"
        )
    return track


def _smooth_locally(xy_interp: FloatArray, tight_index: FloatArray) -> FloatArray:
    """Low-pass filter the interpolated closed line (n+1, 2) near the given indices.

    The points within _ADAPT_RADIUS_M of the (fractional) indices ``tight_index`` are
    blended with a Gaussian moving average (standard deviation _ADAPT_SIGMA_M), which
    cuts the corner and lowers the curvature there; the blend fades in and out over
    a few metres so that no kink is created.  The step is about _INTERP_STEP_M.
    """
    open_xy = xy_interp[:-1]
    n = len(open_xy)
    step_m = float(np.mean(np.hypot(*np.diff(xy_interp, axis=0).T)))
    near = np.zeros(n)
    near[np.rint(tight_index).astype(int) % n] = 1.0
    radius = min(round(_ADAPT_RADIUS_M / step_m), n // 4)
    near = _periodic_convolve(near, np.ones(2 * radius + 1)) > 0.0
    sigma = _ADAPT_SIGMA_M / step_m
    offsets = np.arange(-math.ceil(3.0 * sigma), math.ceil(3.0 * sigma) + 1)
    kernel = np.exp(-0.5 * (offsets / sigma) ** 2)
    kernel /= kernel.sum()
    blend = np.clip(_periodic_convolve(near.astype(float), kernel), 0.0, 1.0)[:, None]
    filtered = np.column_stack([_periodic_convolve(c, kernel) for c in open_xy.T])
    smoothed = (1.0 - blend) * open_xy + blend * filtered
    return np.vstack((smoothed, smoothed[:1]))


def _periodic_convolve(values: FloatArray, kernel: FloatArray) -> FloatArray:
    """Circular convolution of (n,) values with an odd-length centred kernel."""
    half = len(kernel) // 2
    if half >= len(values):
        kernel = kernel[half - len(values) + 1 : half + len(values)]
        half = len(kernel) // 2
    padded = np.concatenate((values[-half:], values, values[:half])) if half else values
    return np.convolve(padded, kernel, mode="valid")


def _fit_track(
    s_interp: FloatArray,
    xy_interp: FloatArray,
    cum_raw: FloatArray,
    raw_left: FloatArray,
    raw_right: FloatArray,
    window_m: float,
    ds_m: float,
    smoothing: float,
    name: str,
    source: str,
) -> tuple[Track, FloatArray, FloatArray]:
    """Fit the spline to the interpolated line, sample the grid, re-measure the widths.

    Returns the track, and on a grid _METRIC_OVERSAMPLING times finer than the
    track's: the raw arc length (m) of the fitted points and ``1 - n*kappa`` at the
    inner boundary (widths interpolated linearly between grid points).
    """
    line, s_raw_of_param = _smooth_line(s_interp, xy_interp, smoothing, source)
    n_grid = max(round(line.length_m / ds_m), _MIN_GRID_INTERVALS)
    ds_m = line.length_m / n_grid
    s_grid = np.arange(n_grid) * ds_m
    x_g, y_g, dx, dy, ddx, ddy = line.derivatives(s_grid)
    speed = np.hypot(dx, dy)
    kappa = (dx * ddy - dy * ddx) / speed**3
    heading = np.unwrap(np.arctan2(dy, dx))
    normal = np.column_stack((-dy / speed, dx / speed))
    centre = np.column_stack((x_g, y_g))

    crossing = _first_self_intersection(centre)
    if crossing is not None:
        k = crossing[0]
        raise InputError(
            f"{source}: the smoothed reference line crosses itself near s={s_grid[k]:.1f} m, "
            f"(x, y) = ({x_g[k]:.1f}, {y_g[k]:.1f}) m; use a smaller smoothing value "
            f"(now {smoothing:g})"
        )

    s_raw = s_raw_of_param(line.param(s_grid))
    width_left = _width_along_normals(
        centre, normal, raw_left, cum_raw, s_raw, window_m, "left", source, s_grid, smoothing
    )
    width_right = _width_along_normals(
        centre, -normal, raw_right, cum_raw, s_raw, window_m, "right", source, s_grid, smoothing
    )

    track = Track(
        name=name,
        source=source,
        ds_m=ds_m,
        length_m=line.length_m,
        smoothing=smoothing,
        s_m=s_grid,
        x_m=x_g,
        y_m=y_g,
        heading_rad=heading,
        kappa_radpm=kappa,
        normal_left=normal,
        width_left_m=width_left,
        width_right_m=width_right,
        raw_left_m=raw_left,
        raw_right_m=raw_right,
        _line=line,
    )
    for value in vars(track).values():
        if isinstance(value, np.ndarray):
            value.flags.writeable = False

    s_fine = np.arange(_METRIC_OVERSAMPLING * n_grid) * (ds_m / _METRIC_OVERSAMPLING)
    kappa_fine = track.at(s_fine).kappa_radpm
    s_closed = np.append(s_grid, line.length_m)
    w_left = np.interp(s_fine, s_closed, np.append(width_left, width_left[0]))
    w_right = np.interp(s_fine, s_closed, np.append(width_right, width_right[0]))
    inner = np.where(kappa_fine > 0.0, w_left, w_right)  # the inside of the bend
    metric = 1.0 - inner * np.abs(kappa_fine)
    return track, s_raw_of_param(line.param(s_fine)), metric


def _check_raw(
    x: FloatArray,
    y: FloatArray,
    w_right: FloatArray,
    w_left: FloatArray,
    source: str,
    where: _Where,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Positive widths, a dropped closing point, enough distinct points; (M,2), (M,), (M,)."""
    for label, w in (("w_tr_right_m", w_right), ("w_tr_left_m", w_left)):
        bad = np.flatnonzero(w <= 0.0)
        if bad.size:
            raise InputError(
                f"{source}, {where(int(bad[0]))}: {label} is {w[bad[0]]:g}; track widths "
                f"must be positive (metres from the centre line to the boundary)"
            )
    points = np.column_stack((x, y))
    keep = len(points)
    if keep > 1 and np.hypot(*(points[-1] - points[0])) <= _SAME_POINT_TOL_M:
        keep -= 1  # a repeated closing point
    if keep < _MIN_RAW_POINTS:
        raise InputError(
            f"{source}: only {keep} distinct centre-line points; a closed circuit needs at "
            f"least {_MIN_RAW_POINTS}"
        )
    points, w_right, w_left = points[:keep], w_right[:keep], w_left[:keep]
    step = np.hypot(*np.diff(points, axis=0).T)
    same = np.flatnonzero(step <= _SAME_POINT_TOL_M)
    if same.size:
        i = int(same[0])
        raise InputError(
            f"{source}, {where(i + 1)}: repeats the point of {where(i)} "
            f"({points[i, 0]:g}, {points[i, 1]:g}); remove repeated consecutive points"
        )
    # the closing segment (last point back to the first) of a cut-short file would be a
    # chord across the missing part of the circuit: a different, shorter track
    gap = float(np.hypot(*(points[-1] - points[0])))
    median = float(np.median(step))
    if gap > _OPEN_GAP_MEDIANS * median and gap > _OPEN_GAP_LONGEST * float(step.max()):
        raise InputError(
            f"{source}: the last point ({where(keep - 1)}) is {gap:.1f} m from the first "
            f"({where(0)}), {gap / median:.0f} times the median spacing of {median:.2f} m: "
            f"the centre line looks open (cut short), and closing it would cut across the "
            f"missing part; give the whole closed circuit, its last point next to the "
            f"first (if the gap is a real straight, add points along it)"
        )
    return points, w_right, w_left


def _raw_normals(points: FloatArray, source: str, where: _Where) -> FloatArray:
    """Unit left normals (M, 2) of a closed polyline: rotated bisectors of adjacent segments."""
    seg = np.roll(points, -1, axis=0) - points
    unit = seg / np.hypot(*seg.T)[:, None]
    tangent = unit + np.roll(unit, 1, axis=0)
    norm = np.hypot(*tangent.T)
    back = np.flatnonzero(norm < 1e-9)
    if back.size:
        raise InputError(
            f"{source}, {where(int(back[0]))}: the centre line turns back on itself; "
            f"remove the spike"
        )
    tangent /= norm[:, None]
    return np.column_stack((-tangent[:, 1], tangent[:, 0]))


def _interpolate_closed(points: FloatArray, cum_raw: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Linear interpolation of the closed polyline to a step of about _INTERP_STEP_M.

    Returns the raw arc lengths (n+1,) and points (n+1, 2) of the interpolated line,
    closed (the last point is the first).
    """
    raw_length = float(cum_raw[-1])
    n_interp = max(math.ceil(raw_length / _INTERP_STEP_M), 2 * _MIN_RAW_POINTS)
    s_interp = np.linspace(0.0, raw_length, n_interp + 1)
    closed = np.vstack((points, points[:1]))
    xy = np.column_stack(
        (np.interp(s_interp, cum_raw, closed[:, 0]), np.interp(s_interp, cum_raw, closed[:, 1]))
    )
    return s_interp, xy


def _smooth_line(
    s_interp: FloatArray,
    xy_interp: FloatArray,
    smoothing: float,
    source: str,
) -> tuple[_ArcLengthSpline, Callable[[FloatArray], FloatArray]]:
    """Periodic smoothing spline of the interpolated closed line, by arc length.

    Returns the spline and a function mapping spline parameters to the raw arc length
    (m) of the interpolated point fitted there (to relate the two lines locally).
    """
    n_interp = len(s_interp) - 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # FITPACK's notes on s; the result is checked below
        try:
            (tck, u_data), _, ier, message = interpolate.splprep(
                [xy_interp[:, 0], xy_interp[:, 1]],
                per=1,
                k=3,
                s=smoothing,
                full_output=True,
            )
        except (ValueError, TypeError, SystemError) as exc:
            raise InputError(
                f"{source}: spline smoothing of the centre line failed ({exc}); "
                f"check the points or change the smoothing (now {smoothing:g})"
            ) from None
    if ier >= 10:
        raise InputError(
            f"{source}: spline smoothing of the centre line failed (FITPACK: {message}); "
            f"check the points or change the smoothing (now {smoothing:g})"
        )

    # Arc-length table: 3-point Gauss-Legendre on a fine grid of the parameter u.
    n_sub = _ARC_SUBSTEPS * n_interp
    u_edges = np.linspace(0.0, 1.0, n_sub + 1)
    nodes, weights = np.polynomial.legendre.leggauss(3)
    half = 0.5 / n_sub
    u_nodes = (u_edges[:-1, None] + half * (1.0 + nodes[None, :])).ravel()
    dx, dy = interpolate.splev(u_nodes, tck, der=1)
    speed = np.hypot(dx, dy).reshape(n_sub, 3)
    s_edges = np.concatenate(([0.0], np.cumsum(half * speed @ weights)))
    length = float(s_edges[-1])
    if not length > _COLLAPSED_SHARE * float(s_interp[-1]):
        # FITPACK's answer to a smoothing above the line's whole spread: a constant fit,
        # the lap shrunk to a point (or nearly), with no arc length to sample
        raise InputError(
            f"{source}: the smoothing {smoothing:g} m^2 is so large that the spline "
            f"shrinks the {float(s_interp[-1]):.0f} m centre line to {length:.3g} m; use "
            f"a smaller smoothing value (the default is {DEFAULT_SMOOTHING:g})"
        )
    correction = interpolate.CubicSpline(s_edges, u_edges - s_edges / length, bc_type="periodic")
    line = _ArcLengthSpline(tck=tck, length_m=length, correction=correction)

    def s_raw_of_param(u: FloatArray) -> FloatArray:
        return np.interp(u, u_data, s_interp)

    return line, s_raw_of_param


def _width_along_normals(
    centre: FloatArray,
    direction: FloatArray,
    boundary: FloatArray,
    cum_raw: FloatArray,
    s_raw: FloatArray,
    window_m: float,
    side: str,
    source: str,
    s_grid: FloatArray,
    smoothing: float,
) -> FloatArray:
    """Distance (N,) from each grid point along ``direction`` to the boundary polyline.

    Only boundary segments whose raw arc length lies within ``window_m`` of the grid
    point's (``s_raw``) are candidates; of the lines through the grid points the
    intersection nearest to the point is taken, and it must lie ahead (a hit behind
    means the reference line left the track).  A normal that meets no segment (it
    passes beside the tip of a nearly point-like inner boundary) takes the distance to
    the foot of the nearest boundary vertex ahead, if that vertex is within
    ``max(_GRAZE_M, distance / 2)`` of the normal.
    """
    m = len(boundary)
    raw_length = cum_raw[-1]
    # Segment j joins boundary vertices j and j+1 and covers [cum_raw[j], cum_raw[j+1]].
    # Three laps of start arc lengths make the windows periodic.
    starts = np.concatenate((cum_raw[:-1] - raw_length, cum_raw[:-1], cum_raw[:-1] + raw_length))
    first = np.searchsorted(starts, s_raw - window_m, side="left") - 1
    last = np.searchsorted(starts, s_raw + window_m, side="right")
    counts = last - first
    owner = np.repeat(np.arange(len(centre)), counts)
    offsets = np.arange(owner.size) - np.repeat(np.cumsum(counts) - counts, counts)
    seg = (np.repeat(first, counts) + offsets) % m
    a = boundary[seg]
    e = boundary[(seg + 1) % m] - a
    p = centre[owner]
    d = direction[owner]
    ap = a - p
    denom = d[:, 0] * e[:, 1] - d[:, 1] * e[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (ap[:, 0] * e[:, 1] - ap[:, 1] * e[:, 0]) / denom
        u = (ap[:, 0] * d[:, 1] - ap[:, 1] * d[:, 0]) / denom
    hit = np.isfinite(t) & (u >= -1e-12) & (u <= 1.0 + 1e-12)
    group_start = np.cumsum(counts) - counts
    ahead = np.minimum.reduceat(np.where(hit & (t > 0.0), t, np.inf), group_start)
    behind = np.minimum.reduceat(np.where(hit & (t <= 0.0), -t, np.inf), group_start)
    # A normal passing beside the tip of a bend's nearly point-like inner boundary
    # meets no segment: take the boundary vertex closest to it instead, if close.
    for k in np.flatnonzero(~np.isfinite(ahead) & ~np.isfinite(behind)):
        mine = owner == k
        along = ap[mine] @ direction[k]
        off = np.abs(ap[mine, 0] * direction[k, 1] - ap[mine, 1] * direction[k, 0])
        off = np.where(along > 0.0, off, np.inf)
        best = int(np.argmin(off))
        if off[best] <= max(_GRAZE_M, 0.5 * along[best]):
            ahead[k] = along[best]
    bad = np.flatnonzero(~np.isfinite(ahead) | (behind < ahead))
    if bad.size:
        k = int(bad[0])
        place = f"s={s_grid[k]:.1f} m, (x, y) = ({centre[k, 0]:.1f}, {centre[k, 1]:.1f}) m"
        if np.isfinite(behind[k]):
            raise InputError(
                f"{source}: the smoothed reference line lies outside the {side} boundary at "
                f"{place}; use a smaller smoothing value (now {smoothing:g}) or check the "
                f"track widths there"
            )
        raise InputError(
            f"{source}: the normal of the smoothed reference line at {place} does not meet "
            f"the {side} boundary within {window_m:.0f} m of arc length (is the inside of a "
            f"bend there nearly a point?); check the track widths there or try another "
            f"smoothing value (now {smoothing:g})"
        )
    return ahead


# ------------------------------------------------------------------- geometry
def _wrap_angle(angle: FloatArray) -> FloatArray:
    """Angles wrapped to [-pi, pi)."""
    return np.mod(angle + np.pi, 2.0 * np.pi) - np.pi


def _total_turn(heading: FloatArray, kappa: FloatArray, ds_m: float) -> float:
    """Turning angle of one lap (rad): a multiple of 2*pi, +2*pi anticlockwise."""
    closing_step = _wrap_angle(np.array(heading[0] - heading[-1]))
    turn = float(heading[-1] - heading[0] + closing_step)
    return 2.0 * np.pi * round(turn / (2.0 * np.pi))


def _first_self_intersection(points: FloatArray) -> tuple[int, int] | None:
    """Indices ``(i, j)`` of two crossing segments of a closed polyline, or None.

    Segment ``i`` joins ``points[i]`` and ``points[i+1]`` (wrapping).  Segments are cut
    into pieces no longer than ``h``; two pieces can only cross if their midpoints are
    within ``h``, so a k-d tree of the midpoints gives the candidate pairs, which are
    tested exactly: crossing, or touching (an end point on the other piece, which
    also catches collinear overlaps); pieces sharing an end point are skipped.
    """
    seg = np.roll(points, -1, axis=0) - points
    seg_len = np.hypot(*seg.T)
    h = max(float(np.median(seg_len)), float(seg_len.sum()) / 200_000.0)
    n_pieces = np.maximum(np.ceil(seg_len / h).astype(int), 1)
    parent = np.repeat(np.arange(len(points)), n_pieces)
    frac = (np.arange(parent.size) - np.repeat(np.cumsum(n_pieces) - n_pieces, n_pieces)) / (
        n_pieces[parent]
    )
    start = points[parent] + seg[parent] * frac[:, None]
    end = points[parent] + seg[parent] * (frac + 1.0 / n_pieces[parent])[:, None]
    mid = 0.5 * (start + end)
    pairs = spatial.cKDTree(mid).query_pairs(r=h * (1.0 + 1e-9), output_type="ndarray")
    if pairs.size == 0:
        return None
    i, j = pairs[:, 0], pairs[:, 1]
    n = parent.size
    gap = np.abs(i - j)
    keep = (gap != 1) & (gap != n - 1)
    i, j = i[keep], j[keep]

    def orient(a: FloatArray, b: FloatArray, c: FloatArray) -> FloatArray:
        return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])

    a, b, c, d = start[i], end[i], start[j], end[j]
    tol = 1e-9 * h * h  # orientations this small are zero (collinear, or touching)
    o1, o2, o3, o4 = (
        np.where(np.abs(o) < tol, 0.0, o)
        for o in (orient(a, b, c), orient(a, b, d), orient(c, d, a), orient(c, d, b))
    )

    def on_segment(p: FloatArray, q: FloatArray, r: FloatArray) -> NDArray[np.bool_]:
        eps = 1e-9 * h
        lo, hi = np.minimum(p, q) - eps, np.maximum(p, q) + eps
        return np.all((r >= lo) & (r <= hi), axis=1)

    cross = (o1 * o2 < 0.0) & (o3 * o4 < 0.0)
    cross |= (o1 == 0.0) & on_segment(a, b, c)
    cross |= (o2 == 0.0) & on_segment(a, b, d)
    cross |= (o3 == 0.0) & on_segment(c, d, a)
    cross |= (o4 == 0.0) & on_segment(c, d, b)
    if not np.any(cross):
        return None
    first = int(np.argmax(cross))
    pi, pj = sorted((int(parent[i[first]]), int(parent[j[first]])))
    return pi, pj


def _distance_to_polyline(query: FloatArray, polyline: FloatArray) -> FloatArray:
    """Distance (m) of each query point (Q, 2) to a closed polyline (M, 2)."""
    seg = np.roll(polyline, -1, axis=0) - polyline
    seg_len = np.hypot(*seg.T)
    step = 0.25  # densify so the nearest vertex lies next to the nearest segment
    n_pieces = np.maximum(np.ceil(seg_len / step).astype(int), 1)
    parent = np.repeat(np.arange(len(polyline)), n_pieces)
    frac = (np.arange(parent.size) - np.repeat(np.cumsum(n_pieces) - n_pieces, n_pieces)) / (
        n_pieces[parent]
    )
    dense = polyline[parent] + seg[parent] * frac[:, None]
    _, nearest = spatial.cKDTree(dense).query(query)
    best = np.full(len(query), np.inf)
    n = len(dense)
    for offset in (-1, 0):  # the dense segments before and after the nearest vertex
        a = dense[(nearest + offset) % n]
        e = dense[(nearest + offset + 1) % n] - a
        length2 = np.maximum(np.einsum("ij,ij->i", e, e), 1e-300)
        t = np.clip(np.einsum("ij,ij->i", query - a, e) / length2, 0.0, 1.0)
        best = np.minimum(best, np.hypot(*(a + e * t[:, None] - query).T))
    return best


# -------------------------------------------------------------- example track
def _example_points() -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Centre line (every ~2 m) and widths of the built-in circuit: x, y, w_right, w_left.

    The circuit is a chain of straights and corners; a corner is a clothoid entry, a
    constant-radius arc and a clothoid exit.  The headings of all pieces follow from
    the corners' turning angles (summing to 2*pi), so closing the loop is a linear
    2x2 problem for the lengths of two straights.
    """
    transition_m = 25.0  # clothoid length at each end of a corner
    # (radius m, turning angle rad; positive = left) in driving order, each after a straight
    corners = [
        (20.0, math.pi),  # hairpin at the end of the main straight
        (50.0, -math.pi / 3.0),  # medium right-hander
        (35.0, 2.0 * math.pi / 3.0),  # medium left-hander
        (110.0, 2.0 * math.pi / 3.0),  # fast sweeper onto the main straight
    ]
    straights_m = [350.0, 0.0, 0.0, 60.0]  # entries 1 and 2 are solved for closure
    step_m = 0.05  # integration step of the fine centre line

    def corner_curvature(radius: float, turn: float) -> FloatArray:
        n_ramp = round(transition_m / step_m)
        # the two clothoids together turn as much as an arc of length transition_m
        n_arc = round((abs(turn) * radius - transition_m) / step_m)
        ramp = np.arange(n_ramp) / n_ramp
        shape = np.concatenate((ramp, np.ones(n_arc), ramp[::-1] + 1.0 / n_ramp))
        return shape * (turn / (step_m * (n_ramp + n_arc)))  # turns exactly by `turn`

    def displacement(kappa: FloatArray, heading0: float) -> tuple[FloatArray, float]:
        heading = heading0 + np.concatenate(([0.0], np.cumsum(kappa) * step_m))
        mid = 0.5 * (heading[1:] + heading[:-1])
        return np.array([np.cos(mid).sum(), np.sin(mid).sum()]) * step_m, float(heading[-1])

    # Headings of the straights and displacement of the corners.
    heading = 0.0
    straight_headings, corner_shift = [], np.zeros(2)
    corner_kappas = []
    for radius, turn in corners:
        straight_headings.append(heading)
        kappa = corner_curvature(radius, turn)
        shift, heading = displacement(kappa, heading)
        corner_kappas.append(kappa)
        corner_shift += shift
    fixed = sum(
        length * np.array([math.cos(h), math.sin(h)])
        for length, h in zip(straights_m, straight_headings, strict=True)
    )
    directions = np.array(
        [[math.cos(straight_headings[i]), math.sin(straight_headings[i])] for i in (1, 2)]
    ).T
    straights_m[1], straights_m[2] = np.linalg.solve(directions, -(fixed + corner_shift))

    kappa_parts = []
    for length, kappa in zip(straights_m, corner_kappas, strict=True):
        kappa_parts += [np.zeros(round(length / step_m)), kappa]
    kappa = np.concatenate(kappa_parts)
    heading = np.concatenate(([0.0], np.cumsum(kappa) * step_m))
    mid = 0.5 * (heading[1:] + heading[:-1])
    x = np.concatenate(([0.0], np.cumsum(np.cos(mid)) * step_m))
    y = np.concatenate(([0.0], np.cumsum(np.sin(mid)) * step_m))
    s = np.arange(x.size) * step_m
    s_pick = np.linspace(0.0, s[-1], round(s[-1] / 2.0), endpoint=False)  # every ~2 m
    phase = 2.0 * np.pi * s_pick / s[-1]
    total = 11.0 + 2.6 * np.sin(phase + 0.8) + 0.6 * np.sin(3.0 * phase)
    offset = 0.4 * np.sin(2.0 * phase)  # left/right asymmetry
    return (
        np.interp(s_pick, s, x),
        np.interp(s_pick, s, y),
        0.5 * total - offset,
        0.5 * total + offset,
    )
