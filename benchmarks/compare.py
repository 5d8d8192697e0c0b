"""SQP against IPOPT on the same collocation NLP: cold solves and replans.

One table, printed and written as Markdown and CSV (``benchmarks/results/``), plus a
bar figure of the times.  Cases:

- Berlin cold solves, mu = 1 and ``varmue09-11``: rows ``sqp-osqp``,
  ``sqp-clarabel``, ``sqp-cvxpy`` (from the initial guess), ``ipopt`` (cold);
- every scenario in ``../shared/data/scenarios``: the first plan is IPOPT's cold
  solve on the scenario's first friction; then the update arrives and each solver
  replans from that same primal-dual point (``sqp-*`` warm, ``ipopt-warm`` with
  IPOPT's warm-start options and a small initial barrier parameter), and ``ipopt``
  solves the updated problem cold, the reference for the lap-time difference;
  ``sqp-* (own plan)`` replans from the SQP's own cold plan of the first friction
  instead (what a planner that plans and replans with the SQP does), full lap and
  window.  The window rows replan the window that ``Planner.replan(...,
  window="auto")`` places (:func:`seqlap.window.window_around`: from 150 m before
  the intervals whose friction changed, at least 500 m; here without the planner's
  extension to where the plan has slack at the ends, which does not lengthen the
  shared scenarios' windows); a change all over the lap (the rain onset) has none.
  The ``(window first)`` rows are the full-lap replans
  of a :class:`seqlap.Planner` from its own plan (``Planner.replan(update)`` with
  ``window_first``, its default; not from IPOPT's plan, whose multipliers mislead
  it): the window first where the plan breaks the new rows, then the full lap from
  the stitched plan (iterations "window+lap").  The SQP's own plans are that
  planner's cold solves (``Planner(..., qp=name, fallback=False)`` on the same
  track, vehicle and grid).

Times are medians of ``--repeats`` runs (default 3) of the same solve, measured
back to back in one process; a replan's time runs from the update's arrival to
the solution (patching the map, refitting the per-wheel friction, solving).  The
ratio column is the row's time over warm IPOPT's on the same case.

The SQP's active-set layer keeps the last QP's active set from one solve to the
next.  So that a repeat does not start from the answer of the run before, the
layer is emptied before every timed run: a cold solve's first QP then goes to the
back end, and a replan's (full lap or window) is guessed from the plan's
multipliers, as after :meth:`seqlap.Planner.adopt` of a plan solved elsewhere.
(Until stop 14 a replan was preceded by an untimed solve of the plan's own
problem, meant to leave the plan's active set in the layer; but that solve was
optimal at once, solved no QP, and left the answer of the previous repeat there.)
The window's solver is built before the runs (a :class:`seqlap.Planner` builds it
on a window's first use, which costs a few tenths of a second more once; the
``(window first)`` rows run once untimed for it).

``--quick`` runs the built-in example circuit at ds = 10 m with one repeat, in
about two minutes: a smoke test of the whole pipeline, not the benchmark.
``--merge A,B --out compare`` solves nothing: it joins the rows of earlier runs'
``benchmarks/results/A.csv``, ``B.csv`` into one table (for instance the cold rows
of one run and the scenario rows of another).
"""

from __future__ import annotations

import argparse
import csv
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from reference.ipopt import IpoptSolver
from seqlap.collocation import build_nlp
from seqlap.friction import (
    CirclePatch,
    FrictionBasis,
    FrictionMap,
    load_friction_files,
    load_scenario,
)
from seqlap.guess import initial_guess
from seqlap.model import build_model
from seqlap.planner import Planner
from seqlap.sqp.solver import SQPOptions, SQPSolver
from seqlap.track import Track
from seqlap.vehicle import load_vehicle
from seqlap.window import changed_intervals, make_window, window_around

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
RESULTS = ROOT / "benchmarks" / "results"
SQP_BACKENDS = ("osqp", "clarabel", "piqp", "cvxpy")


@dataclass
class Row:
    case: str
    solver: str
    status: str
    lap_time_s: float
    iterations: int | str  # "window+lap" for a window-first replan
    time_s: float
    diff_s: float = float("nan")
    ratio: float = float("nan")
    viol: float = float("nan")  # largest row or bound violation of the solution
    line_dev_m: float = float("nan")  # max |n - n of IPOPT cold| over the lap [m]


def _status(r) -> str:
    """A result's status; an SQP result's with the QPs its back end left to the rescue
    back end (``SQPOptions.qp_rescue``): the SQP's own result, but not its back
    end's alone.  (IPOPT's results have no QP layer; a planner's Solution holds it
    in its stats.)"""
    layer = getattr(r, "qp_layer", None) or getattr(r, "stats", {}).get("qp_layer") or {}
    n = layer.get("rescued", 0)
    return f"{r.status} ({n} QPs rescued)" if n else r.status


def _quality(row: Row, nlp, w, params, w_ref) -> Row:
    """Fill the row's violation and its race line's distance to IPOPT cold's."""
    row.viol = max(nlp.violation(w, params))
    row.line_dev_m = float(np.max(np.abs(nlp.unpack(w)["n"] - nlp.unpack(w_ref)["n"])))
    return row


class Problem:
    """One NLP (track, vehicle, ds) with its solvers, built once; and a
    :class:`seqlap.Planner` per SQP back end on the same problem, built on first use."""

    def __init__(self, track: Track, vehicle: str, backends: tuple[str, ...], sqp_iter: int):
        self.track = track
        self.vehicle = load_vehicle(vehicle)
        self._planners: dict[str, Planner] = {}
        self.basis = FrictionBasis()
        model = build_model(self.vehicle, "double_track", "extended")
        self.nlp = build_nlp(track, model, self.basis.kind, self.basis.n_coeffs)
        self.ipopt = IpoptSolver(self.nlp)
        self.sqp_iter = sqp_iter
        self.sqp = {
            name: SQPSolver(self.nlp, SQPOptions(qp=name, max_iter=sqp_iter)) for name in backends
        }

    def params(self, friction: FrictionMap) -> np.ndarray:
        return self.nlp.fit_friction(self.track, friction, self.basis)[0]

    def planner(self, qp: str) -> Planner:
        """The planner of back end ``qp`` (its failures show: no IPOPT fallback)."""
        if qp not in self._planners:
            self._planners[qp] = Planner(
                self.track, self.vehicle, qp=qp, basis=self.basis, fallback=False,
                solver_options={"max_iter": self.sqp_iter},
            )  # fmt: skip
        return self._planners[qp]


def _median_run(fn, repeats: int, setup=None) -> tuple[Any, float]:
    """(result of the last run, median wall time of ``fn``); ``setup`` runs untimed
    before each run (it puts the SQP's active-set layer where a real solve finds it)."""
    times, out = [], None
    for _ in range(repeats):
        if setup is not None:
            setup()
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, statistics.median(times)


def cold_rows(case: str, prob: Problem, friction: FrictionMap, repeats: int) -> list[Row]:
    """Cold solves from the initial guess with every solver."""
    params = prob.params(friction)
    w0 = initial_guess(prob.nlp, params)
    rows = []
    res, t = _median_run(lambda: prob.ipopt.solve(params, w0), repeats)
    ref = prob.nlp.lap_time(res.w, params)
    rows.append(
        _quality(
            Row(case, "ipopt", res.status, ref, res.iterations, t), prob.nlp, res.w, params, res.w
        )
    )
    for name, solver in prob.sqp.items():
        # a cold solve starts without an active set (not from the last run's answer)
        r, t = _median_run(
            lambda s=solver: s.solve(params, w0), repeats, setup=solver.forget_active_set
        )
        lap = prob.nlp.lap_time(r.w, params)
        row = Row(case, f"sqp-{name}", _status(r), lap, r.iterations, t, lap - ref)
        rows.append(_quality(row, prob.nlp, r.w, params, res.w))
    rows[0].diff_s = 0.0
    return rows


def replan_rows(
    case: str, prob: Problem, before: FrictionMap, update: tuple, repeats: int
) -> list[Row]:
    """First plan by cold IPOPT, then every solver replans after ``update``."""
    p0 = prob.params(before)
    first = prob.ipopt.solve(p0, initial_guess(prob.nlp, p0))
    if first.status not in ("optimal", "acceptable"):
        return [Row(case, "ipopt (first plan)", first.status, float("nan"), first.iterations, 0)]
    after = before.patched(update)
    p1 = prob.params(after)
    cold = prob.ipopt.solve(p1, initial_guess(prob.nlp, p1))
    ref = prob.nlp.lap_time(cold.w, p1)
    rows = [Row(case, "ipopt", cold.status, ref, cold.iterations, cold.solve_time_s, 0.0)]
    _quality(rows[0], prob.nlp, cold.w, p1, cold.w)

    def warm_ipopt():
        params = prob.params(before.patched(update))
        return prob.ipopt.solve(params, first.w, first.lam_g, first.lam_x)

    def fitted_before(then=None):
        # the fitter holds the plan's map, as in a planner that receives the update:
        # the timed refit then fits the update's patches, not a map it fitted already
        prob.params(before)
        if then is not None:
            then()

    res, t = _median_run(warm_ipopt, repeats, setup=fitted_before)
    lap = prob.nlp.lap_time(res.w, p1)
    row = Row(case, "ipopt-warm", res.status, lap, res.iterations, t, lap - ref)
    rows.append(_quality(row, prob.nlp, res.w, p1, cold.w))
    # the SQP's own cold plans of the first friction (the 'own plan' rows), by the
    # planners that replan from them in the '(window first)' rows
    owns = {name: prob.planner(name).replan(before, cold=True) for name in prob.sqp}
    # the window a planner places itself (Planner.replan(..., window="auto")); none
    # for a change all over the lap
    span = window_around(changed_intervals(p1, p0), prob.nlp.ds_m)
    if span is not None:
        win = make_window(prob.nlp, *span)
        lam_x = np.asarray(first.lam_x).reshape(prob.nlp.n_intervals, prob.nlp.n_blk)
        ipopt_win = IpoptSolver(win.nlp, compiled=False)
        # row label: (solve, setup, plan the window is cut from)
        win_label = f"-window {win.length_m:.0f} m"
        runs = {
            "ipopt" + win_label: (
                lambda p, w0, lam0: ipopt_win.solve(p, w0, lam0, lam_x[win.blocks].ravel()),
                None,
                first,
            )
        }
        for name in prob.sqp:
            sqp_win = SQPSolver(win.nlp, SQPOptions(qp=name, max_iter=prob.sqp_iter))

            def window_before(s=sqp_win):
                # an empty active-set layer: the first QP's set is guessed from the
                # plan's multipliers, the same for every repeat (see the docstring)
                s.forget_active_set()

            def sqp_solve(p, w0, lam0, s=sqp_win):
                return s.solve(p, w0, lam0)

            runs[f"sqp-{name}{win_label}"] = (sqp_solve, window_before, first)
            if owns[name].status in ("optimal", "acceptable"):
                runs[f"sqp-{name}{win_label} (own plan)"] = (sqp_solve, window_before, owns[name])
        for label, (solve, then, plan) in runs.items():

            def window_run(solve=solve, plan=plan):
                params = win.params(prob.params(before.patched(update)))
                w0, lam0 = win.start(plan.w, plan.lam_g)
                r = solve(params, w0, lam0)
                return r, win.stitch(plan.w, plan.lam_g, r.w, r.lam_g)[0]

            (r, w_st), t = _median_run(
                window_run, repeats, setup=lambda then=then: fitted_before(then)
            )
            lap = prob.nlp.lap_time(w_st, p1)
            viol = max(prob.nlp.violation(w_st, p1))
            status = _status(r) if viol <= 1e-6 else f"{_status(r)} (lap viol {viol:.1e})"
            row = Row(case, label, status, lap, r.iterations, t, lap - ref)
            rows.append(_quality(row, prob.nlp, w_st, p1, cold.w))
    for name, solver in prob.sqp.items():
        # the SQP replans from IPOPT's first plan, and from its own (as a planner that
        # plans with the SQP and replans after each update)
        starts = {f"sqp-{name}": first, f"sqp-{name} (own plan)": owns[name]}
        for label, start in starts.items():
            if start.status not in ("optimal", "acceptable"):
                rows.append(Row(case, f"{label} (first plan)", start.status, float("nan"), 0, 0))
                continue

            def warm_sqp(s=solver, start=start):
                params = prob.params(before.patched(update))
                return s.solve(params, start.w, start.lam_g)

            def sqp_before(s=solver):
                s.forget_active_set()  # as window_before

            r, t = _median_run(warm_sqp, repeats, setup=lambda then=sqp_before: fitted_before(then))
            lap = prob.nlp.lap_time(r.w, p1)
            row = Row(case, label, _status(r), lap, r.iterations, t, lap - ref)
            rows.append(_quality(row, prob.nlp, r.w, p1, cold.w))
            if start is first or span is None:
                # a planner solves no window first from IPOPT's multipliers
                # (seqlap.planner.Planner._window_first_spans says why), nor for a
                # change all over the lap
                continue
            planner = prob.planner(name)

            def window_first(planner=planner):
                return planner.replan(list(update))

            def window_first_before(planner=planner, start=start):
                # the planner's plan is its own of the first friction, the active
                # sets forgotten (Planner.adopt), as for the rows above
                planner.adopt(start)
                planner.replan(before)

            # once untimed: the planner builds the window's solver on its first use
            window_first_before()
            window_first()
            r, t = _median_run(window_first, repeats, setup=window_first_before)
            lap = prob.nlp.lap_time(r.w, p1)
            rw = r.stats.get("window_first")
            its = f"{rw['iterations']}+{r.iterations}" if rw is not None else r.iterations
            row = Row(case, f"{label} (window first)", _status(r), lap, its, t, lap - ref)
            rows.append(_quality(row, prob.nlp, r.w, p1, cold.w))
    return rows


def _ratios(rows: list[Row]) -> None:
    by_case: dict[str, list[Row]] = {}
    for row in rows:
        by_case.setdefault(row.case, []).append(row)
    for case_rows in by_case.values():
        warm = [r for r in case_rows if r.solver == "ipopt-warm"]
        base = warm[0] if warm else next(r for r in case_rows if r.solver == "ipopt")
        for r in case_rows:
            r.ratio = r.time_s / base.time_s if base.time_s > 0 else float("nan")


def write_outputs(rows: list[Row], stem: str, note: str) -> str:
    """Markdown table (returned and written), CSV and a figure of the times."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    head = (
        "| case | solver | status | lap time (s) | vs IPOPT cold (s) | iterations | time (s) "
        "| time / IPOPT warm | max violation | line vs IPOPT cold (m) |"
    )
    lines = [head, "| --- " * 10 + "|"]
    for r in rows:
        lines.append(
            f"| {r.case} | {r.solver} | {r.status} | {r.lap_time_s:.3f} | {r.diff_s:+.4f} | "
            f"{r.iterations} | {r.time_s:.2f} | {r.ratio:.2f} | {r.viol:.1e} | "
            f"{r.line_dev_m:.3f} |"
        )
    table = "\n".join(lines) + "\n\n" + note + "\n"
    (RESULTS / f"{stem}.md").write_text(table)
    with open(RESULTS / f"{stem}.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(
            [
                "case",
                "solver",
                "status",
                "lap_time_s",
                "diff_s",
                "iterations",
                "time_s",
                "ratio",
                "max_violation",
                "line_dev_m",
            ]
        )
        for r in rows:
            writer.writerow(
                [
                    r.case,
                    r.solver,
                    r.status,
                    r.lap_time_s,
                    r.diff_s,
                    r.iterations,
                    r.time_s,
                    r.ratio,
                    r.viol,
                    r.line_dev_m,
                ]
            )
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = list(dict.fromkeys(r.case for r in rows))
    solvers = list(dict.fromkeys(r.solver for r in rows))
    fig, ax = plt.subplots(figsize=(max(6, 1.8 * len(cases)), 4), layout="constrained")
    width = 0.8 / max(len(solvers), 1)
    for j, s in enumerate(solvers):
        vals = [
            next((r.time_s for r in rows if r.case == c and r.solver == s), np.nan) for c in cases
        ]
        ax.bar(np.arange(len(cases)) + j * width, vals, width, label=s)
    ax.set_xticks(np.arange(len(cases)) + 0.4 - width / 2, cases, rotation=15)
    ax.set_yscale("log")
    ax.set_ylabel("wall time (s, log scale)")
    ax.set_title("SQP against IPOPT on the same NLP")
    ax.legend(fontsize=8)
    fig.savefig(RESULTS / f"{stem}.png", dpi=120)
    plt.close(fig)
    return table


def read_rows(stem: str) -> list[Row]:
    """The rows of an earlier run's ``benchmarks/results/<stem>.csv``."""
    path = RESULTS / f"{stem}.csv"
    if not path.is_file():
        raise SystemExit(f"compare: {path} not found (--merge takes stems of earlier runs)")
    with open(path, newline="") as fh:
        return [
            Row(
                case=r["case"],
                solver=r["solver"],
                status=r["status"],
                lap_time_s=float(r["lap_time_s"]),
                iterations=int(r["iterations"]) if r["iterations"].isdigit() else r["iterations"],
                time_s=float(r["time_s"]),
                diff_s=float(r["diff_s"]),
                ratio=float(r["ratio"]),
                viol=float(r["max_violation"]),
                line_dev_m=float(r["line_dev_m"]),
            )
            for r in csv.DictReader(fh)
        ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="example circuit, ds 10 m, 1 repeat")
    parser.add_argument("--ds", type=float, default=3.0, help="grid step (m), default 3")
    parser.add_argument("--repeats", type=int, default=3, help="runs per timing (median)")
    parser.add_argument(
        "--qp",
        default=None,
        help=f"SQP back ends, comma separated (default {','.join(SQP_BACKENDS)}; with "
        "--quick piqp,clarabel,cvxpy: OSQP fails on these QPs after minutes of iterations)",
    )
    parser.add_argument(
        "--sqp-iter", type=int, default=SQPOptions().max_iter, help="SQP iteration limit"
    )
    parser.add_argument("--only", default="cold,scenarios", help="cold and/or scenarios")
    parser.add_argument(
        "--out", default=None, help="file stem in benchmarks/results (default compare[_quick])"
    )
    parser.add_argument(
        "--merge", default=None, help="join earlier runs' CSVs (stems, comma separated); no solves"
    )
    args = parser.parse_args(argv)
    if args.merge:
        stems = [m for m in args.merge.split(",") if m]
        merged = [row for stem in stems for row in read_rows(stem)]
        note = (
            f"The rows of {', '.join(f'benchmarks/results/{m}.csv' for m in stems)} (see their "
            ".md files for how each was run). Command: python benchmarks/compare.py --merge "
            f"{args.merge} --out {args.out or 'compare'}"
        )
        print(write_outputs(merged, args.out or "compare", note))
        return 0
    if args.qp is None:
        args.qp = "piqp,clarabel,cvxpy" if args.quick else ",".join(SQP_BACKENDS)
    backends = tuple(b for b in args.qp.split(",") if b)
    rows: list[Row] = []
    if args.quick:
        track = Track.example(ds_m=10.0)
        prob = Problem(track, "devbot", backends, args.sqp_iter)
        rows += cold_rows("example mu=1 (cold)", prob, FrictionMap.constant(1.0), 1)
        k = track.n_points // 3
        patch = (CirclePatch(float(track.x_m[k]), float(track.y_m[k]), 25.0, 0.6),)
        rows += replan_rows("example wet patch", prob, FrictionMap.constant(1.0), patch, 1)
        stem, what = "compare_quick", "example circuit, ds 10 m, 1 run each"
    else:
        if not DATA.is_dir():
            print(f"compare: {DATA} not found; use --quick", file=sys.stderr)
            return 2
        track = Track.from_csv(DATA / "tracks" / "berlin_2018.csv", ds_m=args.ds)
        prob = Problem(track, "devbot", backends, args.sqp_iter)
        maps = DATA / "frictionmaps"
        if "cold" in args.only:
            rows += cold_rows("berlin mu=1 (cold)", prob, FrictionMap.constant(1.0), args.repeats)
            varmue = load_friction_files(
                [maps / "berlin_2018_tpamap.csv", maps / "berlin_2018_varmue09-11_tpadata.json"]
            )
            rows += cold_rows("berlin varmue09-11 (cold)", prob, varmue, args.repeats)
        if "scenarios" in args.only:
            for path in sorted((DATA / "scenarios").glob("*.json")):
                sc = load_scenario(path)
                rows += replan_rows(sc.name, prob, sc.friction, sc.update, args.repeats)
        stem = "compare"
        what = f"Berlin, devbot, double track, ds {track.ds_m:.3f} m, median of {args.repeats} runs"
    _ratios(rows)
    stem = args.out or stem
    note = (
        f"{what}; SQP back ends {', '.join(backends)}. Replans start from the cold IPOPT "
        "plan of the first friction ('own plan': from the SQP's own cold plan of it); "
        "'vs IPOPT cold' compares with IPOPT solving the "
        "same (updated) problem from scratch. Command: python benchmarks/compare.py"
        + (" --quick" if args.quick else "")
    )
    print(write_outputs(rows, stem, note))
    return 0


if __name__ == "__main__":
    sys.exit(main())
