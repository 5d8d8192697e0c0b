"""Windowed replanning: one stretch of the lap re-optimised, the rest kept.

A window of m intervals starting at grid point k0 becomes an NLP of its own with
the same stage function and the same periodic layout (so every solver runs on it
unchanged), of m + 1 blocks:

- blocks 0 .. m-1 are the intervals k0 .. k0+m-1 of the lap;
- block m stands for grid point k0+m, where the window hands back to the plan.

Entry and exit are pinned to the current plan: the states and controls of block 0
and of block m have equal lower and upper bounds (Gamma_y excepted: its
load-transfer equality fixes it), and so have the states of block 1, which block
0's pinned states and controls determine through its collocation and continuity
rows.  Rows that then involve pinned variables only (block 0's path and
continuity rows, and everything block m has beyond its own collocation and
load-transfer equalities: its continuity back to block 0 and its rate rows) get
infinite bounds; they hold already, in the plan the window is cut from.  All other
rows are those of the full lap, so a stitched solution satisfies the full NLP's
rows when the window's solve succeeds.

Why block 1's states are pinned rather than left to block 0's continuity rows: the
two are the same constraint, but where the plan has a state of block 1 at a bound
(the top speed, a track edge) the QP then holds that state twice, by the
continuity row and by the bound, and the working set is dependent.  Measured on
the Berlin wet-apex window started 250 m before the patch (top speed at the
entry): the active-set rounds cycled on those rows on every QP, all six went to
the inner back end, and the replan took 0.64 s; with block 1 pinned, 0.24 s, the
same lap (10 placements from 0 to 450 m before the patch: the same laps, the
others within the machine's noise).

The window's objective is the time over blocks 0 .. m plus the regularisation on
them; the lap time of the stitched solution is evaluated on the full NLP.

:func:`window_around` places a window around the intervals where the friction
changed, with room before them to brake and after them to regain the plan's speed
(``Planner.replan(..., window="auto")``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from seqlap.collocation import CollocationNLP
from seqlap.errors import InputError

#: Fewest intervals a window may have.
MIN_WINDOW_INTERVALS = 5
#: ``Planner.replan(..., window="auto")`` (:func:`window_around`): the window starts
#: AUTO_LEAD_M before the first interval whose friction changed, ends at least
#: AUTO_TAIL_M after the last, and is at least AUTO_MIN_LENGTH_M long.  Measured on
#: the Berlin wet-apex window (500 m): started 50-350 m before the patch it takes 6
#: iterations and 0.22-0.25 s; with the patch 100 m before the pinned exit 41
#: iterations and 1.3 s, 60 m before it 19 iterations, 1.35 s and a lap 0.30 s
#: slower (the exit pinned where the car has not yet regained the plan's speed).
#: The lead leaves room to brake for the patch; the tail to get back to the plan's
#: speed.
AUTO_LEAD_M = 150.0
AUTO_TAIL_M = 300.0
AUTO_MIN_LENGTH_M = 500.0
#: Largest share of the lap an automatic window may cover; beyond it the full lap
#: is replanned (a window that long saves little and pins more).
AUTO_MAX_SHARE = 0.5
#: Largest share of the lap that several windows around changes far apart
#: (:func:`windows_around`) may cover together, each within AUTO_MAX_SHARE.
#: Measured on Berlin (``benchmarks/random_updates.py --circles K``, the window
#: first, stop 35) against 0.5: 20 updates of 3 circles (``--seed 36``) 18 through
#: windows against 13, mean 1.11 s against 1.33 s, the same laps to 1 ms; 15 of 4
#: circles (``--seed 39``) 10 against 2, mean 1.72 s against 1.90 s, max 3.94 s
#: against 4.99 s, the laps -0.050 to +0.021 s apart, 0.031 s faster at the end.
AUTO_TOTAL_SHARE = 0.8
#: How far [m] an automatic window reaches beyond the nearest interval where the
#: plan has slack, when its first interval or its tail has none
#: (:func:`window_around`).  An end
#: pinned where the car cannot deviate from the plan is out of reach: an entry in
#: the middle of a braking zone at the grip limit leaves no room to brake for a
#: patch, an exit on full throttle below the top speed none to make up lost speed.
#: Found with ``tum_racecar`` (top speed 70 m/s; devbot's 42.5 m/s is reached on
#: most straights): on Berlin's random circle 25 the exit 300 m after the change met
#: the plan still accelerating (50.8 m/s, 2.0 m/s^2) and the window ended
#: ``infeasible``; 300 m later, past a braking zone, it was ``optimal``.
SLACK_MARGIN_M = 30.0
#: Longitudinal deceleration [m/s^2] above which a plan counts as braking, and
#: distance to the top speed [m/s] within which it counts as held there
#: (:func:`plan_slack`).
SLACK_AX_MPS2 = 0.5
SLACK_V_MPS = 0.5


@dataclass
class Window:
    """A stretch of the lap as an NLP of its own (see the module docstring).

    Attributes:
        full: the full-lap NLP.
        k0: first grid point of the window.
        m: number of re-optimised intervals.
        blocks: (m+1,) full-lap interval index of each window block.
        nlp: the window NLP (m+1 blocks); its pinned bounds are set by :meth:`start`.
    """

    full: CollocationNLP
    k0: int
    m: int
    blocks: np.ndarray
    nlp: CollocationNLP

    @property
    def s_start_m(self) -> float:
        """Arc length of the window's first grid point [m]."""
        return float(self.full.s_m[self.k0])

    @property
    def length_m(self) -> float:
        """Length of the re-optimised stretch [m]."""
        return self.m * self.full.ds_m

    def params(self, full_params: np.ndarray) -> np.ndarray:
        """(m+1, n_p) stage parameters of the window from the lap's (N, n_p)."""
        return np.asarray(full_params)[self.blocks]

    def start(
        self, w_full: np.ndarray, lam_full: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Pin entry and exit to the plan ``w_full`` and cut out the start point.

        Returns the window's scaled primal vector and its row multipliers (rows
        relaxed at the ends get zero multipliers).
        """
        full, nlp = self.full, self.nlp
        nb, ngs = full.n_blk, full.n_g_stage
        W = full.blocks(w_full)[self.blocks]
        lbw = nlp.lbw.reshape(self.m + 1, nb)
        ubw = nlp.ubw.reshape(self.m + 1, nb)
        base_lo = full.lbw.reshape(full.n_intervals, nb)[self.blocks]
        base_hi = full.ubw.reshape(full.n_intervals, nb)[self.blocks]
        lbw[:] = base_lo
        ubw[:] = base_hi
        pin = self._pinned_columns()
        for b in (0, self.m):
            lbw[b, pin] = W[b, pin]
            ubw[b, pin] = W[b, pin]
        states = np.arange(full.nx)  # block 1's, determined by block 0 (module docstring)
        lbw[1, states] = W[1, states]
        ubw[1, states] = W[1, states]
        w0 = np.clip(W.ravel(), nlp.lbw, nlp.ubw)
        lam0 = None
        if lam_full is not None:
            lam = np.asarray(lam_full, dtype=float).reshape(full.n_intervals, ngs)[self.blocks]
            lam0 = np.where(self._kept_rows(), lam, 0.0).ravel()
        return w0, lam0

    def start_inside(self, w_full: np.ndarray, w_inside: np.ndarray) -> np.ndarray:
        """The window's scaled primal vector with entry and exit pinned to the plan
        ``w_full`` (n_w,) and the free blocks between them taken from ``w_inside``
        (n_w,, e.g. the lap's initial guess for the new friction): a start that
        owes nothing to the plan's line inside the window."""
        full = self.full
        W = full.blocks(w_full).copy()
        free = self.blocks[2 : self.m]  # blocks 0, 1 and m are pinned (module docstring)
        W[free] = full.blocks(w_inside)[free]
        return self.start(W.ravel(), None)[0]

    def stitch(
        self,
        w_full: np.ndarray,
        lam_full: np.ndarray | None,
        w_win: np.ndarray,
        lam_win: np.ndarray | None,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The lap with blocks 0 .. m-1 of the window's solution put back.

        Multipliers of rows the window relaxed keep the plan's values.
        """
        full = self.full
        ngs = full.n_g_stage
        W = full.blocks(w_full).copy()
        W[self.blocks[: self.m]] = self.nlp.blocks(w_win)[: self.m]
        if lam_full is None or lam_win is None:
            return W.ravel(), None
        L = np.asarray(lam_full, dtype=float).reshape(full.n_intervals, ngs).copy()
        Lw = np.asarray(lam_win, dtype=float).reshape(self.m + 1, ngs)
        kept = self._kept_rows()
        inner = L[self.blocks[: self.m]]
        L[self.blocks[: self.m]] = np.where(kept[: self.m], Lw[: self.m], inner)
        return W.ravel(), L.ravel()

    def outside_violation(self, w_full: np.ndarray, full_params: np.ndarray) -> np.ndarray:
        """(N,) largest row violation of each lap interval the window keeps, at the
        plan ``w_full`` with the stage parameters ``full_params`` (N, n_p); zero on
        the window's own intervals.

        A window replan leaves those intervals as the plan has them, so where a
        friction update reaches beyond the window and the plan now asks for more
        grip than there is, the stitched lap would violate the new rows there.
        """
        per_interval = self.full.interval_violation(w_full, full_params)
        per_interval[self.blocks[: self.m]] = 0.0
        return per_interval

    def _kept_rows(self) -> np.ndarray:
        """(m+1, n_gs) mask of the window's rows that keep a bound (not relaxed)."""
        kept = np.isfinite(self.nlp.lbg) | np.isfinite(self.nlp.ubg)
        return kept.reshape(self.m + 1, self.full.n_g_stage)

    def _pinned_columns(self) -> np.ndarray:
        """Block columns pinned at the ends: X and U without Gamma_y."""
        full = self.full
        cols = list(range(full.nx + full.nu))
        if "gamma_y" in full.model.controls:
            cols.remove(full.nx + full.model.controls.index("gamma_y"))
        return np.array(cols, dtype=int)


def changed_intervals(params: np.ndarray, before: np.ndarray) -> np.ndarray:
    """(N,) mask of the intervals whose stage parameters ``params`` (N, n_p) differ
    from ``before`` (N, n_p): where a friction update changed the fitted friction
    (what :func:`window_around` places a window around)."""
    return np.any(np.asarray(params) != np.asarray(before), axis=1)


def plan_slack(ax_mps2: np.ndarray, v_mps: np.ndarray, v_max_mps: float) -> dict[str, np.ndarray]:
    """Where a plan (its (N,) longitudinal acceleration [m/s^2] and speed [m/s])
    leaves a window's ends room, as :func:`window_around`'s ``entry_slack`` and
    ``exit_slack`` (N,) bool: it does not brake (ax above -SLACK_AX_MPS2), so a car
    can brake there instead; it brakes, or runs within SLACK_V_MPS of the top speed
    ``v_max_mps``, so a slower car catches up."""
    braking = np.asarray(ax_mps2) < -SLACK_AX_MPS2
    top = np.asarray(v_mps) >= v_max_mps - SLACK_V_MPS
    return {"entry_slack": ~braking, "exit_slack": braking | top}


def window_around(
    changed: np.ndarray,
    ds_m: float,
    lead_m: float = AUTO_LEAD_M,
    tail_m: float = AUTO_TAIL_M,
    min_length_m: float = AUTO_MIN_LENGTH_M,
    max_share: float = AUTO_MAX_SHARE,
    entry_slack: np.ndarray | None = None,
    exit_slack: np.ndarray | None = None,
) -> tuple[float, float] | None:
    """The window ``(s_start_m, length_m)`` around the intervals ``changed`` (N,) bool
    of a closed lap of N intervals of ``ds_m`` metres: from ``lead_m`` before the
    first changed interval to at least ``tail_m`` after the last, at least
    ``min_length_m`` long.  Changes in several places are covered by one window, the
    shortest arc of the lap that holds them all (it may cross the start line, and
    then starts at a negative s).  None when nothing changed or the window would
    cover more than ``max_share`` of the lap.

    With ``entry_slack`` (N,) bool (intervals where the plan does not brake, so a
    car can brake there instead), the window starts SLACK_MARGIN_M before the last
    such interval ahead of it if its first interval is none; with ``exit_slack``
    (N,) bool (where the plan brakes or is held at its top speed, so a car that is
    slower catches up), it ends SLACK_MARGIN_M after the first such interval behind
    the change if its tail holds none (see SLACK_MARGIN_M)."""
    changed = np.asarray(changed, dtype=bool)
    n = changed.size
    idx = np.flatnonzero(changed)
    if idx.size == 0:
        return None
    # the covering arc starts after the largest run of unchanged intervals (cyclic)
    gaps = np.diff(np.concatenate([idx, [idx[0] + n]]))
    j = int(np.argmax(gaps))
    first = int(idx[(j + 1) % idx.size])
    last = int(idx[j])
    extent_m = (((last - first) % n) + 1) * ds_m
    length_m = max(min_length_m, lead_m + extent_m + tail_m)
    s_start = first * ds_m - lead_m
    margin = int(np.ceil(SLACK_MARGIN_M / ds_m))
    if entry_slack is not None:
        k0 = int(np.floor(s_start / ds_m))  # the window's first interval (may be < 0)
        # the entry itself must have room: within a braking zone at the limit a car
        # cannot brake earlier for the patch, wherever the lead has slack behind it
        back = _steps_to(np.asarray(entry_slack, dtype=bool), k0, 1, -1)
        if back is not None and back > 0:
            s_start -= (back + margin) * ds_m
            length_m += (back + margin) * ds_m
    if exit_slack is not None:
        k_end = int(np.ceil((s_start + length_m) / ds_m))  # one past the last interval
        tail = (k_end - 1 - last) % n
        ahead = _steps_to(np.asarray(exit_slack, dtype=bool), k_end - 1, tail, +1)
        if ahead is not None and ahead > 0:
            length_m += (ahead + margin) * ds_m
    if length_m > max_share * n * ds_m:
        return None
    return float(s_start), float(length_m)


def windows_around(
    changed: np.ndarray, ds_m: float, total_share: float = AUTO_TOTAL_SHARE, **placement: Any
) -> list[tuple[float, float]] | None:
    """Disjoint windows ``[(s_start_m, length_m), ...]``, in lap order, one around
    each group of the intervals ``changed`` (N,) bool: each group's window is
    :func:`window_around`'s for it alone (``placement`` are its keyword arguments),
    and groups whose windows would share an interval are one group.  Changes in
    places far apart (two patches on opposite sides of the lap) so get a window
    each, where one window would span the lap between them.  None when nothing
    changed, when a group's window would be too long (:func:`window_around`'s
    ``max_share``) or the windows together cover more than ``total_share`` of the
    lap."""
    groups = run_masks(changed)
    if not groups:
        return None
    n = groups[0].size
    while True:
        spans = [window_around(g, ds_m, **placement) for g in groups]
        if any(span is None for span in spans):
            return None
        cover = [window_intervals(span, ds_m, n) for span in spans]
        pair = next(
            ((i, j) for i in range(len(groups)) for j in range(i + 1, len(groups))
             if np.any(cover[i] & cover[j])),
            None,
        )  # fmt: skip
        if pair is None:
            break
        i, j = pair
        groups[i] = groups[i] | groups.pop(j)
    if sum(length for _, length in spans) > total_share * n * ds_m:
        return None
    order = np.argsort([np.flatnonzero(g)[0] for g in groups])
    return [spans[i] for i in order]


def window_intervals(span: tuple[float, float], ds_m: float, n: int) -> np.ndarray:
    """(n,) mask of the lap intervals a window ``span`` (s_start_m, length_m) holds,
    its exit block included (where :func:`make_window` would round it to)."""
    k0, m = _grid_span(span[0], span[1], ds_m, n)
    mask = np.zeros(n, dtype=bool)
    mask[(k0 + np.arange(m + 1)) % n] = True
    return mask


def _steps_to(mask: np.ndarray, k: int, span: int, step: int) -> int | None:
    """How many intervals beyond interval ``k`` (cyclic), in direction ``step``, the
    nearest ``mask`` interval lies: 0 when one of the ``span`` intervals from ``k``
    back against ``step`` (the window's first interval, or its tail) already is
    one; None when none is anywhere on the lap."""
    n = mask.size
    if span > 0 and mask[(k - step * np.arange(span)) % n].any():
        return 0
    ahead = mask[(k + step * np.arange(1, n + 1)) % n]
    hits = np.flatnonzero(ahead)
    return int(hits[0]) + 1 if hits.size else None


def window_span(nlp: CollocationNLP, s_start_m: float, length_m: float) -> tuple[int, int]:
    """(k0, m): the first grid point and the number of intervals of the window of
    the lap NLP ``nlp`` from ``s_start_m`` over ``length_m`` (what
    :func:`make_window` builds), checked without building it.

    The start is rounded to the nearest grid point and the length up to whole
    intervals; s wraps around the lap.

    Raises:
        InputError: a non-finite start, a length shorter than
            :data:`MIN_WINDOW_INTERVALS` intervals or not shorter than the lap.
    """
    n, ds = nlp.n_intervals, nlp.ds_m
    lap = n * ds
    if not np.isfinite(s_start_m) or not np.isfinite(length_m):
        raise InputError(f"window ({s_start_m}, {length_m}): give a finite start and length in m")
    k0, m = _grid_span(s_start_m, length_m, ds, n)
    if m < MIN_WINDOW_INTERVALS:
        raise InputError(
            f"window length {length_m:g} m is under {MIN_WINDOW_INTERVALS} intervals of "
            f"{ds:.3g} m: give a longer stretch"
        )
    if m + 1 >= n:
        raise InputError(
            f"window length {length_m:g} m covers the whole {lap:.0f} m lap: replan the full "
            "lap instead (no window)"
        )
    return k0, m


def make_window(nlp: CollocationNLP, s_start_m: float, length_m: float) -> Window:
    """The window of the lap NLP ``nlp`` from ``s_start_m`` over ``length_m``
    (rounded onto the grid by :func:`window_span`, whose InputError it raises)."""
    n = nlp.n_intervals
    k0, m = window_span(nlp, s_start_m, length_m)
    blocks = (k0 + np.arange(m + 1)) % n
    ngs, nb = nlp.n_g_stage, nlp.n_blk
    lbg = nlp.lbg.reshape(n, ngs)[blocks].copy()
    ubg = nlp.ubg.reshape(n, ngs)[blocks].copy()
    local = set(nlp.local_rows.tolist())
    names = nlp.row_names
    path_rows = [
        i
        for i, r in enumerate(names)
        if not r.startswith(("coll", "cont", "rate")) and i not in local
    ]
    # rows with pinned variables only: block 0's path and continuity rows (block 1's
    # states are pinned too), block m's non-local rows
    entry = path_rows + [i for i, r in enumerate(names) if r.startswith("cont")]
    lbg[0, entry] = -np.inf
    ubg[0, entry] = np.inf
    free_end = [i for i in range(ngs) if i not in local]
    lbg[m, free_end] = -np.inf
    ubg[m, free_end] = np.inf
    sub = dataclasses.replace(
        nlp,
        n_intervals=m + 1,
        s_m=nlp.s_m[blocks].copy(),
        lbw=nlp.lbw.reshape(n, nb)[blocks].ravel().copy(),
        ubw=nlp.ubw.reshape(n, nb)[blocks].ravel().copy(),
        lbg=lbg.ravel(),
        ubg=ubg.ravel(),
        Q=nlp.stretch_regularisation(m + 1),
        track_params=nlp.track_params[blocks].copy(),
        n_lo_m=nlp.n_lo_m[blocks].copy(),
        n_hi_m=nlp.n_hi_m[blocks].copy(),
        _nlp_cache={},
    )
    return Window(full=nlp, k0=k0, m=m, blocks=blocks, nlp=sub)


def _grid_span(s_start_m: float, length_m: float, ds_m: float, n: int) -> tuple[int, int]:
    """(k0, m): a window's first grid point (``s_start_m`` rounded to the nearest,
    around the lap of ``n`` intervals of ``ds_m``) and its number of intervals
    (``length_m`` rounded up)."""
    k0 = int(np.rint((s_start_m % (n * ds_m)) / ds_m)) % n
    return k0, int(np.ceil(length_m / ds_m - 1e-9))


def run_masks(changed: np.ndarray) -> list[np.ndarray]:
    """One (N,) bool mask per run of consecutive ``changed`` (N,) bool intervals on
    the closed lap (:func:`circular_runs`), in the runs' order."""
    changed = np.asarray(changed, dtype=bool)
    n = changed.size
    masks = []
    for a, b in circular_runs(np.flatnonzero(changed), n):
        mask = np.zeros(n, dtype=bool)
        mask[(a + np.arange((b - a) % n + 1)) % n] = True
        masks.append(mask)
    return masks


def circular_runs(indices: np.ndarray, n: int) -> list[tuple[int, int]]:
    """Runs of consecutive interval indices (sorted, in 0..n-1) as (first, last), on a
    closed lap: a run through the start line is one, its first index above its last."""
    runs: list[list[int]] = []
    for i in indices.tolist():
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    if len(runs) > 1 and runs[0][0] == 0 and runs[-1][1] == n - 1:
        runs[0][0] = runs.pop()[0]
    return [(a, b) for a, b in runs]
