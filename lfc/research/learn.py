"""`lfc learn`: the offline teaching loop with the simulated operator (no MAVLink).

    lfc learn --scenario paper --cost {4d,7d} --teacher NAME [--theta-star W,W,...] [--eq6-flip P]
              [--learner L] [--slip-rate P] [--filter {on,off}]
              [--seed N] [--max-flights K] [--combine-cuts] [--json]
    lfc learn --list-teachers

--teacher NAME is one of the operator population (lfc/operators/, `--list-teachers`); --learner
picks the learner (companion/learner.py's cutting plane, or companion/robust.py's).

--teacher sim is the simulated operator (lfc.research.operators.teacher.SimulatedOperator); eq6 is the
researcher's reference, an operator who knows theta* (--theta-star, default
lfc.research.operators.teacher.DEFAULT_THETA_STAR) and gives eq. 6's one best correction per flight
without slips: the learner's own speed, apart from how a person teaches (--slip-rate and
--seed, the simulated operator's, do not apply to it).

The last stdout line with --json is one JSON object (see README.md). Exit 0 on success of
the task, 1 if it was not learnt within --max-flights, 2 on bad input.
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import sys

from lfc.args import int_at_least, positive_int, probability, seed_int


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lfc learn", description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="paper", help="scenario name (companion/scenarios/NAME.toml) or path")
    p.add_argument("--cost", choices=("4d", "7d"), default="4d")
    from lfc.research.operators import TEACHERS
    from companion.core.robust import DEFAULT_LEARNER, LEARNERS

    p.add_argument("--teacher", choices=tuple(TEACHERS), default="sim", help="simulated operator (--list-teachers)")
    p.add_argument("--list-teachers", action="store_true", help="list the operator population and exit")
    p.add_argument("--learner", choices=LEARNERS, default=DEFAULT_LEARNER,
                   help="robust (default: a posterior in which any cut may be wrong), cutting-plane (the "
                        "paper's hard cuts), or a research design (companion/core/robust.py)")
    p.add_argument("--eq6-flip", type=probability, default=None, metavar="P",
                   help="the eq6 teacher turns each correction into the opposite key with probability P")
    p.add_argument("--theta-star", type=_weights, default=None, metavar="W,W,...",
                   help="the eq6 teacher's weights (default: the family's entry in DEFAULT_THETA_STAR)")
    p.add_argument("--eq6-presses", type=_eq6_presses, default=None, metavar="N",
                   help="the eq6 teacher's corrections per flight (1 to 10, default 1)")
    p.add_argument("--slip-rate", type=probability, default=0.2, help="operator error rate (0 = no slips)")
    p.add_argument("--filter", choices=("on", "off"), default="on", help="correction filter (companion/models/filter.onnx)")
    p.add_argument("--filter-model", default=None, help="path of the ONNX filter (default companion/models/filter.onnx)")
    p.add_argument("--seed", type=seed_int, default=0, help="the simulated operator's seed (a non-negative integer)")
    p.add_argument("--max-flights", type=positive_int, default=20)
    p.add_argument("--combine-cuts", action="store_true",
                   help="sum a flight's corrections into one cut (the reference implementation's choice)")
    p.add_argument("--json", action="store_true", help="print one JSON summary line last")
    return p


MAX_ABS_THETA_STAR = 1e3  # beyond this the eq. 6 scores overflow (1e308 gave NaN scores)


def _weights(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(t) for t in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not comma-separated numbers: {text!r}") from None
    if not all(math.isfinite(v) and abs(v) <= MAX_ABS_THETA_STAR for v in values):
        raise argparse.ArgumentTypeError(f"weights must be finite numbers within ±{MAX_ABS_THETA_STAR:g} "
                                         f"(Omega_0 spans ±8): {text!r}")
    return values


def _eq6_presses(text: str) -> int:
    v = int_at_least(text, 1)
    if v > 10:
        raise argparse.ArgumentTypeError(f"must be at most 10: {text!r}")
    return v


def run(scenario: str = "paper", cost: str = "4d", slip_rate: float = 0.2, filter_on: bool = True,
        seed: int = 0, max_flights: int = 20, combine_cuts: bool = False, filter_model: str | None = None,
        teacher: str = "sim", theta_star=None, eq6_presses: int = 1, learner: str = "robust",
        eq6_flip: float = 0.0):
    """Run one offline session; returns (summary dict, flight records)."""
    from companion.filter import DEFAULT_MODEL_PATH, CorrectionFilter, PassThroughFilter
    from companion.core.scenario import load_scenario
    from companion.core.teaching import TeachingSession
    from lfc.research.offline import fly_offline
    from lfc.research.operators import TEACHERS, make_teacher

    scn = load_scenario(scenario)
    correction_filter = (CorrectionFilter.load(filter_model or DEFAULT_MODEL_PATH) if filter_on
                         else PassThroughFilter())
    session = TeachingSession(scn, cost, combine_cuts=combine_cuts, learner=learner)
    operator = make_teacher(teacher, session, slip_rate=slip_rate, seed=seed, eq6_presses=eq6_presses,
                            eq6_flip=eq6_flip, theta_star=theta_star)
    eq6_like = not TEACHERS[teacher].uses_slip_rate
    records = fly_offline(session, operator, correction_filter, max_flights)
    last = records[-1]
    verdicts = [v for r in records for v in r.verdicts]
    timings = [r.timing for r in records if r.timing is not None]

    def median(values):
        return round(statistics.median(values), 3) if values else None

    summary = {
        "scenario": scn.name, "cost": cost, "seed": seed, "success": last.success,
        "iterations": len(records),
        "corrections": {"received": sum(len(r.presses) for r in records),
                        "accepted": sum(v.accepted for v in verdicts),
                        "rejected": sum(not v.accepted for v in verdicts)},
        "cuts": {"applied": sum(o.accepted for r in records for o in r.outcomes),
                 "rejected": sum(not o.accepted for r in records for o in r.outcomes)},
        "theta": [round(v, 6) for v in last.theta],
        "gates_passed": last.gates_passed,
        "landing_error_m": round(last.landing_error_m, 4) if math.isfinite(last.landing_error_m) else None,
        "timing_ms": {"iteration_median": median([t.iteration_ms for t in timings]),
                      "plan_median": median([t.plan_ms for t in timings]),
                      "cut_median": median([t.cut_ms for t in timings]),
                      "mve_median": median([t.mve_ms for t in timings])},
        "filter": "on" if filter_on else "off", "slip_rate": None if eq6_like else slip_rate,
        "teacher": teacher,
    }
    if learner != "cutting-plane":
        summary["learner"] = learner
    if eq6_like:
        summary["theta_star"] = operator.theta_star.tolist()
        summary["eq6_presses"] = operator.presses
        if eq6_flip or teacher != "eq6":
            summary["eq6_flip"] = eq6_flip
            summary["wrong_corrections"] = operator.flipped
    return summary, records


def format_table(records) -> str:
    """A readable per-flight table."""
    lines = [f"{'k':>3} {'theta':<44} {'gates':<7} {'land_m':>7} {'presses (key@s, x = not meant)':<40} cuts"]
    for r in records:
        theta = "(" + ", ".join(f"{v:+.3f}" for v in r.theta) + ")"
        gates = "".join("Y" if g else "n" for g in r.gates_passed)
        presses = " ".join(f"{p.key.name}@{p.t_s:.1f}{'' if p.meant else 'x'}" for p in r.presses)
        cuts = f"{sum(o.accepted for o in r.outcomes)}/{len(r.outcomes)}" if r.outcomes else "-"
        land = f"{r.landing_error_m:7.2f}" if math.isfinite(r.landing_error_m) else "    inf"
        lines.append(f"{r.k:>3} {theta:<44} {gates:<7} {land} {presses:<40} {cuts}"
                     + ("  success" if r.success else ""))
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from lfc.research.operators import TEACHERS

    if args.list_teachers:
        for name, spec in TEACHERS.items():
            print(f"{name:<12} {spec.description}")
        return 0
    eq6_like = not TEACHERS[args.teacher].uses_slip_rate
    if args.eq6_presses is not None and not eq6_like:
        parser.error("--eq6-presses is the eq6 teacher's: add --teacher eq6")
    if args.eq6_flip is not None and args.teacher != "eq6":
        parser.error("--eq6-flip is the eq6 teacher's: add --teacher eq6")
    if args.theta_star is not None:
        from companion.core.cost import cost_family

        if not eq6_like:
            parser.error("--theta-star is the eq6 teacher's: add --teacher eq6")
        if len(args.theta_star) != cost_family(args.cost).dim:
            parser.error(f"--theta-star: cost {args.cost} has {cost_family(args.cost).dim} weights, "
                         f"got {len(args.theta_star)}")
    from companion.filter import FilterError
    from companion.core.planner import PlannerError
    from companion.core.scenario import ScenarioError
    try:
        summary, records = run(args.scenario, args.cost, args.slip_rate, args.filter == "on", args.seed,
                               args.max_flights, args.combine_cuts, args.filter_model, args.teacher, args.theta_star,
                               args.eq6_presses or 1, args.learner, args.eq6_flip or 0.0)
    except (ScenarioError, FilterError) as err:
        print(f"lfc learn: {err}", file=sys.stderr)
        return 2
    except PlannerError as err:  # no finite plan at all, not even from hover: the scenario cannot be flown
        print(f"lfc learn: cannot plan for scenario {args.scenario}: {err}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(summary))
    else:
        print(format_table(records))
        print(f"{'learnt' if summary['success'] else 'not learnt'} in {summary['iterations']} flights; "
              f"theta = {summary['theta']}")
    return 0 if summary["success"] else 1
