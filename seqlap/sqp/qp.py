"""The SQP's QP subproblem: fixed sparsity, assembled from condensed stage blocks.

The QP, in the reduced step d = (da_0, ..., da_N-1) and the elastic slacks s::

    min  0.5 d'(H + Q_aa) d + q'd + nu * sum(s)
    s.t. lo <= A_d d + A_s s <= hi       (the NLP's non-local rows, linearised)
         lb <= d <= ub,  0 <= s <= inf    (variable bounds intersected with the
                                           trust-region box, slacks)

Each non-local row of interval k involves da_k and, for continuity and rate rows,
da_k+1.  Every equality row has two slacks (s+ - s-), every one-sided row one, so the
QP is always feasible (Fletcher's Sl1QP).  The sparsity of P and A is fixed when the
structure is built; each SQP iteration only refills values through precomputed
assembly maps, so the QP back ends can keep their factorisation patterns.  P is
block diagonal per interval plus Q_aa, and with ``coupled`` also has the blocks
between neighbouring intervals (always present in the pattern, zero when unused).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp


class SymmetricUpper:
    """A symmetric matrix stored by its upper triangle (CSC, the QPs' storage of P),
    prepared for repeated products: the transpose and diagonal are taken once."""

    def __init__(self, upper: sp.spmatrix):
        self._upper, self._lower = upper, upper.T
        self._diag = upper.diagonal()

    def __matmul__(self, z: np.ndarray) -> np.ndarray:
        """The product with a vector (n,) or with the columns of a matrix (n, k)."""
        diag = self._diag if z.ndim == 1 else self._diag[:, None]
        return self._upper @ z + self._lower @ z - diag * z


def sym_matvec(P_upper: sp.spmatrix, z: np.ndarray) -> np.ndarray:
    """(P + P' - diag P) z: one product with the symmetric matrix whose upper
    triangle ``P_upper`` holds (for several, keep a :class:`SymmetricUpper`)."""
    return SymmetricUpper(P_upper) @ z


def refined_solve(
    solve: Callable[[np.ndarray], np.ndarray],
    K: Any,
    B: np.ndarray,
    steps: int,
    stop_tol: float,
) -> tuple[np.ndarray, np.ndarray]:
    """K X = B, column by column, with ``solve`` (the factorisation of a nearby
    matrix, e.g. K regularised) and iterative refinement against K.

    Args:
        solve: an approximate solve of one right-hand side, (n,) -> (n,).
        K: the matrix refined against: anything with ``K @ X`` for X (n, k).
        B: (n,) or (n, k) right-hand sides.
        steps: most refinement steps of a column.
        stop_tol: a column stops refining once its residual max|b - K x|, relative
            to max(1, max|b|), is at most this.

    Returns:
        (X shaped like B, the relative residuals after the last step: a float for
        (n,), (k,) for (n, k); NaN where X is not finite).
    """
    one = B.ndim == 1
    B2 = B[:, None] if one else B
    k = B2.shape[1]
    X = np.zeros(B2.shape)
    for j in range(k):
        X[:, j] = solve(B2[:, j])
    scale = np.maximum(1.0, np.max(np.abs(B2), axis=0, initial=0.0))
    res = np.zeros(k)
    todo = np.arange(k)
    for i in range(steps + 1):
        R = B2[:, todo] - K @ X[:, todo]
        res[todo] = np.max(np.abs(R), axis=0, initial=0.0) / scale[todo]
        keep = np.isfinite(res[todo]) & ~(res[todo] <= stop_tol)
        if i == steps or not keep.any():
            break
        todo, R = todo[keep], R[:, keep]
        for c, j in enumerate(todo):
            X[:, j] += solve(R[:, c])
    return (X[:, 0], res[0]) if one else (X, res)


def _upper(M: sp.spmatrix) -> sp.csc_matrix:
    return sp.triu(M, format="csc")


@dataclass
class QP:
    """One QP instance in the form min 0.5 z'Pz + c'z s.t. l <= Az <= u, lb <= z <= ub.

    P is upper triangular CSC with the structure's fixed pattern; A is CSC with a
    fixed pattern.  ``n_d`` leading variables are the step, the rest slacks.
    ``blocks`` > 0 says that the rows of A and the step's variables come in that
    many blocks of equal size, one per interval, in order (0: no such structure).
    """

    P: sp.csc_matrix
    c: np.ndarray
    A: sp.csc_matrix
    l: np.ndarray
    u: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    n_d: int
    blocks: int = 0

    @property
    def equality_rows(self) -> np.ndarray:
        """(m,) mask of the rows with equal, finite bounds l = u."""
        return np.isfinite(self.l) & (self.l == self.u)

    def bound_masks(self) -> tuple[np.ndarray, ...]:
        """Masks (eq, up, lo, ub, lb): equality rows; the other rows with a finite
        upper / lower bound; variables with a finite upper / lower bound."""
        eq = self.equality_rows
        return (
            eq,
            ~eq & np.isfinite(self.u),
            ~eq & np.isfinite(self.l),
            np.isfinite(self.ub),
            np.isfinite(self.lb),
        )


class QPStructure:
    """Fixed QP pattern for one NLP's condensed linearisation.

    Args:
        n: intervals N.
        na: reduced variables per interval.
        n_o: non-local rows per interval.
        lo_stage, hi_stage: bounds of the non-local rows, (n_o,) for every interval
            alike or (N, n_o) per interval (a window relaxes the rows at its ends).
        J_next: (n_o, m) constant derivative of the rows w.r.t. the next interval's
            reduced variables at columns ``next_cols`` (m,) of da_k+1.
        Q_aa: (N*na, N*na) constant PSD regularisation in reduced variables.
        coupled: P also holds the full blocks between neighbouring intervals (k, k+1),
            cyclic, for the augmented Hessian (see :mod:`seqlap.sqp.linearise`).
    """

    def __init__(
        self,
        n: int,
        na: int,
        n_o: int,
        lo_stage: np.ndarray,
        hi_stage: np.ndarray,
        J_next: np.ndarray,
        next_cols: np.ndarray,
        Q_aa: sp.csc_matrix,
        coupled: bool = False,
    ):
        self.n, self.na, self.n_o = n, na, n_o
        self.coupled = bool(coupled)
        self.n_d = n * na
        # (N, n_o) row bounds; a (n_o,) vector stands for the same bounds on every interval
        lo_rows = np.broadcast_to(np.asarray(lo_stage, float), (n, n_o)).copy()
        hi_rows = np.broadcast_to(np.asarray(hi_stage, float), (n, n_o)).copy()
        self.lo_rows, self.hi_rows = lo_rows, hi_rows
        # slack signs per stage row (the same on every interval, so the pattern is fixed):
        # +1 helps a row below a finite lower bound, -1 above a finite upper bound; rows
        # without bounds on some interval keep their slacks there, unused
        has_lo = np.isfinite(lo_rows).any(axis=0)
        has_hi = np.isfinite(hi_rows).any(axis=0)
        eq = (np.isfinite(lo_rows) & (lo_rows == hi_rows)).any(axis=0)
        signs: list[list[float]] = []
        for i in range(n_o):
            s = []
            if has_lo[i] or eq[i]:
                s.append(+1.0)
            if has_hi[i] or eq[i]:
                s.append(-1.0)
            signs.append(s)
        n_s_stage = sum(len(s) for s in signs)
        self.n_s = n * n_s_stage
        self.n_z = self.n_d + self.n_s
        self.m = n * n_o

        # ---- A: stage Jacobian blocks (variable), next-block couplings and slacks (constant)
        k = np.arange(n)
        row_k = k[:, None] * n_o + np.arange(n_o)[None, :]  # (N, n_o)
        # variable entries in J_o order (N, n_o, na)
        r_var = np.repeat(row_k[:, :, None], na, axis=2).ravel()
        c_var = np.broadcast_to(
            (k[:, None, None] * na + np.arange(na)[None, None, :]), (n, n_o, na)
        ).ravel()
        # constant next-interval entries
        jr, jc = np.nonzero(J_next)
        r_next = (row_k[:, jr]).ravel()
        c_next = (((k[:, None] + 1) % n) * na + np.asarray(next_cols)[jc][None, :]).ravel()
        v_next = np.tile(J_next[jr, jc], n)
        # slacks
        s_rows, s_vals = [], []
        for i, s in enumerate(signs):
            for sign in s:
                s_rows.append(i)
                s_vals.append(sign)
        s_rows = np.array(s_rows)
        self._slack_row = s_rows  # (n_s_stage,) stage row served by each slack
        r_s = (row_k[:, s_rows]).ravel()
        c_s = self.n_d + np.arange(self.n_s)
        v_s = np.tile(np.array(s_vals), n)
        rows = np.concatenate([r_var, r_next, r_s])
        cols = np.concatenate([c_var, c_next, c_s])
        n_var = r_var.size
        self._A, self._A_map, self._A_const = _assembly(
            rows, cols, (self.m, self.n_z), n_var, np.concatenate([v_next, v_s])
        )

        # ---- P: block-diagonal reduced Hessians (variable) [+ coupling blocks (k, k+1),
        # variable, when ``coupled``] + Q_aa (constant)
        iu, ju = np.triu_indices(na)
        pr = (k[:, None] * na + iu[None, :]).ravel()
        pc = (k[:, None] * na + ju[None, :]).ravel()
        if self.coupled:
            # C_k = P[block k, block k+1]: entries (k*na + a, (k+1)*na + b); the wrap
            # block (N-1, 0) lies below the diagonal and is stored transposed.
            ia, ib = np.meshgrid(np.arange(na), np.arange(na), indexing="ij")
            r_c = k[:, None, None] * na + ia[None]
            c_c = ((k[:, None, None] + 1) % n) * na + ib[None]
            lower = r_c > c_c
            r_c, c_c = np.where(lower, c_c, r_c).ravel(), np.where(lower, r_c, c_c).ravel()
            pr = np.concatenate([pr, r_c])
            pc = np.concatenate([pc, c_c])
        Qu = _upper(sp.csc_matrix(Q_aa)).tocoo()
        rows = np.concatenate([pr, Qu.row])
        cols = np.concatenate([pc, Qu.col])
        self._P, self._P_map, self._P_const = _assembly(
            rows, cols, (self.n_z, self.n_z), pr.size, Qu.data
        )
        self._iu, self._ju = iu, ju
        self.Q_aa = sp.csc_matrix(Q_aa)

    def build(
        self,
        H: np.ndarray,
        q: np.ndarray,
        J_o: np.ndarray,
        g_o: np.ndarray,
        lb: np.ndarray,
        ub: np.ndarray,
        nu_penalty: float | np.ndarray,
        C: np.ndarray | None = None,
    ) -> QP:
        """Fill the pattern.

        Args:
            H: (N, na, na) convexified reduced Hessian blocks.
            C: (N, na, na) coupling blocks P[k, k+1] (only with ``coupled``; None is
                zero).
            q: (N*na,) linear term of the step (gradient incl. regularisation).
            J_o: (N, n_o, na) reduced Jacobian; g_o: (N, n_o) row values.
            lb, ub: (N*na,) step bounds (variable bounds and trust region).
            nu_penalty: l1 penalty weight on the slacks: one for all rows, or (n_o,) one
                per stage row (the same on every interval).
        """
        P = self._P.copy()
        vals = H[:, self._iu, self._ju].ravel()
        if self.coupled:
            cv = np.zeros(self.n * self.na * self.na) if C is None else np.asarray(C).ravel()
            vals = np.concatenate([vals, cv])
        elif C is not None:
            raise ValueError("coupling blocks need a structure built with coupled=True")
        P.data = self._P_map @ vals + self._P_const
        A = self._A.copy()
        A.data = self._A_map @ J_o.ravel() + self._A_const
        nu = np.broadcast_to(np.asarray(nu_penalty, dtype=float), (self.n_o,))
        c = np.concatenate([q, np.tile(nu[self._slack_row], self.n)])
        l = (self.lo_rows - g_o).ravel()
        u = (self.hi_rows - g_o).ravel()
        lbz = np.concatenate([lb, np.zeros(self.n_s)])
        ubz = np.concatenate([ub, np.full(self.n_s, np.inf)])
        return QP(P=P, c=c, A=A, l=l, u=u, lb=lbz, ub=ubz, n_d=self.n_d, blocks=self.n)


def _assembly(rows, cols, shape, n_var, const_vals):
    """CSC pattern of (rows, cols) and the map values -> data.

    The first ``n_var`` entries get their values per build through the returned
    sparse map; the rest are the constants ``const_vals``.  Duplicates are summed.
    """
    nnz = rows.size
    M = sp.csc_matrix((np.arange(1, nnz + 1, dtype=float), (rows, cols)), shape=shape)
    # recover, for each csc position, which original entries landed there
    coo = sp.coo_matrix((np.ones(nnz), (rows, cols)), shape=shape).tocsc()
    coo.sum_duplicates()
    coo.sort_indices()
    pattern = coo.copy()
    # position of each original entry in the csc data array
    key_pat = pattern.indices.astype(np.int64) + shape[0] * np.repeat(
        np.arange(shape[1], dtype=np.int64), np.diff(pattern.indptr)
    )
    key_ent = rows.astype(np.int64) + shape[0] * cols.astype(np.int64)
    pos = np.searchsorted(key_pat, key_ent)
    del M
    nnz_p = pattern.nnz
    var_map = sp.csr_matrix((np.ones(n_var), (pos[:n_var], np.arange(n_var))), shape=(nnz_p, n_var))
    const = np.zeros(nnz_p)
    np.add.at(const, pos[n_var:], const_vals)
    pattern.data = np.zeros(nnz_p)
    return pattern, var_map, const
