"""`lfc companion`: the companion-computer daemon (paper Fig. 1 over MAVLink).

    lfc companion [--vehicle URL] [--gcs URL] [--state PATH] [--scenario NAME] [--filter on|off]
                  [--signing-key FILE] [--autostart] [--max-flights K] [--success flown|plan]
                  [--exit-on-done]

Fly the plan of theta_k; while it flies, each key press from the ground station
(README.md, "Correction protocol") is journaled, acknowledged and placed on the plan's time step at
which it was made; after the flight the filter decides on the held presses, accepted
ones become cuts, theta_{k+1} is the ellipsoid's centre, re-plan, return to the start
clear of the gates, fly again, until the operator finishes or aborts, the flight passes
the gate check (`--success`: the flown trajectory, default, or the plan), or
--max-flights is reached.

Threads: vehicle rx (telemetry in, forwarded to the station, wakes the streamer), station
rx (validates, journals and acknowledges presses, forwards the station's messages for the
vehicle), the setpoint streamer (companion.offboard), the publisher (1 Hz heartbeat and
state), and the main thread (the session). They share immutable snapshots and queues.

Exit codes: 0 done (success with --exit-on-done; SIGTERM), 1 done without success, 2 bad
input (bad model: use --filter off; bad scenario, state file or URL).
"""
from __future__ import annotations

import argparse
import collections
import logging
import math
import queue
import signal
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np

from companion import protocol as pr
from companion.link import (Endpoint, LinkError, SourceRates, command_ack, companion_heartbeat, load_signing_key,
                            mavlink, named_value_float, statustext)
from companion.offboard import (Reference, Streamer, VehicleSnapshot, hold, min_jerk_path, ned_to_enu,
                                return_waypoints, RETURN_SPEED_M_S, TAKEOFF_SPEED_M_S)
from companion.store import Store, StoreError

log = logging.getLogger("lfc.companion")

VEHICLE_SYS_ID = 1
VEHICLE_COMP_ID = 1
VEHICLE_LOST_S = 2.0  # wall: no telemetry for this long -> vehicle link lost
REBOOT_JUMP_MS = 1000  # the vehicle's clock going back by more than this: it rebooted
GCS_LOST_S = 3.0  # wall: no station heartbeat for this long -> station lost
FLIGHT_LEAD_S = 0.3  # vehicle time between announcing a flight and its start
PRESS_GRACE_S = 0.6  # vehicle time after a flight's end during which its presses are still taken
PRESS_GRACE_WALL_S = 0.3  # ... and at least this much wall time
STREAM_WARMUP_S = 1.2  # vehicle time of setpoints before asking for OFFBOARD (PX4: ~1 s)
SETTLE_TOL_M = 0.5
FENCE_MARGIN_M = np.array([0.0, 0.0, 0.5])  # setpoints stay this far inside the region (above ground)
GCS_RATE_HZ, GCS_BURST = 200.0, 400.0  # messages per second taken from each sender on the station link
CMD_RATE_HZ, CMD_BURST = 50.0, 100.0  # commands per second for the companion, per sender
OFFBOARD_CUSTOM_MODE = 6 << 16
SEV_WARNING, SEV_NOTICE, SEV_INFO = 4, 5, 6


def _planner_failures() -> tuple[type[BaseException], ...]:
    """What a failed re-plan raises (the planner and ellipsoid stack is imported late)."""
    from companion.mve import MVEError
    from companion.planner import PlannerError

    return PlannerError, MVEError, ValueError, ArithmeticError, np.linalg.LinAlgError


class VehicleLost(RuntimeError):
    """The vehicle link went quiet."""


class SessionEnded(Exception):
    """Abort / finish requested while waiting."""

    def __init__(self, action: pr.Action) -> None:
        super().__init__(action.name)
        self.action = action


@dataclass(frozen=True)
class FlightWindow:
    """Which flight takes presses now (replaced whole by the main thread)."""

    k: int
    t0_boot_ms: int
    duration_s: float
    open: bool


@dataclass(frozen=True)
class VehicleStatus:
    """What the vehicle's HEARTBEAT and EXTENDED_SYS_STATE last said (replaced whole):
    armed, PX4 custom_mode, MAV_LANDED_STATE, and the companion's monotonic time of the heartbeat."""

    armed: bool
    custom_mode: int
    landed_state: int
    wall_s: float


class Daemon:
    """The companion: links, streamer, journal and the teaching loop."""

    def __init__(self, args, scenario, session, correction_filter, store: Store, signing_key: bytes | None) -> None:
        self.args = args
        self.scenario = scenario
        self.session = session
        self.filter = correction_filter
        self.store = store
        self.vehicle = Endpoint(args.vehicle, VEHICLE_SYS_ID, pr.COMPANION_COMP_ID, name="vehicle")
        self.gcs = Endpoint(args.gcs, VEHICLE_SYS_ID, pr.COMPANION_COMP_ID, name="gcs", signing_key=signing_key)
        self.streamer = Streamer(self.vehicle, VEHICLE_SYS_ID, VEHICLE_COMP_ID,
                                 fence=(scenario.region_lo_m + FENCE_MARGIN_M, scenario.region_hi_m - FENCE_MARGIN_M))
        self.stop = threading.Event()
        self.t_start = time.monotonic()
        self.counters: collections.Counter = collections.Counter()  # what was dropped, by reason
        self.stats: collections.Counter = collections.Counter()  # what was taken
        self.controls: queue.Queue = queue.Queue()  # ControlRequest from the station thread
        self.vehicle_acks: queue.Queue = queue.Queue(maxsize=64)
        self.flown: collections.deque = collections.deque(maxlen=4000)  # (t_boot_ms, pos_enu)
        self.snapshot: VehicleSnapshot | None = None
        self.vstatus: VehicleStatus | None = None
        self.window = FlightWindow(0, 0, 0.0, False)
        self.press_lock = threading.Lock()
        self.state = pr.State.IDLE
        self.flight_k = 0
        self.t0_boot_ms = 0
        self.success = False
        self.last_gcs_hb = -math.inf
        self._gcs_rate = SourceRates(GCS_RATE_HZ, GCS_BURST)  # per sender address
        self._cmd_rate = SourceRates(CMD_RATE_HZ, CMD_BURST)
        self.flight_duration_s = (scenario.horizon_steps + 1) * scenario.dt_s
        self.started = bool(args.autostart)
        self.first_heartbeat_s: float | None = None
        self.vehicle_rebooted = False
        self.open_flight: int | None = None  # the flight begun in the journal and not yet ended

    # ------------------------------------------------------------------ output
    def boot_ms(self) -> int:
        return int((time.monotonic() - self.t_start) * 1e3)

    def say(self, severity: int, text: str) -> None:
        log.info("%s", text)
        self.gcs.send(statustext(severity, text))

    def nvf(self, name: str, value: float) -> None:
        self.gcs.send(named_value_float(self.boot_ms(), name, value))

    def set_state(self, state: pr.State) -> None:
        if state != self.state:
            self.state = state
            self.publish_state()
            self.say(SEV_INFO, f"lfc: {state.name.lower()}" + (f" {self.flight_k}" if state == pr.State.FLYING else ""))

    def publish_state(self) -> None:
        if self.state == pr.State.FLYING:
            self.nvf("fl_t0", self.t0_boot_ms * 1e-3)
            self.nvf("fl_dur", self.flight_duration_s)
        self.nvf("flight", self.flight_k)
        self.nvf("state", int(self.state))

    def publish_theta_values(self) -> None:
        """theta_k, the ellipsoid's volume and the cuts as NAMED_VALUE_FLOAT (also every 5 s, for late stations)."""
        for i, v in enumerate(self.session.theta):
            self.nvf(f"theta{i}", float(v))
        self.nvf("volume", float(self.session.learner.volume))
        self.nvf("cuts", len(self.session.learner.cuts))

    def publish_theta(self) -> None:
        self.publish_theta_values()
        th = ", ".join(f"{v:.2f}" for v in self.session.theta)
        self.say(SEV_INFO, f"theta{self.flight_k + 1} [{th}]")

    def _publisher(self) -> None:
        last_drops = -1
        n = 0
        while not self.stop.wait(0.0 if n == 0 else 1.0):
            hb = companion_heartbeat()
            self.gcs.send(hb)
            self.vehicle.send(hb)
            if self.first_heartbeat_s is None:
                self.first_heartbeat_s = time.monotonic() - self.t_start
            self.publish_state()
            if n % 5 == 4:
                self.publish_theta_values()
            n += 1
            drops = self.dropped_total()
            if n % 5 == 0 and drops != last_drops and drops > 0:
                last_drops = drops
                self.nvf("rx_drop", drops)
                self.say(SEV_NOTICE, "drops " + " ".join(f"{k}={v}" for k, v in sorted(self.drop_counters().items())
                                                         if v)[:44])

    def drop_counters(self) -> dict[str, int]:
        """Everything dropped, by reason (link parse errors and the daemon's own checks)."""
        out = dict(self.counters)
        for ep in (self.gcs, self.vehicle):
            for k, v in ep.counters.items():
                if k.startswith("rx_") and k not in ("rx_datagrams", "rx_msgs"):
                    out[f"{ep.name}_{k}"] = v
        return out

    def dropped_total(self) -> int:
        return sum(self.drop_counters().values())

    # ------------------------------------------------------------------ vehicle side
    def _vehicle_rx(self) -> None:
        while not self.stop.is_set():
            for msg in self.vehicle.receive(0.1):
                if msg.get_srcSystem() != VEHICLE_SYS_ID:
                    self.counters["vehicle_wrong_system"] += 1
                    continue
                self.gcs.forward(msg.get_msgbuf())
                kind = msg.get_msgId()
                if kind == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                    vals = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
                    if not all(math.isfinite(v) and abs(v) < 1e5 for v in vals):
                        self.counters["vehicle_bad_position"] += 1
                        continue
                    snap = VehicleSnapshot(int(msg.time_boot_ms), tuple(ned_to_enu(vals[:3])),
                                           tuple(ned_to_enu(vals[3:])), time.monotonic())
                    old = self.snapshot
                    if old is not None and snap.t_boot_ms + REBOOT_JUMP_MS < old.t_boot_ms:
                        self.vehicle_rebooted = True  # a new clock: the main thread re-handshakes
                        self.flown.clear()
                    self.snapshot = snap
                    self.flown.append((snap.t_boot_ms, snap.pos_enu_m))
                    self.streamer.tick(snap)
                elif kind == mavlink.MAVLINK_MSG_ID_HEARTBEAT and msg.get_srcComponent() == VEHICLE_COMP_ID:
                    old = self.vstatus
                    self.vstatus = VehicleStatus(bool(msg.base_mode & 128), int(msg.custom_mode),
                                                 old.landed_state if old else 0, time.monotonic())
                elif kind == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE and self.vstatus is not None:
                    v = self.vstatus
                    self.vstatus = VehicleStatus(v.armed, v.custom_mode, int(msg.landed_state), v.wall_s)
                elif kind == mavlink.MAVLINK_MSG_ID_COMMAND_ACK and msg.target_component == pr.COMPANION_COMP_ID:
                    try:
                        self.vehicle_acks.put_nowait(msg)
                    except queue.Full:
                        pass

    def vehicle_alive(self) -> bool:
        s = self.snapshot
        return s is not None and time.monotonic() - s.wall_s < VEHICLE_LOST_S

    def vehicle_time_s(self) -> float:
        s = self.snapshot
        if s is None or time.monotonic() - s.wall_s > VEHICLE_LOST_S:
            raise VehicleLost("no telemetry from the vehicle")
        if self.vehicle_rebooted:
            self.vehicle_rebooted = False
            raise VehicleLost("the vehicle rebooted")
        return s.t_boot_ms * 1e-3

    def command(self, command: int, *params: float, timeout_s: float = 1.0, tries: int = 5) -> int:
        """COMMAND_LONG to the vehicle; its COMMAND_ACK result (retries like MAVSDK); -1 on no answer."""
        p = list(params) + [0.0] * (7 - len(params))
        for attempt in range(tries):
            while not self.vehicle_acks.empty():
                self.vehicle_acks.get_nowait()
            self.vehicle.send(mavlink.MAVLink_command_long_message(VEHICLE_SYS_ID, VEHICLE_COMP_ID, command,
                                                                   attempt, *p))
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                try:
                    ack = self.vehicle_acks.get(timeout=0.05)
                except queue.Empty:
                    continue
                if ack.command == command:
                    return int(ack.result)
        return -1

    # ------------------------------------------------------------------ station side
    def _gcs_rx(self) -> None:
        while not self.stop.is_set():
            for msg in self.gcs.receive(0.1):
                now = time.monotonic()
                if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_HEARTBEAT and msg.type == mavlink.MAV_TYPE_GCS:
                    self.last_gcs_hb = now  # liveness before the rate limit: a flood must not starve it
                source = getattr(msg, "src_addr", None)
                if not self._gcs_rate.allow(source, now):
                    self.counters["gcs_rate_limited"] += 1
                    continue
                try:
                    self._on_gcs(msg, now)
                except (ValueError, TypeError, OverflowError, UnicodeError) as err:  # malformed field content
                    self.counters["gcs_invalid_field"] += 1
                    log.debug("dropped %s: %s", msg.get_type(), err)

    def _on_gcs(self, msg, now: float) -> None:
        kind = msg.get_msgId()
        tsys = getattr(msg, "target_system", None)
        tcomp = getattr(msg, "target_component", None)
        if tsys is not None and tsys not in (0, VEHICLE_SYS_ID):
            self.counters["gcs_wrong_target"] += 1
            return
        if tsys == VEHICLE_SYS_ID and tcomp == pr.COMPANION_COMP_ID:
            if kind == mavlink.MAVLINK_MSG_ID_COMMAND_LONG:
                if not self._cmd_rate.allow(getattr(msg, "src_addr", None), now):
                    self.counters["gcs_command_rate_limited"] += 1
                    return
                self._on_command(msg)
            else:
                self.counters["gcs_ignored_for_companion"] += 1
            return
        if tsys is None or tcomp in (0, VEHICLE_COMP_ID) or tcomp is None:
            self.vehicle.forward(msg.get_msgbuf())  # the station's messages for the vehicle
        else:
            self.counters["gcs_wrong_target"] += 1

    def _ack(self, msg, result: int, reason: pr.DenyReason = pr.DenyReason.NONE, seq: int = -1) -> None:
        self.gcs.send(command_ack(msg.command, result, int(reason), seq, msg.get_srcSystem(), msg.get_srcComponent()))

    def _on_command(self, msg) -> None:
        if msg.command == pr.MAV_CMD_USER_1:
            self._on_press(msg)
        elif msg.command == pr.MAV_CMD_USER_2:
            self._on_control(msg)
        else:
            self.counters["gcs_unsupported_command"] += 1
            self._ack(msg, pr.UNSUPPORTED)

    def _deny(self, msg, denied: pr.Denied) -> None:
        self.counters[f"denied_{denied.reason.name.lower()}"] += 1
        self._ack(msg, pr.DENIED, denied.reason, denied.seq)
        self.say(SEV_WARNING, f"denied: {denied.text}"[:50])

    def _on_press(self, msg) -> None:
        req = pr.parse_press(msg.param1, msg.param2, msg.param3, msg.param4, self.flight_duration_s)
        if isinstance(req, pr.Denied):
            self._deny(msg, req)
            return
        try:
            with self.press_lock:
                old = self.store.press(req.seq)
                if old is not None:  # a resend: acknowledged again, counted once
                    self.stats["press_resends"] += 1
                    self._ack(msg, pr.ACCEPTED, seq=req.seq)
                    return
                w = self.window
                if not w.open:
                    self._deny(msg, pr.Denied(pr.DenyReason.NOT_FLYING, "press while not flying", req.seq))
                    return
                if req.flight is not None and req.flight != w.k:
                    self._deny(msg, pr.Denied(pr.DenyReason.WRONG_FLIGHT, f"press for flight {req.flight}, "
                                              f"flying {w.k}", req.seq))
                    return
                snap = self.snapshot
                rx_ms = snap.t_boot_ms if snap is not None else None
                t_s = req.t_s
                if t_s is None:
                    t_s = max(0.0, (rx_ms - w.t0_boot_ms) * 1e-3) if rx_ms is not None else 0.0
                step = self.session.step_of(t_s)
                self.store.add_press(req.seq, w.k, int(req.key), t_s, step, rx_ms, msg.get_srcSystem(),
                                     msg.get_srcComponent())
        except StoreError as err:
            log.error("%s", err)
            self._deny(msg, pr.Denied(pr.DenyReason.STORE_FAILED, "journal write failed", req.seq))
            return
        self.stats["presses_received"] += 1
        self._ack(msg, pr.ACCEPTED, seq=req.seq)

    def _on_control(self, msg) -> None:
        req = pr.parse_control(msg.param1)
        if isinstance(req, pr.Denied):
            self._deny(msg, req)
            return
        a = req.action
        state = self.state
        if state == pr.State.DONE or (a == pr.Action.START and self.started):
            self._deny(msg, pr.Denied(pr.DenyReason.BAD_STATE, f"{a.name.lower()} in state {state.name.lower()}"))
            return
        try:
            if a == pr.Action.UNDO:
                if not self.store.undo_cut():
                    self._deny(msg, pr.Denied(pr.DenyReason.NOTHING_TO_UNDO, "nothing to undo"))
                    return
            elif a == pr.Action.RESET:
                self.store.reset_cuts()
            self.store.event("control", a.name.lower())
        except StoreError as err:
            log.error("%s", err)
            self._deny(msg, pr.Denied(pr.DenyReason.STORE_FAILED, "journal write failed"))
            return
        if a == pr.Action.START:
            self.started = True
        self.controls.put(req)
        self._ack(msg, pr.ACCEPTED)

    def gcs_alive(self) -> bool:
        return time.monotonic() - self.last_gcs_hb < GCS_LOST_S

    # ------------------------------------------------------------------ waiting
    def _poll_controls(self, during_flight: bool) -> None:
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
            self._poll_controls(True)
            now = time.monotonic()
            if (self.vehicle_time_s() >= until_s and now - wall0 >= wall_min_s
                    and (cond is None or cond())):
                return True
            if now - wall0 > timeout_wall_s:
                return False
            time.sleep(0.005)

    def near(self, pos, tol_m: float = SETTLE_TOL_M) -> bool:
        s = self.snapshot
        return s is not None and math.dist(s.pos_enu_m, tuple(pos)) < tol_m and math.hypot(*s.vel_enu_m_s) < 0.5

    # ------------------------------------------------------------------ flying
    def handshake(self) -> None:
        """PX4 offboard: stream first, then OFFBOARD, then arm; take off to the start point."""
        self.set_state(pr.State.STARTING)
        while not self.vehicle_alive():
            if self.stop.wait(0.1):
                raise SessionEnded(pr.Action.ABORT)
        here = self.snapshot.pos_enu_m
        self.streamer.set_reference(hold(here))
        t = self.vehicle_time_s()
        self.wait_vehicle(t + STREAM_WARMUP_S)
        vs = self.vstatus
        if vs is None or vs.custom_mode != OFFBOARD_CUSTOM_MODE:
            result = self.command(mavlink.MAV_CMD_DO_SET_MODE, 1 | (128 if vs and vs.armed else 0), 6, 0)
            if result != pr.ACCEPTED:
                raise VehicleLost(f"OFFBOARD refused (result {result})")
        if not (self.vstatus and self.vstatus.armed):
            result = self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            if result != pr.ACCEPTED:
                raise VehicleLost(f"arming refused (result {result})")
        start = self.scenario.start_pos_enu_m
        waypoints, speed = self._to_start(self.snapshot.pos_enu_m)
        ref = min_jerk_path(waypoints, self.vehicle_time_s() + 0.1, speed, label="takeoff")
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
        self.set_state(pr.State.RETURNING)
        start = self.scenario.start_pos_enu_m
        if self.near(start, 1.0):
            ref = min_jerk_path([self.snapshot.pos_enu_m, start], self.vehicle_time_s() + 0.05, RETURN_SPEED_M_S)
        else:
            ref = min_jerk_path(return_waypoints(self.scenario, self.snapshot.pos_enu_m),
                                self.vehicle_time_s() + 0.05, RETURN_SPEED_M_S, label="return")
        self.streamer.set_reference(ref)
        self.wait_vehicle(ref.end_s, cond=lambda: self.near(start), timeout_wall_s=60.0)

    def fly_flight(self, k: int) -> tuple[np.ndarray, object]:
        """Fly the plan of theta_k; returns the flown positions during the flight and its gate check."""
        plan = self.session.plan
        learner = self.session.learner
        self.store.begin_flight(k, plan.theta, learner.volume, len(learner.cuts), plan.status, plan.ok, plan.x, plan.u)
        self.open_flight = k
        t0_s = self.vehicle_time_s() + FLIGHT_LEAD_S
        t0_ms = int(round(t0_s * 1e3))
        ref = Reference(plan.x[:, 0:3], plan.x[:, 3:6], self.scenario.dt_s, t0_ms * 1e-3, label=f"flight {k}")
        self.store.set_flight_start(k, t0_ms)
        self.flight_k, self.t0_boot_ms = k, t0_ms
        self.window = FlightWindow(k, t0_ms, self.flight_duration_s, True)
        self.streamer.set_reference(ref)
        self.state = None  # force the announcement
        self.set_state(pr.State.FLYING)
        end_s = ref.end_s
        self.wait_vehicle(end_s + PRESS_GRACE_S, wall_min_s=0.0)
        wall_end = time.monotonic()
        while time.monotonic() - wall_end < PRESS_GRACE_WALL_S:
            self._poll_controls(True)
            time.sleep(0.01)
        with self.press_lock:
            self.window = FlightWindow(k, t0_ms, self.flight_duration_s, False)
        flown = np.array([p for t, p in list(self.flown) if t0_ms <= t <= end_s * 1e3 + 1e-6], dtype=float)
        chk = self.scenario.check(flown) if len(flown) >= 2 else self.scenario.check(np.zeros((0, 3)))
        self.store.end_flight(k, "flown", flown, chk.gates_passed, chk.landing_error_m, chk.success)
        self.open_flight = None
        self.say(SEV_INFO, f"flight {k}: gates {''.join('Y' if g else 'n' for g in chk.gates_passed)} "
                           f"land {chk.landing_error_m:.2f} m")
        return flown, chk

    def land(self) -> None:
        self.set_state(pr.State.LANDING)
        result = self.command(mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, float("nan"), float("nan"), float("nan"),
                              float("nan"))
        if result == pr.ACCEPTED:
            self.streamer.set_reference(None)
            try:
                self.wait_vehicle(0.0, cond=lambda: self.vstatus is not None and self.vstatus.landed_state == 1,
                                  timeout_wall_s=60.0)
            except (VehicleLost, SessionEnded):
                pass
        else:
            self.say(SEV_WARNING, f"land refused ({result})")

    # ------------------------------------------------------------------ learning
    def decide(self, k: int) -> None:
        """The filter's verdict on flight k's presses, their cuts, theta_{k+1}, the new plan (journaled)."""
        from companion.learner import CutOutcome
        from companion.session import Correction

        self.set_state(pr.State.UPDATING)
        presses = self.store.presses(flight=k)
        self.filter.flush()
        verdicts = []
        for p in presses:
            verdicts.extend(self.filter.push(p.key, p.t_s))
        verdicts.extend(self.filter.flush())
        by_time = collections.defaultdict(list)
        for p in presses:
            by_time[(p.key, p.t_s)].append(p.seq)
        rows, corrections = [], []
        for v in verdicts:
            seqs = by_time[(int(v.key), v.t_s)]
            seq = seqs.pop(0) if seqs else -1
            rows.append((seq, "accepted" if v.accepted else "rejected", float(v.probability),
                         None if v.next_key is None else int(v.next_key), v.interval_s))
            self.say(SEV_INFO, f"#{seq} {v.key.name} t={v.t_s:.2f} p={v.probability:.2f} "
                               f"{'accepted' if v.accepted else 'rejected'}")
            self.nvf("verdict", seq if v.accepted else -seq)
            if v.accepted:
                corrections.append(Correction(v.key, v.t_s, self.session.step_of(v.t_s)))
        plan_before = self.session.plan
        theta_at = plan_before.theta
        n_cuts = len(self.session.learner.cuts)
        try:
            outcomes, timing = self.session.update(corrections)
            log.info("update: %d corrections, %.0f ms", len(corrections), timing.iteration_ms)
        except _planner_failures() as err:
            # the cuts made before the failure stand (journaled below); the flown plan is kept
            outcomes = [CutOutcome(h, True, "applied") for h in self.session.learner.cuts[n_cuts:]]
            self.session.plan = plan_before
            self.planner_failed(f"{type(err).__name__}: {err}")
        cut_rows = [(o.hyperplane, o.accepted, o.reason) for o in outcomes if o.hyperplane is not None]
        for o in outcomes:
            if not o.accepted:
                self.say(SEV_WARNING, f"cut rejected: {o.reason}"[:50])
        self.session.plan = self._good_plan(self.session.plan, plan_before)
        self.store.decide_flight(k, rows, cut_rows, theta_at)
        self.publish_theta()

    def planner_failed(self, text: str) -> None:
        """Tell the station (STATUSTEXT) and the journal that the last good plan is kept."""
        self.stats["planner_failures"] += 1
        self.say(SEV_WARNING, f"planner failed, keeping plan: {text}"[:50])
        self.store.event("planner_failure", text)

    def _good_plan(self, plan, keep):
        """`plan` if it can be flown (finite, solved or at least a finite iterate), else `keep`."""
        if not (np.all(np.isfinite(plan.x)) and np.all(np.isfinite(plan.u))):
            self.planner_failed("non-finite plan")
            return keep
        if plan.status.startswith("kept_last_good"):
            self.planner_failed(plan.status)
            return keep
        if not plan.ok:
            self.say(SEV_WARNING, f"plan: {plan.status}"[:50])
        return plan

    def replan_or_keep(self) -> None:
        """Re-plan for theta_k (undo, reset, resume); on a planner failure keep the plan and say so."""
        before = self.session.plan
        try:
            plan = self.session.replan()
        except _planner_failures() as err:
            self.planner_failed(f"{type(err).__name__}: {err}")
            return
        self.session.plan = self._good_plan(plan, before)

    def relearn(self) -> None:
        """Undo / reset: rebuild Omega_k from the journal's active cuts and re-plan."""
        self.relearn_requested = False
        self.session.learner.restore(self.store.active_cuts())
        self.replan_or_keep()
        self.publish_theta()

    def resume(self) -> int:
        """Rebuild the session from the journal; returns the next flight number."""
        from companion.planner import PlanResult

        flights = self.store.flights()
        cuts = self.store.active_cuts()
        if cuts:
            outcomes = self.session.learner.restore(cuts)
            bad = [o for o in outcomes if not o.accepted]
            if bad:
                log.warning("resume: %d journaled cuts no longer apply", len(bad))
        if not flights:
            if cuts:
                self.replan_or_keep()
            return 1
        last = flights[-1]
        th = ", ".join(f"{v:.4f}" for v in self.session.theta)
        self.store.event("resume", f"theta=[{th}] cuts={len(self.session.learner.cuts)} last_flight={last.k} "
                                   f"outcome={last.outcome}")
        self.say(SEV_NOTICE, f"resumed: {len(self.session.learner.cuts)} cuts, flight {last.k}")
        self.flight_k = last.k
        if last.outcome != "decided" and last.plan_x is not None:
            # the interrupted flight: decide its journaled presses on the plan it flew
            self.session.plan = PlanResult(np.array(last.theta), last.plan_x, last.plan_u, math.nan, True,
                                           "journaled", 0, "", math.nan, 0.0)
            if last.outcome is None:
                self.store.end_flight(last.k, "interrupted", None, None, None, False)
            self.decide(last.k)
        else:
            self.replan_or_keep()
        return last.k + 1

    # ------------------------------------------------------------------ the loop
    def run(self) -> int:
        threads = [threading.Thread(target=f, name=n, daemon=True)
                   for f, n in ((self._vehicle_rx, "vehicle-rx"), (self._gcs_rx, "gcs-rx"),
                                (self._publisher, "publisher"))]
        for t in threads:
            t.start()
        self.streamer.start()
        self.finish_requested = False
        self.relearn_requested = False
        try:
            k = self.resume()
            self.publish_theta()
            while not self.started:
                if self.stop.wait(0.1):
                    return 0
                self._drain_idle_controls()
            aborted = self._teach(k)
            if not aborted:
                self.fly_return_safely()
            self.land()
        except SessionEnded:
            pass
        finally:
            self.set_state(pr.State.DONE)
            self.store.event("done", f"success={self.success}")
            self.say(SEV_INFO, f"lfc: done, success={int(self.success)}")
        if self.args.exit_on_done:
            time.sleep(0.3)
            return 0 if self.success else 1
        self.stop.wait()
        return 0

    def _drain_idle_controls(self) -> None:
        try:
            self._poll_controls(False)
        except SessionEnded:
            raise

    def fly_return_safely(self) -> None:
        try:
            self.fly_return()
        except VehicleLost:
            pass

    def _teach(self, k: int) -> bool:
        """Flights until success, finish, max flights; True if aborted (land where it is)."""
        while True:
            try:
                if not self._at_start_ready():
                    self.handshake()
                while not self.stop.is_set():
                    if self.finish_requested or k > self.args.max_flights:  # after a flight cut short
                        return False
                    if self.relearn_requested:
                        self.relearn()
                    if not self.gcs_alive() and not self.args.no_gcs_required:
                        self.hold_for_station()
                    _, chk = self.fly_flight(k)
                    plan_chk = self.session.check(self.session.plan)
                    self.success = chk.success if self.args.success == "flown" else plan_chk.success
                    if self.success:  # its presses are journaled but no longer taught
                        self.store.decide_flight(k, [(p.seq, "ignored", None, None, None)
                                                     for p in self.store.presses(flight=k)], [],
                                                 self.session.plan.theta)
                        self.say(SEV_NOTICE, f"success on flight {k}")
                        return False
                    self.decide(k)
                    if self.finish_requested or k >= self.args.max_flights:
                        return False
                    k += 1
                    self.fly_return()
            except VehicleLost as err:
                k = self.on_vehicle_lost(err, k)
            except SessionEnded as end:
                if end.action == pr.Action.ABORT:
                    return True
                raise

    def hold_for_station(self) -> None:
        """Ground station lost (the flight before is finished): hold at the start until it is back."""
        self.set_state(pr.State.HOLDING)
        self.say(SEV_WARNING, "station lost: holding at the start")
        self.store.event("gcs_lost", f"no station heartbeat for {GCS_LOST_S:g} s, holding before flight "
                                     f"{self.flight_k + 1}")
        while not self.wait_vehicle(0.0, cond=self.gcs_alive, timeout_wall_s=60.0):
            pass
        self.store.event("gcs_back", "station heartbeat again")
        self.say(SEV_NOTICE, "station back")

    def on_vehicle_lost(self, err: VehicleLost, k: int) -> int:
        """Vehicle link lost: stop streaming; a flight cut short is ended "interrupted" and its
        presses decided (as on a resume); wait for telemetry, then the caller re-handshakes.
        Returns the next flight."""
        self.say(SEV_WARNING, f"vehicle lost: {err}"[:50])
        self.store.event("vehicle_lost", str(err))
        self.streamer.set_reference(None)
        with self.press_lock:
            self.window = FlightWindow(k, 0, 0.0, False)
        if self.open_flight is not None:
            cut_short, self.open_flight = self.open_flight, None
            self.store.end_flight(cut_short, "interrupted", None, None, None, False)
            self.decide(cut_short)
            k = cut_short + 1
        while not self.vehicle_alive():
            if self.stop.wait(0.2):
                raise SessionEnded(pr.Action.ABORT)
            self._poll_controls(False)
        self.flown.clear()
        self.vehicle_rebooted = False
        self.store.event("vehicle_back", "telemetry again: re-handshake")
        self.say(SEV_NOTICE, "vehicle back: re-handshake")
        return k

    def _at_start_ready(self) -> bool:
        vs = self.vstatus
        return bool(vs and vs.armed and vs.custom_mode == OFFBOARD_CUSTOM_MODE and self.streamer.reference is not None
                    and self.vehicle_alive())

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
        log.info("stream %s, first heartbeat %.3f s, drops %s", self.stream_stats(),
                 self.first_heartbeat_s or math.nan, self.drop_counters())
        self.stop.set()
        self.streamer.stop()
        time.sleep(0.15)
        self.vehicle.close()
        self.gcs.close()
        self.store.close()


def build_parser() -> argparse.ArgumentParser:
    """The command line of `lfc companion` (see the module docstring)."""
    p = argparse.ArgumentParser(prog="lfc companion", description=__doc__.split("\n\n")[0])
    p.add_argument("--vehicle", default="udpin:0.0.0.0:14540", metavar="URL", help="vehicle link (PX4 sends to 14540)")
    p.add_argument("--gcs", default="udpout:127.0.0.1:14550", metavar="URL", help="ground-station link")
    p.add_argument("--state", default="lfc-state.db", metavar="PATH", help="SQLite journal (resumed if it exists)")
    p.add_argument("--scenario", default="paper", help="scenario name (scenarios/NAME.toml) or path")
    p.add_argument("--cost", choices=("4d", "7d"), default="4d")
    p.add_argument("--filter", choices=("on", "off"), default="on", help="correction filter (models/filter.onnx)")
    p.add_argument("--filter-model", default=None, metavar="PATH")
    p.add_argument("--signing-key", default=None, metavar="FILE", help="MAVLink 2 signing on the station link")
    p.add_argument("--autostart", action="store_true", help="start the session without waiting for USER_2 start")
    p.add_argument("--max-flights", type=int, default=20)
    p.add_argument("--success", choices=("flown", "plan"), default="flown",
                   help="what must pass the gate check to end the session")
    p.add_argument("--exit-on-done", action="store_true", help="exit when the session is done (0 on success)")
    p.add_argument("--no-gcs-required", action="store_true", help="fly on without a station heartbeat")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of `lfc companion`."""
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(message)s")
    from companion.filter import DEFAULT_MODEL_PATH, CorrectionFilter, FilterError, PassThroughFilter
    from companion.scenario import ScenarioError, load_scenario
    from companion.session import TeachingSession

    if not 1 <= args.max_flights <= 10_000:
        print("lfc companion: error: --max-flights must be in 1..10000", file=sys.stderr)
        return 2
    try:
        correction_filter = (CorrectionFilter.load(args.filter_model or DEFAULT_MODEL_PATH) if args.filter == "on"
                             else PassThroughFilter())
        scenario = load_scenario(args.scenario)
        key = load_signing_key(args.signing_key) if args.signing_key else None
        store = Store(args.state)
    except FilterError as err:
        print(f"lfc companion: error: {err}\n(refusing to start; `--filter off` runs without the filter)",
              file=sys.stderr)
        return 2
    except (ScenarioError, LinkError, StoreError) as err:
        print(f"lfc companion: error: {err}", file=sys.stderr)
        return 2
    meta = store.meta()
    want = {"scenario": scenario.name, "cost": args.cost}
    for name, value in want.items():
        if name in meta and meta[name] != value:
            print(f"lfc companion: error: state file {args.state} is a session of {name} {meta[name]!r}, "
                  f"not {value!r}", file=sys.stderr)
            return 2
        store.set_meta(name, value)
    store.set_meta("filter", args.filter)
    session = TeachingSession(scenario, args.cost)
    try:
        daemon = Daemon(args, scenario, session, correction_filter, store, key)
    except LinkError as err:
        print(f"lfc companion: error: {err}", file=sys.stderr)
        return 2

    def _on_signal(signum, _frame):
        daemon.stop.set()

    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, _on_signal)
    log.info("lfc companion: vehicle %s, station %s, state %s, filter %s", args.vehicle, args.gcs, args.state,
             args.filter)
    try:
        return daemon.run()
    finally:
        daemon.close()


if __name__ == "__main__":
    sys.exit(main())
