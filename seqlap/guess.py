"""Initial guess for the collocation NLP from the track alone.

A quasi-steady speed profile along the reference line: the cornering limit from a
friction circle with downforce, then forward (drive-force and power limited) and
backward (brake limited) passes around the closed lap, each sharing the friction
circle with the lateral acceleration.  States and controls follow from it with the
car on the reference line (n = xi = beta = 0, yaw rate v*kappa, kinematic steering).
"""

from __future__ import annotations

import numpy as np

from seqlap.collocation import CollocationNLP

#: Share of the friction circle the guess assumes usable (the degressive tyre and
#: the load transfer take the rest).
GRIP_USAGE = 0.85
#: Lowest friction coefficient the guess assumes (a mu = 0 spot still gets a speed).
MU_FLOOR = 0.3


def speed_profile(nlp: CollocationNLP, params: np.ndarray) -> np.ndarray:
    """Quasi-steady speed [m/s] at each grid point, shape (N,)."""
    veh = nlp.model.vehicle
    m, g = veh.mass_kg, veh.environment.g_mps2
    q_air = 0.5 * veh.environment.rho_air_kgpm3 * veh.frontal_area_m2
    c_lift = veh.c_lift_front + veh.c_lift_rear
    kappa = np.abs(params[:, 0])
    mu = np.maximum(np.mean(params[:, 4:8], axis=1), MU_FLOOR) * GRIP_USAGE
    v_max = veh.v_max_mps
    denom = m * kappa - mu * q_air * c_lift
    with np.errstate(divide="ignore", invalid="ignore"):
        v_lat = np.where(denom > 0.0, np.sqrt(mu * m * g / np.where(denom > 0, denom, 1.0)), v_max)
    v_lat = np.clip(v_lat, 2.0, v_max)
    n, ds = nlp.n_intervals, nlp.ds_m

    def grip(v: float, k: int) -> float:
        """Longitudinal acceleration left by the friction circle [m/s^2]."""
        a_tot = mu[k] * (g + q_air * c_lift * v * v / m)
        a_lat = v * v * kappa[k]
        return float(np.sqrt(max(a_tot * a_tot - a_lat * a_lat, 0.0)))

    start = int(np.argmin(v_lat))
    v = v_lat.copy()
    for _ in range(2):  # forward passes around the lap, from the slowest corner
        for i in range(n):
            k = (start + i) % n
            k1 = (k + 1) % n
            vk = v[k]
            f_drive = min(veh.drive_force_max_n, veh.power_max_w / max(vk, 1.0))
            a = min(f_drive / m, grip(vk, k)) - q_air * veh.c_drag * vk * vk / m - veh.c_roll * g
            v[k1] = min(v[k1], np.sqrt(max(vk * vk + 2.0 * ds * a, 1.0)))
    for _ in range(2):  # backward passes
        for i in range(n):
            k = (start - i) % n
            k0 = (k - 1) % n
            vk = v[k]
            a = min(veh.brake_force_max_n / m, grip(vk, k)) + q_air * veh.c_drag * vk * vk / m
            v[k0] = min(v[k0], np.sqrt(vk * vk + 2.0 * ds * a))
    return v


def initial_guess(nlp: CollocationNLP, params: np.ndarray) -> np.ndarray:
    """Scaled variable vector (N*n_blk,) of a quasi-steady lap on the reference line.

    Args:
        nlp: the NLP.
        params: (N, n_p) stage parameters (curvature and friction).
    """
    model = nlp.model
    veh = model.vehicle
    m, g = veh.mass_kg, veh.environment.g_mps2
    q_air = 0.5 * veh.environment.rho_air_kgpm3 * veh.frontal_area_m2
    kappa = params[:, 0]
    v = speed_profile(nlp, params)
    v_next = np.roll(v, -1)
    a_x = (v_next**2 - v**2) / (2.0 * nlp.ds_m)
    f_long = m * a_x + q_air * veh.c_drag * v**2 + veh.c_roll * m * g
    f_drive = np.clip(f_long, 0.0, min(veh.drive_force_max_n, 1e12))
    f_drive = np.minimum(f_drive, veh.power_max_w / v)
    f_brake = np.clip(f_long, -veh.brake_force_max_n, 0.0)
    tw_mean = 0.5 * (veh.track_width_front_m + veh.track_width_rear_m)
    gamma = veh.h_cog_m / tw_mean * m * v**2 * kappa
    delta = np.clip(kappa * veh.wheelbase_m, -0.9 * veh.delta_max_rad, 0.9 * veh.delta_max_rad)
    values = {
        "delta": delta,
        "f_drive": f_drive,
        "f_brake": f_brake,
        "f_drive_rl": 0.5 * f_drive,
        "f_drive_rr": 0.5 * f_drive,
        "gamma_y": gamma,
    }
    u = np.column_stack([values[c] for c in model.controls])
    n_mid = np.clip(0.0, nlp.n_lo_m, nlp.n_hi_m)
    x = np.column_stack([n_mid, np.zeros_like(v), v, np.zeros_like(v), v * kappa])
    return np.clip(nlp.pack(x, u), nlp.lbw, nlp.ubw)
