"""Initial guess: on the reference line, except around low-friction spots."""

from __future__ import annotations

import numpy as np

from seqlap.collocation import build_nlp
from seqlap.friction import CirclePatch, FrictionMap
from seqlap.guess import initial_guess, lateral_offset
from seqlap.model import build_model
from seqlap.track import Track
from seqlap.vehicle import load_vehicle


def test_guess_stays_on_the_line_on_uniform_grip() -> None:
    track = Track.example(ds_m=6.0)
    veh = load_vehicle("devbot")
    nlp = build_nlp(track, build_model(veh))
    params = nlp.fit_friction(track, FrictionMap.constant(0.9))[0]
    assert np.allclose(lateral_offset(nlp, params), 0.0)


def test_guess_drives_around_a_spot_on_the_line() -> None:
    track = Track.example(ds_m=3.0)
    veh = load_vehicle("devbot")
    nlp = build_nlp(track, build_model(veh))
    k = track.n_points // 2
    spot = CirclePatch(float(track.x_m[k]), float(track.y_m[k]), 2.5, 0.0)
    params = nlp.fit_friction(track, FrictionMap.constant(1.0).patched((spot,)))[0]
    n = lateral_offset(nlp, params)
    x = track.x_m + n * track.normal_left[:, 0]
    y = track.y_m + n * track.normal_left[:, 1]
    clearance = np.hypot(x - spot.x_m, y - spot.y_m) - spot.radius_m
    assert clearance.min() > 0.0  # the car's centre stays off the spot
    near = np.abs(np.arange(track.n_points) - k) <= 5
    assert np.all(n[near] < 0) or np.all(n[near] > 0)  # one side, no crossing
    far = np.abs(np.arange(track.n_points) - k) > 40  # 120 m away: back on the line
    assert np.allclose(n[far], 0.0, atol=1e-6)
    w = initial_guess(nlp, params)
    assert np.all(np.isfinite(w)) and np.all(w >= nlp.lbw) and np.all(w <= nlp.ubw)
