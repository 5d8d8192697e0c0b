"""The QP module's linear-algebra helpers."""

from __future__ import annotations

import numpy as np
import qdldl
import scipy.sparse as sp

from seqlap.sqp.qp import SymmetricUpper, refined_solve


def _kkt(rng: np.random.Generator, n: int = 30, m: int = 10) -> sp.csc_matrix:
    """A symmetric quasi-definite-like KKT matrix [[H, A'], [A, 0]] (full)."""
    M = rng.normal(size=(n, n))
    H = M @ M.T + np.eye(n)
    A = rng.normal(size=(m, n))
    return sp.csc_matrix(np.block([[H, A.T], [A, np.zeros((m, m))]]))


def _regularised_solver(K: sp.csc_matrix, n: int, delta: float):
    """qdldl on K with -delta on the (2, 2) block (upper triangle)."""
    reg = sp.diags(np.concatenate([np.zeros(n), -delta * np.ones(K.shape[0] - n)]))
    return qdldl.Solver(sp.triu(K + reg, format="csc"), upper=True)


def test_refinement_removes_the_regularisation_error():
    rng = np.random.default_rng(3)
    K = _kkt(rng)
    solver = _regularised_solver(K, 30, 1e-4)
    B = rng.normal(size=(40, 3))
    unrefined = np.column_stack([solver.solve(B[:, j]) for j in range(3)])
    assert np.max(np.abs(B - K @ unrefined)) > 1e-7  # the regularisation shows
    X, res = refined_solve(solver.solve, K, B, steps=5, stop_tol=1e-12)
    assert X.shape == B.shape and res.shape == (3,)
    assert np.all(res <= 1e-11)
    np.testing.assert_allclose(X, np.linalg.solve(K.toarray(), B), atol=1e-9)
    # one right-hand side: a vector and a float back; the upper-triangle operator works
    x, r = refined_solve(solver.solve, SymmetricUpper(sp.triu(K, format="csc")), B[:, 1], 5, 1e-12)
    assert x.shape == (40,) and float(r) <= 1e-11
    np.testing.assert_allclose(x, X[:, 1], atol=1e-10)


def test_a_singular_system_with_an_incompatible_right_hand_side_keeps_its_residual():
    rng = np.random.default_rng(4)
    n, m = 30, 10
    K = _kkt(rng, n, m).toarray()
    K[n + m - 1, :n] = K[n + m - 2, :n]  # two equal rows of A: dependent
    K[:n, n + m - 1] = K[:n, n + m - 2]
    K = sp.csc_matrix(K)
    solver = _regularised_solver(K, n, 1e-8)
    b = rng.normal(size=n + m)
    b[n + m - 1] = b[n + m - 2] + 1.0  # the two rows' targets disagree
    _, res = refined_solve(solver.solve, K, b, steps=3, stop_tol=1e-10)
    assert not res <= 1e-9
    # a consistent right-hand side of the same singular system is solved
    b[n + m - 1] = b[n + m - 2]
    x, res = refined_solve(solver.solve, K, b, steps=3, stop_tol=1e-10)
    assert res <= 1e-9
    np.testing.assert_allclose(K @ x, b, atol=1e-8)


def test_no_right_hand_sides():
    X, res = refined_solve(lambda b: b, sp.identity(4), np.zeros((4, 0)), steps=2, stop_tol=1e-12)
    assert X.shape == (4, 0) and res.shape == (0,)
