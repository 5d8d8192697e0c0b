"""Trust-region SQP with an l1 exact-penalty merit function (Sl1QP) on the collocation NLP.

Each iteration (see :mod:`seqlap.sqp.linearise` for the linearisation):

1. Linearise and condense the NLP at w (derivatives from CasADi, batched over
   intervals), convexify the reduced Hessian blocks.
2. Check the KKT conditions: primal infeasibility of the NLP's rows and bounds (in
   the NLP's own units), stationarity of the Lagrangian and complementarity, scaled
   as IPOPT scales its dual and complementarity errors.
3. Solve the elastic QP inside the trust region (an infinity-norm box on the scaled
   reduced step), always feasible thanks to l1-penalised slacks.
4. Evaluate the merit phi = f + nu*||violation||_1 at the trial point; accept when
   the actual reduction is at least eta times the QP's predicted reduction; update
   the radius from that ratio; a rejected step gets up to ``soc_max``
   second-order corrections, which also correct the condensed local rows
   (collocation): without that, the augmented (Newton) steps of a replan were
   rejected for the collocation rows' second-order error and the radius cycled
   (measured: no convergence in 20 iterations; with it, 10).  With ``augmented``
   the predicted reduction uses the exact model, not the augmented one (which
   credits 0.5*rho*|r_A|^2).

The multipliers follow IPOPT's sign convention: grad f + J'lam_g + lam_x = 0.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from threadpoolctl import ThreadpoolController

from seqlap.collocation import CollocationNLP
from seqlap.errors import SeqlapError
from seqlap.sqp.active_set import ActiveSetQP
from seqlap.sqp.backends import REFINE, RescuedQP, make_backend
from seqlap.sqp.linearise import NEAR_VIOLATION, Linearizer, local_multipliers, row_violation
from seqlap.sqp.qp import QPStructure, sym_matvec

log = logging.getLogger(__name__)

#: QP settings the SQP needs beyond the back ends' defaults (user settings override).
#: Clarabel at 1e-9: the augmented Hessian (rho up to 1000) makes its relative dual
#: tolerance loose, and the replan stalled at a complementarity of 5e-6 after 9
#: iterations; at 1e-10 it reaches ``optimal`` in 10.
QP_DEFAULTS: dict[str, dict[str, Any]] = {
    "clarabel": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10},
}


#: A linearised row violated by more than this (scaled units) at the QP's step counts
#: as elastic in the iteration log.
ELASTIC_TOL = 1e-8
#: A local step (scaled units) below this lets a collapsed trust region count as
#: evidence of infeasibility (see :meth:`SQPSolver._final_status`).
LOCAL_STEP_NEGLIGIBLE = 1e-6
#: Times the l1 weight is raised tenfold when the trust region collapses at an
#: infeasible point (the radius then reset) before the solve ends.
PENALTY_BOOSTS = 3
#: Iterations within which the violation must fall to INFEASIBLE_PROGRESS of its
#: value while the QP leaves rows elastic (:func:`infeasible_crawl`).  Else the
#: solve ends ``infeasible``: with the l1 weights at ``penalty_max``, or in a warm
#: solve at any weight.  Below the cap, warm: on generated circuit 19
#: (``benchmarks/synthetic_circuits.py``, a warm replan that drove into a spin in a
#: mu 0.36 patch) the violation of one Kamm row crawled from 0.134 to 0.126 in 265
#: iterations at a weight of 424, to the limit of 300 (55 s); stop 28 counted such
#: crawls and raised the weights tenfold (at most PENALTY_BOOSTS times) before it
#: ended the solve, after 67 iterations (window: 83); since stop 29 the first
#: crawl ends it, after 35, and the planner solves it again from the guess
#: (``seqlap.planner.RETRY_COLD``).  Of all the warm solves of
#: ``benchmarks/random_updates.py`` (full lap and automatic windows) and of
#: generated circuits 0-23, only those two crawled, and the boosts had not
#: helped them.  At the cap (measured: a window whose
#: pinned exit speed cannot be reached after a wet patch crawled at a violation of 1.79e-2 from
#: iteration 90 to the limit of 300; another, at penalty_max, at 1.7e-2 with QPs of
#: 0.06 s each).  With 0.99 (1 % in 15 iterations) the example's window of
#: ``test_window.py`` that cannot reach its pinned exit crawled from a violation of
#: 4.50e-2 at the cap (iteration 27) to 4.04e-2 at iteration 82, about 1 % every 8
#: iterations, before it ended ``infeasible``.
INFEASIBLE_STALL_ITER = 15
INFEASIBLE_PROGRESS = 0.9
#: Iterations in a row within the ``acceptable_*`` levels (but not the tolerances)
#: in which the largest of the three KKT errors, each over its tolerance, stays above
#: ACCEPTABLE_PROGRESS times its value at the start of the count and the objective
#: does not fall by more than ACCEPTABLE_F_PROGRESS (relative) below its value
#: there; the solve then ends ``acceptable`` (IPOPT's ``acceptable_iter``, 15,
#: without the progress tests, which keep a slow but steady convergence going).
#: Measured on generated circuits 8 and 9 (``benchmarks/synthetic_circuits.py``),
#: cold, with ACTIVE_LAM at its earlier 1e-7: one interval's drive force sits 1e-7
#: above its lower bound with a Lagrangian gradient of -1.5e-6 and -1.0e-6, a
#: complementarity error just above ``tol_compl`` that the steps no longer reduce;
#: the trust region shrank on ratios of rounding noise (predicted merit decreases
#: of 1e-11 on a merit of 38.5) until it collapsed, and the solves ended
#: ``acceptable`` after 63 and 53 iterations, 48 and 38 of them without progress;
#: with the rule after 30 and 52.  The objective test (stop 27): on circuit 11's
#: first window replan the KKT errors grew from 1e-5 to 3e-5 for 15 iterations
#: while the objective fell by 2e-10 to 1.2e-9 (relative) per iteration, the steps
#: and the radius growing; without the test the rule ended it ``acceptable`` after
#: 17 iterations, where before the rule it had gone on to ``optimal`` in 61.
ACCEPTABLE_STALL_ITER = 15
ACCEPTABLE_PROGRESS = 0.9
ACCEPTABLE_F_PROGRESS = 1e-10
#: Accepted steps in a row at the radius with a ratio between 0.25 and 0.5 (which
#: leave the radius as it is) after which the radius is doubled all the same.
#: Measured: on a torque-vectoring replan (Hockenheim, a 25 m circle of mu 0.6) the
#: ratio stayed at 0.25-0.47 at every radius from 0.0045 down to 0.0006, where the
#: radius then sat for 220 iterations (295 in all).  The model is exact to first
#: order there (the same step scaled by 0.5, 0.1, 0.01 gives ratios 0.77, 0.99,
#: 1.00): the steps at a smaller radius are other steps, with the same ratio.
STEADY_GROW = 3
#: The damped local step (``SQPOptions.damp_local_step``) is bounded by the trust
#: radius, until LOCAL_GROW_AFTER accepted steps in a row that it bounded had ratios
#: above LOCAL_GROW_RATIO: from then on its bound doubles with each such step, and
#: it falls back to the radius at a rejected step and whenever the radius shrinks
#: (a first version that kept it then held a bound of 1, a solve's first radius,
#: through an example window's poor steps: 26 iterations against 15).  The radius
#: rule sees the reduced step only, which stays inside the radius while the local
#: step is cut to it: measured on Berlin's oil-spot window (from the SQP's own plan), the
#: violation fell by about the radius per iteration (iterations 5-11 at a radius of
#: 0.125 with ratios of 0.84-0.95, the local step shrinking from 0.65 to 0.08).
#: With the bound doubled the window takes 15 iterations against 18, to the same
#: lap; grown after one such step with ratios above 0.75 (the path changes from
#: the second iteration) it took 24, after two above 0.75 16 (``docs/HISTORY.md``,
#: stop 36).
LOCAL_GROW_AFTER = 2
LOCAL_GROW_RATIO = 0.85
#: A step (scaled units) by which a variable that the augmentation held at its bound
#: counts as moved off it by the QP (see ``SQPOptions.release_bounds``).
RELEASED_STEP = 1e-8


@dataclass(frozen=True)
class SQPOptions:
    """Settings of the SQP (scaled units unless stated).

    Attributes:
        qp: QP back end (``osqp``, ``clarabel``, ``piqp``, ``cvxpy``).
        qp_rescue: back end for a QP that ``qp`` ends with ``max_iterations`` or
            ``failed`` (:class:`seqlap.sqp.backends.RescuedQP`); None, or the same
            name as ``qp``, for none.
        max_iter: outer iterations.  300: cold on Catalunya and Shanghai (ds = 3 m)
            the SQP reaches ``optimal`` in 209 and 218 iterations (at 150 it stopped
            0.036 s and 0.006 s from the end, still descending); in between it
            crawls through a stretch where the reduced Hessian is indefinite on the
            estimated active set (blocks clipped, see :mod:`seqlap.sqp.linearise`),
            where the race line moves by up to 1.2 m.  IPOPT's default is 3000.
        max_time_s: wall-time limit of one solve [s] (None: none), checked before
            each iteration's QP; a solve that reaches it ends like one that reaches
            ``max_iter`` (``max_iterations``, or ``acceptable`` within the looser
            tolerances), as IPOPT's ``max_wall_time`` does.  For a planning stack
            whose replan is worthless after a deadline.
        tol_primal: largest violation of a row or bound, in the NLP's units.
        tol_dual: stationarity, scaled like IPOPT's dual infeasibility.
        tol_compl: complementarity, scaled like IPOPT's.
        acceptable_*: the looser level reported as ``acceptable`` when the iteration
            cannot make progress any more.
        radius_init, radius_max, radius_min: trust-region radius (infinity norm of
            the scaled step).
        radius_warm: the first radius of a warm start (``lam_g0`` given: a replan from
            a plan).  Measured on 50 random Berlin updates replanned on the full lap
            one after the other: 283 iterations with 0.25 against 309 with 1.0, the
            same 50 laps to the millisecond (the update that took 27 took 10, seven
            took 1-4 more); on Hockenheim after a 15 m circle of mu 0.6 at the
            tightest corner (a circuit and an update outside the benchmark), 6
            iterations and the lap of a cold IPOPT solve, where the first step at
            radius 1 crossed into another line through that corner, 0.0145 s
            slower; the Berlin oil-spot window 18 iterations instead of 78.  It
            costs the oil spot on the full lap from IPOPT's plan 12 iterations (32,
            the same lap), the example's replan from its own plan 22 (33), and
            Spielberg's wet apex 9 (18).  0.5 and 0.1 were each worse on one of
            those cases; none was best everywhere (``docs/HISTORY.md``, stop 22).
        eta: smallest ratio of actual to predicted merit reduction that accepts a step.
        penalty_init: initial l1 penalty weight of a cold solve (from a guess); it
            grows with the multipliers and is halved while it exceeds four times
            what they need, so it shapes the first iterations only: the larger it
            is, the more those steps reduce the guess's violation before the
            objective.  100 against 10, measured cold (``benchmarks/cold_sqp.py
            --set penalty_init=...``): on 8 synthetic circuits (1.1-2.1 km) the SQP
            ends on IPOPT's lap on all 8 (168 iterations), where with 10 it ended
            on another optimum on 4 (+0.0665 s, +0.0067 s, +0.0044 s, -0.0064 s;
            182 iterations); on the 23 shared tracks 643 iterations against 754
            (Catalunya 21 against 176, Nuerburgring 14 against 90; Shanghai 67
            against 38, SaoPaulo 36 against 15), ``handling_track`` +0.017 s from
            IPOPT's lap against +0.071 s.  The path is sensitive to it: 30 and 300
            took 826 and 832 iterations, and left ``handling_track`` at +0.055 s
            and +0.071 s (``docs/HISTORY.md``, stop 25).
        penalty_warm: the same for a warm start (``lam_g0`` given).  Its weights
            follow the plan's multipliers from the first iteration (11-13 on the
            Berlin replans); 10 is what every replan measurement was made with.
        penalty_max: cap of the l1 weights.  Where the rows can be met the weights
            stay far below it (measured: 11-13 on the Berlin replans, about 150 on
            the cold ds = 6 m example); they reach it where rows cannot be met.
            Measured on a 500 m Berlin window whose pinned exit cannot be
            reached after a wet patch: the weights grew x1.75 per iteration from 1e3,
            and at 1e9 each QP took PIQP 400 iterations (1.1 s, ``inaccurate``), so
            the solve took 94 s to end ``infeasible``; with the cap at 1e6 it took
            4.6 s (with ``INFEASIBLE_STALL_ITER`` 15 instead of 30).
        min_eig: floor of the clipped eigenvalues of the reduced Hessian blocks.
        convexify: ``augmented`` (exact reduced Hessian plus rho*J_A'J_A of the active
            rows and bounds, neighbour-coupled P; superlinear near the solution) or
            ``clip`` (each block's eigenvalues clipped on its own: linear, rate ~0.8
            on a replan); see :mod:`seqlap.sqp.linearise`.
        rho: first augmentation weight of ``augmented`` (grown up to x100 until the
            QP Hessian is positive definite).
        soc_max: second-order corrections tried on a rejected step, each from the
            last trial point (a second one was measured to be needed in the cold
            ds = 6 m solve, where the l1 penalty is ~150 and one correction left a
            violation of 9e-5 that the merit rejected).
        penalty_decrease: let the l1 weight come down (halving) when it is more than
            4x what the multipliers need.
        penalty_per_row: one l1 weight per kind of row (per row of the stage, the same
            on every interval) instead of one for all rows; see :meth:`SQPSolver._penalty`.
            On by default.  Measured before ``damp_local_step`` existed: the
            replans that restore feasibility after a large friction drop converge
            far sooner (Berlin oil spot from the cold plan:
            34 iterations and 26 s against 147 and 154 s; its 500 m window
            ``optimal`` in 62 against ``max_iterations`` at 150).  Of the 50 random
            updates of ``benchmarks/random_updates.py``, 41 took as many iterations,
            4 fewer (55 -> 17 the most) and 5 more (52 -> 67 the most); wet apex /
            rain onset took 6 / 8 against 6 / 7.  Cold solves are mixed: example 26
            against 35, Budapest 45 against 102, Berlin 86 against 73, Austin 126
            against 105.
        max_violation_f_step: largest row violation (NLP units; or the current
            one, if larger) at which a step that the merit rejects is still taken
            for its objective decrease (a filter-like rule against the trust
            region's crawl near a solution; 0 switches it off); see
            :meth:`SQPSolver._objective_step`.  1e-2 against 1e-3, measured: the
            cold Berlin solve 59 iterations against 86 (the same lap); of the 50
            random updates of ``benchmarks/random_updates.py`` two took 18 and 17
            iterations against 32 and 30, the others as many; the three Berlin
            scenarios, the example and ``handling_track`` (106 against 99) the
            same laps.
        damp_local_step: scale the condensed local step (the Newton step on the
            collocation and load-transfer rows, which the radius does not bound) to
            the trust region, consistently in the QP's model; see
            :meth:`SQPSolver._local_share`.  Measured against the undamped step:
            the same iterations and laps where the local step stays inside the
            radius (Berlin cold, wet apex, rain onset); the cold example at
            ds = 20 m ``optimal`` in 90 iterations where every trial point had
            overshot and the solve failed after 16; the oil-spot replan 20
            iterations (11 s) against 34 (22 s), to a lap 0.33 s lower;
            ``handling_track`` ``optimal`` in 99 iterations, to a lap 0.071 s above
            IPOPT's, where it stopped at 150 (+0.036 s).  The bound grows beyond
            the radius after steps that it cut went well (``LOCAL_GROW_AFTER``).
        lagrangian_step: take a step that the merit and the objective rule reject
            when the Lagrangian with the QP's multipliers falls as predicted
            (:meth:`SQPSolver._lagrangian_step`, noted ``l-step``).  Measured
            against it off, the same laps everywhere: global friction scales
            (mu x 0.9) from a cold plan, Sepang ``double_track_no_transfer`` 44
            iterations against 90, Sakhir ``single_track`` 48 against 121; cold
            double-track solves Berlin 40 against 59, Nuerburgring 107 against
            140, Catalunya 183 against 211, Shanghai 133 against 218,
            ``handling_track`` 96 both; the Berlin scenarios (6, 8, 21), the 50
            random updates and the torque-vectoring replans of stop 18 the same
            iterations.
        blas_threads: BLAS threads (numpy's and scipy's OpenBLAS) while the solve runs
            (``threadpoolctl``; None leaves them as they are).  The limit holds for
            the whole process during the solve, and the setting before it is put
            back after.  1 against OpenBLAS's default (one per core), side by side
            in one process on the Berlin scenarios through the window first (stop
            31): on a quiet 2-core machine 0.94x, 0.98x and 1.03x the time (wet
            apex, oil spot, rain onset: noise); with a numpy job on the other
            core 0.83x, 1.02x and 0.82x.  The numpy work of a linearisation is
            small batched operations, which a second thread slows down when the
            other core is busy (measured with a job there: the batched solve of
            776 15 x 15 systems 6.2 ms against 8.0 ms, a dot product of 18,000
            elements 15 us against 34 us).
        release_bounds: near feasibility (rows violated by at most
            ``NEAR_VIOLATION``), when the QP's step leaves a bound at which the
            augmentation held a variable (rho on its diagonal), solve the QP again
            without that term; see :meth:`SQPSolver._without_released_bounds`.
            Measured against it off, side by side (stop 31): Budapest's 30 random
            updates (``benchmarks/random_updates.py --seed 11``) 70 full-lap
            iterations against 93 (16 -> 3, 17 -> 10, 7 -> 4), the same laps and
            windows; Berlin's 50 updates 78 and 239 on the windows against 79
            and 242, the same laps; the 23 shared tracks cold 511 against 514,
            the same laps.  Far from feasibility too, the windows' iterations
            were mixed (Berlin: 248 against 242; one window 24 against 10).
        max_violation_l_step: largest row violation (NLP units) at the trial point
            of an l-step; the iterate itself must be within
            ``max_violation_f_step``.  The Lagrangian carries the rows'
            second-order term, and the next linearisation restores their
            violation, so the trial point may be further out than an f-step's.
            0.1 against 1e-2 (stop 29), measured: the 23 shared tracks cold 514
            iterations against 652, the same laps (``handling_track`` 60 against
            139, Berlin 27 against 42, Shanghai 49 against 67); a Berlin friction
            increase (every mu x 1.12, from the cold plan at mu = 1) 27 against
            46; ``tum_racecar``'s Berlin rain onset and oil spot 20 and 56 against
            28 and 74.
        active_set: solve each QP first on the last QP's active set (one sparse
            LDL', verified; :mod:`seqlap.sqp.active_set`), the back end only when
            that guess does not verify within a few active-set rounds.
        local_qp: with ``active_set``, a QP whose remembered set does not verify is
            first solved on the stretches where the set is wrong, the rest of the
            lap condensed out (:mod:`seqlap.sqp.local_qp`), before the back end
            gets the whole QP.  Not with ``qp="cvxpy"``: each local QP has a new
            pattern, and cvxpy would compile a new problem for every one.
        qp_settings: options passed to the QP back end.
        callback: called with each iteration's log record (a dict).
    """

    qp: str = "piqp"
    qp_rescue: str | None = "clarabel"
    max_iter: int = 300
    max_time_s: float | None = None
    tol_primal: float = 1e-6
    tol_dual: float = 1e-6
    tol_compl: float = 1e-6
    acceptable_primal: float = 1e-5
    acceptable_dual: float = 1e-4
    acceptable_compl: float = 1e-4
    radius_init: float = 1.0
    radius_warm: float = 0.25
    radius_max: float = 10.0
    radius_min: float = 1e-9
    eta: float = 1e-4
    penalty_init: float = 100.0
    penalty_warm: float = 10.0
    penalty_max: float = 1e6
    min_eig: float = 1e-6
    convexify: str = "augmented"
    rho: float = 100.0
    soc_max: int = 2
    penalty_decrease: bool = True
    penalty_per_row: bool = True
    active_set: bool = True
    local_qp: bool = True
    max_violation_f_step: float = 1e-2
    damp_local_step: bool = True
    lagrangian_step: bool = True
    release_bounds: bool = True
    blas_threads: int | None = 1
    max_violation_l_step: float = 0.1
    qp_settings: dict[str, Any] = field(default_factory=dict)
    callback: Callable[[dict[str, Any]], None] | None = None


@dataclass(frozen=True)
class SQPResult:
    """Outcome of one SQP solve.

    Attributes:
        status: ``optimal``, ``acceptable``, ``max_iterations``, ``infeasible``, ``failed``.
        w: (n_w,) scaled primal point (the last accepted iterate).
        lam_g: (n_g,) row multipliers in the NLP's row order.
        objective: f(w) [s] (lap time plus regularisation).
        iterations: outer iterations; qp_iterations: the back end's, summed.
        solve_time_s: wall time.
        kkt: final residuals (``primal``, ``dual``, ``compl``).
        history: one dict per iteration (the iteration log).
        timings: seconds per phase, summed over iterations: ``derivatives``,
            ``condense`` (with the convexification), ``qp`` (every QP, second-order
            corrections included) and ``merit`` (trial points and the corrections'
            assembly, without their QP solves).
        qp_layer: with ``active_set``, how this solve's QPs were solved: ``warm``
            (the remembered active set verified at once), ``rounds`` (after
            active-set rounds), ``local`` (by a QP on the stretches where the
            remembered set was wrong, :mod:`seqlap.sqp.local_qp`), ``inner`` (the
            back end was called on the whole QP), ``polished``
            (the back end's solution made exact on its active set), ``careful``
            (the rounds' retreats to one change per interval); with ``qp_rescue``,
            ``rescued`` (QPs handed to the rescue back end); with PIQP, ``refined``
            (QPs it solved once more with iterative refinement, see
            :class:`seqlap.sqp.backends.PIQPBackend`).
    """

    status: str
    w: np.ndarray
    lam_g: np.ndarray
    objective: float
    iterations: int
    qp_iterations: int
    solve_time_s: float
    kkt: dict[str, float]
    history: list[dict[str, Any]]
    timings: dict[str, float]
    qp_layer: dict[str, int] = field(default_factory=dict)


class SQPSolver:
    """The SQP on one NLP: derivative functions, QP pattern and back end built once."""

    def __init__(self, nlp: CollocationNLP, options: SQPOptions | None = None):
        self.nlp = nlp
        self.options = options or SQPOptions()
        t0 = time.perf_counter()
        n = nlp.n_intervals
        loc_v = nlp.local_vars
        a_v = np.setdiff1d(np.arange(nlp.n_blk), loc_v)
        # regularisation in reduced variables
        a_idx = (np.arange(n)[:, None] * nlp.n_blk + a_v[None, :]).ravel()
        self.a_idx = a_idx
        l_idx = (np.arange(n)[:, None] * nlp.n_blk + loc_v[None, :]).ravel()
        self.l_idx = l_idx
        Q = nlp.Q.tocsc()
        if Q[l_idx][:, :].nnz:
            raise SeqlapError("regularisation must not act on local variables")
        self.Q_aa = Q[a_idx][:, a_idx].tocsc()
        self.lin = Linearizer(
            nlp,
            min_eig=self.options.min_eig,
            convexify=self.options.convexify,
            Q_aa=self.Q_aa,
            rho=self.options.rho,
        )
        lin = self.lin
        if not np.array_equal(lin.a_v, a_v):
            raise SeqlapError("reduced variables differ between solver and linearizer")
        self.structure = QPStructure(
            n,
            lin.na,
            lin.n_o,
            lin.lo_o,
            lin.hi_o,
            lin.J_next_o,
            lin.next_cols_in_a,
            self.Q_aa,
            coupled=self.options.convexify == "augmented",
        )
        settings = {**QP_DEFAULTS.get(self.options.qp, {}), **self.options.qp_settings}
        self.backend = make_backend(self.options.qp, settings)
        rescue = self.options.qp_rescue
        if rescue is not None and rescue != self.options.qp:
            self.backend = RescuedQP(
                self.backend, make_backend(rescue, QP_DEFAULTS.get(rescue, {}))
            )
        if self.options.active_set:
            local = None
            if self.options.local_qp and self.options.qp != "cvxpy":
                # no PIQP refinement retry for a local QP: its result is verified on
                # the whole QP anyway, and a stalled one verified (measured: with the
                # retry a Spielberg torque-vectoring replan took 2.6 s against 0.86 s,
                # the same iterations)
                local_settings = settings
                if self.options.qp == "piqp":
                    local_settings = {REFINE: False, **settings}
                local = lambda: make_backend(self.options.qp, local_settings)  # noqa: E731
            self.backend = ActiveSetQP(self.backend, local=local)
        self._last_rho = 0.0
        self._blas = ThreadpoolController()
        self.build_time_s = time.perf_counter() - t0

    def rebind(self, nlp: CollocationNLP) -> None:
        """Solve ``nlp`` from now on, an NLP of this one's structure
        (:meth:`~seqlap.collocation.CollocationNLP.shares_structure`: a window of
        the same length elsewhere on the lap), keeping the derivative functions, the
        QP pattern and the back ends' symbolic factorisations; the QP layer's active
        set, which belongs to the old NLP's last solve, is dropped.

        Raises:
            SeqlapError: ``nlp`` has another structure.
        """
        if not self.nlp.shares_structure(nlp):
            raise SeqlapError("rebind: the NLP differs in more than its bounds and track")
        self.nlp = self.lin.nlp = nlp
        self.forget_active_set()

    def forget_active_set(self) -> None:
        """Drop the active set the QP layer keeps from the last QP of the last solve.

        Consecutive solves share it on purpose (a replan's first QP starts from the
        previous plan's active set); a benchmark that repeats one solve calls this, or
        solves the previous problem again, so that a repeat does not start from the
        answer of the run before."""
        if isinstance(self.backend, ActiveSetQP):
            self.backend.forget()

    # ---- helpers ---------------------------------------------------------------------
    def _layer_stats(self) -> dict[str, int]:
        """The QP layers' counters so far: those of every layer down the chain of
        back ends (active-set layer, rescue, PIQP's refinement retries)."""
        stats: dict[str, int] = {}
        layer = self.backend
        while layer is not None:
            stats.update(getattr(layer, "stats", {}))
            layer = getattr(layer, "inner", None) or getattr(layer, "first", None)
        return stats

    def _values_at(self, w: np.ndarray, P: np.ndarray) -> tuple[float, np.ndarray]:
        """Objective and rows (N, n_gs) at w."""
        nlp = self.nlp
        dt, g = self.lin.ev.values(nlp.blocks(w), P)
        return float(np.sum(dt) + 0.5 * w @ (nlp.Q @ w)), g

    def _stage_multipliers(self, lam_local: np.ndarray, lam_o: np.ndarray) -> np.ndarray:
        """(N, n_gs) multipliers of every row of each interval from the local rows'
        (N, n_local) and the other rows' (N, n_o)."""
        lam = np.zeros((self.nlp.n_intervals, self.nlp.n_g_stage))
        lam[:, self.lin.loc_r] = lam_local
        lam[:, self.lin.oth_r] = lam_o
        return lam

    def _kkt(self, lin, w: np.ndarray, lam_o: np.ndarray) -> dict[str, float]:
        """Primal, dual and complementarity residuals at w (IPOPT-style scaling)."""
        nlp = self.nlp
        n, ngs = nlp.n_intervals, nlp.n_g_stage
        lam = self._stage_multipliers(lin.lam_local, lam_o)
        r = lin.grad_lag.ravel()
        # bound multipliers lam_x = -r, attributed to the bound their sign points to
        lbw, ubw = nlp.lbw, nlp.ubw
        lam_x = -r
        need_lo = lam_x < 0.0
        dist_b = np.where(need_lo, w - lbw, ubw - w)
        # a residual is a bound multiplier where its bound is finite and near enough
        # that the complementarity error |r|*dist is below the dual error |r|; a tiny
        # residual on a variable far from a finite bound is a dual error, not a huge
        # complementarity (measured: 1e-8 against a bound 1e20 away reported 1e12)
        bound_ok = (
            np.where(need_lo, np.isfinite(lbw), np.isfinite(ubw)) & (np.abs(dist_b) <= 1.0)
        ) | (r == 0.0)
        dual = np.where(bound_ok, 0.0, np.abs(r))
        compl_b = np.where(bound_ok, np.abs(lam_x) * np.minimum(np.abs(dist_b), 1e20), 0.0)
        lam_x = np.where(bound_ok, lam_x, 0.0)
        lo, hi = nlp.lbg.reshape(n, ngs), nlp.ubg.reshape(n, ngs)
        g = lin.g
        dist_hi = np.where(np.isfinite(hi), hi - g, np.inf)
        dist_lo = np.where(np.isfinite(lo), g - lo, np.inf)
        eq = lo == hi
        compl_rows = np.where(
            eq,
            0.0,
            np.where(
                lam > 0,
                lam * np.where(np.isfinite(hi), np.abs(dist_hi), 0.0),
                -lam * np.where(np.isfinite(lo), np.abs(dist_lo), 0.0),
            ),
        )
        # multipliers of the wrong sign for a one-sided row are dual infeasibility
        wrong = np.where(~np.isfinite(hi) & (lam > 0), lam, 0.0) + np.where(
            ~np.isfinite(lo) & (lam < 0), -lam, 0.0
        )
        primal = float(np.max(lin.violation, initial=0.0))
        s_max = 100.0
        n_tot = lam.size + lam_x.size
        s_d = max(s_max, (np.abs(lam).sum() + np.abs(lam_x).sum()) / n_tot) / s_max
        s_c = max(s_max, np.abs(lam_x).sum() / max(lam_x.size, 1)) / s_max
        return {
            "primal": primal,
            "dual": float(max(np.max(dual), np.max(wrong))) / s_d,
            "compl": float(max(np.max(compl_rows), np.max(compl_b))) / s_c,
        }

    # ---- the loop ---------------------------------------------------------------------
    def solve(
        self,
        params: np.ndarray,
        w0: np.ndarray,
        lam_g0: np.ndarray | None = None,
        *,
        max_time_s: float | None = None,
    ) -> SQPResult:
        """Solve for stage parameters ``params`` (N, n_p) from the scaled ``w0``.

        ``lam_g0`` (n_g,) warm-starts the multipliers (e.g. from a previous solve),
        and seeds the first QP's active set when the QP layer holds none
        (:meth:`seqlap.sqp.active_set.ActiveSetQP.seed`).  ``max_time_s`` [s]
        bounds this solve's wall time in place of ``options.max_time_s`` (what is
        left of a deadline that an earlier solve used part of).
        """
        if self.options.blas_threads is None:
            return self._solve(params, w0, lam_g0, max_time_s)
        with self._blas.limit(limits=self.options.blas_threads, user_api="blas"):
            return self._solve(params, w0, lam_g0, max_time_s)

    def _solve(self, params, w0, lam_g0, max_time_s) -> SQPResult:
        """:meth:`solve` within the BLAS thread limit."""
        opt = self.options
        time_limit_s = opt.max_time_s if max_time_s is None else float(max_time_s)
        nlp, lin_ = self.nlp, self.lin
        n, na, ngs = nlp.n_intervals, lin_.na, nlp.n_g_stage
        t_start = time.perf_counter()
        lin_.restart()
        layer0 = self._layer_stats()
        P = np.asarray(params, dtype=float)
        w = np.clip(np.asarray(w0, dtype=float).copy(), nlp.lbw, nlp.ubw)
        if lam_g0 is not None:
            lam_o = np.asarray(lam_g0, dtype=float).reshape(n, ngs)[:, lin_.oth_r].copy()
        else:
            lam_o = np.zeros((n, lin_.n_o))
        radius = opt.radius_init if lam_g0 is None else opt.radius_warm
        penalty = opt.penalty_init if lam_g0 is None else opt.penalty_warm
        nu_rows = np.full(ngs, float(penalty))  # l1 weight of each stage row
        history: list[dict[str, Any]] = []
        timings = {"derivatives": 0.0, "condense": 0.0, "qp": 0.0, "merit": 0.0}
        qp_iter_total = 0
        status = "max_iterations"
        z_warm = None
        y_warm = None
        if lam_g0 is not None and isinstance(self.backend, ActiveSetQP):
            self.backend.seed(lam_o.ravel())
        kkt = {"primal": np.inf, "dual": np.inf, "compl": np.inf}
        lin = None
        it = 0
        need_lin = True
        qp_failed = False
        rejected = False  # a step was rejected by the merit since the last accepted one
        stall: tuple[int, float] | None = None  # (iteration, violation): infeasible_crawl
        near: tuple[int, float, float] | None = None  # (iteration, error, f): _acceptable_stall
        stalled = False
        boosts, nu_floor = 0, 0.0  # l1 weight raised where the merit stalled infeasible
        local_step = 0.0  # max |e| of the condensed local step (not bounded by the radius)
        # the damped local step's bound (at least the radius) and the accepted steps
        # in a row that it bounded with a ratio above LOCAL_GROW_RATIO
        local_bound, good_damped = 0.0, 0
        steady = 0  # accepted steps in a row at the radius with a ratio in [0.25, 0.5]
        for it in range(opt.max_iter + 1):
            if need_lin:
                lin = lin_.evaluate(w, P, lam_o)
                timings["derivatives"] += lin.timings["jacobian"] + lin.timings["hessian"]
                timings["condense"] += lin.timings["local"] + lin.timings["condense"]
                kkt = self._kkt(lin, w, lam_o)
                self._last_rho = lin.rho
                viol0 = lin.violation  # (N, n_gs) at the iterate
                local_step = float(np.max(np.abs(lin.e), initial=0.0))
            if _within(kkt, opt.tol_primal, opt.tol_dual, opt.tol_compl):
                status = "optimal"
                break
            near = self._acceptable_stall(kkt, lin.f, it, near)
            if near is not None and it - near[0] >= ACCEPTABLE_STALL_ITER:
                break  # ends acceptable (_final_status)
            if it == opt.max_iter or (
                time_limit_s is not None and time.perf_counter() - t_start >= time_limit_s
            ):
                break
            # ---- QP
            nu_rows = np.maximum(self._penalty(nu_rows, lam_o, lin.lam_local), nu_floor)
            nu_o = nu_rows[lin_.oth_r]
            wa = w[self.a_idx]
            lb = np.maximum(nlp.lbw[self.a_idx] - wa, -radius)
            ub = np.minimum(nlp.ubw[self.a_idx] - wa, radius)
            local_bound = max(local_bound, radius)
            g_o, q_lin, q_exact, de0, local_rest = self._local_share(
                lin, local_bound, nu_rows, viol0, local_step
            )
            q = q_lin.ravel() + (self.Q_aa @ wa)
            qp = self.structure.build(lin.H, q, lin.J_o, g_o, lb, ub, nu_o, lin.C)
            res = self.backend.solve(qp, z_warm, y_warm)
            qp_iter_total += res.iterations
            timings["qp"] += res.time_s
            H_qp, released = lin.H, 0
            if res.status in ("solved", "inaccurate") and opt.release_bounds:
                again = self._without_released_bounds(lin, res)
                if again is not None:
                    H_r, n_r = again
                    qp_r = self.structure.build(H_r, q, lin.J_o, g_o, lb, ub, nu_o, lin.C)
                    res_r = self.backend.solve(qp_r, res.z, res.y)
                    qp_iter_total += res_r.iterations
                    timings["qp"] += res_r.time_s
                    if res_r.status in ("solved", "inaccurate"):
                        # the record shows both solves
                        its, t_qp = res.iterations + res_r.iterations, res.time_s + res_r.time_s
                        qp, res = qp_r, replace(res_r, iterations=its, time_s=t_qp)
                        H_qp, released = H_r, n_r
            if res.status not in ("solved", "inaccurate"):
                record = self._record(it, lin.f, kkt, 0.0, radius, res, 0.0, "qp-" + res.status)
                history.append(record)
                self._emit(record)
                radius *= 0.25
                local_bound, good_damped = radius, 0
                need_lin = False
                z_warm = y_warm = None
                if radius < opt.radius_min:
                    if not rejected:
                        qp_failed = True  # the back end failed, not the NLP's feasibility
                        break
                    # the merit had collapsed the radius before the back end gave up
                    # (measured: PIQP on a window whose pinned exit cannot be reached)
                    floor = self._boost(boosts, nu_rows, kkt)
                    if floor is None:
                        break
                    boosts, nu_floor, radius = boosts + 1, floor, opt.radius_init
                continue
            t_m = time.perf_counter()
            d = res.z[: self.structure.n_d]
            dm = d.reshape(n, na)
            quad = float(q @ d + 0.5 * d @ sym_matvec(qp.P, res.z)[: self.structure.n_d])
            # weighted violations: sum over rows of their l1 weight times the violation
            pen0 = float(np.sum(viol0 @ nu_rows))
            r_lin = qp.A[:, : self.structure.n_d] @ d
            viol_lin_rows = np.maximum(qp.l - r_lin, 0.0) + np.maximum(r_lin - qp.u, 0.0)
            pen_lin = float(np.sum(viol_lin_rows.reshape(n, -1) @ nu_o)) + local_rest
            pred = -quad + (pen0 - pen_lin)
            pred_f = -quad
            if lin.H_exact is not None:
                # the augmentation credits 0.5*rho*(|r_A|^2 - |J_A d + r_A|^2) to the
                # model; predict with the exact (unaugmented) quadratic instead
                quad_x = float(
                    (q_exact.ravel() + self.Q_aa @ wa) @ d
                    + 0.5 * np.einsum("ka,kab,kb->", dm, lin.H_exact, dm)
                    + 0.5 * d @ (self.Q_aa @ d)
                )
                pred_x = -quad_x + (pen0 - pen_lin)
                pred_f = -quad_x
                if pred_x > 0.0:
                    pred = pred_x
            w_trial = self._step(w, dm, lin, de0)
            f_t, g_t = self._values_at(w_trial, P)
            phi0 = lin.f + pen0
            phi_t = f_t + float(np.sum(row_violation(self.nlp, g_t) @ nu_rows))
            ared = phi0 - phi_t
            ratio = ared / pred if pred > 0 else (1.0 if ared >= 0 else -1.0)
            step_inf = float(np.max(np.abs(d), initial=0.0))
            note = ""
            if ratio < opt.eta and np.isfinite(phi_t):
                # second-order corrections: the rows at the last trial point, same model;
                # the local rows (condensed out) get theirs in the local step (de),
                # which moves the other rows through J_oc
                d_j, g_j = dm, g_t
                de = np.zeros_like(lin.e) if de0 is None else de0
                z_j, y_j = res.z, res.y
                for k_soc in range(opt.soc_max):
                    de_new = de + lin_.local_correction(lin, g_j)
                    g_soc = g_j[:, lin_.oth_r] - np.einsum("koa,ka->ko", lin.J_o, d_j)
                    g_soc -= _next_term(lin_.J_next_o, lin_.next_cols_in_a, d_j)
                    g_soc += np.einsum("kol,kl->ko", lin.J_oc, de_new - de)
                    de = de_new
                    q2 = q
                    if lin.aug is not None:
                        q2 = lin_.augmented_gradient(lin, g_soc, q_exact).ravel() + (self.Q_aa @ wa)
                    qp2 = self.structure.build(H_qp, q2, lin.J_o, g_soc, lb, ub, nu_o, lin.C)
                    res2 = self.backend.solve(qp2, z_j, y_j)
                    qp_iter_total += res2.iterations
                    timings["qp"] += res2.time_s
                    t_m += res2.time_s  # counted as QP time, not as merit time
                    if res2.status not in ("solved", "inaccurate"):
                        break
                    d_j = res2.z[: self.structure.n_d].reshape(n, na)
                    z_j, y_j = res2.z, res2.y
                    w_soc = self._step(w, d_j, lin, de)
                    f_s, g_j = self._values_at(w_soc, P)
                    phi_s = f_s + float(np.sum(row_violation(self.nlp, g_j) @ nu_rows))
                    ratio_s = (phi0 - phi_s) / pred if pred > 0 else -1.0
                    if ratio_s >= opt.eta:
                        w_trial, ratio, res, phi_t = w_soc, ratio_s, res2, phi_s
                        note = "soc" if k_soc == 0 else f"soc{k_soc + 1}"
                        break
            timings["merit"] += time.perf_counter() - t_m
            accepted = ratio >= opt.eta and np.isfinite(phi_t)
            if not accepted and self._objective_step(lin.f, f_t, g_t, pred_f, kkt):
                # nearly feasible, the objective falls as predicted: accept although
                # the l1 merit rose (see SQPOptions.max_violation_f_step); w_trial is
                # still the first trial point (a correction replaces it only when taken)
                accepted, note = True, "f-step"
            elif not accepted and self._lagrangian_step(lin, res.y, f_t, g_t, pred_f, kkt):
                accepted, note = True, "l-step"
            record = self._record(it, lin.f, kkt, step_inf, radius, res, ratio, note)
            record["penalty"] = float(nu_rows.max())
            record["pred"], record["ared"] = pred, ared
            # rows the QP left violated (elastic): the linearisation is infeasible there
            record["elastic"] = int(np.count_nonzero(viol_lin_rows > ELASTIC_TOL))
            record["local_step"] = local_step
            record["local_bound"] = local_bound  # what the local step was damped to
            record["released"] = released
            record["accepted"] = bool(accepted)
            history.append(record)
            self._emit(record)
            rejected = not accepted
            # a cold solve counts a crawl at the l1 cap only (a slow one below it may
            # still converge: MexicoCity at ds 12 m is `optimal` after 107
            # iterations, and ended `infeasible` after 114 when counted), a warm one
            # below it too (it may have been led astray; the planner starts again)
            at_cap = float(nu_rows.max()) >= opt.penalty_max
            stall, crawled = infeasible_crawl(
                stall,
                it,
                kkt["primal"],
                record["elastic"] if (at_cap or lam_g0 is not None) else 0,
                opt.acceptable_primal,
            )
            if crawled:
                # the solve ends: at the cap, or warm (see INFEASIBLE_STALL_ITER)
                stalled = True
                break
            if accepted:
                w = w_trial
                lam_o = res.y.reshape(n, lin_.n_o)
                z_warm, y_warm = res.z, res.y
                need_lin = True
                damped = opt.damp_local_step and local_step > local_bound
                good_damped = (
                    good_damped + 1 if damped and note == "" and ratio > LOCAL_GROW_RATIO else 0
                )
                if good_damped >= LOCAL_GROW_AFTER:
                    local_bound *= 2.0
                radius_before = radius
                radius, steady = next_radius(
                    radius, step_inf, ratio, note in ("f-step", "l-step"), steady,
                    opt.radius_min, opt.radius_max,
                )  # fmt: skip
                if radius < radius_before:  # a poor step: the bound falls with the radius
                    local_bound, good_damped = radius, 0
            else:
                steady = 0
                radius = 0.25 * max(step_inf, opt.radius_min)
                local_bound, good_damped = radius, 0
                need_lin = False
                if radius < opt.radius_min or step_inf < 1e-14:
                    floor = self._boost(boosts, nu_rows, kkt)
                    if floor is None:
                        break
                    boosts, nu_floor, radius = boosts + 1, floor, opt.radius_init
        else:  # pragma: no cover - loop always breaks
            pass
        if status != "optimal":
            status = self._final_status(kkt, radius, qp_failed, local_step, stalled=stalled)
        lam_g = np.zeros((n, ngs))
        if lin is not None:
            lam_g[:, lin_.loc_r] = lin.lam_local
        lam_g[:, lin_.oth_r] = lam_o
        return SQPResult(
            status=status,
            w=w,
            lam_g=lam_g.ravel(),
            objective=float(lin.f) if lin is not None else np.nan,
            iterations=it,
            qp_iterations=qp_iter_total,
            solve_time_s=time.perf_counter() - t_start,
            kkt=kkt,
            history=history,
            timings=timings,
            qp_layer={k: v - layer0[k] for k, v in self._layer_stats().items()},
        )

    def _without_released_bounds(self, lin, res) -> tuple[np.ndarray, int] | None:
        """The QP Hessian (N, na, na) without the augmentation of the variables that
        it held at a bound (rho on their diagonal, ``lin.aug``) and that the QP's
        solution ``res`` moves off that bound, and how many those are; None when
        there are none, when the Hessian would not stay positive definite, or when
        the iterate violates rows by more than ``NEAR_VIOLATION``.

        Once the QP leaves such a bound, rho*d on the variable's diagonal is a
        proximal term against the gradient, and holds the step back.  Found on
        Budapest (``benchmarks/random_updates.py --seed 11``, its second update,
        the full lap after the window first): a track-edge contact of the line had
        to move 8 intervals earlier; each QP released the contact point by 4e-5
        only (rho = 100 against a gradient of 4e-3), the next point back took the
        contact, and the full lap took 16 iterations of about 1e-3, the dual error
        travelling back one interval per iteration.  Solved again without the
        term, 3 iterations, the same lap.
        """
        if lin.aug is None or float(np.max(lin.violation, initial=0.0)) > NEAR_VIOLATION:
            return None
        at_b = lin.aug[4]
        d = res.z[: self.structure.n_d].reshape(at_b.shape)
        released = at_b & (np.abs(d) > RELEASED_STEP)
        if not released.any():
            return None
        H = lin.H.copy()
        k, a = np.nonzero(released)
        H[k, a, a] -= lin.rho
        if not self.lin._positive_definite(H, lin.C):
            return None
        return H, int(k.size)

    def _local_share(self, lin, bound: float, nu_rows: np.ndarray, viol0: np.ndarray, e_max: float):
        """The QP's data for a local step damped to ``bound`` (the trust radius, or
        more after steps that it bounded went well: ``LOCAL_GROW_AFTER``).

        The condensed local step e (the Newton step on the collocation and
        load-transfer rows) is not bounded by the radius; with
        ``damp_local_step`` it is scaled by a = min(1, bound / max|e|), and the
        model follows: the other rows' values g_o and the gradient (its part
        linear in e) take a*e, and the local rows keep (1 - a) of their violation,
        which the predicted reduction counts.  ``viol0`` (N, n_gs) are the rows'
        violations at the iterate, ``e_max`` = max|e|.  Returns (g_o, q, q_exact, de0,
        local_rest): de0 the change of the local step (None when a = 1) and
        local_rest the l1-weighted violation the local rows keep.
        """
        q_exact = lin.q_exact if lin.q_exact is not None else lin.q
        if not self.options.damp_local_step or e_max <= bound:
            return lin.g_o, lin.q, q_exact, None, 0.0
        cut = 1.0 - bound / e_max  # the share of e left out
        g_o = lin.g_o - cut * np.einsum("kol,kl->ko", lin.J_oc, lin.e)
        q_exact = q_exact - cut * lin.q_e
        q = self.lin.augmented_gradient(lin, g_o, q_exact) if lin.aug is not None else q_exact
        loc = self.lin.loc_r
        rest = cut * float(np.sum(viol0[:, loc] @ nu_rows[loc]))
        return g_o, q, q_exact, -cut * lin.e, rest

    def _penalty(self, nu: np.ndarray, lam_o: np.ndarray, lam_local: np.ndarray) -> np.ndarray:
        """l1 weights (n_gs,) of the stage rows: above twice the largest multiplier
        (of that row on any interval with ``penalty_per_row``, else of any row); with
        ``penalty_decrease`` halved while they exceed four times that.

        Why per row: one weight for all rows leaves the collocation rows of the yaw
        rate, whose multipliers are ~1e-3 to 0.2, at the weight cont_v's (~5) needs
        (32 in the crawl of the cold handling_track solve), and their second-order
        errors at each trial point outweigh the objective's decrease many times over.

        Multipliers of rows the last QP left elastic sit at the old weight (a slack's
        dual is nu - |y| >= 0); they say nothing about the true multiplier and are
        left out, else the weight would double at every iteration while a row stays
        unsatisfiable inside the trust region, and the merit would end up measuring
        feasibility alone.  A kind of row with an elastic row gets at least the weight
        the largest multiplier of all rows asks for.
        """
        lin_ = self.lin
        nu_o = nu[lin_.oth_r]
        lam_abs = np.abs(lam_o)
        elastic = lam_abs >= 0.9 * nu_o
        lam_rows = np.zeros_like(nu)
        lam_rows[lin_.oth_r] = np.max(np.where(elastic, 0.0, lam_abs), axis=0, initial=0.0)
        lam_rows[lin_.loc_r] = np.max(np.abs(lam_local), axis=0, initial=0.0)
        target = 2.0 * lam_rows + 1.0
        overall = float(np.max(target))
        if not self.options.penalty_per_row:
            target = np.full_like(nu, overall)
        else:
            has_elastic = np.zeros(nu.shape, dtype=bool)
            has_elastic[lin_.oth_r] = elastic.any(axis=0)
            target = np.where(has_elastic, np.maximum(target, overall), target)
        grown = np.minimum(np.maximum(nu, target), self.options.penalty_max)
        if self.options.penalty_decrease:
            # halve towards the multipliers: a weight left large by early estimates
            # makes the merit measure feasibility only (cold ds = 6 m: 150 against
            # multipliers of 5) and rejects good steps on second-order violations
            return np.where(target < 0.25 * nu, np.maximum(target, 0.5 * nu), grown)
        return grown

    def _objective_step(self, f0: float, f_t: float, g_t: np.ndarray, pred_f: float, kkt) -> bool:
        """Whether a step the merit rejected is taken for its objective decrease.

        Near a solution the l1 merit sums the second-order violation of every
        row of the lap (measured on the cold Berlin solve: 1e-4 from the yaw
        collocation rows for a step of 2e-3, against a predicted decrease of 4e-5),
        so it rejects steps that a filter would take and the trust region crawls.
        Such a step is taken when the model predicts an objective decrease, the
        objective falls by at least eta of it, and no row or bound is violated by
        more than ``max_violation_f_step`` or the current largest violation,
        whichever is larger (the step may not make the worst row worse): the next
        linearisation restores feasibility to second order.  Measured: the cold
        Berlin solve went from ``max_iterations`` at 100 to ``optimal`` in 73.
        """
        opt = self.options
        if opt.max_violation_f_step <= 0.0 or not (pred_f > 0.0 and np.isfinite(f_t)):
            return False
        if f_t > f0 - opt.eta * pred_f:
            return False
        viol_t = float(np.max(row_violation(self.nlp, g_t), initial=0.0))
        return viol_t <= max(opt.max_violation_f_step, kkt["primal"])

    def _lagrangian_step(
        self, lin, y_o: np.ndarray, f_t: float, g_t: np.ndarray, pred_f: float, kkt
    ) -> bool:
        """Whether a step that the merit and :meth:`_objective_step` reject is taken
        because the Lagrangian, with the QP's multipliers, falls as predicted.

        Along the constraints' tangent the l1 merit sees their second-order
        violation at the full weight nu, while its effect on the objective is
        lam'c, which the model's Lagrangian Hessian already predicts: near a
        feasible point with a small objective decrease the merit rejects good
        steps (the Maratos effect), the second-order corrections rescue only short
        ones, and the trust region crawls.  L = f + lam'(g - bound) with the QP's
        multipliers (and the local rows' from stationarity) carries that
        second-order term with the right sign.  Taken near a feasible point only:
        when no row is violated by more than ``max_violation_f_step`` at the
        iterate and ``max_violation_l_step`` at the trial point, and L falls by at
        least eta of the model's decrease.  (Far from feasibility the QP's
        multipliers do not make L a merit: on the cold example at ds = 20 m without
        the damped local step, l-steps at violations of about 1 turned a ``failed``
        solve into an ``infeasible`` one.)
        """
        opt = self.options
        if (
            not opt.lagrangian_step
            or kkt["primal"] > opt.max_violation_f_step
            or not (pred_f > 0.0 and np.isfinite(f_t))
        ):
            return False
        nlp, lin_ = self.nlp, self.lin
        n, ngs = nlp.n_intervals, nlp.n_g_stage
        lam_o = np.asarray(y_o).reshape(n, lin_.n_o)
        # the regularisation acts on the reduced variables only: grad_l is grad_dt's
        grad_l = lin.grad_dt[:, lin_.loc_v]
        lam = self._stage_multipliers(local_multipliers(grad_l, lin.J_cc, lin.J_oc, lam_o), lam_o)
        lo, hi = nlp.lbg.reshape(n, ngs), nlp.ubg.reshape(n, ngs)
        bound = np.where(lam > 0.0, hi, lo)
        use = np.isfinite(bound) & (lam != 0.0)
        bound = np.where(use, bound, 0.0)

        def term(g: np.ndarray) -> float:
            return float(np.sum(np.where(use, lam * (g - bound), 0.0)))

        c0 = term(lin.g)
        pred_l = pred_f + c0
        if not pred_l > 0.0 or (lin.f + c0) - (f_t + term(g_t)) < opt.eta * pred_l:
            return False
        return float(np.max(row_violation(self.nlp, g_t), initial=0.0)) <= opt.max_violation_l_step

    def _boost(self, boosts: int, nu_rows: np.ndarray, kkt: dict[str, float]) -> float | None:
        """The raised floor of the l1 weights when the trust region has collapsed at
        an infeasible point, or None when the solve is to end there.

        Such a point minimises f + nu*violation for this nu, which is not yet
        evidence that the rows cannot be met: the violation is weighed ten times
        more (at most ``PENALTY_BOOSTS`` times) and the radius reset.
        """
        opt = self.options
        if boosts < PENALTY_BOOSTS and kkt["primal"] > opt.acceptable_primal:
            return min(10.0 * float(nu_rows.max()), opt.penalty_max)
        return None

    def _acceptable_stall(
        self, kkt: dict[str, float], f: float, it: int, near: tuple[int, float, float] | None
    ) -> tuple[int, float, float] | None:
        """(iteration, error, objective) since which the KKT errors are within the
        ``acceptable_*`` levels without the error (the largest of the three over its
        tolerance) falling to ACCEPTABLE_PROGRESS of its value then, or the
        objective ``f`` by ACCEPTABLE_F_PROGRESS (relative) below it (None: not
        within the levels)."""
        opt = self.options
        if not _within(kkt, opt.acceptable_primal, opt.acceptable_dual, opt.acceptable_compl):
            return None
        err = max(
            kkt["primal"] / opt.tol_primal, kkt["dual"] / opt.tol_dual, kkt["compl"] / opt.tol_compl
        )
        if (
            near is None
            or err < ACCEPTABLE_PROGRESS * near[1]
            or f < near[2] - ACCEPTABLE_F_PROGRESS * max(1.0, abs(near[2]))
        ):
            return (it, err, f)
        return near

    def _final_status(
        self,
        kkt: dict[str, float],
        radius: float,
        qp_failed: bool,
        local_step: float,
        *,
        stalled: bool = False,
    ) -> str:
        """Status of a solve that did not reach ``optimal``: ``acceptable`` within the
        looser tolerances; ``failed`` when the QP back end kept failing until the
        trust region collapsed (that says nothing about the NLP: the elastic QP is
        always feasible); ``infeasible`` when the merit could not be reduced any more
        at a point that violates the rows (a minimiser of the l1 merit that is not
        feasible), or when ``stalled``: with the linearised rows unmet, the
        violation fell by less than 10 % in ``INFEASIBLE_STALL_ITER`` iterations
        (``INFEASIBLE_PROGRESS``) with the l1 weights at their cap, or in a warm
        solve at any weight; else ``max_iterations``.

        ``local_step`` is the largest entry of the condensed local step (the Newton
        step on the collocation and load-transfer rows), which the trust region does
        not bound.  When it is not negligible the trial points did not approach the
        iterate as the radius collapsed, so the collapse is a failure of the step,
        not evidence of infeasibility: ``failed`` (measured: the cold example at
        ds = 20 m, collocation rows violated by 4.7, every trial point 4.6e4 above
        the merit down to a radius of 2e-9).
        """
        opt = self.options
        if _within(kkt, opt.acceptable_primal, opt.acceptable_dual, opt.acceptable_compl):
            return "acceptable"
        if qp_failed:
            return "failed"
        if stalled and kkt["primal"] > opt.acceptable_primal:
            return "infeasible"
        if radius < opt.radius_min:
            if kkt["primal"] > opt.acceptable_primal and local_step <= LOCAL_STEP_NEGLIGIBLE:
                return "infeasible"
            return "failed"
        return "max_iterations"

    def _step(self, w: np.ndarray, dm: np.ndarray, lin, de: np.ndarray | None = None) -> np.ndarray:
        """w + full step: reduced part dm (N, na), local part e (+ de) + E dm."""
        nlp = self.nlp
        Y = nlp.blocks(w).copy()
        Y[:, self.lin.a_v] += dm
        e = lin.e if de is None else lin.e + de
        Y[:, self.lin.loc_v] += e + np.einsum("kla,ka->kl", lin.E, dm)
        return np.clip(Y.ravel(), nlp.lbw, nlp.ubw)

    def _record(self, it, f, kkt, step, radius, res, ratio, note) -> dict[str, Any]:
        return {
            "iter": it,
            "objective": f,
            "inf_pr": kkt["primal"],
            "inf_du": kkt["dual"],
            "compl": kkt["compl"],
            "step": step,
            "radius": radius,
            "qp_iter": res.iterations,
            "qp_time_s": res.time_s,
            "qp_status": res.status,
            "ratio": ratio,
            "note": note,
            "rho": self._last_rho,
        }

    def _emit(self, record: dict[str, Any]) -> None:
        if self.options.callback is not None:
            self.options.callback(record)
        log.debug("sqp %s", record)


def _within(kkt: dict[str, float], primal: float, dual: float, compl: float) -> bool:
    """Whether the KKT errors ``kkt`` (primal, dual, compl) are within these levels."""
    return kkt["primal"] <= primal and kkt["dual"] <= dual and kkt["compl"] <= compl


def infeasible_crawl(
    stall: tuple[int, float] | None,
    it: int,
    primal: float,
    elastic: int,
    acceptable_primal: float,
) -> tuple[tuple[int, float] | None, bool]:
    """Whether the solve crawls with rows it cannot meet: (new ``stall``, crawled).

    ``stall`` is (iteration, violation) where the count began, or None; ``primal``
    the violation at iteration ``it`` and ``elastic`` the rows its QP left violated.
    The count runs while the QP leaves rows elastic and the violation is above
    ``acceptable_primal``; it restarts whenever the violation falls to
    ``INFEASIBLE_PROGRESS`` of its value at the start.  ``crawled`` is True when
    ``INFEASIBLE_STALL_ITER`` iterations pass without that (the count then restarts).
    """
    if elastic == 0 or primal <= acceptable_primal:
        return None, False
    if stall is None or primal < INFEASIBLE_PROGRESS * stall[1]:
        return (it, primal), False
    if it - stall[0] >= INFEASIBLE_STALL_ITER:
        return None, True
    return stall, False


def next_radius(
    radius: float,
    step_inf: float,
    ratio: float,
    f_step: bool,
    steady: int,
    radius_min: float,
    radius_max: float,
) -> tuple[float, int]:
    """Trust radius after an accepted step, and the new count of ``steady`` steps.

    ``step_inf`` is the step's infinity norm, ``ratio`` its actual over predicted
    merit reduction, ``f_step`` whether it was taken for its objective or Lagrangian
    decrease (:meth:`SQPSolver._objective_step`, :meth:`SQPSolver._lagrangian_step`).
    A step at the radius doubles it when its ratio is above 0.5 (or it is such a
    step); below 0.25 the radius becomes half the step.  In between the radius
    stays, unless this is the ``STEADY_GROW``-th such step at the radius in a row:
    then it doubles (see ``STEADY_GROW``).
    """
    at_radius = step_inf >= 0.99 * radius
    if f_step:
        return (min(2.0 * radius, radius_max) if at_radius else radius), 0
    steady = steady + 1 if (at_radius and 0.25 <= ratio <= 0.5) else 0
    if (ratio > 0.5 and at_radius) or steady >= STEADY_GROW:
        return min(2.0 * radius, radius_max), 0
    if ratio < 0.25:
        return max(0.5 * step_inf, radius_min), steady
    return radius, steady


def _next_term(J_next: np.ndarray, next_cols: np.ndarray, dm: np.ndarray) -> np.ndarray:
    """Contribution of the next interval's step to each interval's rows (N, n_o)."""
    return np.roll(dm, -1, axis=0)[:, next_cols] @ J_next.T
