"""``Planner`` arguments: wrong types and values are InputErrors, checked before the NLP
is built, and a refused replan leaves the planner as it was."""

from __future__ import annotations

import numpy as np
import pytest

from seqlap.errors import InputError
from seqlap.friction import CirclePatch
from seqlap.planner import Planner, _as_friction
from seqlap.track import Track


@pytest.fixture(scope="module")
def track() -> Track:
    return Track.example(ds_m=20.0)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        # these were AttributeError, TypeError or CasADi's RuntimeError, some of them
        # only after the NLP and its derivatives were built
        ({"basis": "linear"}, r"basis: expected a FrictionBasis"),
        ({"solver_options": [1]}, r"solver_options: expected a dict"),
        ({"solver_options": {"max_iters": 5}}, r"unknown SQP option 'max_iters' \(did you mean"),
        ({"solver_options": {"qp": "osqp"}}, r"give the QP back end as Planner\(\.\.\., qp="),
        (
            {"solver": "ipopt", "solver_options": {"max_iters": 5}},
            r"solver_options for IPOPT: No such IPOPT option: max_iters",
        ),
        ({"ds": "20"}, r"ds = '20': give the grid step as a number"),
        ({"qp": "gurobi"}, r"unknown QP back end 'gurobi'"),
        ({"friction": 95.0}, r"above 3 is no tyre-road friction coefficient"),
    ],
)
def test_bad_arguments_are_input_errors(track, kwargs, message) -> None:
    with pytest.raises(InputError, match=message):
        Planner(track, **kwargs)


def test_a_numpy_number_is_a_constant_friction() -> None:
    assert _as_friction(np.float32(0.5)).constant_mu == pytest.approx(0.5)
    with pytest.raises(InputError, match=r"mu = -1\.0 is invalid"):
        _as_friction(np.float32(-1.0))


def test_a_refused_replan_leaves_the_planner_as_it_was(track) -> None:
    planner = Planner(track, solver_options={"callback": None})
    before = planner.friction, planner._fit_result
    patch = [CirclePatch(float(track.x_m[3]), float(track.y_m[3]), 10.0, 0.5)]
    # malformed windows were ValueError or TypeError from unpacking
    for window in [(0.0,), (0.0, 100.0, 5.0), ("a", "b"), 100.0, "Auto"]:
        with pytest.raises(InputError, match=r"window=.*give \(s_start_m, length_m\)"):
            planner.replan(patch, window=window)
    # a window before the first plan, and a window shorter than 5 intervals: the
    # patched map's fit used to be kept although the replan was refused
    with pytest.raises(InputError, match=r"call solve\(\) first"):
        planner.replan(patch, window=(0.0, 200.0))
    planner._last = object()  # as if solved: only the window's length is wrong now
    with pytest.raises(InputError, match=r"window length -100 m is under"):
        planner.replan(patch, window=(0.0, -100.0))
    assert planner.friction is before[0] and planner._fit_result is before[1]


def test_a_track_path_is_prepared_on_the_vehicles_discretisation(tmp_path) -> None:
    """The library prepares a track CSV as the command line does: on the vehicle's
    ``[discretisation]`` ds unless ds is given, smoothed by its smoothing (the
    Planner used 3 m and the default smoothing, whatever the vehicle said)."""
    from seqlap.planner import track_for_vehicle
    from seqlap.track import _example_points
    from seqlap.vehicle import load_vehicle, vehicle_to_toml

    path = tmp_path / "example.csv"
    np.savetxt(path, np.column_stack(_example_points()), delimiter=",", header="x,y,wr,wl")
    toml = tmp_path / "car.toml"
    toml.write_text(
        vehicle_to_toml(load_vehicle("devbot")) + "\n[discretisation]\nds = 20.0\nsmoothing = 1.0\n"
    )
    car = load_vehicle(toml)
    assert track_for_vehicle(path, car).ds_m == pytest.approx(20.0, rel=0.05)
    assert track_for_vehicle(path, car, 25.0).ds_m == pytest.approx(25.0, rel=0.05)
    assert track_for_vehicle(path, load_vehicle("devbot"), 25.0).ds_m == pytest.approx(
        25.0, rel=0.05
    )
    planner = Planner(path, car, solver_options={"callback": None})
    assert planner.track.ds_m == pytest.approx(20.0, rel=0.05)
    toml.write_text(toml.read_text().replace("smoothing = 1.0", "smoothing = 1e9"))
    with pytest.raises(InputError, match=r"smoothing = 1e\+09 m\^2 are the vehicle .* or pass ds"):
        Planner(path, load_vehicle(toml))
