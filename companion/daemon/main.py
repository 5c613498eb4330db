"""`lfc companion`: the companion-computer daemon (paper Fig. 1 over MAVLink).

    lfc companion [--vehicle URL] [--gcs URL] [--state PATH] [--scenario NAME] [--filter on|off]
                  [--signing-key FILE] [--vehicle-signing-key FILE] [--autostart] [--max-flights K]
                  [--success flown|plan] [--exit-on-done]

Fly the plan of theta_k; while it flies, each key press from the ground station
(docs/protocol.md) is journaled, acknowledged and placed on the plan's time step at
which it was made; after the flight the filter decides on the held presses, accepted
ones become cuts, theta_{k+1} is the ellipsoid's centre, re-plan, return to the start
clear of the gates, fly again, until the operator finishes or aborts, the flight passes
the gate check (`--success`: the flown trajectory, default, or the plan), or
--max-flights is reached.

Threads: vehicle rx (companion.daemon.vehicle: telemetry in, forwarded to the station, wakes the
streamer), station rx (companion.daemon.corrections: validates, journals and acknowledges presses,
forwards the station's messages for the vehicle), the setpoint streamer (companion.daemon.offboard),
the publisher (1 Hz heartbeat and state, companion.daemon.announce), and the main thread (the session:
companion.daemon.teaching_loop, its update after each flight companion.daemon.teaching_update). They share immutable
snapshots and queues; this module wires them and is the process's entry point.

Exit codes: 0 done (success with --exit-on-done; SIGTERM), 1 done without success, 2 bad
input (bad model: use --filter off; bad scenario, state file or URL) or a journal that could
no longer be written during the session (the vehicle is landed first).
"""
from __future__ import annotations

import collections
import logging
import math
import os
import queue
import signal
import sys
import threading
import time
from dataclasses import replace

import numpy as np

from companion.daemon import protocol as pr
from companion.daemon.announce import SEV_NOTICE, Announcer
from companion.daemon.corrections import StationInput
from companion.daemon.input_budget import InputBudget
from companion.daemon.link import Endpoint, LinkError, companion_heartbeat, load_signing_key
from companion.daemon.offboard import Streamer, ground_fence
from companion.daemon.store import Store, StoreError
from companion.daemon.settings import DaemonSettings
from companion.daemon.teaching_loop import TeachingLoop
from companion.daemon.time_scale import SCALE_MAX
from companion.daemon.teaching_update import Update
from companion.daemon.vehicle import VEHICLE_COMP_ID, VEHICLE_SYS_ID, Vehicle

log = logging.getLogger("lfc.companion")
UNKNOWN = "rx_unknown_msg"  # a message id the common dialect does not know
TRACK_SLACK_S = 30.0  # flown positions kept beyond a flight's duration (its lead, grace and slow telemetry)


class Daemon:
    """The companion: links, streamer, journal and the teaching loop (wired here, thin like MAVSDK's System)."""

    def __init__(self, settings: DaemonSettings, scenario, session, correction_filter, store: Store, signing_key: bytes | None,
                 vehicle_signing_key: bytes | None = None) -> None:
        self.settings = settings
        self.scenario = scenario
        self.session = session
        self.filter = correction_filter
        self.store = store
        system = settings.vehicle_system  # the autopilot's; the companion stays 1/191
        self.vehicle = Endpoint(settings.vehicle_url, VEHICLE_SYS_ID, pr.COMPANION_COMP_ID, name="vehicle",
                                signing_key=vehicle_signing_key, peer_systems=frozenset({system}))
        self.gcs = Endpoint(settings.gcs_url, VEHICLE_SYS_ID, pr.COMPANION_COMP_ID, name="gcs", signing_key=signing_key,
                            budget=InputBudget())  # nothing the station sends may delay a setpoint
        self.gcs.restore_signing_streams(store.signing_streams())  # replays from before a restart are old
        self.streamer = Streamer(self.vehicle, system, VEHICLE_COMP_ID,
                                 fence=(session.planner.region_lo_m, session.planner.region_hi_m),
                                 ground_fence=ground_fence(scenario.region_lo_m))
        self.stop = threading.Event()  # the session ends (SIGTERM, abort, done)
        # the links and the publisher run until close(): a landing after the session's stop still
        # needs the vehicle's ACK and telemetry
        self.links_stop = threading.Event()
        self.t_start = time.monotonic()
        self.counters: collections.Counter = collections.Counter()  # what was dropped, by reason
        self.stats: collections.Counter = collections.Counter()  # what was taken
        self.controls: queue.Queue = queue.Queue()  # ControlRequest from the station thread
        self.first_heartbeat_s: float | None = None
        flight_duration_s = scenario.flight_duration_s
        self.vehicle_side = Vehicle(self.vehicle, self.gcs, self.streamer, self.counters,
                                    track_s=SCALE_MAX * flight_duration_s + TRACK_SLACK_S, system=system)
        self.announcer = Announcer(self.gcs, session, flight_duration_s, self.t_start)
        self.station = StationInput(self.gcs, self.vehicle_side, self.announcer, session, store, self.controls,
                                    self.counters, self.stats, flight_duration_s, settings.autostart)
        self.update = Update(session, correction_filter, store, self.announcer, self.stats)
        self.loop = TeachingLoop(settings, scenario, session, store, self.vehicle_side, self.streamer, self.announcer,
                                 self.station, self.controls, self.update, self.stop)

    def run(self) -> int:
        """Start the threads and run the session on this one; the exit code."""
        threads = [threading.Thread(target=f, name=n, daemon=True)
                   for f, n in ((lambda: self.vehicle_side.rx_loop(self.links_stop), "vehicle-rx"),
                                (lambda: self.station.rx_loop(self.links_stop), "gcs-rx"),
                                (self._publisher, "publisher"))]
        for t in threads:
            t.start()
        self.streamer.start()
        return self.loop.run()

    def _publisher(self) -> None:
        last_drops = -1
        n = 0
        out = self.announcer
        while not self.links_stop.wait(0.0 if n == 0 else 1.0):
            hb = companion_heartbeat()
            self.gcs.send(hb)
            self.vehicle.send(hb)
            if self.first_heartbeat_s is None:
                self.first_heartbeat_s = time.monotonic() - self.t_start
            out.publish_state()
            if n % 5 == 4:
                out.publish_theta_values()
            n += 1
            drops = self.dropped_total()
            if n % 5 == 0 and drops != last_drops and drops > 0:
                last_drops = drops
                out.nvf("rx_drop", drops)
                out.say(SEV_NOTICE, "drops " + " ".join(f"{k}={v}" for k, v in sorted(self.drop_counters().items())
                                                        if v)[:44])

    def drop_counters(self) -> dict[str, int]:
        """Everything dropped, by reason (link parse errors and the daemon's own checks)."""
        out = dict(self.counters)
        for ep in (self.gcs, self.vehicle):
            for k, v in dict(ep.counters).items():  # a copy: the rx threads add reasons as they come
                if k.startswith("rx_") and k not in ("rx_datagrams", "rx_msgs") and (ep, k) != (self.vehicle, UNKNOWN):
                    out[f"{ep.name}_{k}"] = v
        return out

    def vehicle_unknown_messages(self) -> int:
        """Messages from the autopilot outside the common dialect (PX4 streams some of its own):
        ignored, as MAVLink has a component do with a message it cannot decode, and not a drop."""
        return int(self.vehicle.counters.get(UNKNOWN, 0))

    def dropped_total(self) -> int:
        """The sum of drop_counters()."""
        return sum(self.drop_counters().values())

    def stream_stats(self) -> dict:
        """Setpoint intervals (ms, wall and vehicle clock): median and p99 of the whole run."""
        wall = np.diff(np.array(self.streamer.send_wall_s)) * 1e3
        veh = np.diff(np.array(self.streamer.send_vehicle_ms, dtype=float))
        out = {"setpoints": self.streamer.sent}
        for name, d in (("wall", wall), ("vehicle", veh)):
            d = d[(d > 0) & (d < 1000)]
            if d.size:
                out[f"{name}_ms"] = {"median": round(float(np.median(d)), 2), "p99": round(float(np.quantile(d, 0.99)), 2)}
        return out

    def close(self) -> None:
        """Stop the threads and close the links and the journal (logs the stream's statistics)."""
        log.info("stream %s, first heartbeat %.3f s, drops %s, vehicle messages outside the common dialect "
                 "(ignored) %d", self.stream_stats(), self.first_heartbeat_s or math.nan, self.drop_counters(),
                 self.vehicle_unknown_messages())
        self.stop.set()
        self.links_stop.set()
        self.streamer.stop()
        time.sleep(0.15)
        self.vehicle.close()
        self.gcs.close()
        self.store.close()


def main(argv: list[str] | None = None) -> int:
    """Entry point of `lfc companion`."""
    settings = DaemonSettings.parse(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.DEBUG if settings.verbose else logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(message)s")
    from companion.core.cost import cost_family
    from companion.filter import DEFAULT_MODEL_PATH, CorrectionFilter, FilterError, PassThroughFilter
    from companion.core.planner import PlannerError
    from companion.core.scenario import ScenarioError, load_scenario
    from companion.core.teaching import TeachingSession

    try:
        correction_filter = (CorrectionFilter.load(settings.filter_model or DEFAULT_MODEL_PATH) if settings.filter == "on"
                             else PassThroughFilter())
        scenario = load_scenario(settings.scenario)
        key = load_signing_key(settings.signing_key_path) if settings.signing_key_path else None
        vehicle_key = load_signing_key(settings.vehicle_signing_key_path) if settings.vehicle_signing_key_path else None
        store = Store(settings.state_path)
        store.check_readable()
    except FilterError as err:
        print(f"lfc companion: error: {err}\n(refusing to start; `--filter off` runs without the filter)",
              file=sys.stderr)
        return 2
    except (ScenarioError, LinkError, StoreError) as err:
        print(f"lfc companion: error: {err}", file=sys.stderr)
        return 2
    try:
        meta = store.meta()
        if "cost" in meta:  # a session journaled before the learner was: the cutting plane taught it
            meta.setdefault("learner", "cutting-plane")
        # without --learner a journal resumes with its own learner (an upgrade keeps the session)
        settings = replace(settings, learner=settings.resolved_learner(meta.get("learner")))
        want = {"scenario": scenario.name, "cost": settings.cost, "learner": settings.learner}
        for name, value in want.items():
            if name in meta and meta[name] != value:
                print(f"lfc companion: error: state file {settings.state_path} is a session of {name} {meta[name]!r}, "
                      f"not {value!r}", file=sys.stderr)
                return 2
        # the same name is not the same task: a journal from before the fingerprint takes this one
        if meta.get("scenario_sha256", scenario.fingerprint) != scenario.fingerprint:
            print(f"lfc companion: error: state file {settings.state_path} is a session of another scenario "
                  f"{scenario.name!r} (its numbers have changed since: region, start, target, gates or "
                  f"weights); use a new --state file", file=sys.stderr)
            return 2
        family = cost_family(settings.cost)
        store.check_weights(family.omega0_lo, family.omega0_hi)  # before anything is written to it
        for name, value in want.items():
            store.set_meta(name, value)
        store.set_meta("scenario_sha256", scenario.fingerprint)
        store.set_meta("filter", settings.filter)
    except StoreError as err:  # e.g. a journal we may read but not write
        print(f"lfc companion: error: {err}", file=sys.stderr)
        return 2
    try:
        session = TeachingSession(scenario, settings.cost, learner=settings.learner)
    except PlannerError as err:  # no finite first plan, not even hovering: the scenario cannot be flown
        print(f"lfc companion: error: cannot plan for scenario {scenario.name}: {err}", file=sys.stderr)
        return 2
    try:
        daemon = Daemon(settings, scenario, session, correction_filter, store, key, vehicle_key)
    except LinkError as err:
        print(f"lfc companion: error: {err}", file=sys.stderr)
        return 2

    def _on_signal(signum, _frame):
        daemon.stop.set()

    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, _on_signal)
    log.info("lfc companion: vehicle %s, station %s, state %s, filter %s, learner %s", settings.vehicle_url,
             settings.gcs_url, settings.state_path, settings.filter, settings.learner)
    rc = 1
    try:
        rc = daemon.run()
        return rc
    finally:
        daemon.close()
        if store.abandoned:  # the journal's shared memory went unwritable: closing it would be a SIGBUS
            log.error("the journal %s could not be closed (its -shm is not writable): exiting without it", settings.state_path)
            logging.shutdown()
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(rc if rc else 2)


if __name__ == "__main__":
    sys.exit(main())
