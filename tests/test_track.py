"""Tests of seqlap.track: the example circuit, the continuous line, bad input, the CLI."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from conftest import needs_shared

from seqlap.cli import main
from seqlap.errors import InputError
from seqlap.track import DEFAULT_SMOOTHING, Track, _first_self_intersection

HEADER = "# x_m,y_m,w_tr_right_m,w_tr_left_m\n"


@pytest.fixture(scope="module")
def example() -> Track:
    return Track.example()


def _stadium(radius_m: float = 30.0, straight_m: float = 150.0, step_m: float = 2.0) -> np.ndarray:
    """Anticlockwise stadium centre line (M, 2) starting at the origin, open loop."""
    n = round(straight_m / step_m)
    m = round(math.pi * radius_m / step_m)
    bottom = np.column_stack((np.arange(n) * step_m, np.full(n, -radius_m)))
    t = -0.5 * math.pi + np.arange(m) * math.pi / m
    right = np.column_stack((straight_m + radius_m * np.cos(t), radius_m * np.sin(t)))
    top = np.column_stack((straight_m - np.arange(n) * step_m, np.full(n, radius_m)))
    left = np.column_stack((-radius_m * np.cos(t), -radius_m * np.sin(t)))
    return np.vstack((bottom, right, top, left)) + np.array([0.0, radius_m])


def _write(tmp_path: Path, rows: np.ndarray | list, name: str = "t.csv") -> Path:
    path = tmp_path / name
    lines = [",".join(str(v) for v in row) for row in rows]
    path.write_text(HEADER + "\n".join(lines) + "\n")
    return path


def _stadium_rows(w_right: float = 4.0, w_left: float = 5.0) -> list[list[float]]:
    return [[x, y, w_right, w_left] for x, y in _stadium()]


# ------------------------------------------------------------------ example
def test_example_is_a_well_behaved_closed_circuit(example: Track) -> None:
    assert 1000.0 < example.length_m < 1500.0
    assert example.n_points == len(example.s_m) == len(example.x_m)
    np.testing.assert_allclose(example.s_m, np.arange(example.n_points) * example.ds_m)
    assert example.ds_m * example.n_points == pytest.approx(example.length_m, rel=1e-12)
    # closed: the last grid step leads back to the first point
    step = np.hypot(example.x_m[0] - example.x_m[-1], example.y_m[0] - example.y_m[-1])
    assert step == pytest.approx(example.ds_m, rel=1e-3)
    # anticlockwise: heading grows by 2*pi per lap
    end = example.at(example.length_m)
    assert float(end.heading_rad) - example.heading_rad[0] == pytest.approx(2 * math.pi)
    # a hairpin of about 20 m radius turning left, and a right-hander
    kappa = example.kappa_radpm
    assert 1.0 / 25.0 < kappa.max() < 1.0 / 15.0
    assert kappa.min() < -1.0 / 60.0
    total = example.width_left_m + example.width_right_m
    assert 7.5 < total.min() < 9.0 and 13.0 < total.max() < 14.5
    assert np.all(example.width_left_m > 0) and np.all(example.width_right_m > 0)
    inner = np.where(kappa > 0, example.width_left_m, example.width_right_m)
    assert np.min(1.0 - inner * np.abs(kappa)) > 0.5
    assert example.source == "built-in example"


def test_curvature_sign_follows_the_turning_direction() -> None:
    pts = _stadium(radius_m=30.0)
    ccw = Track.from_points(pts[:, 0], pts[:, 1], np.full(len(pts), 4.0), np.full(len(pts), 5.0))
    back = np.roll(pts[::-1], 1, axis=0)  # clockwise from the origin, into the left bend
    cw = Track.from_points(back[:, 0], back[:, 1], np.full(len(pts), 5.0), np.full(len(pts), 4.0))
    # the middle of the first bend (after 150 m of straight and a quarter circle)
    s_mid = 150.0 + 0.5 * math.pi * 30.0
    assert float(ccw.at(s_mid).kappa_radpm) == pytest.approx(1.0 / 30.0, rel=0.05)
    assert float(cw.at(0.5 * math.pi * 30.0).kappa_radpm) == pytest.approx(-1 / 30, rel=0.05)
    assert ccw.kappa_radpm.min() > -0.01 and cw.kappa_radpm.max() < 0.01
    # the widths keep their sides: 5 m on the inside of either
    assert np.median(ccw.width_left_m) == pytest.approx(5.0, abs=0.01)
    assert np.median(cw.width_right_m) == pytest.approx(5.0, abs=0.01)
    assert float(cw.at(cw.length_m).heading_rad) - cw.heading_rad[0] == pytest.approx(-2 * math.pi)


def test_normals_point_left_and_boundaries_sit_on_them(example: Track) -> None:
    tangent = np.column_stack((np.cos(example.heading_rad), np.sin(example.heading_rad)))
    cross = tangent[:, 0] * example.normal_left[:, 1] - tangent[:, 1] * example.normal_left[:, 0]
    np.testing.assert_allclose(cross, 1.0, atol=1e-12)
    left, right = example.boundaries()
    centre = np.column_stack((example.x_m, example.y_m))
    np.testing.assert_allclose(np.hypot(*(left - centre).T), example.width_left_m)
    np.testing.assert_allclose(np.hypot(*(right - centre).T), example.width_right_m)
    median, worst = example.boundary_deviation()
    assert median < 0.01 and worst < 0.05


def test_at_matches_the_grid_and_is_parametrised_by_arc_length(example: Track) -> None:
    pts = example.at(example.s_m)
    np.testing.assert_allclose(pts.x_m, example.x_m, atol=1e-9)
    np.testing.assert_allclose(pts.y_m, example.y_m, atol=1e-9)
    np.testing.assert_allclose(pts.heading_rad, example.heading_rad, atol=1e-12)
    np.testing.assert_allclose(pts.kappa_radpm, example.kappa_radpm, atol=1e-12)
    np.testing.assert_allclose(pts.normal_left, example.normal_left, atol=1e-12)
    # arc length: the chord of a 0.1 m step is 0.1 m
    s = np.arange(0.0, example.length_m, 0.1)
    fine = example.at(s)
    chord = np.hypot(np.diff(fine.x_m), np.diff(fine.y_m))
    np.testing.assert_allclose(chord, 0.1, rtol=1e-4)
    # kappa = dtheta/ds
    dtheta = np.diff(fine.heading_rad) / 0.1
    np.testing.assert_allclose(dtheta, 0.5 * (fine.kappa_radpm[1:] + fine.kappa_radpm[:-1]),
                               atol=2e-4)  # fmt: skip


def test_at_wraps_and_keeps_shapes(example: Track) -> None:
    s = np.array([[10.0, 250.5], [777.7, 1000.0]])
    a = example.at(s)
    b = example.at(s + example.length_m)
    assert a.x_m.shape == (2, 2) and a.normal_left.shape == (2, 2, 2)
    np.testing.assert_allclose(b.x_m, a.x_m, atol=1e-9)
    np.testing.assert_allclose(b.kappa_radpm, a.kappa_radpm, atol=1e-9)
    np.testing.assert_allclose(b.heading_rad, a.heading_rad + 2 * math.pi, atol=1e-9)
    neg = example.at(-5.0)
    ref = example.at(example.length_m - 5.0)
    assert float(neg.x_m) == pytest.approx(float(ref.x_m))
    assert float(neg.heading_rad) == pytest.approx(float(ref.heading_rad) - 2 * math.pi)


@pytest.mark.parametrize("ds", [1.0, 2.5, 7.0])
def test_ds_is_adjusted_to_divide_the_lap(example: Track, ds: float) -> None:
    track = Track.example(ds_m=ds)
    assert track.n_points == round(track.length_m / ds)
    assert track.ds_m * track.n_points == pytest.approx(track.length_m, rel=1e-12)
    assert track.ds_m == pytest.approx(ds, rel=0.01)
    assert track.length_m == pytest.approx(example.length_m, abs=1e-6)


def test_arrays_are_read_only_and_summary_keys(example: Track) -> None:
    with pytest.raises(ValueError):
        example.x_m[0] = 1.0
    summary = example.summary()
    assert set(summary) == {
        "length_m", "n_points", "ds_m", "kappa_max", "width_min_m", "width_max_m", "name",
        "source", "smoothing", "boundary_deviation_median_m", "boundary_deviation_max_m",
    }  # fmt: skip
    assert summary["kappa_max"] == pytest.approx(np.abs(example.kappa_radpm).max())
    json.dumps(summary)


def test_lateral_bounds(example: Track) -> None:
    lo, hi = example.lateral_bounds(1.2)
    np.testing.assert_allclose(lo, -example.width_right_m + 1.2)
    np.testing.assert_allclose(hi, example.width_left_m - 1.2)
    total = example.width_left_m + example.width_right_m
    k = int(np.argmin(total))
    with pytest.raises(InputError) as err:
        example.lateral_bounds(4.5)
    msg = str(err.value)
    assert f"{total[k]:.2f} m wide at s={example.s_m[k]:.1f} m" in msg
    assert f"({example.x_m[k]:.1f}, {example.y_m[k]:.1f})" in msg
    assert "narrower than the car plus safety margins 9.00 m" in msg
    with pytest.raises(InputError, match="half width"):
        example.lateral_bounds(-1.0)


def test_widths_are_remeasured_so_boundaries_stay(tmp_path: Path) -> None:
    """A noisy centre line moves when smoothed; the boundaries must not."""
    rng = np.random.default_rng(1)
    pts = _stadium()
    noisy = pts + rng.normal(0.0, 0.15, pts.shape)
    track = Track.from_points(
        noisy[:, 0], noisy[:, 1], np.full(len(pts), 4.0), np.full(len(pts), 5.0), smoothing=50.0
    )
    median, worst = track.boundary_deviation()
    assert median < 0.05 and worst < 0.5
    # the total width is still about 9 m although the line moved
    total = track.width_left_m + track.width_right_m
    assert np.median(total) == pytest.approx(9.0, abs=0.2)


def test_csv_round_trip_drops_the_closing_point(tmp_path: Path) -> None:
    rows = _stadium_rows()
    open_track = Track.from_csv(_write(tmp_path, rows, "open.csv"))
    closed_track = Track.from_csv(_write(tmp_path, [*rows, rows[0]], "closed.csv"))
    assert open_track.name == "open" and open_track.source.endswith("open.csv")
    assert open_track.smoothing == DEFAULT_SMOOTHING
    assert closed_track.length_m == pytest.approx(open_track.length_m, abs=1e-9)
    assert len(closed_track.raw_left_m) == len(rows)


# ---------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("content", "pattern"),
    [
        ("", r"t\.csv: no data rows \(empty file or only a header\)"),
        (HEADER, r"t\.csv: no data rows"),
        (HEADER + "1,2,3\n", r"t\.csv, line 2: expected 4 comma-separated values .* found 3"),
        (HEADER + "0,0,5,5\n1,a,5,5\n", r"t\.csv, line 3: y_m is 'a', not a number"),
        (HEADER + "0,0,5,5\n1,nan,5,5\n", r"t\.csv, line 3: y_m is 'nan'; .*finite"),
        (HEADER + "0,0,5,inf\n", r"t\.csv, line 2: w_tr_left_m is 'inf'; .*finite"),
    ],
)
def test_malformed_files(tmp_path: Path, content: str, pattern: str) -> None:
    path = tmp_path / "t.csv"
    path.write_text(content)
    with pytest.raises(InputError, match=pattern):
        Track.from_csv(path)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"nope\.csv: no such track file"):
        Track.from_csv(tmp_path / "nope.csv")


def test_non_positive_width(tmp_path: Path) -> None:
    rows = _stadium_rows()
    rows[6][2] = 0.0
    with pytest.raises(InputError, match=r"t\.csv, line 8: w_tr_right_m is 0; .*positive"):
        Track.from_csv(_write(tmp_path, rows))


def test_too_few_points(tmp_path: Path) -> None:
    rows = [[0, 0, 5, 5], [100, 0, 5, 5], [50, 80, 5, 5], [0, 0, 5, 5]]
    with pytest.raises(InputError, match=r"only 3 distinct centre-line points; .*at least 4"):
        Track.from_csv(_write(tmp_path, rows))


def test_repeated_consecutive_points(tmp_path: Path) -> None:
    rows = _stadium_rows()
    rows.insert(11, list(rows[10]))
    with pytest.raises(InputError, match=r"t\.csv, line 13: repeats the point of line 12"):
        Track.from_csv(_write(tmp_path, rows))


def test_self_intersecting_centre_line(tmp_path: Path) -> None:
    t = np.linspace(0.0, 2.0 * math.pi, 400, endpoint=False)
    rows = [[200 * math.sin(a), 100 * math.sin(2 * a), 5, 5] for a in t]  # a figure eight
    with pytest.raises(InputError, match=r"t\.csv: the centre line crosses itself: .*line 2"):
        Track.from_csv(_write(tmp_path, rows))


def test_crossing_check_on_polylines() -> None:
    """The check behind both crossing errors (raw and smoothed line)."""
    t = np.linspace(0.0, 2.0 * math.pi, 301, endpoint=False) + 0.01
    eight = np.column_stack((200 * np.sin(t), 100 * np.sin(2 * t)))  # crossing mid-segment
    pair = _first_self_intersection(eight)
    assert pair is not None
    i, j = pair
    assert abs(eight[i, 0]) < 10.0 and abs(eight[j, 0]) < 10.0  # near the origin
    assert _first_self_intersection(_stadium()) is None
    assert _first_self_intersection(_stadium()[::-1]) is None


def test_too_tight_for_the_track_is_refused() -> None:
    """A square with 40 m on the inside: the rounded corners bend too tightly."""
    edge = np.arange(0.0, 100.0, 1.0)
    zero, full = np.zeros_like(edge), np.full_like(edge, 100.0)
    x = np.concatenate((edge, full, 100.0 - edge, zero))
    y = np.concatenate((zero, edge, full, 100.0 - edge))
    with pytest.raises(InputError) as err:
        Track.from_points(x, y, np.full(x.size, 3.0), np.full(x.size, 40.0))
    msg = str(err.value)
    assert msg.startswith("arrays: the reference line bends with radius")
    assert "1 - n*kappa <= 0" in msg and "s=" in msg and "(x, y) = (" in msg
    assert "use a larger smoothing value (now 10, try 100)" in msg


@pytest.mark.parametrize(
    ("ds", "pattern"),
    [
        (0.0, "grid step ds must be a positive number of metres, got 0"),
        (-3.0, "grid step ds must be a positive number"),
        (float("nan"), "grid step ds must be a positive number"),
        (100.0, r"ds=100 m is too large for a 488 m lap \(5 grid intervals, at least 20"),
        (0.01, r"ds=0.01 m is too small for a 488 m lap \(48[0-9]{3} grid intervals, at most"),
    ],
)
def test_bad_ds(tmp_path: Path, ds: float, pattern: str) -> None:
    with pytest.raises(InputError, match=pattern):
        Track.from_csv(_write(tmp_path, _stadium_rows()), ds_m=ds)


@pytest.mark.parametrize("ds", [0.01, 200.0])
def test_the_ds_a_refusal_suggests_is_accepted(ds: float) -> None:
    # the suggested limit is rounded towards the accepted side (0.13 m, rounded to
    # nearest, gave 10,001 intervals on the example and was refused in turn)
    with pytest.raises(InputError, match=r"use ds [<>]= [0-9.]+ m") as exc:
        Track.example(ds_m=ds)
    suggested = float(re.search(r"use ds [<>]= ([0-9.]+) m", str(exc.value)).group(1))
    assert 20 <= len(Track.example(ds_m=suggested).s_m) <= 10_000


def test_bad_smoothing_and_arrays() -> None:
    pts = _stadium()
    w = np.full(len(pts), 4.0)
    with pytest.raises(InputError, match="smoothing must be a finite number >= 0"):
        Track.from_points(pts[:, 0], pts[:, 1], w, w, smoothing=-1.0)
    with pytest.raises(InputError, match="same length"):
        Track.from_points(pts[:, 0], pts[:-1, 1], w, w)
    y = pts[:, 1].copy()
    y[3] = np.nan
    with pytest.raises(InputError, match="arrays: y_m is nan at point 3"):
        Track.from_points(pts[:, 0], y, w, w)


def test_a_smoothing_that_collapses_the_line_is_refused() -> None:
    pts = _stadium()
    w = np.full(len(pts), 4.0)
    # FITPACK's constant fit: the lap shrinks to a point (a scipy ValueError before)
    with pytest.raises(InputError, match=r"smoothing 1e\+09 m\^2 is so large that the spline "):
        Track.from_points(pts[:, 0], pts[:, 1], w, w, smoothing=1e9)
    with pytest.raises(InputError, match=r"arrays: smoothing must be a number .*, got 'a'"):
        Track.from_points(pts[:, 0], pts[:, 1], w, w, smoothing="a")  # type: ignore[arg-type]


def test_a_header_without_hash_is_named_as_such(tmp_path: Path) -> None:
    path = _write(tmp_path, _stadium_rows())
    path.write_text(path.read_text().lstrip("# "))
    with pytest.raises(InputError, match=r"line 1: x_m is 'x_m'.*header line must start with '#'"):
        Track.from_csv(path)


# --------------------------------------------------------------------- CLI
def test_cli_writes_the_summary(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    csv = _write(tmp_path, _stadium_rows())
    out = tmp_path / "summary.json"
    png = tmp_path / "track.png"
    code = main(["track", str(csv), "--ds", "2.0", "--summary", str(out), "--plot", str(png)])
    assert code == 0
    summary = json.loads(out.read_text())
    assert summary["n_points"] == round(summary["length_m"] / 2.0)
    assert {"length_m", "kappa_max", "boundary_deviation_max_m"} <= set(summary)
    assert png.stat().st_size > 10_000
    assert "t: " in capsys.readouterr().out
    assert main(["track", str(csv), "--summary", "-", "--smoothing", "20"]) == 0
    assert json.loads(capsys.readouterr().out)["smoothing"] == 20.0


def test_cli_bad_input_is_one_line_on_stderr(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text(HEADER + "0,0,5\n")
    assert main(["track", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("seqlap track: error: ") and "bad.csv, line 2" in err
    assert "\n" not in err
    assert main(["track", str(tmp_path / "missing.csv")]) == 2
    csv = _write(tmp_path, _stadium_rows())
    assert main(["track", str(csv), "--friction", "a.csv"]) == 2
    assert "--friction is only used with --plot" in capsys.readouterr().err


# ---------------------------------------------------------------- shared data
@needs_shared
def test_every_shared_track_loads(shared_data: Path) -> None:
    """Measured with the defaults: deviation medians <= 0.003 m, maxima <= 0.76 m (Austin)."""
    paths = sorted((shared_data / "tracks").glob("*.csv"))
    assert len(paths) >= 23
    for path in paths:
        track = Track.from_csv(path)
        median, worst = track.boundary_deviation()
        assert median < 0.01, path.name
        assert worst < 1.0, path.name
        assert np.all(track.width_left_m > 0) and np.all(track.width_right_m > 0)
        kappa = track.kappa_radpm
        inner = np.where(kappa > 0, track.width_left_m, track.width_right_m)
        assert np.min(1.0 - inner * np.abs(kappa)) > 0.0, path.name
        assert 300.0 < track.length_m < 6000.0


@needs_shared
def test_berlin_matches_the_readme(shared_data: Path) -> None:
    track = Track.from_csv(shared_data / "tracks" / "berlin_2018.csv")
    assert track.length_m == pytest.approx(2330.0, abs=10.0)
    assert track.n_points == round(track.length_m / 3.0)


def test_nearest_s_finds_the_grid_point_closest_to_a_point(example: Track) -> None:
    k = example.n_points // 3
    # a point a little off the line along its normal still maps to that grid point
    x, y = np.array([example.x_m[k], example.y_m[k]]) + 0.5 * example.normal_left[k]
    assert example.nearest_s(x, y) == example.s_m[k]
    assert example.nearest_s(example.x_m[0], example.y_m[0]) == example.s_m[0]


def test_an_open_centre_line_is_refused_not_closed_by_a_chord() -> None:
    # three quarters of a 40 m circle: closing it used to give a shorter track with a
    # 57 m straight chord across the missing quarter, without a word
    theta = np.linspace(0.0, 1.5 * np.pi, 190)
    x, y = 40.0 * np.cos(theta), 40.0 * np.sin(theta)
    width = np.full(theta.size, 4.0)
    with pytest.raises(InputError, match=r"is 56\.\d m from the first .* looks open"):
        Track.from_points(x, y, width, width, ds_m=5.0)
    # the whole circle, and a square given by its four corners only (every side long)
    full = np.linspace(0.0, 2.0 * np.pi, 250, endpoint=False)
    Track.from_points(40 * np.cos(full), 40 * np.sin(full), *[np.full(250, 4.0)] * 2, ds_m=5.0)
    corners = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0], [0.0, 100.0]])
    Track.from_points(*corners.T, np.full(4, 5.0), np.full(4, 5.0), ds_m=5.0)
