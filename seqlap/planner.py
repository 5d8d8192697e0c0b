"""The Planner: what a vehicle's planning stack keeps between friction updates.

``Planner`` builds the NLP and the solver state once (derivative functions, QP
pattern and back end, or IPOPT's ``nlpsol``).  :meth:`Planner.solve` plans from
scratch; :meth:`Planner.replan` takes a new friction map (or patches on the current
one), refits the per-wheel coefficients, changes the NLP's parameters and
warm-starts from the last solution.

Threading: one Planner may be called from a background thread.  Its methods take
an internal lock, so concurrent calls run one after the other.  The returned
:class:`~seqlap.solution.Solution` objects are immutable and may be shared freely
between threads; a Planner itself should be owned by one planning thread.
"""

from __future__ import annotations

import dataclasses
import difflib
import logging
import numbers
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from seqlap.collocation import build_nlp
from seqlap.errors import InputError
from seqlap.friction import FrictionBasis, FrictionMap
from seqlap.guess import initial_guess
from seqlap.model import MODELS, build_model
from seqlap.solution import Solution, make_solution
from seqlap.track import Track
from seqlap.vehicle import Vehicle, load_vehicle

log = logging.getLogger(__name__)

#: Statuses of a converged solve (a plan that later replans may warm-start from).
CONVERGED = ("optimal", "acceptable")
#: SQP statuses after which a warm full-lap replan is solved once more from the
#: initial guess (see :class:`Planner`, ``fallback``).  Measured on generated circuit
#: 19 (``benchmarks/synthetic_circuits.py``, its fourth update, a 25 m circle of
#: mu 0.36 on the line): from the plan the SQP drove into a spin in the patch
#: (slip angle 0.49 rad, speed down to 6.5 m/s) with one rear Kamm row 0.13 over
#: its limit, a point of least violation, and ended ``infeasible`` after 35
#: iterations (stop 29; 67 at stop 28); from the guess it is ``optimal`` in 24, 0.14 s
#: above a cold IPOPT solve.  ``max_iterations`` is not among them: it is also how a
#: solve ends at the caller's ``max_time_s``, which a second solve would overrun.
RETRY_COLD = ("infeasible", "failed")
#: Smallest violation of the new rows by the plan (NLP units, on the intervals whose
#: friction changed) for which a warm full-lap replan solves the window around the
#: change first (``Planner(window_first=True)``).  Every friction change breaks the
#: plan's rows a little (the lateral tyre force scales with mu, and the fit's
#: Gaussians reach beyond a patch), and a plan within this (an f-step's iterate cap,
#: ``SQPOptions.max_violation_f_step``) is a start the full lap finishes in a step
#: or two.  Measured on the 50 random Berlin circles of
#: ``benchmarks/random_updates.py``: the plans broke the new rows by 7e-4 to 0.86;
#: the seven updates below 1e-2 took the full lap 1-2 iterations from the plan
#: (0.09-0.19 s), and the window first 0.10-0.57 s; above it the window first was
#: the faster in 39 of 43 (e.g. 0.70 s against 1.79 s, 0.86 s against 2.28 s).
WINDOW_FIRST_MIN_VIOLATION = 1e-2
#: A window whose line slides, its largest side slip |beta| above both SLIP_FACTOR
#: times the plan's and SLIP_MIN_RAD, is solved again from the initial guess inside
#: it (its ends pinned, :meth:`Planner._sqp_retrying`); if that one slides too, it is
#: not used: solved first, it is not the full lap's start (the full lap starts from
#: the plan itself); as an automatic window (``replan(..., window="auto")``) it gives
#: way to the full lap from the plan.
#: Found on Sochi (``random_updates.py --seed 5``, update 18, a circle of mu 0.50 in
#: a chicane): the window took the patch in a slide (beta 0.36 rad, counter-steer
#: 0.28 rad; the plan's largest slip 0.13 rad), a line 0.44 s slower than the one
#: the full lap from the plan finds (beta 0.13 rad), and the full lap from the
#: window's plan stayed near it.  With automatic windows that update took 0.71 s to
#: 170.040 s before the rule and 5.1 s to 169.599 s with it (the rule fired on no
#: other of Sochi's 30 updates, nor on any of Berlin's 50); since the retry from the
#: guess (stop 34), 2.8 s to the same lap, by the window.  The retry was found on
#: Berlin with ``tum_racecar`` (``random_updates.py --vehicle tum_racecar --seed
#: 11``, update 3, a circle of mu 0.63): the window slid (0.34 rad, the plan 0.10
#: rad) and so did the full lap from the plan, to a lap 0.55 s above the cold SQP's;
#: from the guess the window kept 0.10 rad, and the full lap from it ended 0.41 s
#: faster (87.016 s against 87.422 s) in 5.8 s against 8.6 s.  The same sign of a
#: poor local optimum: the warm start led into a spin on generated circuit 19 (0.49
#: rad, see RETRY_COLD), and the cold SQP solve of Berlin's oil spot ends
#: ``infeasible`` in a slide (0.76 rad; the replans' lines 0.12 rad).
SLIP_FACTOR = 2.0
SLIP_MIN_RAD = 0.2
#: NLP solvers by name: the SQP of :mod:`seqlap.sqp` and the IPOPT reference.
SOLVERS = ("sqp", "ipopt")
#: QP back ends of the SQP by name.
QP_BACKENDS = ("osqp", "clarabel", "piqp", "cvxpy")
DEFAULT_SOLVER = "sqp"
DEFAULT_QP = "piqp"
#: Window solvers a planner keeps (the most recently used), one per window length
#: (in intervals): each holds its derivative functions and its QP solvers'
#: factorisations, and serves every window of that length, wherever on the lap
#: (:meth:`seqlap.sqp.solver.SQPSolver.rebind`), since a car replans windows at
#: ever new places.  The window NLPs themselves are kept by place (``WINDOWS_KEPT``).
WINDOW_SOLVERS_KEPT = 8
WINDOWS_KEPT = 32
#: Row violation (in the NLP's row units) above which a plan outside a window no
#: longer counts as feasible under a new friction map: the SQP's default
#: ``tol_primal``, and the issue's bound on a solution's violation.
PRIMAL_TOL = 1e-6
#: Largest row violation (in the NLP's row units) of a plan adopted with the map it
#: was solved with (``Planner.adopt(..., friction=...)``): the SQP's default
#: ``acceptable_primal``, which an optimal or acceptable plan on that map meets.
ADOPT_MAX_VIOLATION = 1e-5


@dataclass(frozen=True)
class _NotRun:
    """The result of a solve that was not run because the NLP is certainly infeasible."""

    status: str = "infeasible"
    iterations: int = 0


_NOT_RUN = _NotRun()


@dataclass(frozen=True)
class _InTurn:
    """The status and summed iterations of several windows solved in turn, for the
    Solution of the lap they were stitched into."""

    status: str
    iterations: int


@dataclass
class _Stitched:
    """A window's solver result ``res`` (or ``_NOT_RUN``) and the lap stitched from
    it: primal ``w`` (n_w,), multipliers ``lam_g`` (n_g,), the Solution's ``stats``
    so far and the window's solve time [s].  Made into a Solution only where it is
    returned (a window first is only the full lap's start: on Berlin a Solution's
    evaluation of the lap costs about 20 ms)."""

    res: Any
    w: np.ndarray
    lam_g: np.ndarray
    stats: dict[str, Any]
    solve_time_s: float

    @property
    def status(self) -> str:
        return self.res.status


def _ended_badly(res: Any) -> str | None:
    """Why a warm full-lap SQP result is solved again from the guess: it ended in
    ``RETRY_COLD``; else None."""
    return f"it ended {res.status}" if res.status in RETRY_COLD else None


def _window_astray(res: Any, slides: str | None) -> str | None:
    """Why a warm SQP window result is solved again from the guess inside it (its
    ends still pinned), ``slides`` being :meth:`Planner._slides` of its line: it
    ended ``failed``, or its line slides (``infeasible`` or converged).  A window
    that ends ``infeasible`` without a slide is not: its pinned ends are what the
    full lap does not have, and the guess keeps them.  Measured (stop 34, the
    window from the plan): Shanghai's 20th random circle and generated circuit 19's
    fourth ended ``infeasible`` in a spin (0.46 and 0.49 rad, the plans' 0.11 rad),
    and the guess solved them; ``tum_racecar``'s 25th random circle on Berlin and
    its oil spot ended ``infeasible`` at 0.17 and 0.20 rad (the plans' 0.09-0.10
    rad), an end out of reach (on the first, with the exit 300 m later the window
    was ``optimal``), and from the guess ``infeasible`` again (23 and 58 more
    iterations, 9.0 s on the oil spot)."""
    if res.status == "failed":
        return "it ended failed"
    if res.status == "infeasible" and slides is not None:
        return f"it ended infeasible; {slides}"
    return slides if res.status in CONVERGED else None


def _sqp_stats(res: Any) -> dict[str, Any]:
    """The Solution ``stats`` of an SQP result: KKT errors, QP iterations, per-phase
    timings, the iteration log and the active-set layer's counts."""
    return {
        "kkt": res.kkt,
        "qp_iterations": res.qp_iterations,
        "timings": res.timings,
        "history": res.history,
        "qp_layer": res.qp_layer,
    }


def _as_friction(friction: FrictionMap | float | None) -> FrictionMap:
    if friction is None:
        return FrictionMap.constant(1.0)
    if isinstance(friction, FrictionMap):
        return friction
    if isinstance(friction, numbers.Real) and not isinstance(friction, bool):
        if not np.isfinite(friction) or friction < 0:
            raise InputError(f"friction coefficient mu = {friction} is invalid: give a value >= 0")
        return FrictionMap.constant(float(friction))
    raise InputError(
        f"friction: expected a FrictionMap or a constant mu, got {type(friction).__name__}"
    )


def _check_solver_options(solver: str, options: Any) -> dict[str, Any]:
    """``solver_options`` as a dict, checked before anything is built: SQP options
    must be fields of :class:`seqlap.sqp.solver.SQPOptions`, IPOPT options are tried
    on a one-variable problem (IPOPT refuses unknown names and wrong types)."""
    if options is None:
        return {}
    if not isinstance(options, Mapping):
        raise InputError(
            f"solver_options: expected a dict of option names and values, got "
            f"{type(options).__name__}"
        )
    options = dict(options)
    if solver == "sqp":
        from seqlap.sqp.solver import SQPOptions

        names = [f.name for f in dataclasses.fields(SQPOptions)]
        for key in options:
            if key == "qp":
                raise InputError(
                    f"solver_options: give the QP back end as Planner(..., qp={options[key]!r}), "
                    "not in solver_options"
                )
            if key not in names:
                close = difflib.get_close_matches(str(key), names, n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                raise InputError(
                    f"solver_options: unknown SQP option {key!r}{hint}; the options are the "
                    "fields of seqlap.sqp.solver.SQPOptions"
                )
        return options
    import casadi as ca

    x = ca.MX.sym("x")
    try:
        ca.nlpsol(
            "seqlap_option_check", "ipopt", {"x": x, "f": x**2},
            {"ipopt": options, "print_time": False},
        )  # fmt: skip
    except RuntimeError as exc:
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        why = lines[-1].split(": ", 1)[-1] if lines else str(exc)
        raise InputError(
            f"solver_options for IPOPT: {why}; see IPOPT's option list "
            "(https://coin-or.github.io/Ipopt/OPTIONS.html)"
        ) from None
    return options


def _window_argument(window: Any) -> tuple[float, float] | str | None:
    """``replan``'s ``window``: None, ``"auto"`` or ``(s_start_m, length_m)`` as floats."""
    if window is None:
        return None
    if isinstance(window, str):
        if window != "auto":
            raise InputError(f"window={window!r}: give (s_start_m, length_m) or 'auto'")
        return window
    try:
        values = [v for v in window if isinstance(v, numbers.Real) and not isinstance(v, bool)]
        ok = len(values) == len(window) == 2
    except TypeError:  # not a sequence
        ok = False
    if not ok:
        raise InputError(
            f"window={window!r}: give (s_start_m, length_m), two numbers in metres, or 'auto'"
        )
    return float(values[0]), float(values[1])


def track_for_vehicle(
    path: str | Path | None, vehicle: Vehicle, ds: float | None = None, ds_name: str = "ds"
) -> Track:
    """The track CSV at ``path`` (the built-in example when None) prepared for
    ``vehicle``: on the grid step ``ds`` [m], else the vehicle's ``[discretisation]``
    ds, else 3 m; a CSV's centre line smoothed by the vehicle's ``[discretisation]``
    smoothing [m^2] when it has one (the example keeps its own).  An error in
    preparing the track says which of those came from the vehicle; ``ds_name`` is
    how the caller names ds in that message (``--ds`` on the command line)."""
    if ds is not None and not ds > 0:
        raise InputError(f"{ds_name} {ds}: the grid step must be a positive number of metres")
    disc = vehicle.discretisation
    from_vehicle = ds is None and disc is not None
    if from_vehicle:
        ds = disc.ds_m
    ds_m = 3.0 if ds is None else float(ds)
    try:
        if path is None:
            return Track.example(ds_m=ds_m)
        smoothing = disc.smoothing if disc is not None else None
        return Track.from_csv(path, ds_m=ds_m, smoothing=smoothing)
    except InputError as exc:
        if disc is None or (path is None and not from_vehicle):
            raise
        taken = [f"ds = {ds_m:g} m"] if from_vehicle else []
        if path is not None:
            taken.append(f"smoothing = {disc.smoothing:g} m^2")
        both = len(taken) == 2
        note = (
            f"{' and '.join(taken)} {'are' if both else 'is'} the vehicle {vehicle.name!r}'s "
            f"[discretisation]; change {'them' if both else 'it'} there"
        ) + (f" or pass {ds_name}" if from_vehicle else "")
        raise InputError(f"{exc} ({note})") from None


class Planner:
    """Time-optimal lap planner for one track, vehicle and model.

    Args:
        track: a prepared :class:`~seqlap.track.Track` or the path of a track CSV.
        vehicle: a :class:`~seqlap.vehicle.Vehicle`, a preset name or a TOML path.
        friction: a :class:`~seqlap.friction.FrictionMap` or a constant mu (default 1).
        model: vehicle-model variant (see :data:`seqlap.model.MODELS`).
        ds: grid step [m] when ``track`` is a path (default: the vehicle's
            ``[discretisation]`` ds, else 3.0; see :func:`track_for_vehicle`).
        solver: ``sqp`` (default) or ``ipopt`` (the reference).
        qp: QP back end of the SQP (``piqp``, the default, ``clarabel``, ``osqp``, ``cvxpy``).
        tyres: ``extended`` or ``simple``.
        basis: friction-fit basis (Gaussian by default, paper eq. 15).
        solver_options: options for the solver (``SQPOptions`` fields or IPOPT options).
        tyre_friction: ``reference`` (the paper: mu along the reference line in the
            tyre force) or ``wheel`` (the per-wheel fit at the car's offset); see
            :func:`seqlap.collocation.build_nlp`.
        fallback: with ``solver="sqp"``, a full-lap solve or replan that the SQP
            does not bring to ``optimal`` or ``acceptable`` is solved again by
            IPOPT from the same start (warm when the start plan has IPOPT's bound
            multipliers), built on first use.  The solution then says
            ``solver="ipopt"``, its ``solve_time_s`` counts both solvers, and
            ``stats["fallback_from"]`` holds the SQP's status, iterations and time.
            Windowed replans have no fallback: their status is the SQP's.  Before
            that, with or without ``fallback``, a warm full-lap replan that the SQP
            ends ``infeasible`` or ``failed`` (``RETRY_COLD``) is solved once more
            by the SQP from the initial guess; ``stats["warm_attempt"]`` then holds
            the warm solve's status, iterations and time, and ``solve_time_s``
            counts both.  So is an SQP window (given, automatic or the window
            first) that ends ``failed``, or whose line slides (``SLIP_FACTOR``;
            converged or ``infeasible``: see :func:`_window_astray`), from the
            initial guess inside it, its ends still pinned to the
            plan (:meth:`seqlap.window.Window.start_inside`): measured on
            Shanghai's 20th random circle (``benchmarks/random_updates.py --seed
            7``) and generated circuit 19's fourth, where the plan led the window
            into a spin, 9.6 s against 80 s and 4.9 s against 13.3 s (the window,
            the warm full lap and the full lap from the guess before), to laps
            0.038 s above and 0.039 s below those (``docs/HISTORY.md``, stop 33).
        window_first: with ``solver="sqp"``, a warm full-lap replan after a local
            update that the plan no longer meets (its rows on the changed intervals
            broken by more than ``WINDOW_FIRST_MIN_VIOLATION``) first replans the
            automatic window around the change (as ``replan(..., window="auto")``)
            and then the full lap from the stitched plan: the window restores
            feasibility where the change is, and the full lap only has to carry
            the change's effect along the lap.  ``stats["window_first"]`` then
            holds the window, its status, iterations and time (counted in
            ``solve_time_s``; the solution's ``iterations`` are the full lap's).
            A window that does not converge leaves the full lap to start from the
            plan.  Changes far apart get a window each
            (:func:`seqlap.window.windows_around`), solved in turn, each from
            the lap with the ones before it stitched in; ``stats["window_first"]``
            then sums their iterations and times and lists them in ``windows``.
            With ``max_time_s`` in ``solver_options`` the windows and the
            full lap share it: the full lap gets what the windows left.  Measured
            on 50 random Berlin circles in a row (``benchmarks/random_updates.py``):
            see the README's *Results* and ``docs/HISTORY.md`` (stop 30).
    """

    def __init__(
        self,
        track: Track | str | Path,
        vehicle: Vehicle | str | Path = "devbot",
        friction: FrictionMap | float | None = None,
        *,
        model: str = "double_track",
        ds: float | None = None,
        solver: str = DEFAULT_SOLVER,
        qp: str = DEFAULT_QP,
        tyres: str = "extended",
        basis: FrictionBasis | None = None,
        solver_options: dict[str, Any] | None = None,
        tyre_friction: str = "reference",
        fallback: bool = True,
        window_first: bool = True,
    ):
        if solver not in SOLVERS:
            raise InputError(f"unknown solver {solver!r}: choose one of {', '.join(SOLVERS)}")
        if model not in MODELS:
            raise InputError(f"unknown model {model!r}: choose one of {', '.join(MODELS)}")
        if solver == "sqp" and qp not in QP_BACKENDS:
            raise InputError(f"unknown QP back end {qp!r}: choose one of {', '.join(QP_BACKENDS)}")
        if basis is not None and not isinstance(basis, FrictionBasis):
            raise InputError(
                f"basis: expected a FrictionBasis (e.g. FrictionBasis(kind='linear')), got "
                f"{type(basis).__name__}"
            )
        if ds is not None:
            if not isinstance(ds, numbers.Real) or isinstance(ds, bool):
                raise InputError(f"ds = {ds!r}: give the grid step as a number of metres")
            ds = float(ds)
        solver_options = _check_solver_options(solver, solver_options)
        t0 = time.perf_counter()
        self.vehicle = vehicle if isinstance(vehicle, Vehicle) else load_vehicle(vehicle)
        if isinstance(track, Track):
            if ds is not None and abs(ds - track.ds_m) > 0.05 * ds:
                raise InputError(
                    f"ds = {ds} m differs from the prepared track's {track.ds_m:.3f} m: "
                    "pass the track's path, or prepare the Track with that ds"
                )
            self.track = track
        elif isinstance(track, (str, Path)):
            self.track = track_for_vehicle(track, self.vehicle, ds, ds_name="ds")
        else:
            raise InputError(
                f"track must be a Track or the path of a track CSV, got {type(track).__name__}"
                " (the built-in circuit is Track.example())"
            )
        self.solver_name = solver
        self.fallback = bool(fallback) and solver == "sqp"
        self.window_first = bool(window_first)
        self._fallback_solver: Any = None
        self.qp_name = qp if solver == "sqp" else None
        self.basis = basis or FrictionBasis()
        self.model = build_model(self.vehicle, model, tyres)
        self.nlp = build_nlp(
            self.track, self.model, self.basis.kind, self.basis.n_coeffs, tyre_friction
        )
        self._options = dict(solver_options or {})
        self._windows: OrderedDict[tuple[int, int], Any] = OrderedDict()  # (k0, m): Window
        self._window_solvers: OrderedDict[int, Any] = OrderedDict()  # m: solver
        self._solver = self._make_solver(self.nlp, compiled=True)
        self.build_time_s = time.perf_counter() - t0
        self.friction = _as_friction(friction)
        self._params = self._fit(self.friction)[0]
        self._last: Solution | None = None
        self._last_params: np.ndarray | None = None  # (N, n_p) the plan was made with
        self._ipopt_duals = False  # the plan's multipliers are IPOPT's (see _accept)
        self._lock = threading.Lock()

    # ---- public API ------------------------------------------------------------------
    @property
    def last(self) -> Solution | None:
        """The plan the next replan starts from: the latest optimal or acceptable
        solution (None before the first solve)."""
        return self._last

    def _accept(self, friction: FrictionMap, params: np.ndarray, sol: Solution) -> None:
        """The map is the new one whatever happened; the plan only if it converged
        (a failed replan must not become the next warm start).  The plan keeps
        IPOPT's multipliers (``_ipopt_duals``) when IPOPT made it, and when the SQP
        took no step from such a plan or replanned a window of it (the rest of the
        lap is the plan's)."""
        self.friction, self._params = friction, params
        if sol.status in CONVERGED or self._last is None:
            window = sol.stats.get("window") or {}
            stitched = bool(window) and "full_lap" not in window
            self._ipopt_duals = sol.solver != "sqp" or (
                self._ipopt_duals and (sol.iterations == 0 or stitched)
            )
            self._last, self._last_params = sol, params

    def solve(self) -> Solution:
        """Plan from scratch (initial guess from the track) with the current friction."""
        with self._lock:
            w0 = initial_guess(self.nlp, self._params)
            sol = self._run(self._params, w0, None, fit_time_s=0.0, t_start=time.perf_counter())
            self._accept(self.friction, self._params, sol)
            return sol

    def adopt(self, solution: Solution, *, friction: FrictionMap | float | None = None) -> None:
        """Make ``solution`` the current plan that the next replan warm-starts from.

        For instance a plan solved by another Planner on the same track, vehicle,
        model and grid: a cold IPOPT solve handed to an SQP replanner, or a cold
        check of the current map solved on another core, taken when its lap is
        faster (*Known limits* 7 in the README).

        Args:
            solution: the plan.
            friction: the map (or constant mu) ``solution`` was solved with, when
                known.  It becomes this planner's map, and later replans treat the
                plan as their own: windows and the window first work from it.  The
                plan must meet that map's rows (within ``ADOPT_MAX_VIOLATION``).
                None: the friction stays this planner's own and the plan's is taken
                as unknown, so the next replan is of the full lap (and a window
                checks the whole lap outside it).

        Raises:
            InputError: the solution does not belong to this planner's NLP, or it
                violates the rows of the ``friction`` given.
        """
        if not isinstance(solution, Solution):
            raise InputError(f"adopt() takes a Solution, got {type(solution).__name__}")
        if solution.w.shape != (self.nlp.n_w,) or solution.model != self.model.name:
            raise InputError(
                f"the solution ({solution.track_name}, {solution.model}, "
                f"{solution.w.size} variables) does not fit this planner's NLP "
                f"({self.track.name}, {self.model.name}, {self.nlp.n_w} variables)"
            )
        with self._lock:
            known = None
            if friction is not None:
                new_map = _as_friction(friction)
                params = self._fit(new_map)[0]
                viol = self.nlp.interval_violation(solution.w, params)
                k = int(np.argmax(viol))
                if viol[k] > ADOPT_MAX_VIOLATION:
                    raise InputError(
                        f"adopt(friction=...): the solution violates that map's rows by "
                        f"{viol[k]:.2g} at s = {self.nlp.s_m[k]:.1f} m, so it was not "
                        "solved on it: pass the map it was solved with, or none"
                    )
                self.friction, self._params, known = new_map, params, params
            self._last, self._last_params = solution, known
            self._ipopt_duals = solution.solver != "sqp"
            # the QP layers' active sets belong to the plans they were solved on: the
            # next replan's first QP guesses its set from the adopted multipliers
            for solver in (self._solver, *self._window_solvers.values()):
                forget = getattr(solver, "forget_active_set", None)
                if forget is not None:
                    forget()

    def replan(
        self,
        friction: FrictionMap | float | Sequence[Any] | None = None,
        *,
        cold: bool = False,
        window: tuple[float, float] | str | None = None,
    ) -> Solution:
        """Replan after a friction update.

        Args:
            friction: the new map, a constant mu, or a sequence of patches applied on
                top of the current map (``CirclePatch``, ``PolygonPatch``,
                ``ScalePatch``).  None keeps the current map.
            cold: solve from scratch instead of warm-starting (a check that the warm
                start did not stop in a worse local optimum).
            window: ``(s_start_m, length_m)``: re-optimise only that stretch, with
                entry and exit pinned to the current plan (see
                :mod:`seqlap.window`), and return the stitched lap.  Needs a
                previous solution; the window's solver is built on first use and
                kept for later replans of the same stretch (the solvers of the
                ``WINDOW_SOLVERS_KEPT`` most recently used stretches are kept).
                An update that reaches beyond the window, where the kept plan then
                violates the new friction's rows, gives an ``infeasible`` solution
                at once (no solver run) whose ``stats["reason"]`` says where.
                ``"auto"``: the planner places the window around the intervals
                whose fitted friction differs from the plan's
                (:func:`seqlap.window.window_around`: from 150 m before them to
                at least 300 m after, at least 500 m long, its ends moved to
                where the plan has slack, :func:`seqlap.window.plan_slack`), a
                window around each group of them where they lie far apart
                (:func:`seqlap.window.windows_around`; solved one after the
                other, each from the lap with the ones before it stitched in;
                ``stats["window"]["windows"]`` then lists them, the
                solution's ``iterations`` are their sum, and its solver stats
                (``history``, ``kkt``) the last window's), and replans the full
                lap instead when nothing changed, when a window would cover
                more than half the lap or the windows together more than
                ``seqlap.window.AUTO_TOTAL_SHARE`` of it, when the plan was
                adopted (its friction unknown), when a window's replan does not
                converge (``infeasible``: a pinned end cannot be met), or when a window's
                line slides (its largest side slip above ``SLIP_FACTOR`` times
                the plan's and ``SLIP_MIN_RAD``: a poor local optimum, see
                ``SLIP_FACTOR``).  ``stats["window"]`` then says what was done,
                and for the window that was not used,
                ``stats["window"]["attempt"]`` its status, iterations, time and
                reason (``solve_time_s`` counts every window solved).

        Returns:
            The new solution; ``stats`` holds ``fit_time_s`` and the total time from
            the call to the solution in ``total_time_s``.
        """
        with self._lock:
            t_start = time.perf_counter()
            if friction is None:
                new_map = self.friction
            elif isinstance(friction, (list, tuple)):
                new_map = self.friction.patched(tuple(friction))
            else:
                new_map = _as_friction(friction)
            window = _window_argument(window)
            if window is not None and (self._last is None or cold):
                # refused before the fit: a refused call leaves the planner as it was
                raise InputError(
                    "a windowed replan starts from the current plan: call solve() first, "
                    "and do not combine window with cold"
                )
            if isinstance(window, tuple):
                from seqlap.window import window_span

                window_span(self.nlp, *window)  # its InputError, before the fit
            params, fit_time = self._fit(new_map)
            if window is not None:
                if window == "auto":
                    sol = self._run_auto_window(params, fit_time_s=fit_time, t_start=t_start)
                else:
                    sol = self._run_window(params, window, fit_time_s=fit_time, t_start=t_start)
                self._accept(new_map, params, sol)
                return sol
            if cold or self._last is None:
                w0 = initial_guess(self.nlp, params)
                sol = self._run(params, w0, None, fit_time_s=fit_time, t_start=t_start)
            else:
                sol = self._run_warm(params, fit_time_s=fit_time, t_start=t_start)
            self._accept(new_map, params, sol)
            return sol

    # ---- internals ---------------------------------------------------------------------
    def _fit(self, friction: FrictionMap) -> tuple[np.ndarray, float]:
        t0 = time.perf_counter()
        params, self._fit_result = self.nlp.fit_friction(self.track, friction, self.basis)
        return params, time.perf_counter() - t0

    def _window_solver(self, window: tuple[float, float]):
        """The (Window, solver) of the window ``window`` (s_start_m, length_m).

        The window NLP is built on first use and kept by place (``WINDOWS_KEPT``);
        the solver by the window's length (``WINDOW_SOLVERS_KEPT``), built for the
        first window of that length and bound to the window at hand
        (``rebind``).  Measured on Berlin's 500 m wet-apex window: a new solver
        costs 25-40 ms to build and its first solve some more (symbolic
        factorisations, the QP back end's setup); see ``docs/HISTORY.md``, stop 36.
        """
        from seqlap.window import make_window, window_span

        s_start, length = (float(v) for v in window)
        key = window_span(self.nlp, s_start, length)
        win = _kept(
            self._windows, key, lambda: make_window(self.nlp, s_start, length), WINDOWS_KEPT
        )
        # a window is smaller and built on first use: IPOPT's JIT compile is not
        # worth its seconds there
        solver = _kept(
            self._window_solvers, win.m,
            lambda: self._make_solver(win.nlp, compiled=False), WINDOW_SOLVERS_KEPT,
        )  # fmt: skip
        if solver.nlp is not win.nlp:
            solver.rebind(win.nlp)
        return win, solver

    def _make_solver(self, nlp, *, compiled: bool) -> Any:
        """This planner's solver (SQP or IPOPT, with its options) on ``nlp``."""
        if self.solver_name == "sqp":
            from seqlap.sqp.solver import SQPOptions, SQPSolver

            return SQPSolver(nlp, SQPOptions(qp=self.qp_name, **self._options))
        from reference.ipopt import IpoptSolver

        return IpoptSolver(nlp, self._options, compiled=compiled)

    def _run_window(self, params, window, *, fit_time_s: float, t_start: float) -> Solution:
        """Solve one window from the last plan and stitch it into the lap."""
        st = self._stitched_window(params, window)
        st.stats["fit_time_s"] = fit_time_s
        return self._solution(
            params, st.w, st.res, st.lam_g, st.stats, self.solver_name, self.qp_name,
            st.solve_time_s, t_start,
        )  # fmt: skip

    def _stitched_window(
        self,
        params,
        window,
        *,
        after: _Stitched | None = None,
        outside: bool = True,
    ) -> _Stitched:
        """One window from the last plan, or from the lap ``after`` (the last plan
        with other windows stitched in), stitched into that lap; not solved (the
        lap kept, ``stats["reason"]`` says why) when a wheel has no grip somewhere
        or, with ``outside``, the update breaks the plan's rows outside the window
        (not checked for automatic windows, which hold every change)."""
        last = self._last
        base = last if after is None else after
        base_w, base_lam = base.w, base.lam_g
        reason = self._no_grip_reason(params)
        if reason is None:
            win, solver = self._window_solver(window)
            if outside:
                reason = self._outside_reason(win, params, last)
        if reason is not None:
            # the stitched lap keeps the gripless points, wherever they are
            log.info("infeasible: %s", reason)
            lam_g = np.zeros(self.nlp.n_g) if base_lam is None else base_lam
            return _Stitched(_NOT_RUN, base_w, lam_g, {"reason": reason}, 0.0)
        p_win = win.params(params)
        w0, lam0 = win.start(base_w, base_lam)
        if self.solver_name == "sqp":
            # the plan can lead the window into a spin or a slide as it can the full
            # lap: then once more from the initial guess inside it, its ends still
            # pinned (outside the window the line is the plan's, within its slip)
            res, solve_time_s, warm = self._sqp_retrying(
                solver, p_win, w0, lam0, "window",
                lambda: win.start_inside(base_w, initial_guess(self.nlp, params)),
                astray=lambda r: _window_astray(r, self._slides(r.w, last.beta_rad, win.nlp)),
            )  # fmt: skip
            stats: dict[str, Any] = _sqp_stats(res)
            if warm is not None:
                stats["warm_attempt"] = warm
        else:
            nb = self.nlp.n_blk
            lam_x_last = base.stats.get("lam_x")
            lam_x0 = None
            if lam0 is not None and lam_x_last is not None:
                lam_x_full = np.asarray(lam_x_last).reshape(self.nlp.n_intervals, nb)
                lam_x0 = lam_x_full[win.blocks].ravel()
            res = solver.solve(p_win, w0, lam0, lam_x0)
            solve_time_s = res.solve_time_s
            stats = {"return_status": res.return_status}
            lam_x_new = None
            if lam_x_last is not None:
                lam_x_new = np.asarray(lam_x_last).reshape(-1, nb).copy()
                lam_x_new[win.blocks[: win.m]] = np.asarray(res.lam_x).reshape(-1, nb)[: win.m]
                lam_x_new = lam_x_new.ravel()
            stats["lam_x"] = lam_x_new
        w, lam_g = win.stitch(base_w, base_lam, res.w, res.lam_g)
        stats["window"] = {"s_start_m": win.s_start_m, "length_m": win.length_m, "m": win.m}
        return _Stitched(res, w, lam_g, stats, solve_time_s)

    def _run_auto_window(self, params, *, fit_time_s: float, t_start: float) -> Solution:
        """``replan(..., window="auto")``: a window around each group of intervals
        whose friction parameters differ from the plan's, solved in turn, or the
        full lap (see :meth:`replan`)."""
        last = self._last
        spans, why = self._auto_spans(params)
        if spans is None:
            sol = self._run(params, last.w, last.lam_g, fit_time_s=fit_time_s, t_start=t_start)
            return replace(sol, stats={**sol.stats, "window": {"auto": True, "full_lap": why}})
        done, reports, window_time_s = self._windows_in_turn(params, spans, stop=True)
        bad = reports[-1]
        if bad["status"] not in CONVERGED or "reason" in bad:
            why = bad.get("reason") or f"the window ended {bad['status']}"
            log.info("%s; replanning the full lap", why)
            full = self._run(params, last.w, last.lam_g, fit_time_s=fit_time_s, t_start=t_start)
            info = {"auto": True, "full_lap": why, "attempt": bad}
            return replace(
                full,
                stats={**full.stats, "window": info},
                solve_time_s=full.solve_time_s + window_time_s,
            )
        if len(spans) == 1:
            res, info = done.res, {**done.stats["window"], "auto": True}
        else:
            summary = _windows_report(reports)
            res = _InTurn(summary["status"], summary["iterations"])
            info = {"auto": True, "windows": reports}
        stats = {**done.stats, "fit_time_s": fit_time_s, "window": info}
        return self._solution(
            params, done.w, res, done.lam_g, stats, self.solver_name, self.qp_name,
            window_time_s, t_start,
        )  # fmt: skip

    def _run_warm(self, params, *, fit_time_s: float, t_start: float) -> Solution:
        """A warm full-lap replan from the last plan, through the windows around the
        changes first where :meth:`_window_first_spans` places them (see
        ``window_first``): each from the lap with the windows before it stitched in;
        one that does not converge, or whose line slides, is left out."""
        last = self._last
        spans = self._window_first_spans(params)
        if spans is None:
            return self._run(params, last.w, last.lam_g, fit_time_s=fit_time_s, t_start=t_start)
        done, reports, window_time_s = self._windows_in_turn(params, spans, stop=False)
        start = last if done is None else done
        limit = self._solver.options.max_time_s
        full = self._run(
            params, start.w, start.lam_g, fit_time_s=fit_time_s, t_start=t_start,
            max_time_s=None if limit is None else max(0.0, limit - window_time_s),
        )  # fmt: skip
        return replace(
            full,
            stats={**full.stats, "window_first": _windows_report(reports)},
            solve_time_s=full.solve_time_s + window_time_s,
        )

    def _windows_in_turn(
        self, params, spans: list[tuple[float, float]], *, stop: bool
    ) -> tuple[_Stitched | None, list[dict[str, Any]], float]:
        """The windows ``spans`` solved one after the other, each from the lap with
        the ones before it stitched in.  A window that does not converge, or whose
        line slides (its report's ``reason`` says so), is left out, and with
        ``stop`` ends the turn.  Returns the lap with the windows that were kept
        stitched in (None: none was), every solved window's report
        (:func:`_window_report`) and their time [s]."""
        last = self._last
        done: _Stitched | None = None
        reports: list[dict[str, Any]] = []
        window_time_s = 0.0
        for span in spans:
            windowed = self._stitched_window(params, span, after=done, outside=False)
            window_time_s += windowed.solve_time_s
            if windowed.status in CONVERGED:
                slides = self._slides(windowed.w, last.beta_rad)
                if slides is not None:
                    log.info("%s; the plan is kept there", slides)
                    windowed.stats["reason"] = slides
            info = _window_report(
                span, windowed.status, windowed.res.iterations, windowed.solve_time_s,
                windowed.stats,
            )  # fmt: skip
            if "reason" in windowed.stats:
                info["reason"] = windowed.stats["reason"]
            reports.append(info)
            if windowed.status in CONVERGED and "reason" not in windowed.stats:
                done = windowed
            elif stop:
                break
        return done, reports, window_time_s

    def _slides(self, w: np.ndarray, beta_plan_rad: np.ndarray, nlp: Any = None) -> str | None:
        """Why the line ``w`` (of ``nlp``: a window's, else the lap's) is not a start
        for the full lap when its largest side slip exceeds the plan's
        (``beta_plan_rad`` (N,)) by SLIP_FACTOR and SLIP_MIN_RAD, else None."""
        beta = float(np.max(np.abs((nlp or self.nlp).unpack(w)["beta"])))
        beta_plan = float(np.max(np.abs(beta_plan_rad)))
        if beta <= max(SLIP_FACTOR * beta_plan, SLIP_MIN_RAD):
            return None
        return (
            f"the window's line slides (largest side slip {beta:.2f} rad against the "
            f"plan's {beta_plan:.2f} rad)"
        )

    def _window_first_spans(self, params: np.ndarray) -> list[tuple[float, float]] | None:
        """The windows [(s_start_m, length_m), ...] a warm full-lap replan solves
        first: :func:`seqlap.window.windows_around` (with the plan's slack at their
        ends) the runs of intervals whose friction changed in which the plan
        violates the new friction's rows somewhere (by more than
        ``WINDOW_FIRST_MIN_VIOLATION``); the other runs are left to the full lap,
        from a plan that is a good start there, and take no share of the lap.
        None (the full lap at once) without ``window_first``, with IPOPT, after
        :meth:`adopt` (the plan's friction is not known), when nothing changed,
        when the plan meets the new rows on every changed interval, when the
        windows would cover too much of the lap (``seqlap.window.AUTO_MAX_SHARE``
        each, ``AUTO_TOTAL_SHARE`` together), and when its multipliers are
        IPOPT's (see :meth:`_accept`).  Stitched next to the window's, IPOPT's
        interior-point multipliers misled the full lap: on Berlin (wet apex, from IPOPT's cold
        plan made the planner's own by a replan of no change) about 700 rows with
        multipliers of 1e-5 to 1e-4, up to 2.5e-4 from their bounds, counted as
        active for the augmentation (:mod:`seqlap.sqp.linearise`), seven steps in a
        row were rejected, and the full lap took 23 iterations (10 s) after the
        window, against 6 (0.9 s) from IPOPT's plan itself.  (Counting a row as
        active only where its distance to the bound is below its multiplier
        mended that case, 3 iterations, but sent the oil spot's replan from
        IPOPT's plan to a local optimum 0.67 s slower: not adopted.)"""
        from seqlap.window import run_masks

        if not self.window_first or self.solver_name != "sqp" or self._ipopt_duals:
            return None
        changed = self._changed_intervals(params)
        if changed is None or not changed.any():
            return None
        viol = self.nlp.interval_violation(self._last.w, params)
        broken = changed & (viol > WINDOW_FIRST_MIN_VIOLATION)
        # only the runs of changes the plan no longer meets get windows: the full
        # lap takes the others in its stride, and fewer windows fit the lap
        kept = np.zeros(changed.size, dtype=bool)
        for run in run_masks(changed):
            if broken[run].any():
                kept |= run
        return self._spans_around(kept) if kept.any() else None

    def _auto_spans(self, params: np.ndarray) -> tuple[list[tuple[float, float]] | None, str]:
        """The automatic windows [(s_start_m, length_m), ...] around the groups of
        intervals whose friction parameters in ``params`` differ from the plan's
        (:func:`seqlap.window.windows_around`, with the plan's slack at their ends),
        or None and why there are none."""
        changed = self._changed_intervals(params)
        if changed is None:
            return None, "the plan's friction is not known (adopted)"
        if not changed.any():
            return None, "no friction changed"
        return self._spans_around(changed), "the changes span too much"

    def _spans_around(self, intervals: np.ndarray) -> list[tuple[float, float]] | None:
        """:func:`seqlap.window.windows_around` the (N,) bool ``intervals``, with the
        last plan's slack at the windows' ends."""
        from seqlap.window import plan_slack, windows_around

        last = self._last
        slack = plan_slack(last.ax_mps2, last.v_mps, self.vehicle.v_max_mps)
        return windows_around(intervals, self.nlp.ds_m, **slack)

    def _changed_intervals(self, params: np.ndarray) -> np.ndarray | None:
        """(N,) mask of the intervals whose friction parameters in ``params`` (N, n_p)
        differ from those the current plan was made with; None when those are not
        known (an adopted plan)."""
        from seqlap.window import changed_intervals

        if self._last_params is None:
            return None
        return changed_intervals(params, self._last_params)

    def _outside_reason(self, win, params, last: Solution) -> str | None:
        """Why the window ``win`` is not solved, where and what to do, when the new
        friction makes the plan ``last`` violate rows outside it (which a window
        replan keeps as they are), else None.  A violation counts when it exceeds
        both the solver's primal tolerance and the plan's own largest violation.  Only
        intervals whose friction parameters differ from the plan's are evaluated
        (none, for an update inside the window: the lap's rows cost 13 ms on Berlin)."""
        changed = self._changed_intervals(params)
        if changed is None:  # the plan's friction is not known: check every interval
            changed = np.ones(self.nlp.n_intervals, dtype=bool)
        changed[win.blocks[: win.m]] = False
        if not changed.any():
            return None
        tol = max(PRIMAL_TOL, last.max_violation)
        viol = win.outside_violation(last.w, params)
        bad = np.flatnonzero(changed & (viol > tol))
        if bad.size == 0:
            return None
        from seqlap.window import circular_runs

        runs = circular_runs(bad, self.nlp.n_intervals)
        ds = self.nlp.ds_m
        where = ", ".join(
            f"s = {a * ds:.1f}-{(b + 1) * ds:.1f} m" + (" (across the start line)" if a > b else "")
            for a, b in runs[:3]
        )
        more = f" and {len(runs) - 3} more stretch(es)" if len(runs) > 3 else ""
        return (
            f"the friction update reaches outside the window (s = {win.s_start_m:.1f} m "
            f"over {win.length_m:.1f} m): the current plan, which a window replan keeps "
            "there, no longer satisfies the rows that friction enters (tyre forces, Kamm "
            f"circles) on {bad.size} interval(s) at {where}{more} (largest violation "
            f"{viol[bad].max():.3g}); widen the window to cover them or replan the full lap"
        )

    def _no_grip_reason(self, params) -> str | None:
        """Why no solver is run (none could succeed) when a wheel has no friction
        across the whole width somewhere (:meth:`CollocationNLP.no_grip`), else None."""
        no_grip = self.nlp.no_grip(params)
        if not no_grip:
            return None
        more = "; ..." if len(no_grip) > 3 else ""
        return (
            f"no friction across the whole width at {len(no_grip)} grid point(s) "
            f"({'; '.join(no_grip[:3])}{more}): a wheel there can transmit no force, "
            "so no solver was run"
        )

    def _not_run(self, params, w, lam, reason: str, fit_time_s: float, t_start: float) -> Solution:
        """The ``infeasible`` Solution at ``w`` of a replan that no solver was run for,
        with ``reason`` in its stats (and the log)."""
        log.info("infeasible: %s", reason)
        stats = {"reason": reason, "fit_time_s": fit_time_s}
        lam_g = np.zeros(self.nlp.n_g) if lam is None else lam
        return self._solution(
            params, w, _NOT_RUN, lam_g, stats, self.solver_name, self.qp_name, 0.0, t_start
        )

    def _run(
        self,
        params,
        w0,
        lam,
        *,
        fit_time_s: float,
        t_start: float,
        max_time_s: float | None = None,
    ) -> Solution:
        """The full lap from ``w0``, ``lam`` (None: cold); ``max_time_s`` bounds the
        SQP's first solve in place of its option (see :meth:`_run_warm`)."""
        solver, qp = self.solver_name, self.qp_name
        reason = self._no_grip_reason(params)
        if reason is not None:
            return self._not_run(params, w0, lam, reason, fit_time_s, t_start)
        if self.solver_name == "sqp":
            res, solve_time_s, warm = self._sqp_retrying(
                self._solver, params, w0, lam, "replan",
                lambda: initial_guess(self.nlp, params), max_time_s=max_time_s,
            )  # fmt: skip
            lam_g = res.lam_g
            stats = _sqp_stats(res)
            if warm is not None:
                stats["warm_attempt"] = warm
            if self.fallback and res.status not in CONVERGED:
                first = self._attempt(res)
                if warm is not None:
                    first["warm_attempt"] = warm
                log.warning(
                    "SQP ended %s after %d iterations; falling back to IPOPT from the same start",
                    res.status, res.iterations,
                )  # fmt: skip
                res, lam_g, stats = self._ipopt_run(self._ipopt(), params, w0, lam)
                stats["fallback_from"] = first
                solver, qp = "ipopt", None
                solve_time_s += res.solve_time_s
        else:
            res, lam_g, stats = self._ipopt_run(self._solver, params, w0, lam)
            solve_time_s = res.solve_time_s
        stats["fit_time_s"] = fit_time_s
        return self._solution(params, res.w, res, lam_g, stats, solver, qp, solve_time_s, t_start)

    def _sqp_retrying(
        self,
        solver,
        params,
        w0,
        lam,
        what: str,
        guess,
        max_time_s: float | None = None,
        astray: Callable[[Any], str | None] | None = None,
    ) -> tuple[Any, float, dict[str, Any] | None]:
        """The SQP ``solver`` from ``w0``, ``lam``; a warm solve (``lam`` given) that
        the start led astray once more from ``guess()`` (the initial guess, built
        only then), without multipliers.  ``astray(res)`` says why the warm result
        ``res`` is to be solved again, or None; by default, when it ends in
        ``RETRY_COLD``.  Returns the result, the time of both solves [s] and the warm
        attempt (None when there was no second solve; its ``reason`` is
        ``astray``'s).  Under a wall-time limit (``max_time_s``, else the solver's
        option) the second solve gets what the first left."""
        res = solver.solve(params, w0, lam, max_time_s=max_time_s)
        if lam is None:
            return res, res.solve_time_s, None
        reason = (astray or _ended_badly)(res)
        if reason is None:
            return res, res.solve_time_s, None
        limit = solver.options.max_time_s if max_time_s is None else max_time_s
        left = None if limit is None else max(0.0, limit - res.solve_time_s)
        warm = {**self._attempt(res), "reason": reason}
        log.warning(
            "warm SQP %s after %d iterations: %s; solving it again from the initial guess",
            what, res.iterations, reason,
        )  # fmt: skip
        solver.forget_active_set()
        again = solver.solve(params, guess(), None, max_time_s=left)
        return again, res.solve_time_s + again.solve_time_s, warm

    def _attempt(self, res: Any) -> dict[str, Any]:
        """What an SQP solve that was not the answer did (for ``stats``): one that
        did not converge, or a warm one solved again from the guess."""
        return {
            "solver": "sqp",
            "qp": self.qp_name,
            "status": res.status,
            "iterations": res.iterations,
            "solve_time_s": res.solve_time_s,
        }

    def _ipopt_run(self, ipopt, params, w0, lam) -> tuple[Any, np.ndarray, dict[str, Any]]:
        """IPOPT from ``w0``: warm (primal-dual) when the last plan has IPOPT's bound
        multipliers, else from the primal point alone."""
        lam_x = None
        if lam is not None and self._last is not None:
            lam_x = self._last.stats.get("lam_x")
        res = ipopt.solve(params, w0, lam if lam_x is not None else None, lam_x)
        return res, res.lam_g, {"return_status": res.return_status, "lam_x": res.lam_x}

    def _ipopt(self) -> Any:
        """The IPOPT fallback of an SQP planner on the full lap, built on first use."""
        if self._fallback_solver is None:
            from reference.ipopt import IpoptSolver

            self._fallback_solver = IpoptSolver(self.nlp, None, compiled=True)
        return self._fallback_solver

    def _solution(
        self,
        params,
        w,
        res,
        lam_g,
        stats: dict[str, Any],
        solver: str,
        qp: str | None,
        solve_time_s: float,
        t_start: float,
    ) -> Solution:
        """The immutable Solution of a solver result ``res`` at the lap's primal ``w``,
        made by ``solver`` (with QP back end ``qp``) in ``solve_time_s``, for a
        replan that began at ``t_start`` (``time.perf_counter()``):
        ``stats["total_time_s"]`` counts to the finished Solution (on Berlin its
        evaluation of the whole lap takes 11-21 ms)."""
        sol = make_solution(
            self.nlp,
            params,
            w,
            track=self.track,
            friction=self._fit_result,
            status=res.status,
            solver=solver,
            qp=qp,
            iterations=res.iterations,
            solve_time_s=solve_time_s,
            build_time_s=self.build_time_s,
            lam_g=lam_g,
            stats=stats,
            vehicle_name=self.vehicle.name,
        )
        # the Solution is this planner's own until returned: stamp its total here
        sol.stats["total_time_s"] = time.perf_counter() - t_start
        return sol


def _kept(cache: OrderedDict, key: Any, build: Callable[[], Any], size: int) -> Any:
    """``cache[key]``, built by ``build()`` when missing; the most recently used
    ``size`` entries are kept."""
    if key in cache:
        cache.move_to_end(key)
    else:
        cache[key] = build()
        while len(cache) > size:
            cache.popitem(last=False)
    return cache[key]


def _window_report(
    span: tuple[float, float], status: str, iterations: int, solve_time_s: float, stats: dict
) -> dict[str, Any]:
    """What a window solved on the way to a full-lap answer did (``window_first``, or
    an automatic window's ``attempt``): its ``span`` (s_start_m, length_m), status,
    iterations and time [s], and the warm attempt in its ``stats`` if it had one."""
    info = {
        "s_start_m": span[0],
        "length_m": span[1],
        "status": status,
        "iterations": iterations,
        "solve_time_s": solve_time_s,
    }
    if "warm_attempt" in stats:
        info["warm_attempt"] = stats["warm_attempt"]
    return info


def _windows_report(reports: list[dict[str, Any]]) -> dict[str, Any]:
    """``stats["window_first"]``: the one window's report (:func:`_window_report`),
    or for several their reports in ``windows`` with the iterations and time [s]
    summed and the status of the first that was not ``optimal`` (else
    ``optimal``)."""
    if len(reports) == 1:
        return reports[0]
    status = next((r["status"] for r in reports if r["status"] != "optimal"), "optimal")
    return {
        "status": status,
        "iterations": sum(r["iterations"] for r in reports),
        "solve_time_s": sum(r["solve_time_s"] for r in reports),
        "windows": reports,
    }
