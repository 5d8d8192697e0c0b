"""IPOPT (through CasADi ``nlpsol``, MUMPS) on the collocation NLP: the reference.

The NLP is exactly :meth:`seqlap.collocation.CollocationNLP.symbolic`; this module
only hands it to IPOPT, passes IPOPT's status through (see :data:`STATUS_MAP`) and
supports primal-dual warm starts.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from seqlap.collocation import CollocationNLP
from seqlap.errors import SeqlapError

#: IPOPT return status -> seqlap's canonical status.
STATUS_MAP: dict[str, str] = {
    "Solve_Succeeded": "optimal",
    "Solved_To_Acceptable_Level": "acceptable",
    "Maximum_Iterations_Exceeded": "max_iterations",
    "Maximum_CpuTime_Exceeded": "max_iterations",
    "Maximum_WallTime_Exceeded": "max_iterations",
    "Infeasible_Problem_Detected": "infeasible",
    "Restoration_Failed": "failed",
    "Error_In_Step_Computation": "failed",
    "Search_Direction_Becomes_Too_Small": "failed",
    "Diverging_Iterates": "failed",
    "User_Requested_Stop": "failed",
    "Invalid_Number_Detected": "failed",
    "Not_Enough_Degrees_Of_Freedom": "failed",
    "Invalid_Problem_Definition": "failed",
    "Invalid_Option": "failed",
    "Insufficient_Memory": "failed",
    "Internal_Error": "failed",
}

#: seqlap's defaults for IPOPT (IPOPT's own defaults otherwise).
DEFAULT_OPTIONS: dict[str, Any] = {
    "linear_solver": "mumps",
    "max_iter": 3000,
    "tol": 1e-8,
    "print_level": 0,
    "sb": "yes",
}

#: Options for a warm start from a previous primal-dual solution.
WARM_START_OPTIONS: dict[str, Any] = {
    "warm_start_init_point": "yes",
    "warm_start_bound_push": 1e-9,
    "warm_start_bound_frac": 1e-9,
    "warm_start_slack_bound_push": 1e-9,
    "warm_start_slack_bound_frac": 1e-9,
    "warm_start_mult_bound_push": 1e-9,
    "mu_init": 1e-6,
}


@dataclass(frozen=True)
class IpoptResult:
    """Outcome of one IPOPT solve.

    Attributes:
        status: canonical status (``optimal``, ``acceptable``, ``max_iterations``,
            ``infeasible``, ``failed``).
        return_status: IPOPT's own status string.
        w: (n_w,) scaled primal solution; lam_g (n_g,), lam_x (n_w,) multipliers.
        objective: final objective (lap time plus regularisation) [s].
        iterations: IPOPT iterations.
        solve_time_s: wall time of the solve call.
        stats: CasADi's solver statistics (timings per function).
    """

    status: str
    return_status: str
    w: np.ndarray
    lam_g: np.ndarray
    lam_x: np.ndarray
    objective: float
    iterations: int
    solve_time_s: float
    stats: dict[str, Any] = field(repr=False)


class IpoptSolver:
    """IPOPT on one NLP; build once (``nlpsol`` and its derivatives), solve many times.

    Args:
        nlp: the collocation NLP.
        options: IPOPT options overriding :data:`DEFAULT_OPTIONS` (``ipopt.`` prefix
            not needed).
        derivatives: how IPOPT's derivatives are built.  ``stage`` (default): from
            the stage function's own SX derivatives, mapped over the intervals and
            scattered into the global matrices
            (:meth:`~seqlap.collocation.CollocationNLP.derivative_functions`);
            ``expand``: CasADi expands the whole MX graph to SX and differentiates
            it; ``mx``: CasADi differentiates the MX graph.  All three give the same
            numbers; ``stage`` builds in about a second where ``expand`` took 18 s
            (433 intervals) and 40 s (776), and evaluates as fast.
        compiled: with ``stage``, JIT-compile the stage derivatives with the
            system's C compiler (about 8 s once, evaluations 2-3 times faster);
            falls back to the interpreted functions if compiling fails.
    """

    def __init__(
        self,
        nlp: CollocationNLP,
        options: dict[str, Any] | None = None,
        derivatives: str = "stage",
        compiled: bool = True,
    ):
        if derivatives not in ("stage", "expand", "mx"):
            raise ValueError(f"derivatives must be stage, expand or mx, got {derivatives!r}")
        self.nlp = nlp
        self.options = {**DEFAULT_OPTIONS, **(options or {})}
        self.derivatives = derivatives
        self.compiled = bool(compiled)
        self._solvers: dict[bool, ca.Function] = {}
        t0 = time.perf_counter()
        self._solver(warm=False)
        self.build_time_s = time.perf_counter() - t0

    def _solver(self, warm: bool) -> ca.Function:
        if warm not in self._solvers:
            opts = dict(self.options)
            if warm:
                opts = {**opts, **WARM_START_OPTIONS}
            solver_opts: dict[str, Any] = {"ipopt": opts, "print_time": False}
            if self.derivatives == "stage":
                try:
                    funs = self.nlp.derivative_functions(compiled=self.compiled)
                except RuntimeError:  # no working C compiler: interpreted derivatives
                    self.compiled = False
                    funs = self.nlp.derivative_functions(compiled=False)
                sym = funs["_sym"]
                solver_opts.update(
                    grad_f=funs["grad_f"], jac_g=funs["jac_g"], hess_lag=funs["hess_lag"]
                )
            else:
                sym = self.nlp.symbolic()
                solver_opts["expand"] = self.derivatives == "expand"
            problem = {"x": sym["x"], "p": sym["p"], "f": sym["f"], "g": sym["g"]}
            self._solvers[warm] = ca.nlpsol("ipopt_ref", "ipopt", problem, solver_opts)
        return self._solvers[warm]

    def rebind(self, nlp: CollocationNLP) -> None:
        """Solve ``nlp`` from now on, an NLP of this one's structure
        (:meth:`~seqlap.collocation.CollocationNLP.shares_structure`: a window of
        the same length elsewhere on the lap), keeping the built IPOPT solvers (its
        bounds are passed at each solve).

        Raises:
            SeqlapError: ``nlp`` has another structure.
        """
        if not self.nlp.shares_structure(nlp):
            raise SeqlapError("rebind: the NLP differs in more than its bounds and track")
        self.nlp = nlp

    def solve(
        self,
        params: np.ndarray,
        w0: np.ndarray,
        lam_g0: np.ndarray | None = None,
        lam_x0: np.ndarray | None = None,
    ) -> IpoptResult:
        """Solve for stage parameters ``params`` (N, n_p) from ``w0``.

        Given multipliers ``lam_g0`` and ``lam_x0`` (from a previous solve), IPOPT is
        warm-started from that primal-dual point with a small initial barrier
        parameter; otherwise it starts cold from ``w0``.
        """
        nlp = self.nlp
        warm = lam_g0 is not None and lam_x0 is not None
        solver = self._solver(warm)
        args: dict[str, Any] = {
            "x0": np.asarray(w0, dtype=float),
            "p": nlp.flat_parameters(params),
            "lbx": nlp.lbw,
            "ubx": nlp.ubw,
            "lbg": nlp.lbg,
            "ubg": nlp.ubg,
        }
        if warm:
            args["lam_g0"] = np.asarray(lam_g0, dtype=float)
            args["lam_x0"] = np.asarray(lam_x0, dtype=float)
        t0 = time.perf_counter()
        sol = solver(**args)
        elapsed = time.perf_counter() - t0
        stats = solver.stats()
        ret = str(stats.get("return_status", "Internal_Error"))
        return IpoptResult(
            status=STATUS_MAP.get(ret, "failed"),
            return_status=ret,
            w=np.asarray(sol["x"]).ravel(),
            lam_g=np.asarray(sol["lam_g"]).ravel(),
            lam_x=np.asarray(sol["lam_x"]).ravel(),
            objective=float(sol["f"]),
            iterations=int(stats.get("iter_count", -1)),
            solve_time_s=elapsed,
            stats=stats,
        )
