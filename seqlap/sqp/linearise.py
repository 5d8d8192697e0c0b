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

from seqlap.collocation import CollocationNLP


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
        "stage_jac", [y, xn, un, p], [dt, g, ca.gradient(dt, y), ca.vec(ca.densify(ca.jacobian(g, y)))]
    )
    lag = dt + ca.dot(lam, g)
    hess = ca.Function("stage_hess", [y, p, lam], [ca.vec(ca.densify(ca.hessian(lag, y)[0]))])
    j_next_fn = ca.Function("stage_jnext", [y, xn, un, p], [ca.densify(ca.jacobian(g, ca.vertcat(xn, un)))])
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

    def __init__(self, nlp: CollocationNLP, min_eig: float = 1e-6, parallel: bool = True):
        self.nlp = nlp
        self.fns = stage_functions(nlp, parallel=parallel)
        self.min_eig = float(min_eig)
        nb = nlp.n_blk
        self.loc_v = nlp.local_vars
        self.a_v = np.setdiff1d(np.arange(nb), self.loc_v)
        self.loc_r = nlp.local_rows
        self.oth_r = np.setdiff1d(np.arange(nlp.n_g_stage), self.loc_r)
        self.na = self.a_v.size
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

    def evaluate(self, w: np.ndarray, P: np.ndarray, lam_other: np.ndarray) -> Linearisation:
        """Linearise at scaled ``w`` with stage parameters ``P`` (N, n_p) and the
        current multipliers of the other rows ``lam_other`` (N, n_o)."""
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
        q += np.einsum("kal,kl->ka", Hal, e) + np.einsum("kla,kl->ka", E, np.einsum("klm,km->kl", Hll, e))
        evals, evecs = np.linalg.eigh(Hred)
        n_neg = int(np.sum(evals < 0.0))
        evals = np.maximum(evals, self.min_eig)
        Hcvx = (evecs * evals[:, None, :]) @ evecs.transpose(0, 2, 1)
        J_o = Joa + Joc @ E
        g_o = g[:, orr] + np.einsum("kol,kl->ko", Joc, e)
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
            timings={"jacobian": t1 - t0, "local": t2 - t1, "hessian": t3 - t2, "condense": t4 - t3},
        )
