"""The SQP's per-interval functions, compiled once per stage and evaluated in place.

Three functions of one interval's stage (see :mod:`seqlap.collocation`):

- ``values``: (y, x_next, u_next, p) -> (dt, g)
- ``jac``: (y, x_next, u_next, p) -> (dt, g, grad_dt, nonzeros of dg/dy)
- ``hess``: (y, p, lam) -> nonzeros of the Hessian of dt + lam'g with respect to y

They are JIT-compiled with the system's C compiler (CasADi's ``shell`` compiler)
where one exists, else interpreted, mapped over the intervals on two threads and
evaluated through CasADi's buffer interface: the inputs and outputs are numpy
arrays that CasADi reads and writes in place.  Measured on Berlin (776 intervals,
2 cores): calling the interpreted functions with numpy arguments and converting the
dense DM results took 0.10 s for the Jacobian and 0.10 s for the Hessian per SQP
iteration, mostly in the conversions; compiled and in place both take a few
milliseconds (``benchmarks/results/profile_berlin_sqp.txt``).

A stage is compiled once per process: windows of a lap share the lap's stage
function, so their evaluators reuse its compiled code (only the map differs).
"""

from __future__ import annotations

import logging
import threading

import casadi as ca
import numpy as np

from seqlap.jit import jit_options
from seqlap.mapped import Mapped

log = logging.getLogger(__name__)

# compiled stage functions by stage Function; the stage object is kept alive with them
_COMPILED: dict[int, tuple[ca.Function, dict[str, ca.Function]]] = {}
_LOCK = threading.Lock()


def _stage_level(stage: ca.Function, compiled: bool) -> tuple[dict[str, ca.Function], dict]:
    """The three stage-level functions and their sparsity (Jacobian and Hessian
    nonzero positions)."""
    nb = stage.size1_in(0)
    nx, nu, n_p = stage.size1_in(1), stage.size1_in(2), stage.size1_in(3)
    ngs = stage.size1_out(1)
    y = ca.SX.sym("y", nb)
    xn = ca.SX.sym("xn", nx)
    un = ca.SX.sym("un", nu)
    p = ca.SX.sym("p", n_p)
    lam = ca.SX.sym("lam", ngs)
    dt, g = stage(y, xn, un, p)
    J = ca.jacobian(g, y)
    H = ca.hessian(dt + ca.dot(lam, g), y)[0]
    jr, jc = J.sparsity().get_triplet()
    hr, hc = H.sparsity().get_triplet()
    pattern = {
        "jac": (np.asarray(jr), np.asarray(jc)),
        "hess": (np.asarray(hr), np.asarray(hc)),
    }
    opts = jit_options() if compiled else {}
    fns = {
        "values": ca.Function("stage_values", [y, xn, un, p], [dt, g], opts),
        "jac": ca.Function("stage_jac", [y, xn, un, p], [dt, g, ca.gradient(dt, y), J.nz[:]], opts),
        "hess": ca.Function("stage_hess", [y, p, lam], [H.nz[:]], opts),
    }
    # the rows' constant derivative with respect to the next interval's X, U
    jn = ca.Function(
        "stage_jnext", [y, xn, un, p], [ca.densify(ca.jacobian(g, ca.vertcat(xn, un)))]
    )
    pattern["j_next"] = np.asarray(jn(np.zeros(nb), np.zeros(nx), np.zeros(nu), np.zeros(n_p)))
    return fns, pattern


def _compiled_stage(stage: ca.Function, compiled: bool):
    key = id(stage)
    with _LOCK:
        if compiled and key in _COMPILED and _COMPILED[key][0] is stage:
            return _COMPILED[key][1]
        if compiled:
            try:
                out = _stage_level(stage, compiled=True)
            except RuntimeError as exc:  # no working C compiler
                log.info("stage functions not compiled (%s); interpreting them", exc)
                return _stage_level(stage, compiled=False)
            _COMPILED[key] = (stage, out)
            return out
        return _stage_level(stage, compiled=False)


class StageEvaluator:
    """The interval functions of one NLP (n intervals), compiled and evaluated in place.

    Args:
        stage: the NLP's stage Function (y, x_next, u_next, p) -> (dt, g).
        n: number of intervals.
        compiled: JIT-compile (falls back to interpreting without a C compiler).
        threads: evaluation threads of the maps.

    Attributes:
        j_next: (n_gs, nx + nu) constant derivative of the rows w.r.t. (X_k+1, U_k+1).
    """

    def __init__(self, stage: ca.Function, n: int, compiled: bool = True, threads: int = 2):
        fns, pattern = _compiled_stage(stage, compiled)
        self.nb, self.ngs = stage.size1_in(0), stage.size1_out(1)
        self.nx, self.nu = stage.size1_in(1), stage.size1_in(2)
        self.j_next = pattern["j_next"]
        jr, jc = pattern["jac"]
        hr, hc = pattern["hess"]
        self._j_flat = jr * self.nb + jc
        self._h_flat = hr * self.nb + hc
        self.n = n
        self._values = Mapped(fns["values"], n, threads)
        self._jac = Mapped(fns["jac"], n, threads)
        self._hess = Mapped(fns["hess"], n, threads)

    def _next(self, Y: np.ndarray):
        Yn = np.roll(Y, -1, axis=0)
        return Yn[:, : self.nx], Yn[:, self.nx : self.nx + self.nu]

    def values(self, Y: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Interval times (n,) [s] and rows (n, n_gs) of blocks Y (n, nb), parameters P."""
        dt, g = self._values(Y, *self._next(Y), P)
        return dt[:, 0], g

    def jacobian(self, Y: np.ndarray, P: np.ndarray):
        """(dt (n,), g (n, n_gs), grad_dt (n, nb), J (n, n_gs, nb) dense)."""
        dt, g, gdt, jnz = self._jac(Y, *self._next(Y), P)
        J = np.zeros((self.n, self.ngs * self.nb))
        J[:, self._j_flat] = jnz
        return dt[:, 0], g, gdt, J.reshape(self.n, self.ngs, self.nb)

    def hessian(self, Y: np.ndarray, P: np.ndarray, lam: np.ndarray) -> np.ndarray:
        """(n, nb, nb) Hessians of dt_k + lam_k'g_k w.r.t. y_k; lam (n, n_gs)."""
        (hnz,) = self._hess(Y, P, lam)
        H = np.zeros((self.n, self.nb * self.nb))
        H[:, self._h_flat] = hnz
        return H.reshape(self.n, self.nb, self.nb)
