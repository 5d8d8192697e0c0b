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
5. convexification of each reduced Hessian block by clipping its eigenvalues at
   ``min_eig`` (measured on a replan: clipping converges at rate ~0.67 per iteration
   where mirroring, max(|lambda|, eps), gave ~0.81).

Everything here is batched over intervals with numpy; no Python loop over k.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from seqlap.collocation import DEGREE, CollocationNLP
from seqlap.errors import InputError

#: Ways to make the reduced Hessian blocks positive definite (see :class:`Linearizer`).
CONVEXIFICATIONS = ("riccati", "clip")
#: A row counts as active for the curvature term when |lam| and its distance to the
#: bound (scaled units) are beyond / within these.
ACTIVE_LAM = 1e-7
ACTIVE_GAP = 1e-3


@dataclass(frozen=True)
class StageFunctions:
    """Mapped CasADi functions of one NLP's interval derivatives.

    ``jac(Y, XN, UN, P) -> (dt, g, grad_dt, J)`` with Y (nb, N), P (n_p, N); dt (1, N),
    g (n_gs, N), grad_dt (nb, N), J (n_gs*nb, N) column-major per interval.
    ``hess(Y, P, LAM) -> H`` with LAM (n_gs, N), H (nb*nb, N): the Hessian of
    dt + lam'g with respect to y.
    """

    jac: ca.Function
    hess: ca.Function
    j_next: np.ndarray  # (n_gs, nx + nu) constant derivative w.r.t. (X_k+1, U_k+1)


def stage_functions(nlp: CollocationNLP, parallel: bool = True) -> StageFunctions:
    """Build the mapped derivative functions of ``nlp``'s stage function."""
    st = nlp.stage
    nb, nx, nu = nlp.n_blk, nlp.nx, nlp.nu
    y = ca.SX.sym("y", nb)
    xn = ca.SX.sym("xn", nx)
    un = ca.SX.sym("un", nu)
    p = ca.SX.sym("p", nlp.n_p)
    lam = ca.SX.sym("lam", nlp.n_g_stage)
    dt, g = st(y, xn, un, p)
    jac = ca.Function(
        "stage_jac",
        [y, xn, un, p],
        [dt, g, ca.gradient(dt, y), ca.vec(ca.densify(ca.jacobian(g, y)))],
    )
    lag = dt + ca.dot(lam, g)
    hess = ca.Function("stage_hess", [y, p, lam], [ca.vec(ca.densify(ca.hessian(lag, y)[0]))])
    j_next_fn = ca.Function(
        "stage_jnext", [y, xn, un, p], [ca.densify(ca.jacobian(g, ca.vertcat(xn, un)))]
    )
    j_next = np.asarray(j_next_fn(np.zeros(nb), np.zeros(nx), np.zeros(nu), np.zeros(nlp.n_p)))
    n = nlp.n_intervals
    how, workers = ("thread", 2) if parallel else ("serial", 1)
    return StageFunctions(
        jac=jac.map(n, how, workers) if workers > 1 else jac.map(n),
        hess=hess.map(n, how, workers) if workers > 1 else hess.map(n),
        j_next=j_next,
    )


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
        lam_local: (N, nl) multipliers of the local rows (from stationarity).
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
    J_full: np.ndarray
    lam_local: np.ndarray
    n_negative: int
    timings: dict


class Linearizer:
    """Evaluates and condenses the NLP's linearisation (fixed structure)."""

    def __init__(
        self,
        nlp: CollocationNLP,
        min_eig: float = 1e-6,
        parallel: bool = True,
        convexify: str = "clip",
    ):
        if convexify not in CONVEXIFICATIONS:
            raise InputError(
                f"unknown convexification {convexify!r}: choose one of "
                f"{', '.join(CONVEXIFICATIONS)}"
            )
        self.nlp = nlp
        self.fns = stage_functions(nlp, parallel=parallel)
        self.min_eig = float(min_eig)
        self.convexify = convexify
        nb = nlp.n_blk
        self.loc_v = nlp.local_vars
        self.a_v = np.setdiff1d(np.arange(nb), self.loc_v)
        self.loc_r = nlp.local_rows
        self.oth_r = np.setdiff1d(np.arange(nlp.n_g_stage), self.loc_r)
        self.na = self.a_v.size
        # other rows that involve one interval only (no next-interval term)
        self.local_o = ~np.any(self.fns.j_next[self.oth_r] != 0.0, axis=1)
        self.lo_o = nlp.lbg[: nlp.n_g_stage][self.oth_r]
        self.hi_o = nlp.ubg[: nlp.n_g_stage][self.oth_r]
        # continuity rows among the other rows, and X_k at the head of a_k
        cont = np.arange(DEGREE * nlp.nx, DEGREE * nlp.nx + nlp.nx)
        self.cont_o = np.searchsorted(self.oth_r, cont)
        if not np.array_equal(self.oth_r[self.cont_o], cont) or not np.array_equal(
            self.a_v[: nlp.nx], np.arange(nlp.nx)
        ):
            raise AssertionError("continuity rows / states not where the layout puts them")
        self.nl = self.loc_v.size
        self.n_o = self.oth_r.size
        # position of U_k+1 / X_k+1 in the reduced next block: j_next columns (xn, un)
        nx, nu = nlp.nx, nlp.nu
        cols = np.arange(nx + nu)  # block positions of X then U
        keep = np.isin(cols, self.a_v)
        self.next_cols_in_a = np.searchsorted(self.a_v, cols[keep])
        self.J_next_o = self.fns.j_next[self.oth_r][:, keep]  # (n_o, n_next_kept)
        if np.any(self.fns.j_next[self.loc_r]):
            raise AssertionError("local rows must not depend on the next interval")

    def evaluate(
        self, w: np.ndarray, P: np.ndarray, lam_other: np.ndarray, active_rho: float = 0.0
    ) -> Linearisation:
        """Linearise at scaled ``w`` with stage parameters ``P`` (N, n_p) and the
        current multipliers of the other rows ``lam_other`` (N, n_o).

        ``active_rho`` > 0 adds 0.5*rho*|J_A d + r_A|^2 to the quadratic model for the
        rows the multipliers mark active (one-interval rows with lam != 0) and for
        the variables at a bound: zero on the active set's linearisation, so the QP
        keeps its solution, but the curvature the constraints pin down is no longer
        seen as negative and clipped away (see :func:`_augment_active`)."""
        nlp = self.nlp
        n, nb, ngs = nlp.n_intervals, nlp.n_blk, nlp.n_g_stage
        nx, nu = nlp.nx, nlp.nu
        t0 = time.perf_counter()
        Y = nlp.blocks(w)
        Yn = np.roll(Y, -1, axis=0)
        dt, g, gdt, Jv = self.fns.jac(Y.T, Yn[:, :nx].T, Yn[:, nx : nx + nu].T, P.T)
        dt = np.asarray(dt).ravel()
        g = np.asarray(g).T  # (N, ngs)
        gdt = np.asarray(gdt).T  # (N, nb)
        J = np.asarray(Jv).T.reshape(n, nb, ngs).transpose(0, 2, 1)  # (N, ngs, nb)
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
        # local multipliers: grad_l + Jcc' lam_l + Joc' lam_o = 0
        rhs_l = grad[:, lv] + np.einsum("kor,ko->kr", Joc, lam_other)
        lam_local = -np.linalg.solve(Jcc.transpose(0, 2, 1), rhs_l[:, :, None])[:, :, 0]
        t2 = time.perf_counter()

        lam = np.zeros((n, ngs))
        lam[:, lr] = lam_local
        lam[:, orr] = lam_other
        Hv = self.fns.hess(Y.T, P.T, lam.T)
        Hf = np.asarray(Hv).T.reshape(n, nb, nb)
        t3 = time.perf_counter()

        Haa = Hf[:, av][:, :, av]
        Hal = Hf[:, av][:, :, lv]
        Hll = Hf[:, lv][:, :, lv]
        HalE = Hal @ E
        Hred = Haa + HalE + HalE.transpose(0, 2, 1) + E.transpose(0, 2, 1) @ Hll @ E
        Hred = 0.5 * (Hred + Hred.transpose(0, 2, 1))
        q = gdt[:, av] + np.einsum("kl,kla->ka", gdt[:, lv], E)
        q += np.einsum("kal,kl->ka", Hal, e) + np.einsum(
            "kla,kl->ka", E, np.einsum("klm,km->kl", Hll, e)
        )
        J_o = Joa + Joc @ E
        g_o = g[:, orr] + np.einsum("kol,kl->ko", Joc, e)
        if active_rho > 0.0:
            Yw = Y[:, av]
            _augment_active(
                Hred, q, J_o, g_o, lam_other, self.local_o, self.lo_o, self.hi_o,
                Yw, nlp.lbw.reshape(n, nb)[:, av], nlp.ubw.reshape(n, nb)[:, av], active_rho,
            )  # fmt: skip
        if self.convexify == "riccati":
            Hcvx, q_shift, n_neg = _riccati_convexify(
                Hred, J_o[:, self.cont_o], g_o[:, self.cont_o], nx, self.min_eig
            )
            q = q + q_shift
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
            J_full=J,
            lam_local=lam_local,
            n_negative=n_neg,
            timings={
                "jacobian": t1 - t0,
                "local": t2 - t1,
                "hessian": t3 - t2,
                "condense": t4 - t3,
            },
        )


def _clip_eigenvalues(H: np.ndarray, min_eig: float) -> tuple[np.ndarray, int]:
    """Blocks (N, n, n) with eigenvalues clipped at ``min_eig``; and the count of
    negative eigenvalues before clipping."""
    evals, evecs = np.linalg.eigh(H)
    n_neg = int(np.sum(evals < 0.0))
    evals = np.maximum(evals, min_eig)
    return (evecs * evals[:, None, :]) @ evecs.transpose(0, 2, 1), n_neg


def _riccati_convexify(
    H: np.ndarray, F: np.ndarray, c: np.ndarray, nx: int, min_eig: float
) -> tuple[np.ndarray, np.ndarray, int]:
    """Convexify block Hessians along the dynamics without changing the QP on them.

    The linearised continuity rows give dX_k+1 = F_k da_k + c_k (F: (N, nx, na), c:
    (N, nx)), X_k being the first nx entries of a_k.  Going backwards from the last
    interval (P_N = 0), M_k = H_k + F_k' P_k+1 F_k carries the curvature the future
    intervals have in the state that interval k hands on; P_k is the Schur complement
    of M_k on its state part, and the new block is M_k - diag(P_k, 0), which is PSD
    (rank = number of controls).  On steps that satisfy the dynamics the added
    terms 0.5 dX_k+1' P_k+1 dX_k+1 - 0.5 dX_k' P_k dX_k telescope to
    -0.5 dX_0' P_0 dX_0, which is put back on the first block; the linear part of
    the first term shifts the gradient by F_k' P_k+1 c_k.  So the convex QP has the
    same solution as the indefinite one whenever that one's Hessian is positive
    definite on the dynamics (Verschueren et al., 2017, "A sparsity preserving
    convexification procedure for indefinite quadratic programs arising in direct
    optimal control").  Only where M_k's control block (or the final P_0) is not
    positive definite are eigenvalues clipped at ``min_eig``: that is the one place
    the curvature changes.

    Returns:
        (N, na, na) PSD blocks, (N, na) gradient shift, number of clipped blocks.
    """
    n, na, _ = H.shape
    out = np.empty_like(H)
    q_shift = np.zeros((n, na))
    P_next = np.zeros((nx, nx))
    n_clipped = 0
    for k in range(n - 1, -1, -1):
        Fk = F[k]
        PF = P_next @ Fk
        M = H[k] + Fk.T @ PF
        M = 0.5 * (M + M.T)
        q_shift[k] = PF.T @ c[k]
        Muu = M[nx:, nx:]
        if Muu.size and np.linalg.eigvalsh(Muu)[0] < min_eig:
            evals, evecs = np.linalg.eigh(M)
            M = (evecs * np.maximum(evals, min_eig)) @ evecs.T
            Muu = M[nx:, nx:]
            n_clipped += 1
        Mxu = M[:nx, nx:]
        P_k = M[:nx, :nx] - Mxu @ np.linalg.solve(Muu, Mxu.T) if Muu.size else M[:nx, :nx]
        P_k = 0.5 * (P_k + P_k.T)
        out[k] = M
        out[k, :nx, :nx] -= P_k
        P_next = P_k
    evals, evecs = np.linalg.eigh(P_next)
    if evals[0] < 0.0:
        n_clipped += 1
    out[0, :nx, :nx] += (evecs * np.maximum(evals, 0.0)) @ evecs.T
    return out, q_shift, n_clipped


def _augment_active(
    H: np.ndarray,
    q: np.ndarray,
    J: np.ndarray,
    g: np.ndarray,
    lam: np.ndarray,
    one_interval: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    y: np.ndarray,
    lb: np.ndarray,
    ub: np.ndarray,
    rho: float,
) -> None:
    """Add rho * (curvature of the active constraints) to H (N, na, na) and q, in place.

    Active rows: inequality rows of one interval (``one_interval`` (n_o,) mask) whose
    multiplier in ``lam`` (N, n_o) is nonzero, taken at the bound its sign points to;
    their residual r = g - bound.  Active bounds: variables ``y`` (N, na) within 1e-9
    of a bound.  The term 0.5*rho*|J_A d + r_A|^2 vanishes wherever the QP keeps
    those constraints active.
    """
    ineq = one_interval & ~(lo == hi)
    bound = np.where(lam > 0.0, hi[None, :], lo[None, :])
    finite = np.isfinite(bound)
    r = g - np.where(finite, bound, 0.0)
    act = (np.abs(lam) > ACTIVE_LAM) & ineq[None, :] & finite & (np.abs(r) < ACTIVE_GAP)
    r = np.where(act, r, 0.0)
    Ja = J * act[:, :, None]
    H += rho * np.einsum("koa,kob->kab", Ja, Ja)
    q += rho * np.einsum("koa,ko->ka", Ja, r)
    at_bound = (np.abs(y - lb) <= 1e-9) | (np.abs(ub - y) <= 1e-9)
    idx = np.nonzero(at_bound)
    H[idx[0], idx[1], idx[1]] += rho
