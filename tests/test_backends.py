"""The QP back ends (osqp, clarabel, piqp, cvxpy) agree on random sparse convex QPs.

The QPs are built from a chosen primal-dual solution (strictly complementary, so
the solution is unique and every back end must find it), with equality rows,
one-sided and two-sided rows, one-sided and two-sided variable bounds and free
variables, and a Hessian like the SQP's: PSD blocks, a cyclic coupling of the
blocks, and zero curvature on some variables (the slacks).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from seqlap.errors import InputError
from seqlap.sqp.backends import QPResult, RescuedQP, make_backend
from seqlap.sqp.qp import QP

BACKENDS = {
    "osqp": {"eps_abs": 1e-9, "eps_rel": 1e-9},
    "clarabel": None,
    "piqp": None,
    "cvxpy": None,
}


def _full(P: sp.csc_matrix) -> sp.csc_matrix:
    return (P + sp.triu(P, 1).T).tocsc()


def random_qp(n_blocks=30, block=4, n_free=10, m=60, band=6, seed=0, couple=True):
    """A random convex QP with a known unique solution, and that solution.

    Returns (qp, z_star, y_star, yb_star) in the back ends' dual convention.
    """
    rng = np.random.default_rng(seed)
    n_d = n_blocks * block
    n = n_d + n_free  # the last n_free variables have no curvature (like slacks)
    blocks = []
    for _ in range(n_blocks):
        G = rng.standard_normal((block, block))
        blocks.append(G @ G.T + 0.5 * np.eye(block))
    H = sp.block_diag(blocks, format="csc")
    if couple:  # cyclic difference penalty on the first variable of each block
        k = np.arange(n_blocks)
        D = sp.csr_matrix(
            (
                np.r_[np.ones(n_blocks), -np.ones(n_blocks)],
                (np.r_[k, k], np.r_[k * block, ((k + 1) % n_blocks) * block]),
            ),
            shape=(n_blocks, n_d),
        )
        H = H + 2.0 * (D.T @ D)
    P = sp.triu(sp.block_diag([H, sp.csc_matrix((n_free, n_free))]), format="csc")
    P.sort_indices()
    # banded A; every row touches a free variable so the free ones are pinned down
    rows, cols = [], []
    for i in range(m):
        j0 = int(i * (n_d - band) / max(m - 1, 1))
        for j in range(j0, j0 + band):
            rows.append(i)
            cols.append(j)
        rows.append(i)
        cols.append(n_d + i % n_free)
    A = sp.csc_matrix(
        (rng.uniform(0.5, 1.5, len(rows)) * rng.choice([-1, 1], len(rows)), (rows, cols)),
        shape=(m, n),
    )
    A.sort_indices()

    z = rng.uniform(-1.0, 1.0, n)
    Az = A @ z
    for _ in range(100):  # draw the active set until it is linearly independent (unique duals)
        kind = rng.integers(0, 7, m)  # 0 eq, 1/2 upper (active/inactive), 3/4 lower, 5/6 two-sided
        bk = rng.integers(0, 6, n)
        active = np.isin(kind, (0, 1, 3, 5))
        act_b = np.isin(bk, (1, 2, 4))
        if n > 2000:
            break
        J = np.vstack([A[active].toarray(), np.eye(n)[act_b]])
        if np.linalg.matrix_rank(J) == J.shape[0]:
            break
    y = np.zeros(m)
    l = np.full(m, -np.inf)
    u = np.full(m, np.inf)
    gap = rng.uniform(0.2, 1.0, m)
    dual = rng.uniform(0.5, 2.0, m)
    for i in range(m):
        if kind[i] == 0:
            l[i] = u[i] = Az[i]
            y[i] = rng.choice([-1, 1]) * dual[i]
        elif kind[i] == 1:
            u[i], y[i] = Az[i], dual[i]
        elif kind[i] == 2:
            u[i] = Az[i] + gap[i]
        elif kind[i] == 3:
            l[i], y[i] = Az[i], -dual[i]
        elif kind[i] == 4:
            l[i] = Az[i] - gap[i]
        elif kind[i] == 5:  # two-sided, active at the upper bound
            l[i], u[i], y[i] = Az[i] - gap[i], Az[i], dual[i]
        else:  # two-sided, inactive
            l[i], u[i] = Az[i] - gap[i], Az[i] + gap[i]
    lb = np.full(n, -np.inf)
    ub = np.full(n, np.inf)
    yb = np.zeros(n)
    for j in range(n):
        d = rng.uniform(0.5, 2.0)
        if bk[j] == 1:  # lower, active
            lb[j], yb[j] = z[j], -d
        elif bk[j] == 2:  # upper, active
            ub[j], yb[j] = z[j], d
        elif bk[j] == 3:  # two-sided, inactive
            lb[j], ub[j] = z[j] - 0.5, z[j] + 0.7
        elif bk[j] == 4:  # two-sided, active at the lower bound
            lb[j], ub[j], yb[j] = z[j], z[j] + 1.0, -d
        elif bk[j] == 5:  # one-sided, inactive
            lb[j] = z[j] - 0.3
    c = -(_full(P) @ z + A.T @ y + yb)
    qp = QP(P=P, c=c, A=A, l=l, u=u, lb=lb, ub=ub, n_d=n_d)
    return qp, z, y, yb


def objective(qp: QP, z: np.ndarray) -> float:
    return float(0.5 * z @ (_full(qp.P) @ z) + qp.c @ z)


def kkt_residual(qp: QP, r: QPResult) -> float:
    """Largest violation of the KKT conditions in the documented dual convention."""
    z, y, yb = r.z, r.y, r.y_bounds
    stat = _full(qp.P) @ z + qp.c + qp.A.T @ y + yb
    Az = qp.A @ z
    feas = np.r_[
        np.maximum(qp.l - Az, 0),
        np.maximum(Az - qp.u, 0),
        np.maximum(qp.lb - z, 0),
        np.maximum(z - qp.ub, 0),
    ]
    # y >= 0 only where the upper bound is finite, y <= 0 only where the lower is
    sign = np.r_[
        np.where(np.isfinite(qp.u), 0, np.maximum(y, 0)),
        np.where(np.isfinite(qp.l), 0, np.maximum(-y, 0)),
        np.where(np.isfinite(qp.ub), 0, np.maximum(yb, 0)),
        np.where(np.isfinite(qp.lb), 0, np.maximum(-yb, 0)),
    ]

    def comp(v, lo, hi, x):
        up = np.maximum(v, 0) * np.abs(np.where(np.isfinite(hi), hi - x, 0.0))
        dn = np.maximum(-v, 0) * np.abs(np.where(np.isfinite(lo), x - lo, 0.0))
        return np.r_[up, dn]

    compl = np.r_[comp(y, qp.l, qp.u, Az), comp(yb, qp.lb, qp.ub, z)]
    return float(max(np.abs(stat).max(), feas.max(), sign.max(), compl.max()))


@pytest.fixture(scope="module")
def problem():
    return random_qp()


@pytest.fixture(scope="module")
def results(problem):
    qp = problem[0]
    return {name: make_backend(name, settings).solve(qp) for name, settings in BACKENDS.items()}


def test_problem_has_every_kind_of_bound(problem):
    qp = problem[0]
    eq = qp.l == qp.u
    assert eq.any() and (~eq & np.isfinite(qp.l) & np.isfinite(qp.u)).any()
    assert (np.isfinite(qp.u) & ~np.isfinite(qp.l)).any() and (
        np.isfinite(qp.l) & ~np.isfinite(qp.u)
    ).any()
    assert (~np.isfinite(qp.lb) & ~np.isfinite(qp.ub)).any()
    assert (np.isfinite(qp.lb) & np.isfinite(qp.ub)).any() and (
        np.isfinite(qp.lb) & ~np.isfinite(qp.ub)
    ).any()


@pytest.mark.parametrize("name", list(BACKENDS))
def test_backend_finds_the_known_solution(problem, results, name):
    qp, z, y, yb = problem
    r = results[name]
    assert r.status == "solved"
    assert r.time_s > 0 and r.iterations > 0
    np.testing.assert_allclose(r.z, z, atol=1e-5)
    np.testing.assert_allclose(r.y, y, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(r.y_bounds, yb, rtol=1e-4, atol=1e-4)
    assert objective(qp, r.z) == pytest.approx(objective(qp, z), rel=1e-6)
    assert kkt_residual(qp, r) < 1e-5


def test_backends_agree(problem, results):
    qp = problem[0]
    ref = results["clarabel"]
    for name in ("osqp", "piqp", "cvxpy"):
        r = results[name]
        np.testing.assert_allclose(r.z, ref.z, atol=1e-5)
        assert objective(qp, r.z) == pytest.approx(objective(qp, ref.z), rel=1e-4)
        scale = max(np.abs(ref.y).max(), np.abs(ref.y_bounds).max())
        np.testing.assert_allclose(r.y, ref.y, atol=1e-4 * scale)
        np.testing.assert_allclose(r.y_bounds, ref.y_bounds, atol=1e-4 * scale)


def _perturbed(qp: QP, seed: int) -> QP:
    """New values in the same pattern, with the same kinds of bounds."""
    rng = np.random.default_rng(seed)
    P = qp.P.copy()
    P.data = P.data * rng.uniform(0.95, 1.05, P.data.size)  # stays PSD: blocks are well inside
    A = qp.A.copy()
    A.data = A.data * rng.uniform(0.9, 1.1, A.data.size)
    shift = rng.uniform(-0.05, 0.05, qp.l.size)
    return QP(
        P=P,
        c=qp.c + rng.uniform(-0.2, 0.2, qp.c.size),
        A=A,
        l=qp.l + shift,
        u=qp.u + shift,
        lb=qp.lb,
        ub=qp.ub,
        n_d=qp.n_d,
    )


@pytest.mark.parametrize("name", list(BACKENDS))
def test_second_solve_with_new_values_matches_a_fresh_solve(name):
    qp1 = random_qp(seed=1)[0]
    qp2 = _perturbed(qp1, seed=3)
    be = make_backend(name, BACKENDS[name])
    r1 = be.solve(qp1)
    r2 = be.solve(qp2, r1.z, r1.y)
    fresh = make_backend(name, BACKENDS[name]).solve(qp2)
    assert r1.status == r2.status == fresh.status == "solved"
    assert np.abs(r2.z - r1.z).max() > 1e-3  # the values did change the solution
    np.testing.assert_allclose(r2.z, fresh.z, atol=1e-5)
    np.testing.assert_allclose(r2.y, fresh.y, atol=1e-4)
    np.testing.assert_allclose(r2.y_bounds, fresh.y_bounds, atol=1e-4)
    assert kkt_residual(qp2, r2) < 1e-5
    if name == "cvxpy":
        assert be.builds == 1  # only the parameter values changed


@pytest.mark.parametrize("name", list(BACKENDS))
def test_a_back_end_leaves_the_qps_it_solved_unchanged(name):
    # OSQP keeps the arrays it is set up with and writes later updates into them
    qp1 = random_qp(seed=1)[0]

    def arrays():  # looked up again: a back end may replace P.data, not only write it
        return (qp1.P.data, qp1.c, qp1.A.data, qp1.l, qp1.u, qp1.lb, qp1.ub)

    before = [a.copy() for a in arrays()]
    be = make_backend(name, BACKENDS[name])
    be.solve(qp1)
    be.solve(_perturbed(qp1, seed=3))
    for old, now in zip(before, arrays(), strict=True):
        np.testing.assert_array_equal(old, now)


def test_cvxpy_rebuilds_when_the_finite_bounds_change():
    qp, z, _, _ = random_qp(seed=4)
    be = make_backend("cvxpy")
    r1 = be.solve(qp)
    free = np.flatnonzero(~np.isfinite(qp.ub) & ~np.isfinite(qp.lb))[0]
    ub = qp.ub.copy()
    ub[free] = z[free] + 10.0  # a new, inactive bound: same solution
    qp2 = QP(P=qp.P, c=qp.c, A=qp.A, l=qp.l, u=qp.u, lb=qp.lb, ub=ub, n_d=qp.n_d)
    r2 = be.solve(qp2)
    assert be.builds == 2
    assert r1.status == r2.status == "solved"
    np.testing.assert_allclose(r2.z, z, atol=1e-5)


@pytest.mark.parametrize(
    "name",
    [
        "osqp",
        "clarabel",
        "piqp",
        "cvxpy",
    ],
)
def test_infeasible_qp(name):
    qp = random_qp(seed=5)[0]
    i = int(np.flatnonzero(qp.l == qp.u)[0])
    row = qp.A.getrow(i)
    # box every variable of equality row i so tightly that the row cannot reach its value
    l, u, lb, ub = qp.l.copy(), qp.u.copy(), qp.lb.copy(), qp.ub.copy()
    lb[row.indices], ub[row.indices] = -1e-3, 1e-3
    l[i] = u[i] = 10.0 + np.abs(row.data).sum()
    bad = QP(P=qp.P, c=qp.c, A=qp.A, l=l, u=u, lb=lb, ub=ub, n_d=qp.n_d)
    r = make_backend(name, BACKENDS[name]).solve(bad)
    assert r.status == "infeasible"


def test_unknown_backend_name():
    with pytest.raises(InputError, match="unknown QP back end"):
        make_backend("gurobi-ish")


def test_piqp_unknown_setting_is_named():
    qp = random_qp(seed=6)[0]
    with pytest.raises(InputError, match="unknown PIQP setting 'eps_typo'"):
        make_backend("piqp", {"eps_typo": 1e-3}).solve(qp)


def test_cvxpy_unknown_solver_name():
    with pytest.raises(InputError, match="solver"):
        make_backend("cvxpy", {"solver": "NO_SUCH_SOLVER"})


@pytest.mark.parametrize("solver", ["OSQP", "SCS"])
def test_cvxpy_other_solvers(problem, solver):
    import cvxpy as cp

    if solver not in cp.installed_solvers():
        pytest.skip(f"{solver} not installed")
    qp, z, _, _ = problem
    r = make_backend("cvxpy", {"solver": solver}).solve(qp)
    assert r.status in ("solved", "inaccurate")
    np.testing.assert_allclose(r.z, z, atol=1e-4)
    assert kkt_residual(qp, r) < 1e-3


@pytest.mark.parametrize("couple", [True, False])
@pytest.mark.parametrize("opts", [{"chunk_rows": 7}, {"chunk_rows": 1, "dense_block_max": 2}])
def test_cvxpy_chunks_and_factor_paths(couple, opts):
    """Constraint blocks of a few rows, and the banded-Cholesky path for small blocks."""
    qp, z, y, yb = random_qp(seed=6, couple=couple)
    r = make_backend("cvxpy", opts).solve(qp)
    assert r.status == "solved"
    np.testing.assert_allclose(r.z, z, atol=1e-5)
    np.testing.assert_allclose(r.y, y, atol=1e-4)
    np.testing.assert_allclose(r.y_bounds, yb, atol=1e-4)


@pytest.mark.parametrize("dense_block_max", [64, 2])
def test_factor_reproduces_a_singular_psd_hessian(dense_block_max):
    from seqlap.sqp.cvxpy_backend import _Factor

    rng = np.random.default_rng(7)
    blocks = []
    for _ in range(5):
        G = rng.standard_normal((4, 2))  # rank 2: PSD, singular
        blocks.append(G @ G.T)
    P = sp.triu(sp.block_diag([*blocks, sp.csc_matrix((3, 3))]), format="csc")
    f = _Factor(P, dense_block_max)
    F = sp.csr_matrix((f.values(P.data), (f.rows, f.cols)), shape=(f.n_rows, P.shape[0]))
    np.testing.assert_allclose((F.T @ F).toarray(), _full(P).toarray(), atol=1e-6)
    if dense_block_max == 2:
        assert f.last_shift > 0  # the banded Cholesky needed its diagonal shift
    else:
        assert f.last_shift == 0.0


def test_piqp_leaves_out_rows_without_finite_bounds():
    qp = random_qp(seed=7)[0]
    free_row = int(np.flatnonzero(qp.l != qp.u)[0])
    l, u = qp.l.copy(), qp.u.copy()
    l[free_row], u[free_row] = -np.inf, np.inf
    relaxed = QP(P=qp.P, c=qp.c, A=qp.A, l=l, u=u, lb=qp.lb, ub=qp.ub, n_d=qp.n_d)
    ref = make_backend("clarabel").solve(relaxed)
    piqp = make_backend("piqp")
    piqp.solve(relaxed)
    r = piqp.solve(relaxed)  # the update path, as in the SQP's later iterations
    assert r.status == ref.status == "solved"
    np.testing.assert_allclose(r.z, ref.z, atol=1e-5)
    assert r.y[free_row] == 0.0
    assert kkt_residual(relaxed, r) < 1e-5


def test_a_rescue_back_end_solves_what_the_first_leaves_unsolved(problem):
    qp, z, _, _ = problem
    # PIQP held to 3 iterations ends at its limit: Clarabel then solves the QP
    rescued = RescuedQP(make_backend("piqp", {"max_iter": 3}), make_backend("clarabel"))
    r = rescued.solve(qp)
    assert r.status == "solved" and rescued.stats["rescued"] == 1
    np.testing.assert_allclose(r.z, z, atol=1e-5)
    assert r.iterations > 3
    # a QP the first back end solves is not handed over
    plain = RescuedQP(make_backend("piqp"), make_backend("clarabel"))
    assert plain.solve(qp).status == "solved" and plain.stats["rescued"] == 0


def test_piqp_retries_a_stalled_qp_once_with_refinement(problem):
    qp, z, _, _ = problem
    # held to 3 iterations, the first solve ends at its limit: one more solve follows,
    # with every KKT solve refined; the next QP starts without refinement again
    piqp = make_backend("piqp", {"max_iter": 3})
    r = piqp.solve(qp)
    assert r.status == "max_iterations" and r.iterations == 6 and piqp.stats["refined"] == 1
    assert not piqp._solver.settings.iterative_refinement_always_enabled
    assert piqp.solve(qp).iterations == 6 and piqp.stats["refined"] == 2
    # a QP solved at the first attempt is not solved again
    plain = make_backend("piqp")
    r = plain.solve(qp)
    assert r.status == "solved" and plain.stats["refined"] == 0
    np.testing.assert_allclose(r.z, z, atol=1e-5)
    # a refinement setting given by the user is kept: no retry
    fixed = make_backend("piqp", {"max_iter": 3, "iterative_refinement_always_enabled": False})
    assert fixed.solve(qp).iterations == 3 and fixed.stats["refined"] == 0
