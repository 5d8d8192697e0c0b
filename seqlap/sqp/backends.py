"""QP back ends behind one small interface: ``osqp``, ``clarabel``, ``piqp``, ``cvxpy``.

Each back end solves :class:`seqlap.sqp.qp.QP` instances of one fixed pattern.  It is
set up on the first call and afterwards only receives new values (OSQP's and
Clarabel's data updates, cvxpy's parameters), so factorisation patterns and the
symbolic analysis are reused across SQP iterations and replans.

All back ends return duals in one convention: at the solution
``P z + c + A' y + y_b = 0`` with y >= 0 on active upper bounds and y <= 0 on active
lower bounds (rows ``y``, variable bounds ``y_b``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import scipy.sparse as sp

from seqlap.errors import InputError
from seqlap.sqp.qp import QP

BIG = 1e30  # OSQP takes bounds at or beyond 1e30 as infinite (OSQP_INFTY)
#: PIQP's setting that refines every KKT solve (see :class:`PIQPBackend`).
REFINE = "iterative_refinement_always_enabled"


@dataclass(frozen=True)
class QPResult:
    """Outcome of one QP solve.

    Attributes:
        status: ``solved``, ``inaccurate`` (usable, lower accuracy), ``infeasible``,
            ``max_iterations``, ``failed``.
        z: (n_z,) primal solution; y: (m,) row duals; y_bounds: (n_z,) bound duals.
        iterations: the solver's iterations; time_s: wall time of setup/update + solve.
    """

    status: str
    z: np.ndarray
    y: np.ndarray
    y_bounds: np.ndarray
    iterations: int
    time_s: float


class QPBackend:
    """Interface of a QP back end."""

    name = "base"

    def solve(self, qp: QP, z0: np.ndarray | None = None, y0: np.ndarray | None = None) -> QPResult:
        raise NotImplementedError


class OSQPBackend(QPBackend):
    """OSQP's own API: bounds as identity rows, update of values, primal-dual warm start."""

    name = "osqp"
    DEFAULTS: ClassVar[dict[str, Any]] = {
        "eps_abs": 1e-6,
        "eps_rel": 1e-6,
        "max_iter": 20000,
        "polishing": True,
        "polish_refine_iter": 5,
        "verbose": False,
        "warm_starting": True,
        "adaptive_rho": True,
        "check_termination": 10,
        "scaling": 10,
    }

    def __init__(self, settings: dict[str, Any] | None = None):
        import osqp  # noqa: F401  (import error surfaces at construction)

        self.settings = {**self.DEFAULTS, **(settings or {})}
        self._solver = None
        self._eye: sp.csc_matrix | None = None

    def _stack(self, qp: QP):
        n = qp.P.shape[0]
        if self._eye is None:
            self._eye = sp.identity(n, format="csc")
        A = sp.vstack([qp.A, self._eye], format="csc")
        l = np.clip(np.concatenate([qp.l, qp.lb]), -BIG, BIG)
        u = np.clip(np.concatenate([qp.u, qp.ub]), -BIG, BIG)
        return A, l, u

    def solve(self, qp: QP, z0=None, y0=None) -> QPResult:
        import osqp

        t0 = time.perf_counter()
        A, l, u = self._stack(qp)
        m = qp.A.shape[0]
        if self._solver is None:
            self._solver = osqp.OSQP()
            # copies: OSQP keeps the arrays it is set up with and writes later
            # updates into them (measured: the first QP's P.data changed)
            self._solver.setup(qp.P.copy(), qp.c.copy(), A, l, u, **self.settings)
        else:
            self._solver.update(q=qp.c, l=l, u=u, Px=qp.P.data, Ax=A.data)
        if z0 is not None:
            self._solver.warm_start(x=z0, y=y0 if y0 is not None else None)
        # the status says what went wrong (OSQP's future default raises instead)
        res = self._solver.solve(raise_error=False)
        elapsed = time.perf_counter() - t0
        status = _osqp_status(res.info.status)
        z = np.asarray(res.x, dtype=float)
        y = np.asarray(res.y, dtype=float)
        if z.size != qp.P.shape[0] or not np.all(np.isfinite(z)):
            status = "failed" if status in ("solved", "inaccurate") else status
            z = np.zeros(qp.P.shape[0])
            y = np.zeros(A.shape[0])
        return QPResult(status, z, y[:m], y[m:], int(res.info.iter), elapsed)


def _osqp_status(text: str) -> str:
    text = str(text).lower()
    if text == "solved":
        return "solved"
    if "inaccurate" in text and "infeasible" not in text:
        return "inaccurate"
    if "infeasible" in text:
        return "infeasible"
    if "maximum iterations" in text or "max_iter" in text:
        return "max_iterations"
    return "failed"


class ClarabelBackend(QPBackend):
    """Clarabel's own API: rows split into zero and nonnegative cones once."""

    name = "clarabel"
    DEFAULTS: ClassVar[dict[str, Any]] = {
        "verbose": False,
        "tol_gap_abs": 1e-9,
        "tol_gap_rel": 1e-9,
        "tol_feas": 1e-9,
        "max_iter": 200,
        "presolve_enable": False,
        "input_sparse_dropzeros": False,
        "equilibrate_enable": True,
    }

    def __init__(self, settings: dict[str, Any] | None = None):
        import clarabel  # noqa: F401

        self.settings = {**self.DEFAULTS, **(settings or {})}
        self._solver = None
        self._layout = None

    def _build(self, qp: QP):
        """Stack [A_eq; A_up; -A_lo; I_ub; -I_lb] once; remember the index maps."""
        m = qp.A.shape[0]
        n = qp.P.shape[0]
        eq, up, lo, ub, lb = qp.bound_masks()
        eye = sp.identity(n, format="csr")
        Ar = qp.A.tocsr()
        blocks = [Ar[eq], Ar[up], -Ar[lo], eye[ub], -eye[lb]]
        A = sp.vstack(blocks, format="csc")
        # data map: A.data = S @ [qp.A.data, 1] via pattern positions
        self._layout = (eq, up, lo, ub, lb, m, n)
        return A

    def _rhs(self, qp: QP) -> np.ndarray:
        eq, up, lo, ub, lb, _, _ = self._layout
        return np.concatenate([qp.u[eq], qp.u[up], -qp.l[lo], qp.ub[ub], -qp.lb[lb]])

    def solve(self, qp: QP, z0=None, y0=None) -> QPResult:
        import clarabel

        t0 = time.perf_counter()
        if self._solver is None or self._pattern_changed(qp):
            A = self._build(qp)
            eq, up, lo, ub, lb, _, _ = self._layout
            cones = [
                clarabel.ZeroConeT(int(eq.sum())),
                clarabel.NonnegativeConeT(int(up.sum() + lo.sum() + ub.sum() + lb.sum())),
            ]
            settings = clarabel.DefaultSettings()
            for k, v in self.settings.items():
                setattr(settings, k, v)
            self._A_pattern = A
            self._solver = clarabel.DefaultSolver(qp.P, qp.c, A, self._rhs(qp), cones, settings)
        else:
            A = self._stacked(qp)
            self._solver.update(P=qp.P.data, q=qp.c, A=A.data, b=self._rhs(qp))
        sol = self._solver.solve()
        elapsed = time.perf_counter() - t0
        eq, up, lo, ub, lb, m, n = self._layout
        zdual = np.asarray(sol.z, dtype=float)
        # split duals back: Clarabel's z >= 0 on Ax + s = b
        c = np.cumsum([0, eq.sum(), up.sum(), lo.sum(), ub.sum(), lb.sum()])
        y = np.zeros(m)
        y[eq] = zdual[c[0] : c[1]]
        y[up] += zdual[c[1] : c[2]]
        y[lo] -= zdual[c[2] : c[3]]
        yb = np.zeros(n)
        yb[ub] += zdual[c[3] : c[4]]
        yb[lb] -= zdual[c[4] : c[5]]
        status = _clarabel_status(str(sol.status))
        z = np.asarray(sol.x, dtype=float)
        return QPResult(status, z, y, yb, int(sol.iterations), elapsed)

    def _pattern_changed(self, qp: QP) -> bool:
        masks = zip(self._layout[:5], qp.bound_masks(), strict=True)
        return not all(np.array_equal(old, new) for old, new in masks)

    def _stacked(self, qp: QP) -> sp.csc_matrix:
        eq, up, lo, ub, lb, _, n = self._layout
        eye = sp.identity(n, format="csr")
        Ar = qp.A.tocsr()
        return sp.vstack([Ar[eq], Ar[up], -Ar[lo], eye[ub], -eye[lb]], format="csc")


def _clarabel_status(text: str) -> str:
    text = text.lower()
    if text == "solved":
        return "solved"
    if "almostsolved" in text or "almost" in text:
        return "inaccurate"
    if "infeasible" in text:
        return "infeasible"
    if "maxiterations" in text or "maxtime" in text:
        return "max_iterations"
    return "failed"


class PIQPBackend(QPBackend):
    """PIQP's own API (proximal interior point, sparse LDL'): equality rows as ``A z = b``,
    the other rows as ``h_l <= G z <= h_u``, split once; later QPs only update values.

    Measured on the Berlin replan QPs (21,728 variables, 11,640 rows): 24-28
    iterations and about 0.3 s per QP, against about 0.85 s for Clarabel's 24-26
    iterations; PIQP's other KKT solvers (condensed, multistage) were slower, and the
    multistage one does not fit the lap's cyclic coupling.  ``max_iter`` is 100.
    The lap's QPs take 17-33 iterations (Berlin double track at most 29, the
    torque-vectoring replans on Spielberg and Budapest at most 33), but a window's
    can take more: on the Berlin oil-spot window (from the SQP's own plan) 9 of 145
    took 51-91.  Held to 50 (stop 18), those went to the retry and then to
    :class:`RescuedQP` (46 rescued), and the window's replan took 166 iterations
    and 40 s against 83 and 12 s.  The stalls below run to any limit (250 on the
    cold example at ds = 20 m), so the limit costs them time: at 50 a Spielberg
    torque-vectoring replan took 16.5 s against 18.0 s at 100, the same
    iterations.  Being an interior-point method it takes no warm start: ``z0`` and
    ``y0`` are ignored (the active-set layer in front of it does the warm starting).

    A QP that ends at ``max_iter`` or ``failed`` is solved once more with PIQP's
    iterative refinement of every KKT solve (``stats["refined"]`` counts them).
    Measured on the whole-lap QPs of the torque-vectoring model (Spielberg, a global friction
    scale): PIQP's dual residual stalled at about 1e-6 from its 28th iteration (step
    lengths 0, regularisation at its floor) until the limit (then 100), 1.5 s per QP,
    and Clarabel then took 2 s more; refined, PIQP solves them in 30-33 iterations
    (0.7 s), and that replan took 15 s against 33 s.  Refinement is not left on: on
    the Berlin double-track QPs, which never stall, it costs 28 % more time per QP
    for the same iterations, and kept on after the first stall it changed the
    active-set layer's path on a torque-vectoring replan (18 s against 12 s).  A
    setting ``iterative_refinement_always_enabled`` given by the user is kept as
    given (no retry).
    """

    name = "piqp"
    DEFAULTS: ClassVar[dict[str, Any]] = {
        "eps_abs": 1e-9,
        "eps_rel": 1e-10,
        "max_iter": 100,
        "verbose": False,
    }

    def __init__(self, settings: dict[str, Any] | None = None):
        import piqp  # noqa: F401  (import error surfaces at construction)

        self.settings = {**self.DEFAULTS, **(settings or {})}
        self._may_refine = REFINE not in self.settings
        self.stats = {"refined": 0}  # QPs solved again with refinement (see the class)
        self._solver = None
        self._eq: np.ndarray | None = None
        self._ineq: np.ndarray | None = None

    def _split(self, qp: QP):
        eq, ineq = self._eq, self._ineq
        Ar = qp.A.tocsr()
        return Ar[eq].tocsc(), qp.u[eq], Ar[ineq].tocsc(), qp.l[ineq], qp.u[ineq]

    def solve(self, qp: QP, z0=None, y0=None) -> QPResult:
        import piqp

        t0 = time.perf_counter()
        eq = qp.equality_rows
        # rows without a finite bound (a window's released rows) are left out: PIQP
        # would zero them itself, and print a warning on every solve
        ineq = ~eq & (np.isfinite(qp.l) | np.isfinite(qp.u))
        if (
            self._solver is None
            or not np.array_equal(eq, self._eq)
            or not np.array_equal(ineq, self._ineq)
        ):
            self._eq, self._ineq = eq, ineq
            self._solver = piqp.SparseSolver()
            for key, value in self.settings.items():
                if not hasattr(self._solver.settings, key):
                    raise InputError(f"unknown PIQP setting {key!r} in the QP settings")
                setattr(self._solver.settings, key, value)
            A_eq, b, G, h_l, h_u = self._split(qp)
            self._solver.setup(qp.P, qp.c, A_eq, b, G, h_l, h_u, qp.lb, qp.ub)
        else:
            A_eq, b, G, h_l, h_u = self._split(qp)
            self._solver.update(
                P=qp.P, c=qp.c, A=A_eq, b=b, G=G, h_l=h_l, h_u=h_u, x_l=qp.lb, x_u=qp.ub
            )
        status = _piqp_status(str(self._solver.solve()))
        iterations = int(self._solver.result.info.iter)
        if status in ("max_iterations", "failed") and self._may_refine:
            setattr(self._solver.settings, REFINE, True)
            status = _piqp_status(str(self._solver.solve()))
            iterations += int(self._solver.result.info.iter)
            setattr(self._solver.settings, REFINE, False)
            self.stats["refined"] += 1
        res = self._solver.result
        y = np.zeros(qp.A.shape[0])
        y[eq] = res.y
        y[ineq] = np.asarray(res.z_u) - np.asarray(res.z_l)
        y_bounds = np.asarray(res.z_bu) - np.asarray(res.z_bl)
        z = np.array(res.x, dtype=float)
        return QPResult(status, z, y, y_bounds, iterations, time.perf_counter() - t0)


def _piqp_status(text: str) -> str:
    text = text.lower()
    if text.endswith("piqp_solved"):
        return "solved"
    if "infeasible" in text:
        return "infeasible"
    if "max_iter" in text:
        return "max_iterations"
    return "failed"


class RescuedQP(QPBackend):
    """A back end with a second one for the QPs that the first does not solve.

    A QP that ``first`` ends with ``max_iterations`` or ``failed`` is solved again by
    ``rescue``; its result is returned, with the iterations and time of both.  The
    SQP's QP is always feasible (elastic), so such an end is numerical, not a
    property of the QP.  Measured on the cold example at ds = 20 m: from its 68th
    iteration PIQP ended every QP at its limit of 250 iterations (the Hessian's
    entries up to 1e12, the augmentation at its cap with an l1 weight of 1e4), and
    the solve ``failed`` with the radius collapsed; Clarabel solved each of those
    QPs in about 20 iterations.  ``stats["rescued"]`` counts the QPs handed over.
    """

    def __init__(self, first: QPBackend, rescue: QPBackend):
        self.first, self.rescue = first, rescue
        self.name = first.name
        self.stats = {"rescued": 0}

    def solve(self, qp: QP, z0=None, y0=None) -> QPResult:
        res = self.first.solve(qp, z0, y0)
        if res.status not in ("max_iterations", "failed"):
            return res
        self.stats["rescued"] += 1
        again = self.rescue.solve(qp, z0, y0)
        return QPResult(
            again.status, again.z, again.y, again.y_bounds,
            res.iterations + again.iterations, res.time_s + again.time_s,
        )  # fmt: skip


BACKENDS: dict[str, type[QPBackend]] = {
    "osqp": OSQPBackend,
    "clarabel": ClarabelBackend,
    "piqp": PIQPBackend,
}


def make_backend(name: str, settings: dict[str, Any] | None = None) -> QPBackend:
    """A QP back end by name (``osqp``, ``clarabel``, ``piqp``, ``cvxpy``).

    ``settings`` go to the back end; for ``cvxpy``, ``settings["solver"]`` picks the
    cvxpy solver.  Raises :class:`InputError` for an unknown name, and for ``cvxpy``
    when cvxpy is not installed or the solver is unknown or not installed.
    """
    if name == "cvxpy":
        try:
            from seqlap.sqp.cvxpy_backend import CvxpyBackend
        except ImportError as exc:  # pragma: no cover - scipy/cvxpy installation problems
            raise InputError(
                f"QP back end 'cvxpy' cannot be loaded ({exc}); choose osqp or clarabel"
            ) from exc

        return CvxpyBackend(settings)  # raises InputError if cvxpy or the solver is missing
    if name not in BACKENDS:
        raise InputError(f"unknown QP back end {name!r}: choose osqp, clarabel, piqp or cvxpy")
    return BACKENDS[name](settings)
