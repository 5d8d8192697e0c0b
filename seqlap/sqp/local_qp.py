"""The QP solved on a few stretches of the lap, the rest condensed out exactly.

When the active-set rounds of :mod:`seqlap.sqp.active_set` do not settle, the guess
is usually wrong on a few stretches only (measured on the Berlin oil-spot replan:
20-100 wrong states on 20-40 intervals of 776), while its rounds diverge (the
equality-QP steps overshoot and the working set turns dependent).  Keeping the
guess outside those stretches and solving the QP on them alone gives the right
active set there, and the whole QP verifies in one or two more KKT solves.

With the guess's active set fixed outside the stretches, the outside is an
equality-constrained QP whose solution is an affine function of the few
*interface* variables that it shares with the stretches (the step at their ends).
One sparse LDL' per chain of the outside (between two stretches) and one solve per
interface variable give that function, and the outside's optimal objective becomes a dense quadratic
in the interface variables (a Schur complement).  The local QP is then the
stretches' own variables, rows and bounds plus that quadratic; the inner back end
(PIQP) solves it in a fraction of the time of the whole lap's QP.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import qdldl
import scipy.sparse as sp

from seqlap.sqp import states as st
from seqlap.sqp.backends import QPBackend
from seqlap.sqp.qp import QP, refined_solve

if TYPE_CHECKING:
    from seqlap.sqp.active_set import _KKTLayout

#: Intervals added on either side of each interval where the guess is wrong.
MARGIN_BLOCKS = 6
#: Gaps between two stretches up to this many intervals are solved with them (the
#: guess on such a short chain rarely fits both ends: measured on the Berlin
#: oil-spot replan, gaps of 1-12 intervals made the outside's system singular).
MIN_GAP_BLOCKS = 2 * MARGIN_BLOCKS
#: Fewest intervals for which a remembered set with many changes goes to the local
#: QP at once (``active_set.LOCAL_AFTER``); smaller QPs try their rounds first.  On
#: a 500 m window (167 intervals at ds 3 m) PIQP solves the whole QP in about 30 ms,
#: and rounds cut short there cost more than they saved: the wet-apex window's
#: replan took 0.23 s against 0.19 s without local QPs (Berlin, side by side); on
#: the 776-interval lap a whole QP takes PIQP 150-290 ms.
MIN_BLOCKS = 300
#: Largest share of the intervals the stretches may cover (beyond it, the whole QP
#: goes to the inner back end: the condensing would not pay).
MAX_SHARE = 0.5


def stretches(blocks: np.ndarray, n_blocks: int, margin: int | None = None) -> np.ndarray:
    """(n_blocks,) mask of the intervals within ``margin`` (default
    ``MARGIN_BLOCKS``) of any of ``blocks`` (interval indices, cyclic), with gaps
    of up to ``MIN_GAP_BLOCKS`` between two stretches filled."""
    margin = MARGIN_BLOCKS if margin is None else margin
    mask = np.zeros(n_blocks, dtype=bool)
    b = np.unique(np.asarray(blocks, dtype=int))
    if b.size == 0:
        return mask
    offs = np.arange(-margin, margin + 1)
    mask[(b[:, None] + offs[None, :]) % n_blocks] = True
    if mask.all():
        return mask
    # runs of False (cyclic): fill the short ones
    start = int(np.argmin(mask))  # a False interval to start from
    rolled = np.roll(mask, -start)
    edges = np.flatnonzero(np.diff(np.concatenate([[1], rolled.astype(int), [1]])))
    for a, e in zip(edges[::2], edges[1::2], strict=True):
        if e - a <= MIN_GAP_BLOCKS:
            rolled[a:e] = True
    return np.roll(rolled, start)


def local_solve(
    lay: _KKTLayout,
    qp: QP,
    rows: np.ndarray,
    bounds: np.ndarray,
    win_blocks: np.ndarray,
    inner: QPBackend,
    delta: float,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Active set of ``qp`` from the guess (rows, bounds) outside ``win_blocks`` and
    the local QP's solution on them: (rows, bounds), or None where the local QP is
    not solved or the stretches would grow beyond ``MAX_SHARE`` of the lap.

    Where a chain of the outside is singular with its ends held (the guess does not
    fit the interface there; measured on the Berlin replans: chains of 22-145
    intervals between two stretches, and the whole outside of one), the
    stretches next to it grow into it by ``MARGIN_BLOCKS`` and the condensing is
    repeated.

    Args:
        lay: the QP's :class:`seqlap.sqp.active_set._KKTLayout`.
        qp: the QP (``qp.blocks`` > 0).
        rows, bounds: the guessed row and bound states (the layout's codes).
        win_blocks: (qp.blocks,) mask of the intervals to solve the QP on.
        inner: back end for the local QP (a new pattern each call).
        delta: regularisation of the outside's factorisation.
    """
    nd, m, nb = qp.n_d, qp.A.shape[0], qp.blocks
    win_blocks = np.asarray(win_blocks, dtype=bool).copy()
    while win_blocks.mean() <= MAX_SHARE:
        out = _condense(lay, qp, rows, bounds, win_blocks, delta)
        if isinstance(out, _Condensed):
            break
        # the stretches grow into each singular chain from both of its ends
        bad = np.zeros(nb, dtype=bool)
        bad[out[0] // (nd // nb)] = True
        bad[out[1] // (m // nb)] = True
        bad &= ~win_blocks
        grow = stretches(np.flatnonzero(win_blocks), nb) & bad
        if not grow.any():
            return None
        win_blocks |= grow
    else:
        return None
    res = inner.solve(out.local)
    if res.status != "solved":
        return None
    # the whole step: local values, the outside's response
    d = out.d0 + out.X @ res.z[out.ip]
    d[out.iv] = res.z[: out.iv.size]
    y = np.zeros(m)
    y[out.wr] = res.y
    yb = np.zeros(nd)
    yb[out.iv] = res.y_bounds[: out.iv.size]
    new_rows, new_bounds = lay.classify(qp, d, y, yb)
    in_win_var = np.repeat(win_blocks, nd // nb)
    return np.where(out.win_rows, new_rows, rows), np.where(in_win_var, new_bounds, bounds)


@dataclass
class _Condensed:
    """The local QP and what maps its solution back: local variables ``iv``, local
    rows ``wr`` (mask ``win_rows``), interface positions ``ip`` in the local
    variables, and the outside's step d = d0 + X p."""

    local: QP
    iv: np.ndarray
    wr: np.ndarray
    win_rows: np.ndarray
    ip: np.ndarray
    d0: np.ndarray
    X: np.ndarray


def _condense(
    lay: _KKTLayout,
    qp: QP,
    rows: np.ndarray,
    bounds: np.ndarray,
    win_blocks: np.ndarray,
    delta: float,
) -> _Condensed | tuple[np.ndarray, np.ndarray]:
    """The local QP on ``win_blocks`` with the outside condensed (:class:`_Condensed`),
    or (variables, rows) of the outside chains whose system is singular."""
    nd, m, nb = qp.n_d, qp.A.shape[0], qp.blocks
    v = lay.step_view(qp)
    A_d = v.A_d_rows
    win_rows = np.repeat(win_blocks, m // nb)
    # the local variables: the stretches' own and those their rows reach; an outside
    # row held at its bound that no free outside variable reaches constrains local
    # variables only, and joins the local rows
    in_v = np.repeat(win_blocks, nd // nb)
    held = st.held(rows)
    while True:
        in_v[np.unique(A_d[win_rows].indices)] = True
        free_out = ((bounds == st.FREE) & ~in_v).astype(float)
        stuck = held & ~win_rows & (v.A_abs @ free_out == 0)
        if not stuck.any():
            break
        win_rows = win_rows | stuck
    # the outside's system: local variables fixed (at 0), the local rows left out
    rows_o = np.where(win_rows, st.INACTIVE, rows)
    bounds_o = np.where(in_v, st.AT_LB, bounds)
    d_fix = np.where(in_v, 0.0, lay.fixed_values(qp, bounds))
    K, rows_s, free, active, y_fix = lay.matrix(qp, rows_o, bounds_o, delta, d_fix)
    # interface: local variables that outside rows or outside variables reach
    P_sym = v.P_sym
    touch = np.zeros(nd, dtype=bool)
    touch[np.unique(A_d[~win_rows].indices)] = True
    reach = np.asarray(abs(P_sym) @ (~in_v).astype(float)).ravel() > 0
    iface = np.flatnonzero(in_v & (touch | reach))
    # the outside's response to the interface values p, x = x0 + X p: right-hand
    # sides (the first for p = 0), solved on each chain of the outside
    target = np.where(rows_s == st.LOWER, qp.l, qp.u)
    target = np.where(active, target, 0.0)
    rhs_top = np.where(free, -qp.c[:nd] - v.P_d @ d_fix - v.A_dT @ y_fix, d_fix)
    rhs_bot = np.where(active, target - v.A_d @ d_fix, -y_fix)
    k = iface.size
    A_iface = v.A_d[:, iface]
    G = sp.diags((~in_v).astype(float)) @ P_sym[:, iface]  # outside rows of P's columns
    C = sp.diags(active.astype(float)) @ A_iface
    unit = sp.csc_matrix((np.ones(k), (iface, np.arange(k))), shape=(nd, k))
    B = sp.hstack(
        [
            sp.csc_matrix(np.concatenate([rhs_top, rhs_bot])[:, None]),
            sp.vstack([unit - sp.diags(free.astype(float)) @ G, -C]),
        ],
        format="csc",
    )
    x, bad = _solve_by_components(K, lay.unregularised(K, active), B)
    if bad:
        idx = np.concatenate(bad)
        return idx[idx < nd], idx[idx >= nd] - nd
    d0, X = x[:nd, 0], x[:nd, 1:]
    # the outside's optimal objective V(p) = 0.5 p'S p + g'p + const: its derivative
    # is G'x + C'y (+ the elastic outside rows' fixed multipliers on p)
    S = G.T @ X + C.T @ x[nd:, 1:]
    S = 0.5 * (S + S.T)
    y_el = np.where(win_rows, 0.0, y_fix)
    g = G.T @ d0 + C.T @ x[nd:, 0] + A_iface.T @ y_el
    # the local QP: local variables, the local rows and their slacks, V(p)
    iv = np.flatnonzero(in_v)
    pos = np.full(nd, -1)
    pos[iv] = np.arange(iv.size)
    wr = np.flatnonzero(win_rows)
    slacks = np.concatenate([lay.slack_lo[wr], lay.slack_hi[wr]])
    slacks = np.sort(slacks[slacks >= 0])
    cols = np.concatenate([iv, nd + slacks])
    P_loc = sp.triu(v.P_upper[iv][:, iv], format="coo")
    ip = pos[iface]
    # V(p) couples only the interface variables of one chain of the outside: S is
    # zero between chains, and those zeros stay out of P's pattern (a dense block
    # of them made PIQP factorise the interface as one clique)
    ii, jj = np.triu_indices(k)
    coupled = (S[ii, jj] != 0.0) | (ii == jj)
    ii, jj = ii[coupled], jj[coupled]
    n_z = cols.size
    P = sp.csc_matrix(
        (
            np.concatenate([P_loc.data, S[ii, jj]]),
            (
                np.concatenate([P_loc.row, np.minimum(ip[ii], ip[jj])]),
                np.concatenate([P_loc.col, np.maximum(ip[ii], ip[jj])]),
            ),
        ),
        shape=(n_z, n_z),
    )
    P.sum_duplicates()
    P.sort_indices()
    c = qp.c[cols].copy()
    c[ip] += g
    A = qp.A.tocsr()[wr][:, cols].tocsc()
    A.sort_indices()
    lb, ub = qp.lb[cols].copy(), qp.ub[cols].copy()
    # local variables outside the stretches keep the guess's bound states
    off = np.flatnonzero(~np.repeat(win_blocks, nd // nb)[iv])
    state = bounds[iv[off]]
    lo, hi = lb[off], ub[off]
    lb[off] = np.select([state == st.AT_LB, state == st.AT_UB], [lo, hi], -np.inf)
    ub[off] = np.select([state == st.AT_LB, state == st.AT_UB], [lo, hi], np.inf)
    local = QP(P=P, c=c, A=A, l=qp.l[wr], u=qp.u[wr], lb=lb, ub=ub, n_d=iv.size)
    return _Condensed(local, iv, wr, win_rows, ip, d0, X)


def _solve_by_components(K: sp.csc_matrix, K0: sp.csc_matrix, B: sp.csc_matrix):
    """K^-1 B (dense, dim x B's columns) for the regularised KKT matrix K (upper
    triangle) of the outside, solved on each connected component of K separately
    (the outside falls apart into the chains between the stretches; fixed variables
    and left-out rows are 1x1 blocks), refined against the unregularised K0 (upper
    triangle).  Returns (x, bad): ``bad`` lists the indices of the components whose
    solve is not exact (dependent held rows, on a chain whose guess does not fit its
    held ends).

    Both matrices are permuted once so that each component is a diagonal block (its
    indices kept in their order), which is then a contiguous slice: slicing every
    component out of the unpermuted matrices took 40 % of the rain onset's condensing.
    """
    from scipy.sparse.csgraph import connected_components

    Kn = K.copy()
    Kn.eliminate_zeros()
    n_comp, label = connected_components(Kn, directed=False)
    K0 = K0.copy()  # eliminate_zeros works in place; K0 shares the layout's pattern
    K0.eliminate_zeros()
    Br = B.tocsr()
    x = np.zeros(B.shape)
    bad: list[np.ndarray] = []
    sizes = np.bincount(label, minlength=n_comp)
    # 1x1 blocks: a fixed variable (diagonal 1) or a left-out row (-1)
    single = np.flatnonzero(sizes[label] == 1)
    Bs = Br[single].tocoo()
    x[single[Bs.row], Bs.col] = Bs.data / Kn.diagonal()[single[Bs.row]]
    order = np.argsort(label, kind="stable")
    starts = np.concatenate([[0], np.cumsum(sizes)])
    new_index = np.empty_like(order)
    new_index[order] = np.arange(order.size)
    K_upper = _permuted(Kn, order, new_index)
    K0_full = (K0 + K0.T - sp.diags(K0.diagonal())).tocsc()
    K_full = _permuted(K0_full, order, new_index).tocsr()
    B_perm = Br[order]
    for c in np.flatnonzero(sizes > 1):
        a, b = starts[c], starts[c + 1]
        idx = order[a:b]
        Bc = B_perm[a:b]
        cols = np.unique(Bc.indices)
        if cols.size == 0:
            continue
        Bd = Bc[:, cols].toarray()
        try:
            solver = qdldl.Solver(K_upper[a:b, a:b], upper=True)
        except (ValueError, RuntimeError):
            bad.append(idx)
            continue
        K0c = K_full[a:b, a:b]
        # the first column (p = 0) first: a singular chain shows there
        x0, res0 = refined_solve(solver.solve, K0c, Bd[:, 0], steps=3, stop_tol=1e-10)
        if not res0 <= 1e-9:
            bad.append(idx)
            continue
        Xp, res = refined_solve(solver.solve, K0c, Bd[:, 1:], steps=3, stop_tol=1e-10)
        if not np.all(res <= 1e-9):
            bad.append(idx)
            continue
        x[np.ix_(idx, cols)] = np.column_stack([x0, Xp])
    return x, bad


def _permuted(M: sp.csc_matrix, order: np.ndarray, new_index: np.ndarray) -> sp.csc_matrix:
    """P M P' for the permutation that takes index ``order[i]`` to i
    (``new_index[order[i]] = i``), for M (CSC, sorted) whose entries each lie within
    one connected component, ``order`` listing the components' indices in turn, each
    in increasing order.  Within a column the renamed rows then stay sorted (and an
    upper triangle stays upper), so no sort is needed."""
    G = M[:, order]
    return sp.csc_matrix((G.data, new_index[G.indices], G.indptr), shape=M.shape)
