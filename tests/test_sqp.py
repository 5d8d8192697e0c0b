"""The SQP on the example lap at a coarse grid: matches IPOPT's lap time, and a warm
replan onto a patched friction map converges superlinearly."""

from __future__ import annotations

import numpy as np
import pytest

from reference.ipopt import IpoptSolver
from seqlap.collocation import build_nlp
from seqlap.friction import (
    CirclePatch,
    FrictionBasis,
    FrictionMap,
    ScalePatch,
    fit_wheel_friction,
)
from seqlap.guess import initial_guess
from seqlap.model import build_model
from seqlap.sqp.active_set import ActiveSetQP
from seqlap.sqp.backends import REFINE
from seqlap.sqp.solver import (
    INFEASIBLE_PROGRESS,
    INFEASIBLE_STALL_ITER,
    STEADY_GROW,
    SQPOptions,
    SQPSolver,
    infeasible_crawl,
    next_radius,
)
from seqlap.track import Track
from seqlap.vehicle import load_vehicle

DS_M = 10.0


@pytest.fixture(scope="module")
def setup():
    track = Track.example(ds_m=DS_M)
    veh = load_vehicle("devbot")
    nlp = build_nlp(track, build_model(veh, "double_track"))

    def params_for(fmap):
        fit = fit_wheel_friction(
            track, veh, fmap, FrictionBasis(), n_lo_m=nlp.n_lo_m, n_hi_m=nlp.n_hi_m
        )
        return nlp.parameters(fit)

    base = FrictionMap.constant(1.0)
    params0 = params_for(base)
    ipopt = IpoptSolver(nlp, compiled=False)
    ref0 = ipopt.solve(params0, initial_guess(nlp, params0))
    assert ref0.status == "optimal"
    k = len(track.s_m) // 3
    patch = CirclePatch(x_m=float(track.x_m[k]), y_m=float(track.y_m[k]), radius_m=20.0, mu=0.7)
    params1 = params_for(base.patched((patch,)))
    ref1 = ipopt.solve(params1, ref0.w, ref0.lam_g)
    assert ref1.status == "optimal"
    return nlp, ipopt, params0, ref0, params1, ref1


def _sqp(nlp, **kw):
    return SQPSolver(nlp, SQPOptions(qp="clarabel", **kw))


def test_warm_replan_converges_superlinearly_to_ipopt(setup) -> None:
    nlp, _, _, ref0, params1, ref1 = setup
    res = _sqp(nlp, max_iter=25).solve(params1, ref0.w, ref0.lam_g)
    assert res.status == "optimal"
    # clipping the reduced blocks needed ~50 iterations here (linear, rate ~0.8)
    assert res.iterations <= 15
    # IPOPT warm-started from the same point lands in a slightly worse local optimum
    # (0.015 s at ds = 10 m); the SQP's must be no worse and close
    lap, lap_ref = nlp.lap_time(res.w, params1), nlp.lap_time(ref1.w, params1)
    assert lap <= lap_ref + 2e-3
    assert abs(lap - lap_ref) < 0.05
    assert max(nlp.violation(res.w, params1)) < 1e-6
    # the last accepted steps use the augmented (exact) reduced Hessian
    assert any(h["rho"] > 0 for h in res.history[-3:])
    # every QP went through the active-set layer, and near the solution it solved
    # them from the last active set without the back end
    layer = res.qp_layer
    assert layer["warm"] + layer["rounds"] + layer["local"] + layer["inner"] >= res.iterations
    assert layer["warm"] + layer["rounds"] >= 1


def test_qp_pattern_is_fixed_with_coupling(setup) -> None:
    nlp, _, params0, ref0, _, _ = setup
    sqp = _sqp(nlp, max_iter=0)
    st = sqp.structure
    lam_o = ref0.lam_g.reshape(nlp.n_intervals, -1)[:, sqp.lin.oth_r]
    lin = sqp.lin.evaluate(ref0.w, params0, lam_o)
    n, na = nlp.n_intervals, sqp.lin.na
    z = np.zeros(st.n_d)
    qp_a = st.build(lin.H, z, lin.J_o, lin.g_o, z - 1, z + 1, 10.0, lin.C)
    qp_b = st.build(lin.H, z, lin.J_o, lin.g_o, z - 1, z + 1, 10.0, None)
    assert np.array_equal(qp_a.P.indices, qp_b.P.indices)
    assert np.array_equal(qp_a.P.indptr, qp_b.P.indptr)
    if lin.C is not None:
        # the wrap-around coupling (N-1, 0) is stored in the upper triangle, transposed
        P = qp_a.P.toarray()
        P = P + P.T - np.diag(np.diag(P))
        blk = P[(n - 1) * na : n * na, 0:na]
        assert np.allclose(blk, lin.C[-1] + sqp.Q_aa.toarray()[(n - 1) * na : n * na, 0:na])
        assert np.linalg.eigvalsh(P[: st.n_d, : st.n_d])[0] > 0.0


def test_objective_step_rule(setup) -> None:
    """A merit-rejected step is taken only when nearly feasible and the objective
    falls as the model predicts."""
    nlp, _, params0, ref0, _, _ = setup
    sqp = _sqp(nlp, max_iter=0)
    f0, g = sqp._values_at(ref0.w, params0)
    kkt = {"primal": 0.0}
    assert sqp._objective_step(f0, f0 - 1e-3, g, 1e-2, kkt)
    assert not sqp._objective_step(f0, f0 + 1e-6, g, 1e-2, kkt)  # objective rose
    assert not sqp._objective_step(f0, f0 - 1e-3, g, -1e-2, kkt)  # no predicted decrease
    g_bad = g.copy()
    g_bad[3, 0] += 10 * sqp.options.max_violation_f_step  # a collocation row (equality)
    assert not sqp._objective_step(f0, f0 - 1e-3, g_bad, 1e-2, kkt)
    off = _sqp(nlp, max_iter=0, max_violation_f_step=0.0)
    assert not off._objective_step(f0, f0 - 1e-3, g, 1e-2, kkt)


def test_lagrangian_step_rule(setup) -> None:
    """A step that the merit and the objective rule reject is taken when the
    Lagrangian with the QP's multipliers falls: a row's violation counts with its
    multiplier's sign, and no row may be violated beyond the cap."""
    nlp, _, params0, ref0, _, _ = setup
    sqp = _sqp(nlp, max_iter=0)
    lin_ = sqp.lin
    lam_o = ref0.lam_g.reshape(nlp.n_intervals, nlp.n_g_stage)[:, lin_.oth_r]
    lin = lin_.evaluate(ref0.w, params0, lam_o)
    y, kkt, pred_f = lam_o.ravel(), {"primal": 0.0}, 1e-5
    # the equality row (continuity) of the other rows with the largest multiplier
    k, j = np.unravel_index(np.argmax(np.where(lin_.eq_o, np.abs(lam_o), 0.0)), lam_o.shape)
    row, lam, delta = lin_.oth_r[j], lam_o[k, j], 1e-3
    assert abs(lam) * delta > 100 * pred_f
    g_t = lin.g.copy()
    g_t[k, row] -= np.sign(lam) * delta  # lam * (g - bound) = -|lam| delta
    f_up = lin.f + 0.5 * abs(lam) * delta  # the objective rises by half of that
    assert not sqp._objective_step(lin.f, f_up, g_t, pred_f, kkt)
    assert sqp._lagrangian_step(lin, y, f_up, g_t, pred_f, kkt)
    # the same violation with the other sign raises the Lagrangian
    g_w = lin.g.copy()
    g_w[k, row] += np.sign(lam) * delta
    assert not sqp._lagrangian_step(lin, y, f_up, g_w, pred_f, kkt)
    # the trial point may violate a row beyond max_violation_f_step (the f-step's
    # cap), up to max_violation_l_step, not further
    opt = sqp.options
    assert opt.max_violation_l_step > 2 * opt.max_violation_f_step
    mid = 0.5 * (opt.max_violation_f_step + opt.max_violation_l_step)
    g_mid = lin.g.copy()
    g_mid[k, row] -= np.sign(lam) * mid
    f_mid = lin.f + 0.5 * abs(lam) * mid
    assert not sqp._objective_step(lin.f, lin.f - pred_f, g_mid, pred_f, kkt)
    assert sqp._lagrangian_step(lin, y, f_mid, g_mid, pred_f, kkt)
    # a violation beyond max_violation_l_step; no predicted decrease; switched off
    g_big = lin.g.copy()
    g_big[k, row] -= np.sign(lam) * 2 * opt.max_violation_l_step
    assert not sqp._lagrangian_step(lin, y, f_up, g_big, pred_f, kkt)
    tight = _sqp(nlp, max_iter=0, max_violation_l_step=opt.max_violation_f_step)
    assert not tight._lagrangian_step(lin, y, f_mid, g_mid, pred_f, kkt)
    assert not sqp._lagrangian_step(lin, y, f_up, g_t, -pred_f, kkt)
    # only near a feasible point: not from an iterate that violates a row by more
    assert not sqp._lagrangian_step(lin, y, f_up, g_t, pred_f, {"primal": 1.0})
    off = _sqp(nlp, max_iter=0, lagrangian_step=False)
    assert not off._lagrangian_step(lin, y, f_up, g_t, pred_f, kkt)


def test_lagrangian_steps_end_the_crawl_of_a_global_scale() -> None:
    """mu x 0.9 everywhere, replanned from the plan of mu = 1 (single track, ds 6 m):
    without the l-step, trust-region steps rescued by second-order corrections
    crawl (57 iterations, measured); with it the replan reaches the same lap in
    far fewer."""
    track = Track.example(ds_m=6.0)
    nlp = build_nlp(track, build_model(load_vehicle("devbot"), "single_track"))
    base = FrictionMap.constant(1.0)
    p0 = nlp.fit_friction(track, base, FrictionBasis())[0]
    plan = SQPSolver(nlp, SQPOptions()).solve(p0, initial_guess(nlp, p0))
    assert plan.status == "optimal"
    p1 = nlp.fit_friction(track, base.patched([ScalePatch(0.9)]), FrictionBasis())[0]
    on = SQPSolver(nlp, SQPOptions()).solve(p1, plan.w, plan.lam_g)
    off = SQPSolver(nlp, SQPOptions(lagrangian_step=False)).solve(p1, plan.w, plan.lam_g)
    assert on.status == off.status == "optimal"
    assert any(h["note"] == "l-step" for h in on.history)
    assert not any(h["note"] == "l-step" for h in off.history)
    assert on.iterations < 0.75 * off.iterations
    assert nlp.lap_time(on.w, p1) == pytest.approx(nlp.lap_time(off.w, p1), abs=1e-6)


def test_per_row_penalty_weights_reach_the_same_replan(setup) -> None:
    """With one l1 weight per kind of row (the default) the replan converges to the
    same lap as with one weight for all rows."""
    nlp, _, _, ref0, params1, _ = setup
    common = _sqp(nlp, max_iter=40, penalty_per_row=False).solve(params1, ref0.w, ref0.lam_g)
    per_row = _sqp(nlp, max_iter=40, penalty_per_row=True).solve(params1, ref0.w, ref0.lam_g)
    assert common.status == per_row.status == "optimal"
    assert nlp.lap_time(per_row.w, params1) == pytest.approx(
        nlp.lap_time(common.w, params1), abs=1e-4
    )
    assert max(nlp.violation(per_row.w, params1)) < 1e-6


def test_penalty_weights_follow_each_kind_of_row(setup) -> None:
    nlp = setup[0]
    for per_row in (True, False):
        solver = _sqp(nlp, penalty_per_row=per_row)
        lin = solver.lin
        kind = lin.oth_r[0]
        lam_o = np.zeros((nlp.n_intervals, lin.n_o))
        lam_o[3, 0] = -4.0  # one row of the first kind of other row, on one interval
        nu0 = np.full(nlp.n_g_stage, 10.0)
        nu0[kind] = 5.0
        nu = solver._penalty(nu0, lam_o, np.zeros((1, lin.nl)))
        assert nu[kind] == 9.0  # grown to 2 |lam| + 1
        others = np.delete(nu, kind)
        # per row, the others come down towards their own need (2*0 + 1 < 10/4:
        # halved); with one weight they all keep what the largest multiplier needs
        np.testing.assert_array_equal(others, 5.0 if per_row else 10.0)


def test_careful_active_set_rounds_save_back_end_calls(setup) -> None:
    """A replan whose active-set rounds diverge when a round's changes are all applied
    at once: going back a round and applying one change per interval verifies the
    QPs without the back end more often, and the iterates do not change (every QP
    solution returned is exact on its active set)."""
    nlp, _, _, ref0, _, _ = setup
    track = Track.example(ds_m=DS_M)
    veh = load_vehicle("devbot")
    k = 6
    patch = CirclePatch(x_m=float(track.x_m[k]), y_m=float(track.y_m[k]), radius_m=25.0, mu=0.6)
    fit = fit_wheel_friction(
        track, veh, FrictionMap.constant(1.0).patched((patch,)), FrictionBasis(),
        n_lo_m=nlp.n_lo_m, n_hi_m=nlp.n_hi_m,
    )  # fmt: skip
    params = nlp.parameters(fit)
    runs = {}
    for careful in (True, False):
        solver = SQPSolver(nlp, SQPOptions(qp="piqp"))
        solver.backend = ActiveSetQP(solver.backend.inner, careful=careful)
        runs[careful] = solver.solve(params, ref0.w, ref0.lam_g)
    on, off = runs[True], runs[False]
    assert on.status == off.status == "optimal"
    assert on.iterations == off.iterations
    assert on.objective == pytest.approx(off.objective, rel=1e-9)
    assert on.qp_layer["careful"] >= 1 and off.qp_layer["careful"] == 0
    assert on.qp_layer["inner"] < off.qp_layer["inner"]


def test_piqp_refinement_retry_on_the_whole_qps_only(setup):
    # the whole-QP back end retries a stalled QP with refinement; the local QPs'
    # back ends do not (their results are verified on the whole QP), unless the
    # user sets refinement, which both then keep
    nlp = setup[0]
    solver = SQPSolver(nlp, SQPOptions(qp="piqp"))
    assert solver.backend.inner.first._may_refine
    assert not solver.backend.local()._may_refine
    # the counters of every layer down the chain reach SQPResult.qp_layer
    assert {"warm", "local", "inner", "rescued", "refined"} <= set(solver._layer_stats())
    bare = SQPSolver(nlp, SQPOptions(qp="piqp", active_set=False, qp_rescue=None))
    assert bare._layer_stats() == {"refined": 0}
    user = SQPSolver(nlp, SQPOptions(qp="piqp", qp_settings={REFINE: True}))
    for backend in (user.backend.inner.first, user.backend.local()):
        assert backend.settings[REFINE] is True and not backend._may_refine


def test_the_radius_grows_after_steady_middling_steps_at_it():
    lo, hi = 1e-9, 10.0
    # a ratio of 0.3 at the radius leaves it, until the STEADY_GROW-th in a row
    radius, steady = 0.01, 0
    for k in range(1, STEADY_GROW):
        radius, steady = next_radius(radius, 0.01, 0.3, False, steady, lo, hi)
        assert radius == 0.01 and steady == k
    radius, steady = next_radius(radius, 0.01, 0.3, False, steady, lo, hi)
    assert radius == 0.02 and steady == 0
    # a middling step inside the radius, or a bad one, breaks the run
    _, steady = next_radius(0.01, 0.01, 0.3, False, 0, lo, hi)
    assert next_radius(0.01, 0.005, 0.3, False, steady, lo, hi) == (0.01, 0)
    assert next_radius(0.01, 0.01, 0.1, False, STEADY_GROW - 1, lo, hi) == (0.005, 0)
    # the usual rules: a good step at the radius doubles it, an f-step too
    assert next_radius(0.01, 0.01, 0.9, False, 0, lo, hi) == (0.02, 0)
    assert next_radius(0.01, 0.01, -5.0, True, 2, lo, hi) == (0.02, 0)
    assert next_radius(8.0, 8.0, 0.9, False, 0, lo, hi) == (hi, 0)


def test_a_violation_that_crawls_with_rows_left_elastic_is_reported():
    tol = 1e-6

    def run(violations, elastic):
        """Iterations at which infeasible_crawl reports a crawl."""
        stall, hits = None, []
        for it, (v, e) in enumerate(zip(violations, elastic, strict=True)):
            stall, crawled = infeasible_crawl(stall, it, v, e, tol)
            if crawled:
                hits.append(it)
        return hits

    n = 2 * INFEASIBLE_STALL_ITER + 2
    slow = [0.134 * (1.0 - 0.002 * k) for k in range(n)]  # 0.2 % per iteration
    # reported after INFEASIBLE_STALL_ITER iterations, then the count starts again
    first = INFEASIBLE_STALL_ITER
    assert run(slow, [1] * n) == [first, 2 * first + 1]
    # a violation that keeps falling by more than 1 - INFEASIBLE_PROGRESS is progress
    fast = [0.134 * (INFEASIBLE_PROGRESS - 0.01) ** k for k in range(n)]
    assert run(fast, [1] * n) == []
    # no elastic rows (the linearisation can be met), or a violation within the
    # acceptable level, restart the count
    assert run(slow, [1, 0] * (n // 2)) == []
    assert run([tol / 2] * n, [1] * n) == []


def test_near_feasibility_the_augmentation_tries_larger_shifts_in_turn(setup) -> None:
    from seqlap.sqp.linearise import NEAR_STEPS

    nlp = setup[0]
    lin = _sqp(nlp).lin
    n, na, n_o = nlp.n_intervals, lin.na, lin.n_o
    nb = nlp.n_blk
    lb = nlp.lbw.reshape(n, nb)[:, lin.a_v]
    ub = nlp.ubw.reshape(n, nb)[:, lin.a_v]
    y = np.where(np.isfinite(lb) & np.isfinite(ub), 0.5 * (lb + ub), 0.0)  # no bound held
    # curvature -c in every reduced variable, no row or bound active: no rho helps, a
    # shift of 1e-4 or 1e-2 leaves it indefinite; near feasibility the smallest of
    # NEAR_STEPS' shifts that exceeds c is used (a larger one slows the convergence)
    shifts = [shift for _, shift in NEAR_STEPS]
    assert shifts == sorted(shifts) and len(shifts) > 1
    for c, step in ((0.02, NEAR_STEPS[0]), (0.05, NEAR_STEPS[1])):
        H = np.repeat(-c * np.eye(na)[None], n, axis=0)
        args = (H, np.zeros((n, na)), np.zeros((n, n_o, na)), np.zeros((n, n_o)))
        rest = (np.zeros((n, n_o)), y, lb, ub, np.zeros((n, na)))
        lin._aug_first = 0
        _, C, _, rho, n_neg, _ = lin._augmented(*args, *rest)
        assert C is None and rho == 0.0 and n_neg == -1  # clipped
        lin._aug_first = 0
        Hd, C, _, rho, n_neg, _ = lin._augmented(*args, *rest, near=True)
        factor, shift = step
        assert C is not None and n_neg == 0 and rho == factor * lin.rho
        # the shift on every diagonal (rho adds its J'J on the continuity rows' columns)
        assert np.isclose(Hd[:, range(na), range(na)].min(), -c + shift)


def test_a_bound_the_qp_leaves_is_not_held_by_the_augmentation(setup) -> None:
    """rho on the diagonal of a variable at its bound vanishes while the QP keeps it
    there; once the QP's step leaves the bound it holds the step back (rho*d against
    the gradient), so the QP is solved again without it (where the Hessian stays
    positive definite)."""
    from types import SimpleNamespace

    nlp = setup[0]
    sqp = _sqp(nlp)
    lin = sqp.lin
    n, na, n_o = nlp.n_intervals, lin.na, lin.n_o
    nb = nlp.n_blk
    lb = nlp.lbw.reshape(n, nb)[:, lin.a_v]
    ub = nlp.ubw.reshape(n, nb)[:, lin.a_v]
    y = np.where(np.isfinite(lb) & np.isfinite(ub), 0.5 * (lb + ub), 0.0)
    j = int(np.flatnonzero(np.isfinite(ub[0]))[0])
    y[3, j] = ub[3, j]  # one variable at its upper bound, its gradient into it
    g_red = np.zeros((n, na))
    g_red[3, j] = -1.0
    H = np.repeat(np.eye(na)[None], n, axis=0)
    args = (H, np.zeros((n, na)), np.zeros((n, n_o, na)), np.zeros((n, n_o)))
    lin._aug_first = 0
    Hd, C, _, rho, _, aug = lin._augmented(*args, np.zeros((n, n_o)), y, lb, ub, g_red)
    assert rho > 0 and aug[4][3, j] and aug[4].sum() == 1
    assert np.isclose(Hd[3, j, j] - Hd[2, j, j], rho)  # held: rho on its diagonal
    fake = SimpleNamespace(H=Hd, C=C, rho=rho, aug=aug, violation=np.zeros(1))
    d = np.zeros((n, na))
    assert sqp._without_released_bounds(fake, SimpleNamespace(z=d.ravel())) is None
    d[3, j] = -1e-3  # the QP's step leaves the bound
    H2, count = sqp._without_released_bounds(fake, SimpleNamespace(z=d.ravel()))
    assert count == 1 and np.isclose(H2[3, j, j], Hd[2, j, j])
    assert np.array_equal(
        np.delete(H2.reshape(n, -1), 3, axis=0), np.delete(Hd.reshape(n, -1), 3, axis=0)
    )
    # where the variable's own curvature is negative, rho is what keeps the QP convex
    Hn = Hd.copy()
    Hn[3, j, j] = rho - 0.5
    fake_n = SimpleNamespace(H=Hn, C=C, rho=rho, aug=aug, violation=np.zeros(1))
    assert sqp._without_released_bounds(fake_n, SimpleNamespace(z=d.ravel())) is None
    # far from feasibility the term stays (measured: the windows' iterations mixed)
    far = SimpleNamespace(H=Hd, C=C, rho=rho, aug=aug, violation=np.ones(1))
    assert sqp._without_released_bounds(far, SimpleNamespace(z=d.ravel())) is None


def test_the_solve_runs_with_one_blas_thread_and_restores_the_setting(setup) -> None:
    from threadpoolctl import threadpool_info

    nlp, _, _, ref0, params1, _ = setup

    def blas_threads() -> set[int]:
        return {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}

    before = blas_threads()
    seen: list[set[int]] = []
    res = _sqp(nlp, max_iter=2, callback=lambda record: seen.append(blas_threads())).solve(
        params1, ref0.w, ref0.lam_g
    )
    assert res.iterations >= 1 and seen and all(s == {1} for s in seen)
    assert blas_threads() == before
    seen.clear()
    _sqp(nlp, max_iter=1, blas_threads=None, callback=lambda r: seen.append(blas_threads())).solve(
        params1, ref0.w, ref0.lam_g
    )
    assert seen and all(s == before for s in seen)
