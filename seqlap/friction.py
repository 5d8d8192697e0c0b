"""Tyre-road friction maps, friction updates and the per-wheel friction fit of the NLP.

Three layers:

* :class:`FrictionMap`: an immutable map ``mu(x_m, y_m)`` from TUM's tpamap/tpadata
  files, a plain ``x_m,y_m,mu`` CSV or a constant, looked up by nearest cell;
* patches (:class:`CirclePatch`, :class:`PolygonPatch`, :class:`ScalePatch`): the
  friction updates of a scenario, applied on top of a map with
  :meth:`FrictionMap.patched`; :func:`load_scenario` reads a scenario file;
* :func:`fit_wheel_friction`: Christ et al. (2019), Section 4.3.  At every grid point
  ``s_k`` and for every wheel it samples the map across the allowed range of the
  centre-of-gravity lateral offset ``n`` and fits ``mu_ij,k(n)`` by least squares, as a
  straight line or as a sum of Gaussians (eq. 15).  The result, :class:`WheelFriction`,
  holds plain arrays that the NLP takes as parameters.

Outside the map
---------------
A query point takes the mu of the nearest map cell if that cell's centre is within
``reach_m`` of it (on a grid map measured, at the grid's resolution, from the grid node
nearest the query).  The default reach is one grid diagonal (``sqrt(dx**2 + dy**2)``,
0.71 m on TUM's 0.5 m grids): a ring of one cell around the map still gets the nearest
cell, which covers points up to about one cell beyond the map's edge.  TUM's maps
cover the track and little more: on Berlin, the handling track and the rounded
rectangle every point of the drivable width, and up to 0.5 m beyond either boundary,
is covered; 1 m beyond is not.  For scattered points the default reach is 1.5 times
the largest nearest-neighbour spacing of the map points.  Points beyond the reach are
*outside*: by default :meth:`FrictionMap.mu` raises :class:`~seqlap.errors.InputError`
saying how many points are outside and where the first one is; give ``outside_mu`` to
use a fixed mu there instead, or ``reach_m=math.inf`` to always use the nearest cell.
Circle and polygon patches define mu where they lie, also outside the base map.

All friction values must be >= 0; mu = 0 (oil, ice) is allowed.  Values above
:data:`MU_MAX` are refused: they are no tyre-road friction coefficient (dry racing
slicks reach about 2), most likely a percentage (95 for 0.95).
"""

from __future__ import annotations

import difflib
import json
import math
import numbers
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import numpy as np
from matplotlib.path import Path as MplPath
from scipy.ndimage import distance_transform_edt
from scipy.spatial import cKDTree

from seqlap.errors import InputError

__all__ = [
    "MU_MAX",
    "WHEELS",
    "CirclePatch",
    "FrictionBasis",
    "FrictionMap",
    "Patch",
    "PolygonPatch",
    "ScalePatch",
    "Scenario",
    "WheelFriction",
    "WheelFrictionFitter",
    "fit_wheel_friction",
    "load_friction_files",
    "load_scenario",
    "patches_from_spec",
]

WHEELS = ("fl", "fr", "rl", "rr")

#: Largest friction coefficient accepted anywhere (maps, constants, patches, and the
#: mu a wheel sees after scale patches): dry racing slicks reach about 2.
MU_MAX = 3.0
_MU_RANGE = f"a finite number in [0, {MU_MAX:g}]"
_MU_HINT = f"mu above {MU_MAX:g} is no tyre-road friction coefficient (a percentage? 95 means 0.95)"

# A regular grid larger than this many cells is looked up with a KD-tree instead.
_MAX_GRID_CELLS = 30_000_000
# Relative ridge added to the normal equations of the fit (times trace / n_coeffs).
_RIDGE = 1e-12


def _is_number(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _check_mu(value: Any, what: str) -> float:
    """Return ``value`` as a float if it is a finite number in [0, MU_MAX], else raise
    InputError."""
    if not _is_number(value) or not math.isfinite(value) or value < 0:
        raise InputError(
            f"{what} must be a finite number >= 0, got {value!r}; "
            "give a friction coefficient such as 1.0 (0 is allowed for oil or ice)"
        )
    if value > MU_MAX:
        raise InputError(f"{what} must be {_MU_RANGE}, got {value!r}: {_MU_HINT}")
    return float(value)


# --------------------------------------------------------------------------- patches


@dataclass(frozen=True)
class CirclePatch:
    """Every point within ``radius_m`` (m) of (``x_m``, ``y_m``) gets friction ``mu``."""

    x_m: float
    y_m: float
    radius_m: float
    mu: float

    def __post_init__(self) -> None:
        for name in ("x_m", "y_m"):
            value = getattr(self, name)
            if not _is_number(value) or not math.isfinite(value):
                raise InputError(f"circle centre {name} must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        if not _is_number(self.radius_m) or not math.isfinite(self.radius_m) or self.radius_m < 0:
            raise InputError(
                f"circle radius must be a finite number >= 0 (metres), got {self.radius_m!r}"
            )
        object.__setattr__(self, "radius_m", float(self.radius_m))
        object.__setattr__(self, "mu", _check_mu(self.mu, "circle mu"))

    def apply(self, x_m: np.ndarray, y_m: np.ndarray, mu: np.ndarray) -> np.ndarray:
        """Return a copy of ``mu`` (same shape as ``x_m``, ``y_m``) with the circle set."""
        inside = (x_m - self.x_m) ** 2 + (y_m - self.y_m) ** 2 <= self.radius_m**2
        return np.where(inside, self.mu, mu)

    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) in m: no point outside it is changed."""
        r = self.radius_m
        return self.x_m - r, self.x_m + r, self.y_m - r, self.y_m + r


@dataclass(frozen=True)
class PolygonPatch:
    """Every point inside the polygon gets friction ``mu``.

    ``vertices`` is a (K, 2) sequence of (x_m, y_m) corners, K >= 3, stored as a tuple of
    pairs; the polygon is closed implicitly.  Inside-ness is
    :meth:`matplotlib.path.Path.contains_points` (points exactly on an edge may fall
    either way).
    """

    vertices: tuple[tuple[float, float], ...]
    mu: float

    def __post_init__(self) -> None:
        try:
            corners = np.asarray(self.vertices, dtype=float)
        except (TypeError, ValueError):
            corners = np.empty((0,))
        if corners.ndim != 2 or corners.shape[1] != 2 or corners.shape[0] < 3:
            raise InputError(
                "polygon vertices must be a list of at least 3 [x, y] pairs (metres), "
                f"got {self.vertices!r}"
            )
        if not np.all(np.isfinite(corners)):
            raise InputError(f"polygon vertices must be finite numbers, got {self.vertices!r}")
        _check_simple_polygon(corners)
        object.__setattr__(self, "vertices", tuple((float(x), float(y)) for x, y in corners))
        object.__setattr__(self, "mu", _check_mu(self.mu, "polygon mu"))

    def apply(self, x_m: np.ndarray, y_m: np.ndarray, mu: np.ndarray) -> np.ndarray:
        """Return a copy of ``mu`` (same shape as ``x_m``, ``y_m``) with the polygon set."""
        points = np.column_stack([x_m.ravel(), y_m.ravel()])
        inside = MplPath(np.asarray(self.vertices)).contains_points(points)
        return np.where(inside.reshape(x_m.shape), self.mu, mu)

    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) in m: no point outside it is changed."""
        x, y = np.asarray(self.vertices).T
        return float(x.min()), float(x.max()), float(y.min()), float(y.max())


def _check_simple_polygon(corners: np.ndarray) -> None:
    """Refuse (K, 2) polygon corners (m) that enclose no area or whose edges cross: which
    points such a polygon holds depends on a fill rule, not on what was meant.  A
    repeated corner (the first one again at the end, say) is allowed."""
    from seqlap.track import _first_self_intersection

    distinct = corners[np.any(corners != np.roll(corners, 1, axis=0), axis=1)]
    if len(distinct) >= 3:  # the centred corners' singular values: one is 0 on a line
        spread = np.linalg.svd(distinct - distinct.mean(axis=0), compute_uv=False)
    if len(distinct) < 3 or not spread[1] > 1e-9 * spread[0]:
        raise InputError(
            f"polygon {corners.tolist()} encloses no area (fewer than 3 distinct corners, or "
            "all on one line); give at least 3 corners [x, y] (metres) around the patch"
        )
    crossing = _first_self_intersection(distinct)
    if crossing is not None:
        i, j = crossing
        k = len(distinct)
        raise InputError(
            f"polygon {corners.tolist()}: its edge from {distinct[i].tolist()} to "
            f"{distinct[(i + 1) % k].tolist()} crosses the edge from {distinct[j].tolist()} "
            f"to {distinct[(j + 1) % k].tolist()}; list the corners in order around the "
            "patch (clockwise or anticlockwise)"
        )


@dataclass(frozen=True)
class ScalePatch:
    """Every mu is multiplied by ``factor`` (>= 0), e.g. 0.85 for the onset of rain."""

    factor: float

    def __post_init__(self) -> None:
        if not _is_number(self.factor) or not math.isfinite(self.factor) or self.factor < 0:
            raise InputError(f"scale factor must be a finite number >= 0, got {self.factor!r}")
        object.__setattr__(self, "factor", float(self.factor))

    def apply(self, x_m: np.ndarray, y_m: np.ndarray, mu: np.ndarray) -> np.ndarray:
        """Return ``mu * factor`` (the positions are not needed)."""
        return mu * self.factor

    def extent(self) -> None:
        """None: the scale changes every point."""
        return None


Patch = CirclePatch | PolygonPatch | ScalePatch
_PATCH_TYPES = (CirclePatch, PolygonPatch, ScalePatch)


def patches_from_spec(entries: Any, source: str) -> tuple[Patch, ...]:
    """Parse a scenario's ``update`` list into patches, in order.

    Args:
        entries: the JSON list, each entry ``{"circle": [x, y, r], "mu": M}``,
            ``{"polygon": [[x, y], ...], "mu": M}`` or ``{"scale": F}``.
        source: where the list came from (file and key), used in error messages.

    Raises:
        InputError: naming ``source`` and the entry index, for an unknown or missing
            key, a wrong number of values, a negative mu, radius or factor.
    """
    if not isinstance(entries, list):
        raise InputError(
            f"{source}: the update must be a list of patches such as "
            f'[{{"circle": [x, y, r], "mu": 0.7}}], got {type(entries).__name__}'
        )
    patches: list[Patch] = []
    for index, entry in enumerate(entries):
        where = f"{source}: update entry {index}"
        if not isinstance(entry, dict):
            raise InputError(f'{where}: must be an object such as {{"scale": 0.9}}, got {entry!r}')
        kinds = [key for key in ("circle", "polygon", "scale") if key in entry]
        if len(kinds) != 1:
            raise InputError(
                f"{where}: needs exactly one of the keys 'circle', 'polygon', 'scale', "
                f"got keys {sorted(entry)}"
            )
        kind = kinds[0]
        allowed = {kind} if kind == "scale" else {kind, "mu"}
        unknown = sorted(set(entry) - allowed)
        if unknown:
            raise InputError(
                f"{where}: unknown key(s) {unknown} for a {kind} patch; allowed: {sorted(allowed)}"
            )
        if kind != "scale" and "mu" not in entry:
            raise InputError(f"{where}: a {kind} patch needs a 'mu' value, e.g. \"mu\": 0.7")
        try:
            patches.append(_patch_from_entry(kind, entry))
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None
    return tuple(patches)


def _patch_from_entry(kind: str, entry: dict[str, Any]) -> Patch:
    value = entry[kind]
    if kind == "scale":
        return ScalePatch(value)
    if kind == "circle":
        if not isinstance(value, list) or len(value) != 3:
            raise InputError(f"'circle' must be [x_m, y_m, radius_m] (3 numbers), got {value!r}")
        return CirclePatch(value[0], value[1], value[2], entry["mu"])
    if not isinstance(value, list) or not all(
        isinstance(p, list) and len(p) == 2 and all(_is_number(c) for c in p) for p in value
    ):
        raise InputError(f"'polygon' must be a list of [x_m, y_m] pairs, got {value!r}")
    return PolygonPatch(tuple(tuple(p) for p in value), entry["mu"])


# --------------------------------------------------------------------------- lookups


class _Lookup(Protocol):
    reach_m: float

    def values(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        """mu at the 1-D query arrays; NaN where the point is outside the map."""


@dataclass(frozen=True, eq=False)
class _ConstantLookup:
    mu: float
    reach_m: float = math.inf

    def values(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        return np.full(x_m.shape, self.mu)


@dataclass(frozen=True, eq=False)
class _GridLookup:
    """Nearest cell on a regular grid, O(1) per point: one rounding and one array read.

    ``table[i, j]`` is the mu of the grid node (x0 + i*dx, y0 + j*dy): the map cell
    there, or for an empty node the nearest map cell if that is within ``reach_m``,
    else NaN.  With an infinite reach, queries beyond the table are clamped to its edge.
    """

    x0: float
    y0: float
    dx: float
    dy: float
    table: np.ndarray
    reach_m: float

    def values(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        nx, ny = self.table.shape
        ix = np.rint((x_m - self.x0) / self.dx)
        iy = np.rint((y_m - self.y0) / self.dy)
        inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        ixc = np.clip(ix, 0, nx - 1).astype(np.intp)
        iyc = np.clip(iy, 0, ny - 1).astype(np.intp)
        out = self.table[ixc, iyc]
        if math.isfinite(self.reach_m):
            out[~inside] = np.nan
        return out


@dataclass(frozen=True, eq=False)
class _TreeLookup:
    """Nearest scattered point with a KD-tree built once."""

    tree: cKDTree
    mu: np.ndarray
    reach_m: float

    def values(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        dist, idx = self.tree.query(np.column_stack([x_m, y_m]), distance_upper_bound=self.reach_m)
        found = np.isfinite(dist)
        out = np.full(x_m.shape, np.nan)
        out[found] = self.mu[idx[found]]
        return out


def _grid_step(values: np.ndarray) -> float | None:
    """The step of a regular 1-D lattice containing all ``values``, or None."""
    unique = np.unique(np.round(values, 9))
    if unique.size < 2:
        return None
    step = float(np.min(np.diff(unique)))
    index = (unique - unique[0]) / step
    if np.max(np.abs(index - np.rint(index))) > 1e-6:
        return None
    return step


def _first_duplicate(x_m: np.ndarray, y_m: np.ndarray) -> tuple[int, int] | None:
    """Indices (i < j) of two points at the same position, or None."""
    order = np.lexsort((y_m, x_m))
    repeated = np.flatnonzero((np.diff(x_m[order]) == 0) & (np.diff(y_m[order]) == 0))
    if not repeated.size:
        return None
    first, second = sorted(int(i) for i in order[repeated[0] : repeated[0] + 2])
    return first, second


def _make_lookup(
    x_m: np.ndarray, y_m: np.ndarray, mu: np.ndarray, reach_m: float | None, source: str
) -> _Lookup:
    """A grid lookup if the points lie on a regular grid of moderate size, else a KD-tree."""
    if reach_m is not None and (not _is_number(reach_m) or not reach_m > 0):
        raise InputError(f"{source}: reach_m must be > 0 (metres) or None, got {reach_m!r}")
    pair = _first_duplicate(x_m, y_m)
    if pair is not None:
        first, second = pair
        raise InputError(
            f"{source}: data rows {first} and {second} (0-based) are the same cell "
            f"({x_m[first]:.3f}, {y_m[first]:.3f}); remove the duplicate"
        )
    dx, dy = _grid_step(x_m), _grid_step(y_m)
    if dx is not None and dy is not None:
        reach = math.hypot(dx, dy) if reach_m is None else float(reach_m)
        pad = 1 if not math.isfinite(reach) else math.ceil(reach / min(dx, dy)) + 1
        ix = np.rint((x_m - x_m.min()) / dx).astype(np.intp) + pad
        iy = np.rint((y_m - y_m.min()) / dy).astype(np.intp) + pad
        shape = (int(ix.max()) + 1 + pad, int(iy.max()) + 1 + pad)
        if shape[0] * shape[1] <= _MAX_GRID_CELLS and _mostly_adjacent(ix, iy, shape):
            return _grid_lookup(x_m, y_m, mu, ix, iy, shape, pad, (dx, dy), reach)
    tree = cKDTree(np.column_stack([x_m, y_m]))
    if reach_m is not None:
        reach = float(reach_m)
    elif x_m.size < 2:
        reach = math.inf
    else:
        spacing, _ = tree.query(np.column_stack([x_m, y_m]), k=2)
        reach = 1.5 * float(spacing[:, 1].max())
    return _TreeLookup(tree, mu, reach)


def _mostly_adjacent(ix: np.ndarray, iy: np.ndarray, shape: tuple[int, int]) -> bool:
    """True if most points have a neighbour on the grid: a gridded map, not a scatter of
    points that merely have rounded coordinates (indices are padded, so +-1 stays inside)."""
    filled = np.zeros(shape, dtype=bool)
    filled[ix, iy] = True
    neighbour = filled[ix - 1, iy] | filled[ix + 1, iy] | filled[ix, iy - 1] | filled[ix, iy + 1]
    return bool(np.mean(neighbour) >= 0.5)


def _grid_lookup(
    x_m: np.ndarray,
    y_m: np.ndarray,
    mu: np.ndarray,
    ix: np.ndarray,
    iy: np.ndarray,
    shape: tuple[int, int],
    pad: int,
    step: tuple[float, float],
    reach: float,
) -> _GridLookup:
    """Build the padded lookup table from the points' (padded) grid indices."""
    table = np.full(shape, np.nan)
    table[ix, iy] = mu
    empty = np.isnan(table)
    dist, (ii, jj) = distance_transform_edt(empty, sampling=step, return_indices=True)
    fill = empty & (dist <= reach * (1 + 1e-9))
    table[fill] = table[ii[fill], jj[fill]]
    table.setflags(write=False)
    x0 = float(x_m.min()) - pad * step[0]
    y0 = float(y_m.min()) - pad * step[1]
    return _GridLookup(x0, y0, step[0], step[1], table, reach)


# --------------------------------------------------------------------------- file readers


def _read_table(path: Path, delimiter: str, columns: tuple[str, ...]) -> np.ndarray:
    """Read a numeric CSV with ``#`` comment lines into an (R, len(columns)) array."""
    what = f"{delimiter.join(columns)}"
    if not path.is_file():
        raise InputError(f"{path}: file not found; give an existing {what} file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # loadtxt warns on an empty file
            data = np.loadtxt(path, delimiter=delimiter, comments="#", ndmin=2, dtype=float)
    except (ValueError, UnicodeDecodeError):
        data = None
    if data is not None and data.shape[0] == 0:
        raise InputError(f"{path}: no data rows; expected lines '{what}'")
    if data is None or data.shape[1] != len(columns):
        _raise_bad_line(path, delimiter, columns)
    if not np.all(np.isfinite(data)):
        row = int(np.flatnonzero(~np.all(np.isfinite(data), axis=1))[0])
        raise InputError(f"{path}: data row {row} (0-based) is not finite; fix or remove it")
    return data


def _raise_bad_line(path: Path, delimiter: str, columns: tuple[str, ...]) -> None:
    """Find the first malformed line of a CSV and raise an InputError naming it."""
    what = f"{delimiter.join(columns)}"
    try:
        lines = path.read_text().splitlines()
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not a text file ({exc}); expected lines '{what}'") from None
    for number, line in enumerate(lines, start=1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        fields = text.split(delimiter)
        try:
            [float(f) for f in fields]
        except ValueError:
            fields = []
        if len(fields) != len(columns):
            raise InputError(
                f"{path}, line {number}: expected {len(columns)} numbers '{what}' separated by "
                f"'{delimiter}', got {line!r}; fix the line or use a '#' comment"
            )
    raise InputError(f"{path}: could not read it as '{what}' lines")


def _read_json(path: Path, missing: str) -> Any:
    """The parsed JSON of ``path``; an InputError naming the file (``missing`` says
    what to do when it does not exist), the line and column of invalid JSON, or a key
    given twice in one object (JSON would keep the last one without a word)."""
    if not path.is_file():
        raise InputError(f"{path}: {missing}")

    def unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        obj = dict(pairs)
        if len(obj) == len(pairs):
            return obj
        seen: set[str] = set()
        for key, _ in pairs:
            if key in seen:
                break
            seen.add(key)
        raise InputError(
            f"{path}: key {key!r} appears twice in one object (JSON keeps only the last, "
            "the first would be ignored); keep one of them"
        )

    try:
        return json.loads(path.read_text(), object_pairs_hook=unique_keys)
    except json.JSONDecodeError as exc:
        raise InputError(
            f"{path}, line {exc.lineno} column {exc.colno}: invalid JSON ({exc.msg})"
        ) from None
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not a text file ({exc})") from None


def _read_tpadata(path: Path, n_rows: int) -> np.ndarray:
    """Read a tpadata JSON ``{"row index": [mu], ...}`` into an (n_rows,) array."""
    data = _read_json(path, "file not found; give the tpadata JSON of the tpamap")
    if not isinstance(data, dict):
        raise InputError(
            f'{path}: expected an object {{"row index": [mu], ...}}, got {type(data).__name__}'
        )
    try:
        rows = np.fromiter((int(key) for key in data), dtype=np.int64, count=len(data))
    except ValueError:
        bad = next(key for key in data if not key.strip().lstrip("-").isdigit())
        raise InputError(
            f"{path}: key {bad!r} is not a row index; keys are 0-based tpamap rows"
        ) from None
    try:
        values = np.array(list(data.values()), dtype=float)
    except (TypeError, ValueError):
        values = np.empty((0,))
    if values.ndim == 2 and values.shape[1] == 1:
        values = values[:, 0]
    if (
        values.shape != (len(data),)
        or not np.all(np.isfinite(values))
        or np.any(values < 0)
        or np.any(values > MU_MAX)
    ):
        checked = []
        for key, value in data.items():
            mu = value[0] if isinstance(value, list) and len(value) == 1 else value
            if not _is_number(mu) or not math.isfinite(mu) or mu < 0:
                raise InputError(
                    f"{path}: key {key!r}: expected [mu] with one finite mu >= 0, got {value!r}"
                )
            if mu > MU_MAX:
                raise InputError(
                    f"{path}: key {key!r}: mu = {mu!r} is above {MU_MAX:g}; {_MU_HINT}"
                )
            checked.append(float(mu))
        values = np.array(checked)
    if np.any((rows < 0) | (rows >= n_rows)):
        bad = int(rows[(rows < 0) | (rows >= n_rows)][0])
        raise InputError(
            f"{path}: row index {bad} is outside the tpamap's {n_rows} rows (0..{n_rows - 1}); "
            "check that the tpadata belongs to this tpamap"
        )
    mu = np.full(n_rows, np.nan)
    mu[rows] = values
    missing = np.flatnonzero(np.isnan(mu))
    if missing.size:
        raise InputError(
            f"{path}: {missing.size} of the tpamap's {n_rows} rows have no mu "
            f"(first: row {int(missing[0])}); check that the tpadata belongs to this tpamap"
        )
    return mu


# --------------------------------------------------------------------------- friction map


@dataclass(frozen=True, eq=False, repr=False)
class FrictionMap:
    """An immutable friction map ``mu(x_m, y_m)``; build it with the class methods.

    Attributes:
        source: a description of where the map came from (file names or "constant").
        patches: the patches applied, in order, on top of the base map.
        outside_mu: mu used outside the base map, or None to raise there (see the
            module docstring).
    """

    _base: _Lookup
    source: str
    patches: tuple[Patch, ...] = ()
    outside_mu: float | None = None

    @classmethod
    def constant(cls, mu: float) -> FrictionMap:
        """A uniform map with friction ``mu`` (>= 0) everywhere."""
        return cls(_ConstantLookup(_check_mu(mu, "constant friction mu")), f"constant {mu:g}")

    @classmethod
    def from_points(
        cls,
        x_m: np.ndarray,
        y_m: np.ndarray,
        mu: np.ndarray,
        *,
        reach_m: float | None = None,
        outside_mu: float | None = None,
        source: str = "points",
    ) -> FrictionMap:
        """A nearest-point map from (R,) arrays of positions (m) and friction values.

        Points on a regular grid are looked up on that grid (O(1) per query), others
        with a KD-tree.  ``reach_m`` and ``outside_mu``: see the module docstring.
        """
        x_m, y_m, mu = (np.array(a, dtype=float).ravel() for a in (x_m, y_m, mu))
        if not (x_m.size == y_m.size == mu.size) or x_m.size == 0:
            raise InputError(
                f"{source}: x_m, y_m and mu must be non-empty and of equal length, "
                f"got {x_m.size}, {y_m.size}, {mu.size}"
            )
        if not np.all(np.isfinite(np.concatenate([x_m, y_m, mu]))) or np.any(mu < 0):
            bad = int(np.flatnonzero(~(np.isfinite(x_m + y_m + mu) & (mu >= 0)))[0])
            raise InputError(
                f"{source}: point {bad} (0-based) has x={x_m[bad]}, y={y_m[bad]}, mu={mu[bad]}; "
                "positions must be finite and mu a finite number >= 0"
            )
        if outside_mu is not None:
            outside_mu = _check_mu(outside_mu, f"{source}: outside_mu")
        mu.setflags(write=False)
        lookup = _make_lookup(x_m, y_m, mu, reach_m, source)
        return cls(lookup, source, (), outside_mu)

    @classmethod
    def from_tpa(
        cls,
        tpamap: str | Path,
        tpadata: str | Path,
        *,
        reach_m: float | None = None,
        outside_mu: float | None = None,
    ) -> FrictionMap:
        """A map from TUM's ``*_tpamap.csv`` (``x_m;y_m`` cell centres) and ``*_tpadata.json``.

        The cells (0.5 m grid in TUM's maps) are put into a regular lookup array once;
        queries take the nearest cell.  ``reach_m`` and ``outside_mu``: see the module
        docstring.
        """
        tpamap, tpadata = Path(tpamap), Path(tpadata)
        xy = _read_table(tpamap, ";", ("x_m", "y_m"))
        pair = _first_duplicate(xy[:, 0], xy[:, 1])
        if pair is not None:
            # the tpamap's fault, before the tpadata is read (its rows are the cells')
            raise InputError(
                f"{tpamap}: cells {pair[0]} and {pair[1]} (0-based data rows) are at the "
                f"same position ({xy[pair[0], 0]:.3f}, {xy[pair[0], 1]:.3f}); remove one "
                "(and renumber the tpadata's rows after it)"
            )
        mu = _read_tpadata(tpadata, xy.shape[0])
        return cls.from_points(
            xy[:, 0],
            xy[:, 1],
            mu,
            reach_m=reach_m,
            outside_mu=outside_mu,
            source=f"{tpamap.name} + {tpadata.name}",
        )

    @classmethod
    def from_csv(
        cls, path: str | Path, *, reach_m: float | None = None, outside_mu: float | None = None
    ) -> FrictionMap:
        """A map from a plain CSV of ``x_m,y_m,mu`` rows (``#`` lines are comments).

        The points may be scattered or gridded; lookup is by nearest point.
        """
        path = Path(path)
        data = _read_table(path, ",", ("x_m", "y_m", "mu"))
        if np.any(data[:, 2] < 0):
            row = int(np.flatnonzero(data[:, 2] < 0)[0])
            raise InputError(
                f"{path}: data row {row} (0-based) has mu = {data[row, 2]} < 0; mu must be >= 0"
            )
        if np.any(data[:, 2] > MU_MAX):
            row = int(np.flatnonzero(data[:, 2] > MU_MAX)[0])
            raise InputError(
                f"{path}: data row {row} (0-based) has mu = {data[row, 2]:g}, above "
                f"{MU_MAX:g}; {_MU_HINT}"
            )
        return cls.from_points(
            data[:, 0],
            data[:, 1],
            data[:, 2],
            reach_m=reach_m,
            outside_mu=outside_mu,
            source=str(path),
        )

    @classmethod
    def from_spec(
        cls, spec: Any, base_dir: str | Path, *, source: str = "friction spec"
    ) -> FrictionMap:
        """A map from the scenario format ``{"constant": MU}`` or
        ``{"tpamap": FILE, "tpadata": FILE}`` (paths relative to ``base_dir``).

        ``source`` names the file and key in error messages.
        """
        if isinstance(spec, dict) and set(spec) == {"constant"}:
            try:
                return cls.constant(spec["constant"])
            except InputError as exc:
                raise InputError(f"{source}: {exc}") from None
        if isinstance(spec, dict) and set(spec) == {"tpamap", "tpadata"}:
            paths = [spec["tpamap"], spec["tpadata"]]
            if not all(isinstance(p, str) and p for p in paths):
                raise InputError(f"{source}: 'tpamap' and 'tpadata' must be file names, got {spec}")
            try:
                return cls.from_tpa(Path(base_dir) / paths[0], Path(base_dir) / paths[1])
            except InputError as exc:
                raise InputError(f"{source}: {exc}") from None
        raise InputError(
            f'{source}: expected {{"constant": MU}} or {{"tpamap": "FILE.csv", '
            f'"tpadata": "FILE.json"}}, got {spec!r}'
        )

    @property
    def constant_mu(self) -> float | None:
        """The mu of a map that is uniform (a constant with only scale patches), else None."""
        if not isinstance(self._base, _ConstantLookup):
            return None
        if not all(isinstance(p, ScalePatch) for p in self.patches):
            return None
        return float(math.prod([self._base.mu, *(p.factor for p in self.patches)]))

    def patched(self, patches: Sequence[Patch]) -> FrictionMap:
        """A new map: this one with ``patches`` applied in order after the existing ones.

        The patches are evaluated exactly at each query point; this map is unchanged.
        """
        patches = tuple(patches)
        for index, patch in enumerate(patches):
            if not isinstance(patch, _PATCH_TYPES):
                raise InputError(
                    f"patch {index} is a {type(patch).__name__}; use CirclePatch, PolygonPatch "
                    "or ScalePatch"
                )
        return FrictionMap(self._base, self.source, self.patches + patches, self.outside_mu)

    def mu(self, x_m: Any, y_m: Any) -> np.ndarray:
        """Friction at positions ``x_m``, ``y_m`` (m, broadcastable arrays).

        Returns:
            float array of the broadcast shape.

        Raises:
            InputError: if a position is not finite, or lies outside the map with no
                ``outside_mu`` and no circle/polygon patch covering it.
        """
        x, y = np.broadcast_arrays(np.asarray(x_m, dtype=float), np.asarray(y_m, dtype=float))
        shape = x.shape
        x, y = x.ravel(), y.ravel()
        finite = np.isfinite(x) & np.isfinite(y)
        if not np.all(finite):
            first = int(np.flatnonzero(~finite)[0])
            raise InputError(
                f"friction map {self.source}: {int(np.sum(~finite))} query positions are NaN or "
                f"infinite (first: flat index {first}); check the track and vehicle geometry"
            )
        values = self._base.values(x, y)
        if self.outside_mu is not None:
            values = np.where(np.isnan(values), self.outside_mu, values)
        for patch in self.patches:
            values = patch.apply(x, y, values)
        outside = np.isnan(values)
        if np.any(outside):
            first = int(np.flatnonzero(outside)[0])
            raise InputError(
                f"friction map {self.source}: {int(np.sum(outside))} of {x.size} query points "
                f"are outside the map (farther than {self._base.reach_m:.2f} m from any cell); "
                f"the first is at x={x[first]:.2f} m, y={y[first]:.2f} m. Use a map that covers "
                "the track, or give outside_mu (a fixed mu there) or a larger reach_m"
            )
        return values.reshape(shape)

    def __repr__(self) -> str:
        return f"FrictionMap({self.source!r}, patches={len(self.patches)})"


def load_friction_files(
    paths: Sequence[str | Path], *, outside_mu: float | None = None
) -> FrictionMap:
    """The map behind the CLI's ``--friction``.

    One path: a plain ``x_m,y_m,mu`` CSV (or, if it is not a file but a number, a
    constant mu).  Two paths: a tpamap CSV and its tpadata JSON, in either order (the
    ``.json`` one is the tpadata).
    """
    paths = [Path(p) for p in paths]
    if len(paths) == 1:
        path = paths[0]
        if not path.exists():
            try:
                value = float(str(path))
            except ValueError:
                value = None
            if value is not None:  # a constant mu (its own error when out of range)
                return FrictionMap.constant(value)
        if path.name.endswith("_tpamap.csv"):
            raise InputError(
                f"{path}: a tpamap needs its tpadata; pass both files, e.g. "
                f"--friction {path} {path.name.replace('_tpamap.csv', '_tpadata.json')}"
            )
        return FrictionMap.from_csv(path, outside_mu=outside_mu)
    if len(paths) == 2:
        json_paths = [p for p in paths if p.suffix.lower() == ".json"]
        if len(json_paths) != 1:
            raise InputError(
                f"friction files {[str(p) for p in paths]}: two files must be a tpamap CSV and "
                "its tpadata JSON (exactly one ending in .json)"
            )
        tpadata = json_paths[0]
        tpamap = paths[1] if paths[0] is tpadata else paths[0]
        return FrictionMap.from_tpa(tpamap, tpadata, outside_mu=outside_mu)
    raise InputError(
        f"friction files {[str(p) for p in paths]}: give one plain CSV (x_m,y_m,mu), "
        "or a tpamap CSV and its tpadata JSON"
    )


# --------------------------------------------------------------------------- scenarios


@dataclass(frozen=True)
class Scenario:
    """A replanning case: a track, the friction of the first plan and its update.

    Attributes:
        name: scenario name.
        track_path: the track CSV (resolved against the scenario file's folder).
        vehicle: name of a built-in vehicle preset (e.g. ``devbot``), or the path
            of a vehicle TOML file (resolved against the scenario file's folder).
        friction: the map before the update.
        update: the patches that arrive afterwards, in order.
        source: the scenario file.
    """

    name: str
    track_path: Path
    vehicle: str
    friction: FrictionMap
    update: tuple[Patch, ...]
    source: Path

    @property
    def friction_updated(self) -> FrictionMap:
        """The map after the update: ``friction`` with ``update`` applied."""
        return self.friction.patched(self.update)


_SCENARIO_KEYS = {"name", "track", "vehicle", "friction", "update"}


def load_scenario(path: str | Path) -> Scenario:
    """Read a scenario JSON (format: ``shared/data/scenarios/README.md``).

    Keys ``track``, ``vehicle`` and ``friction`` are required; ``name`` defaults to the
    file's stem and ``update`` to no patches.  Paths are relative to the JSON file.

    Raises:
        InputError: naming the file and key, for a missing file, invalid JSON, a
            missing or unknown key, or a bad value.
    """
    path = Path(path)
    data = _read_json(path, "scenario file not found")
    if not isinstance(data, dict):
        raise InputError(f"{path}: a scenario must be a JSON object, got {type(data).__name__}")
    unknown = sorted(set(data) - _SCENARIO_KEYS)
    if unknown:
        raise InputError(f"{path}: unknown key(s) {unknown}; allowed: {sorted(_SCENARIO_KEYS)}")
    missing = sorted({"track", "vehicle", "friction"} - set(data))
    if missing:
        raise InputError(
            f"{path}: missing key(s) {missing}; a scenario needs 'track' (CSV path), "
            "'vehicle' (preset name) and 'friction'"
        )
    for key in ("name", "track", "vehicle"):
        if key in data and not (isinstance(data[key], str) and data[key]):
            raise InputError(f"{path}: key '{key}' must be a non-empty string, got {data[key]!r}")
    track_path = (path.parent / data["track"]).resolve()
    if not track_path.is_file():
        raise InputError(
            f"{path}: key 'track': {data['track']!r} not found (looked at {track_path}); "
            "paths are relative to the scenario file"
        )
    vehicle = _scenario_vehicle(data["vehicle"], path)
    friction = FrictionMap.from_spec(
        data["friction"], path.parent, source=f"{path}: key 'friction'"
    )
    update = patches_from_spec(data.get("update", []), f"{path}: key 'update'")
    return Scenario(
        name=data.get("name", path.stem),
        track_path=track_path,
        vehicle=vehicle,
        friction=friction,
        update=update,
        source=path,
    )


def _scenario_vehicle(name: str, path: Path) -> str:
    """A scenario's ``vehicle``: a preset name as it is, a TOML file (a name ending in
    ``.toml`` or with a path separator) resolved against the scenario's folder like
    its other paths; anything else is refused naming the file and key."""
    from seqlap.vehicle import PRESETS

    if name in PRESETS:
        return name
    if not (name.lower().endswith(".toml") or "/" in name or "\\" in name):
        close = difflib.get_close_matches(name, PRESETS, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise InputError(
            f"{path}: key 'vehicle': unknown vehicle preset {name!r}{hint}; use one of "
            f"{', '.join(PRESETS)}, or the path of a vehicle .toml file (relative to the "
            "scenario file)"
        )
    vehicle_path = (path.parent / name).resolve()
    if not vehicle_path.is_file():
        raise InputError(
            f"{path}: key 'vehicle': {name!r} not found (looked at {vehicle_path}); "
            "paths are relative to the scenario file"
        )
    return str(vehicle_path)


# --------------------------------------------------------------------------- wheel fit


@dataclass(frozen=True)
class FrictionBasis:
    """How ``mu_ij,k(n)`` is represented across the track at each grid point.

    Attributes:
        kind: ``"gaussian"`` (eq. 15: sum of ``n_gauss`` Gaussians) or ``"linear"``
            (``mu = c0 + c1*n``).
        n_gauss: number of Gaussians, centres evenly spaced over [n_lo_k, n_hi_k]
            (default 11, as the paper uses on Berlin).
        sigma_m: Gaussian width (m) at every grid point; None = ``sigma_scale`` times
            the spacing of the centres at each grid point, but at least ``dn_m``
            (narrower Gaussians are not resolved by the samples).
        dn_m: largest sampling step across the width (m); the paper uses 0.1 m.
        sigma_scale: width of the Gaussians in centre spacings when ``sigma_m`` is
            None.  1.5 by default: with the centres spanning exactly [n_lo, n_hi], a
            width of one spacing cannot follow the map near the edges (on a uniform
            map it leaves errors of 0.03 there, worse than a straight line), while
            1.5 spacings fits Berlin's varmue maps better than a line and keeps the
            normal equations well conditioned (coefficients stay below about 10).
        erode_m: before fitting, each wheel's samples across the width are replaced
            by their minimum within +-``erode_m`` (m) in n, a 1-D erosion, so that the
            smooth fit errs on the safe side at the edge of a low-friction patch
            instead of smearing grip into it (the Gaussian fit cannot follow a step);
            0 (the default, the paper's fit) leaves the samples as they are.
    """

    kind: str = "gaussian"
    n_gauss: int = 11
    sigma_m: float | None = None
    dn_m: float = 0.1
    sigma_scale: float = 1.5
    erode_m: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in ("gaussian", "linear"):
            raise InputError(
                f"friction basis kind must be 'gaussian' or 'linear', got {self.kind!r}"
            )
        if not isinstance(self.n_gauss, numbers.Integral) or isinstance(self.n_gauss, bool):
            raise InputError(f"n_gauss must be an integer >= 1, got {self.n_gauss!r}")
        if self.n_gauss < 1:
            raise InputError(f"n_gauss must be an integer >= 1, got {self.n_gauss!r}")
        if self.sigma_m is not None and not (_is_number(self.sigma_m) and self.sigma_m > 0):
            raise InputError(f"sigma_m must be > 0 (metres) or None, got {self.sigma_m!r}")
        if not (_is_number(self.sigma_scale) and 0 < self.sigma_scale < math.inf):
            raise InputError(f"sigma_scale must be a finite number > 0, got {self.sigma_scale!r}")
        if not (_is_number(self.dn_m) and 0 < self.dn_m < math.inf):
            raise InputError(f"dn_m must be a finite number > 0 (metres), got {self.dn_m!r}")
        if not (_is_number(self.erode_m) and 0 <= self.erode_m < math.inf):
            raise InputError(f"erode_m must be a finite number >= 0 (metres), got {self.erode_m!r}")

    @property
    def n_coeffs(self) -> int:
        """Coefficients per wheel and grid point: 2 (linear) or ``n_gauss``."""
        return 2 if self.kind == "linear" else self.n_gauss


def _readonly(array: np.ndarray) -> np.ndarray:
    array = np.ascontiguousarray(array, dtype=float)
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class WheelFriction:
    """Fitted ``mu_ij,k(n)`` for every grid point k (N of them) and wheel (``WHEELS``).

    Gaussian: ``mu = sum_q coeffs[k, w, q] * exp(-(n - centres_m[k, q])**2 / (2 sigma_m[k]**2))``;
    linear: ``mu = coeffs[k, w, 0] + coeffs[k, w, 1] * n``.  The fit is valid for n in
    [n_lo_m[k], n_hi_m[k]]; a Gaussian fit decays towards 0 outside it.

    Attributes:
        basis: the representation used.
        n_lo_m, n_hi_m: (N,) the fitted range of the CoG lateral offset (m, left > 0).
        coeffs: (N, 4, n_coeffs).
        centres_m: (N, n_coeffs) Gaussian centres (m); zeros for linear.
        sigma_m: (N,) Gaussian width (m); ones for linear.
        mu_ref: (N, 4) the map at each wheel with the CoG on the reference line (n = 0),
            the "mu along the reference line" that scales the lateral tyre force, eq. (5).
        rms_error, max_error: (4,) RMS and largest absolute fit error per wheel over all
            samples.
    """

    basis: FrictionBasis
    n_lo_m: np.ndarray
    n_hi_m: np.ndarray
    coeffs: np.ndarray
    centres_m: np.ndarray
    sigma_m: np.ndarray
    mu_ref: np.ndarray
    rms_error: np.ndarray = field(repr=False)
    max_error: np.ndarray = field(repr=False)

    def mu(self, n_m: Any) -> np.ndarray:
        """Evaluate the fit at CoG offsets ``n_m`` (m): (N,) -> (N, 4), (N, M) -> (N, M, 4)."""
        n = np.asarray(n_m, dtype=float)
        n_points = self.coeffs.shape[0]
        if n.ndim not in (1, 2) or n.shape[0] != n_points:
            raise InputError(
                f"WheelFriction.mu: n_m must have shape ({n_points},) or ({n_points}, M), "
                f"got {n.shape}"
            )
        n2 = n if n.ndim == 2 else n[:, None]
        features = _features(self.basis, n2, self.centres_m, self.sigma_m)
        out = np.einsum("kmq,kwq->kmw", features, self.coeffs)
        return out if n.ndim == 2 else out[:, 0, :]


def _features(
    basis: FrictionBasis, n: np.ndarray, centres: np.ndarray, sigma: np.ndarray
) -> np.ndarray:
    """Basis functions at offsets n (N, M) -> (N, M, n_coeffs), in the stored form."""
    if basis.kind == "linear":
        return np.stack([np.ones_like(n), n], axis=-1)
    d = (n[:, :, None] - centres[:, None, :]) / sigma[:, None, None]
    return np.exp(-0.5 * d * d)


def _wheel_positions(track: Any, vehicle: Any, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Wheel positions (m) for CoG offsets n (N, M) -> x, y of shape (N, M, 4).

    The vehicle is taken as aligned with the reference line (xi neglected, as in the
    paper): wheel = P_k + a_w * t_k + (n + b_w) * N_k with a = (lf, lf, -lr, -lr) and
    b = (tw_f/2, -tw_f/2, tw_r/2, -tw_r/2) for (fl, fr, rl, rr).
    """
    along = np.array([vehicle.lf_m, vehicle.lf_m, -vehicle.lr_m, -vehicle.lr_m], dtype=float)
    half_f, half_r = vehicle.track_width_front_m / 2, vehicle.track_width_rear_m / 2
    across = np.array([half_f, -half_f, half_r, -half_r], dtype=float)
    heading = np.asarray(track.heading_rad, dtype=float)
    normal = np.asarray(track.normal_left, dtype=float)
    lateral = n[:, :, None] + across
    x = (
        np.asarray(track.x_m, dtype=float)[:, None, None]
        + np.cos(heading)[:, None, None] * along
        + normal[:, 0, None, None] * lateral
    )
    y = (
        np.asarray(track.y_m, dtype=float)[:, None, None]
        + np.sin(heading)[:, None, None] * along
        + normal[:, 1, None, None] * lateral
    )
    return x, y


def _fit_range(
    track: Any, vehicle: Any, n_lo_m: Any, n_hi_m: Any, n_points: int
) -> tuple[np.ndarray, np.ndarray]:
    if (n_lo_m is None) != (n_hi_m is None):
        raise InputError("fit_wheel_friction: give both n_lo_m and n_hi_m, or neither")
    if n_lo_m is None:
        n_lo_m, n_hi_m = track.lateral_bounds(vehicle.width_m / 2 + vehicle.safety_margin_m)
    n_lo = np.broadcast_to(np.asarray(n_lo_m, dtype=float), (n_points,)).copy()
    n_hi = np.broadcast_to(np.asarray(n_hi_m, dtype=float), (n_points,)).copy()
    if not (np.all(np.isfinite(n_lo)) and np.all(np.isfinite(n_hi))):
        raise InputError("fit_wheel_friction: n_lo_m and n_hi_m must be finite")
    empty = np.flatnonzero(n_hi < n_lo)
    if empty.size:
        k = int(empty[0])
        raise InputError(
            f"fit_wheel_friction: the CoG range is empty at {empty.size} grid points (first "
            f"k={k}: n_lo={n_lo[k]:.3f} m > n_hi={n_hi[k]:.3f} m); the track is narrower than "
            "the vehicle plus its safety margin there, or the bounds are swapped"
        )
    return n_lo, n_hi


def _erode(samples: np.ndarray, step_m: np.ndarray, erode_m: float) -> np.ndarray:
    """Minimum of (N, 4, M) samples over +-erode_m along axis 2 (steps (N,) in m)."""
    from scipy.ndimage import minimum_filter1d

    half = np.ceil(erode_m / np.maximum(step_m, 1e-12) - 1e-9).astype(int)
    out = samples.copy()
    for h in np.unique(half):
        if h <= 0:
            continue
        rows = half == h
        out[rows] = minimum_filter1d(samples[rows], size=2 * int(h) + 1, axis=2, mode="nearest")
    return out


def fit_wheel_friction(
    track: Any,
    vehicle: Any,
    friction_map: FrictionMap,
    basis: FrictionBasis = FrictionBasis(),
    *,
    n_lo_m: Any = None,
    n_hi_m: Any = None,
) -> WheelFriction:
    """Fit the per-wheel friction ``mu_ij,k(n)`` of the NLP (paper Section 4.3).

    At each of the N grid points of ``track`` the map is sampled at all four wheels for
    M CoG offsets evenly spaced over [n_lo_k, n_hi_k] (M is the same for all k, set by
    the widest range so that the step is <= ``basis.dn_m``), in one (N, M, 4) query.
    Each wheel and grid point is then fitted by least squares in one batched solve of
    the normal equations, with a tiny ridge so that ranges of (nearly) zero width stay
    well posed (they get a constant fit).  To fit many maps on one track, build a
    :class:`WheelFrictionFitter` once and call its ``fit``.

    Args:
        track: a :class:`seqlap.track.Track` (uses ``x_m, y_m, heading_rad`` (N,),
            ``normal_left`` (N, 2) and ``lateral_bounds``).
        vehicle: a :class:`seqlap.vehicle.Vehicle` (``lf_m, lr_m, track_width_front_m,
            track_width_rear_m``, and ``width_m, safety_margin_m`` for the default range).
        friction_map: the map (patched or not).
        basis: linear or Gaussian representation.
        n_lo_m, n_hi_m: (N,) CoG offset range to fit (m); default
            ``track.lateral_bounds(vehicle.width_m / 2 + vehicle.safety_margin_m)``, the
            range the NLP allows.

    Raises:
        InputError: for an empty range (n_hi < n_lo), or wheel positions off the map.
    """
    fitter = WheelFrictionFitter(track, vehicle, basis, n_lo_m=n_lo_m, n_hi_m=n_hi_m)
    return fitter.fit(friction_map)


def _check_fitted_mu(
    friction_map: FrictionMap, raw: np.ndarray, xy: tuple[np.ndarray, np.ndarray]
) -> None:
    """Raise InputError when a wheel sample ``raw`` (N, 4, M) at positions ``xy`` is
    above MU_MAX (a map built from points, or scale patches that multiply mu past it)."""
    if not raw.size or float(raw.max()) <= MU_MAX:
        return
    k, w, j = np.unravel_index(int(np.argmax(raw)), raw.shape)
    patches = f" with {len(friction_map.patches)} patch(es)" if friction_map.patches else ""
    raise InputError(
        f"friction map {friction_map.source}{patches}: mu = {float(raw[k, w, j]):.3g} at "
        f"x={float(xy[0][k, w, j]):.2f} m, y={float(xy[1][k, w, j]):.2f} m (wheel "
        f"{WHEELS[w]} at grid point {k}) is above {MU_MAX:g}; {_MU_HINT}, or a scale "
        "factor that multiplies mu past it"
    )


class _FitMemo(NamedTuple):
    """A fitter's last map, its raw samples (N, 4, M) and (N, 4, 1) at the reference
    line, and its fit: coefficients (N, 4, q) in centred form, and per grid point and
    wheel (N, 4) the sum of the squared residuals and the largest absolute one."""

    friction_map: FrictionMap
    raw: np.ndarray
    raw_ref: np.ndarray
    coeffs: np.ndarray
    sq_error: np.ndarray
    max_error: np.ndarray


def _extends(new: FrictionMap, old: FrictionMap) -> bool:
    """True when ``new`` is ``old`` with (zero or more) patches applied on top."""
    if not (isinstance(new, FrictionMap) and isinstance(old, FrictionMap)):
        return False
    k = len(old.patches)
    return (
        new._base is old._base
        and new.outside_mu == old.outside_mu
        and new.patches[:k] == old.patches
    )


class WheelFrictionFitter:
    """The map-independent part of :func:`fit_wheel_friction`, prepared once.

    Holds the sample offsets, the wheel positions where the map is queried, the
    basis functions and the normal equations of one track, vehicle, basis and CoG
    range; :meth:`fit` then only queries a map and solves.  A replan refits every
    friction update this way (on Berlin, ds = 3 m: about a fifth of the time of the
    whole fit).  Arguments as for :func:`fit_wheel_friction`.

    It also keeps the last map it fitted, with its samples and fit: a map that is
    that map with more patches on top (a replan's update, ``map.patched(...)``) is
    then sampled by applying only the new patches to the kept samples, and refitted
    only at the grid points whose samples changed.  The result is the same as a
    full fit, to the bit (a patched map's mu is its base map's with the patches
    applied in order).  Fits may run in several threads: each reads the kept fit
    once and replaces it whole.
    """

    def __init__(
        self,
        track: Any,
        vehicle: Any,
        basis: FrictionBasis = FrictionBasis(),
        *,
        n_lo_m: Any = None,
        n_hi_m: Any = None,
    ):
        n_points = int(np.asarray(track.x_m).shape[0])
        n_lo, n_hi = _fit_range(track, vehicle, n_lo_m, n_hi_m, n_points)
        width = n_hi - n_lo
        n_samples = max(math.ceil(float(width.max()) / basis.dn_m - 1e-9) + 1, basis.n_coeffs + 1)
        n = n_lo[:, None] + width[:, None] * np.linspace(0.0, 1.0, n_samples)
        self.basis = basis
        self.n_lo_m, self.n_hi_m = n_lo, n_hi
        # wheel-major (N, 4, M) and (N, 4, 1): the fit's products and reductions then
        # run over the last, contiguous axis
        self._sample_xy = tuple(
            np.ascontiguousarray(a.transpose(0, 2, 1)) for a in _wheel_positions(track, vehicle, n)
        )
        self._ref_xy = tuple(
            a.transpose(0, 2, 1) for a in _wheel_positions(track, vehicle, np.zeros((n_points, 1)))
        )
        self._sample_step_m = width / (n_samples - 1)

        mid = 0.5 * (n_lo + n_hi)
        if basis.kind == "linear":
            centres = np.zeros((n_points, 2))
            sigma = np.ones(n_points)
            # Solve in centred form c0' + c1' (n - mid): a zero-width range gives c1' = 0.
            design = np.stack([np.ones_like(n), n - mid[:, None]], axis=-1)
        else:
            q = basis.n_gauss
            spacing = width / max(q - 1, 1)
            sigma = (
                np.full(n_points, float(basis.sigma_m))
                if basis.sigma_m is not None
                else np.maximum(basis.sigma_scale * spacing, basis.dn_m)
            )
            offsets = np.linspace(-0.5, 0.5, q) if q > 1 else np.zeros(1)
            centres = mid[:, None] + width[:, None] * offsets
            design = _features(basis, n, centres, sigma)
        gram = np.matmul(design.transpose(0, 2, 1), design)  # (N, q, q)
        n_coeffs = basis.n_coeffs
        ridge = _RIDGE * np.trace(gram, axis1=1, axis2=2) / n_coeffs
        gram += ridge[:, None, None] * np.eye(n_coeffs)
        self._mid, self._centres, self._sigma = mid, centres, sigma
        # the normal equations gram c = design' samples per grid point and wheel
        self._design, self._gram = design, gram  # (N, M, q), (N, q, q)
        self._last: _FitMemo | None = None
        # (N, 2) corners of the box around each grid point's sample positions
        lo, hi = [], []
        for a, r in zip(self._sample_xy, self._ref_xy, strict=True):  # x, then y
            lo.append(np.minimum(a.min(axis=(1, 2)), r.min(axis=(1, 2))))
            hi.append(np.maximum(a.max(axis=(1, 2)), r.max(axis=(1, 2))))
        self._box_lo, self._box_hi = np.column_stack(lo), np.column_stack(hi)

    def fit(self, friction_map: FrictionMap) -> WheelFriction:
        """Fit ``friction_map`` (patched or not) at every grid point and wheel.

        Raises:
            InputError: wheel positions off the map (see :meth:`FrictionMap.mu`).
        """
        basis = self.basis
        last = self._last  # one read: a concurrent fit may replace it
        rows: slice | np.ndarray
        if last is not None and _extends(friction_map, last.friction_map):
            raw, raw_ref = last.raw.copy(), last.raw_ref.copy()
            hit = np.zeros(raw.shape[0], dtype=bool)
            for patch in friction_map.patches[len(last.friction_map.patches) :]:
                box = patch.extent()
                k = slice(None) if box is None else np.flatnonzero(self._reaches(box))
                raw[k] = patch.apply(self._sample_xy[0][k], self._sample_xy[1][k], raw[k])
                raw_ref[k] = patch.apply(self._ref_xy[0][k], self._ref_xy[1][k], raw_ref[k])
                hit[k] = True
            hit = np.flatnonzero(hit)
            rows = hit[np.any(raw[hit] != last.raw[hit], axis=(1, 2))]
            if rows.size == raw.shape[0]:
                rows = slice(None)  # a view, not a copy, of the operators below
            coeffs = last.coeffs.copy()
            sq_error, max_error = last.sq_error.copy(), last.max_error.copy()
        else:
            raw = friction_map.mu(*self._sample_xy)  # (N, 4, M)
            raw_ref = friction_map.mu(*self._ref_xy)  # (N, 4, 1)
            rows = slice(None)
            coeffs = np.empty((raw.shape[0], 4, basis.n_coeffs))
            sq_error, max_error = np.empty((2, raw.shape[0], 4))
        _check_fitted_mu(friction_map, raw, self._sample_xy)
        _check_fitted_mu(friction_map, raw_ref, self._ref_xy)
        if isinstance(rows, slice) or rows.size:
            samples = raw[rows]
            if basis.erode_m > 0.0:
                samples = _erode(samples, self._sample_step_m[rows], basis.erode_m)
            # the right-hand side from the same operands, in the same layout, as a fit
            # in the (N, M, 4) layout (the bit-identical results that tests and
            # benchmarks compare; the Gaussian normal equations amplify rounding)
            design_t = self._design[rows].transpose(0, 2, 1)  # (n, q, M)
            rhs = np.matmul(design_t, np.ascontiguousarray(samples.transpose(0, 2, 1)))
            c = np.linalg.solve(self._gram[rows], rhs).transpose(0, 2, 1)  # (n, 4, q)
            residual = c @ design_t - samples  # (n, 4, M)
            coeffs[rows] = c
            sq_error[rows] = np.einsum("kwm,kwm->kw", residual, residual)
            max_error[rows] = np.abs(residual).max(axis=2)
        self._last = _FitMemo(friction_map, raw, raw_ref, coeffs, sq_error, max_error)
        if basis.kind == "linear":
            coeffs = coeffs.copy()
            coeffs[:, :, 0] -= coeffs[:, :, 1] * self._mid[:, None]
        n_samples = raw.shape[0] * raw.shape[2]

        return WheelFriction(
            basis=basis,
            n_lo_m=_readonly(self.n_lo_m),
            n_hi_m=_readonly(self.n_hi_m),
            coeffs=_readonly(coeffs),
            centres_m=_readonly(self._centres),
            sigma_m=_readonly(self._sigma),
            mu_ref=_readonly(raw_ref[:, :, 0]),
            rms_error=_readonly(np.sqrt(np.sum(sq_error, axis=0) / n_samples)),
            max_error=_readonly(np.max(max_error, axis=0)),
        )

    def _reaches(self, box: tuple[float, float, float, float]) -> np.ndarray:
        """(N,) grid points with a sample position inside ``box`` (x0, x1, y0, y1), m."""
        x0, x1, y0, y1 = box
        lo, hi = self._box_lo, self._box_hi
        return (hi[:, 0] >= x0) & (lo[:, 0] <= x1) & (hi[:, 1] >= y0) & (lo[:, 1] <= y1)
