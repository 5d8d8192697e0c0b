"""The SQP on small problems with known solutions, and its statuses.

On a circular track with constant friction the time-optimal lap is a steady state:
constant speed on the inside edge.  The steady states are computed independently of
the lap's transcription, as a nine-variable NLP (states and controls, steady-state
dynamics, the same path rows, time per metre minimised), and each SQP solution must
be a steady state that this NLP, started there, keeps as its optimum:

- from the default start, where the reduced Hessian of every interval is indefinite;
- from a start whose linearisation cannot be satisfied inside the trust region
  (the first QPs leave rows elastic).

The steady-state NLP has (at least) two local optima on this circle, measured
12.5593 s (braking force zero) and 12.5838 s (a little brake while driving); IPOPT
finds only the second from a grid of cold starts, and no SQP lap may be slower.
"""

from __future__ import annotations

import importlib.util
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import casadi as ca
import numpy as np
import pytest
from conftest import needs_shared

from reference.ipopt import IpoptSolver
from seqlap.collocation import DEGREE
from seqlap.friction import CirclePatch, FrictionMap
from seqlap.guess import initial_guess
from seqlap.planner import Planner
from seqlap.sqp import linearise
from seqlap.sqp.backends import QPBackend, QPResult
from seqlap.sqp.solver import (
    ACCEPTABLE_F_PROGRESS,
    ACCEPTABLE_STALL_ITER,
    SQPOptions,
    SQPSolver,
)
from seqlap.track import Track

RADIUS_M, WIDTH_M = 40.0, 8.0


def _circle(n_points: int = 400) -> Track:
    theta = np.linspace(0.0, 2.0 * np.pi, n_points, endpoint=False)
    half = np.full(n_points, WIDTH_M / 2)
    x, y = RADIUS_M * np.cos(theta), RADIUS_M * np.sin(theta)
    return Track.from_points(x, y, half, half, ds_m=5.0, smoothing=0.0, name="circle")


@pytest.fixture(scope="module")
def circle():
    planner = Planner(_circle(), "devbot", 1.0, solver="sqp", fallback=False)
    return planner


def _steady_state(
    planner: Planner, start: np.ndarray, warm: bool = False
) -> tuple[float, np.ndarray]:
    """Lap time [s] and (x, u) of the steady state IPOPT finds from ``start``
    (physical units; ``warm``: without moving it off its bounds first): the
    model's dynamics at zero rate of change of every state, its path rows within
    their bounds, n within the track's bounds, time per metre minimised."""
    nlp, model = planner.nlp, planner.nlp.model
    # the lap time is the quadrature of sf at the collocation points: their curvature
    # (the spline's, 1e-5 off 1/R and off the grid points')
    kappa = float(np.mean(planner._params[:, 1 : DEGREE + 1]))
    # the fitted friction of each wheel on the inside edge (the Gaussian fit of the
    # constant map is 1.0019 there, not 1)
    n_in = nlp.n_hi_m[:, None]
    mu_wheel = nlp.wheel_mu(planner._params, n_in)[:, 0, :]
    assert np.ptp(mu_wheel) <= 1e-9
    scale = np.concatenate([model.x_scale, model.u_scale])
    xu = ca.SX.sym("xu", scale.size)  # scaled, as in the lap's NLP
    x, u = xu[:5] * scale[:5], xu[5:] * scale[5:]
    ones = ca.DM.ones(4)
    dxds, sf = model.dynamics(x, u, kappa, ones)
    g = ca.vertcat(dxds / model.x_scale, model.path(x, u, mu_wheel[0], ones))
    lbg = np.concatenate([np.zeros(5), model.path_rows.lower])
    ubg = np.concatenate([np.zeros(5), model.path_rows.upper])
    lbx = np.concatenate([model.x_lower, model.u_lower]) / scale
    ubx = np.concatenate([model.x_upper, model.u_upper]) / scale
    lbx[0], ubx[0] = np.array([np.max(nlp.n_lo_m), np.min(nlp.n_hi_m)]) / scale[0]
    opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.tol": 1e-12}
    if warm:  # start at ``start`` itself, not pushed into the interior of the bounds
        opts.update(
            {
                "ipopt.warm_start_init_point": "yes",
                "ipopt.mu_init": 1e-9,
                "ipopt.bound_push": 1e-12,
                "ipopt.bound_frac": 1e-12,
            }
        )
    solver = ca.nlpsol("steady", "ipopt", {"x": xu, "f": sf, "g": g}, opts)
    res = solver(x0=start / scale, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    assert solver.stats()["success"]
    return float(res["f"]) * planner.track.length_m, np.asarray(res["x"]).ravel() * scale


@pytest.fixture(scope="module")
def steady_laps(circle) -> list[float]:
    """Lap times [s] of the steady-state optima found from a grid of starts on the
    centre line (speeds and steering angles), distinct to 1e-6, best first."""
    laps: list[float] = []
    for v in (10.0, 15.0, 20.0):
        for delta in (0.02, 0.05, 0.08):
            start = np.r_[0.0, 0.0, v, 0.0, v / RADIUS_M, delta, 1000.0, 0.0, 0.0]
            lap = _steady_state(circle, start)[0]
            if all(abs(lap - other) > 1e-6 * lap for other in laps):
                laps.append(lap)
    return sorted(laps)


def _assert_steady(planner: Planner, w: np.ndarray, steady_laps: list[float]) -> None:
    """``w`` is a steady state on the inside edge, a local optimum of the
    independent steady-state NLP (started there, IPOPT stays put), and no slower
    than the steady states IPOPT finds from the grid of starts."""
    nlp = planner.nlp
    parts = nlp.unpack(w)
    v, n_m = parts["x"][:, 2], parts["x"][:, 0]
    assert np.ptp(v) <= 1e-6 * np.mean(v)
    assert np.all(np.abs(n_m - nlp.n_hi_m) <= 1e-6)  # left = inside
    lap_w = nlp.lap_time(w, planner._params)
    point = np.concatenate([parts["x"][0], parts["u"][0]])  # (x, u) at s = 0
    lap, xu = _steady_state(planner, point, warm=True)
    assert np.max(np.abs(xu[:5] - point[:5]) / np.maximum(1.0, np.abs(point[:5]))) <= 1e-6
    assert lap_w == pytest.approx(lap, rel=1e-6)
    assert lap_w <= steady_laps[0] * (1.0 + 1e-6)


def test_a_circle_is_kept_exact_without_smoothing() -> None:
    track = _circle()
    np.testing.assert_allclose(track.kappa_radpm, 1.0 / RADIUS_M, rtol=1e-4)
    np.testing.assert_allclose(np.hypot(track.x_m, track.y_m), RADIUS_M, atol=1e-6)
    assert track.length_m == pytest.approx(2.0 * np.pi * RADIUS_M, rel=1e-8)


def test_sqp_reaches_the_steady_state_from_an_indefinite_start(circle, steady_laps) -> None:
    assert len(steady_laps) >= 1
    solver = circle._solver
    params = circle._params
    w0 = initial_guess(circle.nlp, params)
    lin = solver.lin.evaluate(w0, params, np.zeros((circle.nlp.n_intervals, solver.lin.n_o)))
    # the lap time's Hessian in (n, v) alone is indefinite on a curve: every block is
    smallest = np.linalg.eigvalsh(lin.H_exact)[:, 0]
    assert np.all(smallest < -1e-4)
    sol = circle.solve()
    assert sol.status == "optimal"
    _assert_steady(circle, sol.w, steady_laps)
    ipopt = IpoptSolver(circle.nlp, compiled=False).solve(params, w0)
    assert ipopt.status == "optimal"
    assert circle.nlp.lap_time(ipopt.w, params) == pytest.approx(sol.lap_time_s, rel=1e-6)


def test_sqp_starts_from_an_infeasible_linearisation(circle, steady_laps) -> None:
    nlp, params = circle.nlp, circle._params
    start = nlp.blocks(initial_guess(nlp, params)).copy()
    v_cols = [2, *range(nlp.nx + nlp.nu + 2, nlp.n_blk, nlp.nx)]  # v at s_k and inside
    start[:, v_cols] *= 1.6  # far too fast for the circle
    records: list[dict] = []
    options = SQPOptions(radius_init=0.01, callback=records.append)
    res = SQPSolver(nlp, options).solve(params, start.ravel())
    # in a box of 0.01 the first linearisations cannot meet every row
    assert records[0]["elastic"] > 0 and records[1]["elastic"] > 0
    assert records[-1]["elastic"] == 0
    assert res.status == "optimal"
    assert max(nlp.violation(res.w, params)) <= 1e-6
    _assert_steady(circle, res.w, steady_laps)


def test_a_warm_start_begins_with_the_warm_radius_and_l1_weight(circle) -> None:
    nlp, params = circle.nlp, circle._params
    w0 = initial_guess(nlp, params)
    options = SQPOptions(radius_init=0.8, radius_warm=0.3, penalty_init=80.0, penalty_warm=7.0)
    cold_log: list[dict] = []
    cold = SQPSolver(nlp, replace(options, callback=cold_log.append)).solve(params, w0)
    assert cold.status == "optimal"
    warm_log: list[dict] = []
    # the guess with a plan's multipliers: a warm start
    warm = SQPSolver(nlp, replace(options, callback=warm_log.append)).solve(params, w0, cold.lam_g)
    assert warm.status == "optimal"
    assert cold_log[0]["radius"] == 0.8
    assert warm_log[0]["radius"] == 0.3
    # the cold weight is halved at once (the multipliers at the guess need far less),
    # the warm one is kept (it is above what the plan's multipliers need)
    assert cold_log[0]["penalty"] == 40.0
    assert warm_log[0]["penalty"] == 7.0


def test_a_time_limit_ends_the_solve_as_an_iteration_limit_does(circle) -> None:
    import time

    nlp, params = circle.nlp, circle._params
    w0 = initial_guess(nlp, params)
    full = SQPSolver(nlp, SQPOptions()).solve(params, w0)
    assert full.status == "optimal" and full.iterations > 3
    # no time at all: the limit is checked before the first QP
    none = SQPSolver(nlp, SQPOptions(max_time_s=0.0)).solve(params, w0)
    assert none.status == "max_iterations" and none.iterations == 0 and none.history == []
    # every iteration made to last at least 0.4 s (a slow callback): a limit of 1 s
    # stops the solve after at most three QPs on any machine
    records: list[dict] = []

    def slow(record: dict) -> None:
        records.append(record)
        time.sleep(0.4)

    res = SQPSolver(nlp, SQPOptions(max_time_s=1.0, callback=slow)).solve(params, w0)
    assert res.status == "max_iterations"
    assert 1 <= res.iterations <= 3 and len(records) == res.iterations
    assert res.solve_time_s >= 1.0
    assert res.kkt["dual"] > SQPOptions().tol_dual or res.kkt["primal"] > SQPOptions().tol_primal


def test_no_grip_across_the_width_is_infeasible_for_both_solvers(circle) -> None:
    spot = CirclePatch(x_m=RADIUS_M, y_m=0.0, radius_m=15.0, mu=0.0)  # 8 m wide track
    gripless = FrictionMap.constant(1.0).patched((spot,))
    for solver in ("sqp", "ipopt"):
        sol = Planner(circle.track, "devbot", gripless, solver=solver).solve()
        assert sol.status == "infeasible" and sol.iterations == 0
        assert "no friction across the whole width" in sol.summary()["reason"]
        assert "fallback_from" not in sol.stats
    # a mu = 0 spot the car can drive around is not refused
    edge = CirclePatch(x_m=RADIUS_M + 3.5, y_m=0.0, radius_m=2.0, mu=0.0)
    params, _ = circle.nlp.fit_friction(circle.track, FrictionMap.constant(1.0).patched((edge,)))
    assert circle.nlp.no_grip(params) == []


class _FailingBackend(QPBackend):
    name = "failing"

    def solve(self, qp, z0=None, y0=None) -> QPResult:
        zeros = np.zeros(qp.P.shape[0])
        return QPResult("max_iterations", zeros, np.zeros(qp.A.shape[0]), zeros, 1, 0.0)


def test_a_failing_qp_back_end_is_failed_not_infeasible(circle) -> None:
    solver = SQPSolver(circle.nlp, SQPOptions(max_iter=60))
    solver.backend = _FailingBackend()
    w0 = initial_guess(circle.nlp, circle._params)
    res = solver.solve(circle._params, w0)
    # the elastic QP is always feasible: a back end that never solves it says
    # nothing about the NLP
    assert res.status == "failed"
    assert all(h["note"] == "qp-max_iterations" for h in res.history)


def test_a_collapsed_trust_region_is_infeasible_only_if_the_step_vanished(circle) -> None:
    solver = circle._solver
    opt = solver.options
    kkt = {"primal": 1.0, "dual": 1.0, "compl": 1.0}
    tiny = 0.1 * opt.radius_min
    assert solver._final_status(kkt, tiny, False, 0.0) == "infeasible"
    # the trial points kept the (unbounded) local Newton step: no evidence
    assert solver._final_status(kkt, tiny, False, 0.5) == "failed"
    assert solver._final_status(kkt, tiny, True, 0.0) == "failed"  # the QP failed
    near = {"primal": 1e-7, "dual": 1e-5, "compl": 1e-5}
    assert solver._final_status(near, tiny, True, 0.5) == "acceptable"
    assert solver._final_status(kkt, 1.0, False, 0.0) == "max_iterations"


COLD_10 = {"penalty_init": 10.0}


def test_the_local_step_is_damped_to_the_trust_region() -> None:
    # the cold example at ds = 20 m: the collocation rows' Newton step overshoots
    # from the initial guess (measured: every trial point above the merit down to a
    # radius of 2e-9 when it is not damped, the l1 weights then at 1e9 and the QPs
    # failing; with the weights capped at 1e6 the undamped solve ends optimal after
    # 214 iterations, against 72 damped)
    # (at the l1 weights' first value of 10 it was measured with: from 100, the
    # default since stop 25, the damped solve crawls to its iteration limit here)
    track = Track.example(ds_m=20.0)
    damped = Planner(track, "devbot", 1.0, fallback=False, solver_options=COLD_10).solve()
    assert damped.status == "optimal"
    assert damped.max_violation <= 1e-6
    records: list[dict] = []
    undamped = Planner(
        track,
        "devbot",
        1.0,
        fallback=False,
        # without the rescue back end: with it, the undamped solve runs to its
        # iteration limit instead (measured: 150 iterations, 371 QPs rescued, 9 min)
        solver_options={
            **COLD_10,
            "damp_local_step": False,
            "qp_rescue": None,
            "callback": records.append,
        },
    ).solve()
    assert undamped.status != "optimal" or undamped.iterations >= 2 * damped.iterations
    assert max(r.get("local_step", 0.0) for r in records) > 1.0


@needs_shared
def test_a_coarse_grid_is_planned_by_the_fallback_where_the_sqp_stalls(shared_data) -> None:
    # README, Known limit 9: on handling_track at ds 12 m the SQP alone ends
    # `infeasible` (a local verdict; rounded_rectangle did too until stop 25's first
    # l1 weight made it `optimal`) while IPOPT solves it; the default planner must
    # still return IPOPT's optimal plan and say which solver failed first
    track = Track.from_csv(shared_data / "tracks" / "handling_track.csv", ds_m=12.0)
    alone = Planner(track, "devbot", 1.0, fallback=False).solve()
    planned = Planner(track, "devbot", 1.0).solve()
    assert planned.status == "optimal"
    if alone.status in ("optimal", "acceptable"):  # the limit fixed: no fallback needed
        assert planned.solver == "sqp" and planned.summary()["fallback_from"] is None
    else:
        first = planned.summary()["fallback_from"]
        assert planned.solver == "ipopt" and first["solver"] == "sqp"
        assert first["status"] == alone.status and first["iterations"] == alone.iterations
        ipopt = Planner(track, "devbot", 1.0, solver="ipopt").solve()
        assert planned.lap_time_s == pytest.approx(ipopt.lap_time_s, abs=1e-6)


def test_the_acceptable_stall_counts_iterations_without_progress() -> None:
    # within the acceptable levels, the count restarts whenever the largest KKT
    # error over its tolerance falls below ACCEPTABLE_PROGRESS of the last start's,
    # or the objective falls by more than ACCEPTABLE_F_PROGRESS (relative) below it
    fake = SimpleNamespace(options=SQPOptions())

    def kkt(compl: float, primal: float = 1e-12, dual: float = 1e-12) -> dict[str, float]:
        return {"primal": primal, "dual": dual, "compl": compl}

    stall = SQPSolver._acceptable_stall
    f = 40.0
    assert stall(fake, kkt(2e-4), f, 3, None) is None  # outside the acceptable levels
    near = stall(fake, kkt(1.5e-6), f, 4, None)
    assert near == (4, pytest.approx(1.5), f)
    # less than 10 % lower, the objective down by rounding noise: no progress
    assert stall(fake, kkt(1.4e-6), f - 1e-12, 5, near) == near
    assert stall(fake, kkt(1.3e-6), f, 6, near) == (6, pytest.approx(1.3), f)  # progress
    # the errors up, the objective still falling beyond the noise: progress
    lower = f * (1.0 - 10 * ACCEPTABLE_F_PROGRESS)
    assert stall(fake, kkt(3e-6), lower, 7, near) == (7, pytest.approx(3.0), lower)
    assert stall(fake, kkt(1.4e-6, primal=2e-5), f, 8, near) is None  # left the levels


def _generated_circuit(seed: int) -> Track:
    """Generated circuit ``seed`` of ``benchmarks/synthetic_circuits.py`` at ds 3 m."""
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "synthetic_circuits.py"
    spec = importlib.util.spec_from_file_location("synthetic_circuits", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return Track.from_points(*module.circuit(seed), ds_m=3.0, name=f"synthetic{seed}")


def test_a_solve_stalled_within_the_acceptable_levels_ends_acceptable(monkeypatch) -> None:
    # generated circuit 8 of benchmarks/synthetic_circuits.py, cold.  With rows of
    # multipliers down to 1e-7 in the augmentation (ACTIVE_LAM before stop 26), one
    # interval's drive force sits 1e-7 above its bound with a Lagrangian gradient of
    # -1.5e-6, a complementarity error just above tol_compl that no step reduces; the
    # trust region shrank on ratios of rounding noise until it collapsed, and the
    # solve ended acceptable after 63 iterations, 48 of them without progress.  The
    # stall rule ends it 15 iterations after its last progress; with the default
    # ACTIVE_LAM (1e-5) the solve reaches optimal.  (Since stop 27 the augmentation
    # releases that drive force by itself, so the test restores the old rule.)
    track = _generated_circuit(8)
    default = Planner(track, "devbot", 1.0, fallback=False).solve()
    assert default.status == "optimal" and default.iterations < 30
    monkeypatch.setattr(linearise, "ACTIVE_LAM", 1e-7)
    # and every variable within ACTIVE_BOUND of a bound held there, as before stop
    # 27 (a zero reduced gradient releases none)
    augmented = linearise.Linearizer._augmented

    def hold_all(self, *args, **kwargs):
        return augmented(self, *args[:-1], np.zeros_like(args[-1]), **kwargs)

    monkeypatch.setattr(linearise.Linearizer, "_augmented", hold_all)
    records: list[dict] = []
    sol = Planner(
        track, "devbot", 1.0, fallback=False, solver_options={"callback": records.append}
    ).solve()
    assert sol.status == "acceptable" and sol.max_violation <= 1e-5
    assert sol.lap_time_s == pytest.approx(default.lap_time_s, abs=1e-4)
    fake, near = SimpleNamespace(options=SQPOptions()), None
    for r in records:
        kkt = {"primal": r["inf_pr"], "dual": r["inf_du"], "compl": r["compl"]}
        near = SQPSolver._acceptable_stall(fake, kkt, r["objective"], r["iter"], near)
    assert near is not None
    assert sol.iterations - near[0] == ACCEPTABLE_STALL_ITER


def test_a_variable_that_would_leave_its_bound_is_not_held_by_the_augmentation() -> None:
    # generated circuit 9, cold.  Near the end one interval's drive force sat 7e-10
    # above its lower bound (within ACTIVE_BOUND) with a reduced Lagrangian gradient
    # of -1.05e-6: the step was to release it, but the augmentation counted it as
    # at its bound (rho on its diagonal) and held it, the complementarity error
    # stuck just above tol_compl, and the solve ended acceptable after 25
    # iterations.  Released, it reaches optimal.
    sol = Planner(_generated_circuit(9), "devbot", 1.0, fallback=False).solve()
    assert sol.status == "optimal" and sol.iterations < 25
    assert sol.max_violation <= 1e-6
