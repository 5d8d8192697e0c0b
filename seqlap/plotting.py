"""Figures, drawn with matplotlib's object API (no pyplot, no display needed)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.path import Path as PolygonPath

if TYPE_CHECKING:
    from seqlap.track import Track

__all__ = ["plot_track"]

_FRICTION_PIXELS = 600  # friction image resolution along its longer side
_MU_BLOCK = 256  # smallest block of pixels given up on when a map refuses points


def plot_track(track: Track, path: str | Path, friction: Any = None) -> Figure:
    """Draw the track to an image file and return the figure.

    Draws the reference line, the left and right boundaries and the start (s = 0)
    with equal axis scales in metres.  With ``friction`` (an object whose
    ``mu(x_m, y_m)`` maps coordinate arrays to friction coefficients of the same
    shape, NaN outside its map, e.g. :class:`seqlap.friction.FrictionMap`), the
    friction map is drawn underneath as a coloured image with a colour bar; only
    the area within the track is coloured.

    Args:
        track: the prepared track.
        path: output file; the format follows the suffix (``.png``, ``.pdf``, ...).
        friction: optional friction map.
    """
    fig = Figure(figsize=(10.0, 8.0), layout="constrained")
    ax = fig.add_subplot()
    left, right = track.boundaries()
    if friction is not None:
        _draw_friction(fig, ax, track, friction)
    for edge, label in ((left, "track boundaries"), (right, None)):
        closed = np.vstack((edge, edge[:1]))
        ax.plot(closed[:, 0], closed[:, 1], color="black", lw=1.0, label=label)
    ax.plot(
        np.append(track.x_m, track.x_m[0]),
        np.append(track.y_m, track.y_m[0]),
        color="tab:red",
        lw=1.0,
        ls="--",
        label="reference line",
    )
    ax.plot(
        [left[0, 0], right[0, 0]], [left[0, 1], right[0, 1]], color="magenta", lw=2.5,
        label="start (s = 0), driving direction",
    )  # fmt: skip
    ax.annotate(
        "",
        xy=(track.x_m[0] + 25.0 * np.cos(track.heading_rad[0]),
            track.y_m[0] + 25.0 * np.sin(track.heading_rad[0])),
        xytext=(track.x_m[0], track.y_m[0]),
        arrowprops={"arrowstyle": "->", "color": "magenta", "lw": 2.0},
    )  # fmt: skip
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(
        f"{track.name}: {track.length_m:.0f} m, {track.n_points} points every "
        f"{track.ds_m:.2f} m, max |kappa| {np.max(np.abs(track.kappa_radpm)):.3f} rad/m"
    )
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.legend(loc="best", fontsize="small")
    fig.savefig(path, dpi=150)
    return fig


def _draw_friction(fig: Figure, ax: Any, track: Track, friction: Any) -> None:
    """Friction coefficients inside the track as an image under the lines, with a colour bar."""
    left, right = track.boundaries()
    edges = np.vstack((left, right))
    lo = edges.min(axis=0) - 5.0
    hi = edges.max(axis=0) + 5.0
    pixel_m = float(np.max(hi - lo)) / _FRICTION_PIXELS
    xs = np.arange(lo[0], hi[0], pixel_m) + 0.5 * pixel_m
    ys = np.arange(lo[1], hi[1], pixel_m) + 0.5 * pixel_m
    gx, gy = np.meshgrid(xs, ys)
    inside = _inside_track(track, gx, gy)
    mu = np.full(gx.shape, np.nan)
    mu[inside] = _mu_or_nan(friction, gx[inside], gy[inside])
    image = ax.imshow(
        np.ma.masked_invalid(mu),
        extent=(xs[0] - 0.5 * pixel_m, xs[-1] + 0.5 * pixel_m,
                ys[0] - 0.5 * pixel_m, ys[-1] + 0.5 * pixel_m),
        origin="lower",
        cmap="viridis",
        interpolation="nearest",
        zorder=0,
    )  # fmt: skip
    fig.colorbar(image, ax=ax, shrink=0.8, label="friction coefficient mu (-)")


def _mu_or_nan(friction: Any, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
    """``friction.mu`` at the (P,) points, NaN where the map has no value.

    A map may raise for points outside it instead of returning NaN; then the points
    are split in halves until the failing blocks (of at most _MU_BLOCK points) are
    found, and those are left NaN.
    """
    try:
        return np.asarray(friction.mu(x_m, y_m), dtype=float)
    except ValueError:  # InputError is a ValueError
        if x_m.size <= _MU_BLOCK:
            return np.full(x_m.shape, np.nan)
    half = x_m.size // 2
    return np.concatenate(
        (_mu_or_nan(friction, x_m[:half], y_m[:half]), _mu_or_nan(friction, x_m[half:], y_m[half:]))
    )


def _inside_track(track: Track, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """Mask of the points (any shape) between the two boundaries."""
    left, right = track.boundaries()
    points = np.column_stack((gx.ravel(), gy.ravel()))
    in_left = PolygonPath(left).contains_points(points)
    in_right = PolygonPath(right).contains_points(points)
    return (in_left != in_right).reshape(gx.shape)
