"""`lfc eval`: the paper's evaluation (Tables 3, 8, 9, rounds with and without the filter,
Fig. 3 and 5, the trajectory panels of Tables 4, 6, 10, 11) as one offline command.

    lfc eval [--seeds N] [--workers N] [--out DIR] [--max-flights-4d K] [--max-flights-7d K]
             [--quick] [--learner L] [--json]

Every session is `lfc.research.learn.run(scenario, cost, slip_rate, filter_on, seed, max_flights)`, run in
worker processes, so each per-seed result is the one `lfc learn --seed S ...` prints. Table 3 is
`training.train.train_filter(seed=0)` (what `lfc train --seed 0` runs), exported to DIR, never over
companion/models/filter.onnx. The fixed eq. 6 sequence of `lfc bench` gives a second timing column.
Writes DIR/report.md, its PNGs, DIR/sessions.jsonl (one summary per session); with --json the
last stdout line is one JSON summary. Exit 0 when the report is written, 2 on bad usage.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path

from lfc.args import positive_int

SCENARIO = "paper"
COSTS = ("4d", "7d")
SLIP_RATES = (0.0, 0.1, 0.2, 0.3)
QUICK_SLIP_RATES = (0.0, 0.2)
MAX_FLIGHTS = {"4d": 20, "7d": 20}  # flights per session before it counts as not learnt
QUICK_MAX_FLIGHTS = 4
BENCH_ITERATIONS = 12  # lfc bench's default
QUICK_BENCH_ITERATIONS = 3
PANEL_SEED = 0
FILTER_PANEL_SLIP = 0.2  # Tables 4 / 6: one session with and one without the filter, slips on
COST_PANEL_SLIP = 0.0  # Tables 10 / 11 and Fig. 5: 4-D against 7-D without slips, filter off

# the paper's numbers (Tables 3, 8, 9 and the abstract's ~40 % fewer rounds)
PAPER = {
    "table3": {"train": {"n": 202, "mse": 0.0080, "r": 0.9981}, "test": {"n": 86, "mse": 0.0113, "r": 0.9885}},
    "table8": {"4d_s": 0.066, "7d_s": 0.122, "ratio": 0.5410},
    "table9": {"4d_filter_s": 0.088, "7d_s": 0.122, "ratio": 0.7213},
    "rounds_reduction": 0.40,
}


@dataclass(frozen=True)
class SessionTask:
    """One `lfc learn` session of the grid; `keep_plans` re-plans its flights for a panel."""

    cost: str
    slip_rate: float
    filter_on: bool
    seed: int
    max_flights: int
    keep_plans: bool = False
    learner: str = "cutting-plane"


MAX_WORKERS = 64  # each worker is a process with numpy, OSQP and a planner: more only thrash the machine


def _workers(text: str) -> int:
    n = positive_int(text)
    if n > MAX_WORKERS:
        raise argparse.ArgumentTypeError(f"at most {MAX_WORKERS} worker processes, not {n} "
                                         f"(this machine has {os.cpu_count()} CPUs)")
    return n


def build_parser() -> argparse.ArgumentParser:
    """The command line of `lfc eval`."""
    p = argparse.ArgumentParser(prog="lfc eval", description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=positive_int, default=20, help="seeds 0..N-1 per grid cell (default 20)")
    p.add_argument("--workers", type=_workers, default=2, help=f"worker processes (default 2, at most {MAX_WORKERS})")
    p.add_argument("--out", type=Path, default=Path("out") / "eval", help="report folder (default out/eval)")
    p.add_argument("--max-flights-4d", type=positive_int, default=None,
                   help=f"flights per 4-D session (default {MAX_FLIGHTS['4d']}, --quick {QUICK_MAX_FLIGHTS})")
    p.add_argument("--max-flights-7d", type=positive_int, default=None,
                   help=f"flights per 7-D session (default {MAX_FLIGHTS['7d']}, --quick {QUICK_MAX_FLIGHTS})")
    p.add_argument("--quick", action="store_true",
                   help=f"reduced grid: slip rates {QUICK_SLIP_RATES}, {QUICK_MAX_FLIGHTS} flights, "
                        f"{QUICK_BENCH_ITERATIONS} bench iterations (for tests)")
    p.add_argument("--json", action="store_true", help="print one JSON summary line last")
    from companion.core.robust import DEFAULT_LEARNER, LEARNERS
    p.add_argument("--learner", choices=LEARNERS, default=DEFAULT_LEARNER, help=f"the learner of every session (default {DEFAULT_LEARNER})")
    p.add_argument("--robustness", action="store_true",
                   help="operator x slip x learner x cost sweep instead (lfc/eval_robustness.py)")
    p.add_argument("--seed-base", type=int, default=100, help="--robustness: first seed (default 100)")
    p.add_argument("--teachers", default=None, help="--robustness: comma-separated operators (default all)")
    p.add_argument("--learners", default="cutting-plane,robust", help="--robustness: comma-separated learners")
    p.add_argument("--costs", default="4d,7d", help="--robustness: comma-separated cost families")
    p.add_argument("--slips", default="0,0.1,0.2,0.3", help="--robustness: comma-separated slip rates")
    p.add_argument("--cluster", default=None, metavar="ADDRESS",
                   help="--robustness: run the sessions on the Dask distributed scheduler at ADDRESS "
                        "(tcp://host:port) instead of --workers local processes")
    return p


# ------------------------------------------------------------------ worker side

def _init_worker() -> None:
    """Single-threaded BLAS / OpenMP in each worker (set before numpy is imported there)."""
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    os.environ["OMP_NUM_THREADS"] = "1"


def run_session(task: SessionTask) -> dict:
    """One session via `lfc.research.learn.run`; its summary, a compact per-flight list and, for a
    panel, the re-planned positions of every flight."""
    from lfc.research.learn import run

    summary, records = run(SCENARIO, task.cost, task.slip_rate, task.filter_on, task.seed, task.max_flights,
                           learner=task.learner)
    flights = [{"k": r.k, "theta": r.theta, "volume": r.volume, "gates_passed": r.gates_passed,
                "success": r.success, "presses": len(r.presses),
                "iteration_ms": r.timing.iteration_ms if r.timing else None} for r in records]
    out = {"task": asdict(task), "summary": summary, "flights": flights}
    if task.keep_plans:
        out["plans"], out["replan_matches"] = replan(task.cost, records)
    return out


def replan(cost: str, records) -> tuple[list, bool]:
    """Positions (T+2, 3) of each flight's plan, re-planned in the session's order with one
    planner (the same warm starts as the session); and whether every re-plan's gate check
    equals the recorded one."""
    from companion.core.planner import Planner
    from companion.core.scenario import load_scenario

    scn = load_scenario(SCENARIO)
    planner = Planner(scn, cost)
    plans, same = [], True
    for r in records:
        pos = planner.solve(r.theta).pos_enu_m
        chk = scn.check(pos)
        same &= chk.gates_passed == r.gates_passed and chk.success == r.success
        plans.append(pos)
    return plans, bool(same)


def run_training(out_dir: str) -> dict:
    """Table 3 and Fig. 3: `lfc train --seed 0`'s run, exported into out_dir."""
    try:
        import onnx  # noqa: F401
        import torch  # noqa: F401
    except ImportError as err:
        return {"skipped": f"training needs the 'train' extra (torch, onnx): {err}"}
    from companion.filter import DEFAULT_MODEL_PATH
    from training.train import train_filter

    out = Path(out_dir)
    result = train_filter(seed=0, n=288, out=out / "filter.onnx", png=out / "fig3_learning_curve.png")
    result["matches_models_filter_onnx"] = _sha256(out / "filter.onnx") == _sha256(DEFAULT_MODEL_PATH)
    return result


def run_bench(iterations: int) -> dict:
    """`lfc bench --only core,filter --iterations N`'s dict."""
    from lfc.research import bench

    return bench.run(("core", "filter"), iterations=iterations)


def _sha256(path) -> str | None:
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return None


# ------------------------------------------------------------------ aggregation

def grid(seeds: int, slips: tuple[float, ...], max_flights: dict[str, int],
         learner: str = "cutting-plane") -> list[SessionTask]:
    """All (cost, slip, filter, seed) sessions of one learner; the panel sessions keep their plans."""
    panels = {("4d", FILTER_PANEL_SLIP, True), ("4d", FILTER_PANEL_SLIP, False),
              ("4d", COST_PANEL_SLIP, False), ("7d", COST_PANEL_SLIP, False)}
    return [SessionTask(c, s, f, seed, max_flights[c], seed == PANEL_SEED and (c, s, f) in panels, learner)
            for c in COSTS for s in slips for f in (True, False) for seed in range(seeds)]


def _rounded(v, nd=3):
    return None if v is None else round(v, nd)


def round_stats(sessions: list[dict]) -> dict:
    """Success rate and flights to success (over the successful sessions; None where none)."""
    flights = [s["summary"]["iterations"] for s in sessions if s["summary"]["success"]]
    cap = [s["summary"]["iterations"] if s["summary"]["success"] else s["task"]["max_flights"] for s in sessions]
    return {"n": len(sessions), "successes": len(flights),
            "success_rate": _rounded(len(flights) / len(sessions)) if sessions else None,
            "mean": _rounded(statistics.fmean(flights)) if flights else None,
            "median": _rounded(float(statistics.median(flights))) if flights else None,
            "mean_capped": _rounded(statistics.fmean(cap)) if cap else None,
            "median_capped": _rounded(float(statistics.median(cap))) if cap else None}


def rounds_table(results: list[dict], slips) -> dict:
    """rounds[cost][slip] = {"on", "off", "reduction" (1 - mean_on / mean_off over successful
    sessions, None if n/a), "reduction_median_capped" (1 - median_on / median_off with each failed
    session counted at its flight cap: what "median flights with the filter on" compares)}."""
    table: dict = {}
    for cost in COSTS:
        table[cost] = {}
        for slip in slips:
            cell = {}
            for name, on in (("on", True), ("off", False)):
                cell[name] = round_stats([r for r in results if r["task"]["cost"] == cost
                                          and r["task"]["slip_rate"] == slip and r["task"]["filter_on"] == on])
            on_mean, off_mean = cell["on"]["mean"], cell["off"]["mean"]
            cell["reduction"] = _rounded(1 - on_mean / off_mean) if on_mean and off_mean else None
            on_med, off_med = cell["on"]["median_capped"], cell["off"]["median_capped"]
            learnt = cell["on"]["successes"] or cell["off"]["successes"]
            cell["reduction_median_capped"] = _rounded(1 - on_med / off_med) if learnt and on_med and off_med else None
            table[cost][str(slip)] = cell
    return table


def iteration_times_s(results: list[dict], cost: str, filter_on: bool, decision_s: float = 0.0) -> list[float]:
    """Per-iteration seconds (cut + ellipsoid + re-plan, plus decision_s per press) pooled
    over the grid's sessions of (cost, filter)."""
    return [f["iteration_ms"] / 1e3 + f["presses"] * decision_s for r in results
            if r["task"]["cost"] == cost and r["task"]["filter_on"] == filter_on
            for f in r["flights"] if f["iteration_ms"] is not None]


def timing_tables(results: list[dict], bench: dict) -> tuple[dict, dict]:
    """Tables 8 and 9 analogues (means in s) from the sessions, with lfc bench's medians beside."""
    decision_s = bench.get("filter", {}).get("decision_us", {}).get("median", math.nan) / 1e6
    t4, t7 = iteration_times_s(results, "4d", False), iteration_times_s(results, "7d", False)
    t4f = iteration_times_s(results, "4d", True, decision_s)

    def mean(v):
        return round(statistics.fmean(v), 4) if v else None

    def ratio(a, b):
        return round(a / b, 4) if a is not None and b else None

    m4, m7, m4f = mean(t4), mean(t7), mean(t4f)
    table8 = {"4d_s": m4, "7d_s": m7, "ratio": ratio(m4, m7), "iterations": {"4d": len(t4), "7d": len(t7)},
              "median_s": {"4d": _rounded(statistics.median(t4), 4) if t4 else None,
                           "7d": _rounded(statistics.median(t7), 4) if t7 else None}}
    if "4d" in bench:
        b4, b7 = bench["4d"]["iteration_ms"]["median"] / 1e3, bench["7d"]["iteration_ms"]["median"] / 1e3
        table8["bench_median_s"] = {"4d": round(b4, 4), "7d": round(b7, 4), "ratio": bench["ratio_4d_7d"]}
    presses = [f["presses"] for r in results if r["task"]["cost"] == "4d" and r["task"]["filter_on"]
               for f in r["flights"] if f["iteration_ms"] is not None]
    table9 = {"4d_filter_s": m4f, "7d_s": m7, "ratio": ratio(m4f, m7), "iterations": len(t4f),
              "filter_decision_us": _rounded(decision_s * 1e6),
              "presses_per_iteration": _rounded(statistics.fmean(presses)) if presses else None}
    return table8, table9


def table3_summary(training: dict) -> dict:
    """n, MSE, R, accuracy per split (or the reason it was skipped)."""
    if "skipped" in training:
        return {"skipped": training["skipped"]}
    return {k: {m: training[k][m] for m in ("n", "mse", "r", "accuracy")} for k in ("train", "val", "test", "fresh")}


def machine() -> dict:
    """Where the numbers were measured."""
    import numpy

    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "python": platform.python_version(), "numpy": numpy.__version__,
            "loadavg_at_start": [round(v, 2) for v in load] if load else None}


# ------------------------------------------------------------------ main

def progress_line(done: int, total: int, result: dict, elapsed_s: float) -> str:
    """One line per finished session: its cell, seed, outcome and flights, and the count so far."""
    task, summary = result["task"], result["summary"]
    return (f"[{done:>{len(str(total))}}/{total} {elapsed_s:6.0f} s] {task['cost']} slip {task['slip_rate']:g} "
            f"filter {'on' if task['filter_on'] else 'off'} seed {task['seed']}: "
            f"{'learnt' if summary['success'] else 'not learnt'} in {summary['iterations']} flights")


def evaluate(seeds: int, workers: int, out: Path, quick: bool, max_flights: dict[str, int],
             progress=None, learner: str = "cutting-plane") -> dict:
    """Run the grid, training and bench in `workers` processes; write the report; return the summary.
    `progress(line)` is called once per finished session (None: quiet)."""
    from lfc.research import eval_report

    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    slips = QUICK_SLIP_RATES if quick else SLIP_RATES
    tasks = grid(seeds, slips, max_flights, learner)
    host = machine()
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"), initializer=_init_worker) as pool:
        train_future = pool.submit(run_training, str(out))
        bench_future = pool.submit(run_bench, QUICK_BENCH_ITERATIONS if quick else BENCH_ITERATIONS)
        futures = {pool.submit(run_session, task): i for i, task in enumerate(tasks)}
        results: list = [None] * len(tasks)
        for done, future in enumerate(as_completed(futures), 1):
            results[futures[future]] = future.result()
            if progress is not None:
                progress(progress_line(done, len(tasks), results[futures[future]], time.perf_counter() - t0))
        training, bench = train_future.result(), bench_future.result()
    sessions_s = time.perf_counter() - t0
    with open(out / "sessions.jsonl", "w") as fh:
        for r in results:
            fh.write(json.dumps({"task": r["task"], "summary": r["summary"]}) + "\n")
    table8, table9 = timing_tables(results, bench)
    summary = {"seeds": seeds, "quick": quick, "learner": learner, "slip_rates": list(slips), "max_flights": max_flights,
               "table3": table3_summary(training), "table8": table8, "table9": table9,
               "rounds": rounds_table(results, slips), "report": str(out / "report.md")}
    figures = eval_report.figures(results, training, out, PANEL_SEED, FILTER_PANEL_SLIP,
                                  COST_PANEL_SLIP if COST_PANEL_SLIP in slips else slips[0], SCENARIO,
                                  summary["rounds"])
    summary["wall_s"] = round(time.perf_counter() - t0, 1)
    context = {"host": host, "workers": workers, "sessions_s": round(sessions_s, 1), "training": training,
               "bench": bench, "paper": PAPER, "figures": figures, "results": results,
               "argv": " ".join(sys.argv[1:]) or "lfc eval"}
    (out / "report.md").write_text(eval_report.markdown(summary, context))
    return summary


def main(argv: list[str] | None = None) -> int:
    """`lfc eval`; 0 when the report is written, 2 on bad usage."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    if args.robustness:
        return _robustness(args)
    if args.cluster:
        raise SystemExit("lfc eval: error: --cluster goes with --robustness (the report grid runs on local workers)")
    default = QUICK_MAX_FLIGHTS if args.quick else None
    max_flights = {"4d": args.max_flights_4d or default or MAX_FLIGHTS["4d"],
                   "7d": args.max_flights_7d or default or MAX_FLIGHTS["7d"]}
    try:  # before any session runs: an output folder that cannot be made is bad usage
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        print(f"lfc eval: error: cannot create --out {args.out}: {err.strerror or err} ({err.filename or args.out})",
              file=sys.stderr)
        return 2
    summary = evaluate(args.seeds, args.workers, args.out, args.quick, max_flights,
                       progress=None if args.json else (lambda line: print(line, flush=True)), learner=args.learner)
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"report: {summary['report']} ({summary['wall_s']} s)")
    return 0


def _robustness_grid(args) -> tuple[tuple, tuple, tuple, tuple]:
    """(teachers, learners, costs, slips) of --robustness, each checked: SystemExit(2) with the
    choices on anything unknown."""
    from companion.core.cost import FAMILIES
    from companion.core.robust import LEARNERS
    from lfc.research import eval_robustness as er

    def listed(text: str, allowed, what: str) -> tuple:
        items = tuple(x.strip() for x in text.split(",") if x.strip())
        bad = [x for x in items if x not in allowed]
        if not items or bad:
            raise SystemExit(f"lfc eval: error: --{what}: {', '.join(bad) or 'empty'} not one of "
                             f"{', '.join(allowed)}")
        return items

    teachers = listed(args.teachers, er.ROWS, "teachers") if args.teachers else er.ROWS
    learners = listed(args.learners, LEARNERS, "learners")
    costs = listed(args.costs, tuple(FAMILIES), "costs")
    try:
        slips = tuple(float(x) for x in args.slips.split(","))
    except ValueError:
        slips = (math.nan,)
    if not slips or not all(0.0 <= x <= 1.0 for x in slips):
        raise SystemExit(f"lfc eval: error: --slips: {args.slips!r} is not a comma-separated list of rates in [0, 1]")
    return teachers, learners, costs, slips


def _robustness(args) -> int:
    """`lfc eval --robustness` (lfc/eval_robustness.py); seeds default to 40 from --seed-base."""
    from lfc.research import eval_robustness as er

    n = args.seeds if "--seeds" in sys.argv or args.seeds != 20 else 40
    teachers, learners, costs, slips = _robustness_grid(args)
    out = args.out if args.out != Path("out") / "eval" else Path("out") / "robustness"
    try:
        summary = er.evaluate(range(args.seed_base, args.seed_base + n), args.workers, out, teachers,
                              learners, costs, slips, cluster=args.cluster)
    except er.ClusterError as err:
        print(f"lfc eval: error: {err}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(summary))
    else:
        print(er.table(summary["robustness"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
