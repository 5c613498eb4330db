"""The teaching loop (paper Fig. 1): fly the plan of theta_k, time-scaled within the vehicle's
limits, take the human's corrections while it flies, decide them after the flight
(companion.daemon.teaching_update), return to the start clear of the gates, fly again, until the
operator finishes or aborts, a flight passes the gate check, or --max-flights is reached; then
return and land. Runs on the main thread. Its failure handling (a lost station or vehicle, a pilot
override, a refused handshake, a journal that cannot be written) is in docs/design.md, "Bad input
and faults".
"""
from __future__ import annotations

import enum
import logging
import math
import queue
import threading
import time

import numpy as np

from companion.daemon import protocol as pr
from companion.daemon.announce import SEV_INFO, SEV_NOTICE, SEV_WARNING, Announcer
from companion.daemon.corrections import GCS_LOST_S, FlightWindow, StationInput
from companion.daemon.handshake import OffboardHandshake
from companion.daemon.link import mavlink
from companion.daemon.offboard import (Streamer, hold, min_jerk_path, path_clear_of_frames, return_waypoints,
                                RETURN_SPEED_M_S, TAKEOFF_SPEED_M_S)
from companion.core.scenario import GateCheck
from companion.daemon.store import Store, StoreError
from companion.daemon.settings import DaemonSettings
from companion.daemon.teaching_update import Update
from companion.daemon.time_scale import flight_time_scale, scaled_reference, tracking_summary
from companion.daemon.vehicle import (HandshakeRefused, PilotOverride, Vehicle, VehicleLost,
                               override_of)
from companion.daemon.vehicle_params import PX4_DEFAULT_LIMITS, read_limits

FLIGHT_LEAD_S = 0.3  # vehicle time between announcing a flight and its start
PRESS_GRACE_S = 0.6  # vehicle time after a flight's end during which its presses are still taken
PRESS_GRACE_WALL_S = 0.3  # ... and at least this much wall time
SETTLE_TOL_M = 0.5
START_TOL_M = 1.5  # a flight starts only this close to the scenario's start (its plan's x_0)
LEFT_REGION_WARN_M = 1.0  # the vehicle this far out of the scenario region is announced (once per excursion)
log = logging.getLogger("lfc.companion")


class SessionEnded(Exception):
    """Abort / finish requested while waiting."""

    def __init__(self, action: pr.Action) -> None:
        super().__init__(action.name)
        self.action = action


class Ending(enum.Enum):
    """How the teaching ends: what is left to do with the vehicle."""

    RETURN = "return to the start and land"  # finish, success, --max-flights
    LAND_HERE = "land where it is"  # abort
    PILOT = "leave it to the pilot"  # finish while the pilot has the vehicle


class TeachingLoop:
    """Flights, their decisions and the failure handling, from the journal's state to landing."""

    def __init__(self, settings: DaemonSettings, scenario, session, store: Store, vehicle: Vehicle, streamer: Streamer,
                 announcer: Announcer, station: StationInput, controls: queue.Queue, update: Update,
                 stop: threading.Event) -> None:
        self.settings = settings
        self.scenario = scenario
        self.session = session
        self.store = store
        self.vehicle = vehicle
        self.streamer = streamer
        self.announcer = announcer
        self.station = station
        self.controls = controls  # ControlRequest from the station thread
        self.update = update
        self.stop = stop
        self.success = False
        self.journal_error: str | None = None  # the journal could not be written: the session stopped
        self.finish_requested = False
        self.relearn_requested = False
        self.open_flight: int | None = None  # the flight begun in the journal and not yet ended
        self.outside_region = False  # the vehicle is out of the region by more than LEFT_REGION_WARN_M (announced)
        self.guard_since: float | None = None  # watching for a pilot override since (monotonic), None: not
        self.needs_handshake = False  # after a lost vehicle: its state is not known until a handshake
        self.px4 = OffboardHandshake(vehicle, lambda until_s: self.wait_vehicle(until_s))
        self.limits = None  # the autopilot's VehicleLimits, read at the first handshake

    def run(self) -> int:
        """The session: resume, wait for start, teach, return and land; the exit code."""
        out = self.announcer
        try:
            k = self.resume()
            out.publish_theta()
            # a resume may have decided a flight cut short (UPDATING): from here the companion waits
            # for the operator's start, and every heartbeat says so to a station that joins late
            out.set_state(pr.State.IDLE)
            while not self.station.started:
                if self.stop.wait(0.1):
                    return 0
                self._poll_controls()
            ending = self._teach(k)
            if ending is Ending.RETURN and not self.fly_return_safely():
                ending = Ending.PILOT
            if ending is not Ending.PILOT:
                self.land()
        except SessionEnded:
            pass
        except StoreError as err:  # what is taught from here on could not be kept: stop and land
            self.journal_error = str(err)
            log.error("%s: the session stops and the vehicle lands", err)
            out.say(SEV_WARNING, "journal write failed: landing")
            self._land_after_journal_error()
        finally:
            with self.station.press_lock:  # an abort or a stop mid-flight: no press is taken any more
                w = self.station.window
                self.station.window = FlightWindow(w.k, w.t0_boot_ms, w.duration_s, False)
            out.set_state(pr.State.DONE)
            try:
                self.store.event("done", f"success={self.success}")
            except StoreError as err:
                self.journal_error = self.journal_error or str(err)
            out.say(SEV_INFO, f"lfc: done, success={int(self.success)}")
        if self.journal_error is not None:
            return 2
        if self.settings.exit_on_done:
            time.sleep(0.3)
            return 0 if self.success else 1
        self.stop.wait()
        return 0

    def resume(self) -> int:
        """The journal's session rebuilt; the next flight number. A session that had already ended
        (a flight passed, or the operator finished) only returns and lands after the operator's start."""
        k = self.update.resume()
        ended = self.update.journaled_end()
        if ended is not None:
            self.success, why = ended
            self.finish_requested = True
            self.store.event("resume_ended", why)
            self.announcer.say(SEV_NOTICE, f"session over ({why}): start returns, lands"[:50])
        return k

    def _land_after_journal_error(self) -> None:
        """Land where the vehicle is if the companion flies it (after a handshake, no override since)."""
        if self.guard_since is None:
            return  # not the companion's to land: before the handshake, or the pilot has it
        try:
            self.check_override()
            self.land()
        except (VehicleLost, PilotOverride, HandshakeRefused, SessionEnded) as err:
            log.error("no landing after the journal error: %s", err)

    def fly_return_safely(self) -> bool:
        """The way back to the start, unless the vehicle is lost; False if the pilot took over on
        the way (the session ends then: no landing, the vehicle is the pilot's)."""
        try:
            self.fly_return()
        except VehicleLost:
            pass
        except PilotOverride as err:
            self.on_pilot_override(err, self.announcer.flight_k)
            self.announcer.say(SEV_NOTICE, "session ends: the vehicle is the pilot's")
            return False
        return True

    def _teach(self, k: int) -> Ending:
        """Flights until success, finish, max flights or abort; what is left to do with the vehicle."""
        while True:
            try:
                if not self.station.started:  # after a pilot override: the operator's start again
                    if not self.hold_for_operator():
                        return Ending.PILOT
                    self.handshake()
                elif self.needs_handshake or not self._at_start_ready():
                    self.handshake()
                self.needs_handshake = False
                while not self.stop.is_set():
                    if self.finish_requested or k > self.settings.max_flights:  # after a flight cut short
                        return Ending.RETURN
                    if self.relearn_requested:
                        self.relearn_requested = False
                        self.update.relearn()
                    if not self.station.alive() and self.settings.gcs_required:
                        self.hold_for_station()
                    self.ensure_at_start(k)
                    chk = self.fly_flight(k)
                    if self.settings.success == "plan":
                        chk = self.session.check(self.session.plan)
                    self.success = chk.success
                    if self.success:  # its presses are journaled but no longer taught
                        self.store.decide_flight(k, [(p.seq, "ignored", None, None, None)
                                                     for p in self.store.presses(flight=k)], [],
                                                 self.session.plan.theta)
                        self.announcer.say(SEV_NOTICE, f"success on flight {k}")
                        return Ending.RETURN
                    self.update.decide(k)
                    if self.finish_requested or k >= self.settings.max_flights:
                        return Ending.RETURN
                    k += 1
                    self.fly_return()
            except VehicleLost as err:
                k = self.on_vehicle_lost(err, k)
                self.needs_handshake = True
            except (PilotOverride, HandshakeRefused) as err:
                k = self.on_pilot_override(err, k)
            except SessionEnded as end:
                if end.action == pr.Action.ABORT:
                    return Ending.LAND_HERE
                raise

    def hold_for_station(self) -> None:
        """Ground station lost (the flight before is finished): hold at the start until it is back."""
        self.announcer.set_state(pr.State.HOLDING)
        self.announcer.say(SEV_WARNING, "station lost: holding at the start")
        self.store.event("gcs_lost", f"no station heartbeat for {GCS_LOST_S:g} s, holding before flight "
                                     f"{self.announcer.flight_k + 1}")
        while not self.wait_vehicle(0.0, cond=self.station.alive, timeout_wall_s=60.0):
            pass
        self.store.event("gcs_back", "station heartbeat again")
        self.announcer.say(SEV_NOTICE, "station back")

    def on_vehicle_lost(self, err: VehicleLost, k: int) -> int:
        """Vehicle link lost: stop streaming; a flight cut short is ended "interrupted" and its
        presses decided (as on a resume); wait for telemetry. The stream stopped with the link, so
        PX4's offboard-loss failsafe holds or lands the vehicle (a rebooted autopilot is disarmed):
        as after a pilot override, the autopilot has it, and nothing is switched or armed until the
        operator's start, then the handshake: a vehicle its failsafe landed is never re-armed and
        flown by the companion alone. Returns the next flight."""
        self.announcer.say(SEV_WARNING, f"vehicle lost: {err}"[:50])
        self.store.event("vehicle_lost", str(err))
        self.guard_since = None
        self.streamer.set_reference(None)
        k = self._end_cut_short(k)
        while not self.vehicle.alive():
            if self.stop.wait(0.2):
                raise SessionEnded(pr.Action.ABORT)
            self._poll_controls()
        self.vehicle.flown.clear()
        self.vehicle.rebooted = False
        if self.station.started:  # the stream stopped with the link: PX4's failsafe has the vehicle now
            self.station.started = False
            self.announcer.set_state(pr.State.OVERRIDDEN)
            then = "start resumes"
        else:
            then = "waiting for start (pilot override)"
        self.store.event("vehicle_back", f"telemetry again: {then}")
        self.announcer.say(SEV_WARNING, f"vehicle back: {then}"[:50])
        return k

    def _end_cut_short(self, k: int) -> int:
        """Close the press window; a flight begun and not ended is ended "interrupted" and its
        presses are decided (as on a resume). Returns the next flight."""
        with self.station.press_lock:
            self.station.window = FlightWindow(k, 0, 0.0, False)
        if self.open_flight is not None:
            cut_short, self.open_flight = self.open_flight, None
            self.store.end_flight(cut_short, "interrupted", None, None, None, False)
            self.update.decide(cut_short, whole_flight=False)
            k = cut_short + 1
        return k

    def on_pilot_override(self, err: PilotOverride | HandshakeRefused, k: int) -> int:
        """The vehicle left OFFBOARD or was disarmed (RC or GCS mode switch, PX4 failsafe): PX4's
        rule is that the pilot wins, so the companion stops what it flew at once and never fights
        it. A flight cut short is ended "interrupted" and its presses decided (as on a vehicle
        loss); the station is told; no DO_SET_MODE or arm goes to the vehicle until the operator
        sends USER_2 start (then the handshake as after a vehicle loss, and the next flight). The
        operator's finish ends the session leaving the vehicle to the pilot; abort lands it.

        The setpoint stream goes on, as a hold at the vehicle's own position while it is out of
        OFFBOARD (`_hold_here`): PX4 applies offboard setpoints only in OFFBOARD, so outside it
        they are ignored, and a live stream is what lets the pilot switch back to OFFBOARD (PX4
        refuses OFFBOARD without one); the vehicle then holds where the pilot left it, not where
        the override began. A refused handshake (HandshakeRefused) is handled the same way: the
        autopilot keeps the vehicle until the operator's start asks again. Returns the next flight."""
        flight = self.open_flight
        self.guard_since = None
        self.station.started = False  # the operator's USER_2 start is needed to fly again
        self.store.event(err.event, f"{err}" + (f"; flight {flight} interrupted" if flight is not None
                                                 else f"; in state {self.announcer.state.name.lower()}"))
        self.announcer.say(SEV_WARNING, err.station_text()[:50])
        self.announcer.set_state(pr.State.OVERRIDDEN)
        self._hold_here()
        return self._end_cut_short(k)

    def hold_for_operator(self) -> bool:
        """After a pilot override: send the vehicle nothing but the hold stream until the operator's
        USER_2 start (True: re-handshake) or finish (False); abort raises SessionEnded. A press now
        is denied (not flying), as between flights."""
        self.announcer.set_state(pr.State.OVERRIDDEN)
        while not self.station.started:
            if self.stop.wait(0.1):
                raise SessionEnded(pr.Action.ABORT)
            self._poll_controls()
            if self.finish_requested:
                self.store.event("finish_after_override", "the vehicle stays the pilot's: no return, no landing")
                return False
            self.vehicle.time_s()  # quiet or rebooted: VehicleLost (stops the stream; held again when back)
            self._hold_here()
        self.store.event("resume_after_override", "operator start: re-handshake")
        self.announcer.say(SEV_NOTICE, "operator start: re-handshake")
        return True

    def _hold_here(self) -> None:
        """While the vehicle is out of OFFBOARD (or disarmed), stream a hold at its position; in
        OFFBOARD (the pilot switched back) keep the last hold point, where it is held."""
        s, vs = self.vehicle.snapshot, self.vehicle.status
        if s is not None and (vs is None or override_of(vs, -math.inf) is not None):
            self.streamer.set_reference(hold(s.pos_enu_m, ground_ok=True))

    def check_override(self) -> None:
        """PilotOverride if a heartbeat since the handshake says the vehicle is out of OFFBOARD or
        disarmed (VehicleLost if it rebooted instead)."""
        if self.guard_since is not None:
            reason = self.vehicle.override(self.guard_since)
            if reason is not None:
                raise PilotOverride(reason)

    def _at_start_ready(self) -> bool:
        vs = self.vehicle.status
        return (vs is not None and override_of(vs, -math.inf) is None and self.streamer.reference is not None
                and self.vehicle.alive())

    # ------------------------------------------------------------------ waiting
    def _poll_controls(self) -> None:
        """Apply queued controls; abort raises at once, finish is remembered (ends after this flight)."""
        while True:
            try:
                req = self.controls.get_nowait()
            except queue.Empty:
                return
            if req.action == pr.Action.ABORT:
                raise SessionEnded(pr.Action.ABORT)
            if req.action == pr.Action.FINISH:
                self.finish_requested = True
            elif req.action in (pr.Action.UNDO, pr.Action.RESET):
                self.relearn_requested = True

    def wait_vehicle(self, until_s: float, wall_min_s: float = 0.0, cond=None, timeout_wall_s: float = 120.0) -> bool:
        """Wait until vehicle time >= until_s (and cond()), handling controls; False on timeout."""
        wall0 = time.monotonic()
        while True:
            if self.stop.is_set():
                raise SessionEnded(pr.Action.ABORT)
            self._poll_controls()
            self.check_override()
            self._watch_region()
            now = time.monotonic()
            if (self.vehicle.time_s() >= until_s and now - wall0 >= wall_min_s
                    and (cond is None or cond())):
                return True
            if now - wall0 > timeout_wall_s:
                return False
            time.sleep(0.005)

    def _watch_region(self) -> None:
        """Announce (and journal) the vehicle leaving the scenario region by more than LEFT_REGION_WARN_M,
        once per excursion: the setpoints are fenced, but a vehicle can still overshoot them."""
        snap = self.vehicle.snapshot
        if snap is None:
            return
        out_m = self.scenario.distance_outside_m(snap.pos_enu_m)
        if out_m > LEFT_REGION_WARN_M and not self.outside_region:
            self.outside_region = True
            self.store.event("left_region", f"{out_m:.2f} m out at {np.round(snap.pos_enu_m, 2).tolist()}")
            self.announcer.say(SEV_WARNING, f"vehicle {out_m:.1f} m out of the region"[:50])
        elif out_m <= 0.5 * LEFT_REGION_WARN_M:
            self.outside_region = False

    def near(self, pos, tol_m: float = SETTLE_TOL_M) -> bool:
        """The vehicle within tol_m of `pos` and nearly still."""
        s = self.vehicle.snapshot
        return s is not None and math.dist(s.pos_enu_m, tuple(pos)) < tol_m and math.hypot(*s.vel_enu_m_s) < 0.5

    # ------------------------------------------------------------------ flying
    def handshake(self) -> None:
        """PX4 offboard: stream first, then OFFBOARD, then arm; take off to the start point (from
        then on a pilot override is watched for)."""
        self.guard_since = None
        self.announcer.set_state(pr.State.STARTING)
        while not self.vehicle.alive():
            if self.stop.wait(0.1):
                raise SessionEnded(pr.Action.ABORT)
        if self.limits is None:  # once: the plans are flown time-scaled within them (companion.daemon.time_scale)
            self.limits = read_limits(self.vehicle)
            self.store.event("vehicle_limits", self.limits.describe())
        here = np.asarray(self.vehicle.snapshot.pos_enu_m, dtype=float)
        outside_m = self.scenario.distance_outside_m(here)
        if outside_m > self.settings.max_takeover_m:  # before anything is sent to the vehicle
            raise HandshakeRefused(f"vehicle {outside_m:.0f} m off the region")
        waypoints, speed = self._to_start(here)
        if not path_clear_of_frames(self.scenario, min_jerk_path(waypoints, 0.0, speed).positions()):  # under a gate
            raise HandshakeRefused("the way up to the start crosses a gate frame: move the vehicle clear")
        self.streamer.set_reference(hold(here, ground_ok=True))  # on the ground: stays there
        self.px4.enter_offboard_and_arm()
        self.guard_since = time.monotonic()  # heartbeats from now on show what its answers did
        start = self.scenario.start_pos_enu_m
        waypoints, speed = self._to_start(self.vehicle.snapshot.pos_enu_m)
        ref = min_jerk_path(waypoints, self.vehicle.time_s() + 0.1, speed, label="takeoff", ground_ok=True)
        self.streamer.set_reference(ref)
        self.wait_vehicle(ref.end_s, cond=lambda: self.near(start), timeout_wall_s=60.0)
        self.store.event("handshake", "offboard, armed, at start")

    def _to_start(self, here) -> tuple[list, float]:
        """Waypoints and speed from `here` to the start: up to the start's height, then straight
        in if that is close, else the way back clear of the gate frames (after a re-handshake
        the vehicle may be anywhere)."""
        start = np.asarray(self.scenario.start_pos_enu_m, dtype=float)
        up = np.array([here[0], here[1], max(here[2], start[2])])
        if np.linalg.norm(up - start) < 1.0:
            return [np.asarray(here, dtype=float), up, start], TAKEOFF_SPEED_M_S
        return [np.asarray(here, dtype=float)] + return_waypoints(self.scenario, up), RETURN_SPEED_M_S

    def fly_return(self) -> None:
        """Back to the start, clear of the gate frames."""
        self.announcer.set_state(pr.State.RETURNING)
        start = self.scenario.start_pos_enu_m
        if self.near(start, 1.0):
            ref = min_jerk_path([self.vehicle.snapshot.pos_enu_m, start], self.vehicle.time_s() + 0.05,
                                RETURN_SPEED_M_S)
        else:
            ref = min_jerk_path(return_waypoints(self.scenario, self.vehicle.snapshot.pos_enu_m),
                                self.vehicle.time_s() + 0.05, RETURN_SPEED_M_S, label="return")
        self.streamer.set_reference(ref)
        self.wait_vehicle(ref.end_s, cond=lambda: self.near(start), timeout_wall_s=60.0)

    def ensure_at_start(self, k: int) -> None:
        """Flight k's plan begins at the scenario's start: if the way there ended elsewhere (its
        wait timed out), fly back again, telling the station, rather than jump the setpoint."""
        start = self.scenario.start_pos_enu_m
        while True:
            self.vehicle.time_s()  # VehicleLost when quiet: no position to judge by
            off_m = math.dist(self.vehicle.snapshot.pos_enu_m, tuple(start))
            if off_m <= START_TOL_M:
                return
            self.announcer.say(SEV_WARNING, f"{off_m:.1f} m from the start: flying back"[:50])
            self.store.event("not_at_start", f"{off_m:.2f} m from the start before flight {k}")
            self.fly_return()

    def fly_flight(self, k: int) -> GateCheck:
        """Fly the plan of theta_k; the gate check of the positions flown (journaled with them)."""
        self.check_override()  # the pilot may have taken over since the last wait
        out = self.announcer
        plan = self.session.plan
        learner = self.session.learner
        self.store.begin_flight(k, plan.theta, learner.volume, len(learner.cuts), plan.status, plan.ok, plan.x, plan.u)
        self.open_flight = k
        # flown s times slower than planned, within the autopilot's limits (a press at flown t: plan t / s)
        scale, limit = flight_time_scale(plan.x, self.scenario.dt_s, self.limits or PX4_DEFAULT_LIMITS,
                                         self.settings.time_scale)
        self.store.set_time_scale(k, scale, limit)
        t0_s = self.vehicle.time_s() + FLIGHT_LEAD_S
        t0_ms = int(round(t0_s * 1e3))
        ref = scaled_reference(plan.x, self.scenario.dt_s, scale, t0_ms * 1e-3, label=f"flight {k}",
                               preview_s=self.settings.setpoint_preview_s, drag_ff_per_s=self.settings.drag_ff_per_s)
        self.store.set_flight_start(k, t0_ms)
        out.flight_k, out.t0_boot_ms = k, t0_ms
        out.flight_duration_s = scale * self.scenario.flight_duration_s
        self.station.window = FlightWindow(k, t0_ms, out.flight_duration_s, True, scale)
        self.streamer.set_reference(ref)
        out.set_state(pr.State.FLYING, announce=True)  # each flight is announced (its number and start)
        end_s = ref.end_s
        self.wait_vehicle(end_s + PRESS_GRACE_S, wall_min_s=0.0)
        wall_end = time.monotonic()
        while time.monotonic() - wall_end < PRESS_GRACE_WALL_S:
            self._poll_controls()
            time.sleep(0.01)
        with self.station.press_lock:
            self.station.window = FlightWindow(k, t0_ms, out.flight_duration_s, False, scale)
        track = [(t, p) for t, p in list(self.vehicle.flown) if t0_ms <= t <= end_s * 1e3 + 1e-6]
        flown = np.array([p for _, p in track], dtype=float)
        chk = self.scenario.check(flown)  # fewer than 2 samples: nothing passed
        tracked, tracked_line = tracking_summary(k, scale, limit, ref, track)
        self.store.set_tracking(k, tracked.rms_m, tracked.max_m, tracked.samples)
        self.store.end_flight(k, "flown", flown, chk.gates_passed, chk.landing_error_m, chk.success)
        self.open_flight = None
        out.say(SEV_INFO, f"flight {k}: gates {''.join('Y' if g else 'n' for g in chk.gates_passed)} "
                          f"land {chk.landing_error_m:.2f} m")
        log.info("%s", tracked_line)
        return chk

    def land(self) -> None:
        """MAV_CMD_NAV_LAND where the vehicle is; wait until it reports landed."""
        self.guard_since = None  # LAND leaves OFFBOARD
        self.announcer.set_state(pr.State.LANDING)
        result = self.vehicle.command(mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, float("nan"), float("nan"), float("nan"),
                                      float("nan"))
        if result == pr.ACCEPTED:
            log.info("land accepted: the vehicle lands")
            self.streamer.set_reference(None)
            try:
                self.wait_vehicle(0.0, cond=lambda: (self.vehicle.status is not None
                                                     and self.vehicle.status.landed_state == 1),
                                  timeout_wall_s=60.0)
            except (VehicleLost, SessionEnded):
                pass
        else:
            self.announcer.say(SEV_WARNING, f"land refused ({result})")
