"""Active-set warm start of the SQP's elastic QP: one sparse LDL' per guess.

Between SQP iterations, and from one replan to the next, the QP keeps its pattern
and mostly its active set.  Given a guess of that set, the QP's solution is the
solution of one linear (KKT) system, which a sparse LDL' factorisation (``qdldl``,
OSQP's own, with the symbolic analysis done once) solves in a fraction of an
interior-point solve.  :class:`ActiveSetQP` therefore

1. takes the active set of the last solution it returned (or of the warm start
   ``z0, y0`` it is given),
2. solves the equality-constrained QP on it and *verifies* the result against all
   of the QP's optimality conditions (primal feasibility of every row and bound,
   dual signs, multipliers within the l1 weight); a verified point is the QP's
   solution, exact to the factorisation's accuracy,
3. otherwise updates the guess as a primal-dual active-set method (rows and bounds
   that are violated enter, those with multipliers of the wrong sign leave, rows
   whose multiplier exceeds the l1 weight turn elastic), for a few rounds,
4. and falls back to the inner back end (Clarabel, OSQP, cvxpy) when that does not
   settle (or the rounds diverge: twice the changes of the round before), and
   polishes the inner solution by the same rounds from its active set.

The elastic slacks are not unknowns of the linear system: a row is inactive
(multiplier 0), active (row at its bound, multiplier free within the l1 weight) or
elastic (multiplier fixed at +-nu, the slack takes the violation), so the system
has the step d and the row multipliers only (dimension n_d + m).  Variables at a
bound (variable bounds and the trust-region box) are fixed.  The matrix keeps one
pattern: an inactive row or a fixed variable keeps its entries as explicit zeros
with a unit diagonal, so the factorisation's symbolic analysis is reused.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from functools import cached_property

import numpy as np
import qdldl
import scipy.sparse as sp

from seqlap.sqp import local_qp
from seqlap.sqp import states as st
from seqlap.sqp.backends import QPBackend, QPResult
from seqlap.sqp.local_qp import MAX_SHARE, local_solve, stretches
from seqlap.sqp.qp import QP, SymmetricUpper, refined_solve, sym_matvec


def _bound_tol(tol: float, b: np.ndarray) -> np.ndarray:
    """Tolerance tol * max(1, |b|) for bounds b (infinite bounds count as 0)."""
    return tol * np.maximum(1.0, np.abs(np.where(np.isfinite(b), b, 0.0)))


#: With local QPs, a remembered set whose first round proposes more changes than
#: this goes to the local QP at once (on stretches over ``MAX_SHARE`` of the lap it
#: goes to the inner back end, see :meth:`ActiveSetQP._rounds`).  Measured on the
#: Berlin replans (oil spot, rain onset, wet apex; 40 QPs): of the sets whose first
#: round proposed up to 10 changes 8 of 9 verified within 6 rounds, of those with
#: more than 10 one of 31 (17 changes, 3 rounds); each failed round costs a
#: factorisation (10-15 ms).
LOCAL_AFTER = 16


class ActiveSetQP(QPBackend):
    """Active-set solves of the Sl1QP of :mod:`seqlap.sqp.qp`, inner back end as fallback.

    Args:
        inner: the back end that solves a QP whose active set is not known.
        max_rounds: active-set updates tried before falling back.
        tol_primal, tol_dual: tolerances of the verification (absolute, the QP's
            scaled units; a scale of max(1, |bound|) or max(1, nu) applies).  A
            multiplier may have the wrong sign by tol_dual (it is then zeroed): the
            regularised solves leave noise of ~1e-7 on the multipliers of weakly
            active rows, and a tighter test made those rows flip in and out for
            ever (measured on a Berlin window).
        delta: regularisation of the multiplier block for the factorisation; the
            solution is refined against the unregularised system.
        careful: when the rounds diverge, go back a round and apply at most one
            change per interval (see :meth:`_rounds`) before falling back.
        local: makes a back end for the local QPs of :mod:`seqlap.sqp.local_qp`
            (a new pattern each time): when the rounds from a remembered set do not
            settle, the QP is solved on the stretches where their first round
            proposed changes, the rest of the lap kept at the guess and condensed
            out, before the inner back end is called on the whole QP.  None: no
            local QPs.

    ``stats`` counts QPs solved by the warm active set, by later rounds, by a local
    QP, by the inner back end, and polished inner solutions; ``careful`` counts the rounds'
    retreats to one change per interval (see :meth:`_rounds`).
    """

    def __init__(
        self,
        inner: QPBackend,
        max_rounds: int = 6,
        tol_primal: float = 1e-9,
        tol_dual: float = 1e-7,
        delta: float = 1e-10,
        careful: bool = True,
        local: Callable[[], QPBackend] | None = None,
    ):
        self.inner = inner
        self.local = local
        self.name = f"{inner.name}+active-set"
        self.max_rounds = int(max_rounds)
        self.tol_primal, self.tol_dual = float(tol_primal), float(tol_dual)
        self.delta = float(delta)
        self.careful = bool(careful)
        self._layout: _KKTLayout | None = None
        self._rows: np.ndarray | None = None
        self._bounds: np.ndarray | None = None
        self._seed: np.ndarray | None = None
        self.stats = {
            "warm": 0, "rounds": 0, "local": 0, "inner": 0, "polished": 0, "careful": 0,
        }  # fmt: skip
        # with local QPs: the first round's rows, bounds and the stretches (interval
        # mask) around its proposed changes
        self._first: tuple | None = None

    def forget(self) -> None:
        """Drop the remembered active set (the next QP starts from the inner solver)."""
        self._rows = self._bounds = None
        self._seed = None

    def seed(self, y: np.ndarray) -> None:
        """Row multipliers (m,) to guess the next QP's active set from, when the layer
        holds none (a new layer, or after :meth:`forget`): rows by their multipliers
        and their values at no step (a row violated there is held at its bound, not
        elastic: the step is to meet it), bounds by their values only (the
        multipliers of the variables' bounds are not known).  A warm start from a
        plan solved elsewhere (IPOPT's, or one adopted by a planner) then starts
        from that plan's active set instead of calling the inner back end."""
        if self._rows is None:
            self._seed = np.asarray(y, dtype=float)

    def solve(self, qp: QP, z0=None, y0=None) -> QPResult:
        t0 = time.perf_counter()
        if self._layout is None or not self._layout.fits(qp):
            self._layout = _KKTLayout(qp)
            self._rows = self._bounds = None  # a seed stays: it is for this QP
        lay = self._layout
        if self._rows is None and self._seed is not None and self._seed.shape == qp.l.shape:
            no_step = np.zeros(qp.n_d)
            rows, self._bounds = lay.classify(qp, no_step, self._seed, no_step)
            # a row violated at no step is to be met by the step: held, not elastic
            eq = qp.equality_rows
            rows = np.where(rows == st.ELASTIC_LO, np.where(eq, st.EQUAL, st.LOWER), rows)
            self._rows = np.where(rows == st.ELASTIC_HI, np.where(eq, st.EQUAL, st.UPPER), rows)
        elif z0 is not None and y0 is not None and self._rows is None:
            self._rows, self._bounds = lay.classify(qp, z0[: qp.n_d], y0, _bound_duals(qp, z0, y0))
        self._seed = None
        n_lin = 0
        if self._rows is not None:
            self._first = None
            out = self._rounds(qp, self._rows, self._bounds)
            n_lin += out[-1]
            if out[0] is not None:
                self.stats["warm" if out[-1] == 1 else "rounds"] += 1
                return self._result(qp, out, n_lin, t0)
            if self.local is not None and self._first is not None:
                out, n_local = self._local(qp, *self._first)
                n_lin += n_local
                if out is not None:
                    self.stats["local"] += 1
                    return self._result(qp, out, n_lin, t0)
        res = self.inner.solve(qp, z0, y0)
        self.stats["inner"] += 1
        if res.status not in ("solved", "inaccurate", "max_iterations"):
            self.forget()
            return res
        # polish: the inner solution's active set, solved exactly (an interior-point
        # solution of a degenerate QP spreads multipliers over weakly active rows;
        # the SQP was measured to converge in 6 iterations from the polished vertex
        # solutions against 13 from Clarabel's own on the Berlin wet-apex replan)
        rows, bounds = lay.classify(qp, res.z[: qp.n_d], res.y, res.y_bounds[: qp.n_d])
        out = self._rounds(qp, rows, bounds, guess=False)
        n_lin += out[-1]
        if out[0] is not None:
            self.stats["polished"] += 1
            return self._result(qp, out, n_lin + res.iterations, t0)
        if res.status == "solved":
            self._rows, self._bounds = rows, bounds
        else:
            self.forget()
        return QPResult(
            res.status, res.z, res.y, res.y_bounds, res.iterations + n_lin,
            time.perf_counter() - t0,
        )  # fmt: skip

    def _cut_for_local(self, qp: QP) -> bool:
        """Local QPs are on and the QP has enough intervals for cutting the rounds
        short in their favour to pay (``local_qp.MIN_BLOCKS``)."""
        return self.local is not None and qp.blocks >= local_qp.MIN_BLOCKS

    def _local(self, qp: QP, rows: np.ndarray, bounds: np.ndarray, win: np.ndarray):
        """The QP solved on the stretches ``win`` (interval mask) with the guess (rows,
        bounds) kept elsewhere (:func:`seqlap.sqp.local_qp.local_solve`), then
        verified on the whole QP by the rounds: (rounds' result or None, KKT
        solves).  When those rounds do not verify, the stretches grow by the
        intervals where their first round proposed changes, once.

        Measured on the 25 QPs of the Berlin oil-spot replan whose remembered set did
        not verify: 21 verified after one local QP (stretches of 27-169 of the 776
        intervals) and two more rounds, the same QP objective as PIQP's to 5e-9; a
        local QP took 50-150 ms where PIQP took 150-290 ms on the whole QP.
        """
        n_lin = 0
        for _ in range(2):
            found = local_solve(self._layout, qp, rows, bounds, win, self.local(), self.delta)
            if found is None:
                return None, n_lin
            self._first = None
            out = self._rounds(qp, *found, guess=False)
            n_lin += out[-1]
            if out[0] is not None:
                return out, n_lin
            if self._first is None:
                return None, n_lin
            win = win | self._first[2]
        return None, n_lin

    def _result(self, qp: QP, out, iterations: int, t0: float) -> QPResult:
        d, y, yb, rows, bounds, _ = out
        # multipliers within the tolerance of the wrong sign are zero
        y = np.where(rows == st.LOWER, np.minimum(y, 0.0), y)
        y = np.where(rows == st.UPPER, np.maximum(y, 0.0), y)
        pinned = qp.lb[: qp.n_d] == qp.ub[: qp.n_d]
        yb = np.where((bounds == st.AT_LB) & ~pinned, np.minimum(yb, 0.0), yb)
        yb = np.where(bounds == st.AT_UB, np.maximum(yb, 0.0), yb)
        self._rows, self._bounds = rows, bounds
        z, y_bounds = self._layout.full_solution(qp, d, y, yb)
        return QPResult("solved", z, y, y_bounds, iterations, time.perf_counter() - t0)

    def _rounds(self, qp: QP, rows: np.ndarray, bounds: np.ndarray, guess: bool = True):
        """Primal-dual active-set rounds from (rows, bounds); (d, y, yb, rows, bounds,
        n_solves) when a guess verifies, else (None, ..., n_solves).

        With ``guess`` (a remembered or seeded set, not the back end's solution to
        polish), a first round that proposes more changes than the QP has intervals
        ends the rounds at once: on the Berlin replans that saved 5 of the rain
        onset's 22 solves in failed rounds and 209 of the oil-spot window's 615
        (1.4 s of 16 s), with the same QPs verified and the same iterates.  With
        local QPs, so does a first round whose changes lie on stretches over
        ``MAX_SHARE`` of the intervals (no local QP follows either): side by side,
        the rain onset 2.15 -> 1.86 s and the wet-apex window 0.31 -> 0.26 s, the
        same iterates.

        When the changes of a round, all applied at once, leave the working set
        dependent (the next KKT solve inexact), the rounds go back one round and make
        only its most violated change, and from then on at most one change per
        interval.  Measured on the Berlin 500 m wet-apex window: the third of its
        three back-end calls is avoided (19 changes made the set dependent, one
        change at a time verified in four solves), 0.27 s -> 0.19 s; the oil-spot
        window 11.2 s -> 9.9 s, the same iterates; the full-lap replans the same
        back-end calls.  When a round's changes make the next round's changes grow
        (the working set nearly dependent), the rounds go back one round and apply
        at most one change per interval from then on (``qp.blocks``), before they
        give up.  Measured on the Berlin wet-apex replan: five changes in
        one interval (both force bounds, a Kamm row and two rate rows) turned 10
        changes into 407, then 2,369, with multipliers of 4e10; one change per
        interval verified in three rounds, where the inner back end took 0.34 s.
        """
        lay = self._layout
        n_changed = np.inf
        seen: set[bytes] = set()
        careful = False
        last = None  # the round before: (rows, bounds, proposed rows, bounds, scores, changes)
        for k in range(self.max_rounds):
            sol = lay.solve(qp, rows, bounds, self.delta)
            if sol is None:
                return None, None, None, None, None, k + 1
            d, y, yb, rows, exact = sol
            seen.add(rows.tobytes() + bounds.tobytes())
            new_rows, new_bounds, row_score, bound_score = lay.update(
                qp, d, y, yb, rows, bounds, self.tol_primal, self.tol_dual
            )
            if k == 0 and self.local is not None and qp.blocks > 0:
                blocks = np.concatenate(
                    [
                        np.flatnonzero(new_rows != rows) // (rows.size // qp.blocks),
                        np.flatnonzero(new_bounds != bounds) // (bounds.size // qp.blocks),
                    ]
                )
                self._first = (rows, bounds, stretches(blocks, qp.blocks))
            if np.array_equal(new_rows, rows) and np.array_equal(new_bounds, bounds):
                if not exact:
                    break
                return d, y, yb, rows, bounds, k + 1
            changed = int(np.sum(new_rows != rows) + np.sum(new_bounds != bounds))
            if not exact and not careful and self.careful and last is not None and qp.blocks > 0:
                # the last round's changes, applied together, left the working set
                # dependent: go back and make only the most violated of them
                careful = True
                self.stats["careful"] += 1
                rows, bounds = _best_changes(*last[:-1], 1)
                n_changed = last[-1]
                continue
            if guess and k == 0 and self._first is not None and self._first[2].mean() > MAX_SHARE:
                # changes all over the QP, too wide for a local QP: the inner back end
                # at once (measured on the Berlin replans and their 500 m windows, 42
                # such QPs: the rounds verified none, in 90 KKT solves)
                break
            if guess and k == 0 and self._cut_for_local(qp) and changed > LOCAL_AFTER:
                # many changes: the rounds rarely settle, the local QP usually does
                break
            if guess and k == 0 and 0 < qp.blocks < changed:
                # more changes than intervals at the first round: a flood, not a
                # correction of the guess (measured on the Berlin replans: every such
                # start diverged, e.g. 3,601, then 10,548 changes; none that verified
                # began with more than 134 on the lap's 776 intervals)
                break
            if changed > max(2 * n_changed, 20):
                # the rounds diverge (measured: 35, 176, 1650, ... changes)
                if careful or not self.careful or last is None or qp.blocks <= 0:
                    break
                careful = True
                self.stats["careful"] += 1
                rows, bounds, new_rows, new_bounds, row_score, bound_score, changed = last
            proposal = (rows, bounds, new_rows, new_bounds, row_score, bound_score, changed)
            if careful:
                new_rows, new_bounds = _best_changes(*proposal[:-1], qp.blocks)
            if new_rows.tobytes() + new_bounds.tobytes() in seen:
                # a cycle (measured on a window's pinned entry: two rows and a bound
                # flipping together): make only the most violated change
                new_rows, new_bounds = _best_changes(*proposal[:-1], 1)
            last = proposal
            n_changed = changed
            rows, bounds = new_rows, new_bounds
        return None, None, None, None, None, k + 1


def _best_changes(rows, bounds, new_rows, new_bounds, row_score, bound_score, nb: int):
    """(rows, bounds) with only the change of the largest score in each of
    ``nb`` equal blocks of rows and variables applied (1: one change)."""
    mr = rows.size // nb
    ch = np.hstack([(new_rows != rows).reshape(nb, -1), (new_bounds != bounds).reshape(nb, -1)])
    score = np.where(
        ch, np.hstack([row_score.reshape(nb, -1), bound_score.reshape(nb, -1)]), -np.inf
    )
    blk = np.nonzero(ch.any(axis=1))[0]
    j = np.argmax(score[blk], axis=1)
    rows, bounds = rows.copy(), bounds.copy()
    is_row = j < mr
    ri = blk[is_row] * mr + j[is_row]
    rows[ri] = new_rows[ri]
    bi = blk[~is_row] * (bounds.size // nb) + j[~is_row] - mr
    bounds[bi] = new_bounds[bi]
    return rows, bounds


class _StepView:
    """The step's columns of one QP's A and P (views of the leading columns), with
    what the rounds need of them prepared once: A_d' and |A_d|, and P_d as a
    symmetric product (and, on first use, what the local QPs need)."""

    def __init__(self, lay: _KKTLayout, qp: QP):
        self.qp = qp
        A, P, nd = qp.A, qp.P, lay.n_d
        self.A_d = sp.csc_matrix(
            (A.data[: lay.nnz_Ad], A.indices[: lay.nnz_Ad], A.indptr[: nd + 1]),
            shape=(lay.m, nd),
        )
        self.A_dT = self.A_d.T
        self.A_abs = abs(self.A_d)
        self.P_upper = sp.csc_matrix((P.data, P.indices, P.indptr[: nd + 1]), shape=(nd, nd))
        self.P_d = SymmetricUpper(self.P_upper)

    @cached_property
    def A_d_rows(self) -> sp.csr_matrix:
        """A_d by rows (for the local QPs, prepared on first use)."""
        return self.A_d.tocsr()

    @cached_property
    def P_sym(self) -> sp.csc_matrix:
        """P_upper + P_upper' (the diagonal doubled; for the local QPs' couplings)."""
        return (self.P_upper + self.P_upper.T).tocsc()


def _bound_duals(qp: QP, z: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Step-bound duals implied by stationarity at (z, y): -(P z + c + A' y) on d."""
    return -(sym_matvec(qp.P, z) + qp.c + qp.A.T @ y)[: qp.n_d]


class _KKTLayout:
    """The fixed pattern of the active-set KKT matrix of one QP structure.

    Upper triangle of [[P_dd, A_d'], [A_d, -D]] in CSC (dimension n_d + m), every
    diagonal entry present; maps from the QP's P and A data to its entries.
    """

    def __init__(self, qp: QP):
        nd, m = qp.n_d, qp.A.shape[0]
        self.n_d, self.m = nd, m
        self.shape_P, self.nnz_P, self.nnz_A = qp.P.shape, qp.P.nnz, qp.A.nnz
        P, A = qp.P, qp.A
        if not (P.has_sorted_indices and A.has_sorted_indices):
            raise ValueError("P and A need sorted CSC indices")
        # slacks: which row each slack column serves, with its sign
        As = A[:, nd:].tocsc()
        if np.any(np.diff(As.indptr) != 1):
            raise ValueError("every slack column must serve exactly one row")
        s_row, s_sign = As.indices, As.data
        self.slack_lo = np.full(m, -1)  # slack that lifts a row above its lower bound
        self.slack_hi = np.full(m, -1)
        self.slack_lo[s_row[s_sign > 0]] = np.nonzero(s_sign > 0)[0]
        self.slack_hi[s_row[s_sign < 0]] = np.nonzero(s_sign < 0)[0]
        # the step's columns lead both matrices, and P has none for the slacks
        self.nnz_Pd, self.nnz_Ad = int(P.indptr[nd]), int(A.indptr[nd])
        if self.nnz_Pd != P.nnz:
            raise ValueError("the slacks must not enter P")
        self.pr = P.indices[: self.nnz_Pd]
        self.pc = np.repeat(np.arange(nd), np.diff(P.indptr[: nd + 1]))
        if np.any(self.pr > self.pc):
            raise ValueError("P must be upper triangular")
        self.ar = A.indices[: self.nnz_Ad]
        self.ac = np.repeat(np.arange(nd), np.diff(A.indptr[: nd + 1]))
        dim = nd + m
        rows = np.concatenate([self.pr, self.ac, np.arange(dim)])
        cols = np.concatenate([self.pc, nd + self.ar, np.arange(dim)])
        # distinct (row, col) in CSC order and each entry's position (the top diagonal
        # adds to P's diagonal)
        key = cols.astype(np.int64) * dim + rows
        uniq, pos = np.unique(key, return_inverse=True)
        self.entry_pos = pos
        self.n_kkt = uniq.size
        self.diag_bot = pos[self.nnz_Pd + self.nnz_Ad + nd :]
        ucols = uniq // dim
        self.indices = (uniq % dim).astype(np.int32)
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(ucols, minlength=dim))]).astype(
            np.int32
        )
        self.dim = dim
        self._solver = None
        self._K0: SymmetricUpper | None = None
        self._last_view: _StepView | None = None

    def fits(self, qp: QP) -> bool:
        return (
            qp.n_d == self.n_d
            and qp.A.shape[0] == self.m
            and qp.P.shape == self.shape_P
            and qp.P.nnz == self.nnz_P
            and qp.A.nnz == self.nnz_A
        )

    # ---- one linear solve ---------------------------------------------------------------
    def step_view(self, qp: QP) -> _StepView:
        """The step's parts of ``qp``, built once per QP for all its rounds."""
        if self._last_view is None or self._last_view.qp is not qp:
            self._last_view = _StepView(self, qp)
        return self._last_view

    def solve(self, qp: QP, rows: np.ndarray, bounds: np.ndarray, delta: float):
        """(d, y, yb, rows, exact) of the equality-constrained QP on (rows, bounds),
        rows as settled (see :meth:`_settle_fixed_rows`).  ``exact`` is False when
        the system could not be solved to 1e-9 (dependent active rows with
        incompatible targets): the regularised solution then still points the
        next round the way (its large multipliers turn such rows elastic).  None
        when the factorisation fails."""
        nd = self.n_d
        d_fix = self.fixed_values(qp, bounds)
        system = self.factor(qp, rows, bounds, delta, d_fix)
        if system is None:
            return None
        rows, free, active, y_fix = system
        v = self.step_view(qp)
        target = np.where(rows == st.LOWER, qp.l, qp.u)
        target = np.where(active, target, 0.0)
        # right-hand side of the reduced system
        rhs_top = -qp.c[:nd] - v.P_d @ d_fix - v.A_dT @ y_fix
        rhs_top = np.where(free, rhs_top, d_fix)
        rhs_bot = np.where(active, target - v.A_d @ d_fix, -y_fix)
        out = self.solve_factored(np.concatenate([rhs_top, rhs_bot]))
        if out is None:
            return None
        x, exact = out
        d, y = x[:nd], x[nd:]
        y = np.where(active, y, y_fix)
        yb = -(v.P_d @ d + qp.c[:nd] + v.A_dT @ y)
        yb = np.where(free, 0.0, yb)
        return d, y, yb, rows, exact

    @staticmethod
    def fixed_values(qp: QP, bounds: np.ndarray) -> np.ndarray:
        """(n_d,) the values of the variables at a bound (0 for the free ones)."""
        nd = bounds.size
        return np.select([bounds == st.AT_LB, bounds == st.AT_UB], [qp.lb[:nd], qp.ub[:nd]], 0.0)

    def matrix(self, qp: QP, rows: np.ndarray, bounds: np.ndarray, delta: float, d_fix):
        """The KKT matrix on (rows, bounds), regularised by ``delta`` on the multiplier
        block (upper triangle, CSC, on the fixed pattern), with the settled rows,
        the free and active masks and the fixed multipliers of the elastic rows."""
        nd = self.n_d
        free = bounds == st.FREE
        v = self.step_view(qp)
        rows = self._settle_fixed_rows(qp, rows, free, v, d_fix)
        active = st.held(rows)
        y_fix = np.zeros(self.m)
        y_fix[rows == st.ELASTIC_LO] = -qp.c[nd + self.slack_lo[rows == st.ELASTIC_LO]]
        y_fix[rows == st.ELASTIC_HI] = qp.c[nd + self.slack_hi[rows == st.ELASTIC_HI]]
        pv = v.P_upper.data * (free[self.pr] & free[self.pc])
        av = v.A_d.data * (active[self.ar] & free[self.ac])
        diag = np.concatenate([np.where(free, 0.0, 1.0), np.where(active, -delta, -1.0)])
        vals = np.concatenate([pv, av, diag])
        data = np.bincount(self.entry_pos, weights=vals, minlength=self.n_kkt)
        K = sp.csc_matrix((data, self.indices, self.indptr), shape=(self.dim, self.dim))
        return K, rows, free, active, y_fix

    def factor(self, qp: QP, rows: np.ndarray, bounds: np.ndarray, delta: float, d_fix):
        """Factorise the KKT matrix of :meth:`matrix`: (settled rows, free mask, active
        mask, fixed multipliers of the elastic rows), or None when the
        factorisation fails.  Later :meth:`solve_factored` calls solve with it."""
        K, rows, free, active, y_fix = self.matrix(qp, rows, bounds, delta, d_fix)
        try:
            if self._solver is None:
                self._solver = qdldl.Solver(K, upper=True)
            else:
                self._solver.update(K, upper=True)
        except (ValueError, RuntimeError):
            return None
        self._K0 = SymmetricUpper(self.unregularised(K, active))
        return rows, free, active, y_fix

    def unregularised(self, K: sp.csc_matrix, active: np.ndarray) -> sp.csc_matrix:
        """The matrix K of :meth:`matrix` without its regularisation (0 on the held
        rows' diagonal), to refine solutions against; its own data, the layout's
        pattern arrays (copy it before changing its pattern)."""
        data = K.data.copy()
        data[self.diag_bot] = np.where(active, 0.0, -1.0)
        return sp.csc_matrix((data, self.indices, self.indptr), shape=(self.dim, self.dim))

    def solve_factored(self, rhs: np.ndarray):
        """(x, exact) of the system last factorised by :meth:`factor`, refined against
        the unregularised matrix; ``exact``: residual within 1e-9 of max(1, |rhs|).
        None when the solution is not finite."""
        try:
            x, res = refined_solve(self._solver.solve, self._K0, rhs, steps=4, stop_tol=1e-12)
        except (ValueError, RuntimeError):
            return None
        if not np.all(np.isfinite(x)):
            return None
        return x, bool(res <= 1e-9)

    def _settle_fixed_rows(self, qp: QP, rows, free, v: _StepView, d_fix):
        """Rows guessed active whose variables are all fixed cannot be held at their
        bound (the system would be singular): inactive when the fixed values satisfy
        them, elastic (or inactive without a slack) when not."""
        act = st.held(rows)
        n_free = v.A_abs @ free.astype(float)
        stuck = act & (n_free == 0)
        if not stuck.any():
            return rows
        rows = rows.copy()
        r = v.A_d @ d_fix
        below = stuck & (r < qp.l) & (self.slack_lo >= 0)
        above = stuck & (r > qp.u) & (self.slack_hi >= 0)
        rows[stuck] = st.INACTIVE
        rows[below] = st.ELASTIC_LO
        rows[above] = st.ELASTIC_HI
        return rows

    # ---- active sets ----------------------------------------------------------------------
    def classify(self, qp: QP, d, y, yb):
        """Row and bound states that a solution (d, y, yb) points to."""
        nd = self.n_d
        tol = 1e-7
        r = self.step_view(qp).A_d @ d
        eq = qp.equality_rows
        sl, su = _bound_tol(tol, qp.l), _bound_tol(tol, qp.u)
        below = r < qp.l - sl
        above = r > qp.u + su
        at_lo = np.isfinite(qp.l) & ((y < -tol) | (np.abs(r - qp.l) <= sl))
        at_hi = np.isfinite(qp.u) & ((y > tol) | (np.abs(r - qp.u) <= su))
        rows = np.full(self.m, st.INACTIVE)
        rows[at_lo] = st.LOWER
        rows[at_hi & ~at_lo] = st.UPPER
        rows[at_hi & at_lo] = np.where(y[at_hi & at_lo] > 0, st.UPPER, st.LOWER)
        rows[eq] = st.EQUAL
        rows[below & (self.slack_lo >= 0)] = st.ELASTIC_LO
        rows[above & (self.slack_hi >= 0)] = st.ELASTIC_HI
        lb, ub = qp.lb[:nd], qp.ub[:nd]
        bl = np.isfinite(lb) & ((yb < -tol) | (d - lb <= _bound_tol(tol, lb)))
        bu = np.isfinite(ub) & ((yb > tol) | (ub - d <= _bound_tol(tol, ub)))
        bounds = np.full(nd, st.FREE)
        bounds[bl] = st.AT_LB
        bounds[bu & ~bl] = st.AT_UB
        bounds[lb == ub] = st.AT_LB  # pinned (a window's ends): fixed, either sign
        return rows, bounds

    def update(self, qp: QP, d, y, yb, rows, bounds, tol: float, tol_dual: float):
        """One primal-dual active-set update: (rows, bounds, row_score, bound_score),
        the scores measuring how far each state's condition is violated; unchanged
        states mean (d, y, yb) is the QP's solution."""
        nd = self.n_d
        r = self.step_view(qp).A_d @ d
        l, u = qp.l, qp.u
        sl, su = _bound_tol(tol, l), _bound_tol(tol, u)
        nu_lo = np.where(self.slack_lo >= 0, qp.c[nd + np.maximum(self.slack_lo, 0)], np.inf)
        nu_hi = np.where(self.slack_hi >= 0, qp.c[nd + np.maximum(self.slack_hi, 0)], np.inf)
        tol_lo = tol_dual * np.maximum(1.0, np.where(np.isfinite(nu_lo), nu_lo, 1.0))
        tol_hi = tol_dual * np.maximum(1.0, np.where(np.isfinite(nu_hi), nu_hi, 1.0))
        new = rows.copy()
        s = rows == st.INACTIVE
        new[s & (r > u + su)] = st.UPPER
        new[s & (r < l - sl)] = st.LOWER
        s = rows == st.UPPER
        new[s & (y < -tol_hi)] = st.INACTIVE
        new[s & (y > nu_hi + tol_hi)] = st.ELASTIC_HI
        s = rows == st.LOWER
        new[s & (y > tol_lo)] = st.INACTIVE
        new[s & (y < -nu_lo - tol_lo)] = st.ELASTIC_LO
        s = rows == st.EQUAL
        new[s & (y > nu_hi + tol_hi)] = st.ELASTIC_HI
        new[s & (y < -nu_lo - tol_lo)] = st.ELASTIC_LO
        eq = qp.equality_rows
        back = np.where(eq, st.EQUAL, st.UPPER)
        s = (rows == st.ELASTIC_HI) & (r < u - su)
        new[s] = back[s]
        back = np.where(eq, st.EQUAL, st.LOWER)
        s = (rows == st.ELASTIC_LO) & (r > l + sl)
        new[s] = back[s]
        lb, ub = qp.lb[:nd], qp.ub[:nd]
        slb, sub = _bound_tol(tol, lb), _bound_tol(tol, ub)
        nb = bounds.copy()
        f = bounds == st.FREE
        nb[f & (d > ub + sub)] = st.AT_UB
        nb[f & (d < lb - slb)] = st.AT_LB
        tol_b = tol_dual * max(1.0, float(np.max(np.abs(qp.c[:nd]), initial=0.0)))
        nb[(bounds == st.AT_UB) & (yb < -tol_b)] = st.FREE
        nb[(bounds == st.AT_LB) & (yb > tol_b)] = st.FREE
        nb[lb == ub] = st.AT_LB
        # how strongly each state is violated (for choosing one change in a cycle)
        prim = np.maximum(np.maximum(l - r, r - u), 0.0)
        back_in = np.select([rows == st.ELASTIC_HI, rows == st.ELASTIC_LO], [u - r, r - l], 0.0)
        dual = np.select(
            [rows == st.UPPER, rows == st.LOWER, rows == st.EQUAL],
            [
                np.maximum(-y, y - nu_hi),
                np.maximum(y, -y - nu_lo),
                np.maximum(y - nu_hi, -y - nu_lo),
            ],
            0.0,
        )
        row_score = np.where(rows == st.INACTIVE, prim, np.maximum(dual, back_in))
        bound_score = np.select(
            [bounds == st.FREE, bounds == st.AT_UB, bounds == st.AT_LB],
            [np.maximum(d - ub, lb - d), -yb, yb],
            0.0,
        )
        return new, nb, row_score, bound_score

    def full_solution(self, qp: QP, d, y, yb):
        """z = (d, slacks) and the bound duals of all variables (QPResult convention)."""
        nd = self.n_d
        r = self.step_view(qp).A_d @ d
        n_s = qp.P.shape[0] - nd
        s = np.zeros(n_s)
        lo_i = np.nonzero(self.slack_lo >= 0)[0]
        hi_i = np.nonzero(self.slack_hi >= 0)[0]
        s[self.slack_lo[lo_i]] = np.maximum(qp.l[lo_i] - r[lo_i], 0.0)
        s[self.slack_hi[hi_i]] = np.maximum(r[hi_i] - qp.u[hi_i], 0.0)
        ys = np.zeros(n_s)
        # slack stationarity: nu + sign*y + yb_s = 0 (sign +1 lifts, -1 lowers)
        ys[self.slack_lo[lo_i]] = -(qp.c[nd + self.slack_lo[lo_i]] + y[lo_i])
        ys[self.slack_hi[hi_i]] = -(qp.c[nd + self.slack_hi[hi_i]] - y[hi_i])
        return np.concatenate([d, s]), np.concatenate([yb, ys])
