"""The solved lap as one immutable object, and an open-loop forward check of it.

:func:`make_solution` turns a scaled primal vector ``w`` of the collocation NLP
(:mod:`seqlap.collocation`) into a :class:`Solution`: states and controls in SI
units, the race line in x/y, time along the lap, tyre forces and the share of each
wheel's Kamm circle in use.  The lap time is the sum of the interval times without
the regularisation (paper Section 5.4); the objective includes it.

:func:`forward_check` goes beyond the paper: it integrates the vehicle model in s
with the optimal piecewise-constant controls from the optimal initial state over the
whole lap (the car driven open loop) and reports how far the integrated lap drifts
from the collocation solution.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np
from scipy.integrate import solve_ivp
from scipy.interpolate import CubicSpline

from seqlap.collocation import DEGREE, CollocationNLP, legendre_coefficients
from seqlap.errors import InputError
from seqlap.model import STATES


@dataclass(frozen=True)
class Solution:
    """A lap of the collocation NLP in physical units (immutable, arrays read-only).

    Arrays are over the N grid points s_k unless stated; controls are per interval
    [s_k, s_k+1] (held constant on it).  Wheels are ordered ``fl, fr, rl, rr``.

    Attributes:
        status: canonical solver status (``optimal``, ``acceptable``, ...).
        solver: solver name (``ipopt``, ``sqp``, ...).
        qp: QP back end of an SQP solver, None for other solvers.
        iterations: solver iterations.
        solve_time_s: wall time of the solve [s].
        build_time_s: wall time of building the solver [s].
        lap_time_s: sum of the interval times, without the regularisation [s].
        objective: NLP objective, lap time plus regularisation [s].
        max_violation: largest violation of the constraint rows and variable bounds
            of the NLP as posed (scaled rows, order one).
        track_name: name of the track.
        track_length_m: lap length of the reference line [m].
        ds_m: interval length [m].
        model: vehicle-model variant (a key of :data:`seqlap.model.MODELS`).
        tyres: tyre model (``extended`` or ``simple``).
        vehicle: vehicle name.
        friction_basis: friction-fit basis of the NLP (``linear`` or ``gaussian``).
        s_m: (N,) arc length of the reference line at the grid points [m].
        dt_s: (N,) time spent on each interval [s].
        t_s: (N,) time at s_k [s], t_s[0] = 0; t_s[-1] + dt_s[-1] = lap_time_s.
        x_m, y_m: (N,) race line: reference point + n * normal_left [m].
        psi_rad: (N,) heading of the car: track heading + xi [rad].
        kappa_line_radpm: (N,) curvature of the race line x/y (periodic cubic spline)
            [rad/m], positive turning left.
        n_m: (N,) lateral offset from the reference line, positive left [m].
        xi_rad: (N,) heading relative to the reference line [rad].
        v_mps: (N,) speed of the centre of gravity [m/s].
        beta_rad: (N,) side-slip angle [rad].
        omega_z_radps: (N,) yaw rate [rad/s].
        controls: control name -> (N,) value on each interval (``delta`` [rad],
            forces [N]).
        ax_mps2, ay_mps2: (N,) longitudinal and lateral acceleration in the car frame
            [m/s^2].
        fx_n, fy_n, fz_n: (N, 4) longitudinal, lateral and vertical tyre forces [N].
        mu_wheel: (N, 4) fitted friction coefficient at each wheel for the offset n_k.
        mu_ref: (N, 4) friction coefficient along the reference line (scales fy).
        kamm_usage: (N, 4) sqrt(fx^2 + fy^2) / (mu_wheel * fz), the share of the Kamm
            circle in use; nan where mu_wheel * fz <= 0.
        gamma_y_n: (N,) lateral load transfer [N] (zeros for models without it).
        w: (n_w,) scaled primal vector of the NLP.
        lam_g: (n_g,) constraint multipliers, or None.
        stats: solver statistics (not JSON-ready in general).
    """

    status: str
    solver: str
    qp: str | None
    iterations: int
    solve_time_s: float
    build_time_s: float
    lap_time_s: float
    objective: float
    max_violation: float
    track_name: str
    track_length_m: float
    ds_m: float
    model: str
    tyres: str
    vehicle: str
    friction_basis: str
    s_m: np.ndarray
    dt_s: np.ndarray
    t_s: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    psi_rad: np.ndarray
    kappa_line_radpm: np.ndarray
    n_m: np.ndarray
    xi_rad: np.ndarray
    v_mps: np.ndarray
    beta_rad: np.ndarray
    omega_z_radps: np.ndarray
    controls: dict[str, np.ndarray]
    ax_mps2: np.ndarray
    ay_mps2: np.ndarray
    fx_n: np.ndarray
    fy_n: np.ndarray
    fz_n: np.ndarray
    mu_wheel: np.ndarray
    mu_ref: np.ndarray
    kamm_usage: np.ndarray
    gamma_y_n: np.ndarray
    w: np.ndarray = field(repr=False)
    lam_g: np.ndarray | None = field(repr=False)
    stats: dict[str, Any] = field(repr=False)

    @property
    def n_intervals(self) -> int:
        """Number N of grid points (= intervals of the closed lap)."""
        return int(self.s_m.size)

    def windows(self, key: str = "window") -> list[dict[str, Any]]:
        """The reports (``s_start_m``, ``length_m``, ...) of the windows a replan
        solved, from ``stats[key]``: ``"window"`` for a windowed replan (none when
        it replanned the full lap instead), ``"window_first"`` for the windows a
        full-lap replan solved first; one report for a single window, one per
        window where changes far apart got a window each."""
        info = self.stats.get(key) or {}
        if not info or "full_lap" in info:
            return []
        return list(info.get("windows", [info]))

    def summary(self) -> dict[str, Any]:
        """Key numbers as a JSON-ready dict (SI units; non-finite numbers become None)."""
        usage = self.kamm_usage[np.isfinite(self.kamm_usage)]
        return {
            "status": self.status,
            "lap_time_s": _json_float(self.lap_time_s),
            "objective": _json_float(self.objective),
            "solver": self.solver,
            "qp": self.qp,
            "iterations": int(self.iterations),
            "solve_time_s": _json_float(self.solve_time_s),
            "build_time_s": _json_float(self.build_time_s),
            "max_violation": _json_float(self.max_violation),
            "track": self.track_name,
            "track_length_m": _json_float(self.track_length_m),
            "n_intervals": self.n_intervals,
            "ds_m": _json_float(self.ds_m),
            "model": self.model,
            "tyres": self.tyres,
            "vehicle": self.vehicle,
            "friction_basis": self.friction_basis,
            "v_min_mps": _json_float(np.min(self.v_mps)),
            "v_max_mps": _json_float(np.max(self.v_mps)),
            "v_mean_mps": _json_float(self.track_length_m / self.lap_time_s),
            "n_min_m": _json_float(np.min(self.n_m)),
            "n_max_m": _json_float(np.max(self.n_m)),
            "ay_max_mps2": _json_float(np.max(np.abs(self.ay_mps2))),
            "kamm_usage_max": _json_float(np.max(usage)) if usage.size else None,
            "fallback_from": self.stats.get("fallback_from"),
            "warm_attempt": self.stats.get("warm_attempt"),
            "reason": self.stats.get("reason"),
        }


def _json_float(value: Any) -> float | None:
    """A float for JSON, None if not finite."""
    x = float(value)
    return x if np.isfinite(x) else None


def _frozen(a: Any) -> np.ndarray:
    """A read-only float copy of ``a``."""
    out = np.array(a, dtype=float)
    out.setflags(write=False)
    return out


def line_curvature(
    x_m: np.ndarray, y_m: np.ndarray, s_m: np.ndarray, period_m: float
) -> np.ndarray:
    """Curvature [rad/m] (N,) of a closed line through the points x_m, y_m (N,).

    A periodic cubic spline through the points, parametrised by ``s_m`` (N,)
    (increasing, any smooth parameter such as the reference arc length) with period
    ``period_m``, is differentiated: kappa = (x'y'' - y'x'') / (x'^2 + y'^2)^1.5.
    Positive when the line turns left.
    """
    s_closed = np.append(s_m, s_m[0] + period_m)
    xy = np.column_stack([np.append(x_m, x_m[0]), np.append(y_m, y_m[0])])
    spline = CubicSpline(s_closed, xy, bc_type="periodic")
    d1 = spline(s_m, 1)
    d2 = spline(s_m, 2)
    cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    return cross / np.hypot(d1[:, 0], d1[:, 1]) ** 3


def _check_inputs(nlp: CollocationNLP, params: np.ndarray, w: np.ndarray, track: Any) -> None:
    """Raise InputError unless params, w and track fit ``nlp``."""
    if params.shape != (nlp.n_intervals, nlp.n_p):
        raise InputError(
            f"params has shape {params.shape}, the NLP needs ({nlp.n_intervals}, {nlp.n_p}): "
            "build them with nlp.parameters(friction_fit)"
        )
    if w.shape != (nlp.n_w,):
        raise InputError(f"w has shape {w.shape}, the NLP has {nlp.n_w} variables")
    if int(track.n_points) != nlp.n_intervals:
        raise InputError(
            f"track {track.name!r} has {track.n_points} grid points, the NLP {nlp.n_intervals}: "
            "pass the track the NLP was built on"
        )


def make_solution(
    nlp: CollocationNLP,
    params: np.ndarray,
    w: np.ndarray,
    *,
    track: Any,
    friction: Any,
    status: str,
    solver: str,
    qp: str | None,
    iterations: int,
    solve_time_s: float,
    build_time_s: float,
    lam_g: np.ndarray | None = None,
    stats: dict[str, Any] | None = None,
    vehicle_name: str | None = None,
) -> Solution:
    """Evaluate a scaled primal vector of ``nlp`` into a :class:`Solution`.

    Args:
        nlp: the collocation NLP that was solved.
        params: (N, n_p) its stage parameters.
        w: (n_w,) scaled primal vector (the solver's result).
        track: the :class:`seqlap.track.Track` the NLP was built on.
        friction: the :class:`seqlap.friction.WheelFriction` behind ``params``.
        status, solver, qp, iterations, solve_time_s, build_time_s: solver outcome.
        lam_g: (n_g,) constraint multipliers, if the solver gives them.
        stats: solver statistics (copied).
        vehicle_name: defaults to the name of the NLP's vehicle.

    Raises:
        InputError: shapes of ``params``, ``w`` or ``track`` do not fit ``nlp``.
    """
    params = np.asarray(params, dtype=float)
    w = np.asarray(w, dtype=float).ravel()
    _check_inputs(nlp, params, w, track)
    model = nlp.model
    at_w = nlp.evaluate(w, params)
    dt, objective, lap_time = at_w["dt"], at_w["f"], at_w["lap_time"]
    max_violation = max(at_w["violation"])

    parts = nlp.unpack(w)
    x, u = parts["x"], parts["u"]
    mu_ref = params[:, DEGREE + 1 : DEGREE + 5]
    mu_wheel = np.asarray(friction.mu(parts["n"]), dtype=float)
    mu_tyre = mu_ref if nlp.tyre_friction == "reference" else mu_wheel
    fx, fy, fz, ax, ay, gamma_y = nlp.model_outputs(x, u, mu_tyre)
    capacity = mu_wheel * fz
    positive = capacity > 0.0
    kamm = np.full_like(capacity, np.nan)
    kamm[positive] = np.hypot(fx, fy)[positive] / capacity[positive]

    n_m = parts["n"]
    x_line = track.x_m + n_m * track.normal_left[:, 0]
    y_line = track.y_m + n_m * track.normal_left[:, 1]
    length = float(track.length_m)
    return Solution(
        status=str(status),
        solver=str(solver),
        qp=None if qp is None else str(qp),
        iterations=int(iterations),
        solve_time_s=float(solve_time_s),
        build_time_s=float(build_time_s),
        lap_time_s=lap_time,
        objective=objective,
        max_violation=float(max_violation),
        track_name=str(track.name),
        track_length_m=length,
        ds_m=float(nlp.ds_m),
        model=model.name,
        tyres=model.tyres,
        vehicle=model.vehicle.name if vehicle_name is None else str(vehicle_name),
        friction_basis=nlp.friction.kind,
        s_m=_frozen(nlp.s_m),
        dt_s=_frozen(dt),
        t_s=_frozen(np.concatenate([[0.0], np.cumsum(dt)[:-1]])),
        x_m=_frozen(x_line),
        y_m=_frozen(y_line),
        psi_rad=_frozen(track.heading_rad + parts["xi"]),
        kappa_line_radpm=_frozen(line_curvature(x_line, y_line, nlp.s_m, length)),
        n_m=_frozen(n_m),
        xi_rad=_frozen(parts["xi"]),
        v_mps=_frozen(parts["v"]),
        beta_rad=_frozen(parts["beta"]),
        omega_z_radps=_frozen(parts["omega_z"]),
        controls={name: _frozen(parts[name]) for name in model.controls},
        ax_mps2=_frozen(ax.ravel()),
        ay_mps2=_frozen(ay.ravel()),
        fx_n=_frozen(fx),
        fy_n=_frozen(fy),
        fz_n=_frozen(fz),
        mu_wheel=_frozen(mu_wheel),
        mu_ref=_frozen(mu_ref),
        kamm_usage=_frozen(kamm),
        gamma_y_n=_frozen(gamma_y.ravel()),
        w=_frozen(w),
        lam_g=None if lam_g is None else _frozen(np.ravel(lam_g)),
        stats=dict(stats or {}),
    )


def forward_check(
    nlp: CollocationNLP,
    params: np.ndarray,
    solution_or_w: Solution | np.ndarray,
    track: Any,
    *,
    method: str = "DOP853",
    rtol: float = 1e-9,
    atol: float = 1e-10,
    restart_every: int | None = None,
) -> dict[str, Any]:
    """Drive the optimal controls open loop and compare with the collocation lap.

    The model's ODE dx/ds (with the time t as a sixth state, dt/ds = SF) is
    integrated with :func:`scipy.integrate.solve_ivp` interval by interval from the
    optimal X_0 over the whole lap, carrying the integrated state across the grid
    points.  On interval k the control is U_k and the tyre friction that of the
    NLP (mu_ref of interval k, or the per-wheel fit of interval k at the integrated
    offset n, see ``tyre_friction`` in :func:`seqlap.collocation.build_nlp`); the
    curvature is the continuous ``track.at(s).kappa_radpm`` (the NLP samples it at
    s_k and the collocation points).  Integrated states are compared
    with the collocation states at s_k and at the collocation points.

    Args:
        nlp: the collocation NLP.
        params: (N, n_p) its stage parameters.
        solution_or_w: a :class:`Solution` or a scaled primal vector (n_w,).
        track: the track the NLP was built on.
        method: ``solve_ivp`` method (``DOP853`` or ``Radau``).
        rtol, atol: ``solve_ivp`` tolerances (atol on SI states and seconds).
        restart_every: None integrates the whole lap from X_0.  A car at the grip
            limit is open-loop unstable (a small yaw error grows until the car
            leaves the track), so a whole-lap drift mostly measures that
            instability; with ``restart_every = m`` the states (not the time) are
            reset to the collocation states every m intervals, and the drift is
            that of m-interval pieces (m = 1: the integration error of each
            interval; the lap time is still the sum of the integrated pieces).

    Returns:
        dict with ``success`` (bool), ``message``, ``lap_time_s`` (integrated,
        nan if the integration stopped early), ``lap_time_collocation_s``,
        ``lap_time_drift_pct`` (100 * (integrated - collocation) / collocation),
        ``max_n_drift_m``, ``max_v_drift_mps``, ``max_t_drift_s`` (largest absolute
        deviation over grid and collocation points), ``max_drift`` (state name ->
        the same for every state), ``closure`` (state name -> integrated end state
        minus X_0), ``s_m`` (N+1,), ``x`` (N+1, 5) integrated states and ``t_s``
        (N+1,) integrated times at s_0 .. s_N (nan after a failure), ``n_fev``,
        ``elapsed_s``, ``method``, ``restart_every``.

    Raises:
        InputError: shapes of ``params``, the primal vector or ``track`` do not fit,
            or ``restart_every`` < 1.
    """
    w = solution_or_w.w if isinstance(solution_or_w, Solution) else solution_or_w
    w = np.asarray(w, dtype=float).ravel()
    params = np.asarray(params, dtype=float)
    _check_inputs(nlp, params, w, track)
    if restart_every is not None and int(restart_every) < 1:
        raise InputError(f"restart_every = {restart_every}: give a number of intervals >= 1")
    every = None if restart_every is None else int(restart_every)
    t_start = time.perf_counter()
    n, nx, ds = nlp.n_intervals, nlp.nx, nlp.ds_m
    parts = nlp.unpack(w)
    u = parts["u"]
    dt = nlp.stage_values(w, params)[0]
    lap_time_coll = float(np.sum(dt))
    t_coll = np.concatenate([[0.0], np.cumsum(dt)])  # (N+1,) at s_0 .. s_N

    xs = ca.SX.sym("x", nx + 1)
    us = ca.SX.sym("u", nlp.nu)
    ks = ca.SX.sym("kappa")
    ps = ca.SX.sym("p", nlp.n_p)  # the interval's stage parameters
    dxds, sf = nlp.model.dynamics(xs[:nx], us, ks, nlp.tyre_mu(ps, xs[0]))
    rhs_fun = ca.Function("forward_rhs", [xs, us, ks, ps], [ca.vertcat(dxds, sf)])

    tau = legendre_coefficients()[0]
    offsets = np.append(tau[1:], 1.0) * ds  # collocation points and the interval end
    # integrated states at s_k + tau_j*ds, j = 0..d, plus the end of the last interval
    z_pts = np.full((n, DEGREE + 1, nx + 1), np.nan)
    z_end = np.full(nx + 1, np.nan)
    z = np.append(parts["x"][0], 0.0)
    n_fev = 0
    success, message = True, "integrated the whole lap"
    for k in range(n):
        s0 = float(nlp.s_m[k])
        u_k, p_k = u[k], params[k]
        if every is not None and k % every == 0:
            z = np.append(parts["x"][k], z[nx])

        def rhs(s: float, zz: np.ndarray, u_k=u_k, p_k=p_k) -> np.ndarray:
            kappa = float(track.at(s).kappa_radpm)
            return np.asarray(rhs_fun(zz, u_k, kappa, p_k)).ravel()

        z_pts[k, 0] = z
        sol = solve_ivp(
            rhs, (s0, s0 + ds), z, method=method, t_eval=s0 + offsets, rtol=rtol, atol=atol
        )
        n_fev += int(sol.nfev)
        if sol.status != 0 or not np.all(np.isfinite(sol.y)):
            success = False
            message = f"integration failed on interval {k} (s = {s0:.1f} m): {sol.message}"
            break
        z_pts[k, 1:] = sol.y[:, :DEGREE].T
        z = sol.y[:, -1]
        if k == n - 1:
            z_end = z

    # collocation states and times at the same points
    x_ref = np.concatenate([parts["x"][:, None, :], parts["xc"]], axis=1)  # (N, d+1, nx)
    drift = np.abs(z_pts[:, :, :nx] - x_ref).reshape(-1, nx)
    max_drift = {name: _json_float(np.nanmax(drift[:, i])) for i, name in enumerate(STATES)}
    x_grid = np.vstack([z_pts[:, 0, :nx], z_end[None, :nx]])
    t_grid = np.append(z_pts[:, 0, nx], z_end[nx])
    lap_time_int = float(z_end[nx])
    closure = z_end[:nx] - parts["x"][0]
    return {
        "success": success,
        "message": message,
        "lap_time_s": lap_time_int,
        "lap_time_collocation_s": lap_time_coll,
        "lap_time_drift_pct": 100.0 * (lap_time_int - lap_time_coll) / lap_time_coll,
        "max_n_drift_m": max_drift["n"],
        "max_v_drift_mps": max_drift["v"],
        "max_t_drift_s": _json_float(np.nanmax(np.abs(t_grid - t_coll))),
        "max_drift": max_drift,
        "closure": {name: float(closure[i]) for i, name in enumerate(STATES)},
        "s_m": np.append(nlp.s_m, nlp.s_m[-1] + ds),
        "x": x_grid,
        "t_s": t_grid,
        "n_fev": n_fev,
        "elapsed_s": time.perf_counter() - t_start,
        "method": method,
        "restart_every": every,
    }
