"""Model equations against hand-computed values (paper eqs. (1)-(14))."""

from __future__ import annotations

import numpy as np
import pytest

from seqlap.errors import InputError
from seqlap.model import MODELS, build_model
from seqlap.vehicle import load_vehicle


@pytest.fixture(scope="module")
def devbot():
    return load_vehicle("devbot")


def _u(model, **values):
    return np.array([values.get(c, 0.0) for c in model.controls])


def test_straight_line_driving(devbot) -> None:
    veh = devbot
    model = build_model(veh, "double_track")
    v, f_drive = 30.0, 2000.0
    x = np.array([0.0, 0.0, v, 0.0, 0.0])
    u = _u(model, f_drive=f_drive)
    _fx, fy, fz, ax, ay, _ = (np.asarray(a).ravel() for a in model.outputs(x, u, np.ones(4)))
    np.testing.assert_allclose(fy, 0.0, atol=1e-9)  # no steering, no slip: no lateral force
    m, g = veh.mass_kg, veh.environment.g_mps2
    q_air = 0.5 * veh.environment.rho_air_kgpm3 * veh.frontal_area_m2
    downforce = q_air * (veh.c_lift_front + veh.c_lift_rear) * v**2
    assert fz.sum() == pytest.approx(m * g + downforce, rel=1e-12)
    drag = q_air * veh.c_drag * v**2
    expected_ax = (f_drive - drag - veh.c_roll * m * g) / m
    assert float(ax[0]) == pytest.approx(expected_ax, rel=1e-12)
    assert float(ay[0]) == pytest.approx(0.0, abs=1e-12)
    dxds, sf = (np.asarray(a).ravel() for a in model.dynamics(x, u, 0.0, np.ones(4)))
    assert float(sf[0]) == pytest.approx(1.0 / v)
    assert dxds[2] == pytest.approx(expected_ax / v, rel=1e-12)  # dv/ds = a_x / v
    np.testing.assert_allclose(dxds[[0, 1, 3, 4]], 0.0, atol=1e-12)


def test_longitudinal_load_transfer_and_curvilinear_terms(devbot) -> None:
    veh = devbot
    model = build_model(veh, "double_track")
    v, f_brake = 20.0, -5000.0
    x = np.array([1.0, 0.1, v, 0.0, 0.0])
    u = _u(model, f_brake=f_brake)
    fz = np.asarray(model.outputs(x, u, np.ones(4))[2]).ravel()
    m, g = veh.mass_kg, veh.environment.g_mps2
    q_air = 0.5 * veh.environment.rho_air_kgpm3 * veh.frontal_area_m2
    m_ax = f_brake - q_air * veh.c_drag * v**2 - veh.c_roll * m * g
    shift = 0.5 * veh.h_cog_m / veh.wheelbase_m * m_ax  # per wheel, eq. (7) with (9)
    fz_front_static = (
        0.5 * m * g * veh.lr_m / veh.wheelbase_m + 0.5 * q_air * veh.c_lift_front * v**2
    )
    assert fz[0] == pytest.approx(fz_front_static - shift)
    kappa = 0.01
    dxds, sf = (np.asarray(a).ravel() for a in model.dynamics(x, u, kappa, np.ones(4)))
    assert float(sf[0]) == pytest.approx((1.0 - 1.0 * kappa) / (v * np.cos(0.1)))  # eq. (2)
    assert dxds[0] == pytest.approx(float(sf[0]) * v * np.sin(0.1))
    assert dxds[1] == pytest.approx(-kappa)  # omega_z = 0


def test_slip_angles_and_magic_formula(devbot) -> None:
    veh = devbot
    model = build_model(veh, "double_track_no_transfer")
    v, delta = 15.0, 0.02
    x = np.array([0.0, 0.0, v, 0.0, 0.0])
    u = _u(model, delta=delta)
    _fx, fy, fz, *_ = (np.asarray(a).ravel() for a in model.outputs(x, u, np.ones(4)))
    # beta = omega = 0: front slip angle = delta, rear = 0
    tyre_f, _ = veh.tyres("extended")
    b = tyre_f.B * delta
    shape = np.sin(tyre_f.C * np.arctan(b - tyre_f.E * (b - np.arctan(b))))
    expected = fz[0] * (1.0 + tyre_f.eps * fz[0] / tyre_f.fz0_n) * shape
    assert fy[0] == pytest.approx(expected, rel=1e-12)
    np.testing.assert_allclose(fy[2:], 0.0, atol=1e-9)
    # friction along the reference line scales the lateral force linearly
    fy_half = np.asarray(model.outputs(x, u, 0.5 * np.ones(4))[1]).ravel()
    np.testing.assert_allclose(fy_half, 0.5 * fy, rtol=1e-12)


def test_kamm_circle_is_finite_at_mu_zero(devbot) -> None:
    model = build_model(devbot, "double_track")
    x = np.array([0.0, 0.0, 20.0, 0.0, 0.0])
    h = np.asarray(model.path(x, _u(model), np.zeros(4), np.zeros(4))).ravel()
    assert np.all(np.isfinite(h))
    kamm = [model.path_rows.names.index(f"kamm_{w}") for w in ("fl", "fr", "rl", "rr")]
    assert np.all(h[kamm] > 0.0)  # rolling resistance needs grip that mu = 0 lacks


def test_variants_and_bad_names(devbot) -> None:
    for name, controls in MODELS.items():
        assert build_model(devbot, name).controls == controls
    with pytest.raises(InputError, match="unknown model"):
        build_model(devbot, "triple_track")
    with pytest.raises(InputError, match="unknown tyre model"):
        build_model(devbot, "double_track", tyres="slick")
