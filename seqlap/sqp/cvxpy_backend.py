"""The ``cvxpy`` QP back end: the QP written once in cvxpy with Parameters (DPP).

The problem is built on the first call for the QP's fixed pattern; later calls only
assign parameter values, so cvxpy reuses its canonicalisation (DPP) and only
re-applies the stored parameter-to-data maps.  Any installed cvxpy solver can be
used (``settings["solver"]``); the default is the first installed of CLARABEL, OSQP
and SCS.  Slower than the native back ends, but general.

How the QP is written, and why (measured with cvxpy 1.9 on random banded QPs):

* Only vector Parameters.  Matrix Parameters, even declared sparse, are densified
  by cvxpy at every solve (``Leaf.value``): an (m, n) A of a 40k-variable QP is
  ~10 GB.  A is therefore ``R @ multiply(a, C @ z)`` with the nonzeros ``a`` as a
  vector Parameter and constant 0/1 scatter/gather matrices ``R``, ``C``.
* ``quad_form(z, psd_wrap(P))`` with a Parameter P is DPP on cvxpy's QP path, but
  needs P as a matrix Parameter (see above).  The quadratic term is instead
  ``0.5 * sum_squares(F z)`` with a factor ``P = F'F`` of fixed pattern, computed
  per call: small connected components of P's graph by batched ``eigh`` (exact for
  PSD-singular blocks; negative eigenvalues clipped to 0), large ones by banded
  Cholesky after a reverse Cuthill-McKee ordering, on the envelope (Cholesky has
  no fill outside it).  If a large component is not numerically positive
  definite, a tiny diagonal shift (1e-14 .. 1e-8 of its largest diagonal entry)
  is added; ``last_shift`` reports it.  cvxpy turns ``sum_squares`` into an
  auxiliary variable ``w = F z`` with an identity Hessian.
* The linear term is a scalar variable ``t`` with the row ``t == c'z``: a term
  ``c @ z`` in the objective makes cvxpy's coefficient extraction build a dense
  (n, number of parameter entries) array.
* Infinite bounds are masked out when the problem is built (no 1e20 rows).  The
  pattern of finite bounds (and which rows are equalities, ``l == u``) is part of
  the built problem: if it changes between calls, the problem is rebuilt (a full
  cvxpy canonicalisation again), as is a change of the sparsity of P or A.

Duals are returned in the convention of :mod:`seqlap.sqp.backends`:
``P z + c + A' y + y_b = 0``, y >= 0 on active upper and <= 0 on active lower
bounds.  ``z0``/``y0`` are not passed on: cvxpy warm-starts the solvers that
support it (OSQP, SCS) from its own previous solution (``warm_start=True``).
"""

from __future__ import annotations

import itertools
import time
from typing import Any

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from scipy.sparse import csgraph

from seqlap.errors import InputError
from seqlap.sqp.backends import QPBackend, QPResult
from seqlap.sqp.qp import QP

PREFERRED_SOLVERS = ("CLARABEL", "OSQP", "SCS")

# accuracy defaults per solver, in line with the native back ends
SOLVER_DEFAULTS: dict[str, dict[str, Any]] = {
    "CLARABEL": {"tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9, "tol_feas": 1e-9, "max_iter": 200},
    "OSQP": {
        "eps_abs": 1e-7,
        "eps_rel": 1e-7,
        "max_iter": 50000,
        "polishing": True,
        "polish_refine_iter": 5,
    },
    "SCS": {"eps_abs": 1e-8, "eps_rel": 1e-8, "max_iters": 100000},
}

DENSE_BLOCK_MAX = 64  # components of P up to this size are factorised by eigh
CHUNK_ROWS = 256  # rows per constraint block (see the module notes)
SHIFTS = (0.0, 1e-14, 1e-12, 1e-10, 1e-8)


def _import_cvxpy():
    try:
        import cvxpy as cp
    except ImportError as exc:  # pragma: no cover - depends on the installation
        raise InputError(
            "QP back end 'cvxpy' needs the cvxpy package (pip install cvxpy), or choose "
            "--qp osqp or clarabel"
        ) from exc
    return cp


class _Factor:
    """P = F'F for an upper-triangular CSC P of fixed pattern; F has a fixed pattern.

    ``rows``, ``cols`` give F's pattern (F has ``n_rows`` rows, columns are the QP's
    variables); :meth:`values` gives F's values, in that order, for P's data.
    """

    def __init__(self, P: sp.csc_matrix, dense_max: int = DENSE_BLOCK_MAX):
        n = P.shape[0]
        coo = P.tocoo()
        keep = coo.row <= coo.col  # the upper triangle is the matrix (as for OSQP/Clarabel)
        self._pos = np.flatnonzero(keep)  # positions in P.data (tocoo keeps csc order)
        ri, ci = coo.row[keep], coo.col[keep]
        self.nnz_P = P.nnz
        graph = sp.csr_matrix((np.ones(ri.size), (ri, ci)), shape=(n, n))
        graph = graph + graph.T
        used = np.flatnonzero(np.diff(graph.tocsr().indptr) > 0)  # variables in the quadratic
        n_comp, label = csgraph.connected_components(graph, directed=False)
        sizes = np.bincount(label[used], minlength=n_comp)
        members: dict[int, np.ndarray] = {}
        order = np.argsort(label[used], kind="stable")
        starts = np.concatenate([[0], np.cumsum(sizes)])
        for c in np.flatnonzero(sizes):
            members[int(c)] = used[order[starts[c] : starts[c + 1]]]
        comp_of_entry = label[ri]
        rows_out, cols_out = [], []
        n_rows = 0
        # ---- small components, grouped by size: batched eigh
        self._dense: list[tuple[np.ndarray, np.ndarray, int, int]] = []
        by_size: dict[int, list[int]] = {}
        for c, idx in members.items():
            if idx.size <= dense_max:
                by_size.setdefault(int(idx.size), []).append(c)
        local = np.full(n, -1)
        batch_of = np.full(n_comp, -1)
        for k, comps in sorted(by_size.items()):
            g = len(comps)
            var = np.stack([members[c] for c in comps])  # (g, k)
            local[var.ravel()] = np.tile(np.arange(k), g)
            batch_of[comps] = np.arange(g)
            sel = np.flatnonzero(np.isin(comp_of_entry, comps))
            b = batch_of[comp_of_entry[sel]]
            li, lj = local[ri[sel]], local[ci[sel]]
            # each entry fills (b, li, lj) and (b, lj, li) (once on the diagonal)
            flat_u = (b * k + li) * k + lj
            flat_l = (b * k + lj) * k + li
            off = li != lj
            flat = np.concatenate([flat_u, flat_l[off]])
            src = np.concatenate([self._pos[sel], self._pos[sel][off]])
            self._dense.append((flat, src, g, k))
            # F rows of the batch: row r of block b -> n_rows + b*k + r, all k columns
            rr = n_rows + np.repeat(np.arange(g * k), k)
            cc = np.repeat(var, k, axis=0).ravel()
            rows_out.append(rr)
            cols_out.append(cc)
            n_rows += g * k
        # ---- large components: RCM, envelope of a banded Cholesky
        self._band: list[tuple[np.ndarray, np.ndarray, int, int, np.ndarray]] = []
        for c, idx in members.items():
            if idx.size <= dense_max:
                continue
            k = idx.size
            sub = graph[idx][:, idx]
            perm = csgraph.reverse_cuthill_mckee(sub.tocsr(), symmetric_mode=True)
            inv = np.empty(k, dtype=np.int64)
            inv[perm] = np.arange(k)
            loc = np.full(n, -1, dtype=np.int64)
            loc[idx] = inv  # variable -> position in the permuted component
            sel = np.flatnonzero(comp_of_entry == c)
            pi, pj = loc[ri[sel]], loc[ci[sel]]
            i, j = np.minimum(pi, pj), np.maximum(pi, pj)
            u = int((j - i).max())
            flat_in = (u + i - j) * k + j  # ab[u + i - j, j]
            first = np.arange(k)
            np.minimum.at(first, j, i)  # envelope: first row of each column
            length = np.arange(k) - first + 1
            jj = np.repeat(np.arange(k), length)
            offs = np.arange(jj.size) - np.repeat(np.cumsum(length) - length, length)
            ii = first[jj] + offs
            flat_out = (u + ii - jj) * k + jj
            self._band.append((flat_in, self._pos[sel], u, k, flat_out))
            rows_out.append(n_rows + ii)
            cols_out.append(idx[perm][jj])
            n_rows += k
        self.n_rows = n_rows
        self.rows = np.concatenate(rows_out) if rows_out else np.zeros(0, dtype=np.int64)
        self.cols = np.concatenate(cols_out) if cols_out else np.zeros(0, dtype=np.int64)
        self.nnz = self.rows.size
        self.last_shift = 0.0

    def values(self, data: np.ndarray) -> np.ndarray:
        out = []
        self.last_shift = 0.0
        for flat, src, g, k in self._dense:
            M = np.bincount(flat, weights=data[src], minlength=g * k * k).reshape(g, k, k)
            w, V = np.linalg.eigh(M)
            F = np.sqrt(np.maximum(w, 0.0))[:, :, None] * np.swapaxes(V, 1, 2)  # F'F = M
            out.append(F.ravel())
        for flat_in, src, u, k, flat_out in self._band:
            ab = np.bincount(flat_in, weights=data[src], minlength=(u + 1) * k).reshape(u + 1, k)
            scale = max(float(np.abs(ab[u]).max()), 1e-300)
            for shift in SHIFTS:
                try:
                    shifted = ab.copy()
                    shifted[u] += shift * scale
                    U = sla.cholesky_banded(shifted, lower=False, check_finite=False)
                    break
                except np.linalg.LinAlgError:
                    continue
            else:
                raise np.linalg.LinAlgError("P is not positive semidefinite (Cholesky failed)")
            self.last_shift = max(self.last_shift, shift)
            out.append(U.ravel()[flat_out])
        return np.concatenate(out) if out else np.zeros(0)


def _scatter(rows: np.ndarray, n_rows: int, cols: np.ndarray, n_cols: int):
    """Constant maps for ``M @ z = R @ (vals * (C @ z))`` with M's entries (rows, cols)."""
    k = np.arange(rows.size)
    ones = np.ones(rows.size)
    C = sp.csr_matrix((ones, (k, cols)), shape=(rows.size, n_cols))
    R = sp.csr_matrix((ones, (rows, k)), shape=(n_rows, rows.size))
    return R, C


class CvxpyBackend(QPBackend):
    """The QP in cvxpy with vector Parameters, built once (DPP), any installed solver.

    Args:
        settings: ``solver`` (a cvxpy solver name; default the first installed of
            CLARABEL, OSQP, SCS), ``dense_block_max`` (largest component of P
            factorised densely), everything else is passed to the solver (on top of
            :data:`SOLVER_DEFAULTS`).
    """

    name = "cvxpy"

    def __init__(self, settings: dict[str, Any] | None = None):
        cp = _import_cvxpy()
        settings = dict(settings or {})
        installed = [s.upper() for s in cp.installed_solvers()]
        solver = settings.pop("solver", None)
        if solver is None:
            solver = next((s for s in PREFERRED_SOLVERS if s in installed), None)
            if solver is None:
                raise InputError(
                    f"QP back end 'cvxpy': none of {', '.join(PREFERRED_SOLVERS)} is installed "
                    f"(installed: {', '.join(installed) or 'none'}); install clarabel or osqp"
                )
        solver = str(solver).upper()
        if solver not in installed:
            raise InputError(
                f"QP back end 'cvxpy': unknown or not installed solver {solver!r}; "
                f"installed: {', '.join(installed)}"
            )
        self.solver = solver
        self.dense_block_max = int(settings.pop("dense_block_max", DENSE_BLOCK_MAX))
        self.chunk_rows = int(settings.pop("chunk_rows", CHUNK_ROWS))
        self.solver_options = {**SOLVER_DEFAULTS.get(solver, {}), **settings}
        self._built = None
        self.builds = 0  # how often the cvxpy problem was (re)built
        self.last_shift = 0.0

    # ---- building -------------------------------------------------------------------
    def _signature(self, qp: QP):
        return (
            qp.P.shape,
            qp.A.shape,
            tuple(m.tobytes() for m in qp.bound_masks()),
        )

    def _same_pattern(self, qp: QP) -> bool:
        b = self._built
        return (
            b["signature"] == self._signature(qp)
            and np.array_equal(b["P_indptr"], qp.P.indptr)
            and np.array_equal(b["P_indices"], qp.P.indices)
            and np.array_equal(b["A_indptr"], qp.A.indptr)
            and np.array_equal(b["A_indices"], qp.A.indices)
        )

    def _build(self, qp: QP) -> None:
        cp = _import_cvxpy()
        n = qp.P.shape[0]
        m = qp.A.shape[0]
        K = self.chunk_rows
        eq, up, lo, ub, lb = qp.bound_masks()
        factor = _Factor(qp.P, self.dense_block_max)
        z = cp.Variable(n, name="z")
        t = cp.Variable(name="t")
        c = cp.Parameter(n, name="c")
        cons = [t == c @ z]
        assign: list[tuple[Any, str, np.ndarray]] = []  # (parameter, source, index)
        duals: list[tuple[Any, str, np.ndarray, float]] = []  # (constraint, y|yb, index, sign)
        # ---- 0.5 z'Pz = 0.5 |F z|^2, F's rows in chunks
        obj = t
        order = np.argsort(factor.rows, kind="stable")
        fr, fc = factor.rows[order], factor.cols[order]
        # chunk boundaries fall between F's rows, never inside one
        f_start = np.searchsorted(fr, np.arange(0, factor.n_rows + K, K)) if factor.nnz else []
        for s0, s1 in itertools.pairwise(f_start):
            if s1 <= s0:
                continue
            rows_c = fr[s0:s1]
            _, loc = np.unique(rows_c, return_inverse=True)
            R, C = _scatter(loc, int(loc.max()) + 1, fc[s0:s1], n)
            f = cp.Parameter(int(s1 - s0))
            obj = obj + 0.5 * cp.sum_squares(R @ cp.multiply(f, C @ z))
            assign.append((f, "F", order[s0:s1]))
        # ---- rows with a finite bound only, in chunks of K rows
        A = qp.A.tocoo()  # coo of a csc keeps the order of A.data
        rows_used = np.flatnonzero(eq | up | lo)
        by_row = np.argsort(A.row, kind="stable")
        row_start = np.searchsorted(A.row[by_row], np.arange(m + 1))
        for k0 in range(0, rows_used.size, K):
            rws = rows_used[k0 : k0 + K]
            pos = np.concatenate([by_row[row_start[r] : row_start[r + 1]] for r in rws])
            if pos.size:
                loc = np.searchsorted(rws, A.row[pos])
                R, C = _scatter(loc, rws.size, A.col[pos], n)
                a = cp.Parameter(pos.size)
                Az = R @ cp.multiply(a, C @ z)
                assign.append((a, "A", pos))
            else:
                Az = cp.Constant(np.zeros(rws.size))
            for mask, src, sign in ((eq, "u", 0.0), (up, "u", 1.0), (lo, "l", -1.0)):
                sel = np.flatnonzero(mask[rws])
                if not sel.size:
                    continue
                b = cp.Parameter(sel.size)
                if sign == 0.0:
                    con = Az[sel] == b
                elif sign > 0:
                    con = Az[sel] <= b
                else:
                    con = Az[sel] >= b
                cons.append(con)
                assign.append((b, src, rws[sel]))
                duals.append((con, "y", rws[sel], sign if sign else 1.0))
        # ---- finite variable bounds, in chunks
        for mask, src, sign in ((ub, "ub", 1.0), (lb, "lb", -1.0)):
            idx_all = np.flatnonzero(mask)
            for k0 in range(0, idx_all.size, K):
                idx = idx_all[k0 : k0 + K]
                b = cp.Parameter(idx.size)
                con = z[idx] <= b if sign > 0 else z[idx] >= b
                cons.append(con)
                assign.append((b, src, idx))
                duals.append((con, "yb", idx, sign))
        prob = cp.Problem(cp.Minimize(obj), cons)
        self._built = {
            "signature": self._signature(qp),
            "P_indptr": qp.P.indptr.copy(),
            "P_indices": qp.P.indices.copy(),
            "A_indptr": qp.A.indptr.copy(),
            "A_indices": qp.A.indices.copy(),
            "factor": factor,
            "prob": prob,
            "z": z,
            "c": c,
            "assign": assign,
            "duals": duals,
        }
        self.builds += 1

    def _assign(self, qp: QP) -> None:
        b = self._built
        b["c"].value = np.asarray(qp.c, float)
        src = {
            "A": np.asarray(qp.A.data, float),
            "u": np.asarray(qp.u, float),
            "l": np.asarray(qp.l, float),
            "ub": np.asarray(qp.ub, float),
            "lb": np.asarray(qp.lb, float),
        }
        if b["factor"].nnz:
            src["F"] = b["factor"].values(np.asarray(qp.P.data, float))
            self.last_shift = b["factor"].last_shift
        for param, key, idx in b["assign"]:
            param.value = src[key][idx]

    # ---- solving --------------------------------------------------------------------
    def solve(self, qp: QP, z0=None, y0=None) -> QPResult:
        cp = _import_cvxpy()
        t0 = time.perf_counter()
        n = qp.P.shape[0]
        m = qp.A.shape[0]
        if self._built is None or not self._same_pattern(qp):
            self._build(qp)
        b = self._built
        try:
            self._assign(qp)
        except np.linalg.LinAlgError:
            return QPResult(
                "failed", np.zeros(n), np.zeros(m), np.zeros(n), 0, time.perf_counter() - t0
            )
        prob = b["prob"]
        try:
            prob.solve(solver=self.solver, warm_start=True, **self.solver_options)
            status = _cvxpy_status(prob.status)
        except cp.error.SolverError:
            status = "failed"
        elapsed = time.perf_counter() - t0
        stats = prob.solver_stats
        iters = int(stats.num_iters) if stats is not None and stats.num_iters is not None else 0
        zval = b["z"].value
        if status not in ("solved", "inaccurate") or zval is None or not np.all(np.isfinite(zval)):
            if status in ("solved", "inaccurate"):
                status = "failed"
            return QPResult(status, np.zeros(n), np.zeros(m), np.zeros(n), iters, elapsed)
        y = np.zeros(m)
        yb = np.zeros(n)
        # cvxpy's Lagrangian is f + mu'(lhs - rhs) for lhs <= rhs and lhs == rhs,
        # with mu >= 0 for inequalities; "a >= b" is "b <= a", hence the sign -1.
        out = {"y": y, "yb": yb}
        for con, key, idx, sign in b["duals"]:
            out[key][idx] += sign * np.asarray(con.dual_value, float)
        return QPResult(status, np.asarray(zval, float).copy(), y, yb, iters, elapsed)


def _cvxpy_status(status: str) -> str:
    s = str(status).lower()
    if s == "optimal":
        return "solved"
    if s == "optimal_inaccurate":
        return "inaccurate"
    if "infeasible" in s:
        return "infeasible"
    if s == "user_limit":
        return "max_iterations"
    return "failed"
