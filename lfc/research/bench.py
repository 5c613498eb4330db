"""`lfc bench`: timings of the learning iteration (4-D vs 7-D), the correction filter, the simulator
and the companion daemon.

    lfc bench [--only core,filter,sitl,companion] [--repeats N] [--iterations K] [--json]

core: a fixed, seeded teaching session per cost family. The corrections come from a
synthetic operator who knows theta* and answers with eq. 6: at the current plan it
presses the key a at the step t that maximise <-(G_t theta* + g_t), a>. One iteration is
`TeachingSession.update(corrections)`: the cut (adjoint), the ellipsoid, the re-plan.
The operator's own choice is computed outside the timed update. With --json the last
stdout line is one JSON object:

    {"4d": {"iteration_ms": {"median", "min", "max"}, "plan_ms": ..., "cut_ms": ..., "mve_ms": ...},
     "7d": {...}, "ratio_4d_7d": 4-D iteration median / 7-D iteration median,
     "filter": companion.filter.bench(), "sitl": sitl_mock.bench.run(),
     "companion": lfc.research.bench_companion.run()}

companion: `lfc sitl --speed 1` and `lfc companion` as processes over UDP, the bench as the
ground station (about 15 s; leave it out with --only core,filter,sitl): setpoint interval
median / p99 at 50 Hz during a replan (goal p99 <= 30 ms), the companion's RSS (goal <= 150
MB) and the time from its process start to its first HEARTBEAT (goal <= 2 s).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys

from lfc.args import positive_int

PARTS = ("core", "filter", "sitl", "companion")


def build_parser() -> argparse.ArgumentParser:
    """The command line of `lfc bench`."""
    p = argparse.ArgumentParser(prog="lfc bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--only", type=_parts, default=PARTS, help="comma-separated subset of " + ",".join(PARTS))
    p.add_argument("--repeats", type=positive_int, default=1, help="repeat each core session this many times")
    p.add_argument("--iterations", type=positive_int, default=12, help="learning iterations per core session")
    p.add_argument("--json", action="store_true", help="print one JSON object as the last stdout line")
    return p


def _parts(text: str) -> tuple[str, ...]:
    parts = tuple(t.strip() for t in text.split(",") if t.strip())
    bad = [t for t in parts if t not in PARTS]
    if bad or not parts:
        raise argparse.ArgumentTypeError(f"unknown part(s) {bad or text!r}: expected a subset of {','.join(PARTS)}")
    return parts


def _stats(values: list[float]) -> dict:
    return {"median": round(statistics.median(values), 3), "min": round(min(values), 3),
            "max": round(max(values), 3)}


def bench_corrections(session, theta_star):
    """The synthetic operator's correction at the current plan (eq. 6 with theta*)."""
    from companion.core.teaching import Correction
    from lfc.research.operators.teacher import eq6_correction

    t, key = eq6_correction(session.planner, session.plan, theta_star)
    return [Correction(key, t * session.scenario.dt_s, t)]


def bench_core(cost: str, iterations: int, repeats: int, learner: str = "cutting-plane") -> dict:
    """Time `iterations` learning iterations of a fixed session, `repeats` times (mve_ms: the
    learner's update, whichever `learner` it is; the re-plan is plan_ms)."""
    from companion.core.scenario import load_scenario
    from companion.core.teaching import TeachingSession
    from lfc.research.operators.teacher import DEFAULT_THETA_STAR

    scenario = load_scenario("paper")
    rows = {"iteration_ms": [], "plan_ms": [], "cut_ms": [], "mve_ms": []}
    applied = rejected = 0
    for _ in range(repeats):
        session = TeachingSession(scenario, cost, learner=learner)
        for _ in range(iterations):
            corrections = bench_corrections(session, DEFAULT_THETA_STAR[cost])
            outcomes, timing = session.update(corrections)
            applied += sum(o.accepted for o in outcomes)
            rejected += sum(not o.accepted for o in outcomes)
            rows["iteration_ms"].append(timing.iteration_ms)
            rows["plan_ms"].append(timing.plan_ms)
            rows["cut_ms"].append(timing.cut_ms)
            rows["mve_ms"].append(timing.mve_ms)
    out = {name: _stats(values) for name, values in rows.items()}
    out["iterations"] = iterations * repeats
    out["cuts"] = {"applied": applied, "rejected": rejected}
    return out


def run(parts=PARTS, iterations: int = 12, repeats: int = 1) -> dict:
    """All requested benchmarks as one dict (the --json contract)."""
    result: dict = {}
    if "core" in parts:
        result["4d"] = bench_core("4d", iterations, repeats)
        result["7d"] = bench_core("7d", iterations, repeats)
        result["ratio_4d_7d"] = round(result["4d"]["iteration_ms"]["median"]
                                      / result["7d"]["iteration_ms"]["median"], 4)
        # the robust learners' update alone (companion/robust.py), re-plan excluded
        result["learner_update_ms"] = {name: {cost: bench_core(cost, iterations, repeats, name)["mve_ms"]
                                              for cost in ("4d", "7d")} for name in ("robust", "consensus")}
    if "filter" in parts:
        from companion import filter as correction_filter

        try:
            result["filter"] = correction_filter.bench()
        except correction_filter.FilterError as err:
            result["filter"] = {"skipped": str(err)}
    if "sitl" in parts:
        try:
            from sitl_mock import bench as sitl_bench
        except ImportError as err:
            result["sitl"] = {"skipped": f"sitl_mock.bench not available ({err})"}
        else:
            result["sitl"] = sitl_bench.run()
    if "companion" in parts:
        from lfc.research import bench_companion

        try:
            result["companion"] = bench_companion.run()
        except bench_companion.BenchError as err:
            result["companion"] = {"skipped": str(err)}
    return result


def format_table(result: dict) -> str:
    """A readable summary of `run`'s dict."""
    lines = []
    for cost in ("4d", "7d"):
        if cost not in result:
            continue
        r = result[cost]
        lines.append(f"core {cost}: {r['iterations']} iterations, cuts applied {r['cuts']['applied']}, "
                     f"rejected {r['cuts']['rejected']}")
        lines.append(f"  {'ms':<14} {'median':>9} {'min':>9} {'max':>9}")
        for name in ("iteration_ms", "plan_ms", "cut_ms", "mve_ms"):
            s = r[name]
            lines.append(f"  {name:<14} {s['median']:>9.3f} {s['min']:>9.3f} {s['max']:>9.3f}")
    if "ratio_4d_7d" in result:
        lines.append(f"4-D / 7-D iteration median: {result['ratio_4d_7d']:.3f}")
    if "filter" in result:
        f = result["filter"]
        lines.append("filter: " + (f"decision {f['decision_us']['median']:.1f} us median, "
                                   f"{f['decision_us']['p90']:.1f} us p90" if "decision_us" in f else f["skipped"]))
    if "sitl" in result:
        s = result["sitl"]
        lines.append("sitl: " + (f"{s['sim_speed_x']}x real time, RK4 {s['rk4_hz']} Hz" if "sim_speed_x" in s
                                 else s.get("skipped", json.dumps(s))))
    if "companion" in result:
        c = result["companion"]
        if "skipped" in c:
            lines.append(f"companion: {c['skipped']}")
        else:
            iv, g = c["setpoint_interval_ms"], c["goals"]
            lines.append(f"companion: first heartbeat {c['startup_to_first_heartbeat_s']:.2f} s after start "
                         f"(goal <= {g['startup_s']:g}), RSS {c['rss_mb']:.0f} MB, peak {c['rss_peak_mb']:.0f} MB "
                         f"(goal <= {g['rss_mb']:g})")
            for name in ("replan", "flight", "run"):
                s = iv[name]
                lines.append(f"  setpoint interval, {name:<6} median {s['median']} ms, p99 {s['p99']} ms, "
                             f"max {s['max']} ms (n {s['n']})")
            lines.append(f"  goals met: {c['ok']} (p99 during the replan <= {g['setpoint_p99_ms']:g} ms)")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    """`lfc bench`; 0 on success, 2 on bad usage."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    args = build_parser().parse_args(argv)
    result = run(args.only, args.iterations, args.repeats)
    if args.json:
        print(json.dumps(result))
    else:
        print(format_table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
