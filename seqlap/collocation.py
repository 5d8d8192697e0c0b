"""Gauss-Legendre collocation (d = 3) of the minimum-lap-time problem: NLP(w; p).

This is the one place that builds the NLP.  Solvers (IPOPT in :mod:`reference`, the
SQP in :mod:`seqlap.sqp`) only consume it.

Layout.  The lap is cut into N intervals [s_k, s_k+1] of length ds (the track grid).
Per interval k the decision variables form one block ``y_k`` (scaled, order one)::

    y_k = [X_k (nx) | U_k (nu) | Xc_k,1 .. Xc_k,d (d*nx)]      w = [y_0, ..., y_N-1]

X_k is the state at s_k, U_k the control held constant on the interval, Xc_k,j the
states at the Gauss-Legendre points s_k + tau_j*ds.  The lap is closed by wrapping
indices: X_N = X_0 and U_N = U_0 (periodic lap, periodic regularisation (23)).

Per interval the constraint rows are, in this order (all scaled to order one)::

    coll_k (d*nx)  collocation equations (20c)                       = 0
    cont_k (nx)    continuity P_k(s_k+1) - X_k+1 (20d)                = 0
    path_k (n_h)   Kamm circles, power, drive/brake, load transfer   in [lower, upper]
    rate_k (n_r)   actuator rate limits (14), multiplied through by SF_k*ds

Every row of interval k is a function of y_k and, linearly, of X_k+1 and U_k+1: the
stage function :attr:`CollocationNLP.stage` maps (y_k, X_k+1, U_k+1, p_k) to the
interval's time dt_k and rows g_k.  The objective is sum_k dt_k + 0.5 w'Qw with the
constant positive semidefinite regularisation Q of eq. (24).

Parameters.  p_k = [kappa at s_k and at the d collocation points | mu_ref (4) |
friction-fit coefficients (4*n_coeffs) | basis centres (n_coeffs) | sigma].  Friction
enters only through p: a new friction map changes parameter values, never the NLP's
structure or sparsity.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np
import scipy.sparse as sp

from seqlap.errors import InputError
from seqlap.friction import FrictionBasis, FrictionMap, WheelFriction, WheelFrictionFitter
from seqlap.jit import jit_options
from seqlap.mapped import Mapped
from seqlap.model import STATES, WHEELS, VehicleModel

#: Degree of the collocation polynomial (Gauss-Legendre points).
DEGREE = 3
#: Fewest intervals accepted for a lap.
MIN_INTERVALS = 20
#: Which friction scales the lateral tyre force (see :func:`build_nlp`).
TYRE_FRICTION = ("reference", "wheel")


def legendre_coefficients(d: int = DEGREE) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Collocation coefficients on the unit interval.

    Returns:
        tau: (d+1,) points 0, tau_1..tau_d (Gauss-Legendre roots on [0, 1]).
        C: (d+1, d+1) C[r, j] = derivative of Lagrange polynomial r at tau_j.
        D: (d+1,) value of each Lagrange polynomial at 1 (continuity).
        B: (d+1,) integral of each Lagrange polynomial over [0, 1] (quadrature).
    """
    tau = np.append(0.0, ca.collocation_points(d, "legendre"))
    C = np.zeros((d + 1, d + 1))
    D = np.zeros(d + 1)
    B = np.zeros(d + 1)
    for r in range(d + 1):
        poly = np.poly1d([1.0])
        for j in range(d + 1):
            if j != r:
                poly *= np.poly1d([1.0, -tau[j]]) / (tau[r] - tau[j])
        D[r] = poly(1.0)
        deriv = np.polyder(poly)
        C[r, :] = deriv(tau)
        B[r] = np.polyint(poly)(1.0)
    return tau, C, D, B


@dataclass(frozen=True)
class FrictionLayout:
    """Structure of the friction part of p_k (fixed when the NLP is built).

    Attributes:
        kind: ``gaussian`` or ``linear``.
        n_coeffs: basis functions per wheel.
    """

    kind: str
    n_coeffs: int


@dataclass
class CollocationNLP:
    """The collocation NLP of one (track, vehicle, model, ds, friction basis).

    Build with :func:`build_nlp`.  Arrays of physical quantities are in SI units;
    everything the solvers see is scaled.

    Attributes:
        model: the vehicle model.
        n_intervals: N.
        ds_m: interval length [m].
        s_m: (N,) grid positions s_k [m].
        friction: the friction-basis layout.
        nx, nu, n_blk: states, controls and variables per interval block.
        n_g_stage: constraint rows per interval.
        x_scale, u_scale: (nx,), (nu,) physical scale of each state / control.
        lbw, ubw: (N*n_blk,) scaled variable bounds.
        lbg, ubg: (N*n_g_stage,) constraint bounds.
        Q: (N*n_blk, N*n_blk) sparse PSD regularisation (objective 0.5 w'Qw).
        stage: CasADi Function (y, x_next, u_next, p) -> (dt, g) of one interval.
        track_params: (N, n_p) the parameter columns fixed by the track (curvature);
            the friction columns are filled by :meth:`parameters`.
        row_names: (n_g_stage,) name of each row of an interval.
    """

    model: VehicleModel
    n_intervals: int
    ds_m: float
    s_m: np.ndarray
    friction: FrictionLayout
    x_scale: np.ndarray
    u_scale: np.ndarray
    lbw: np.ndarray
    ubw: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    Q: sp.csc_matrix
    stage: ca.Function
    track_params: np.ndarray
    row_names: tuple[str, ...]
    n_lo_m: np.ndarray
    n_hi_m: np.ndarray
    tyre_friction: str = "reference"
    _nlp_cache: dict = field(default_factory=dict, repr=False)

    # ---- sizes -------------------------------------------------------------------
    @property
    def nx(self) -> int:
        return self.model.nx

    @property
    def nu(self) -> int:
        return self.model.nu

    @property
    def n_blk(self) -> int:
        return self.nx + self.nu + DEGREE * self.nx

    @property
    def n_w(self) -> int:
        return self.n_intervals * self.n_blk

    @property
    def n_g_stage(self) -> int:
        return len(self.row_names)

    @property
    def n_g(self) -> int:
        return self.n_intervals * self.n_g_stage

    @property
    def n_p(self) -> int:
        return self.track_params.shape[1]

    def shares_structure(self, other: CollocationNLP) -> bool:
        """Whether ``other`` differs from this NLP in its variable bounds, grid
        positions and track parameters only: the same stage function, intervals,
        row bounds and regularisation, so a solver built for one solves the other
        (two windows of the same length elsewhere on the lap, :mod:`seqlap.window`).
        """
        return (
            other.stage is self.stage
            and other.n_intervals == self.n_intervals
            and other.track_params.shape == self.track_params.shape
            and np.array_equal(other.lbg, self.lbg)
            and np.array_equal(other.ubg, self.ubg)
            and other.Q.shape == self.Q.shape
            and (other.Q != self.Q).nnz == 0
        )

    def stretch_regularisation(self, n_blocks: int) -> sp.csc_matrix:
        """The regularisation matrix of a stretch of ``n_blocks`` of this NLP's
        blocks (a window's NLP, :func:`seqlap.window.make_window`): the same for
        every stretch of that length, so built once per length and kept (5-7 ms on
        Berlin's 500 m windows)."""
        key = ("stretch_Q", int(n_blocks))
        if key not in self._nlp_cache:
            self._nlp_cache[key] = _regularisation_matrix(self.model, int(n_blocks), self.u_scale)
        return self._nlp_cache[key]

    # ---- structure the SQP exploits --------------------------------------------
    @property
    def local_vars(self) -> np.ndarray:
        """Indices within a block of the variables local to one interval: the
        collocation states and, with load transfer, Gamma_y.  They appear in no other
        interval's rows and in no regularisation term, and are unbounded."""
        nx, nu = self.nx, self.nu
        idx = list(range(nx + nu, self.n_blk))
        if "gamma_y" in self.model.controls:
            idx.insert(0, nx + self.model.controls.index("gamma_y"))
        return np.array(idx, dtype=int)

    @property
    def local_rows(self) -> np.ndarray:
        """Indices within an interval's rows of the equalities that determine the
        local variables: the collocation equations and the load-transfer equality."""
        idx = list(range(DEGREE * self.nx))
        if "load_transfer" in self.row_names:
            idx.append(self.row_names.index("load_transfer"))
        return np.array(idx, dtype=int)

    def tyre_mu(self, p: ca.SX, n_m: ca.SX) -> ca.SX:
        """mu per wheel (4,) of the lateral tyre force for stage parameters ``p``
        (n_p,) at offset ``n_m`` [m] (see ``tyre_friction`` of :func:`build_nlp`)."""
        d = DEGREE
        if self.tyre_friction == "reference":
            return p[d + 1 : d + 5]
        nc = self.friction.n_coeffs
        coeffs = p[d + 5 : d + 5 + 4 * nc]
        centres = p[d + 5 + 4 * nc : d + 5 + 5 * nc]
        return _friction_expr(self.friction, n_m, coeffs, centres, p[-1])

    # ---- parameters ------------------------------------------------------------
    def fit_friction(
        self, track, friction_map: FrictionMap, basis: FrictionBasis | None = None
    ) -> tuple[np.ndarray, WheelFriction]:
        """Fit ``friction_map`` per wheel on this NLP's lateral bounds (paper 4.3).

        Args:
            track: the track the NLP was built on.
            friction_map: a :class:`seqlap.friction.FrictionMap`.
            basis: a :class:`seqlap.friction.FrictionBasis` of this NLP's kind and
                size; None uses the default basis of that kind.

        Returns:
            (stage parameters (N, n_p) from :meth:`parameters`, the
            :class:`seqlap.friction.WheelFriction` fit).
        """
        if basis is None:
            basis = FrictionBasis(kind=self.friction.kind, n_gauss=self.friction.n_coeffs)
        # the fit's map-independent part is kept per (track, basis): replans refit often
        fitters = self._nlp_cache.setdefault("fitters", [])
        fitter = next((f for t, b, f in fitters if t is track and b == basis), None)
        if fitter is None:
            fitter = WheelFrictionFitter(
                track, self.model.vehicle, basis, n_lo_m=self.n_lo_m, n_hi_m=self.n_hi_m
            )
            fitters[:] = [*fitters[-3:], (track, basis, fitter)]
        fit = fitter.fit(friction_map)
        return self.parameters(fit), fit

    def parameters(self, friction) -> np.ndarray:
        """Stage parameters (N, n_p) for a per-wheel friction fit.

        Args:
            friction: a :class:`seqlap.friction.WheelFriction` fitted on this NLP's
                track and lateral bounds, with the basis the NLP was built for.
        """
        coeffs = np.asarray(friction.coeffs, dtype=float)
        n = self.n_intervals
        nc = self.friction.n_coeffs
        if coeffs.shape != (n, 4, nc) or friction.basis.kind != self.friction.kind:
            raise InputError(
                f"friction fit has coefficients of shape {coeffs.shape} ({friction.basis.kind}); "
                f"this NLP was built for ({n}, 4, {nc}) ({self.friction.kind}): refit the map "
                "on the planner's track with the planner's friction basis"
            )
        mu_ref = np.asarray(friction.mu_ref, dtype=float).reshape(n, 4)
        centres = np.asarray(friction.centres_m, dtype=float).reshape(n, nc)
        sigma = np.asarray(friction.sigma_m, dtype=float).reshape(n, 1)
        p = self.track_params.copy()
        nk = DEGREE + 1
        p[:, nk : nk + 4] = mu_ref
        p[:, nk + 4 : nk + 4 + 4 * nc] = coeffs.reshape(n, 4 * nc)
        p[:, nk + 4 + 4 * nc : nk + 4 + 5 * nc] = centres
        p[:, -1] = sigma[:, 0]
        if not np.all(np.isfinite(p)):
            raise InputError(
                "friction fit contains NaN or inf: check the friction map covers the track"
            )
        return p

    # ---- views -------------------------------------------------------------------
    def blocks(self, w: np.ndarray) -> np.ndarray:
        """(N, n_blk) view of a scaled variable vector (N*n_blk,)."""
        return np.asarray(w, dtype=float).reshape(self.n_intervals, self.n_blk)

    def unpack(self, w: np.ndarray) -> dict[str, np.ndarray]:
        """Physical states and controls of a scaled variable vector.

        Returns:
            dict with ``x`` (N, nx) states at s_k, ``u`` (N, nu) controls on each
            interval, ``xc`` (N, d, nx) states at the collocation points, and one
            (N,) entry per state and control name.
        """
        b = self.blocks(w)
        nx, nu = self.nx, self.nu
        x = b[:, :nx] * self.x_scale
        u = b[:, nx : nx + nu] * self.u_scale
        xc = b[:, nx + nu :].reshape(self.n_intervals, DEGREE, nx) * self.x_scale
        out: dict[str, np.ndarray] = {"x": x, "u": u, "xc": xc}
        out.update({name: x[:, i] for i, name in enumerate(STATES)})
        out.update({name: u[:, i] for i, name in enumerate(self.model.controls)})
        return out

    def pack(self, x: np.ndarray, u: np.ndarray, xc: np.ndarray | None = None) -> np.ndarray:
        """Scaled variable vector from physical states (N, nx), controls (N, nu) and
        collocation states (N, d, nx); without ``xc`` the collocation states are
        interpolated linearly between X_k and X_k+1."""
        n = self.n_intervals
        x = np.asarray(x, dtype=float).reshape(n, self.nx)
        u = np.asarray(u, dtype=float).reshape(n, self.nu)
        if xc is None:
            tau = legendre_coefficients()[0][1:]
            x_next = np.roll(x, -1, axis=0)
            xc = x[:, None, :] + tau[None, :, None] * (x_next - x)[:, None, :]
        xs = x / self.x_scale
        us = u / self.u_scale
        xcs = np.asarray(xc, dtype=float).reshape(n, DEGREE, self.nx) / self.x_scale
        return np.hstack([xs, us, xcs.reshape(n, -1)]).ravel()

    # ---- evaluation ---------------------------------------------------------------
    def symbolic(self) -> dict[str, ca.MX]:
        """The whole NLP as CasADi MX expressions: ``x`` (w), ``p`` (p as (n_p*N,)
        vector, stage-major), ``f`` (objective), ``g`` (rows, interval-major),
        ``dt`` (N,) interval times.  Built once and cached."""
        if "sym" in self._nlp_cache:
            return self._nlp_cache["sym"]
        n, nx, nu, nb = self.n_intervals, self.nx, self.nu, self.n_blk
        w = ca.MX.sym("w", self.n_w)
        p = ca.MX.sym("p", self.n_p * n)
        W = ca.reshape(w, nb, n)
        P = ca.reshape(p, self.n_p, n)
        idx_next = [*list(range(1, n)), 0]
        W_next = W[:, idx_next]
        dt, G = self.stage.map(n)(W, W_next[:nx, :], W_next[nx : nx + nu, :], P)
        Q = ca.DM(self.Q)
        f = ca.sum2(dt) + 0.5 * ca.dot(w, ca.mtimes(Q, w))
        sym = {"x": w, "p": p, "f": f, "g": ca.vec(G), "dt": dt.T}
        self._nlp_cache["sym"] = sym
        return sym

    def functions(self) -> dict[str, ca.Function]:
        """Numerical functions of the whole NLP: ``f(w, p)``, ``g(w, p)``, ``dt(w, p)``
        (the MX form of :meth:`symbolic`; :meth:`evaluate` and :meth:`stage_values`
        give the same numbers faster)."""
        if "fun" not in self._nlp_cache:
            s = self.symbolic()
            x, p = s["x"], s["p"]
            self._nlp_cache["fun"] = {
                "f": ca.Function("f", [x, p], [s["f"]]),
                "g": ca.Function("g", [x, p], [s["g"]]),
                "dt": ca.Function("dt", [x, p], [s["dt"]]),
            }
        return self._nlp_cache["fun"]

    def evaluate(self, w: np.ndarray, params: np.ndarray) -> dict[str, Any]:
        """The NLP at a scaled variable vector ``w`` (n_w,) in one evaluation.

        Returns:
            ``f`` objective (lap time + regularisation) [s], ``g`` (n_g,) rows,
            ``dt`` (N,) interval times [s], ``lap_time`` their sum [s],
            ``row_violation`` (n_g,) each row's violation of its bounds, and
            ``violation`` (largest row violation, largest bound violation) in the
            rows' and variables' units.
        """
        w = np.asarray(w, dtype=float).ravel()
        dt, g = self.stage_values(w, params)
        f = float(np.sum(dt) + 0.5 * w @ (self.Q @ w))
        g = g.ravel()
        viol_g = np.maximum(np.maximum(self.lbg - g, g - self.ubg), 0.0)
        viol_w = np.maximum(np.maximum(self.lbw - w, w - self.ubw), 0.0)
        return {
            "f": f,
            "g": g,
            "dt": dt,
            "lap_time": float(np.sum(dt)),
            "row_violation": viol_g,
            "violation": (float(np.max(viol_g, initial=0.0)), float(np.max(viol_w, initial=0.0))),
        }

    def derivative_functions(self, compiled: bool = False) -> dict[str, ca.Function]:
        """The NLP's functions with first and second derivatives assembled per stage.

        Derivatives are taken of the small SX stage function once (Jacobian of g_k
        with respect to (y_k, X_k+1, U_k+1), gradient of dt_k and the upper triangle
        of the Hessian of lam_f*dt_k + lam_k'g_k with respect to y_k; g_k is linear
        in X_k+1 and U_k+1, so these carry no second derivatives), mapped over the N
        intervals and scattered into the global sparse matrices.  This gives the
        same numbers as CasADi's automatic derivatives of :meth:`symbolic` at a small
        fraction of the build time (the whole-NLP expansion and colouring are never
        done).  The signatures are those ``nlpsol`` expects for its ``grad_f``,
        ``jac_g`` and ``hess_lag`` options:

        - ``f``: (x, p) -> f;  ``g``: (x, p) -> g
        - ``grad_f``: (x, p) -> (f, grad_f)
        - ``jac_g``: (x, p) -> (g, jac_g) with jac_g (n_g, n_w) sparse
        - ``hess_lag``: (x, p, lam_f, lam_g) -> triu(H), H the Hessian of
          lam_f*f + lam_g'g

        Args:
            compiled: JIT-compile the two stage functions to C (CasADi's ``shell``
                compiler, i.e. the system's ``cc``); a few seconds more to build,
                evaluations several times faster.
        """
        key = ("deriv", bool(compiled))
        if key in self._nlp_cache:
            return self._nlp_cache[key]
        n, nx, nu, nb = self.n_intervals, self.nx, self.nu, self.n_blk
        ng = self.n_g_stage
        n_p = self.n_p
        # ---- stage level (SX) ----
        y = ca.SX.sym("y", nb)
        xn = ca.SX.sym("x_next", nx)
        un = ca.SX.sym("u_next", nu)
        ps = ca.SX.sym("p", n_p)
        lam_f = ca.SX.sym("lam_f")
        lam = ca.SX.sym("lam", ng)
        dt, g = self.stage(y, xn, un, ps)
        z = ca.vertcat(y, xn, un)
        jac = ca.jacobian(g, z)
        grad_dt = ca.gradient(dt, y)
        lag = lam_f * dt + ca.dot(lam, g)
        hess_full = ca.hessian(lag, z)[0]
        if hess_full[nb:, :].nnz() != 0:  # pragma: no cover - guards the stage layout
            raise RuntimeError("stage rows must be linear in X_k+1 and U_k+1")
        hess = ca.triu(hess_full[:nb, :nb])
        jac_sp, hess_sp = jac.sparsity(), hess.sparsity()
        fopts = jit_options() if compiled else {}
        stage_d = ca.Function(
            "stage_derivs",
            [y, xn, un, ps],
            [dt, g, grad_dt, jac.nz[:]],
            ["y", "x_next", "u_next", "p"],
            ["dt", "g", "grad_dt", "jac_nz"],
            fopts,
        )
        stage_h = ca.Function("stage_hess", [y, ps, lam_f, lam], [hess.nz[:]], fopts)
        # ---- global sparsity and scatter permutations ----
        k = np.arange(n)
        k_next = (k + 1) % n
        jr, jc = (np.asarray(a, dtype=np.int64) for a in jac_sp.get_triplet())
        col_blk = np.where(jc < nb, 0, 1)  # own block or the next one
        col_off = np.where(jc < nb, jc, jc - nb)  # X_k+1, U_k+1 sit at the block start
        rows = (k[:, None] * ng + jr[None, :]).ravel()
        cols = (np.where(col_blk[None, :] == 0, k[:, None], k_next[:, None]) * nb + col_off).ravel()
        order = np.lexsort((rows, cols))
        jac_global = ca.Sparsity.triplet(n * ng, n * nb, rows[order].tolist(), cols[order].tolist())
        hr, hc = (np.asarray(a, dtype=np.int64) for a in hess_sp.get_triplet())
        h_rows = (k[:, None] * nb + hr[None, :]).ravel()
        h_cols = (k[:, None] * nb + hc[None, :]).ravel()
        h_order = np.lexsort((h_rows, h_cols))
        hess_global = ca.Sparsity.triplet(
            n * nb, n * nb, h_rows[h_order].tolist(), h_cols[h_order].tolist()
        )
        # ---- whole NLP (MX over mapped SX functions) ----
        w = ca.MX.sym("w", self.n_w)
        p = ca.MX.sym("p", n_p * n)
        lf = ca.MX.sym("lam_f")
        lg = ca.MX.sym("lam_g", n * ng)
        W = ca.reshape(w, nb, n)
        P = ca.reshape(p, n_p, n)
        idx_next = [*list(range(1, n)), 0]
        W_next = W[:, idx_next]
        dt_m, G, grad_m, jac_m = stage_d.map(n)(W, W_next[:nx, :], W_next[nx : nx + nu, :], P)
        Q = _dm_from_scipy(self.Q)
        f = ca.sum2(dt_m) + 0.5 * ca.dot(w, ca.mtimes(Q, w))
        gvec = ca.vec(G)
        grad_f = ca.vec(grad_m) + ca.mtimes(Q, w)
        jac_g = ca.MX(jac_global, ca.vec(jac_m)[order.tolist()])
        h_m = stage_h.map(n)(W, P, ca.repmat(lf, 1, n), ca.reshape(lg, ng, n))
        hess_lag = ca.MX(hess_global, ca.vec(h_m)[h_order.tolist()]) + lf * _dm_from_scipy(
            sp.csc_matrix(sp.triu(self.Q))
        )
        funs = {
            "f": ca.Function("nlp_f", [w, p], [f], ["x", "p"], ["f"]),
            "g": ca.Function("nlp_g", [w, p], [gvec], ["x", "p"], ["g"]),
            "grad_f": ca.Function("nlp_grad_f", [w, p], [f, grad_f], ["x", "p"], ["f", "grad_f"]),
            "jac_g": ca.Function("nlp_jac_g", [w, p], [gvec, jac_g], ["x", "p"], ["g", "jac_g"]),
            "hess_lag": ca.Function(
                "nlp_hess_l", [w, p, lf, lg], [hess_lag], ["x", "p", "lam_f", "lam_g"], ["hess"]
            ),
            "_sym": {"x": w, "p": p, "f": f, "g": gvec},
        }
        self._nlp_cache[key] = funs
        return funs

    def flat_parameters(self, params: np.ndarray) -> np.ndarray:
        """(N, n_p) stage parameters as the flat vector the symbolic NLP takes."""
        return np.asarray(params, dtype=float).reshape(self.n_intervals, self.n_p).ravel()

    def wheel_mu(self, params: np.ndarray, n_m: np.ndarray) -> np.ndarray:
        """Fitted friction (N, K, 4) of each wheel with the car at offsets ``n_m``
        (N, K) [m] from the reference line, per interval (what the Kamm rows use)."""
        d, nc = DEGREE, self.friction.n_coeffs
        coeffs = params[:, d + 5 : d + 5 + 4 * nc].reshape(-1, 4, nc)
        if self.friction.kind == "linear":
            basis = np.stack([np.ones_like(n_m), n_m], axis=-1)  # (N, K, 2)
        else:
            centres = params[:, d + 5 + 4 * nc : d + 5 + 5 * nc]
            sigma = params[:, -1]
            basis = np.exp(
                -((n_m[:, :, None] - centres[:, None, :]) ** 2) / (2.0 * sigma[:, None, None] ** 2)
            )
        return np.einsum("kjc,kwc->kjw", basis, coeffs)

    def no_grip(self, params: np.ndarray, n_offsets: int = 41) -> list[str]:
        """Where a wheel has no friction anywhere across the drivable width.

        A wheel whose fitted mu is <= 0 at every offset between the lateral bounds
        can transmit no force there, but its Kamm row asks for at least
        ``KAMM_EPS_N`` of force within mu * F_z: no trajectory satisfies it, so the
        NLP is infeasible (for instance a mu = 0 patch across the whole track).
        Returns one line per such grid point (``s = 120.0 m: wheels rl, rr``); the
        offsets are sampled at ``n_offsets`` points (odd, so that the middle one,
        tested first, is among them).
        """
        params = np.asarray(params, dtype=float)
        n_lo, width = self.n_lo_m, self.n_hi_m - self.n_lo_m
        # screen at the middle offset (one of the samples): only where a wheel has no
        # grip there can it have none across the width (12 ms for all offsets on
        # Berlin, on every replan, against well under 1 ms for one)
        mid = self.wheel_mu(params, (n_lo + 0.5 * width)[:, None])[:, 0, :]  # (N, 4)
        rows = np.flatnonzero((mid <= 0.0).any(axis=1))
        if rows.size == 0:
            return []
        frac = np.linspace(0.0, 1.0, n_offsets)
        n_m = n_lo[rows, None] + frac[None, :] * width[rows, None]
        best = self.wheel_mu(params[rows], n_m).max(axis=1)  # (len(rows), 4)
        return [
            f"s = {k * self.ds_m:.1f} m: wheels "
            + ", ".join(WHEELS[i] for i in np.flatnonzero(row))
            for k, row in zip(rows, best <= 0.0, strict=True)
            if row.any()
        ]

    def stage_values(self, w: np.ndarray, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Interval times dt (N,) [s] and rows g (N, n_g_stage) at a scaled variable
        vector ``w`` (n_w,) with stage parameters ``params`` (N, n_p): the stage
        function mapped over the intervals on two threads and evaluated in place
        (:class:`seqlap.mapped.Mapped`), the same numbers as :meth:`functions` give.
        Measured on Berlin (776 intervals): 9-16 ms, against 18-24 ms for the
        whole-NLP function of :meth:`functions`."""
        if "values" not in self._nlp_cache:
            self._nlp_cache["values"] = Mapped(self.stage, self.n_intervals, threads=2)
        Y = self.blocks(np.asarray(w, dtype=float).ravel())
        Yn = np.roll(Y, -1, axis=0)
        nx, nu = self.nx, self.nu
        dt, g = self._nlp_cache["values"](Y, Yn[:, :nx], Yn[:, nx : nx + nu], params)
        return dt[:, 0], g

    def model_outputs(self, x: np.ndarray, u: np.ndarray, mu: np.ndarray) -> list[np.ndarray]:
        """The vehicle model's ``outputs`` at every interval, mapped and evaluated in
        place like :meth:`stage_values`: physical states x (N, nx), controls u (N, nu)
        and tyre friction mu (N, 4) -> [fx, fy, fz (N, 4) [N], ax, ay (N, 1) [m/s^2],
        gamma_y (N, 1) [N]]."""
        if "outputs" not in self._nlp_cache:
            self._nlp_cache["outputs"] = Mapped(self.model.outputs, self.n_intervals)
        return self._nlp_cache["outputs"](x, u, mu)

    def lap_time(self, w: np.ndarray, params: np.ndarray) -> float:
        """Lap time [s] of a scaled variable vector, without the regularisation."""
        return float(np.sum(self.stage_values(w, params)[0]))

    def violation(self, w: np.ndarray, params: np.ndarray) -> tuple[float, float]:
        """Largest violation of the constraint rows and of the variable bounds."""
        return self.evaluate(w, params)["violation"]

    def interval_violation(self, w: np.ndarray, params: np.ndarray) -> np.ndarray:
        """(N,) largest violation of each interval's rows, in the rows' units, at the
        scaled ``w`` (n_w,) with stage parameters ``params`` (N, n_p)."""
        viol = self.evaluate(w, params)["row_violation"]
        return viol.reshape(self.n_intervals, self.n_g_stage).max(axis=1)


def _dm_from_scipy(a: sp.spmatrix) -> ca.DM:
    """CasADi DM with the sparsity and values of a scipy sparse matrix."""
    a = sp.csc_matrix(a)
    a.sum_duplicates()
    a.sort_indices()
    sparsity = ca.Sparsity(a.shape[0], a.shape[1], a.indptr.tolist(), a.indices.tolist())
    return ca.DM(sparsity, a.data.tolist())


def _friction_expr(layout: FrictionLayout, n: ca.SX, coeffs: ca.SX, centres: ca.SX, sigma: ca.SX):
    """mu per wheel (4,) at lateral offset n [m] from the fit coefficients (4*nc,)."""
    nc = layout.n_coeffs
    if layout.kind == "linear":
        basis = ca.vertcat(1.0, n)
    else:
        basis = ca.exp(-((n - centres) ** 2) / (2.0 * sigma**2))
    return ca.vertcat(*[ca.dot(coeffs[i * nc : (i + 1) * nc], basis) for i in range(4)])


def build_nlp(
    track,
    model: VehicleModel,
    friction_kind: str = "gaussian",
    n_coeffs: int = 11,
    tyre_friction: str = "reference",
) -> CollocationNLP:
    """Transcribe the minimum-lap-time problem on ``track`` with ``model``.

    Args:
        track: a :class:`seqlap.track.Track` (its grid sets N and ds).
        model: a :class:`seqlap.model.VehicleModel`.
        friction_kind: ``gaussian`` or ``linear`` (structure of the friction fit).
        n_coeffs: basis functions per wheel (2 for linear).
        tyre_friction: which mu scales the lateral tyre force (5).  ``reference``
            (the paper): mu along the reference line at s, whatever the car's
            offset n; the per-wheel fit mu_ij(n) limits the Kamm circles only.
            ``wheel``: the per-wheel fit mu_ij(n) at the car's offset, in the tyre
            force and the Kamm circles alike.  With a local spot on the reference
            line (an oil spot) ``reference`` takes the grip away across the whole
            width there, so the car cannot corner around the spot; ``wheel`` lets
            it.  Smooth maps give nearly the same lap either way.

    Raises:
        InputError: too few intervals, or the track too narrow for the car.
    """
    n = int(track.n_points)
    if n < MIN_INTERVALS:
        raise InputError(
            f"ds = {track.ds_m:.3g} m gives only {n} intervals on a {track.length_m:.0f} m lap; "
            f"use a smaller --ds (at least {MIN_INTERVALS} intervals are needed)"
        )
    if tyre_friction not in TYRE_FRICTION:
        raise InputError(
            f"unknown tyre friction {tyre_friction!r}: choose one of {', '.join(TYRE_FRICTION)}"
        )
    if friction_kind not in ("gaussian", "linear"):
        raise InputError(f"unknown friction basis {friction_kind!r}: choose gaussian or linear")
    if friction_kind == "linear":
        n_coeffs = 2
    layout = FrictionLayout(friction_kind, int(n_coeffs))
    veh = model.vehicle
    nx, nu, d = model.nx, model.nu, DEGREE
    tau, C, D, B = legendre_coefficients(d)
    ds = float(track.ds_m)

    n_lo, n_hi = track.lateral_bounds(veh.half_width_m)
    n_scale = max(1.0, float(np.max(np.abs(np.concatenate([n_lo, n_hi])))))
    x_scale = model.x_scale.copy()
    x_scale[0] = n_scale
    u_scale = model.u_scale.copy()

    # ---- stage function ------------------------------------------------------------
    nb = nx + nu + d * nx
    nc = layout.n_coeffs
    n_p = (d + 1) + 4 + 4 * nc + nc + 1
    y = ca.SX.sym("y", nb)
    x_next = ca.SX.sym("x_next", nx)
    u_next = ca.SX.sym("u_next", nu)
    p = ca.SX.sym("p", n_p)
    kappa = p[: d + 1]
    mu_ref = p[d + 1 : d + 5]
    coeffs = p[d + 5 : d + 5 + 4 * nc]
    centres = p[d + 5 + 4 * nc : d + 5 + 5 * nc]
    sigma = p[-1]
    xs = y[:nx]
    us = y[nx : nx + nu]
    xcs = [y[nx + nu + j * nx : nx + nu + (j + 1) * nx] for j in range(d)]
    u_phys = us * u_scale
    pts = [xs, *xcs]  # scaled states at tau_0..tau_d
    coll = []
    dt = 0.0
    x_end = D[0] * xs

    def tyre_mu(x_scaled):
        if tyre_friction == "reference":
            return mu_ref
        return _friction_expr(layout, x_scaled[0] * x_scale[0], coeffs, centres, sigma)

    for j in range(1, d + 1):
        slope = sum(C[r, j] * pts[r] for r in range(d + 1))
        dxds, sf = model.dynamics(pts[j] * x_scale, u_phys, kappa[j], tyre_mu(pts[j]))
        coll.append(slope - ds * dxds / x_scale)
        dt = dt + ds * B[j] * sf
        x_end = x_end + D[j] * pts[j]
    x0_phys = xs * x_scale
    mu_wheel = _friction_expr(layout, x0_phys[0], coeffs, centres, sigma)
    h_path = model.path(x0_phys, u_phys, mu_wheel, tyre_mu(xs))
    _, sf0 = model.dynamics(x0_phys, u_phys, kappa[0], tyre_mu(xs))
    rate_rows, rate_names, rate_lo, rate_hi = [], [], [], []
    for i, name in enumerate(model.controls):
        du = u_next[i] - us[i]
        for bound, label in ((model.rate_upper[i], "max"), (model.rate_lower[i], "min")):
            if np.isfinite(bound):
                rate_rows.append(du - bound / u_scale[i] * sf0 * ds)
                rate_names.append(f"rate_{name}_{label}")
                rate_lo.append(-np.inf if label == "max" else 0.0)
                rate_hi.append(0.0 if label == "max" else np.inf)
    g_stage = ca.vertcat(*coll, x_end - x_next, h_path, *rate_rows)
    stage = ca.Function(
        "stage", [y, x_next, u_next, p], [dt, g_stage], ["y", "x_next", "u_next", "p"], ["dt", "g"]
    )
    row_names = (
        tuple(f"coll{j}_{s}" for j in range(1, d + 1) for s in STATES)
        + tuple(f"cont_{s}" for s in STATES)
        + model.path_rows.names
        + tuple(rate_names)
    )
    lbg_stage = np.concatenate([np.zeros(d * nx + nx), model.path_rows.lower, rate_lo])
    ubg_stage = np.concatenate([np.zeros(d * nx + nx), model.path_rows.upper, rate_hi])

    # ---- bounds -------------------------------------------------------------------
    xl = np.tile(model.x_lower / x_scale, (n, 1))
    xu = np.tile(model.x_upper / x_scale, (n, 1))
    xl[:, 0] = n_lo / n_scale
    xu[:, 0] = n_hi / n_scale
    ul = np.tile(model.u_lower / u_scale, (n, 1))
    uu = np.tile(model.u_upper / u_scale, (n, 1))
    inf = np.full((n, d * nx), np.inf)
    lbw = np.hstack([xl, ul, -inf]).ravel()
    ubw = np.hstack([xu, uu, inf]).ravel()

    # ---- track parameters -----------------------------------------------------------
    s_k = np.asarray(track.s_m, dtype=float)
    s_pts = s_k[:, None] + ds * tau[None, :]
    kappa_pts = np.asarray(track.at(s_pts.ravel()).kappa_radpm).reshape(n, d + 1)
    kappa_pts[:, 0] = track.kappa_radpm
    track_params = np.zeros((n, n_p))
    track_params[:, : d + 1] = kappa_pts
    _check_curvature(track, n_lo, n_hi, kappa_pts)

    return CollocationNLP(
        model=model,
        n_intervals=n,
        ds_m=ds,
        s_m=s_k,
        friction=layout,
        x_scale=x_scale,
        u_scale=u_scale,
        lbw=lbw,
        ubw=ubw,
        lbg=np.tile(lbg_stage, n),
        ubg=np.tile(ubg_stage, n),
        Q=_regularisation_matrix(model, n, u_scale),
        stage=stage,
        track_params=track_params,
        row_names=row_names,
        n_lo_m=n_lo,
        n_hi_m=n_hi,
        tyre_friction=tyre_friction,
    )


def _check_curvature(track, n_lo: np.ndarray, n_hi: np.ndarray, kappa_pts: np.ndarray) -> None:
    """Refuse a grid where 1 - n*kappa <= 0 for an allowed n (curvilinear coordinates break)."""
    worst = np.minimum(1.0 - n_lo[:, None] * kappa_pts, 1.0 - n_hi[:, None] * kappa_pts)
    k = int(np.argmin(np.min(worst, axis=1)))
    if np.min(worst) <= 0.05:
        raise InputError(
            f"{track.source}: the reference line bends too sharply near s = {track.s_m[k]:.1f} m "
            f"(x = {track.x_m[k]:.1f}, y = {track.y_m[k]:.1f}): 1 - n*kappa = {np.min(worst):.3f} "
            "inside the track; smooth the line more (larger smoothing) or use a smaller ds"
        )


def _regularisation_matrix(model: VehicleModel, n: int, u_scale: np.ndarray) -> sp.csc_matrix:
    """Q with 0.5 w'Qw = r_delta |D delta|^2 + r_F |D F*|^2, eq. (23)-(24), for scaled w.

    D is the circulant difference matrix (23).  F* = F_drive + F_brake in units of
    the regularisation's force unit; with torque vectoring the rear drive difference
    is regularised with the same weight so that the split stays smooth.
    """
    veh = model.vehicle
    reg = veh.regularisation
    nx, nu = model.nx, model.nu
    nb = nx + nu + DEGREE * nx
    eye = sp.identity(n, format="csr")
    diff = eye - sp.csr_matrix((np.ones(n), (np.arange(n), (np.arange(n) + 1) % n)), shape=(n, n))
    force_unit = getattr(reg, "force_unit_n", 1.0)
    combos: list[tuple[float, np.ndarray]] = []
    delta_col = np.zeros(nu)
    delta_col[model.controls.index("delta")] = u_scale[model.controls.index("delta")]
    combos.append((reg.r_delta, delta_col))
    f_col = np.zeros(nu)
    f_col[list(model.force_controls)] = u_scale[list(model.force_controls)] / force_unit
    combos.append((reg.r_force, f_col))
    if model.drive_pair:
        tv_col = np.zeros(nu)
        i, j = model.drive_pair
        tv_col[i], tv_col[j] = u_scale[i] / force_unit, -u_scale[j] / force_unit
        combos.append((reg.r_force, tv_col))
    # selection of U_k inside the blocks: column k*nb + nx + i
    rows = np.arange(n)
    Q = sp.csc_matrix((n * nb, n * nb))
    for weight, col in combos:
        if weight == 0.0:
            continue
        nz = np.flatnonzero(col)
        sel = sp.csr_matrix(
            (
                np.tile(col[nz], n),
                (np.repeat(rows, nz.size), (rows[:, None] * nb + nx + nz[None, :]).ravel()),
            ),
            shape=(n, n * nb),
        )
        M = diff @ sel
        Q = Q + 2.0 * weight * (M.T @ M)
    Q = sp.csc_matrix(Q)
    Q.sum_duplicates()
    Q.sort_indices()
    return Q
