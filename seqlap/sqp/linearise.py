"""Per-interval derivatives of the collocation NLP and their condensation.

The NLP's rows of interval k depend on its block y_k and linearly on X_k+1, U_k+1
(see :mod:`seqlap.collocation`).  All second-order terms are therefore local to one
block, and the block's *local* variables (collocation states, Gamma_y) are fixed by
as many local equalities (collocation equations, load transfer).  One SQP
linearisation is:

1. the stage Jacobian and objective gradient, mapped over all intervals;
2. local multipliers from stationarity with respect to the local variables;
3. the stage Hessian of the Lagrangian, mapped;
4. condensing: the linearised local equalities give dl = e + E da, substituted into
   the other rows and the quadratic model, leaving a QP in the reduced block
   variables a_k = (X_k, U_k without Gamma_y) only;
5. convexification (``convexify``):

   * ``augmented`` (default): the exact reduced Hessian plus rho*J_A'J_A of the
     estimated active set (continuity rows, active inequality rows, variables at a
     bound), which couples neighbouring intervals (P block-tridiagonal, cyclic), and
     a small diagonal shift; rho and the shift grow until the whole QP Hessian has
     an LDL' factorisation with positive pivots, else the blocks are clipped.  On
     the null space of the active constraints the QP then has the true curvature,
     so the SQP converges superlinearly: a warm replan of the example (ds = 6 m)
     reaches ``optimal`` in 10 iterations where clipping needed ~50 (rate ~0.8).
     Measured cause: on that null space the exact Hessian is positive definite
     (apart from ~40 flat drive/brake-split directions), but clipping the blocks
     raised the curvature of the slowest mode (a lateral shift of the line over
     ~15 intervals) about five-fold (generalised eigenvalue 0.21: rate 0.79).
     The continuity rows matter: the same term on the one-interval rows alone did
     not help (measured at rho = 10, 30, 100), nor did a Riccati-type
     convexification along the dynamics (the control blocks are indefinite
     without the path constraints), so both were removed.  The term vanishes
     only while the QP keeps the estimated active set; a variable that the QP
     moves off its bound is held back by rho*d, so near feasibility the SQP
     solves such a QP again without that variable's term
     (``SQPOptions.release_bounds``).
   * ``clip``: each block's eigenvalues clipped at ``min_eig`` on its own
     (mirroring, max(|lambda|, eps), was measured slower: rate ~0.81 against ~0.67).

Everything here is batched over intervals with numpy; no Python loop over k.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import qdldl
import scipy.sparse as sp

from seqlap.collocation import DEGREE, CollocationNLP
from seqlap.errors import InputError, SeqlapError
from seqlap.sqp.stage_eval import StageEvaluator

#: Ways to make the reduced Hessian blocks positive definite (see :class:`Linearizer`).
CONVEXIFICATIONS = ("augmented", "clip")
#: An inequality row counts as active for the augmentation when |lam| and its distance
#: to the bound (scaled units) are beyond / within these; a variable when it is within
#: ACTIVE_BOUND of a bound, unless it lies strictly inside the bound and the reduced
#: Lagrangian gradient points off it (its bound multiplier would have the wrong sign:
#: the step is to release it, and rho on its diagonal would hold it).  ACTIVE_LAM was
#: 1e-7: on generated circuit 8 (``benchmarks/synthetic_circuits.py``) rows with
#: multipliers of 1e-7 to 1e-5, held at their bounds by the augmentation (rho up to
#: 1e4), kept one interval's drive force 1e-7 above its bound against a Lagrangian
#: gradient of -1.5e-6, and the cold solve stalled at a complementarity error of
#: 1.5e-6 (``acceptable`` after 30 iterations); at 1e-5 it reaches ``optimal`` in 18.
#: Measured the same: the 23 shared tracks cold (iterations and laps), generated
#: circuits 0-7, 10 and 12-15, the three Berlin full-lap replans; circuit 11
#: ``optimal`` in 75 against 71.  The release of variables (stop 27): on circuit 9
#: a drive force 7e-10 above its bound with a gradient of -1.05e-6 was held there
#: the same way (``acceptable`` after 25 iterations); released, circuit 9 is
#: ``optimal`` in 18 and circuits 0-15 take 377 iterations against 406, the same
#: laps; the 23 shared tracks 644 against 643 (Budapest 27 against 23, Catalunya 26
#: against 21, SaoPaulo 31 against 36, Sepang 23 against 26), the same laps; the
#: Berlin replans the same.  Released whatever the distance (variables exactly at
#: their bounds too) Catalunya took 160 (``docs/HISTORY.md``, stop 26).
ACTIVE_LAM = 1e-5
ACTIVE_GAP = 1e-3
ACTIVE_BOUND = 1e-9
#: (factor of ``rho``, diagonal shift) pairs tried in turn by ``augmented`` until the
#: QP Hessian is positive definite; a shift of None is ``min_eig``.  At a replan's
#: solution rho = 100 leaves a negative eigenvalue of -0.1 and 1000 suffices, with a
#: shift of 1e-4 for the drive/brake split (a flat direction of curvature ~-1e-6);
#: further away the Hessian can be indefinite on the estimated active set (-0.35 at
#: the second iterate of that replan, for any rho) and the blocks are clipped: going
#: on to shifts 0.1, 1, 10 instead (inertia correction as in IPOPT) was measured
#: worse on that replan (not converged in 16 iterations against 10).  The last step,
#: rho x 100, is for the torque-vectoring model, whose replans were clipped near their
#: solutions and converged linearly: with it Spielberg (mu x 0.9) took 10 iterations
#: against 35, Berlin 10 against 64, Budapest 15 against 66, Hockenheim (a circle) 41
#: against 81, the same laps, and the other models' replans the same iterations but
#: one of 50 random Berlin updates (27 against 55).  rho x 1000 as well was measured
#: too far: Hockenheim then stalled at a complementarity error of 6e-6 (``acceptable``
#: after 76 iterations), its augmentation no longer vanishing where the QP's active
#: set differs from the estimate.  rho x 100 has only the entry with the shift 1e-4,
#: so where it is needed the next linearisation starts there, shift included.
AUGMENT_STEPS = (
    (1.0, None),
    (1.0, 1e-4),
    (10.0, None),
    (10.0, 1e-4),
    (10.0, 1e-2),
    (100.0, 1e-4),
)
#: Steps tried after AUGMENT_STEPS at an iterate whose rows are violated by at most
#: NEAR_VIOLATION (scaled units), before the blocks are clipped.  Measured on the
#: Berlin rain onset with ``tum_racecar`` (from the SQP's own plan): from its fifth
#: iterate on, every step up to rho x 100 with a shift of 1e-4 left the Hessian
#: indefinite, the blocks were clipped, and the replan crept to ``optimal`` in 47
#: iterations (steps of 2e-3, a dual error stuck at 6e-3 to 2e-2); with rho x 100
#: and a shift of 0.1 it takes 28, the same lap.  On every iterate (also far from
#: feasibility) the shift of 0.1 cost the cold solves: generated circuits 0-7 180
#: iterations against 152, their replans 203 against 196, Sakhir 42 against 14,
#: Austin 36 against 16; near feasibility only, those are as before (stop 28,
#: ``docs/HISTORY.md``).  The shift acts as a proximal term, so the smallest one
#: that works is tried first: with torque vectoring on generated circuit 55
#: (``benchmarks/synthetic_circuits.py``) every near-feasible iterate of a window
#: needed a shift between 0.02 and 0.03, and 0.1 made its last 27 steps shrink by
#: 0.8 each (57 iterations; with 0.03 first 39).  Stop 38, 0.03 before 0.1: torque
#: vectoring on circuits 52-55 cold 147 iterations against 217, their replans 166
#: against 194; the ``tum_racecar`` rain onset 26 against 32; devbot the same but
#: the 23 shared tracks cold 519 against 511 (``handling_track`` 67 against 60);
#: the same laps.
NEAR_STEPS = ((100.0, 3e-2), (100.0, 1e-1))
NEAR_VIOLATION = 1e-3


def row_violation(nlp: CollocationNLP, g: np.ndarray) -> np.ndarray:
    """(N, n_gs) violation of each of the rows ``g`` (N, n_gs) of its bounds, in the
    NLP's units (0 where it is met)."""
    shape = (nlp.n_intervals, nlp.n_g_stage)
    lo, hi = nlp.lbg.reshape(shape), nlp.ubg.reshape(shape)
    return np.maximum(lo - g, 0.0) + np.maximum(g - hi, 0.0)


@dataclass
class Linearisation:
    """Condensed linearisation of the NLP at one iterate (all arrays batched over N).

    Attributes:
        dt: (N,) interval times; f: objective (lap time + regularisation).
        g: (N, n_gs) constraint rows.
        H: (N, na, na) convexified reduced Hessian blocks (without the regularisation).
        q: (N, na) reduced gradient of the quadratic model (without regularisation).
        J_o: (N, n_o, na) reduced Jacobian of the other rows w.r.t. a_k.
        g_o: (N, n_o) other rows plus the first-order effect of the local correction.
        e, E: (N, nl), (N, nl, na): local step dl_k = e_k + E_k da_k.
        q_e: (N, na) the part of ``q`` (and ``q_exact``) linear in ``e``.
        lam_local: (N, nl) multipliers of the local rows (from stationarity).
        grad_lag: (N, nb) gradient of the Lagrangian (objective with the
            regularisation, rows with the multipliers linearised at) w.r.t. every
            variable of each block: the stationarity residual, whose negative is the
            multiplier of a variable's bound.
        n_negative: negative eigenvalues of the reduced blocks (``clip``), or -1 when
            ``augmented`` fell back to clipping.
        violation: (N, n_gs) each row's violation of its bounds (:func:`row_violation`).
        C: (N, na, na) coupling blocks P[k, k+1] of the augmented Hessian, or None.
        rho: the augmentation weight used (0 when clipped).
        J_cc, J_oc: (N, nl, nl), (N, n_o, nl) Jacobians of the local / other rows
            w.r.t. the local variables (for second-order corrections).
        H_exact, q_exact: with ``augmented``, the exact reduced blocks and gradient
            (the model without the augmentation, for the predicted reduction).
        timings: seconds per phase.
    """

    dt: np.ndarray
    f: float
    g: np.ndarray
    H: np.ndarray
    q: np.ndarray
    J_o: np.ndarray
    g_o: np.ndarray
    e: np.ndarray
    E: np.ndarray
    grad_dt: np.ndarray
    grad_lag: np.ndarray
    lam_local: np.ndarray
    n_negative: int
    violation: np.ndarray
    timings: dict
    C: np.ndarray | None = None
    rho: float = 0.0
    H_exact: np.ndarray | None = None
    q_exact: np.ndarray | None = None
    aug: tuple | None = None
    q_e: np.ndarray | None = None
    J_cc: np.ndarray | None = None
    J_oc: np.ndarray | None = None


class Linearizer:
    """Evaluates and condenses the NLP's linearisation (fixed structure)."""

    def __init__(
        self,
        nlp: CollocationNLP,
        min_eig: float = 1e-6,
        compiled: bool = True,
        convexify: str = "augmented",
        Q_aa: sp.spmatrix | None = None,
        rho: float = 100.0,
    ):
        if convexify not in CONVEXIFICATIONS:
            raise InputError(
                f"unknown convexification {convexify!r}: choose one of "
                f"{', '.join(CONVEXIFICATIONS)}"
            )
        self.nlp = nlp
        self.ev = StageEvaluator(nlp.stage, nlp.n_intervals, compiled=compiled)
        self.min_eig = float(min_eig)
        self.convexify = convexify
        self.rho = float(rho)
        nb = nlp.n_blk
        self.loc_v = nlp.local_vars
        self.a_v = np.setdiff1d(np.arange(nb), self.loc_v)
        self.loc_r = nlp.local_rows
        self.oth_r = np.setdiff1d(np.arange(nlp.n_g_stage), self.loc_r)
        self.na = self.a_v.size
        # other rows that involve one interval only (no next-interval term)
        self.local_o = ~np.any(self.ev.j_next[self.oth_r] != 0.0, axis=1)
        # (N, n_o) bounds of the other rows: the same on every interval of a lap, the
        # end rows relaxed in a window (seqlap.window)
        self.lo_o = nlp.lbg.reshape(nlp.n_intervals, nlp.n_g_stage)[:, self.oth_r]
        self.hi_o = nlp.ubg.reshape(nlp.n_intervals, nlp.n_g_stage)[:, self.oth_r]
        # continuity rows among the other rows, and X_k at the head of a_k
        cont = np.arange(DEGREE * nlp.nx, DEGREE * nlp.nx + nlp.nx)
        self.cont_o = np.searchsorted(self.oth_r, cont)
        if not np.array_equal(self.oth_r[self.cont_o], cont) or not np.array_equal(
            self.a_v[: nlp.nx], np.arange(nlp.nx)
        ):
            raise SeqlapError("continuity rows / states not where the layout puts them")
        self.nl = self.loc_v.size
        self.n_o = self.oth_r.size
        # position of U_k+1 / X_k+1 in the reduced next block: j_next columns (xn, un)
        nx, nu = nlp.nx, nlp.nu
        cols = np.arange(nx + nu)  # block positions of X then U
        keep = np.isin(cols, self.a_v)
        self.next_cols_in_a = np.searchsorted(self.a_v, cols[keep])
        self.J_next_o = self.ev.j_next[self.oth_r][:, keep]  # (n_o, n_next_kept)
        if np.any(self.ev.j_next[self.loc_r]):
            raise SeqlapError("local rows must not depend on the next interval")
        self.eq_o = self.lo_o == self.hi_o
        # pattern of the reduced Hessian with neighbour coupling, for the PD test
        n, na = nlp.n_intervals, self.na
        k = np.arange(n)[:, None, None]
        ia, ib = np.meshgrid(np.arange(na), np.arange(na), indexing="ij")
        r_d = (k * na + ia).ravel()
        c_d = (k * na + ib).ravel()
        r_c = (k * na + ia).ravel()
        c_c = (((k + 1) % n) * na + ib).ravel()
        nd = n * na
        Q = (sp.csc_matrix((nd, nd)) if Q_aa is None else sp.csc_matrix(Q_aa)).tocoo()
        # upper triangle of blockdiag(H) + couplings + Q_aa on a fixed CSC pattern:
        # entry e of [H blocks, C, C', Q] lands at data position _pd_pos[e]
        rows = np.concatenate([r_d, r_c, c_c, Q.row])
        cols = np.concatenate([c_d, c_c, r_c, Q.col])
        self._pd_upper = rows <= cols
        self._Q_vals = Q.data
        key = cols[self._pd_upper].astype(np.int64) * nd + rows[self._pd_upper]
        uniq, self._pd_pos = np.unique(key, return_inverse=True)
        self._pd_indices = (uniq % nd).astype(np.int32)
        self._pd_indptr = np.concatenate(
            [[0], np.cumsum(np.bincount(uniq // nd, minlength=nd))]
        ).astype(np.int32)
        self._pd_shape = (nd, nd)
        self._pd_ldl = None
        self._aug_first = 0  # index into AUGMENT_STEPS where ``augmented`` starts

    def restart(self) -> None:
        """Start the augmentation schedule from its first step again (call at the
        start of every solve; within one, each linearisation starts at the rho that
        succeeded the time before)."""
        self._aug_first = 0

    def evaluate(self, w: np.ndarray, P: np.ndarray, lam_other: np.ndarray) -> Linearisation:
        """Linearise at scaled ``w`` with stage parameters ``P`` (N, n_p) and the
        current multipliers of the other rows ``lam_other`` (N, n_o)."""
        nlp = self.nlp
        n, nb, ngs = nlp.n_intervals, nlp.n_blk, nlp.n_g_stage
        t0 = time.perf_counter()
        Y = nlp.blocks(w)
        dt, g, gdt, J = self.ev.jacobian(Y, P)  # (N,), (N, ngs), (N, nb), (N, ngs, nb)
        t1 = time.perf_counter()

        # regularisation gradient (acts on a-variables only)
        qreg = nlp.Q @ w
        grad = gdt + qreg.reshape(n, nb)
        f = float(dt.sum() + 0.5 * w @ qreg)

        lr, orr, lv, av = self.loc_r, self.oth_r, self.loc_v, self.a_v
        Jcc = J[:, lr][:, :, lv]  # (N, nl, nl)
        Jca = J[:, lr][:, :, av]  # (N, nl, na)
        Joc = J[:, orr][:, :, lv]  # (N, no, nl)
        Joa = J[:, orr][:, :, av]
        r_loc = g[:, lr] - nlp.lbg[:ngs][lr]  # equalities: lbg = ubg
        rhs = np.concatenate([r_loc[:, :, None], Jca], axis=2)
        sol = -np.linalg.solve(Jcc, rhs)
        e, E = sol[:, :, 0], sol[:, :, 1:]
        lam_local = local_multipliers(grad[:, lv], Jcc, Joc, lam_other)
        t2 = time.perf_counter()

        lam = np.zeros((n, ngs))
        lam[:, lr] = lam_local
        lam[:, orr] = lam_other
        grad_lag = np.einsum("kgb,kg->kb", J, lam) + grad
        grad_lag[:, : nlp.nx + nlp.nu] += np.roll(lam @ self.ev.j_next, 1, axis=0)
        Hf = self.ev.hessian(Y, P, lam)  # (N, nb, nb)
        t3 = time.perf_counter()

        Haa = Hf[:, av][:, :, av]
        Hal = Hf[:, av][:, :, lv]
        Hll = Hf[:, lv][:, :, lv]
        HalE = Hal @ E
        Hred = Haa + HalE + HalE.transpose(0, 2, 1) + E.transpose(0, 2, 1) @ Hll @ E
        Hred = 0.5 * (Hred + Hred.transpose(0, 2, 1))
        q = self._reduced(gdt, E)
        q_e = np.einsum("kal,kl->ka", Hal, e) + np.einsum(
            "kla,kl->ka", E, np.einsum("klm,km->kl", Hll, e)
        )
        q = q + q_e
        J_o = Joa + Joc @ E
        g_o = g[:, orr] + np.einsum("kol,kl->ko", Joc, e)
        C = None
        rho_used = 0.0
        aug = None
        H_exact, q_exact = Hred, q
        violation = row_violation(nlp, g)
        if self.convexify == "augmented":
            Hcvx, C, q, rho_used, n_neg, aug = self._augmented(
                Hred, q, J_o, g_o, lam_other, Y[:, av], nlp.lbw.reshape(n, nb)[:, av],
                nlp.ubw.reshape(n, nb)[:, av],
                self._reduced(grad_lag, E),
                near=float(np.max(violation, initial=0.0)) <= NEAR_VIOLATION,
            )  # fmt: skip
        else:
            Hcvx, n_neg = _clip_eigenvalues(Hred, self.min_eig)
        t4 = time.perf_counter()
        return Linearisation(
            dt=dt,
            f=f,
            g=g,
            H=Hcvx,
            q=q,
            J_o=J_o,
            g_o=g_o,
            e=e,
            E=E,
            grad_dt=gdt,
            grad_lag=grad_lag,
            lam_local=lam_local,
            n_negative=n_neg,
            violation=violation,
            C=C,
            rho=rho_used,
            H_exact=H_exact if C is not None else None,
            q_exact=q_exact if C is not None else None,
            q_e=q_e,
            aug=aug if C is not None else None,
            J_cc=Jcc,
            J_oc=Joc,
            timings={
                "jacobian": t1 - t0,
                "local": t2 - t1,
                "hessian": t3 - t2,
                "condense": t4 - t3,
            },
        )

    def _reduced(self, grad: np.ndarray, E: np.ndarray) -> np.ndarray:
        """(N, na) gradient ``grad`` (N, nb) with respect to the a-variables once the
        local ones follow them (d_l = e + E d_a, E (N, nl, na))."""
        return grad[:, self.a_v] + np.einsum("kl,kla->ka", grad[:, self.loc_v], E)

    def _augmented(self, H, q, J_o, g_o, lam, y, lb, ub, g_red, near: bool = False):
        """Exact reduced Hessian plus rho * J_A'J_A of the active set (see the module).

        Active: all equality rows (continuity), inequality rows whose multiplier in
        ``lam`` (N, n_o) is nonzero and that are within ACTIVE_GAP of the bound its
        sign points to, and the variables ``y`` (N, na) at a bound (``lb``, ``ub``
        (N, na)), except those strictly inside it whose reduced Lagrangian
        gradient ``g_red`` (N, na) points off it (see ACTIVE_BOUND).  The rows of
        interval k act on da_k (J_o) and da_k+1 (constant J_next), so J_A'J_A has
        the blocks (k, k), (k+1, k+1) and the coupling (k, k+1).  The term added to
        the model is 0.5*rho*|J_A d + r_A|^2 (r_A the residual at the active bound):
        it vanishes on the active set's linearisation, so with the same active set
        the QP's step and multipliers are the exact-Hessian SQP's.  rho and a diagonal
        shift grow through AUGMENT_STEPS (and, ``near`` a feasible point, NEAR_STEPS)
        until the whole reduced Hessian (with Q_aa) has a Cholesky-type
        factorisation; if none has, the blocks are clipped.

        Returns:
            (H (N, na, na), C (N, na, na) or None, q, rho, n_negative (-1 if clipped),
            (act, Jk, Jn, bound, at_b) for :meth:`augmented_gradient` and
            :meth:`seqlap.sqp.solver.SQPSolver._without_released_bounds`; at_b (N, na)
            marks the variables held at a bound, with rho on their diagonal).
        """
        lo, hi = self.lo_o, self.hi_o
        bound = np.where(self.eq_o, lo, np.where(lam > 0.0, hi, lo))
        finite = np.isfinite(bound)
        r = g_o - np.where(finite, bound, 0.0)
        act = self.eq_o | ((np.abs(lam) > ACTIVE_LAM) & finite & (np.abs(r) < ACTIVE_GAP))
        r = np.where(act, r, 0.0)
        Jk = J_o * act[:, :, None]
        Jn = np.zeros_like(J_o)
        Jn[:, :, self.next_cols_in_a] = self.J_next_o[None, :, :] * act[:, :, None]
        # batched J'J products as matmul (einsum took 5x longer: 2.5 against 0.45 ms)
        JkT, JnT = Jk.transpose(0, 2, 1), Jn.transpose(0, 2, 1)
        S = JkT @ Jk + np.roll(JnT @ Jn, 1, axis=0)
        at_lb = (np.abs(y - lb) <= ACTIVE_BOUND) & ~((y > lb) & (g_red < 0.0))
        at_ub = (np.abs(ub - y) <= ACTIVE_BOUND) & ~((y < ub) & (g_red > 0.0))
        at_b = at_lb | at_ub
        idx = np.nonzero(at_b)
        S[idx[0], idx[1], idx[1]] += 1.0
        Cs = JkT @ Jn
        s_q = np.einsum("koa,ko->ka", Jk, r) + np.roll(np.einsum("koa,ko->ka", Jn, r), 1, axis=0)
        eye = np.eye(self.na)
        # Start at the rho that succeeded last, without its shift (measured on the
        # Berlin wet-apex replan: every linearisation but one needed the third step, so
        # the first two cost two failed factorisations each).  The steps from there on
        # dominate the ones skipped (with min_eig <= 1e-4 each adds a PSD term to a
        # skipped one), so the QP Hessian is never clipped where the whole schedule
        # would have found a step.  The shift does not stick: a shift kept for the rest
        # of a solve acts as a proximal term and slows the convergence.
        steps = AUGMENT_STEPS + (NEAR_STEPS if near else ())
        for i in range(self._aug_first, len(steps)):
            factor, shift = steps[i]
            rho = self.rho * factor
            C = rho * Cs
            Hd = H + rho * S + (self.min_eig if shift is None else shift) * eye
            if self._positive_definite(Hd, C):
                self._aug_first = next(
                    j for j, (f_j, _) in enumerate(AUGMENT_STEPS) if f_j == factor
                )
                return Hd, C, q + rho * s_q, rho, 0, (act, Jk, Jn, bound, at_b)
        self._aug_first = 0
        Hc, _ = _clip_eigenvalues(H, self.min_eig)
        return Hc, None, q, 0.0, -1, None

    def local_correction(self, lin: Linearisation, g_t: np.ndarray) -> np.ndarray:
        """(N, nl) change of the local step that cancels the local rows' residual at
        a trial point (rows ``g_t`` (N, n_gs)) to first order: -J_cc^-1 c_loc."""
        r = g_t[:, self.loc_r] - self.nlp.lbg[: self.nlp.n_g_stage][self.loc_r]
        return -np.linalg.solve(lin.J_cc, r[:, :, None])[:, :, 0]

    def augmented_gradient(
        self, lin: Linearisation, g_o: np.ndarray, q_exact: np.ndarray | None = None
    ) -> np.ndarray:
        """(N, na) linear term of ``lin``'s augmented model for other-row values
        ``g_o`` (N, n_o), e.g. a second-order correction's: the augmentation then
        vanishes on that QP's linearised active set.  ``q_exact`` replaces the
        exact model's gradient (a damped local step's)."""
        act, Jk, Jn, bound, _ = lin.aug
        r = np.where(act, g_o - np.where(np.isfinite(bound), bound, 0.0), 0.0)
        s_q = np.einsum("koa,ko->ka", Jk, r) + np.roll(np.einsum("koa,ko->ka", Jn, r), 1, axis=0)
        base = lin.q_exact if q_exact is None else q_exact
        return base + lin.rho * s_q

    def _positive_definite(self, Hd: np.ndarray, C: np.ndarray) -> bool:
        """Whether blockdiag(Hd) + coupling C (k, k+1) + Q_aa is positive definite:
        a sparse LDL' (``qdldl``, fill-reducing order, symbolic analysis once) with
        all pivots positive.  (SuperLU in the natural order took 0.43 s of a
        6-iteration Berlin replan.)"""
        vals = np.concatenate([Hd.ravel(), C.ravel(), C.ravel(), self._Q_vals])
        data = np.bincount(
            self._pd_pos, weights=vals[self._pd_upper], minlength=self._pd_indices.size
        )
        M = sp.csc_matrix((data, self._pd_indices, self._pd_indptr), shape=self._pd_shape)
        try:
            if self._pd_ldl is None:
                self._pd_ldl = qdldl.Solver(M, upper=True)
            else:
                self._pd_ldl.update(M, upper=True)
            piv = self._pd_ldl.factors()[1]
        except (ValueError, RuntimeError):  # a zero pivot
            return False
        return bool(np.all(piv > 1e-12 * np.max(np.abs(piv), initial=0.0)))


def local_multipliers(
    grad_l: np.ndarray, J_cc: np.ndarray, J_oc: np.ndarray, lam_other: np.ndarray
) -> np.ndarray:
    """(N, nl) multipliers of the local rows from stationarity with respect to the
    local variables, grad_l + J_cc' lam_l + J_oc' lam_o = 0: the objective's gradient
    grad_l (N, nl), the local rows' J_cc (N, nl, nl) and the other rows' J_oc
    (N, n_o, nl) Jacobians there, and the other rows' multipliers (N, n_o)."""
    rhs = grad_l + np.einsum("kor,ko->kr", J_oc, lam_other)
    return -np.linalg.solve(J_cc.transpose(0, 2, 1), rhs[:, :, None])[:, :, 0]


def _clip_eigenvalues(H: np.ndarray, min_eig: float) -> tuple[np.ndarray, int]:
    """Blocks (N, n, n) with eigenvalues clipped at ``min_eig``; and the count of
    negative eigenvalues before clipping."""
    evals, evecs = np.linalg.eigh(H)
    n_neg = int(np.sum(evals < 0.0))
    evals = np.maximum(evals, min_eig)
    return (evecs * evals[:, None, :]) @ evecs.transpose(0, 2, 1), n_neg
