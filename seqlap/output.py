"""Result files: TUM's race-trajectory CSV and the full solution as CSV or NPZ.

:func:`write_trajectory_csv` writes the race line in the format of TUM's
``global_racetrajectory_optimization`` (``export_traj_race``), so the lap drops into
tools that already read it: ``#`` comment lines, then rows of seven
semicolon-separated numbers ``s_m; x_m; y_m; psi_rad; kappa_radpm; vx_mps; ax_mps2``:

- ``s_m`` [m]: arc length along the *driven* line (the race line x/y, not the
  reference line), 0 at the start, uniformly spaced;
- ``x_m``, ``y_m`` [m]: the race line (the car's centre of gravity);
- ``psi_rad`` [rad]: heading of the race line's tangent, zero pointing north (+y),
  increasing counter-clockwise, in [-pi, pi) (TUM: atan2(dy, dx) - pi/2);
- ``kappa_radpm`` [rad/m]: curvature of the race line, positive turning left;
- ``vx_mps`` [m/s]: speed;
- ``ax_mps2`` [m/s^2]: acceleration along the line, taken constant from a point to
  the next, (v_{i+1}^2 - v_i^2) / (2 ds) (TUM's ``calc_ax_profile``), the last
  point's towards the first.

The lap is closed: the last row is *not* a repeat of the first; the lap goes on from
the last point to the first over one more spacing, and the lap length is
``s_m[-1] + spacing`` (also written in a ``# lap_length_m = ...`` comment line).
The rows come from a periodic cubic spline through the solution's grid points.

:func:`write_full` writes every state, control and derived quantity at the
solution's grid points; :func:`lap_time_from_file` recomputes the lap time of a
written trajectory.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.interpolate import CubicSpline

from seqlap.errors import InputError

__all__ = [
    "TRAJECTORY_COLUMNS",
    "RaceLine",
    "RaceTrajectory",
    "full_columns",
    "lap_time_from_file",
    "lap_time_of",
    "race_line",
    "read_trajectory_csv",
    "resample_trajectory",
    "write_full",
    "write_trajectory_csv",
]

#: Columns of TUM's race-trajectory format, in order.
TRAJECTORY_COLUMNS = ("s_m", "x_m", "y_m", "psi_rad", "kappa_radpm", "vx_mps", "ax_mps2")
WHEELS = ("fl", "fr", "rl", "rr")
_SUB_STEPS = 16  # sub-intervals per grid interval for the driven arc length
_GAUSS = np.polynomial.legendre.leggauss(4)
_LENGTH_RE = re.compile(r"lap_length_m\s*=\s*([-+0-9.eE]+)")


# ------------------------------------------------------------------ race line spline
@dataclass(frozen=True, eq=False)
class RaceLine:
    """A closed race line as a periodic cubic spline over the reference arc length.

    Attributes:
        spline: CubicSpline of (x [m], y [m], v [m/s]) over the reference arc
            length u in [0, period_m), periodic, measured from the solution's first
            grid point (u = s_m - s_m[0]).
        period_m: lap length of the reference line [m].
        u_dense: (M+1,) u of a dense grid, 0 .. period_m [m].
        l_dense: (M+1,) driven arc length at ``u_dense`` [m]; ``l_dense[-1]`` is the
            driven lap length.
    """

    spline: CubicSpline
    period_m: float
    u_dense: np.ndarray
    l_dense: np.ndarray

    @property
    def length_m(self) -> float:
        """Lap length of the driven line [m]."""
        return float(self.l_dense[-1])

    def driven_s(self, u_m: Any) -> np.ndarray:
        """Driven arc length [m] at reference arc lengths ``u_m`` (P,) in [0, period_m]."""
        u = np.clip(np.asarray(u_m, dtype=float), 0.0, self.period_m)
        idx = np.clip(np.searchsorted(self.u_dense, u, side="right") - 1, 0, self.u_dense.size - 2)
        return self.l_dense[idx] + _arc_length(self.spline, self.u_dense[idx], u)

    def reference_s(self, s_m: Any, iterations: int = 3) -> np.ndarray:
        """Reference arc lengths u [m] (P,) where the driven arc length is ``s_m`` (P,)."""
        s = np.asarray(s_m, dtype=float)
        u = np.interp(s, self.l_dense, self.u_dense)
        for _ in range(iterations):  # Newton on l(u) = s
            d1 = self.spline(u, 1)
            u = u - (self.driven_s(u) - s) / np.hypot(d1[:, 0], d1[:, 1])
        return u


def _arc_length(spline: CubicSpline, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Length [m] (P,) of the spline's x/y from parameters a to b (P,), by Gauss-Legendre."""
    nodes, weights = _GAUSS
    a2, b2 = np.asarray(a, dtype=float)[:, None], np.asarray(b, dtype=float)[:, None]
    uq = 0.5 * (a2 + b2) + 0.5 * (b2 - a2) * nodes[None, :]
    d1 = spline(uq.ravel(), 1)[:, :2].reshape(*uq.shape, 2)
    return 0.5 * (b2[:, 0] - a2[:, 0]) * (np.hypot(d1[..., 0], d1[..., 1]) @ weights)


def race_line(solution: Any) -> RaceLine:
    """The periodic spline through a solution's race line and speed.

    Args:
        solution: a :class:`seqlap.solution.Solution` (uses ``s_m``, ``x_m``, ``y_m``,
            ``v_mps``, all (N,), and ``track_length_m``).
    """
    u = np.asarray(solution.s_m, dtype=float)
    period = float(solution.track_length_m)
    values = np.column_stack([solution.x_m, solution.y_m, solution.v_mps])
    if u.ndim != 1 or u.size < 3 or values.shape[0] != u.size:
        raise InputError(f"solution has {u.size} grid points: a race line needs at least 3")
    if not (np.all(np.diff(u) > 0) and u[-1] < period) or not np.all(np.isfinite(values)):
        raise InputError("solution grid s_m must increase within the lap and x, y, v be finite")
    # driven arc length: Gauss-Legendre on _SUB_STEPS sub-intervals of every interval
    knots = np.append(u, u[0] + period) - u[0]
    frac = np.arange(_SUB_STEPS) / _SUB_STEPS
    steps = np.diff(knots)
    u_dense = np.append((knots[:-1, None] + frac[None, :] * steps[:, None]).ravel(), knots[-1])
    shifted = CubicSpline(
        knots, np.vstack([values, values[:1]]), bc_type="periodic"
    )  # the same spline with u measured from the first grid point
    pieces = _arc_length(shifted, u_dense[:-1], u_dense[1:])
    return RaceLine(shifted, period, u_dense, np.concatenate([[0.0], np.cumsum(pieces)]))


@dataclass(frozen=True, eq=False)
class RaceTrajectory:
    """A race trajectory in TUM's format: (P,) arrays over the driven arc length.

    Attributes:
        s_m: (P,) driven arc length, s_m[0] = 0 [m].
        x_m, y_m: (P,) race line [m].
        psi_rad: (P,) heading, zero north (+y), counter-clockwise positive, [-pi, pi).
        kappa_radpm: (P,) curvature, positive turning left [rad/m].
        vx_mps: (P,) speed [m/s].
        ax_mps2: (P,) acceleration, constant to the next point [m/s^2].
        lap_length_m: lap length of the driven line [m]: the lap closes from the
            last point to the first over ``lap_length_m - s_m[-1]``.
        source: file path or ``"solution"``.
    """

    s_m: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    psi_rad: np.ndarray
    kappa_radpm: np.ndarray
    vx_mps: np.ndarray
    ax_mps2: np.ndarray
    lap_length_m: float
    source: str = "solution"

    @property
    def n_points(self) -> int:
        """Number P of rows."""
        return int(self.s_m.size)

    def table(self) -> np.ndarray:
        """(P, 7) array in the order of :data:`TRAJECTORY_COLUMNS`."""
        return np.column_stack([getattr(self, name) for name in TRAJECTORY_COLUMNS])


def _readonly(a: Any) -> np.ndarray:
    out = np.array(a, dtype=float)
    out.setflags(write=False)
    return out


def normalise_angle(angle_rad: Any) -> np.ndarray:
    """Angles (any shape) [rad] wrapped into [-pi, pi)."""
    return np.mod(np.asarray(angle_rad, dtype=float) + np.pi, 2.0 * np.pi) - np.pi


def resample_trajectory(solution: Any, ds_m: float = 2.0) -> RaceTrajectory:
    """The solution's race line at a uniform spacing of the driven arc length.

    The number of points is P = ceil(L / ds_m) for the driven lap length L, so the
    spacing is L / P <= ds_m, equal on every interval including the closing one
    from the last point to the first (which is not repeated).

    Args:
        solution: a :class:`seqlap.solution.Solution`.
        ds_m: largest spacing along the driven line [m], > 0.

    Raises:
        InputError: ``ds_m`` is not a positive number or leaves fewer than 3 points.
    """
    line = race_line(solution)
    length = line.length_m
    if not (isinstance(ds_m, (int, float)) and math.isfinite(ds_m) and ds_m > 0):
        raise InputError(f"trajectory spacing ds = {ds_m!r} m is invalid: give a number > 0")
    n_out = math.ceil(length / float(ds_m) - 1e-9)
    if n_out < 3:
        raise InputError(
            f"trajectory spacing ds = {ds_m} m leaves {n_out} points on a {length:.1f} m "
            f"lap: give ds < {length / 3:.1f} m"
        )
    spacing = length / n_out
    s_out = np.arange(n_out) * spacing
    u_out = line.reference_s(s_out)
    val, d1, d2 = line.spline(u_out), line.spline(u_out, 1), line.spline(u_out, 2)
    speed = np.hypot(d1[:, 0], d1[:, 1])
    kappa = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / speed**3
    psi = normalise_angle(np.arctan2(d1[:, 1], d1[:, 0]) - 0.5 * np.pi)
    v = val[:, 2]
    ax = (np.roll(v, -1) ** 2 - v**2) / (2.0 * spacing)
    return RaceTrajectory(
        s_m=_readonly(s_out),
        x_m=_readonly(val[:, 0]),
        y_m=_readonly(val[:, 1]),
        psi_rad=_readonly(psi),
        kappa_radpm=_readonly(kappa),
        vx_mps=_readonly(v),
        ax_mps2=_readonly(ax),
        lap_length_m=length,
    )


# ------------------------------------------------------------------ TUM trajectory CSV
def write_trajectory_csv(solution: Any, path: str | Path, ds_m: float = 2.0) -> RaceTrajectory:
    """Write the race line in TUM's race-trajectory format and return what was written.

    See the module docstring for the columns and conventions: s along the driven
    line, heading zero north and counter-clockwise positive, closed lap without a
    repeated last point, uniform spacing L / ceil(L / ds_m) <= ds_m by periodic
    cubic-spline interpolation of the solution's grid points.

    Args:
        solution: a :class:`seqlap.solution.Solution`.
        path: output file (any suffix; ``.csv`` by convention).
        ds_m: largest spacing along the driven line [m].

    Returns:
        The :class:`RaceTrajectory` written, (P,) arrays.

    Raises:
        InputError: bad ``ds_m``, or the file cannot be written.
    """
    traj = resample_trajectory(solution, ds_m)
    path = Path(path)
    lines = [
        "# seqlap race trajectory, format of TUM global_racetrajectory_optimization",
        f"# track {solution.track_name}, vehicle {solution.vehicle}, model {solution.model}, "
        f"solver {solution.solver}, status {solution.status}",
        f"# lap_length_m = {traj.lap_length_m:.7f}  (driven line; the lap closes from the "
        "last row to the first, which is not repeated)",
        f"# lap_time_s = {solution.lap_time_s:.7f}  (solution)",
        "# psi_rad: zero north (+y), counter-clockwise positive; ax_mps2: constant to the next row",
        "# " + "; ".join(TRAJECTORY_COLUMNS),
    ]
    body = "\n".join("; ".join(f"{value:.7f}" for value in row) for row in traj.table())
    try:
        path.write_text("\n".join(lines) + "\n" + body + "\n", encoding="utf-8")
    except OSError as exc:
        raise InputError(f"{path}: cannot write the trajectory ({exc.strerror})") from None
    return traj


def read_trajectory_csv(path: str | Path) -> RaceTrajectory:
    """Read a race-trajectory CSV in TUM's format (written by seqlap or by TUM's code).

    Lines starting with ``#`` are comments; a comment naming the columns must name
    :data:`TRAJECTORY_COLUMNS` in order.  The lap length is read from a
    ``# lap_length_m = ...`` comment when present, otherwise taken as s_m[-1] plus
    the straight distance from the last point to the first (a file whose last row
    repeats the first at s = L is accepted and that row dropped).

    Args:
        path: the CSV file.

    Returns:
        A :class:`RaceTrajectory` with (P,) arrays.

    Raises:
        InputError: the file is missing or unreadable, a row does not have seven
            numbers, the header names other columns, fewer than 3 rows, s_m does
            not start at 0 and increase, or a speed is not positive.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{path}: no such trajectory file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read the trajectory file ({exc})") from None
    rows: list[list[float]] = []
    line_numbers: list[int] = []
    lap_length: float | None = None
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            comment = line.lstrip("#").strip()
            match = _LENGTH_RE.search(comment)
            if match:
                try:
                    lap_length = float(match.group(1))
                except ValueError:
                    raise InputError(f"{path}, line {number}: bad lap_length_m value") from None
            names = [name.strip() for name in comment.split(";")]
            if len(names) > 1 and names[0] == "s_m" and tuple(names) != TRAJECTORY_COLUMNS:
                raise InputError(
                    f"{path}, line {number}: columns {'; '.join(names)}; a race trajectory "
                    f"has the columns {'; '.join(TRAJECTORY_COLUMNS)}"
                )
            continue
        fields = [f.strip() for f in line.split(";")]
        if len(fields) != len(TRAJECTORY_COLUMNS):
            raise InputError(
                f"{path}, line {number}: {len(fields)} semicolon-separated fields, expected "
                f"{len(TRAJECTORY_COLUMNS)} ({'; '.join(TRAJECTORY_COLUMNS)})"
            )
        try:
            values = [float(f) for f in fields]
        except ValueError:
            raise InputError(
                f"{path}, line {number}: not all fields are numbers: {line[:80]!r}"
            ) from None
        if not all(math.isfinite(v) for v in values):
            raise InputError(f"{path}, line {number}: every value must be a finite number")
        rows.append(values)
        line_numbers.append(number)
    if len(rows) < 3:
        raise InputError(f"{path}: {len(rows)} trajectory rows; a closed lap needs at least 3")
    table = np.array(rows)
    s = table[:, 0]
    if abs(s[0]) > 1e-6:
        raise InputError(f"{path}, line {line_numbers[0]}: s_m starts at {s[0]}, expected 0")
    bad = np.flatnonzero(np.diff(s) <= 0.0)
    if bad.size:
        raise InputError(
            f"{path}, line {line_numbers[bad[0] + 1]}: s_m does not increase "
            f"({s[bad[0]]} then {s[bad[0] + 1]})"
        )
    if np.hypot(*(table[-1, 1:3] - table[0, 1:3])) < 1e-6 * max(s[-1], 1.0):
        if lap_length is None:
            lap_length = float(s[-1])
        table = table[:-1]  # a repeated first point closing the lap
        s = table[:, 0]
    if lap_length is None:
        lap_length = float(s[-1] + np.hypot(*(table[-1, 1:3] - table[0, 1:3])))
    if not lap_length > s[-1]:
        raise InputError(
            f"{path}: lap_length_m = {lap_length} is not beyond the last s_m = {s[-1]}"
        )
    bad = np.flatnonzero(table[:, 5] <= 0.0)
    if bad.size:
        raise InputError(
            f"{path}, line {line_numbers[bad[0]]}: vx_mps = {table[bad[0], 5]}; speeds "
            "must be positive"
        )
    return RaceTrajectory(
        *(_readonly(table[:, i]) for i in range(len(TRAJECTORY_COLUMNS))),
        lap_length_m=float(lap_length),
        source=str(path),
    )


def lap_time_of(trajectory: RaceTrajectory) -> float:
    """Lap time [s] of a race trajectory: trapezoid rule of ds / v on the closed lap.

    t = sum_i (s_{i+1} - s_i) * (1/v_i + 1/v_{i+1}) / 2 over all P intervals, the last
    from the last point to the first (length ``lap_length_m - s_m[-1]``).
    """
    s_closed = np.append(trajectory.s_m, trajectory.lap_length_m)
    inv_v = 1.0 / np.append(trajectory.vx_mps, trajectory.vx_mps[0])
    return float(np.sum(np.diff(s_closed) * 0.5 * (inv_v[:-1] + inv_v[1:])))


def lap_time_from_file(path: str | Path) -> float:
    """Lap time [s] recomputed from the s_m and vx_mps columns of a trajectory CSV.

    Reads the file with :func:`read_trajectory_csv` and applies :func:`lap_time_of`.

    Raises:
        InputError: as :func:`read_trajectory_csv`.
    """
    return lap_time_of(read_trajectory_csv(path))


# ------------------------------------------------------------------ full solution
_CONTROL_UNITS = {"delta": "rad"}


def full_columns(solution: Any) -> dict[str, np.ndarray]:
    """Every quantity of a solution as named (N,) columns, the unit as the name's suffix.

    At the N grid points s_k: ``s_m`` (reference arc length), ``s_line_m`` (driven
    arc length), ``t_s``, ``dt_s`` (time on the interval to s_k+1), ``x_m``, ``y_m``,
    ``psi_rad`` (car heading), ``kappa_line_radpm``, the states ``n_m``, ``xi_rad``,
    ``v_mps``, ``beta_rad``, ``omega_z_radps``; the controls held on [s_k, s_k+1]
    (``delta_rad``, ``f_drive_n``, ``f_brake_n``, ...); ``gamma_y_n`` (lateral load
    transfer, 0 without it); ``ax_mps2``, ``ay_mps2`` (car frame); and per wheel
    (``fl``, ``fr``, ``rl``, ``rr``) ``fx_<w>_n``, ``fy_<w>_n``, ``fz_<w>_n``,
    ``mu_<w>`` (fitted friction at the wheel), ``mu_ref_<w>`` (along the reference
    line) and ``kamm_<w>`` (share of the Kamm circle used, NaN where undefined);
    the last two and ``mu`` are dimensionless.
    """
    line = race_line(solution)
    cols: dict[str, np.ndarray] = {
        "s_m": solution.s_m,
        "s_line_m": line.driven_s(np.asarray(solution.s_m) - solution.s_m[0]),
        "t_s": solution.t_s,
        "dt_s": solution.dt_s,
        "x_m": solution.x_m,
        "y_m": solution.y_m,
        "psi_rad": solution.psi_rad,
        "kappa_line_radpm": solution.kappa_line_radpm,
        "n_m": solution.n_m,
        "xi_rad": solution.xi_rad,
        "v_mps": solution.v_mps,
        "beta_rad": solution.beta_rad,
        "omega_z_radps": solution.omega_z_radps,
    }
    for name, values in solution.controls.items():
        if name != "gamma_y":  # the same as the derived gamma_y_n
            cols[f"{name}_{_CONTROL_UNITS.get(name, 'n')}"] = values
    cols["gamma_y_n"] = solution.gamma_y_n
    cols["ax_mps2"] = solution.ax_mps2
    cols["ay_mps2"] = solution.ay_mps2
    for label, array, unit in (
        ("fx", solution.fx_n, "_n"),
        ("fy", solution.fy_n, "_n"),
        ("fz", solution.fz_n, "_n"),
        ("mu", solution.mu_wheel, ""),
        ("mu_ref", solution.mu_ref, ""),
        ("kamm", solution.kamm_usage, ""),
    ):
        for i, wheel in enumerate(WHEELS):
            cols[f"{label}_{wheel}{unit}"] = np.asarray(array)[:, i]
    return {name: np.asarray(values, dtype=float) for name, values in cols.items()}


def write_full(solution: Any, path: str | Path) -> Path:
    """Write every state, control and derived quantity at the grid points.

    The columns are those of :func:`full_columns`, N rows.  The format follows the
    suffix: ``.csv`` is comma separated with one header row of the column names
    (the unit is the name's suffix: ``_m``, ``_s``, ``_rad``, ``_mps``, ``_n`` for
    newton, ...; none for dimensionless) and ``%.10g`` numbers (``nan`` where
    undefined); ``.npz`` holds one (N,) array per column plus ``columns`` (names in
    order), ``wheels``, and scalars ``lap_time_s``, ``lap_length_m`` (driven),
    ``track_length_m``, ``ds_m``, ``track``, ``vehicle``, ``model``, ``solver``,
    ``status``.

    Args:
        solution: a :class:`seqlap.solution.Solution`.
        path: output file ending in ``.csv`` or ``.npz``.

    Returns:
        The path written.

    Raises:
        InputError: any other suffix, or the file cannot be written.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".csv", ".npz"):
        raise InputError(
            f"{path}: unknown format {path.suffix or '(no suffix)'!r} for the full "
            "solution; name the file .csv (comma separated) or .npz (NumPy archive)"
        )
    cols = full_columns(solution)
    try:
        if suffix == ".csv":
            table = np.column_stack(list(cols.values()))
            np.savetxt(path, table, fmt="%.10g", delimiter=",", header=",".join(cols), comments="")
        else:
            meta = {
                "columns": np.array(list(cols)),
                "wheels": np.array(WHEELS),
                "lap_time_s": np.float64(solution.lap_time_s),
                "lap_length_m": np.float64(race_line(solution).length_m),
                "track_length_m": np.float64(solution.track_length_m),
                "ds_m": np.float64(solution.ds_m),
                "track": np.array(str(solution.track_name)),
                "vehicle": np.array(str(solution.vehicle)),
                "model": np.array(str(solution.model)),
                "solver": np.array(str(solution.solver)),
                "status": np.array(str(solution.status)),
            }
            np.savez(path, **cols, **meta)
    except OSError as exc:
        raise InputError(f"{path}: cannot write the full solution ({exc.strerror})") from None
    return path
