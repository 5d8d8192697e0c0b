"""Vehicle models in CasADi: double track (paper Section 4.1) and its variants.

All quantities here are physical (SI); scaling is the transcription's job
(:mod:`seqlap.collocation`).  The independent variable is the arc length s of the
reference line: the models return dx/ds = SF * dx/dt with the time-scaling factor
SF = dt/ds = (1 - n*kappa) / (v*cos(xi + beta)) of eq. (2).

States (all variants): ``n`` [m] lateral offset (positive left), ``xi`` [rad] heading
relative to the reference line, ``v`` [m/s] speed of the centre of gravity, ``beta``
[rad] side-slip angle, ``omega_z`` [rad/s] yaw rate.

Controls by variant (see :data:`MODELS`):

- ``double_track``: ``delta`` [rad], ``f_drive`` [N] >= 0, ``f_brake`` [N] <= 0,
  ``gamma_y`` [N] lateral load transfer, tied to the forces by the equality (8).
- ``double_track_no_transfer``: as above without ``gamma_y`` (Gamma_y = 0).
- ``torque_vectoring``: ``delta``, ``f_drive_rl``, ``f_drive_rr`` (one motor per rear
  wheel, each within half the drive-force and power limits), ``f_brake``, ``gamma_y``.
- ``single_track``: wheels of an axle merged (the double-track equations with zero
  track widths in the kinematics and no lateral load transfer); ``delta``, ``f_drive``,
  ``f_brake``.

Wheels are ordered ``fl, fr, rl, rr`` everywhere.

Friction enters twice, as in the paper: ``mu_ref`` (4,) scales the lateral tyre
force (5) and is the map along the reference line; ``mu_wheel`` (4,) is the
per-wheel fit mu_ij(n) evaluated at the boundary state and limits the Kamm circle
(10).  The Kamm circle is written as sqrt(Fx^2 + Fy^2 + eps^2) <= mu*Fz so that it
stays well defined and differentiable for mu = 0 (a wheel on such a spot can carry
no force: the row is then infeasible, not a division by zero).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from seqlap.errors import InputError
from seqlap.vehicle import Tyre, Vehicle

STATES: tuple[str, ...] = ("n", "xi", "v", "beta", "omega_z")
WHEELS: tuple[str, ...] = ("fl", "fr", "rl", "rr")

MODELS: dict[str, tuple[str, ...]] = {
    "double_track": ("delta", "f_drive", "f_brake", "gamma_y"),
    "double_track_no_transfer": ("delta", "f_drive", "f_brake"),
    "torque_vectoring": ("delta", "f_drive_rl", "f_drive_rr", "f_brake", "gamma_y"),
    "single_track": ("delta", "f_drive", "f_brake"),
}
TYRE_MODELS: tuple[str, ...] = ("extended", "simple")

#: Smoothing of the Kamm circle's norm [N]: sqrt(Fx^2 + Fy^2 + eps^2).
KAMM_EPS_N = 1.0
#: Relaxation of F_drive * F_brake = 0 (12) into an inequality [N^2].
DRIVE_BRAKE_TOL_N2 = 2.0e4
#: Lowest speed the NLP allows [m/s]; keeps SF = dt/ds finite.
V_MIN_MPS = 1.0


@dataclass(frozen=True)
class PathRows:
    """Names and bounds of the path constraints h(x, u, mu) evaluated at s_k.

    Every row is scaled to order one; ``lower <= h <= upper``.
    """

    names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray


@dataclass(frozen=True)
class VehicleModel:
    """A vehicle model ready for transcription.

    Attributes:
        name: variant name (a key of :data:`MODELS`).
        tyres: ``extended`` (with load degression eps) or ``simple``.
        vehicle: the vehicle it was built for.
        controls: control names, in order.
        x_scale, u_scale: (5,) and (nu,) physical magnitude of each state/control;
            the NLP works on x/x_scale and u/u_scale.
        x_lower, x_upper: (5,) physical state bounds (n is bounded per grid point by
            the track, these are its defaults: +-inf).
        u_lower, u_upper: (nu,) physical control bounds.
        dynamics: CasADi Function (x (5), u (nu), kappa, mu_ref (4)) -> (dxds (5), sf).
        path: CasADi Function (x, u, mu_wheel (4), mu_ref (4)) -> h (n_h,), scaled rows.
        path_rows: names and bounds of h.
        outputs: CasADi Function (x, u, mu_ref) -> (fx (4), fy (4), fz (4), ax, ay,
            gamma_y) physical tyre forces [N] and accelerations [m/s^2].
        rate_limits: (nu,) pairs (lower, upper) of du/dt [unit/s]; inf = unlimited.
        force_controls: indices of the controls that add up to F* = F_drive + F_brake
            (for the regularisation (24)).
        drive_pair: indices of the two rear drive forces (torque vectoring), else ().
    """

    name: str
    tyres: str
    vehicle: Vehicle
    controls: tuple[str, ...]
    x_scale: np.ndarray
    u_scale: np.ndarray
    x_lower: np.ndarray
    x_upper: np.ndarray
    u_lower: np.ndarray
    u_upper: np.ndarray
    dynamics: ca.Function
    path: ca.Function
    path_rows: PathRows
    outputs: ca.Function
    rate_lower: np.ndarray
    rate_upper: np.ndarray
    force_controls: tuple[int, ...]
    drive_pair: tuple[int, ...]

    @property
    def nx(self) -> int:
        """Number of states (5)."""
        return len(STATES)

    @property
    def nu(self) -> int:
        """Number of controls."""
        return len(self.controls)


def _lateral_force(tyre: Tyre, mu: ca.SX, fz: ca.SX, alpha: ca.SX) -> ca.SX:
    """Magic-formula lateral force with load degression, eq. (5) [N]."""
    b_alpha = tyre.B * alpha
    shape = ca.sin(tyre.C * ca.atan(b_alpha - tyre.E * (b_alpha - ca.atan(b_alpha))))
    return mu * fz * (1.0 + tyre.eps * fz / tyre.fz0_n) * shape


def build_model(
    vehicle: Vehicle, model: str = "double_track", tyres: str = "extended"
) -> VehicleModel:
    """Build the CasADi functions of one vehicle-model variant.

    Args:
        vehicle: vehicle and tyre parameters.
        model: a key of :data:`MODELS`.
        tyres: ``extended`` (Table A2 with load degression) or ``simple``.

    Raises:
        InputError: unknown model or tyre name, or simple tyres absent from the vehicle.
    """
    if model not in MODELS:
        raise InputError(f"unknown model {model!r}: choose one of {', '.join(MODELS)}")
    if tyres not in TYRE_MODELS:
        raise InputError(f"unknown tyre model {tyres!r}: choose one of {', '.join(TYRE_MODELS)}")
    tyre_f, tyre_r = vehicle.tyres(tyres)
    controls = MODELS[model]
    veh = vehicle
    env = veh.environment
    m, g = veh.mass_kg, env.g_mps2
    lf, lr = veh.lf_m, veh.lr_m
    wheelbase = lf + lr
    single = model == "single_track"
    transfer = "gamma_y" in controls
    tv = model == "torque_vectoring"
    # kinematic track widths: zero for the single-track model (wheels of an axle merged)
    twf = 0.0 if single else veh.track_width_front_m
    twr = 0.0 if single else veh.track_width_rear_m
    tw_mean = 0.5 * (veh.track_width_front_m + veh.track_width_rear_m)
    q_air = 0.5 * env.rho_air_kgpm3 * veh.frontal_area_m2  # [kg/m]

    x = ca.SX.sym("x", len(STATES))
    u = ca.SX.sym("u", len(controls))
    kappa = ca.SX.sym("kappa")
    mu_ref = ca.SX.sym("mu_ref", 4)
    mu_wheel = ca.SX.sym("mu_wheel", 4)
    n, xi, v, beta, omega = (x[i] for i in range(5))
    uc = {name: u[i] for i, name in enumerate(controls)}
    delta = uc["delta"]
    f_brake = uc["f_brake"]
    if tv:
        f_drive_l, f_drive_r = uc["f_drive_rl"], uc["f_drive_rr"]
        f_drive = f_drive_l + f_drive_r
    else:
        f_drive = uc["f_drive"]
        f_drive_l = f_drive_r = 0.5 * f_drive
    gamma_y = uc["gamma_y"] if transfer else 0.0

    # longitudinal tyre forces (4): drive/brake split and rolling resistance
    k_d, k_b = veh.k_drive_front, veh.k_brake_front
    f_roll_f = 0.5 * veh.c_roll * m * g * lr / wheelbase
    f_roll_r = 0.5 * veh.c_roll * m * g * lf / wheelbase
    fx_front = 0.5 * k_d * f_drive + 0.5 * k_b * f_brake - f_roll_f
    fx_fl = fx_fr = fx_front
    fx_rl = (1.0 - k_d) * f_drive_l + 0.5 * (1.0 - k_b) * f_brake - f_roll_r
    fx_rr = (1.0 - k_d) * f_drive_r + 0.5 * (1.0 - k_b) * f_brake - f_roll_r

    # wheel loads (7) with the longitudinal acceleration approximated by (9)
    f_drag = q_air * veh.c_drag * v**2
    m_ax = f_drive + f_brake - f_drag - veh.c_roll * m * g
    dz_long = 0.5 * veh.h_cog_m / wheelbase * m_ax
    fz_f_static = 0.5 * m * g * lr / wheelbase + 0.5 * q_air * veh.c_lift_front * v**2
    fz_r_static = 0.5 * m * g * lf / wheelbase + 0.5 * q_air * veh.c_lift_rear * v**2
    fz_fl = fz_f_static - dz_long - veh.k_roll * gamma_y
    fz_fr = fz_f_static - dz_long + veh.k_roll * gamma_y
    fz_rl = fz_r_static + dz_long - (1.0 - veh.k_roll) * gamma_y
    fz_rr = fz_r_static + dz_long + (1.0 - veh.k_roll) * gamma_y

    # slip angles (6)
    vx, vy = v * ca.cos(beta), v * ca.sin(beta)
    alpha_fl = delta - ca.atan((lf * omega + vy) / (vx - 0.5 * twf * omega))
    alpha_fr = delta - ca.atan((lf * omega + vy) / (vx + 0.5 * twf * omega))
    alpha_rl = ca.atan((lr * omega - vy) / (vx - 0.5 * twr * omega))
    alpha_rr = ca.atan((lr * omega - vy) / (vx + 0.5 * twr * omega))

    # lateral tyre forces (5), scaled by the friction along the reference line
    fy_fl = _lateral_force(tyre_f, mu_ref[0], fz_fl, alpha_fl)
    fy_fr = _lateral_force(tyre_f, mu_ref[1], fz_fr, alpha_fr)
    fy_rl = _lateral_force(tyre_r, mu_ref[2], fz_rl, alpha_rl)
    fy_rr = _lateral_force(tyre_r, mu_ref[3], fz_rr, alpha_rr)

    fx_f, fx_r = fx_fl + fx_fr, fx_rl + fx_rr
    fy_f, fy_r = fy_fl + fy_fr, fy_rl + fy_rr
    cdb, sdb = ca.cos(delta - beta), ca.sin(delta - beta)
    dv_dt = (
        fx_r * ca.cos(beta) + fx_f * cdb + fy_r * ca.sin(beta) - fy_f * sdb
        - f_drag * ca.cos(beta)
    ) / m  # fmt: skip
    dbeta_dt = -omega + (
        -fx_r * ca.sin(beta) + fx_f * sdb + fy_r * ca.cos(beta) + fy_f * cdb
        + f_drag * ca.sin(beta)
    ) / (m * v)  # fmt: skip
    domega_dt = (
        (fx_rr - fx_rl) * 0.5 * twr
        - fy_r * lr
        + ((fx_fr - fx_fl) * ca.cos(delta) + (fy_fl - fy_fr) * ca.sin(delta)) * 0.5 * twf
        + (fy_f * ca.cos(delta) + fx_f * ca.sin(delta)) * lf
    ) / veh.inertia_z_kgm2
    sf = (1.0 - n * kappa) / (v * ca.cos(xi + beta))
    dxds = ca.vertcat(
        sf * v * ca.sin(xi + beta),
        sf * omega - kappa,
        sf * dv_dt,
        sf * dbeta_dt,
        sf * domega_dt,
    )
    dynamics = ca.Function(
        "dynamics", [x, u, kappa, mu_ref], [dxds, sf], ["x", "u", "kappa", "mu_ref"], ["dxds", "sf"]
    )

    # path constraints at the interval boundaries, each scaled to order one
    fz_scale = 0.25 * m * g
    fx = (fx_fl, fx_fr, fx_rl, fx_rr)
    fy = (fy_fl, fy_fr, fy_rl, fy_rr)
    fz = (fz_fl, fz_fr, fz_rl, fz_rr)
    rows: list[ca.SX] = []
    names: list[str] = []
    lower: list[float] = []
    upper: list[float] = []

    def add(name: str, expr: ca.SX, lo: float, hi: float) -> None:
        names.append(name)
        rows.append(expr)
        lower.append(lo)
        upper.append(hi)

    for i, wheel in enumerate(WHEELS):
        force = ca.sqrt(fx[i] ** 2 + fy[i] ** 2 + KAMM_EPS_N**2)
        add(f"kamm_{wheel}", (force - mu_wheel[i] * fz[i]) / fz_scale, -np.inf, 0.0)
    f_dmax, f_bmax, p_max = veh.drive_force_max_n, veh.brake_force_max_n, veh.power_max_w
    if tv:
        add("power_rl", v * f_drive_l / (0.5 * p_max), -np.inf, 1.0)
        add("power_rr", v * f_drive_r / (0.5 * p_max), -np.inf, 1.0)
    else:
        add("power", v * f_drive / p_max, -np.inf, 1.0)
    add(
        "drive_brake",
        f_drive * f_brake / (f_dmax * f_bmax),
        -DRIVE_BRAKE_TOL_N2 / (f_dmax * f_bmax),
        np.inf,
    )
    gamma_scale = _gamma_scale(veh)
    if transfer:
        gamma_expr = veh.h_cog_m / tw_mean * (fy_r + fx_f * ca.sin(delta) + fy_f * ca.cos(delta))
        add("load_transfer", (uc["gamma_y"] - gamma_expr) / gamma_scale, 0.0, 0.0)
    path = ca.Function(
        "path",
        [x, u, mu_wheel, mu_ref],
        [ca.vertcat(*rows)],
        ["x", "u", "mu_wheel", "mu_ref"],
        ["h"],
    )
    path_rows = PathRows(tuple(names), np.array(lower), np.array(upper))

    ax = (fx_r + fx_f * ca.cos(delta) - fy_f * ca.sin(delta) - f_drag) / m
    ay = (fx_f * ca.sin(delta) + fy_r + fy_f * ca.cos(delta)) / m
    gamma_out = gamma_y if transfer else ca.SX(0.0)
    outputs = ca.Function(
        "outputs",
        [x, u, mu_ref],
        [ca.vertcat(*fx), ca.vertcat(*fy), ca.vertcat(*fz), ax, ay, gamma_out],
        ["x", "u", "mu_ref"],
        ["fx", "fy", "fz", "ax", "ay", "gamma_y"],
    )

    # bounds, scales and rate limits per control
    n_max = 1.0  # n is bounded per grid point by the track; its scale is set by the NLP
    x_scale = np.array([n_max, 0.5, veh.v_max_mps, 0.5, 1.0])
    x_lower = np.array([-np.inf, -0.5 * np.pi, V_MIN_MPS, -0.5 * np.pi, -0.5 * np.pi])
    x_upper = np.array([np.inf, 0.5 * np.pi, veh.v_max_mps, 0.5 * np.pi, 0.5 * np.pi])
    spec = {
        # name: (scale, lower, upper, rate lower [1/s], rate upper [1/s])
        "delta": (
            veh.delta_max_rad, -veh.delta_max_rad, veh.delta_max_rad,
            -veh.delta_max_rad / veh.t_delta_s, veh.delta_max_rad / veh.t_delta_s,
        ),
        "f_drive": (f_dmax, 0.0, f_dmax, -np.inf, f_dmax / veh.t_drive_s),
        "f_drive_rl": (0.5 * f_dmax, 0.0, 0.5 * f_dmax, -np.inf, 0.5 * f_dmax / veh.t_drive_s),
        "f_drive_rr": (0.5 * f_dmax, 0.0, 0.5 * f_dmax, -np.inf, 0.5 * f_dmax / veh.t_drive_s),
        "f_brake": (f_bmax, -f_bmax, 0.0, -f_bmax / veh.t_brake_s, np.inf),
        "gamma_y": (gamma_scale, -np.inf, np.inf, -np.inf, np.inf),
    }  # fmt: skip
    cols = np.array([spec[c] for c in controls], dtype=float)
    force_controls = tuple(i for i, c in enumerate(controls) if c.startswith("f_"))
    drive_pair = tuple(i for i, c in enumerate(controls) if c in ("f_drive_rl", "f_drive_rr"))
    return VehicleModel(
        name=model,
        tyres=tyres,
        vehicle=vehicle,
        controls=controls,
        x_scale=x_scale,
        u_scale=cols[:, 0],
        x_lower=x_lower,
        x_upper=x_upper,
        u_lower=cols[:, 1],
        u_upper=cols[:, 2],
        dynamics=dynamics,
        path=path,
        path_rows=path_rows,
        outputs=outputs,
        rate_lower=cols[:, 3],
        rate_upper=cols[:, 4],
        force_controls=force_controls,
        drive_pair=drive_pair,
    )


def _gamma_scale(vehicle: Vehicle) -> float:
    """Order of magnitude of the lateral load transfer Gamma_y [N] (1.5 g cornering)."""
    tw_mean = 0.5 * (vehicle.track_width_front_m + vehicle.track_width_rear_m)
    return 1.5 * vehicle.mass_kg * vehicle.environment.g_mps2 * vehicle.h_cog_m / tw_mean
