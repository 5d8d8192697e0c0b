"""Figures, drawn with matplotlib's object API (no pyplot, no display needed)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.path import Path as PolygonPath

if TYPE_CHECKING:
    from seqlap.track import Track

__all__ = ["plot_replan", "plot_solution", "plot_track"]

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


def _draw_friction(
    fig: Figure,
    ax: Any,
    track: Track,
    friction: Any,
    *,
    box: tuple[np.ndarray, np.ndarray] | None = None,
    cmap: str = "viridis",
    colorbar: dict[str, Any] | None = None,
    norm: tuple[float, float] | None = None,
) -> Any:
    """Friction coefficients inside the track as an image under the lines, with a colour bar.

    ``box`` = (lower-left, upper-right) corners [m] limits the image to an area (the
    whole track by default); ``colorbar`` holds extra ``fig.colorbar`` arguments, and
    ``norm`` the (vmin, vmax) of the colours.  Returns the image.
    """
    if box is None:
        left, right = track.boundaries()
        edges = np.vstack((left, right))
        lo = edges.min(axis=0) - 5.0
        hi = edges.max(axis=0) + 5.0
    else:
        lo, hi = np.asarray(box[0], dtype=float), np.asarray(box[1], dtype=float)
    pixel_m = float(np.max(hi - lo)) / _FRICTION_PIXELS
    xs = np.arange(lo[0], hi[0], pixel_m) + 0.5 * pixel_m
    ys = np.arange(lo[1], hi[1], pixel_m) + 0.5 * pixel_m
    gx, gy = np.meshgrid(xs, ys)
    inside = _inside_track(track, gx, gy)
    mu = np.full(gx.shape, np.nan)
    mu[inside] = _mu_or_nan(friction, gx[inside], gy[inside])
    vmin, vmax = norm if norm is not None else (None, None)
    image = ax.imshow(
        np.ma.masked_invalid(mu),
        extent=(xs[0] - 0.5 * pixel_m, xs[-1] + 0.5 * pixel_m,
                ys[0] - 0.5 * pixel_m, ys[-1] + 0.5 * pixel_m),
        origin="lower",
        cmap=cmap,
        vmin=vmin,
        vmax=vmax,
        interpolation="nearest",
        zorder=0,
    )  # fmt: skip
    options = {"shrink": 0.8, "label": "friction coefficient mu (-)"}
    options.update(colorbar or {})
    fig.colorbar(image, ax=ax, **options)
    return image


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


# ---------------------------------------------------------------------- solutions
_WHEEL_LABELS = ("front left", "front right", "rear left", "rear right")
_WHEEL_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red")


def _closed(a: Any) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    return np.append(a, a[:1], axis=0)


def _speed_line(ax: Any, solution: Any, norm: Any, cmap: str, lw: float = 3.0) -> Any:
    """The race line as segments coloured by speed; returns the LineCollection."""
    from matplotlib.collections import LineCollection

    x, y, v = _closed(solution.x_m), _closed(solution.y_m), _closed(solution.v_mps)
    points = np.column_stack((x, y))
    segments = np.stack((points[:-1], points[1:]), axis=1)
    ax.plot(x, y, color="black", lw=lw + 1.6, zorder=3, solid_capstyle="round")
    lines = LineCollection(segments, cmap=cmap, norm=norm, linewidths=lw, zorder=3)
    lines.set_array(0.5 * (v[:-1] + v[1:]))
    ax.add_collection(lines)
    return lines


def _draw_edges(ax: Any, track: Track, label: str | None = "track boundaries") -> None:
    left, right = track.boundaries()
    for edge, lab in ((left, label), (right, None)):
        closed = np.vstack((edge, edge[:1]))
        ax.plot(closed[:, 0], closed[:, 1], color="black", lw=0.9, label=lab, zorder=2)


def _draw_start(ax: Any, track: Track, arrow_m: float = 25.0) -> None:
    left, right = track.boundaries()
    ax.plot([left[0, 0], right[0, 0]], [left[0, 1], right[0, 1]], color="magenta", lw=2.5,
            label="start (s = 0), driving direction", zorder=4)  # fmt: skip
    ax.annotate(
        "",
        xy=(track.x_m[0] + arrow_m * np.cos(track.heading_rad[0]),
            track.y_m[0] + arrow_m * np.sin(track.heading_rad[0])),
        xytext=(track.x_m[0], track.y_m[0]),
        arrowprops={"arrowstyle": "->", "color": "magenta", "lw": 2.0},
        zorder=4,
    )  # fmt: skip


def _check_grid(solution: Any, track: Track, what: str = "solution") -> None:
    from seqlap.errors import InputError

    if int(np.size(solution.s_m)) != int(track.n_points):
        raise InputError(
            f"the {what} has {np.size(solution.s_m)} grid points, track {track.name!r} "
            f"{track.n_points}: pass the track the solution was planned on"
        )


def plot_solution(solution: Any, track: Track, path: str | Path, friction: Any = None) -> Figure:
    """Draw a planned lap to an image file and return the figure.

    Panels: the race line on the track coloured by speed (colour bar in m/s) with
    the boundaries, the start and, with ``friction``, the friction map underneath
    (grey shades, its own colour bar); the g-g diagram (a_y over a_x in m/s^2,
    coloured by speed); each wheel's force over its Kamm circle
    (F_x, F_y / (mu F_z), unit circle = the limit); speed over s; a_x and a_y over
    s; and the share of the Kamm circle used per wheel over s.  s is the reference
    line's arc length [m].

    Args:
        solution: a :class:`seqlap.solution.Solution` ((N,) arrays, (N, 4) per wheel).
        track: the :class:`seqlap.track.Track` it was planned on (N grid points).
        path: output file; the format follows the suffix (``.png``, ``.pdf``, ...).
        friction: optional friction map with ``mu(x_m, y_m)`` (e.g.
            :class:`seqlap.friction.FrictionMap`).

    Raises:
        InputError: the solution and the track have different grids.
    """
    from matplotlib.colors import Normalize

    _check_grid(solution, track)
    fig = Figure(figsize=(15.0, 19.0), layout="constrained")
    grid = fig.add_gridspec(5, 3, height_ratios=(2.4, 1.9, 0.9, 0.9, 0.9))
    ax_map = fig.add_subplot(grid[0, :])
    ax_gg = fig.add_subplot(grid[1, 0])
    ax_wheel = fig.add_subplot(grid[1, 1])
    ax_text = fig.add_subplot(grid[1, 2])
    ax_v = fig.add_subplot(grid[2, :])
    ax_a = fig.add_subplot(grid[3, :], sharex=ax_v)
    ax_k = fig.add_subplot(grid[4, :], sharex=ax_v)

    v = np.asarray(solution.v_mps)
    norm = Normalize(vmin=float(np.min(v)), vmax=float(np.max(v)))
    cmap = "plasma"
    if friction is not None:
        _draw_friction(
            fig, ax_map, track, friction, cmap="Blues_r",
            colorbar={"location": "bottom", "shrink": 0.5, "pad": 0.02, "aspect": 40},
        )  # fmt: skip
    _draw_edges(ax_map, track)
    lines = _speed_line(ax_map, solution, norm, cmap)
    fig.colorbar(lines, ax=ax_map, shrink=0.8, pad=0.01, label="speed v (m/s)")
    _draw_start(ax_map, track)
    ax_map.set_aspect("equal")
    ax_map.autoscale_view()
    ax_map.set_xlabel("x (m)")
    ax_map.set_ylabel("y (m)")
    ax_map.grid(True, lw=0.3, alpha=0.5)
    ax_map.legend(loc="best", fontsize="small")
    ax_map.set_title(
        f"{solution.track_name}, {solution.vehicle}, {solution.model}: lap time "
        f"{solution.lap_time_s:.3f} s ({solution.solver}, {solution.status}, "
        f"ds = {solution.ds_m:.2f} m); race line coloured by speed"
    )
    _summary_text(ax_text, solution)

    ax_gg.scatter(solution.ay_mps2, solution.ax_mps2, c=v, cmap=cmap, norm=norm, s=8)
    lim = 1.1 * float(np.max(np.abs(np.concatenate([solution.ax_mps2, solution.ay_mps2]))))
    ax_gg.set_xlim(-lim, lim)
    ax_gg.set_ylim(-lim, lim)
    ax_gg.set_aspect("equal", adjustable="box")
    ax_gg.axhline(0.0, color="grey", lw=0.5)
    ax_gg.axvline(0.0, color="grey", lw=0.5)
    ax_gg.set_xlabel("lateral a_y (m/s^2, left > 0)")
    ax_gg.set_ylabel("longitudinal a_x (m/s^2)")
    ax_gg.set_title("g-g diagram (colour: speed)", fontsize="medium")
    ax_gg.grid(True, lw=0.3, alpha=0.5)

    capacity = np.asarray(solution.mu_wheel) * np.asarray(solution.fz_n)
    with np.errstate(divide="ignore", invalid="ignore"):
        ux = np.where(capacity > 0, solution.fx_n / capacity, np.nan)
        uy = np.where(capacity > 0, solution.fy_n / capacity, np.nan)
    phi = np.linspace(0.0, 2.0 * np.pi, 200)
    ax_wheel.plot(np.cos(phi), np.sin(phi), color="black", lw=1.0, label="Kamm circle")
    for i, (label, colour) in enumerate(zip(_WHEEL_LABELS, _WHEEL_COLOURS, strict=True)):
        ax_wheel.scatter(uy[:, i], ux[:, i], s=6, color=colour, label=label, alpha=0.7)
    ax_wheel.set_xlim(-1.15, 1.15)
    ax_wheel.set_ylim(-1.15, 1.15)
    ax_wheel.set_aspect("equal", adjustable="box")
    ax_wheel.set_xlabel("F_y / (mu F_z) (-)")
    ax_wheel.set_ylabel("F_x / (mu F_z) (-)")
    ax_wheel.set_title("tyre forces on the Kamm circle", fontsize="medium")
    ax_wheel.grid(True, lw=0.3, alpha=0.5)
    ax_wheel.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize="small")

    s = _closed(solution.s_m)
    s[-1] = solution.s_m[0] + solution.track_length_m
    ax_v.plot(s, _closed(v), color="tab:purple", lw=1.2)
    ax_v.set_ylabel("speed v (m/s)")
    ax_v.set_title("speed, accelerations and Kamm-circle usage over the lap", fontsize="medium")
    ax_a.plot(s, _closed(solution.ax_mps2), lw=1.0, label="a_x, longitudinal")
    ax_a.plot(s, _closed(solution.ay_mps2), lw=1.0, label="a_y, lateral (left > 0)")
    ax_a.axhline(0.0, color="grey", lw=0.5)
    ax_a.set_ylabel("acceleration (m/s^2)")
    ax_a.legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize="small")
    for i, (label, colour) in enumerate(zip(_WHEEL_LABELS, _WHEEL_COLOURS, strict=True)):
        ax_k.plot(s, _closed(solution.kamm_usage[:, i]), lw=0.9, color=colour, label=label)
    ax_k.axhline(1.0, color="black", lw=0.8, ls="--", label="limit")
    ax_k.set_ylabel("Kamm-circle usage (-)")
    ax_k.set_xlabel("s, arc length of the reference line (m)")
    ax_k.legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize="small")
    top = np.nanmax(solution.kamm_usage) if np.any(np.isfinite(solution.kamm_usage)) else 1.0
    ax_k.set_ylim(0.0, max(1.1, 1.05 * float(top)))
    for ax in (ax_v, ax_a, ax_k):
        ax.grid(True, lw=0.3, alpha=0.5)
        ax.set_xlim(s[0], s[-1])
    for ax in (ax_v, ax_a):
        ax.tick_params(labelbottom=False)
    fig.savefig(path, dpi=110)
    return fig


def _summary_text(ax: Any, solution: Any) -> None:
    """Key numbers of a solution as text in an axes without frame."""
    usage = np.asarray(solution.kamm_usage)
    usage = usage[np.isfinite(usage)]
    rows = [
        ("lap time", f"{solution.lap_time_s:.3f} s"),
        ("lap length (reference)", f"{solution.track_length_m:.1f} m"),
        ("grid", f"{solution.n_intervals} points, ds = {solution.ds_m:.2f} m"),
        ("speed min / max", f"{np.min(solution.v_mps):.1f} / {np.max(solution.v_mps):.1f} m/s"),
        ("max |a_x| brake / drive", f"{-np.min(solution.ax_mps2):.1f} / "
         f"{np.max(solution.ax_mps2):.1f} m/s^2"),
        ("max |a_y|", f"{np.max(np.abs(solution.ay_mps2)):.1f} m/s^2"),
        ("offset n min / max", f"{np.min(solution.n_m):.2f} / {np.max(solution.n_m):.2f} m"),
        ("max Kamm usage", f"{np.max(usage):.3f}" if usage.size else "n/a"),
        ("solver", f"{solution.solver}" + (f" ({solution.qp})" if solution.qp else "")),
        ("status, iterations", f"{solution.status}, {solution.iterations}"),
        ("solve time", f"{solution.solve_time_s:.2f} s"),
        ("max violation", f"{solution.max_violation:.1e}"),
    ]  # fmt: skip
    ax.axis("off")
    ax.set_title("summary", fontsize="medium")
    for i, (key, value) in enumerate(rows):
        y = 0.95 - i * 0.075
        ax.text(0.35, y, key, ha="right", va="top", fontsize="small", transform=ax.transAxes)
        ax.text(0.40, y, value, ha="left", va="top", fontsize="small", transform=ax.transAxes)


def _change_window(before: Any, after: Any, track: Track) -> tuple[int, np.ndarray, float]:
    """Index of the largest change, the (N,) mask of the changed stretch, and its score."""
    dn = np.abs(np.asarray(after.n_m) - np.asarray(before.n_m))
    dv = np.abs(np.asarray(after.v_mps) - np.asarray(before.v_mps))
    width = float(np.mean(track.width_left_m + track.width_right_m))
    score = dn / width + dv / float(np.mean(before.v_mps))
    k = int(np.argmax(score))
    n = score.size
    mask = np.zeros(n, dtype=bool)
    if score[k] <= 0.0:
        return k, mask, 0.0
    # the contiguous stretch around k where the change stays above a quarter of its peak
    lo = hi = k
    while score[(lo - 1) % n] > score[k] / 4.0 and (k - lo) < n // 2:
        lo -= 1
    while score[(hi + 1) % n] > score[k] / 4.0 and (hi - k) < n // 2:
        hi += 1
    mask[np.arange(lo, hi + 1) % n] = True
    return k, mask, float(score[k])


def plot_replan(
    before: Any,
    after: Any,
    track: Track,
    path: str | Path,
    friction_before: Any = None,
    friction_after: Any = None,
) -> Figure:
    """Draw a lap before and after replanning on one figure and return it.

    Top: the whole track with both race lines and a box around the stretch where
    the plan changed most (largest |delta n| / mean track width + |delta v| / mean
    speed); one zoom on that box per friction map given (the map underneath, both
    lines; one zoom without a map when none is given).  Below: speed and lateral
    offset n over the reference arc length s for both, the zoomed stretch shaded.

    Args:
        before, after: :class:`seqlap.solution.Solution` on the same track grid.
        track: the track both were planned on (N grid points).
        path: output file; the format follows the suffix.
        friction_before, friction_after: optional friction maps (``mu(x_m, y_m)``).

    Raises:
        InputError: a solution's grid does not match the track.
    """
    _check_grid(before, track, "solution before")
    _check_grid(after, track, "solution after")
    k, mask, _peak = _change_window(before, after, track)
    zooms = [(m, label) for m, label in ((friction_before, "before"), (friction_after, "after"))
             if m is not None] or [(None, "")]  # fmt: skip
    fig = Figure(figsize=(6.0 + 5.5 * len(zooms), 12.0), layout="constrained")
    grid = fig.add_gridspec(3, 1 + len(zooms), height_ratios=(2.2, 1.0, 1.0))
    ax_all = fig.add_subplot(grid[0, 0])
    ax_zoom = [fig.add_subplot(grid[0, 1 + i]) for i in range(len(zooms))]
    ax_v = fig.add_subplot(grid[1, :])
    ax_n = fig.add_subplot(grid[2, :], sharex=ax_v)
    styles = (
        (before, "before", {"color": "black", "lw": 1.6, "ls": "--"}),
        (after, "after", {"color": "tab:red", "lw": 1.6}),
    )

    # the zoom box: the changed stretch of both lines and its track edges, square
    left, right = track.boundaries()
    sel = mask if mask.any() else np.isin(np.arange(mask.size), [k])
    pts = np.vstack([left[sel], right[sel],
                     np.column_stack((before.x_m, before.y_m))[sel],
                     np.column_stack((after.x_m, after.y_m))[sel]])  # fmt: skip
    centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    half = max(0.5 * float(np.max(pts.max(axis=0) - pts.min(axis=0))) + 15.0, 30.0)
    lo, hi = centre - half, centre + half

    def lines(ax: Any, lw_scale: float = 1.0) -> None:
        _draw_edges(ax, track)
        for sol, label, style in styles:
            ax.plot(*_smooth_line(sol), label=f"race line {label} "
                    f"({sol.lap_time_s:.3f} s)", **{**style, "lw": style["lw"] * lw_scale},
                    zorder=3)  # fmt: skip

    lines(ax_all, 0.8)
    _draw_start(ax_all, track)
    ax_all.add_patch(_box_patch(lo, hi))
    ax_all.set_aspect("equal")
    ax_all.set_title("whole track (box: zoom)", fontsize="medium")
    ax_all.legend(loc="best", fontsize="x-small")
    mus = [m for m, _ in zooms if m is not None]
    norm = _common_mu_range(mus, track, lo, hi) if mus else None
    for ax, (fmap, label) in zip(ax_zoom, zooms, strict=True):
        if fmap is not None:
            _draw_friction(fig, ax, track, fmap, box=(lo, hi), norm=norm, cmap="Blues_r",
                           colorbar={"location": "bottom", "shrink": 0.8, "pad": 0.01})  # fmt: skip
        lines(ax, 1.5)
        ax.plot(before.x_m[k], before.y_m[k], "o", color="black", ms=5, zorder=4,
                label=f"largest change, s = {before.s_m[k]:.0f} m")  # fmt: skip
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        title = "zoom on the largest change" + (f", friction {label}" if label else "")
        ax.set_title(title, fontsize="medium")
        ax.legend(loc="best", fontsize="x-small")
    for ax in (ax_all, *ax_zoom):
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.grid(True, lw=0.3, alpha=0.5)

    s = _closed(before.s_m)
    s[-1] = before.s_m[0] + before.track_length_m
    for sol, label, style in styles:
        ax_v.plot(s, _closed(sol.v_mps), label=label, **{**style, "lw": 1.1})
        ax_n.plot(s, _closed(sol.n_m), label=label, **{**style, "lw": 1.1})
    n_lo, n_hi = track.lateral_bounds(0.0)
    ax_n.fill_between(s, _closed(n_lo), _closed(n_hi), color="grey", alpha=0.15, lw=0,
                      label="track width")  # fmt: skip
    for ax in (ax_v, ax_n):
        if mask.any():
            _shade(ax, before.s_m, mask, before.ds_m)
        ax.grid(True, lw=0.3, alpha=0.5)
        ax.set_xlim(s[0], s[-1])
        ax.legend(loc="lower right", fontsize="small", ncols=3)
    ax_v.set_ylabel("speed v (m/s)")
    ax_v.tick_params(labelbottom=False)
    dt = after.lap_time_s - before.lap_time_s
    ax_v.set_title(
        f"lap time {before.lap_time_s:.3f} s -> {after.lap_time_s:.3f} s ({dt:+.3f} s); "
        f"largest change at s = {before.s_m[k]:.0f} m: |dn| = "
        f"{abs(after.n_m[k] - before.n_m[k]):.2f} m, |dv| = "
        f"{abs(after.v_mps[k] - before.v_mps[k]):.2f} m/s (shaded: zoomed stretch)",
        fontsize="medium",
    )
    ax_n.set_ylabel("lateral offset n (m, left > 0)")
    ax_n.set_xlabel("s, arc length of the reference line (m)")
    fig.savefig(path, dpi=110)
    return fig


def _smooth_line(solution: Any, per_interval: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Closed race line x, y [m] sampled from its periodic spline, per_interval points each."""
    from seqlap.output import race_line

    line = race_line(solution)
    u = np.linspace(0.0, line.period_m, per_interval * np.size(solution.s_m) + 1)
    xy = line.spline(u)[:, :2]
    return xy[:, 0], xy[:, 1]


def _box_patch(lo: np.ndarray, hi: np.ndarray) -> Any:
    from matplotlib.patches import Rectangle

    return Rectangle(tuple(lo), *(hi - lo), fill=False, ec="black", lw=1.5, zorder=5)


def _shade(ax: Any, s_m: np.ndarray, mask: np.ndarray, ds_m: float) -> None:
    """Shade the stretches of s where ``mask`` is set (wrapping around the lap)."""
    idx = np.flatnonzero(mask)
    breaks = np.flatnonzero(np.diff(idx) > 1)
    for run in np.split(idx, breaks + 1):
        ax.axvspan(s_m[run[0]], s_m[run[-1]] + ds_m, color="gold", alpha=0.3, lw=0)


def _common_mu_range(maps: list[Any], track: Track, lo: np.ndarray, hi: np.ndarray) -> tuple:
    """(vmin, vmax) of the friction maps inside the track within the box, for equal colours."""
    xs = np.linspace(lo[0], hi[0], 120)
    ys = np.linspace(lo[1], hi[1], 120)
    gx, gy = np.meshgrid(xs, ys)
    inside = _inside_track(track, gx, gy)
    values = np.concatenate([_mu_or_nan(m, gx[inside], gy[inside]) for m in maps])
    values = values[np.isfinite(values)]
    if values.size == 0:
        return (0.0, 1.0)
    vmin, vmax = float(values.min()), float(values.max())
    return (vmin, vmax) if vmax > vmin else (vmin - 0.05, vmax + 0.05)
