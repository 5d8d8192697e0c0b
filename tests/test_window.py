"""Windowed replanning: a stretch re-optimised with entry and exit pinned."""

from __future__ import annotations

import dataclasses
import itertools
import re
import time

import numpy as np
import pytest

from seqlap.errors import InputError
from seqlap.friction import CirclePatch, FrictionMap
from seqlap.planner import WINDOW_FIRST_MIN_VIOLATION, Planner
from seqlap.track import Track
from seqlap.window import (
    circular_runs,
    make_window,
    window_around,
    window_intervals,
    windows_around,
)


@pytest.fixture(scope="module")
def planned():
    track = Track.example(ds_m=10.0)
    planner = Planner(track, "devbot", 1.0, solver="ipopt")
    first = planner.solve()
    assert first.status == "optimal"
    k = track.n_points // 3
    patch = [CirclePatch(float(track.x_m[k]), float(track.y_m[k]), 25.0, 0.6)]
    return planner, first, patch, float(track.s_m[k])


def _back_to(planner: Planner, first) -> None:
    """The planner's plan and map as they were after the first solve (mu = 1)."""
    planner.adopt(first)
    planner.friction = FrictionMap.constant(1.0)


def _inside(planner: Planner, info: dict) -> tuple[int, np.ndarray]:
    """First interval (mod N) and (N,) mask of the intervals a window replan's
    ``stats["window"]`` covers."""
    n = planner.nlp.n_intervals
    k0 = round(info["s_start_m"] / planner.nlp.ds_m) % n
    return k0, (np.arange(n) - k0) % n < info["m"]


def _lead(planner: Planner, plan, info: dict, s_patch: float) -> float:
    """The lead [m] of the automatic window ``info`` before the 25 m patch at
    ``s_patch``: 150 m, or more where that entry fell in one of ``plan``'s braking
    zones; then the window starts SLACK_MARGIN_M before an interval where the plan
    does not brake (:func:`seqlap.window.window_around`)."""
    from seqlap.window import SLACK_AX_MPS2, SLACK_MARGIN_M

    ds, n = planner.nlp.ds_m, planner.nlp.n_intervals
    lead = (s_patch - info["s_start_m"]) % planner.track.length_m
    assert lead > 150.0
    if lead >= 150.0 + 2 * 25.0 + ds:
        k_default = round((s_patch - 25.0 - 150.0) / ds) % n
        k_room = round((info["s_start_m"] + SLACK_MARGIN_M) / ds) % n
        assert plan.ax_mps2[k_default] < -SLACK_AX_MPS2  # the default entry braked
        assert plan.ax_mps2[k_room] >= -SLACK_AX_MPS2
    return lead


def test_window_replan_is_feasible_and_only_changes_the_window(planned) -> None:
    planner, first, patch, s_patch = planned
    _back_to(planner, first)
    win = planner.replan(patch, window=(s_patch - 150.0, 350.0))
    assert win.status == "optimal"
    assert win.max_violation <= 1e-6  # rows and bounds of the whole lap
    info = win.stats["window"]
    _, inside = _inside(planner, info)
    assert np.allclose(win.n_m[~inside], first.n_m[~inside], atol=1e-9)
    assert np.max(np.abs(win.n_m[inside] - first.n_m[inside])) > 1e-3  # it did replan
    # a full replan can do at least as well (the window is one of its candidates)
    _back_to(planner, first)
    full = planner.replan(patch)
    assert full.status == "optimal"
    assert full.lap_time_s <= win.lap_time_s + 1e-6
    assert win.lap_time_s > first.lap_time_s  # less grip costs time


def test_a_window_across_the_start_line_wraps_around_the_lap(planned) -> None:
    # a wet patch just after the start line, the window from 150 m before the line
    planner, first, _, _ = planned
    track = planner.track
    k = int(np.searchsorted(track.s_m, 40.0))
    patch = [CirclePatch(float(track.x_m[k]), float(track.y_m[k]), 25.0, 0.6)]
    _back_to(planner, first)
    win = planner.replan(patch, window=(track.length_m - 150.0, 350.0))
    assert win.status == "optimal" and win.max_violation <= 1e-6
    n = planner.nlp.n_intervals
    k0, inside = _inside(planner, win.stats["window"])
    assert k0 > n // 2  # it starts before the line and ends after it
    assert inside[0] and inside[-1] and not inside[n // 2]
    assert np.allclose(win.n_m[~inside], first.n_m[~inside], atol=1e-9)
    assert np.max(np.abs(win.n_m[inside] - first.n_m[inside])) > 1e-3
    assert win.lap_time_s > first.lap_time_s


def test_an_update_beyond_the_window_is_refused_not_stitched(planned) -> None:
    planner, first, patch, s_patch = planned
    _back_to(planner, first)
    # the same patch, but a window that ends 100 m before it: the kept plan there
    # would ask the wet patch for dry grip
    win = planner.replan(patch, window=(s_patch - 450.0, 300.0))
    assert win.status == "infeasible"
    assert win.iterations == 0
    assert "outside the window" in win.stats["reason"]
    assert "widen the window" in win.stats["reason"]
    assert planner.last is first  # not a plan to warm-start from
    # the reason names where: one stretch, around the patch
    stretches = re.findall(r"s = ([0-9.]+)-([0-9.]+) m", win.stats["reason"])
    assert len(stretches) == 1
    lo, hi = (float(v) for v in stretches[0])
    assert lo <= s_patch <= hi
    assert hi - lo < 100.0
    # a global scaling changes friction everywhere: refused for any window
    planner.friction = FrictionMap.constant(1.0)
    assert planner.replan(0.7, window=(s_patch - 150.0, 350.0)).status == "infeasible"
    # a plan of the planner's own (its friction known): the same refusal, from the
    # intervals whose friction changed
    planner.friction = FrictionMap.constant(1.0)
    inside = planner.replan(patch, window=(s_patch - 150.0, 350.0))
    assert inside.status == "optimal" and planner.last is inside
    again = planner.replan(0.7, window=(s_patch - 150.0, 350.0))
    assert again.status == "infeasible" and "outside the window" in again.stats["reason"]


def test_a_window_whose_pinned_exit_cannot_be_reached_is_infeasible(planned) -> None:
    ipopt, first, _, _ = planned
    sqp = Planner(ipopt.track, "devbot", 1.0, fallback=False)
    # a wet patch where the plan accelerates hardest, the window ending 30 m after
    # it: with less traction the car cannot reach the plan's exit speed there
    k = int(np.argmax(first.ax_mps2))
    patch = [CirclePatch(float(first.x_m[k]), float(first.y_m[k]), 15.0, 0.3)]
    window = (float(ipopt.track.s_m[k]) - 150.0, 195.0)
    statuses, solutions = {}, {}
    for planner in (sqp, ipopt):
        _back_to(planner, first)
        sol = planner.replan(patch, window=window)
        statuses[planner.solver_name] = sol.status
        solutions[planner.solver_name] = sol
        assert sol.max_violation > 1e-2
        assert planner.last is first
    # the SQP says so (by the stall rule: with rows left elastic the violation fell
    # by less than 10 % in 15 iterations), at the first such crawl: a warm solve ends
    # there below the l1 cap too (22 iterations, 0.65 s, measured; 38 when the
    # weights first had to climb to the cap) ...
    assert statuses == {"sqp": "infeasible", "ipopt": "infeasible"}
    warm = solutions["sqp"].stats["warm_attempt"]
    assert warm["status"] == "infeasible" and warm["iterations"] < 30
    # ... and, as its line slides at that point (0.28 rad, the plan's 0.10 rad,
    # measured), again from the guess inside the window (a cold solve, which counts
    # a crawl at the l1 cap only: 43 iterations, measured), both counted: the rule
    # cannot tell this exit out of reach from a start that led astray
    assert "slides" in warm["reason"]
    assert solutions["sqp"].solve_time_s > warm["solve_time_s"]
    assert "warm_attempt" not in solutions["ipopt"].stats  # IPOPT's window: once


def test_an_automatic_window_covers_the_change_with_lead_and_tail() -> None:
    changed = np.zeros(100, dtype=bool)
    assert window_around(changed, 10.0) is None  # nothing changed
    changed[40:43] = True  # s = 400-430 m
    assert window_around(changed, 10.0, lead_m=150.0, tail_m=300.0, min_length_m=0.0) == (
        250.0,
        480.0,
    )
    assert window_around(changed, 10.0, min_length_m=500.0)[1] == 500.0
    # two changes: one window over both, the shorter way round (across the start)
    changed[:] = False
    changed[[2, 97]] = True
    start, length = window_around(changed, 10.0, lead_m=50.0, tail_m=50.0, min_length_m=0.0)
    assert (start, length) == (920.0, 160.0)  # from s = 970 - 50 over 970..1030 + 50
    # too much of the lap: None (the planner replans the full lap)
    changed[[2, 50]] = True
    assert window_around(changed, 10.0, max_share=0.5) is None


def test_an_automatic_window_reaches_to_where_the_plan_has_slack() -> None:
    """An entry without slack (in a braking zone) or a tail without it (on full
    throttle below the top speed throughout) moves to SLACK_MARGIN_M beyond the
    nearest interval that has it."""
    from seqlap.window import SLACK_MARGIN_M, plan_slack

    n, ds = 1000, 1.0
    changed = np.zeros(n, dtype=bool)
    changed[100:103] = True
    base = window_around(changed, ds)
    assert base == (-50.0, 500.0)  # intervals 950 .. 449 (across the start line)
    everywhere = np.ones(n, dtype=bool)
    assert window_around(changed, ds, entry_slack=everywhere, exit_slack=everywhere) == base
    nowhere = np.zeros(n, dtype=bool)  # no slack on the lap: nothing to reach for
    assert window_around(changed, ds, entry_slack=nowhere, exit_slack=nowhere) == base
    entry = nowhere.copy()
    entry[900] = True  # 50 intervals before the window's first
    exit_ = nowhere.copy()
    exit_[600] = True  # 151 after its last
    start, length = window_around(changed, ds, max_share=0.9, entry_slack=entry, exit_slack=exit_)
    assert start == -50.0 - 50 - SLACK_MARGIN_M  # from 30 m before interval 900
    assert start + length == 600 + 1 + SLACK_MARGIN_M  # to 30 m after interval 600
    # reaching for it would cover too much of the lap: the full lap
    assert window_around(changed, ds, max_share=0.7, exit_slack=exit_) is not None  # 681 m
    assert window_around(changed, ds, max_share=0.6, exit_slack=exit_) is None
    # slack at the entry or inside the tail: as without
    exit_[600] = False
    entry[950] = exit_[300] = True
    assert window_around(changed, ds, entry_slack=entry, exit_slack=exit_) == base
    # the masks from a plan: braking, or held at the top speed, is slack at an exit
    slack = plan_slack(np.array([-2.0, 0.0, 1.0, 1.0]), np.array([30.0, 30.0, 30.0, 69.8]), 70.0)
    assert slack["entry_slack"].tolist() == [False, True, True, True]
    assert slack["exit_slack"].tolist() == [True, False, False, True]


def test_changes_far_apart_get_a_window_each() -> None:
    changed = np.zeros(200, dtype=bool)  # a lap of 2000 m
    assert windows_around(changed, 10.0) is None
    changed[[40, 41, 150]] = True  # s = 400-420 m and 1500 m
    # each its own window_around: 150 m before it, 500 m long
    assert windows_around(changed, 10.0) == [(250.0, 500.0), (1350.0, 500.0)]
    # together more than total_share of the lap, or one longer than max_share:
    # the full lap
    assert windows_around(changed, 10.0, total_share=0.45) is None
    assert windows_around(changed, 10.0, max_share=0.2) is None
    # windows that would share an interval are one, over both changes
    changed[150] = False
    changed[70] = True
    assert windows_around(changed, 10.0) == [window_around(changed, 10.0)] == [(250.0, 760.0)]
    # a change through the start line is one group, its window starts before it
    changed[:] = False
    changed[[0, 1, 199]] = True
    ((start, length),) = windows_around(changed, 10.0)
    assert (start % 2000.0, length) == (1840.0, 500.0)


def test_replan_with_an_automatic_window(planned) -> None:
    planner, first, patch, s_patch = planned
    _back_to(planner, first)
    # an adopted plan's friction is not known: the full lap
    adopted = planner.replan(patch, window="auto")
    assert adopted.stats["window"]["full_lap"] == "the plan's friction is not known (adopted)"
    # the planner's own plan (mu = 1): a window around the patch
    _back_to(planner, first)
    assert planner.replan(None).status == "optimal"
    sol = planner.replan(patch, window="auto")
    assert sol.status == "optimal" and sol.max_violation <= 1e-6
    info = sol.stats["window"]
    assert info["auto"] and "full_lap" not in info
    assert sol.windows() == [info]
    # the window holds the patch, 150 m of lead before it and at least 300 m after it
    lead = _lead(planner, first, info, s_patch)
    assert info["m"] * planner.nlp.ds_m - lead >= 300.0
    # the same lap as a window placed by hand there
    _back_to(planner, first)
    by_hand = planner.replan(patch, window=(info["s_start_m"], info["length_m"]))
    assert by_hand.lap_time_s == pytest.approx(sol.lap_time_s, abs=1e-6)
    # a change all over the lap: the full lap, and the solution says so
    full = planner.replan(0.9, window="auto")
    assert full.status == "optimal"
    assert full.stats["window"] == {"auto": True, "full_lap": "the changes span too much"}
    assert full.windows() == []
    with pytest.raises(InputError, match="auto"):
        planner.replan(patch, window="everywhere")


def test_an_automatic_window_that_fails_is_followed_by_the_full_lap(planned, monkeypatch) -> None:
    ipopt, first, _, _ = planned
    sqp = Planner(ipopt.track, "devbot", 1.0, fallback=False)
    # the window of the pinned-exit test above, as if the planner had placed it
    k = int(np.argmax(first.ax_mps2))
    patch = [CirclePatch(float(first.x_m[k]), float(first.y_m[k]), 15.0, 0.3)]
    window = (float(ipopt.track.s_m[k]) - 150.0, 195.0)
    monkeypatch.setattr("seqlap.window.window_around", lambda *a, **k: window)
    _back_to(sqp, first)
    assert sqp.replan(None).status == "optimal"  # a plan of its own (friction known)
    sol = sqp.replan(patch, window="auto")
    assert sol.status == "optimal" and sol.max_violation <= 1e-6
    info = sol.stats["window"]
    assert info["full_lap"] == "the window ended infeasible"
    assert info["attempt"]["status"] == "infeasible"
    assert sol.solve_time_s > info["attempt"]["solve_time_s"] > 0.0
    assert sqp.last is sol


def test_a_full_lap_replan_solves_the_window_around_a_local_change_first(
    planned, monkeypatch
) -> None:
    ipopt, first, patch, s_patch = planned
    track = ipopt.track
    staged = Planner(track, "devbot", 1.0)
    own = staged.solve()
    direct = Planner(track, "devbot", 1.0, window_first=False)
    direct.adopt(own)
    assert direct.replan(None).status == "optimal"  # the friction known (no change)
    at_once = direct.replan(patch)
    sol = staged.replan(patch)
    assert "window_first" not in at_once.stats
    info = sol.stats["window_first"]
    assert info["status"] == "optimal" and info["iterations"] > 0
    # the automatic window around the patch (150 m of lead before it)
    _lead(staged, own, info, s_patch)
    # then the full lap: optimal on the whole lap, the same lap as at once
    assert sol.status == "optimal" and sol.max_violation <= 1e-6
    assert sol.lap_time_s == pytest.approx(at_once.lap_time_s, abs=1e-3)
    assert sol.solve_time_s > info["solve_time_s"] > 0.0
    assert staged.last is sol
    # where the plan nearly meets the new rows, the full lap at once: the rule's
    # violation is the lap's (0 at the plan for its own map, beyond the threshold
    # after the patch)
    nlp = staged.nlp
    viol = nlp.interval_violation(sol.w, staged._params)
    assert viol.shape == (nlp.n_intervals,) and viol.max() <= 1e-6
    patched = nlp.fit_friction(track, staged.friction.patched(tuple(patch)), staged.basis)
    assert nlp.interval_violation(first.w, patched[0]).max() > WINDOW_FIRST_MIN_VIOLATION
    below = np.full(nlp.n_intervals, WINDOW_FIRST_MIN_VIOLATION)
    monkeypatch.setattr(nlp, "interval_violation", lambda w, p: below)
    nearly = staged.replan([CirclePatch(patch[0].x_m, patch[0].y_m, 25.0, 0.5)])
    assert nearly.status == "optimal" and "window_first" not in nearly.stats
    monkeypatch.undo()
    # an adopted plan's friction is not known: the full lap at once
    _back_to(staged, first)
    adopted = staged.replan(patch)
    assert adopted.status == "optimal" and "window_first" not in adopted.stats
    # IPOPT's plan, its friction known after a replan of no change (no SQP step):
    # its multipliers are still IPOPT's, the full lap at once too
    _back_to(staged, first)
    assert staged.replan(None).iterations == 0
    via_ipopt = staged.replan(patch)
    assert via_ipopt.status == "optimal" and "window_first" not in via_ipopt.stats
    # after a full-lap SQP step the multipliers are the SQP's: a window first again
    again = staged.replan([CirclePatch(patch[0].x_m, patch[0].y_m, 25.0, 0.45)])
    assert again.status == "optimal" and again.stats["window_first"]["status"] == "optimal"


def test_a_full_lap_replan_solves_a_window_around_each_of_two_changes_first(
    planned, monkeypatch
) -> None:
    """Two patches far apart: a window around each (the second from the lap with
    the first stitched in), then the full lap, to the same lap as at once."""
    import seqlap.window

    ipopt, _, _, _ = planned
    track = ipopt.track
    n = track.n_points
    patch = [
        CirclePatch(float(track.x_m[k]), float(track.y_m[k]), 25.0, 0.6)
        for k in (n // 3, n // 3 + n // 2)
    ]
    # windows short enough for two on the example's 1300 m lap (no slack rule)
    short = windows_around
    monkeypatch.setattr(
        seqlap.window,
        "windows_around",
        lambda changed, ds_m, **_: short(changed, ds_m, lead_m=100.0, tail_m=150.0,
                                         min_length_m=250.0),
    )  # fmt: skip
    staged = Planner(track, "devbot", 1.0)
    own = staged.solve()
    direct = Planner(track, "devbot", 1.0, window_first=False)
    direct.adopt(own, friction=1.0)
    at_once = direct.replan(patch)
    sol = staged.replan(patch)
    info = sol.stats["window_first"]
    first, second = info["windows"]
    assert sol.windows("window_first") == [first, second] and sol.windows() == []
    assert at_once.windows("window_first") == []
    assert [first["status"], second["status"], info["status"]] == ["optimal"] * 3
    assert first["s_start_m"] < second["s_start_m"]
    assert info["iterations"] == first["iterations"] + second["iterations"] > 0
    assert (
        sol.solve_time_s
        > info["solve_time_s"]
        == pytest.approx(first["solve_time_s"] + second["solve_time_s"])
    )
    assert sol.status == at_once.status == "optimal" and sol.max_violation <= 1e-6
    assert sol.lap_time_s == pytest.approx(at_once.lap_time_s, abs=1e-3)
    # the automatic windows: the same two, the lap stitched from them (the plan's
    # outside both), their iterations summed
    staged.adopt(own, friction=1.0)
    auto = staged.replan(patch, window="auto")
    windows = auto.stats["window"]["windows"]
    assert auto.windows() == windows and len(windows) == 2
    assert auto.stats["window"]["auto"] is True and "full_lap" not in auto.stats["window"]
    assert [w["s_start_m"] for w in windows] == [first["s_start_m"], second["s_start_m"]]
    assert auto.status == "optimal" and auto.max_violation <= 1e-6
    assert auto.iterations == sum(w["iterations"] for w in windows)
    inside = np.zeros(staged.nlp.n_intervals, dtype=bool)
    for w in windows:  # with the exit block, pinned to the plan
        inside |= window_intervals((w["s_start_m"], w["length_m"]), staged.nlp.ds_m, inside.size)
    blocks_auto, blocks_own = staged.nlp.blocks(auto.w), staged.nlp.blocks(own.w)
    assert np.array_equal(blocks_auto[~inside], blocks_own[~inside])
    assert not np.allclose(blocks_auto[inside], blocks_own[inside])
    # a window slower than the full lap: its ends are pinned to the plan
    assert auto.lap_time_s >= sol.lap_time_s - 1e-6
    assert staged.last is auto


def test_a_change_the_plan_still_meets_gets_no_window_first(planned, monkeypatch) -> None:
    """A patch of mu 0.995 (the plan breaks its rows by only 4e-3, under
    WINDOW_FIRST_MIN_VIOLATION) far from one of mu 0.6: only the latter gets a
    window first, and the former takes no share of the lap (with both, the
    windows would not fit it)."""
    import seqlap.window

    ipopt, _, _, _ = planned
    track = ipopt.track
    n = track.n_points
    k_wet, k_damp = n // 3, n // 3 + n // 2
    patch = [
        CirclePatch(float(track.x_m[k_wet]), float(track.y_m[k_wet]), 25.0, 0.6),
        CirclePatch(float(track.x_m[k_damp]), float(track.y_m[k_damp]), 25.0, 0.995),
    ]
    short = windows_around
    monkeypatch.setattr(
        seqlap.window,
        "windows_around",
        lambda changed, ds_m, **_: short(changed, ds_m, lead_m=100.0, tail_m=150.0,
                                         min_length_m=250.0, total_share=0.3),
    )  # fmt: skip
    staged = Planner(track, "devbot", 1.0)
    own = staged.solve()
    params = staged._fit(staged.friction.patched(tuple(patch)))[0]
    changed = seqlap.window.changed_intervals(params, staged._last_params)
    assert windows_around(changed, staged.nlp.ds_m, lead_m=100.0, tail_m=150.0,
                          min_length_m=250.0, total_share=0.3) is None  # fmt: skip
    (span,) = staged._window_first_spans(params)
    sol = staged.replan(patch)
    info = sol.stats["window_first"]
    assert "windows" not in info and info["s_start_m"] == span[0]
    assert (k_wet * staged.nlp.ds_m - span[0]) % track.length_m < span[1]  # it holds the wet one
    assert info["status"] == "optimal" and sol.status == "optimal"
    assert own.lap_time_s < sol.lap_time_s
    viol = staged.nlp.interval_violation(own.w, params)
    assert 0.0 < viol[k_damp] < WINDOW_FIRST_MIN_VIOLATION < viol[k_wet]


def test_the_window_first_and_the_full_lap_share_a_deadline(planned) -> None:
    ipopt, _, patch, _ = planned
    plan = Planner(ipopt.track, "devbot", 1.0).solve()
    sqp = Planner(ipopt.track, "devbot", 1.0, solver_options={"max_time_s": 1e-9}, fallback=False)
    sqp.adopt(plan)
    own = sqp.replan(None)  # optimal at its start: the deadline is checked before a QP
    assert own.status == "optimal" and own.iterations == 0
    sol = sqp.replan(patch)
    info = sol.stats["window_first"]
    assert info["status"] == "max_iterations" and info["iterations"] == 0
    # the full lap got what the window left of the deadline: nothing
    assert sol.status == "max_iterations" and sol.iterations == 0
    assert sqp.last is own  # a replan cut short does not become the plan


def test_total_time_counts_the_finished_solution(planned, monkeypatch) -> None:
    """``total_time_s`` runs to the returned Solution, including its evaluation of
    the lap (made slow here), for a full-lap and a windowed replan."""
    import seqlap.planner as planner_module

    planner, first, patch, s_patch = planned
    made = planner_module.make_solution

    def slow(*args, **kwargs):
        time.sleep(1.0)
        return made(*args, **kwargs)

    monkeypatch.setattr(planner_module, "make_solution", slow)
    for window in (None, (s_patch - 150.0, 350.0)):
        _back_to(planner, first)
        t0 = time.perf_counter()
        sol = planner.replan(patch, window=window)
        waited = time.perf_counter() - t0
        assert sol.status == "optimal"
        # only the return is left uncounted (without the fix the second is missing)
        assert waited - 0.5 < sol.stats["total_time_s"] <= waited


def test_violated_stretches_are_runs_on_a_closed_lap() -> None:
    assert circular_runs(np.array([0, 1, 5, 6, 9]), 10) == [(9, 1), (5, 6)]
    assert circular_runs(np.array([3]), 10) == [(3, 3)]
    assert circular_runs(np.arange(10), 10) == [(0, 9)]


def test_window_needs_a_plan_and_a_sane_length(planned) -> None:
    planner, *_ = planned
    with pytest.raises(InputError, match="whole"):
        make_window(planner.nlp, 0.0, 1e5)
    with pytest.raises(InputError, match="longer"):
        make_window(planner.nlp, 0.0, 5.0)
    fresh = Planner(Track.example(ds_m=10.0), "devbot", 1.0, solver="ipopt")
    with pytest.raises(InputError, match="solve"):
        fresh.replan(1.0, window=(0.0, 300.0))


def test_adopt_takes_a_matching_plan_only(planned) -> None:
    _, first, _, _ = planned
    other = Planner(Track.example(ds_m=10.0), "devbot", 1.0, solver="ipopt")
    other.adopt(first)
    assert other.last is first
    coarse = Planner(Track.example(ds_m=20.0), "devbot", 1.0, solver="ipopt")
    with pytest.raises(InputError, match="does not fit"):
        coarse.adopt(first)
    with pytest.raises(InputError, match="Solution"):
        coarse.adopt("plan")  # type: ignore[arg-type]


def test_adopt_with_the_plans_friction_keeps_windows_working(planned) -> None:
    ipopt, _, patch, _ = planned
    # a cold check solved by a second planner on the current map (the patch), taken
    # by the planner that replans: with its map the plan counts as the planner's own
    patched = FrictionMap.constant(1.0).patched(tuple(patch))
    check = Planner(ipopt.track, "devbot", patched).solve()
    assert check.status == "optimal"
    sqp = Planner(ipopt.track, "devbot", 1.0)
    with pytest.raises(InputError, match=r"violates that map's rows by .* at s = "):
        sqp.adopt(check, friction=1.0)  # not the map it was solved on
    assert sqp.last is None and sqp.friction.constant_mu == 1.0  # refused: unchanged
    sqp.adopt(check, friction=patched)
    assert sqp.last is check and sqp.friction is patched
    # nothing changed since: a window has nothing to do ...
    same = sqp.replan(None, window="auto")
    assert same.stats["window"]["full_lap"] == "no friction changed"
    assert same.status == "optimal" and same.iterations == 0
    # ... and a new patch gets its window, where a plan adopted without its map
    # takes the full lap
    k = ipopt.track.n_points // 2 + 20
    wet = [CirclePatch(float(ipopt.track.x_m[k]), float(ipopt.track.y_m[k]), 20.0, 0.7)]
    sqp.adopt(check, friction=patched)
    windowed = sqp.replan(wet, window="auto")
    assert windowed.status == "optimal" and "length_m" in windowed.stats["window"]
    sqp.adopt(check)
    unknown = sqp.replan(wet, window="auto")
    assert unknown.stats["window"]["full_lap"] == "the plan's friction is not known (adopted)"


def test_a_planner_needs_a_track_or_its_path() -> None:
    with pytest.raises(InputError, match=r"Track\.example"):
        Planner(None, "devbot", 1.0)  # type: ignore[arg-type]


def test_sqp_window_matches_the_ipopt_window(planned) -> None:
    planner, first, patch, s_patch = planned
    window = (s_patch - 150.0, 350.0)
    _back_to(planner, first)
    ref = planner.replan(patch, window=window)
    sqp = Planner(planner.track, "devbot", 1.0, solver="sqp")
    sqp.adopt(first)
    win = sqp.replan(patch, window=window)
    assert win.status == "optimal" and ref.status == "optimal"
    assert win.max_violation <= 1e-6
    assert abs(win.lap_time_s - ref.lap_time_s) <= 2e-3


def test_a_failed_replan_does_not_become_the_next_warm_start() -> None:
    planner = Planner(
        Track.example(ds_m=20.0), "devbot", 1.0, solver="ipopt", solver_options={"max_iter": 2}
    )
    first = planner.solve()
    assert first.status == "max_iterations"  # honest: no partial iterate called optimal
    assert planner.last is first  # nothing better to start from yet
    second = planner.replan(0.9)
    assert second.status == "max_iterations"
    assert planner.last is first  # the failed replan is not the new plan
    assert planner.friction.constant_mu == 0.9  # but the map is the new one


def test_sqp_failure_falls_back_to_ipopt_and_says_so() -> None:
    track = Track.example(ds_m=20.0)
    strict = Planner(track, "devbot", 1.0, solver="sqp", solver_options={"max_iter": 2})
    assert strict.fallback
    sol = strict.solve()
    assert sol.status == "optimal" and sol.solver == "ipopt" and sol.qp is None
    first = sol.stats["fallback_from"]
    assert first["solver"] == "sqp" and first["status"] == "max_iterations"
    assert first["iterations"] == 2
    assert sol.solve_time_s > first["solve_time_s"]  # both solvers counted
    assert sol.summary()["fallback_from"] == first
    ref = Planner(track, "devbot", 1.0, solver="ipopt").solve()
    assert abs(sol.lap_time_s - ref.lap_time_s) < 1e-6
    bare = Planner(
        track, "devbot", 1.0, solver="sqp", solver_options={"max_iter": 2}, fallback=False
    )
    own = bare.solve()
    assert own.status == "max_iterations" and own.solver == "sqp"
    assert "fallback_from" not in own.stats and own.summary()["fallback_from"] is None


@pytest.mark.parametrize("warm_status", ["infeasible", "max_iterations"])
def test_a_warm_replan_that_ends_infeasible_is_solved_again_from_the_guess(
    planned, monkeypatch, warm_status
) -> None:
    ipopt, first, patch, _ = planned
    sqp = Planner(ipopt.track, "devbot", 1.0, fallback=False)
    real = sqp._solver.solve
    warm_starts = []

    def led_astray(params, w0, lam_g0=None, **limits):
        """The real solve; a warm one reported as ending ``warm_status`` (as on
        generated circuit 19, where the plan led the SQP into a spin)."""
        res = real(params, w0, lam_g0, **limits)
        warm_starts.append(lam_g0 is not None)
        return dataclasses.replace(res, status=warm_status) if lam_g0 is not None else res

    monkeypatch.setattr(sqp._solver, "solve", led_astray)
    _back_to(sqp, first)
    sol = sqp.replan(patch)
    if warm_status == "max_iterations":
        # cut short (also how a solve ends at the caller's max_time_s): not repeated
        assert warm_starts == [True]
        assert sol.status == "max_iterations" and "warm_attempt" not in sol.stats
        assert sol.summary()["warm_attempt"] is None and sqp.last is first
        return
    assert warm_starts == [True, False]  # the warm solve, then one from the guess
    assert sol.status == "optimal" and sol.solver == "sqp" and sqp.last is sol
    assert sol.max_violation <= 1e-6
    warm = sol.stats["warm_attempt"]
    assert warm["status"] == "infeasible" and warm["iterations"] > 0
    assert warm["reason"] == "it ended infeasible"
    assert sol.solve_time_s > warm["solve_time_s"] > 0.0  # both solves counted
    assert sol.summary()["warm_attempt"] == warm
    assert "fallback_from" not in sol.stats


def test_a_window_that_ends_infeasible_in_a_slide_is_solved_again_from_the_guess_inside_it(
    planned, monkeypatch
) -> None:
    from seqlap.model import STATES
    from seqlap.planner import SLIP_MIN_RAD

    ipopt, first, patch, s_patch = planned
    deadline_s = 100.0
    sqp = Planner(
        ipopt.track, "devbot", 1.0, fallback=False, solver_options={"max_time_s": deadline_s}
    )
    window = (s_patch - 150.0, 350.0)
    _back_to(sqp, first)
    win, solver = sqp._window_solver(window)
    real = solver.solve
    starts, limits_s, times_s = [], [], []

    def led_astray(params, w0, lam_g0=None, max_time_s=None):
        """The real solve; one from the plan reported ``infeasible`` in a slide (as on
        Shanghai's random updates and generated circuit 19, where the plan led into
        a spin)."""
        res = real(params, w0, lam_g0, max_time_s=max_time_s)
        starts.append(w0.copy())
        limits_s.append(max_time_s)
        times_s.append(res.solve_time_s)
        if lam_g0 is None:
            return res
        blocks = win.nlp.blocks(res.w).copy()
        beta = STATES.index("beta")
        blocks[win.m // 2, beta] = 2.0 * SLIP_MIN_RAD / win.nlp.x_scale[beta]
        return dataclasses.replace(res, status="infeasible", w=blocks.ravel())

    monkeypatch.setattr(solver, "solve", led_astray)
    sol = sqp.replan(patch, window=window)
    assert len(starts) == 2  # from the plan, then from the guess inside the window
    # the second solve gets what the first left of the deadline
    assert limits_s[0] is None  # the option's
    assert limits_s[1] == pytest.approx(deadline_s - times_s[0])
    assert sol.status == "optimal" and sol.max_violation <= 1e-6 and sqp.last is sol
    warm = sol.stats["warm_attempt"]
    assert warm["status"] == "infeasible" and warm["iterations"] > 0
    assert warm["reason"].startswith("it ended infeasible; the window's line slides")
    assert sol.solve_time_s > warm["solve_time_s"] > 0.0  # both solves counted
    # the second start: the plan's ends, the guess's inside
    nb = sqp.nlp.n_blk
    plan_start = starts[0].reshape(win.m + 1, nb)
    guess_start = starts[1].reshape(win.m + 1, nb)
    assert np.array_equal(guess_start[[0, 1, win.m]], plan_start[[0, 1, win.m]])
    assert np.max(np.abs(guess_start[2 : win.m] - plan_start[2 : win.m])) > 1e-2
    # the rest of the lap is the plan's
    _, inside = _inside(sqp, sol.stats["window"])
    assert np.allclose(sol.n_m[~inside], first.n_m[~inside], atol=1e-9)


def test_a_window_that_ends_infeasible_without_a_slide_is_not_solved_again(
    planned, monkeypatch
) -> None:
    """Its pinned ends are what the full lap does not have, and the guess inside it
    keeps them (found with tum_racecar on Berlin: both starts ``infeasible``, an
    end out of reach): the window first leaves the full lap to the plan at once."""
    ipopt, _, patch, _ = planned
    sqp = Planner(ipopt.track, "devbot", 1.0, fallback=False)
    assert sqp.solve().status == "optimal"  # a plan of its own: a window first
    (span,) = sqp._window_first_spans(sqp._fit(sqp.friction.patched(patch))[0])
    _, solver = sqp._window_solver(span)
    real = solver.solve
    starts = []

    def out_of_reach(params, w0, lam_g0=None, max_time_s=None):
        """The real solve, reported ``infeasible``; its line as it is (no slide)."""
        res = real(params, w0, lam_g0, max_time_s=max_time_s)
        starts.append(lam_g0 is not None)
        return dataclasses.replace(res, status="infeasible")

    monkeypatch.setattr(solver, "solve", out_of_reach)
    sol = sqp.replan(patch)
    assert starts == [True]  # from the plan only
    info = sol.stats["window_first"]
    assert info["status"] == "infeasible" and "warm_attempt" not in info
    assert sol.status == "optimal" and sol.max_violation <= 1e-6  # the full lap's


@pytest.mark.parametrize("how", ["window_first", "auto"])
def test_a_window_whose_line_slides_is_solved_again_from_the_guess_inside_it(
    planned, monkeypatch, how
) -> None:
    """A window led from the plan into a slide (its largest side slip above the
    plan's by SLIP_FACTOR and SLIP_MIN_RAD) is solved again from the guess inside
    it, and that window is used (found on Berlin with tum_racecar, where the full
    lap from the plan slid too and ended 0.41 s slower)."""
    from seqlap.model import STATES
    from seqlap.planner import SLIP_MIN_RAD

    ipopt, _, patch, _ = planned
    sqp = Planner(ipopt.track, "devbot", 1.0, fallback=False)
    assert sqp.solve().status == "optimal"  # a plan of its own: a window first
    (span,) = sqp._window_first_spans(sqp._fit(sqp.friction.patched(patch))[0])
    assert span is not None  # the patch breaks the plan's rows: a window first
    win, solver = sqp._window_solver(span)
    real = solver.solve
    starts = []
    beta = STATES.index("beta")

    def led_into_a_slide(params, w0, lam_g0=None, max_time_s=None):
        """The real solve; the one from the plan returns its line with a side slip
        of 2 SLIP_MIN_RAD in the middle of the window."""
        res = real(params, w0, lam_g0, max_time_s=max_time_s)
        starts.append(lam_g0 is not None)
        if lam_g0 is None:
            return res
        blocks = win.nlp.blocks(res.w).copy()
        blocks[win.m // 2, beta] = 2.0 * SLIP_MIN_RAD / win.nlp.x_scale[beta]
        return dataclasses.replace(res, w=blocks.ravel())

    monkeypatch.setattr(solver, "solve", led_into_a_slide)
    sol = sqp.replan(patch, window="auto" if how == "auto" else None)
    assert starts == [True, False]  # from the plan, then from the guess inside it
    assert sol.status == "optimal" and sol.max_violation <= 1e-6
    assert np.max(np.abs(sol.beta_rad)) < SLIP_MIN_RAD
    if how == "auto":  # the window from the guess is the answer, not the full lap
        assert "full_lap" not in sol.stats["window"]
        warm = sol.stats["warm_attempt"]
    else:  # the full lap starts from it: no reason recorded for a full lap from the plan
        info = sol.stats["window_first"]
        assert "reason" not in info
        warm = info["warm_attempt"]
    assert warm["status"] == "optimal" and "slides" in warm["reason"]


def test_a_planner_keeps_a_bounded_number_of_window_solvers() -> None:
    from seqlap.planner import WINDOW_SOLVERS_KEPT

    planner = Planner(Track.example(ds_m=10.0), "devbot", 1.0, solver="sqp")
    win, first = planner._window_solver((0.0, 200.0))
    assert first.nlp is win.nlp
    # the same window, given by another start on its grid point: not built again
    assert planner._window_solver((planner.nlp.ds_m / 3, 200.0)) == (win, first)
    # a window of the same length elsewhere: the same solver, bound to that window
    other, solver = planner._window_solver((400.0, 200.0))
    assert solver is first and first.nlp is other.nlp and other is not win
    assert planner._window_solver((0.0, 200.0)) == (win, first) and first.nlp is win.nlp
    # one solver per length, the most recently used kept
    for k in range(1, WINDOW_SOLVERS_KEPT + 3):
        planner._window_solver((0.0, 200.0 + 10.0 * k))
        if k == 2:
            assert planner._window_solver((0.0, 200.0))[1] is first  # now the newest
    assert len(planner._window_solvers) == WINDOW_SOLVERS_KEPT
    assert planner._window_solver((0.0, 200.0))[1] is not first  # dropped, rebuilt


def test_a_window_solver_is_rebound_only_to_a_window_of_its_structure() -> None:
    from seqlap.errors import SeqlapError
    from seqlap.window import make_window

    planner = Planner(Track.example(ds_m=10.0), "devbot", 1.0, solver="sqp")
    win, solver = planner._window_solver((0.0, 200.0))
    longer = make_window(planner.nlp, 0.0, 250.0)
    assert not win.nlp.shares_structure(longer.nlp)
    assert not win.nlp.shares_structure(planner.nlp)
    with pytest.raises(SeqlapError, match="rebind"):
        solver.rebind(longer.nlp)
    assert solver.nlp is win.nlp


def test_block_one_states_are_pinned_with_block_zero(planned) -> None:
    """Block 0's pinned states and controls determine block 1's states; the window
    pins them too and relaxes block 0's continuity rows, so a state of block 1 at a
    bound is not held twice (see the module docstring of seqlap.window)."""
    planner, first, _, s_patch = planned
    full = planner.nlp
    win = make_window(full, s_patch - 100.0, 200.0)
    w0, _ = win.start(first.w, first.lam_g)
    nb, nx, ngs = full.n_blk, full.nx, full.n_g_stage
    lo, hi = win.nlp.lbw.reshape(win.m + 1, nb), win.nlp.ubw.reshape(win.m + 1, nb)
    W = full.blocks(first.w)[win.blocks]
    assert np.array_equal(lo[1, :nx], W[1, :nx]) and np.array_equal(hi[1, :nx], W[1, :nx])
    assert np.all(lo[1, nx : nx + full.nu] < hi[1, nx : nx + full.nu])  # block 1's controls free
    assert np.all(lo[2, :nx] < hi[2, :nx])
    cont = [i for i, r in enumerate(full.row_names) if r.startswith("cont")]
    lbg = win.nlp.lbg.reshape(win.m + 1, ngs)
    assert np.all(np.isinf(lbg[0, cont])) and np.all(np.isfinite(lbg[1, cont]))
    # the pin is the plan's own continuity: those rows hold at the plan
    params = full.fit_friction(planner.track, FrictionMap.constant(1.0))[0]
    viol = full.evaluate(first.w, params)["row_violation"].reshape(-1, ngs)
    assert np.max(viol[win.k0, cont]) <= 1e-6
    assert np.allclose(w0.reshape(win.m + 1, nb)[1, :nx], W[1, :nx])


def test_a_window_first_whose_line_slides_leaves_the_full_lap_to_the_plan(
    planned, monkeypatch
) -> None:
    import seqlap.planner as planner_module
    from seqlap.model import STATES

    ipopt, _, patch, _ = planned
    track = ipopt.track
    own = Planner(track, "devbot", 1.0).solve()
    direct = Planner(track, "devbot", 1.0, window_first=False)
    staged = Planner(track, "devbot", 1.0)
    auto = Planner(track, "devbot", 1.0)
    for p in (direct, staged, auto):
        p.adopt(own)
        assert p.replan(None).status == "optimal"  # the friction known (no change)
    at_once = direct.replan(patch)
    # every window's line "slides": the full lap starts from the plan, as at once
    monkeypatch.setattr(planner_module, "SLIP_FACTOR", 0.0)
    monkeypatch.setattr(planner_module, "SLIP_MIN_RAD", 0.0)
    sol = staged.replan(patch)
    info = sol.stats["window_first"]
    assert info["status"] == "optimal" and "slides" in info["reason"]
    assert sol.status == "optimal" and sol.iterations == at_once.iterations
    assert sol.lap_time_s == pytest.approx(at_once.lap_time_s, abs=1e-9)
    assert sol.solve_time_s > info["solve_time_s"] > 0.0
    # an automatic window that slides gives way to the full lap from the plan
    sol = auto.replan(patch, window="auto")
    info = sol.stats["window"]
    assert info["auto"] and "slides" in info["full_lap"]
    assert info["attempt"]["status"] == "optimal" and info["attempt"]["reason"] == info["full_lap"]
    assert sol.status == "optimal" and sol.iterations == at_once.iterations
    assert sol.lap_time_s == pytest.approx(at_once.lap_time_s, abs=1e-9)
    assert sol.solve_time_s > info["attempt"]["solve_time_s"] > 0.0
    assert auto.last is sol
    monkeypatch.undo()
    # the rule: the plan's own slip passes; a slip above twice the plan's largest and
    # above SLIP_MIN_RAD at one interval does not
    nlp = staged.nlp
    assert staged._slides(own.w, own.beta_rad) is None
    i = STATES.index("beta")
    beta_plan = float(np.max(np.abs(own.beta_rad)))
    assert planner_module.SLIP_FACTOR * beta_plan < planner_module.SLIP_MIN_RAD
    blocks = nlp.blocks(own.w).copy()
    blocks[5, i] = 1.01 * planner_module.SLIP_MIN_RAD / nlp.x_scale[i]
    assert "slides" in staged._slides(blocks.ravel(), own.beta_rad)
    blocks[5, i] = 0.99 * planner_module.SLIP_MIN_RAD / nlp.x_scale[i]
    assert staged._slides(blocks.ravel(), own.beta_rad) is None


def test_the_damped_local_step_earns_a_bound_beyond_the_radius() -> None:
    """A window after an oily patch (mu 0.1 on the line, the example at 10 m): the
    local step (the Newton step on the collocation rows, which the radius does not
    bound) is first damped to the radius; after LOCAL_GROW_AFTER accepted steps in
    a row that it bounded with good ratios, its bound grows beyond the radius, and
    it falls back to the radius at a rejected step or when the radius shrinks."""
    from seqlap.sqp.solver import LOCAL_GROW_AFTER, LOCAL_GROW_RATIO

    records: list[dict] = []
    track = Track.example(ds_m=10.0)
    planner = Planner(track, "devbot", 1.0, solver_options={"callback": records.append})
    planner.solve()
    k = track.n_points // 2
    records.clear()
    sol = planner.replan(
        [CirclePatch(float(track.x_m[k]), float(track.y_m[k]), 10.0, 0.1)], window="auto"
    )
    assert sol.status == "optimal" and "full_lap" not in sol.stats["window"]
    assert all(r["local_bound"] >= r["radius"] for r in records)
    grown = next(i for i, r in enumerate(records) if r["local_bound"] > r["radius"])
    good = [
        r["accepted"] and r["note"] == "" and r["ratio"] > LOCAL_GROW_RATIO
        and r["local_step"] > r["local_bound"]
        for r in records[:grown]
    ]  # fmt: skip
    runs = "".join("1" if g else "0" for g in good)
    assert "1" * LOCAL_GROW_AFTER in runs  # earned by such steps in a row
    for before, after in itertools.pairwise(records):
        if not before["accepted"] or after["radius"] < before["radius"]:
            assert after["local_bound"] == after["radius"]
