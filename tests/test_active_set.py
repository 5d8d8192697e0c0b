"""The active-set warm start of the SQP's elastic QP finds the back end's solution.

QPs come from :class:`seqlap.sqp.qp.QPStructure` with random positive definite
blocks, equality, one-sided and two-sided rows coupled to the next interval, and a
trust-region box, so that some rows are active, some elastic and some variables at
the box.  The active-set solve must agree with Clarabel's, and a slightly changed
QP must be solved from the remembered active set without the back end.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from seqlap.sqp.active_set import ActiveSetQP, _best_changes
from seqlap.sqp.backends import make_backend
from seqlap.sqp.qp import QPStructure, sym_matvec

N, NA, NO = 40, 5, 6


def _structure():
    lo = np.array([0.0, 0.0, -np.inf, -1.0, 0.0, -np.inf])
    hi = np.array([0.0, np.inf, 1.0, 1.0, 0.0, 0.5])  # rows 0 and 4 equalities
    J_next = np.zeros((NO, 2))
    J_next[0, 0] = J_next[4, 1] = -1.0  # "continuity" into the next interval
    Q = sp.identity(N * NA, format="csc") * 1e-3
    return QPStructure(N, NA, NO, lo, hi, J_next, np.array([0, 1]), Q, coupled=True)


def _data(rng, scale=1.0):
    G = rng.standard_normal((N, NA, NA))
    H = G @ G.transpose(0, 2, 1) + 0.5 * np.eye(NA)
    C = 0.05 * rng.standard_normal((N, NA, NA))
    q = scale * rng.standard_normal(N * NA)
    J = rng.standard_normal((N, NO, NA))
    g = scale * rng.standard_normal((N, NO))
    return H, C, q, J, g


def _objective(qp, z):
    return 0.5 * z @ sym_matvec(qp.P, z) + qp.c @ z


def _count_calls(asq: ActiveSetQP) -> tuple[list[int], list[int]]:
    """Instrument ``asq`` (its layout built): the list that grows by one per KKT
    solve, and the list of how many KKT solves had run at each inner back-end call."""
    solves: list[int] = []
    at_inner: list[int] = []
    layout_solve, inner_solve = asq._layout.solve, asq.inner.solve

    def counted(*args, **kwargs):
        solves.append(1)
        return layout_solve(*args, **kwargs)

    def inner(*args, **kwargs):
        at_inner.append(len(solves))
        return inner_solve(*args, **kwargs)

    asq._layout.solve, asq.inner.solve = counted, inner
    return solves, at_inner


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_active_set_matches_clarabel_and_warm_starts(seed) -> None:
    rng = np.random.default_rng(seed)
    st = _structure()
    H, C, q, J, g = _data(rng)
    box = np.full(N * NA, 0.8)
    qp = st.build(H, q, J, g, -box, box, 5.0, C)
    ref = make_backend("clarabel", {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10})
    asq = ActiveSetQP(make_backend("clarabel", None))
    r0 = ref.solve(qp)
    a0 = asq.solve(qp)
    assert r0.status == a0.status == "solved"
    # the instance has active rows, elastic rows and variables at the box
    assert np.sum(a0.z[st.n_d :] > 1e-6) > 0
    assert np.sum(np.isclose(np.abs(a0.z[: st.n_d]), 0.8)) > 0
    assert abs(_objective(qp, a0.z) - _objective(qp, r0.z)) <= 1e-7 * max(
        1.0, abs(_objective(qp, r0.z))
    )
    assert np.max(np.abs(a0.z[: st.n_d] - r0.z[: st.n_d])) < 1e-5
    # duals in the back ends' convention: P z + c + A'y + y_b = 0
    assert np.max(np.abs(sym_matvec(qp.P, a0.z) + qp.c + qp.A.T @ a0.y + a0.y_bounds)) < 1e-7
    # a slightly different QP (the next SQP iteration): solved from the active set
    inner_before = asq.stats["inner"]
    qp1 = st.build(H, q + 1e-4 * rng.standard_normal(q.size), J, g, -box, box, 5.0, C)
    a1 = asq.solve(qp1)
    r1 = ref.solve(qp1)
    assert a1.status == "solved"
    assert asq.stats["inner"] == inner_before
    assert np.max(np.abs(a1.z[: st.n_d] - r1.z[: st.n_d])) < 1e-5


def test_wrong_guess_falls_back_to_the_back_end() -> None:
    rng = np.random.default_rng(5)
    st = _structure()
    asq = ActiveSetQP(make_backend("clarabel", None), max_rounds=1)
    H, C, q, J, g = _data(rng)
    box = np.full(N * NA, 0.8)
    asq.solve(st.build(H, q, J, g, -box, box, 5.0, C))
    # a very different QP: one round from the old active set cannot verify
    H2, C2, q2, J2, g2 = _data(np.random.default_rng(6), scale=3.0)
    qp2 = st.build(H2, q2, J2, g2, -box, box, 5.0, C2)
    res = asq.solve(qp2)
    ref = make_backend("clarabel", None).solve(qp2)
    assert asq.stats["inner"] == 2
    assert res.status == "solved"
    assert abs(_objective(qp2, res.z) - _objective(qp2, ref.z)) < 1e-6 * max(
        1.0, abs(_objective(qp2, ref.z))
    )


def test_a_flood_of_changes_goes_to_the_back_end_after_one_round() -> None:
    """A remembered set that the first round would change in more places than the QP
    has intervals is given up at once (the rounds would diverge), while the back end's
    solution is still polished on its own set."""
    st = _structure()
    asq = ActiveSetQP(make_backend("clarabel", None))
    H, C, q, J, g = _data(np.random.default_rng(5))
    box = np.full(N * NA, 0.8)
    asq.solve(st.build(H, q, J, g, -box, box, 5.0, C))
    _, at_inner = _count_calls(asq)
    H2, C2, q2, J2, g2 = _data(np.random.default_rng(105), scale=3.0)
    qp2 = st.build(H2, q2, J2, g2, -box, box, 5.0, C2)
    res = asq.solve(qp2)
    assert at_inner == [1]  # one round, then the back end
    assert asq.stats["polished"] == 2 and res.status == "solved"
    ref = make_backend("clarabel", {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10}).solve(qp2)
    assert np.max(np.abs(res.z[: st.n_d] - ref.z[: st.n_d])) < 1e-5


def test_best_changes_keeps_one_change_per_block() -> None:
    # 2 blocks of 3 rows and 2 variables; block 0 proposes a row and a bound change,
    # block 1 two row changes
    rows = np.zeros(6, dtype=int)
    bounds = np.zeros(4, dtype=int)
    new_rows = np.array([1, 0, 0, 2, 0, 1])
    new_bounds = np.array([0, 2, 0, 0])
    row_score = np.array([0.5, 9.0, 0.0, 0.1, 0.0, 0.3])  # 9.0: unchanged row, ignored
    bound_score = np.array([0.0, 0.7, 0.0, 0.0])
    r, b = _best_changes(rows, bounds, new_rows, new_bounds, row_score, bound_score, 2)
    np.testing.assert_array_equal(r, [0, 0, 0, 0, 0, 1])  # block 1: row 5 (0.3 > 0.1)
    np.testing.assert_array_equal(b, [0, 2, 0, 0])  # block 0: the bound (0.7 > 0.5)
    r, b = _best_changes(rows, bounds, new_rows, new_bounds, row_score, bound_score, 1)
    np.testing.assert_array_equal(r, rows)  # one change in all: the bound
    np.testing.assert_array_equal(b, [0, 2, 0, 0])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_seed_of_multipliers_replaces_the_back_end(seed) -> None:
    """An empty layer given the row multipliers of a QP's solution (a plan's, from
    another solver) solves that QP without the back end; and forget() drops a seed
    as well as the remembered set.  As at a plan, the QP's step is small, no row is
    elastic and the box is wide (a seed fixes bounds by their values at no step
    only, and takes no row for elastic)."""
    rng = np.random.default_rng(seed)
    st = _structure()
    H, C, q, J, g = _data(rng, scale=0.1)  # small residuals: no row elastic
    box = np.full(N * NA, 100.0)
    qp = st.build(H, q, J, g, -box, box, 5.0, C)
    ref = make_backend("clarabel", {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10})
    r0 = ref.solve(qp)
    asq = ActiveSetQP(make_backend("clarabel", None))
    asq.seed(r0.y)
    res = asq.solve(qp)
    assert res.status == "solved"
    assert asq.stats["inner"] == 0 and asq.stats["warm"] + asq.stats["rounds"] == 1
    assert np.max(np.abs(res.z[: st.n_d] - r0.z[: st.n_d])) < 1e-5
    blind = ActiveSetQP(make_backend("clarabel", None))
    blind.seed(r0.y)
    blind.forget()
    blind.solve(qp)
    assert blind.stats["inner"] == 1
