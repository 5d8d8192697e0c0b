"""``seqlap plan`` and ``seqlap replan`` end to end on the built-in circuit (coarse grid)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from seqlap.cli import main
from seqlap.output import lap_time_from_file, read_trajectory_csv
from seqlap.track import _example_points

SUMMARY_KEYS = {
    "status",
    "lap_time_s",
    "solver",
    "qp",
    "iterations",
    "solve_time_s",
    "build_time_s",
    "max_violation",
    "track_length_m",
    "n_intervals",
    "model",
    "vehicle",
}


@pytest.fixture(scope="module")
def planned(tmp_path_factory) -> tuple[int, dict, Path]:
    """One IPOPT plan of the example circuit at ds = 10 m, with all output files."""
    out = tmp_path_factory.mktemp("plan")
    rc = main(
        [
            "plan",
            "--ds",
            "10",
            "--solver",
            "ipopt",
            "--quiet",
            "--summary",
            str(out / "summary.json"),
            "--out",
            str(out / "traj.csv"),
            "--out-full",
            str(out / "full.npz"),
        ]
    )
    return rc, json.loads((out / "summary.json").read_text()), out


def test_plan_summary(planned) -> None:
    rc, summary, _ = planned
    assert rc == 0
    assert SUMMARY_KEYS <= set(summary)
    assert summary["status"] == "optimal"
    assert summary["solver"] == "ipopt" and summary["qp"] is None
    assert summary["track"] == "example" and summary["vehicle"] == "devbot"
    # a 1.3 km circuit at 31..43 m/s average: tens of seconds
    assert 30.0 < summary["lap_time_s"] < 50.0
    assert summary["max_violation"] <= 1e-6
    assert summary["n_intervals"] == round(summary["track_length_m"] / summary["ds_m"])


def test_plan_trajectory_file(planned) -> None:
    _, summary, out = planned
    traj = read_trajectory_csv(out / "traj.csv")
    assert np.all(np.diff(traj.s_m) > 0)
    lap = lap_time_from_file(out / "traj.csv")
    assert abs(lap - summary["lap_time_s"]) <= 1e-3 * summary["lap_time_s"]
    full = np.load(out / "full.npz")
    assert {"v_mps", "n_m", "fz_fl_n", "t_s"} <= set(full.files)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["plan", "--mu", "-0.5"], "--mu"),
        (["plan", "--vehicle", "no_such_car"], "no_such_car"),
        (["plan", "--ds", "200"], "intervals"),
        (["plan", "--ds", "-1"], "--ds"),
        (["plan", "does_not_exist.csv"], "does_not_exist.csv"),
        (["replan", "no_scenario.json"], "no_scenario.json"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(argv, message, capsys) -> None:
    assert main([*argv, "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert message in err and "Traceback" not in err


def test_bad_choice_is_refused_by_the_parser(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["plan", "--model", "tricycle"])
    assert exc.value.code == 2
    assert "tricycle" in capsys.readouterr().err


def _example_scenario(
    tmp_path: Path, mu: float, update: list[dict], name: str | None = None
) -> Path:
    """A scenario on the built-in example track (constant ``mu``, then ``update``,
    named ``name`` if given), written to ``tmp_path``: its path."""
    x, y, w_right, w_left = _example_points()
    rows = np.column_stack([x, y, w_right, w_left])
    np.savetxt(
        tmp_path / "example.csv", rows, delimiter=",", header="x_m,y_m,w_tr_right_m,w_tr_left_m"
    )
    scenario = {
        "track": "example.csv",
        "vehicle": "devbot",
        "friction": {"constant": mu},
        "update": update,
    }
    if name is not None:
        scenario["name"] = name
    path = tmp_path / "scenario.json"
    path.write_text(json.dumps(scenario))
    return path


def test_replan_scenario(tmp_path: Path) -> None:
    x, y, _, _ = _example_points()
    k = len(x) // 3
    wet = {"circle": [float(x[k]), float(y[k]), 25.0], "mu": 0.6}
    path = _example_scenario(tmp_path, 1.0, [wet], name="example_wet_patch")
    summary_path = tmp_path / "replan.json"
    rc = main(
        [
            "replan",
            str(path),
            "--ds",
            "10",
            "--solver",
            "ipopt",
            "--quiet",
            "--summary",
            str(summary_path),
        ]
    )
    assert rc == 0
    summary = json.loads(summary_path.read_text())
    assert summary["scenario"] == "example_wet_patch"
    first, second = summary["initial"], summary["replan"]
    assert SUMMARY_KEYS <= set(first) and SUMMARY_KEYS <= set(second)
    assert first["status"] == second["status"] == "optimal"
    # less grip on part of the lap can only cost time
    assert second["lap_time_s"] > first["lap_time_s"]
    # the replan's time counts the refit as well as the solve
    assert second["solve_time_s"] >= second["optimiser_time_s"] + second["fit_time_s"] - 1e-9
    # the planner's own window around the patch
    auto_path = tmp_path / "auto.json"
    argv = ["replan", str(path), "--ds", "10", "--solver", "ipopt", "--quiet"]
    assert main([*argv, "--window", "auto", "--summary", str(auto_path)]) == 0
    auto = json.loads(auto_path.read_text())["replan"]
    assert auto["status"] == "optimal" and auto["window"]["auto"] is True
    assert auto["window"]["length_m"] >= 500.0
    assert auto["lap_time_s"] == pytest.approx(second["lap_time_s"], abs=0.05)


def test_a_scenario_without_an_update_is_replanned_with_a_warning(tmp_path, capsys) -> None:
    # an empty update is allowed (the replan repeats the plan), but said
    path = _example_scenario(tmp_path, 1.0, [])
    assert main(["replan", str(path), "--ds", "20", "--quiet", "--summary", "-"]) == 0
    captured = capsys.readouterr()
    assert f"warning: {path}: no 'update' (or an empty one)" in captured.err
    summary = json.loads(captured.out)
    assert summary["replan"]["lap_time_s"] == pytest.approx(summary["initial"]["lap_time_s"])


def test_an_sqp_replan_goes_through_the_window_first_unless_told(tmp_path: Path) -> None:
    x, y, _, _ = _example_points()
    k = len(x) // 3
    wet = {"circle": [float(x[k]), float(y[k]), 25.0], "mu": 0.6}
    path = _example_scenario(tmp_path, 1.0, [wet], name="example_wet_patch")
    replans = {}
    for flags in ([], ["--no-window-first"]):
        summary_path = tmp_path / f"replan{len(flags)}.json"
        argv = ["replan", str(path), "--ds", "10", "--quiet", "--summary", str(summary_path)]
        assert main([*argv, *flags]) == 0
        replans[bool(flags)] = json.loads(summary_path.read_text())["replan"]
    staged, direct = replans[False], replans[True]
    assert staged["status"] == direct["status"] == "optimal"
    first = staged["window_first"]
    assert first["status"] == "optimal" and first["iterations"] > 0
    assert first["length_m"] >= 500.0
    assert 0.0 < first["solve_time_s"] < staged["optimiser_time_s"]
    assert "window_first" not in direct
    assert staged["lap_time_s"] == pytest.approx(direct["lap_time_s"], abs=1e-3)


@pytest.mark.parametrize("window", [["everywhere"], ["100"], ["100", "a"], ["1", "2", "3"]])
def test_a_bad_window_option_is_one_line_and_exit_2(window, capsys) -> None:
    # checked before the scenario is read
    assert main(["replan", "no_scenario.json", "--window", *window, "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"--window {' '.join(window)}:" in err and "auto" in err


def test_plan_defaults_to_the_sqp_with_piqp(tmp_path) -> None:
    path = tmp_path / "summary.json"
    rc = main(["plan", "--ds", "10", "--no-fallback", "--quiet", "--summary", str(path)])
    summary = json.loads(path.read_text())
    assert rc == 0 and summary["status"] == "optimal"
    assert summary["solver"] == "sqp" and summary["qp"] == "piqp"
    assert summary["fallback_from"] is None
    assert summary["max_violation"] <= 1e-6


def test_no_grip_across_the_width_exits_1_with_the_reason(tmp_path, capsys) -> None:
    radius, half_width = 40.0, 4.0
    theta = np.linspace(0.0, 2.0 * np.pi, 400, endpoint=False)
    track = tmp_path / "circle.csv"
    rows = [f"{radius * np.cos(t)},{radius * np.sin(t)},{half_width},{half_width}" for t in theta]
    track.write_text("# x_m,y_m,w_tr_right_m,w_tr_left_m\n" + "\n".join(rows) + "\n")
    xs, ys = np.meshgrid(np.linspace(-60, 60, 61), np.linspace(-60, 60, 61))
    mu = np.where(np.hypot(xs - radius, ys) < 15.0, 0.0, 1.0)  # across the 8 m width
    friction = tmp_path / "mu.csv"
    cells = [f"{x},{y},{m}" for x, y, m in zip(xs.ravel(), ys.ravel(), mu.ravel(), strict=True)]
    friction.write_text("# x_m,y_m,mu\n" + "\n".join(cells) + "\n")
    summary = tmp_path / "summary.json"
    argv = ["plan", str(track), "--friction", str(friction), "--ds", "5", "--quiet"]
    rc = main([*argv, "--summary", str(summary)])
    assert rc == 1
    out = json.loads(summary.read_text())
    assert out["status"] == "infeasible" and out["iterations"] == 0
    assert out["reason"].startswith("no friction across the whole width")
    assert "no friction across the whole width" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("option", "message"),
    [
        (["--summary", "no_such_folder/s.json"], "--summary no_such_folder/s.json: the folder"),
        (["--out", "no_such_folder/t.csv"], "--out no_such_folder/t.csv: the folder"),
        (["--plot", "plan.xyz"], "--plot plan.xyz: unknown image format 'xyz'"),
        (["--out-full", "full.txt"], "--out-full full.txt: unknown format '.txt'"),
        (["--out-ds", "0", "--out", "t.csv"], "--out-ds 0.0: the spacing must be"),
        (["--mu", "95"], "--mu 95.0: the friction coefficient must be a number in [0, 3]"),
    ],
)
def test_bad_output_options_are_refused_before_solving(
    option, message, tmp_path, capsys, monkeypatch
) -> None:
    # an unwritable --summary was a FileNotFoundError traceback and --plot FILE.xyz a
    # ValueError traceback, both after the whole solve; --out-ds 0 came after it too
    monkeypatch.chdir(tmp_path)
    assert main(["plan", *option]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err and "Traceback" not in err
    assert not list(tmp_path.iterdir())  # nothing was planned or written


def test_a_bad_window_length_is_refused_before_the_first_plan(tmp_path, capsys) -> None:
    far_off = {"circle": [5000.0, 5000.0, 10.0], "mu": 0.5}
    path = _example_scenario(tmp_path, 1.0, [far_off])
    assert main(["replan", str(path), "--ds", "20", "--window", "0", "-100"]) == 2
    err = capsys.readouterr().err
    assert "--window 0 -100: window length -100 m is under" in err
    assert "initial plan" not in err  # no solve ran
    # the patch that misses the track is pointed out
    assert "update entry 0 (CirclePatch over x 4990.0..5010.0 m" in err
    assert "covers no grid point of the track" in err


def test_an_update_past_the_mu_limit_is_refused_before_the_first_plan(tmp_path, capsys) -> None:
    # the fit refuses mu 1.2 * 3 = 3.6; it came after the whole first plan before
    path = _example_scenario(tmp_path, 1.2, [{"scale": 3.0}])
    assert main(["replan", str(path), "--ds", "20"]) == 2
    err = capsys.readouterr().err
    assert f"{path}: its update: " in err and "mu = 3.6" in err and "is above 3" in err
    assert "initial plan" not in err  # no solve ran


def test_a_track_error_from_the_vehicles_smoothing_says_so(tmp_path, capsys) -> None:
    # plan has no --smoothing: with --ds the vehicle's smoothing still applies to a CSV
    from seqlap.vehicle import load_vehicle, vehicle_to_toml

    vehicle = tmp_path / "car.toml"
    vehicle.write_text(
        vehicle_to_toml(load_vehicle("devbot")) + "\n[discretisation]\nds = 3.0\nsmoothing = 1e9\n"
    )
    track = _example_scenario(tmp_path, 1.0, []).parent / "example.csv"
    assert main(["plan", str(track), "--vehicle", str(vehicle), "--ds", "10", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "smoothing 1e+09 m^2 is so large" in err and "Traceback" not in err
    assert (
        "(smoothing = 1e+09 m^2 is the vehicle 'devbot''s [discretisation]; change it there)" in err
    )


def test_patches_off_track_names_only_the_patches_that_miss() -> None:
    from seqlap.cli import patches_off_track
    from seqlap.friction import CirclePatch, ScalePatch
    from seqlap.track import Track

    track = Track.example(ds_m=20.0)
    on = CirclePatch(float(track.x_m[5]), float(track.y_m[5]), 3.0, 0.5)
    off = CirclePatch(1e4, 1e4, 50.0, 0.5)
    assert patches_off_track(track, [on, ScalePatch(0.9)]) == []
    messages = patches_off_track(track, [on, off])
    assert len(messages) == 1 and messages[0].startswith("update entry 1 (CirclePatch")
