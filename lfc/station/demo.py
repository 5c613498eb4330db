"""`lfc demo` (what `make demo` runs): the whole system once, as three processes over UDP.

    lfc demo [--out DIR] [--speed N] [--slip-rate P] [--max-flights K] [--filter on|off]
             [--seed N] [--timeout S] [--view [--http HOST:PORT]] [--teacher sim|none]
             [--vehicle mock|px4] [--px4-archive PATH] [--json]

Starts `lfc sitl --speed 5`, `lfc companion --autostart` and `lfc teacher --slip-rate 0.2 --seed 7`
on free local ports with a fresh journal DIR/state.db (`--vehicle px4`: real PX4 v1.17 SITL with
SIH, unpacked into DIR/px4, in place of `lfc sitl`), waits for the session to end
(success, or the flight limit), stops all three, renders `lfc report` into DIR, and
prints a per-flight table, then one JSON line:
{"success", "flights", "corrections": {"received", "accepted", "rejected"}, "theta",
 "state_db", "report_dir"}. Exit 0 only on success; 1 otherwise; 2 bad usage.

--view adds `lfc view` (the operator's page, its URL printed) at --speed VIEW_SPEED unless
--speed is given; the companion then listens on the station port and the page and the
teacher both send to it. --teacher none leaves the simulated operator out, so that a person
teaches from the page (the companion waits for the page's start; --timeout defaults to an hour).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from lfc.args import positive_int, probability, seed_int

# the simulated operator's seed: its offline session learns under every press-timing perturbation
# tried (learning is chaotic in press timing, and live timing is never the offline one; docs/decisions.md)
DEMO_TEACHER_SEED = 7
VIEW_SPEED = 0.5  # the sitl's speed with --view: slow enough for a person (docs/decisions.md, "Operator's page")
# both simulated vehicles fly PX4 SIH's airframe, linear drag and all (the mock: 0.7 N s/m on 1 kg;
# PX4 SIH: SIH_KDV 1.0, a fit of its log 0.74): the companion feeds that drag forward, and the lag
# left is PX4 SIH's 0.00-0.08 s (docs/experiments/2026-12-23-px4-sitl.md)
SIM_DRAG_FF_PER_S = 0.7
SIM_SETPOINT_PREVIEW_S = 0.05


def free_udp_port() -> int:
    """A UDP port nobody is bound to now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def lfc_command() -> list[str]:
    """How to run `lfc` as a child: the interpreter running this one."""
    return [sys.executable, "-m", "lfc.main"]


def child_env() -> dict:
    env = dict(os.environ)
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    env.setdefault("OMP_NUM_THREADS", "1")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def stop(proc: subprocess.Popen | None, timeout_s: float = 5.0) -> None:
    """SIGTERM, then SIGKILL, a child we started."""
    if proc is None or proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=timeout_s)


def flight_table(state_db: Path) -> tuple[str, dict]:
    """The per-flight table and the summary of a journal."""
    from companion.daemon.store import Store

    store = Store(state_db, read_only=True)
    try:
        flights, counts = store.flights(), store.counts()
        presses = store.presses()
        tracking = store.tracking()
    finally:
        store.close()
    lines = [f"{'k':>3} {'theta':<34} {'volume':>10} {'cuts':>4} {'presses':>7} {'acc':>3} {'gates':>5} "
             f"{'land_m':>6} {'ok':>3} {'scale':>5} {'rms_m':>5} {'max_m':>5}"]
    for f in flights:
        mine = [p for p in presses if p.flight == f.k]
        th = "[" + ", ".join(f"{v:6.2f}" for v in f.theta) + "]"
        gates = "".join("Y" if g else "n" for g in (f.gates_passed or []))
        land = "-" if f.landing_error_m is None else f"{f.landing_error_m:.2f}"
        lines.append(f"{f.k:>3} {th:<34} {f.volume or 0:>10.3g} {f.cuts:>4} {len(mine):>7} "
                     f"{sum(p.verdict == 'accepted' for p in mine):>3} {gates:>5} {land:>6} "
                     f"{'yes' if f.success else 'no':>3} {_tracked(tracking.get(f.k))}")
    last = flights[-1] if flights else None
    summary = {"success": bool(last and last.success), "flights": len(flights),
               "corrections": {"received": counts["received"], "accepted": counts["accepted"],
                               "rejected": counts["rejected"]},
               "theta": [round(v, 6) for v in last.theta] if last else None,
               "tracking_rms_m": [None if (t := tracking.get(f.k)) is None or t.rms_m is None else round(t.rms_m, 3)
                                  for f in flights]}
    return "\n".join(lines), summary


def flight_line(f, presses) -> str:
    """One line for a flight that has ended: gates, landing, presses kept and filtered out, theta, volume."""
    mine = [p for p in presses if p.flight == f.k]
    gates = " ".join(f"{name} {'pass' if g else 'miss'}" for name, g in zip("AB", f.gates_passed or []))
    land = "-" if f.landing_error_m is None else f"{f.landing_error_m:.2f} m"
    theta = "[" + ", ".join(f"{v:.3g}" for v in f.theta) + "]"
    return (f"flight {f.k:>2}: {gates or 'gates -'}, landing {land}, presses {len(mine)} "
            f"(kept {sum(p.verdict == 'accepted' for p in mine)}, filtered out "
            f"{sum(p.verdict == 'rejected' for p in mine)}), theta {theta}, volume {f.volume or 0:.3g}"
            f"{', learnt' if f.success else ''}")


def new_flight_lines(state_db: Path, shown: set[int], final: bool = False) -> list[str]:
    """Lines of the flights that have ended since the last call (a flight ends for the table once its
    presses are decided, or it succeeded; with `final`, every flight that has an outcome)."""
    from companion.daemon.store import Store, StoreError

    if not state_db.exists():
        return []
    try:
        store = Store(state_db, read_only=True)
    except StoreError:  # mid-creation: the next poll reads it
        return []
    try:
        flights, presses = store.flights(), store.presses()
    finally:
        store.close()
    lines = []
    for f in flights:
        if f.k not in shown and (f.decided or f.success or (final and f.outcome is not None)):
            shown.add(f.k)
            lines.append(flight_line(f, presses))
    return lines


def _tracked(row) -> str:
    """A flight's time scale and tracking error for the table ("-" where not journaled)."""
    if row is None:
        return f"{'-':>5} {'-':>5} {'-':>5}"
    def num(v):
        return "-" if v is None else f"{v:.2f}"
    return f"{row.time_scale:>5.2f} {num(row.rms_m):>5} {num(row.max_m):>5}"


def _positive_seconds(text: str) -> float:
    """A time limit: a finite number of seconds > 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"must be a finite number of seconds > 0: {text!r}")
    return v


def start_px4(args, out: Path, log):
    """Unpack the PX4 archive into OUT/px4 (fresh: default parameters) and start PX4 SIH at
    --speed on a free instance; None (said why) where the archive is missing or PX4 will not start."""
    import shutil

    from lfc.station import px4_sitl

    archive = Path(args.px4_archive) if args.px4_archive else px4_sitl.default_archive()
    if not archive.is_file():
        print(f"lfc demo: error: no PX4 archive at {archive} (--px4-archive or ${px4_sitl.ARCHIVE_ENV})",
              file=sys.stderr)
        return None
    root = out / "px4"
    shutil.rmtree(root, ignore_errors=True)
    try:
        script = px4_sitl.unpack(archive, root)
        return px4_sitl.start(script, root / "work", speed_factor=args.speed, log=log)
    except (OSError, RuntimeError, ValueError) as err:
        print(f"lfc demo: error: PX4 SITL: {err}", file=sys.stderr)
        return None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lfc demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="out/demo", help="journal, logs and report go here")
    from companion.daemon.settings import _bounded
    from companion.daemon.time_scale import MAX_DRAG_FF_PER_S

    p.add_argument("--speed", type=_bounded(float, 0.01, 50.0, "a speed factor"), default=None,
                   help=f"the sitl's speed (5; {VIEW_SPEED} with --view)")
    p.add_argument("--slip-rate", type=probability, default=0.2)
    p.add_argument("--max-flights", type=positive_int, default=20)
    p.add_argument("--filter", choices=("on", "off"), default="on")
    from companion.core.robust import DEFAULT_LEARNER, LEARNERS
    p.add_argument("--learner", choices=LEARNERS, default=DEFAULT_LEARNER,
                   help=f"the companion's learner (default {DEFAULT_LEARNER})")
    p.add_argument("--drag-ff", type=_bounded(float, 0.0, MAX_DRAG_FF_PER_S, "a drag per mass in 1/s"),
                   default=SIM_DRAG_FF_PER_S, metavar="K",
                   help=f"the companion's --drag-ff (default {SIM_DRAG_FF_PER_S:g}: the simulated airframe's)")
    p.add_argument("--setpoint-preview", type=_bounded(float, 0.0, 2.0, "a time in s"),
                   default=SIM_SETPOINT_PREVIEW_S, metavar="S",
                   help=f"the companion's --setpoint-preview (default {SIM_SETPOINT_PREVIEW_S:g})")
    p.add_argument("--seed", type=seed_int, default=DEMO_TEACHER_SEED, help="the simulated operator's seed")
    p.add_argument("--timeout", type=_positive_seconds, default=None,
                   help="wall seconds for the session (600; 3600 with --teacher none)")
    p.add_argument("--json", action="store_true", help="print only the JSON summary (no per-flight lines, no table)")
    p.add_argument("--view", action="store_true", help="serve the operator's page (lfc view) too")
    p.add_argument("--http", default="127.0.0.1:8080", metavar="HOST:PORT", help="where --view serves the page")
    p.add_argument("--teacher", choices=("sim", "none"), default="sim",
                   help="none: no simulated operator, a person teaches from the page (needs --view)")
    p.add_argument("--vehicle", choices=("mock", "px4"), default="mock",
                   help="the vehicle: `lfc sitl` (mock) or real PX4 v1.17 SITL with SIH (px4)")
    p.add_argument("--px4-archive", default=None, metavar="PATH",
                   help="the PX4 SITL archive for --vehicle px4 (default: $LFC_PX4_ARCHIVE, else "
                        "../shared/px4/px4-sitl-sih-v1.17.0.tar.gz beside the repository)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of `lfc demo`."""
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    from companion.daemon.protocol import MAX_FLIGHTS  # light: not the daemon (planner, scipy, osqp)

    if args.speed is None:
        args.speed = VIEW_SPEED if args.view else 5.0
    if args.timeout is None:
        args.timeout = 3600.0 if args.teacher == "none" else 600.0
    if args.teacher == "none" and not args.view:
        print("lfc demo: error: --teacher none needs --view (someone has to teach)", file=sys.stderr)
        return 2

    if not (0 < args.speed <= 50 and 0 <= args.slip_rate <= 1 and 1 <= args.max_flights <= MAX_FLIGHTS):
        print(f"lfc demo: error: --speed in (0, 50], --slip-rate in [0, 1], --max-flights in 1..{MAX_FLIGHTS}",
              file=sys.stderr)
        return 2
    out = Path(args.out)
    state_db = out / "state.db"
    try:  # before anything starts: an output folder that cannot be written is bad usage
        out.mkdir(parents=True, exist_ok=True)
        for suffix in ("", "-wal", "-shm"):
            Path(str(state_db) + suffix).unlink(missing_ok=True)
        logs = {name: open(out / f"{name}.log", "w") for name in ("sitl", "companion", "teacher", "view")}
    except OSError as err:
        print(f"lfc demo: error: cannot write to --out {out}: {err.strerror or err} ({err.filename or out})",
              file=sys.stderr)
        return 2
    gport = free_udp_port()
    lfc, env = lfc_command(), child_env()
    procs: dict[str, subprocess.Popen] = {}
    t_start = time.monotonic()
    rc_companion = None
    shown: set[int] = set()  # flights whose line was printed
    # with the page there are two stations: the companion listens, both send to it (README.md)
    companion_gcs = f"udpin:127.0.0.1:{gport}" if args.view else f"udpout:127.0.0.1:{gport}"
    station_gcs = f"udpout:127.0.0.1:{gport}" if args.view else f"udpin:127.0.0.1:{gport}"
    px4 = None
    try:
        if args.vehicle == "px4":
            px4 = start_px4(args, out, logs["sitl"])
            if px4 is None:
                return 2
            procs["sitl"] = px4.proc
            vport, vehicle_system = px4.companion_port, px4.system_id
        else:
            vport, vehicle_system = free_udp_port(), 1
            procs["sitl"] = subprocess.Popen(lfc + ["sitl", "--speed", str(args.speed), "--mavlink",
                                                    f"udpout:127.0.0.1:{vport}"],
                                             stdout=logs["sitl"], stderr=subprocess.STDOUT, env=env)
        procs["companion"] = subprocess.Popen(
            lfc + ["companion", "--vehicle", f"udpin:127.0.0.1:{vport}", "--gcs", companion_gcs,
                   "--state", str(state_db), "--filter", args.filter, "--learner", args.learner, "--exit-on-done",
                   "--max-flights", str(args.max_flights), "--vehicle-system", str(vehicle_system)]
            + (["--autostart"] if args.teacher == "sim" else [])
            + ["--drag-ff", str(args.drag_ff), "--setpoint-preview", str(args.setpoint_preview)],
            stdout=logs["companion"], stderr=subprocess.STDOUT, env=env)
        if args.teacher == "sim":
            procs["teacher"] = subprocess.Popen(
                lfc + ["teacher", "--gcs", station_gcs, "--slip-rate", str(args.slip_rate),
                       "--seed", str(args.seed), "--timeout", str(args.timeout + 30), "--json"],
                stdout=logs["teacher"], stderr=subprocess.STDOUT, env=env)
        if args.view:
            from lfc.station.view import wait_for_url
            procs["view"] = subprocess.Popen(lfc + ["view", "--gcs", station_gcs, "--http", args.http, "--stay"],
                                             stdout=logs["view"], stderr=subprocess.STDOUT, env=env)
            url = wait_for_url(procs["view"], out / "view.log")
            if url is None:
                print(f"lfc demo: the page did not start (see {out / 'view.log'})", file=sys.stderr)
                return 1
            print(f"lfc demo: the operator's page: {url}", flush=True)
        say = (lambda *_: None) if args.json else (lambda text: print(text, flush=True))
        say(f"lfc demo: {'PX4 SITL SIH' if px4 else 'sitl'} (speed {args.speed:g}) udp {vport}, companion, "
            f"{'teacher' if args.teacher == 'sim' else 'no teacher (teach from the page)'} udp {gport}; "
            f"journal {state_db}")
        deadline = t_start + args.timeout
        next_poll = 0.0
        while time.monotonic() < deadline:
            if not args.json and time.monotonic() >= next_poll:
                next_poll = time.monotonic() + 1.0
                for line in new_flight_lines(state_db, shown):
                    say(line)
            rc_companion = procs["companion"].poll()
            if rc_companion is not None:
                break
            for name in ("sitl", "teacher", "view"):
                if name in procs and procs[name].poll() not in (None, 0):
                    print(f"lfc demo: {name} exited with {procs[name].returncode} (see {out / (name + '.log')})",
                          file=sys.stderr)
                    deadline = 0
            time.sleep(0.2)
        if rc_companion is None:
            print(f"lfc demo: the session did not end within {args.timeout:g} s", file=sys.stderr)
    finally:
        for name in ("companion", "teacher", "view"):
            stop(procs.get(name))
        if px4 is not None:
            px4.stop()
        else:
            stop(procs.get("sitl"))
        for f in logs.values():
            f.close()
    if not state_db.exists():
        print("lfc demo: no journal was written (see the logs)", file=sys.stderr)
        return 1
    report_dir = out
    try:
        from lfc.station.report import render

        render(state_db, report_dir)
    except ImportError as err:  # matplotlib is the `gcs` extra
        print(f"lfc demo: report skipped ({err}); install with pip install -e '.[gcs]'", file=sys.stderr)
    table, summary = flight_table(state_db)
    summary["success"] = bool(summary["success"] and rc_companion == 0)
    summary["state_db"] = str(state_db)
    summary["report_dir"] = str(report_dir)
    if not args.json:
        for line in new_flight_lines(state_db, shown, final=True):
            print(line)
        print(table)
        print(f"lfc demo: {time.monotonic() - t_start:.1f} s wall")
    print(json.dumps(summary), flush=True)
    return 0 if summary["success"] else 1


if __name__ == "__main__":
    sys.exit(main())
