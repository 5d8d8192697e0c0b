"""Collocation transcription: exactness, layout, derivatives and refused options."""

from __future__ import annotations

import numpy as np
import pytest

from seqlap.collocation import DEGREE, build_nlp, legendre_coefficients
from seqlap.errors import InputError
from seqlap.friction import CirclePatch, FrictionBasis, FrictionMap
from seqlap.guess import initial_guess
from seqlap.model import build_model
from seqlap.planner import Planner
from seqlap.track import Track
from seqlap.vehicle import load_vehicle


@pytest.fixture(scope="module")
def coarse():
    track = Track.example(ds_m=20.0)
    veh = load_vehicle("devbot")
    nlp = build_nlp(track, build_model(veh, "double_track"))
    return track, nlp, nlp.fit_friction(track, FrictionMap.constant(1.0))[0]


@pytest.mark.parametrize("degree", range(2 * DEGREE))
def test_quadrature_is_exact_to_degree_2d_minus_1(degree: int) -> None:
    tau, _C, _D, B = legendre_coefficients()
    # B integrates over [0, 1] with the nodes tau_1..tau_d (B[0] = 0 for Legendre)
    assert abs(B[0]) < 1e-12
    assert float(B[1:] @ tau[1:] ** degree) == pytest.approx(1.0 / (degree + 1), abs=1e-12)


def test_collocation_polynomial_reproduces_cubics() -> None:
    tau, C, D, _B = legendre_coefficients()
    p = np.poly1d([0.7, -1.2, 0.3, 2.0])  # degree d = 3: represented exactly
    values = p(tau)
    np.testing.assert_allclose(values @ C, np.polyder(p)(tau), atol=1e-12)
    assert float(values @ D) == pytest.approx(p(1.0), abs=1e-12)


def test_linear_ode_solved_to_collocation_accuracy() -> None:
    """x' = -x on [0, 1] with one interval: the Gauss collocation value at the end
    matches exp(-1) to the method's order 2d (error below 1e-5)."""
    _tau, C, D, _B = legendre_coefficients()
    d = DEGREE
    # unknowns x_1..x_d at tau_1..tau_d with x_0 = 1: sum_r C[r, j] x_r = -x_j
    A = C[1:, 1:].T + np.eye(d)
    rhs = -C[0, 1:] * 1.0
    xc = np.linalg.solve(A, rhs)
    x_end = D[0] * 1.0 + D[1:] @ xc
    assert x_end == pytest.approx(np.exp(-1.0), abs=1e-5)


def test_pack_unpack_round_trip(coarse) -> None:
    _, nlp, _ = coarse
    rng = np.random.default_rng(1)
    n = nlp.n_intervals
    x = rng.standard_normal((n, nlp.nx))
    u = rng.standard_normal((n, nlp.nu))
    xc = rng.standard_normal((n, DEGREE, nlp.nx))
    parts = nlp.unpack(nlp.pack(x, u, xc))
    np.testing.assert_allclose(parts["x"], x)
    np.testing.assert_allclose(parts["u"], u)
    np.testing.assert_allclose(parts["xc"], xc)
    np.testing.assert_allclose(parts["v"], x[:, 2])


def test_stage_derivatives_match_casadi(coarse) -> None:
    import casadi as ca

    _, nlp, params = coarse
    p = nlp.flat_parameters(params)
    w = initial_guess(nlp, params)
    funs = nlp.derivative_functions()
    sym = nlp.symbolic()
    lam = np.random.default_rng(2).standard_normal(sym["g"].shape[0])
    jac = ca.Function("j", [sym["x"], sym["p"]], [ca.jacobian(sym["g"], sym["x"])])(w, p)
    lf = ca.MX.sym("lf")
    lg = ca.MX.sym("lg", sym["g"].shape[0])
    lag = lf * sym["f"] + ca.dot(lg, sym["g"])
    hess = ca.Function("h", [sym["x"], sym["p"], lf, lg], [ca.triu(ca.hessian(lag, sym["x"])[0])])
    assert float(ca.norm_inf(funs["jac_g"](w, p)[1] - jac)) < 1e-9
    h_ref = hess(w, p, 0.5, lam)
    assert float(ca.norm_inf(funs["hess_lag"](w, p, 0.5, lam) - h_ref)) < 1e-8 * (
        1.0 + float(ca.norm_inf(h_ref))
    )
    g_ref = nlp.functions()["g"](w, p)
    assert float(ca.norm_inf(funs["g"](w, p) - g_ref)) < 1e-12


def test_guess_respects_bounds_and_rate_limits(coarse) -> None:
    _, nlp, params = coarse
    w = initial_guess(nlp, params)
    assert np.all(w >= nlp.lbw - 1e-12) and np.all(w <= nlp.ubw + 1e-12)
    g = np.asarray(nlp.functions()["g"](w, nlp.flat_parameters(params))).reshape(
        nlp.n_intervals, -1
    )
    rate = [i for i, name in enumerate(nlp.row_names) if name.startswith("rate_")]
    lo = nlp.lbg.reshape(nlp.n_intervals, -1)[:, rate]
    hi = nlp.ubg.reshape(nlp.n_intervals, -1)[:, rate]
    assert np.all(g[:, rate] >= lo - 1e-9) and np.all(g[:, rate] <= hi + 1e-9)


def test_bad_options_are_refused() -> None:
    track = Track.example(ds_m=20.0)
    with pytest.raises(InputError, match="unknown model"):
        Planner(track, "devbot", model="quad_track", solver="ipopt")
    with pytest.raises(InputError, match=r"friction coefficient mu = -0\.5"):
        Planner(track, "devbot", -0.5, solver="ipopt")
    with pytest.raises(InputError, match="too large"):
        Track.example(ds_m=100.0)
    small = Track.example(ds_m=60.0)  # 21 grid points: accepted by the track
    veh = load_vehicle("devbot")
    nlp = build_nlp(small, build_model(veh, "single_track"))
    assert nlp.n_intervals == small.n_points


def test_tyre_friction_modes_agree_on_a_uniform_map_and_differ_on_a_spot(coarse) -> None:
    track, _, _ = coarse
    veh = load_vehicle("devbot")
    model = build_model(veh, "double_track")
    basis = FrictionBasis(kind="linear")
    nlps = {m: build_nlp(track, model, "linear", tyre_friction=m) for m in ("reference", "wheel")}
    ref = nlps["reference"]

    def rows(nlp, friction):
        params = nlp.fit_friction(track, friction, basis)[0]
        w = initial_guess(nlp, params)
        w = w + 0.01 * np.random.default_rng(0).standard_normal(w.size)  # off the line
        return np.asarray(nlp.functions()["g"](w, nlp.flat_parameters(params))).ravel()

    uniform = FrictionMap.constant(0.8)
    np.testing.assert_allclose(rows(nlps["wheel"], uniform), rows(ref, uniform), atol=1e-9)
    # a spot beside the reference line: off the line the two modes see other grip
    k = track.n_points // 2
    x0 = float(track.x_m[k] + 3.0 * track.normal_left[k, 0])
    y0 = float(track.y_m[k] + 3.0 * track.normal_left[k, 1])
    spot = FrictionMap.constant(1.0).patched((CirclePatch(x0, y0, 2.5, 0.3),))
    assert np.max(np.abs(rows(nlps["wheel"], spot) - rows(ref, spot))) > 1e-6
    with pytest.raises(InputError, match="tyre friction"):
        build_nlp(track, model, tyre_friction="sideways")


def test_one_evaluation_gives_objective_rows_times_and_violation(coarse) -> None:
    _, nlp, params = coarse
    w = initial_guess(nlp, params)
    w[3] = nlp.ubw[3] + 0.25  # a bound violated by 0.25
    fun, p = nlp.functions(), nlp.flat_parameters(params)
    at_w = nlp.evaluate(w, params)
    g = np.asarray(fun["g"](w, p)).ravel()
    np.testing.assert_array_equal(at_w["g"], g)
    np.testing.assert_array_equal(at_w["dt"], np.asarray(fun["dt"](w, p)).ravel())
    # the same sums in another order (the objective's regularisation by scipy)
    assert at_w["f"] == pytest.approx(float(fun["f"](w, p)), rel=1e-14)
    assert at_w["lap_time"] == pytest.approx(nlp.lap_time(w, params), rel=1e-14)
    row_viol = float(np.max(np.maximum(np.maximum(nlp.lbg - g, g - nlp.ubg), 0.0)))
    assert at_w["violation"] == pytest.approx((row_viol, 0.25))
    assert nlp.violation(w, params) == at_w["violation"]
