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
