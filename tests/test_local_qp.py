"""The QP solved on a few stretches with the rest of the lap condensed out.

QPs as in ``test_active_set``: random positive definite blocks, rows coupled to the
next interval (cyclic), a trust-region box.  An update that changes a few intervals
only leaves the old active set right elsewhere; the local QP on those intervals
must give the whole QP's solution (the condensing is exact), and the active-set
layer must then solve the QP without the back end on the whole QP.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_active_set import NA, NO, _count_calls, _data, _objective, _structure

from seqlap.sqp import active_set, local_qp
from seqlap.sqp.active_set import ActiveSetQP, _KKTLayout
from seqlap.sqp.backends import make_backend
from seqlap.sqp.qp import sym_matvec

CHANGED = np.arange(12, 16)  # the intervals the update changes
TIGHT = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10}


@pytest.fixture
def small_lap(monkeypatch):
    """Margins and size of the local QPs for a 40-interval QP (the defaults are for
    laps of hundreds)."""
    monkeypatch.setattr(local_qp, "MARGIN_BLOCKS", 2)
    monkeypatch.setattr(local_qp, "MIN_GAP_BLOCKS", 3)
    monkeypatch.setattr(local_qp, "MIN_BLOCKS", 10)


def _assert_same_objective(qp, res) -> None:
    ref = make_backend("clarabel", TIGHT).solve(qp)
    assert abs(_objective(qp, res.z) - _objective(qp, ref.z)) <= 1e-7 * max(
        1.0, abs(_objective(qp, ref.z))
    )


def _assert_whole_step(qp, out: local_qp._Condensed) -> None:
    """The local QP's solution, with the outside's response, is the whole QP's step."""
    ref = make_backend("clarabel", TIGHT).solve(qp)
    res = make_backend("clarabel", TIGHT).solve(out.local)
    assert res.status == "solved"
    d = out.d0 + out.X @ res.z[out.ip]
    d[out.iv] = res.z[: out.iv.size]
    assert np.max(np.abs(d - ref.z[: qp.n_d])) < 1e-6


def _pair(seed, changed=CHANGED):
    """A QP, its active set, and the QP after a local update of the intervals
    ``changed``."""
    rng = np.random.default_rng(seed)
    st = _structure()
    H, C, q, J, g = _data(rng)
    box = np.full(st.n_d, 0.8)
    qp0 = st.build(H, q, J, g, -box, box, 5.0, C)
    asq = ActiveSetQP(make_backend("clarabel", TIGHT))
    assert asq.solve(qp0).status == "solved"
    q1, g1 = q.copy(), g.copy()
    for k in changed:
        q1[k * NA : (k + 1) * NA] += rng.standard_normal(NA)
        g1[k] += rng.standard_normal(NO)
    qp1 = st.build(H, q1, J, g1, -box, box, 5.0, C)
    return qp1, asq._rows.copy(), asq._bounds.copy()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_condensed_outside_gives_the_whole_qps_step(seed) -> None:
    qp, _, _ = _pair(seed)
    # the new QP's own active set outside the stretches: the local QP's step on
    # them must be the whole QP's
    asq = ActiveSetQP(make_backend("clarabel", TIGHT))
    asq.solve(qp)
    rows, bounds = asq._rows, asq._bounds
    win = local_qp.stretches(CHANGED, qp.blocks, margin=2)
    lay = _KKTLayout(qp)
    out = local_qp._condense(lay, qp, rows, bounds, win, 1e-10)
    assert isinstance(out, local_qp._Condensed)
    assert out.local.n_d < qp.n_d / 2
    _assert_whole_step(qp, out)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.usefixtures("small_lap")
def test_two_stretches_couple_each_interface_only_within_its_chain(seed) -> None:
    """Two stretches split the outside into two chains.  The outside's objective,
    condensed onto the stretches' ends, couples the interface variables of one
    chain only: the local QP's P holds no entries between the two chains' ends
    (a dense interface block made PIQP slower), and its step is still the whole
    QP's."""
    changed = np.array([6, 7, 26, 27])
    qp, _, _ = _pair(seed, changed)
    asq = ActiveSetQP(make_backend("clarabel", TIGHT))
    asq.solve(qp)
    win = local_qp.stretches(changed, qp.blocks, margin=2)
    assert int(np.count_nonzero(np.diff(win.astype(int)) == 1)) == 2  # two stretches
    out = local_qp._condense(_KKTLayout(qp), qp, asq._rows, asq._bounds, win, 1e-10)
    assert isinstance(out, local_qp._Condensed)
    k = out.ip.size
    block = out.local.P[out.ip][:, out.ip]
    assert block.nnz < k * (k + 1) // 2
    _assert_whole_step(qp, out)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.usefixtures("small_lap")
def test_a_local_update_is_solved_by_a_local_qp(seed) -> None:
    qp, rows, bounds = _pair(seed)
    # one round only: the old active set does not verify, the local QP takes over
    asq = ActiveSetQP(
        make_backend("clarabel", TIGHT),
        max_rounds=1,
        local=lambda: make_backend("clarabel", TIGHT),
    )
    asq._layout = _KKTLayout(qp)
    asq._rows, asq._bounds = rows, bounds
    res = asq.solve(qp)
    assert res.status == "solved"
    assert asq.stats["inner"] == 0
    assert asq.stats["local"] == 1
    _assert_same_objective(qp, res)
    assert np.max(np.abs(sym_matvec(qp.P, res.z) + qp.c + qp.A.T @ res.y + res.y_bounds)) < 1e-7


def test_stretches_have_margins_wrap_around_and_fill_short_gaps() -> None:
    mask = local_qp.stretches(np.array([1]), 100, margin=3)
    assert np.flatnonzero(mask).tolist() == [0, 1, 2, 3, 4, 98, 99]
    # two stretches 10 intervals apart are joined; 40 apart they stay two
    near = local_qp.stretches(np.array([20, 37]), 100, margin=3)
    assert near[20:41].all() and near.sum() == 24
    far = local_qp.stretches(np.array([20, 70]), 100, margin=3)
    assert far.sum() == 14 and not far[30:60].any()
    assert not local_qp.stretches(np.array([], dtype=int), 10).any()


def test_stretches_beyond_the_share_are_left_to_the_back_end() -> None:
    qp, rows, bounds = _pair(0)
    lay = _KKTLayout(qp)
    wide = np.ones(qp.blocks, dtype=bool)
    wide[:5] = False
    inner = make_backend("clarabel")
    assert local_qp.local_solve(lay, qp, rows, bounds, wide, inner, 1e-10) is None


@pytest.mark.usefixtures("small_lap")
@pytest.mark.parametrize("share, expected", [(0.05, "inner"), (1.0, "local")])
def test_changes_over_too_wide_a_share_go_to_the_back_end_after_one_round(
    share, expected, monkeypatch
) -> None:
    """A remembered set whose first round proposes changes on stretches over
    ``MAX_SHARE`` of the intervals gets neither more rounds nor a local QP: the back
    end is called after one KKT solve.  Below that share the local QP solves it."""
    monkeypatch.setattr(local_qp, "MAX_SHARE", share)
    monkeypatch.setattr(active_set, "MAX_SHARE", share)
    # the rounds are not cut short for the local QP: only the share can end them
    monkeypatch.setattr(active_set, "LOCAL_AFTER", 10**9)
    qp, rows, bounds = _pair(1)
    asq = ActiveSetQP(
        make_backend("clarabel", TIGHT), local=lambda: make_backend("clarabel", TIGHT)
    )
    asq._layout = _KKTLayout(qp)
    asq._rows, asq._bounds = rows, bounds
    _, at_inner = _count_calls(asq)
    res = asq.solve(qp)
    assert res.status == "solved"
    assert asq.stats[expected] == 1, asq.stats
    if expected == "inner":
        assert at_inner == [1] and asq.stats["local"] == 0
    else:
        assert at_inner == []
    _assert_same_objective(qp, res)
