"""Initial guess for the collocation NLP from the track alone.

A quasi-steady speed profile along the reference line: the cornering limit from a
friction circle with downforce, then forward (drive-force and power limited) and
backward (brake limited) passes around the closed lap, each sharing the friction
circle with the lateral acceleration.  States and controls follow from it with the
car on the reference line (n = xi = beta = 0, yaw rate v*kappa, kinematic steering).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from seqlap.collocation import CollocationNLP

#: Share of the friction circle the guess assumes usable (the degressive tyre and
#: the load transfer take the rest).
GRIP_USAGE = 0.85
#: Lowest friction coefficient the guess assumes (a mu = 0 spot still gets a speed).
MU_FLOOR = 0.3


#: Standard deviation [m] of the Gaussian the guess smooths the curvature with (the
#: car follows a spike of the reference line's curvature with n and xi, not exactly).
KAPPA_SMOOTHING_M = 6.0


def _smoothed(values: np.ndarray, sigma: float) -> np.ndarray:
    """Periodic Gaussian smoothing with standard deviation ``sigma`` grid steps."""
    if sigma <= 0.0:
        return values
    half = int(np.ceil(3.0 * sigma))
    offsets = np.arange(-half, half + 1)
    kernel = np.exp(-0.5 * (offsets / sigma) ** 2)
    kernel /= kernel.sum()
    n = values.size
    idx = (np.arange(n)[:, None] + offsets[None, :]) % n
    return values[idx] @ kernel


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


def _steady_state_solver(model):
    """Vectorisable Newton residual of the quasi-steady state on the reference line.

    Unknowns z = (F_long / F_drive_max, beta, delta / delta_max[, gamma_y / scale]);
    parameters q = (v, kappa, dv/ds, domega/ds, mu_ref (4)).  With n = xi = 0 and
    dxi/ds = 0 the yaw rate is omega = kappa*v*cos(beta); the residuals are the
    speed, side-slip and yaw-rate equations against the wanted derivatives along s
    (and the load-transfer equality), so the guess nearly satisfies the dynamics.
    """
    veh = model.vehicle
    transfer = "gamma_y" in model.controls
    nz = 4 if transfer else 3
    z = ca.SX.sym("z", nz)
    q = ca.SX.sym("q", 8)
    v, kappa, dvds, domds, mu_ref = q[0], q[1], q[2], q[3], q[4:8]
    f_long = z[0] * veh.drive_force_max_n
    beta = z[1]
    delta = z[2] * veh.delta_max_rad
    omega = kappa * v * ca.cos(beta)
    x = ca.vertcat(0.0, 0.0, v, beta, omega)
    f_drive = ca.fmax(f_long, 0.0)
    f_brake = ca.fmin(f_long, 0.0)
    i_g = model.controls.index("gamma_y") if transfer else -1
    values = {
        "delta": delta,
        "f_drive": f_drive,
        "f_brake": f_brake,
        "f_drive_rl": 0.5 * f_drive,
        "f_drive_rr": 0.5 * f_drive,
        "gamma_y": z[3] * model.u_scale[i_g] if transfer else 0.0,
    }
    u = ca.vertcat(*[values[c] for c in model.controls])
    dxds, _ = model.dynamics(x, u, kappa, mu_ref)
    res = [
        (dxds[2] - dvds) * 10.0 / veh.v_max_mps * 100.0,
        dxds[3] * 10.0,
        (dxds[4] - domds) * 10.0,
    ]
    if transfer:
        h = model.path(x, u, ca.DM.ones(4), mu_ref)
        res.append(h[model.path_rows.names.index("load_transfer")])
    r = ca.vertcat(*res)
    fun = ca.Function("steady", [z, q], [r, ca.jacobian(r, z), u, omega])
    return fun, nz


def _steady_states(model, v, kappa, dvds, domds, mu_ref):
    """Newton on the quasi-steady residuals at every grid point (vectorised)."""
    veh = model.vehicle
    fun, nz = _steady_state_solver(model)
    n = v.size
    fmap = fun.map(n)
    q = np.vstack([v, kappa, dvds, domds, mu_ref.T])
    z = np.zeros((nz, n))
    z[2] = np.clip(kappa * veh.wheelbase_m / veh.delta_max_rad, -0.9, 0.9)
    step_max = np.array([0.2, 0.05, 0.1, 0.2][:nz])[:, None]
    for _ in range(30):
        r, J, _, _ = fmap(z, q)
        r = np.asarray(r)
        J = np.asarray(J).reshape(nz, n, nz).transpose(1, 0, 2)  # (n, nz, nz)
        try:
            dz = -np.linalg.solve(J + 1e-9 * np.eye(nz), r.T[:, :, None])[:, :, 0].T
        except np.linalg.LinAlgError:
            break
        dz = np.clip(np.nan_to_num(dz), -step_max, step_max)
        z = z + dz
        z[1] = np.clip(z[1], -0.3, 0.3)
        z[2] = np.clip(z[2], -0.95, 0.95)
        if np.max(np.abs(dz)) < 1e-10:
            break
    _, _, u, omega = fmap(z, q)
    return np.asarray(u).T, np.asarray(omega).ravel(), z[1]


#: The guess leaves the reference line where some offset has at least this much more
#: grip (minimum over the wheels of the fitted mu) than the line itself.
AVOID_GAIN = 0.25
#: ... starting and ending this far [m] before and after such a place, blended with a
#: Gaussian of this standard deviation [m].
AVOID_LEAD_M = 25.0
AVOID_BLEND_M = 6.0
#: Offsets tried across the drivable width.
AVOID_CANDIDATES = 41


def lateral_offset(nlp: CollocationNLP, params: np.ndarray) -> np.ndarray:
    """Offset n [m] (N,) of the guess: 0, except around low-friction spots.

    Where an offset across the drivable width gives all four wheels at least
    :data:`AVOID_GAIN` more fitted mu than the reference line, the guess moves to the
    nearest such offset of highest grip, from :data:`AVOID_LEAD_M` before to after
    the place, blended in smoothly; a solver started on an oil spot tends to stay
    on it (a mu = 0 spot makes such a start infeasible).
    """
    n_lo, n_hi = nlp.n_lo_m, nlp.n_hi_m
    frac = np.linspace(0.0, 1.0, AVOID_CANDIDATES)
    cand = n_lo[:, None] + frac[None, :] * (n_hi - n_lo)[:, None]  # (N, K)
    zero = np.clip(0.0, n_lo, n_hi)
    grip = nlp.wheel_mu(params, cand).min(axis=2)  # (N, K)
    grip0 = nlp.wheel_mu(params, zero[:, None]).min(axis=2)[:, 0]
    best = grip.max(axis=1)
    bad = best - grip0 >= AVOID_GAIN
    if not np.any(bad):
        return zero
    # nearest offset whose grip is within the gain of the best, on one side of the
    # line for each stretch of bad grid points (so that the guess does not cross)
    good = grip >= best[:, None] - 0.5 * AVOID_GAIN
    rel = cand - zero[:, None]
    target = zero.copy()
    rows = np.arange(cand.shape[0])
    for run in _runs(bad):
        options = []
        for side in (1.0, -1.0):
            dist = np.where(good[run] & (side * rel[run] >= 0.0), np.abs(rel[run]), np.inf)
            pick = np.argmin(dist, axis=1)
            chosen = dist[np.arange(run.size), pick]
            found = np.isfinite(chosen)
            # fewest points without a good offset on this side, then the shortest moves
            options.append(
                (int(np.sum(~found)), float(np.mean(np.where(found, chosen, 0.0))), pick)
            )
        _, _, pick = min(options, key=lambda o: (o[0], o[1]))
        target[run] = cand[rows[run], pick]
    # hold the target over the spot and the lead-in / lead-out, then blend
    lead = int(np.ceil(AVOID_LEAD_M / nlp.ds_m))
    offset = np.where(bad, target, 0.0)
    held = bad.copy()
    for shift in range(1, lead + 1):
        for sgn in (-1, 1):
            take = np.roll(bad, sgn * shift) & ~held
            offset = np.where(take, np.roll(offset, sgn * shift), offset)
            held |= take
    return np.clip(_smoothed(offset, AVOID_BLEND_M / nlp.ds_m), n_lo, n_hi)


def _runs(mask: np.ndarray) -> list[np.ndarray]:
    """Index arrays of the stretches of True in a periodic mask (N,)."""
    n = mask.size
    if mask.all():
        return [np.arange(n)]
    start = int(np.argmin(mask))  # a False entry: no stretch wraps past it
    order = (start + np.arange(n)) % n
    runs, current = [], []
    for k in order:
        if mask[k]:
            current.append(k)
        elif current:
            runs.append(np.array(current))
            current = []
    if current:
        runs.append(np.array(current))
    return runs


def initial_guess(nlp: CollocationNLP, params: np.ndarray) -> np.ndarray:
    """Scaled variable vector (N*n_blk,) of a quasi-steady lap on the reference line.

    The speed follows :func:`speed_profile`; at every grid point the side slip, the
    steering angle, the longitudinal force (and Gamma_y) solve the speed, side-slip
    and yaw-rate equations of the model for the profile's acceleration and the yaw
    rate of the reference line (Newton, vectorised over the lap).  Forces are then
    clipped to their bounds and the actuator rate limits enforced by forward and
    backward passes, so the guess starts close to feasible.

    Args:
        nlp: the NLP.
        params: (N, n_p) stage parameters (curvature and friction).
    """
    model = nlp.model
    veh = model.vehicle
    ds = nlp.ds_m
    kappa = _smoothed(params[:, 0], KAPPA_SMOOTHING_M / ds)
    mu_ref = params[:, 4:8]
    smooth = params.copy()
    smooth[:, 0] = kappa
    v = speed_profile(nlp, smooth)
    v_next = np.roll(v, -1)
    dvds = (v_next - v) / ds
    omega0 = v * kappa
    domds = (np.roll(omega0, -1) - omega0) / ds
    u, omega, beta = _steady_states(model, v, kappa, dvds, domds, mu_ref)
    u = np.clip(u, model.u_lower, model.u_upper)
    ctrl = {c: i for i, c in enumerate(model.controls)}
    for name in ("f_drive", "f_drive_rl", "f_drive_rr"):
        if name in ctrl:
            share = 1.0 if name == "f_drive" else 0.5
            u[:, ctrl[name]] = np.minimum(u[:, ctrl[name]], share * veh.power_max_w / v)
    # actuator rate limits: |u_k+1 - u_k| within the rate times dt_k, around the lap
    dt = ds / v
    for i in range(model.nu):
        lo, hi = model.rate_lower[i], model.rate_upper[i]
        if not (np.isfinite(lo) or np.isfinite(hi)):
            continue
        col = u[:, i].copy()
        n = col.size
        for _ in range(3):
            for k in range(n):  # forward: limit the rise (and fall) from k to k+1
                k1 = (k + 1) % n
                col[k1] = min(max(col[k1], col[k] + lo * dt[k]), col[k] + hi * dt[k])
            for k in range(n - 1, -1, -1):  # backward: start rising/falling earlier
                k1 = (k + 1) % n
                col[k] = min(max(col[k], col[k1] - hi * dt[k]), col[k1] - lo * dt[k])
        u[:, i] = np.clip(col, model.u_lower[i], model.u_upper[i])
    # around low-grip spots only where the tyre force sees the wheels' grip: with the
    # paper's mu along the reference line a spot on the line takes the grip away across
    # the whole width, and a detour only lengthened the lap (measured on Berlin's oil
    # spot at mu = 0.1: 91.92 s with the detour against 89.09 s without)
    if nlp.tyre_friction == "wheel":
        n_off = lateral_offset(nlp, params)
    else:
        n_off = np.clip(0.0, nlp.n_lo_m, nlp.n_hi_m)
    # heading relative to the line that follows the offset: dn/ds = (1 - n kappa) tan(xi)
    dnds = (np.roll(n_off, -1) - np.roll(n_off, 1)) / (2.0 * ds)
    xi = np.arctan(dnds / np.maximum(1.0 - n_off * kappa, 0.1))
    x = np.column_stack([n_off, xi, v, beta, omega])
    return np.clip(nlp.pack(x, u), nlp.lbw, nlp.ubw)
