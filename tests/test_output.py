"""Result files and figures: TUM race-trajectory CSV, full solution, plots.

Most tests use a Solution built from the NLP's initial guess (no solve); one module
fixture solves the coarse example track with IPOPT (about 10-20 s) for the lap-time
round trip and the figures.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from seqlap.errors import InputError
from seqlap.friction import CirclePatch, FrictionMap
from seqlap.guess import initial_guess
from seqlap.output import (
    TRAJECTORY_COLUMNS,
    full_columns,
    lap_time_from_file,
    read_trajectory_csv,
    write_full,
    write_trajectory_csv,
)
from seqlap.planner import Planner
from seqlap.solution import make_solution
from seqlap.track import Track


@pytest.fixture(scope="module")
def planner() -> Planner:
    """IPOPT planner on the example track at ds = 10 m (builds in a few seconds)."""
    return Planner(Track.example(ds_m=10.0), "devbot", 1.0, solver="ipopt")


@pytest.fixture(scope="module")
def guess_solution(planner):
    """A Solution of the initial guess (car on the reference line), without a solve."""
    nlp, params = planner.nlp, planner._params
    return make_solution(
        nlp,
        params,
        initial_guess(nlp, params),
        track=planner.track,
        friction=planner._fit_result,
        status="guess",
        solver="none",
        qp=None,
        iterations=0,
        solve_time_s=0.0,
        build_time_s=0.0,
    )


@pytest.fixture(scope="module")
def solved(planner):
    """The optimal lap of the coarse example track (one real IPOPT solve)."""
    sol = planner.solve()
    assert sol.status in ("optimal", "acceptable")
    return sol


def circle_solution(template, radius_m: float = 50.0, n: int = 100, v_mps: float = 10.0):
    """A Solution whose race line is a circle driven counter-clockwise at constant speed."""
    length = 2.0 * math.pi * radius_m
    s = np.arange(n) * length / n
    theta = s / radius_m
    return dataclasses.replace(
        template,
        s_m=s,
        x_m=radius_m * np.cos(theta),
        y_m=radius_m * np.sin(theta),
        v_mps=np.full(n, v_mps),
        track_length_m=length,
        lap_time_s=length / v_mps,
    )


# ------------------------------------------------------------------ trajectory CSV
def test_trajectory_round_trip(guess_solution, tmp_path):
    path = tmp_path / "traj.csv"
    written = write_trajectory_csv(guess_solution, path, ds_m=2.0)
    lines = path.read_text().splitlines()
    assert lines[0].startswith("#")
    header = [ln for ln in lines if ln.startswith("#") and "s_m;" in ln]
    assert header == ["# " + "; ".join(TRAJECTORY_COLUMNS)]
    data = [ln for ln in lines if not ln.startswith("#")]
    assert all(len(ln.split(";")) == 7 for ln in data)
    # a plain semicolon reader with '#' comments (as TUM's tools read it)
    table = np.genfromtxt(path, delimiter=";", comments="#")
    assert table.shape == (written.n_points, 7)

    back = read_trajectory_csv(path)
    for name in TRAJECTORY_COLUMNS:
        np.testing.assert_allclose(getattr(back, name), getattr(written, name), atol=1e-6)
    assert back.lap_length_m == pytest.approx(written.lap_length_m, abs=1e-6)
    # uniform spacing <= ds along the driven line, including the closing interval
    spacing = np.diff(np.append(back.s_m, back.lap_length_m))
    assert back.s_m[0] == 0.0
    np.testing.assert_allclose(spacing, spacing[0], atol=2e-6)
    assert 1.9 < spacing[0] <= 2.0
    # closed lap: the last point is not the first, and the gap to it is one spacing
    gap = math.hypot(back.x_m[-1] - back.x_m[0], back.y_m[-1] - back.y_m[0])
    assert gap == pytest.approx(spacing[0], rel=0.02)
    # the car is on the reference line in the guess: s follows the track's length
    assert back.lap_length_m == pytest.approx(guess_solution.track_length_m, rel=1e-3)


def test_circle_heading_and_curvature(guess_solution, tmp_path):
    radius, speed = 50.0, 10.0
    sol = circle_solution(guess_solution, radius, v_mps=speed)
    path = tmp_path / "circle.csv"
    write_trajectory_csv(sol, path, ds_m=1.0)
    traj = read_trajectory_csv(path)
    theta = np.arctan2(traj.y_m, traj.x_m)
    # counter-clockwise from (R, 0): the tangent points north there, so psi = theta
    expected = np.mod(theta + np.pi, 2.0 * np.pi) - np.pi
    assert traj.psi_rad[0] == pytest.approx(0.0, abs=1e-4)
    diff = np.mod(traj.psi_rad - expected + np.pi, 2.0 * np.pi) - np.pi
    assert np.max(np.abs(diff)) < 1e-3
    assert np.all((traj.psi_rad >= -np.pi) & (traj.psi_rad < np.pi))
    np.testing.assert_allclose(traj.kappa_radpm, 1.0 / radius, rtol=1e-3)
    np.testing.assert_allclose(np.hypot(traj.x_m, traj.y_m), radius, rtol=1e-4)
    assert traj.lap_length_m == pytest.approx(2.0 * math.pi * radius, rel=1e-5)
    np.testing.assert_allclose(traj.ax_mps2, 0.0, atol=1e-6)
    assert lap_time_from_file(path) == pytest.approx(2.0 * math.pi * radius / speed, rel=1e-5)


@pytest.mark.slow
def test_lap_time_from_file_matches_solution(solved, tmp_path):
    path = tmp_path / "traj.csv"
    write_trajectory_csv(solved, path)
    lap = lap_time_from_file(path)
    assert abs(lap - solved.lap_time_s) / solved.lap_time_s < 1e-3
    traj = read_trajectory_csv(path)
    # the driven line of the optimal lap is shorter than the reference line
    assert traj.lap_length_m < solved.track_length_m


def test_bad_trajectory_spacing(guess_solution, tmp_path):
    for ds in (0.0, -1.0, float("nan"), 1e6):
        with pytest.raises(InputError, match="spacing"):
            write_trajectory_csv(guess_solution, tmp_path / "x.csv", ds_m=ds)


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("# s_m; x_m; y_m; psi_rad; kappa_radpm; vx_mps; ax_mps2\n0; 1; 2\n", "7"),
        ("0; 0; 0; 0; 0; 1; 0\n1; 1; 0; 0; 0; 1; 0\n2; a; 0; 0; 0; 1; 0\n", "line 3"),
        ("0; 0; 0; 0; 0; 1; 0\n", "at least 3"),
        ("0; 0; 0; 0; 0; 1; 0\n2; 1; 0; 0; 0; 1; 0\n1; 2; 1; 0; 0; 1; 0\n", "does not increase"),
        ("0; 0; 0; 0; 0; 1; 0\n1; 1; 0; 0; 0; 0; 0\n2; 2; 1; 0; 0; 1; 0\n", "positive"),
        ("# s_m; x_m; y_m; vx_mps\n0; 0; 0; 0; 0; 1; 0\n", "columns"),
        ("5; 0; 0; 0; 0; 1; 0\n6; 1; 0; 0; 0; 1; 0\n7; 2; 1; 0; 0; 1; 0\n", "starts at"),
    ],
)
def test_read_bad_trajectory(tmp_path, content, match):
    path = tmp_path / "bad.csv"
    path.write_text(content)
    with pytest.raises(InputError, match=match) as info:
        read_trajectory_csv(path)
    assert str(path) in str(info.value)


def test_read_missing_trajectory(tmp_path):
    with pytest.raises(InputError, match="no such"):
        read_trajectory_csv(tmp_path / "missing.csv")


def test_read_tum_style_file_without_length(tmp_path):
    """A TUM-written file (uuid and hash comments, no lap length) reads; the lap closes."""
    n, radius = 100, 20.0
    theta = 2.0 * np.pi * np.arange(n) / n
    s = radius * theta
    rows = np.column_stack(
        [s, radius * np.cos(theta), radius * np.sin(theta), theta, np.full(n, 1 / radius),
         np.full(n, 5.0), np.zeros(n)]
    )  # fmt: skip
    path = tmp_path / "tum.csv"
    with path.open("w") as fh:
        fh.write("# 1234-uuid\n# abcdef\n")
        np.savetxt(fh, rows, fmt="%.7f", delimiter="; ", header="; ".join(TRAJECTORY_COLUMNS))
    traj = read_trajectory_csv(path)
    assert traj.n_points == n
    assert traj.lap_length_m == pytest.approx(2.0 * np.pi * radius, rel=1e-3)


# ------------------------------------------------------------------ full solution
def test_write_full_csv_and_npz(guess_solution, tmp_path):
    cols = full_columns(guess_solution)
    n = guess_solution.n_intervals
    for name in ("n_m", "xi_rad", "v_mps", "beta_rad", "omega_z_radps", "delta_rad",
                 "f_drive_n", "f_brake_n", "gamma_y_n", "ax_mps2", "ay_mps2", "t_s",
                 "fx_fl_n", "fy_rr_n", "fz_rl_n", "mu_fr", "kamm_fl"):  # fmt: skip
        assert name in cols, name
        assert cols[name].shape == (n,)
    csv = write_full(guess_solution, tmp_path / "full.csv")
    table = np.genfromtxt(csv, delimiter=",", names=True)
    assert table.dtype.names == tuple(cols)
    assert table.shape == (n,)
    np.testing.assert_allclose(table["v_mps"], guess_solution.v_mps, rtol=1e-9)
    np.testing.assert_allclose(table["fz_rr_n"], guess_solution.fz_n[:, 3], rtol=1e-9)
    npz = write_full(guess_solution, tmp_path / "full.npz")
    with np.load(npz) as data:
        assert list(data["columns"]) == list(cols)
        np.testing.assert_array_equal(data["t_s"], guess_solution.t_s)
        assert float(data["lap_time_s"]) == pytest.approx(guess_solution.lap_time_s)
        assert str(data["track"]) == guess_solution.track_name


@pytest.mark.parametrize("name", ["full.txt", "full", "full.json"])
def test_write_full_bad_suffix(guess_solution, tmp_path, name):
    path = tmp_path / name
    with pytest.raises(InputError, match=r"\.csv.*\.npz") as info:
        write_full(guess_solution, path)
    assert str(path) in str(info.value)
    assert not path.exists()


# ------------------------------------------------------------------ figures
@pytest.mark.slow
def test_figures_are_written(planner, guess_solution, solved, tmp_path):
    from seqlap.plotting import plot_replan, plot_solution

    track = planner.track
    k = int(np.argmax(np.abs(track.kappa_radpm)))
    after_map = FrictionMap.constant(1.0).patched(
        (CirclePatch(float(track.x_m[k]), float(track.y_m[k]), 20.0, 0.7),)
    )
    out = tmp_path / "solution.png"
    plot_solution(solved, track, out, friction=after_map)
    assert out.is_file() and out.stat().st_size > 10_000
    out2 = tmp_path / "replan.png"
    plot_replan(guess_solution, solved, track, out2, friction_after=after_map)
    assert out2.is_file() and out2.stat().st_size > 10_000
    with pytest.raises(InputError, match="grid points"):
        plot_solution(solved, Track.example(ds_m=20.0), tmp_path / "bad.png")
