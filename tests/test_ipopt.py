"""IPOPT reference end to end on a coarse lap (fast)."""

from __future__ import annotations

import numpy as np
import pytest

from reference.ipopt import STATUS_MAP, IpoptSolver
from seqlap.collocation import build_nlp
from seqlap.friction import FrictionMap
from seqlap.guess import initial_guess
from seqlap.model import build_model
from seqlap.solution import make_solution
from seqlap.track import Track
from seqlap.vehicle import load_vehicle


@pytest.fixture(scope="module")
def solved():
    track = Track.example(ds_m=10.0)
    veh = load_vehicle("devbot")
    nlp = build_nlp(track, build_model(veh, "double_track"))
    params, fit = nlp.fit_friction(track, FrictionMap.constant(1.0))
    solver = IpoptSolver(nlp, compiled=False)
    res = solver.solve(params, initial_guess(nlp, params))
    return track, nlp, params, solver, res, fit


def test_coarse_lap_is_solved_optimally(solved) -> None:
    track, nlp, params, solver, res, fit = solved
    assert res.return_status == "Solve_Succeeded" and res.status == "optimal"
    lap = nlp.lap_time(res.w, params)
    # 1.3 km with a 350 m straight and a 20 m hairpin: about 41 s at ds = 3 m
    assert 35.0 < lap < 50.0
    assert max(nlp.violation(res.w, params)) < 1e-6
    sol = make_solution(
        nlp, params, res.w, track=track, friction=fit, status=res.status, solver="ipopt",
        qp=None, iterations=res.iterations, solve_time_s=res.solve_time_s,
        build_time_s=solver.build_time_s, lam_g=res.lam_g, vehicle_name="devbot",
    )  # fmt: skip
    assert sol.lap_time_s == pytest.approx(lap)
    assert sol.max_violation < 1e-6


def test_warm_start_converges_quickly(solved) -> None:
    _, nlp, params, solver, res, _ = solved
    warm = solver.solve(params, res.w, res.lam_g, res.lam_x)
    assert warm.status == "optimal"
    assert warm.iterations < res.iterations
    assert nlp.lap_time(warm.w, params) == pytest.approx(nlp.lap_time(res.w, params), abs=1e-3)


def test_status_is_passed_through(solved) -> None:
    _, nlp, params, _, _, _ = solved
    short = IpoptSolver(nlp, {"max_iter": 3}, compiled=False)
    res = short.solve(params, initial_guess(nlp, params))
    assert res.return_status == "Maximum_Iterations_Exceeded"
    assert res.status == "max_iterations" == STATUS_MAP[res.return_status]
    assert np.all(np.isfinite(res.w))


def test_derivative_modes_agree(solved) -> None:
    _, nlp, params, _, _res, _ = solved
    mx = IpoptSolver(nlp, {"max_iter": 5}, derivatives="mx")
    stage = IpoptSolver(nlp, {"max_iter": 5}, compiled=False)
    w0 = initial_guess(nlp, params)
    a, b = mx.solve(params, w0), stage.solve(params, w0)
    np.testing.assert_allclose(a.w, b.w, atol=1e-6)
    with pytest.raises(ValueError, match="derivatives"):
        IpoptSolver(nlp, derivatives="finite_differences")
