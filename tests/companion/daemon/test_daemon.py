"""The correction protocol's validation (companion.daemon.protocol), the daemon's refusal of a bad model, its
handling of planner failures (keep the flown plan, tell the station) and of a pilot override (end the
flight cut short, command nothing, wait for the operator's start)."""
import dataclasses
import math
import re
import subprocess
import sys
import time

import numpy as np
import pytest

from companion.daemon import protocol as pr
from companion.core.keys import Key

pytestmark = pytest.mark.system  # real sockets or processes


def test_that_each_key_code_parses_to_its_key():
    for key in Key:
        req = pr.parse_press(float(key), 12.0, 1.5, 0.0, 5.1)
        assert req == pr.PressRequest(key, 12, 1.5, None)


@pytest.mark.parametrize("p1, p2, p3, p4, reason", [
    (0.0, 1.0, 1.0, 0.0, pr.DenyReason.BAD_KEY), (7.0, 1.0, 1.0, 0.0, pr.DenyReason.BAD_KEY),
    (math.nan, 1.0, 1.0, 0.0, pr.DenyReason.BAD_KEY), (2.5, 1.0, 1.0, 0.0, pr.DenyReason.BAD_KEY),
    (1.0, math.nan, 1.0, 0.0, pr.DenyReason.BAD_SEQUENCE), (1.0, -1.0, 1.0, 0.0, pr.DenyReason.BAD_SEQUENCE),
    (1.0, 2.0 ** 24, 1.0, 0.0, pr.DenyReason.BAD_SEQUENCE), (1.0, 1.0, math.inf, 0.0, pr.DenyReason.BAD_TIME),
    (1.0, 1.0, -0.1, 0.0, pr.DenyReason.BAD_TIME), (1.0, 1.0, 99.0, 0.0, pr.DenyReason.BAD_TIME),
    (1.0, 1.0, 1.0, -3.0, pr.DenyReason.WRONG_FLIGHT)])
def test_that_bad_press_parameters_are_denied_with_a_reason(p1, p2, p3, p4, reason):
    out = pr.parse_press(p1, p2, p3, p4, 5.1)
    assert isinstance(out, pr.Denied) and out.reason == reason


def test_that_a_nan_press_time_means_the_arrival_time():
    assert pr.parse_press(3.0, 5.0, math.nan, math.nan, 5.1).t_s is None


def test_that_control_actions_parse_and_others_are_denied():
    assert [pr.parse_control(float(a)).action for a in pr.Action] == list(pr.Action)
    assert isinstance(pr.parse_control(6.0), pr.Denied) and isinstance(pr.parse_control(math.nan), pr.Denied)


def test_that_a_bad_filter_model_stops_the_daemon_with_exit_2(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    r = subprocess.run([sys.executable, "-m", "lfc.main", "companion", "--filter-model", str(bad), "--state",
                        str(tmp_path / "s.db"), "--vehicle", "udpin:127.0.0.1:0", "--gcs", "udpout:127.0.0.1:9"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "filter" in r.stderr and "--filter off" in r.stderr


@pytest.mark.parametrize("value", ["-1", "nan", "inf", "far"])
def test_that_a_bad_takeover_distance_is_refused_with_exit_2(value):
    from companion.daemon.settings import DaemonSettings

    with pytest.raises(SystemExit) as exit_:
        DaemonSettings.parse(["--max-takeover-m", value])
    assert exit_.value.code == 2
    assert DaemonSettings.parse(["--max-takeover-m", "120"]).max_takeover_m == 120.0


def test_that_the_learner_is_a_setting_and_a_journal_resumes_only_with_its_own(tmp_path):
    from companion.daemon.settings import DaemonSettings
    from companion.daemon.store import Store

    with pytest.raises(SystemExit) as exit_:
        DaemonSettings.parse(["--learner", "bisection"])
    assert exit_.value.code == 2
    default = DaemonSettings.parse([])
    assert default.resolved_learner(None) == "robust"  # a new journal: the design that won on the population
    assert default.resolved_learner("cutting-plane") == "cutting-plane"  # a journal resumes with its own
    assert DaemonSettings.parse(["--learner", "cutting-plane"]).resolved_learner("robust") == "cutting-plane"
    state = tmp_path / "s.db"
    s = Store(state)
    s.set_meta("scenario", "paper")
    s.set_meta("cost", "4d")  # a journal from before the learner was journaled: the cutting plane's
    s.close()
    r = subprocess.run([sys.executable, "-m", "lfc.main", "companion", "--learner", "robust", "--state", str(state),
                        "--vehicle", "udpin:127.0.0.1:0", "--gcs", "udpout:127.0.0.1:9"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "learner 'cutting-plane', not 'robust'" in r.stderr, r.stderr


def test_that_the_daemon_does_not_import_torch_or_matplotlib():
    code = ("import sys, companion.daemon.main, companion.daemon.link, companion.daemon.offboard, companion.daemon.store; "
            "print(any(m in sys.modules for m in ('torch', 'matplotlib', 'training')))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.stdout.strip() == "False"


# --- planner failure: the daemon in this process, its station link a real UDP socket -------------

@pytest.fixture
def daemon_and_station(tmp_path):
    from companion.daemon.main import Daemon
    from companion.daemon.settings import DaemonSettings
    from companion.filter import PassThroughFilter
    from companion.daemon.link import Endpoint
    from companion.core.scenario import load_scenario
    from companion.core.teaching import TeachingSession
    from companion.daemon.store import Store

    scenario = load_scenario("paper")
    session = TeachingSession(scenario, "4d")
    station = Endpoint("udpin:127.0.0.1:0", pr.GCS_SYS_ID, 190, name="station")
    settings = DaemonSettings.parse(["--vehicle", "udpin:127.0.0.1:0", "--gcs",
                                     f"udpout:127.0.0.1:{station.local_address[1]}", "--filter", "off"])
    store = Store(tmp_path / "state.db")
    daemon = Daemon(settings, scenario, session, PassThroughFilter(), store, None)
    plan = session.plan
    store.begin_flight(1, plan.theta, session.learner.volume, 0, plan.status, plan.ok, plan.x, plan.u)
    store.add_press(7, 1, int(Key.W), 2.0, session.step_of(2.0), None, pr.GCS_SYS_ID, 190)
    yield daemon, station
    daemon.vehicle.close()
    daemon.gcs.close()
    station.close()
    store.close()


def _messages(station, timeout_s=1.0):
    out, deadline = [], time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        out += station.receive(0.05)
    return out


def _texts(station, timeout_s=1.0):
    return [m.text for m in _messages(station, timeout_s) if m.get_type() == "STATUSTEXT"]


def test_that_a_planner_exception_keeps_the_flown_plan_journals_the_cuts_and_tells_the_station(daemon_and_station):
    from companion.core.planner import PlannerError

    daemon, station = daemon_and_station
    session = daemon.session
    flown = session.plan

    def update_that_fails_in_the_replan(corrections, whole_flight=True):
        cuts, _ = session.cuts_for(session.plan, corrections)
        session.learner.add_cuts(cuts)
        raise PlannerError("qp_failed: primal infeasible")

    session.update = update_that_fails_in_the_replan
    daemon.update.decide(1)
    assert session.plan is flown
    assert any(t.startswith("planner failed, keeping plan") for t in _texts(station))
    store = daemon.store
    assert [k for _, k, _ in store.events("planner_failure")] == ["planner_failure"]
    assert len(store.active_cuts()) == len(session.learner.cuts) == 1  # memory and journal agree
    assert store.flights()[0].decided
    assert store.presses(flight=1)[0].verdict == "accepted"


@pytest.mark.parametrize("broken", ["non-finite", "kept_last_good"])
def test_that_an_unflyable_new_plan_is_replaced_by_the_flown_one(daemon_and_station, broken):
    from dataclasses import replace

    from companion.core.teaching import UpdateTiming

    daemon, station = daemon_and_station
    session = daemon.session
    flown = session.plan

    def update(corrections, whole_flight=True):
        x = flown.x.copy()
        if broken == "non-finite":
            x[10, 0] = math.nan
        session.plan = replace(flown, x=x, ok=False, status="kept_last_good: line_search_failed"
                               if broken == "kept_last_good" else "max_iterations")
        return [], UpdateTiming(0.0, 0.0, 0.0)

    session.update = update
    daemon.update.decide(1)
    assert session.plan is flown
    assert any(t.startswith("planner failed") for t in _texts(station))
    assert daemon.stats["planner_failures"] == 1


def test_that_a_failing_replan_on_undo_keeps_the_plan(daemon_and_station):
    from companion.core.planner import PlannerError

    daemon, station = daemon_and_station
    flown = daemon.session.plan

    def solve(theta, u_init=None):
        raise PlannerError("no finite plan")

    daemon.session.planner.solve = solve
    daemon.update.relearn()
    assert daemon.session.plan is flown
    assert any("planner failed" in t for t in _texts(station))


@pytest.mark.parametrize("here", [(-16.0, 0.0, 0.0), (-15.6, 0.3, 3.8), (12.0, 0.0, 12.0), (-4.5, 1.0, 6.0),
                                  (5.0, -3.0, 0.0)])
def test_that_the_way_to_the_start_after_a_handshake_is_clear_of_the_gate_frames(daemon_and_station, here):
    from companion.daemon.offboard import min_jerk_path, path_clear_of_frames

    daemon, _ = daemon_and_station
    waypoints, speed = daemon.loop._to_start(here)
    ref = min_jerk_path(waypoints, 0.0, speed)
    samples = np.array([ref.sample(t).pos_enu_m for t in np.arange(0.0, ref.end_s + 0.05, 0.05)])
    assert np.allclose(samples[-1], daemon.scenario.start_pos_enu_m)
    assert path_clear_of_frames(daemon.scenario, samples)  # (-4.5, 1, 6) is in gate A's opening


# --- pilot override: the teaching loop's handling, the same daemon in this process --------------

def _from_station(daemon, command, *params):
    """A COMMAND_LONG from the station (255/190) for the companion, handed on as its rx thread does."""
    from companion.daemon.link import mavlink

    p = list(params) + [0.0] * (7 - len(params))
    buf = mavlink.MAVLink_command_long_message(1, pr.COMPANION_COMP_ID, command, 0, *map(float, p)).pack(
        mavlink.MAVLink(None, srcSystem=pr.GCS_SYS_ID, srcComponent=190))
    daemon.station._on_command(mavlink.MAVLink(None).parse_buffer(buf)[0])


def test_that_a_pilot_override_mid_flight_ends_it_interrupted_and_commands_the_vehicle_nothing(daemon_and_station):
    from companion.daemon.offboard import VehicleSnapshot
    from companion.daemon.vehicle import PilotOverride, VehicleStatus

    daemon, station = daemon_and_station
    loop, store, vehicle = daemon.loop, daemon.store, daemon.vehicle_side
    commands = []
    vehicle.command = lambda *a, **kw: commands.append(a) or pr.ACCEPTED
    vehicle.snapshot = VehicleSnapshot(9000, (-10.0, 1.0, 5.0), (2.0, 0.0, 0.0), time.monotonic())
    loop.open_flight = 1  # flying flight 1 (the fixture journaled it and a press)
    loop.guard_since = time.monotonic() - 1.0
    loop.check_override()  # no heartbeat yet: nothing to say
    vehicle.status = VehicleStatus(True, 0x00030000, 2, time.monotonic())  # the pilot switched to POSCTL
    loop.check_override()  # undecided until a position sample after that heartbeat (it would tell a reboot)
    vehicle.snapshot = VehicleSnapshot(9020, (-10.0, 1.0, 5.0), (2.0, 0.0, 0.0), time.monotonic() + 1e-6)
    with pytest.raises(PilotOverride, match="POSCTL") as err:
        loop.check_override()
    assert loop.on_pilot_override(err.value, 1) == 2
    assert commands == []  # no DO_SET_MODE, no arm
    flight = store.flights()[0]
    assert (flight.outcome, flight.flown, flight.success, flight.decided) == ("interrupted", None, False, True)
    assert store.presses(flight=1)[0].verdict == "accepted"
    assert [t for _, _, t in store.events("pilot_override")] == ["POSCTL; flight 1 interrupted"]
    assert loop.open_flight is None and loop.guard_since is None and not daemon.station.window.open
    assert not daemon.station.started  # flying again needs the operator's start
    hold = daemon.streamer.references.get_nowait()  # the stream goes on, as a hold where the vehicle is
    assert hold.sample(100.0).pos_enu_m == pytest.approx((-10.0, 1.0, 5.0))
    texts = _texts(station)
    assert any(t.startswith("pilot took over (POSCTL)") for t in texts) and "lfc: overridden" in texts
    loop.check_override()  # no longer watched: it is the pilot's


def test_that_while_overridden_a_press_is_denied_start_resumes_and_finish_leaves_it_to_the_pilot(
        daemon_and_station):
    from companion.daemon.vehicle import PilotOverride

    daemon, station = daemon_and_station
    loop = daemon.loop
    loop.open_flight = 1
    loop.on_pilot_override(PilotOverride("AUTO.LOITER"), 1)
    _from_station(daemon, pr.MAV_CMD_USER_1, 3, 50)  # a press while the pilot has the vehicle
    _from_station(daemon, pr.MAV_CMD_USER_2, int(pr.Action.START))
    acks = {m.command: m for m in _messages(station) if m.get_type() == "COMMAND_ACK"}
    assert (acks[pr.MAV_CMD_USER_1].result, acks[pr.MAV_CMD_USER_1].progress) == (pr.DENIED,
                                                                                  pr.DenyReason.NOT_FLYING)
    assert acks[pr.MAV_CMD_USER_2].result == pr.ACCEPTED
    assert daemon.store.press(50) is None
    assert loop.hold_for_operator() is True  # start: the handshake again, then the next flight
    assert len(daemon.store.events("resume_after_override")) == 1
    loop.on_pilot_override(PilotOverride("disarmed"), 2)  # again, between flights
    _from_station(daemon, pr.MAV_CMD_USER_2, int(pr.Action.FINISH))
    assert loop.hold_for_operator() is False  # the session ends; no return, no landing
    assert loop.finish_requested and len(daemon.store.events("finish_after_override")) == 1


@pytest.mark.parametrize("mode_answers, arm_answers, outcome", [
    ([pr.TEMPORARILY_REJECTED, pr.TEMPORARILY_REJECTED, pr.ACCEPTED], [pr.ACCEPTED], None),
    ([pr.DENIED], [], "OFFBOARD refused (2)"),
    ([pr.TEMPORARILY_REJECTED] * 3, [], "OFFBOARD refused (1)"),
    ([pr.ACCEPTED], [pr.DENIED], "arming refused (2)"),
    ([-1], [], "no answer"),
])
def test_that_the_handshake_asks_again_only_while_px4_rejects_it_temporarily(daemon_and_station, mode_answers,
                                                                             arm_answers, outcome):
    from companion.daemon.link import mavlink
    from companion.daemon.offboard import VehicleSnapshot
    from companion.daemon.vehicle import HandshakeRefused, VehicleLost, VehicleStatus

    daemon, station = daemon_and_station
    loop, vehicle = daemon.loop, daemon.vehicle_side
    answers = {mavlink.MAV_CMD_DO_SET_MODE: list(mode_answers), mavlink.MAV_CMD_COMPONENT_ARM_DISARM: list(arm_answers)}
    sent = []
    vehicle.command = lambda command, *p, **kw: sent.append(command) or answers[command].pop(0)
    vehicle.snapshot = VehicleSnapshot(9000, tuple(daemon.scenario.start_pos_enu_m), (0.0, 0.0, 0.0), time.monotonic() + 60)
    vehicle.status = VehicleStatus(False, 0x00030000, 1, time.monotonic())  # POSCTL, disarmed, on the ground
    loop.wait_vehicle = lambda *a, **kw: True  # vehicle time is not simulated here
    if outcome is None:
        loop.handshake()
        assert sent == [mavlink.MAV_CMD_DO_SET_MODE] * 3 + [mavlink.MAV_CMD_COMPONENT_ARM_DISARM]
        assert len(daemon.store.events("handshake")) == 1
        return
    with pytest.raises(VehicleLost if outcome == "no answer" else HandshakeRefused, match=re.escape(outcome)) as err:
        loop.handshake()
    assert all(not a for a in answers.values())  # asked exactly as often as scripted: no further tries
    if outcome == "no answer":
        return
    daemon.station.started = True
    assert loop.on_pilot_override(err.value, 1) == 1  # no flight was open
    assert not daemon.station.started  # the operator's start asks again, not the companion
    assert [t for _, _, t in daemon.store.events("handshake_refused")] == [f"{outcome}; in state starting"]
    assert any(t.startswith(f"{outcome}: start retries") for t in _texts(station))


def _on_the_ground_at(daemon, pos_enu_m):
    """The daemon's loop with a disarmed vehicle at pos_enu_m that accepts every command; the
    commands and the references sent are recorded (loop, sent, references)."""
    from companion.daemon.offboard import VehicleSnapshot
    from companion.daemon.vehicle import VehicleStatus

    loop, vehicle = daemon.loop, daemon.vehicle_side
    sent, references = [], []
    vehicle.command = lambda command, *p, **kw: sent.append(command) or pr.ACCEPTED
    loop.streamer.set_reference = references.append
    vehicle.snapshot = VehicleSnapshot(9000, pos_enu_m, (0.0, 0.0, 0.0), time.monotonic() + 60)
    vehicle.status = VehicleStatus(False, 0x00030000, 1, time.monotonic())
    loop.wait_vehicle = lambda *a, **kw: True
    return loop, sent, references


@pytest.mark.parametrize("pos_enu_m, refused", [((9000.0, 0.0, 5.0), True), ((-16.0, 0.0, -80.0), True),
                                               ((40.0, 0.0, 0.0), False)])
def test_that_the_handshake_refuses_a_vehicle_far_off_the_region_before_sending_it_anything(
        daemon_and_station, pos_enu_m, refused):
    # a vehicle 9 km away (a wrong local origin) was armed and flown back by a spline of 40,000 samples
    from companion.daemon.link import mavlink
    from companion.daemon.vehicle import HandshakeRefused

    daemon, station = daemon_and_station
    loop, sent, references = _on_the_ground_at(daemon, pos_enu_m)
    if not refused:  # 24 m beyond the region's x wall: taken over, flown to the start clear of the gates
        loop.handshake()
        assert sent == [mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_CMD_COMPONENT_ARM_DISARM]
        assert references[-1].label == "takeoff"
        loop.settings = dataclasses.replace(loop.settings, max_takeover_m=20.0)  # --max-takeover-m 20: now too far
        with pytest.raises(HandshakeRefused, match="24 m off the region"):
            loop.handshake()
        return
    with pytest.raises(HandshakeRefused, match="m off the region") as err:
        loop.handshake()
    assert sent == [] and references == []
    assert loop.on_pilot_override(err.value, 1) == 1
    assert any("off the region: start retries" in t for t in _texts(station))


def _restarted(daemon, store=None):
    """A second daemon on the journal (default: the same one), as after a restart: a fresh
    session, planner and OSQP."""
    from companion.daemon.main import Daemon
    from companion.filter import PassThroughFilter
    from companion.core.teaching import TeachingSession

    return Daemon(daemon.settings, daemon.scenario, TeachingSession(daemon.scenario, "4d"), PassThroughFilter(),
                  store or daemon.store, None)


def _close(d):
    d.vehicle.close()
    d.gcs.close()


def _second_flight_flown(daemon):
    """Flight 1 decided; flight 2 flown (one climb press) and journaled, not yet decided."""
    session = daemon.session
    daemon.update.decide(1)
    plan = session.plan
    daemon.store.begin_flight(2, plan.theta, session.learner.volume, 1, plan.status, plan.ok, plan.x, plan.u)
    daemon.store.add_press(8, 2, int(Key.UP), 3.0, session.step_of(3.0), None, pr.GCS_SYS_ID, 190)
    daemon.store.end_flight(2, "flown", None, None, None, False)


def test_that_a_restart_that_decides_a_flight_cut_short_then_says_idle_while_it_waits_for_start(daemon_and_station):
    import threading

    daemon, _ = daemon_and_station
    daemon.store.end_flight(1, "interrupted", None, None, None, False)  # killed mid-flight: undecided
    again = _restarted(daemon)
    states = []
    real_set_state = again.announcer.set_state
    again.announcer.set_state = lambda state, **kw: (states.append(state), real_set_state(state, **kw))
    runner = threading.Thread(target=again.loop.run, daemon=True)
    runner.start()
    try:
        deadline = time.monotonic() + 20.0
        while not (pr.State.UPDATING in states and states[-1] == pr.State.IDLE) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert pr.State.UPDATING in states, states  # the resume decided flight 1
        assert states[-1] == pr.State.IDLE and again.announcer.state == pr.State.IDLE  # what a late station hears
        time.sleep(1.2)
        assert again.announcer.state == pr.State.IDLE  # still, while no start came
    finally:
        again.stop.set()
        runner.join(10.0)
        _close(again)


@pytest.mark.parametrize("restart", ["after_the_update", "before_the_update"])
def test_that_a_restart_plans_the_next_flight_as_without_it(daemon_and_station, tmp_path, restart):
    import sqlite3

    from companion.daemon.store import Store

    daemon, _ = daemon_and_station
    _second_flight_flown(daemon)
    copy = None
    if restart == "before_the_update":  # the journal as a kill -9 before flight 2's update leaves it
        copy = tmp_path / "copy.db"
        with sqlite3.connect(str(copy)) as dst:
            daemon.store.db.backup(dst)
    daemon.update.decide(2)  # what the uninterrupted companion plans for flight 3
    expected = daemon.session.plan
    store = Store(copy) if copy else None
    again = _restarted(daemon, store)
    try:
        assert again.update.resume() == 3
        assert len(again.session.learner.cuts) == 2
        np.testing.assert_allclose(again.session.theta, expected.theta, rtol=0, atol=1e-9)
        # the same plan to round-off (before warm-starting from the flown plan: up to 0.6 m apart)
        assert np.abs(again.session.plan.u - expected.u).max() < 1e-6
        assert np.abs(again.session.plan.x - expected.x).max() < 1e-6
    finally:
        _close(again)
        if store:
            store.close()


def test_that_a_silent_flight_whose_update_fails_is_still_told_to_the_learner_as_journaled(daemon_and_station):
    from companion.core.planner import PlannerError

    daemon, _ = daemon_and_station
    session = daemon.session
    daemon.store.end_flight(1, "flown", None, None, None, False)
    for p in daemon.store.presses(flight=1):  # flight 1 without its press: nothing to cut
        daemon.store.db.execute("DELETE FROM presses WHERE seq = ?", (p.seq,))

    def cuts_that_fail(plan, corrections):
        raise PlannerError("qp_failed: primal infeasible")

    session.cuts_for = cuts_that_fail  # the update fails before any cut
    daemon.update.decide(1)
    assert daemon.store.silent_flights() == 1 and session.learner.silent == 1


def test_that_a_restart_after_a_silent_flight_resumes_the_theta_flown_after_it(daemon_and_station):
    """Flight 2 flown whole without a press: the robust learner's next theta is another summary
    of its posterior (journaled as a silent flight); a restart resumes that theta to the bit."""
    daemon, _ = daemon_and_station
    session = daemon.session
    daemon.update.decide(1)
    median = session.theta
    plan = session.plan
    daemon.store.begin_flight(2, plan.theta, session.learner.volume, 1, plan.status, plan.ok, plan.x, plan.u)
    daemon.store.end_flight(2, "flown", None, None, None, False)
    daemon.update.decide(2)
    assert daemon.store.silent_flights() == 1 and session.learner.silent == 1
    assert session.theta.tobytes() != median.tobytes()
    again = _restarted(daemon)
    try:
        assert again.update.resume() == 3
        assert again.session.theta.tobytes() == session.theta.tobytes()
    finally:
        _close(again)


@pytest.mark.parametrize("plan_u", [None, "[[1, 2], [3]]", "[1, 2, 3]", "[[1e9, 1e9, 1e9, 1e9]]"])
def test_that_an_interrupted_flight_without_a_usable_plan_has_its_presses_rejected_not_lost(
        daemon_and_station, plan_u):
    daemon, station = daemon_and_station
    daemon.store.db.execute("UPDATE flights SET plan_u = ? WHERE k = 1", (plan_u,))
    again = _restarted(daemon)
    try:
        assert again.update.resume() == 2
        flight = daemon.store.flights()[0]
        assert flight.decided and flight.outcome == "interrupted"
        assert [p.verdict for p in daemon.store.presses(flight=1)] == ["rejected"]
        assert daemon.store.active_cuts() == [] and again.session.learner.cuts == []
        assert any("not used, plan not journaled" in t for t in _texts(station))
    finally:
        _close(again)


# --- floods and setpoints from the station (found by a fuzzing review) --------------------------

def _packed(msg, src=(pr.GCS_SYS_ID, 190), src_addr=("127.0.0.1", 40000)):
    """`msg` as the station-rx thread hands it on: packed by a sender, parsed, with its address."""
    from companion.daemon.link import mavlink

    buf = msg.pack(mavlink.MAVLink(None, srcSystem=src[0], srcComponent=src[1]))
    parsed = mavlink.MAVLink(None).parse_buffer(buf)[0]
    parsed.src_addr = src_addr
    return parsed


def test_that_a_setpoint_from_the_station_is_not_passed_to_the_vehicle(daemon_and_station):
    from companion.daemon.link import mavlink

    daemon, _ = daemon_and_station
    forwarded = daemon.station.vehicle.link.counters
    nan = math.nan
    setpoint = mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan)
    before = forwarded["tx_forwarded"]
    daemon.station._on_gcs(_packed(setpoint), time.monotonic())
    assert forwarded["tx_forwarded"] == before and daemon.station.counters["gcs_setpoint_not_forwarded"] == 1
    command = mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 33, 0, 0, 0, 0, 0, 0)
    daemon.station._on_gcs(_packed(command), time.monotonic())
    assert forwarded["tx_forwarded"] == before + 1  # other messages for the vehicle still go through


def test_that_a_flood_of_presses_journals_at_most_the_flight_cap_and_says_so_once(daemon_and_station):
    from companion.daemon.corrections import MAX_PRESSES_PER_FLIGHT, FlightWindow

    daemon, station = daemon_and_station
    daemon.station.window = FlightWindow(1, 0, 5.1, True)
    journaled = len(daemon.store.presses(flight=1))
    for seq in range(100, 100 + MAX_PRESSES_PER_FLIGHT + 5):
        _from_station(daemon, pr.MAV_CMD_USER_1, int(Key.UP), seq, 1.0, 0)
    assert len(daemon.store.presses(flight=1)) == journaled + MAX_PRESSES_PER_FLIGHT
    assert daemon.station.counters["denied_too_many"] == 5
    acks = [m for m in _messages(station) if m.get_type() == "COMMAND_ACK" and m.result == pr.DENIED]
    assert len(acks) == 5 and all(a.progress == pr.DenyReason.TOO_MANY for a in acks)
    daemon.station.window = FlightWindow(2, 0, 5.1, True)  # the next flight takes presses again
    _from_station(daemon, pr.MAV_CMD_USER_1, int(Key.UP), 999, 1.0, 0)
    assert len(daemon.store.presses(flight=2)) == 1


def test_that_commands_from_many_source_ports_share_one_rate_limit(daemon_and_station):
    from companion.daemon.corrections import CMD_BURST_ALL
    from companion.daemon.link import mavlink

    daemon, _ = daemon_and_station
    now = time.monotonic()
    for port in range(41000, 41000 + int(CMD_BURST_ALL) + 50):  # each sender well within its own limit
        press = mavlink.MAVLink_command_long_message(1, pr.COMPANION_COMP_ID, pr.MAV_CMD_USER_1, 0,
                                                     int(Key.UP), port, 1.0, 0, 0, 0, 0)
        daemon.station._on_gcs(_packed(press, src_addr=("127.0.0.1", port)), now)
    assert daemon.station.counters["gcs_command_rate_limited_all"] == 50


def test_that_a_flight_does_not_start_away_from_the_start_it_flies_back_first(daemon_and_station):
    # found by a fuzzing review: after a way back that ended elsewhere (its wait timed out) the next
    # flight began there, its first setpoint a jump of 10+ m
    from companion.daemon.offboard import VehicleSnapshot

    daemon, station = daemon_and_station
    loop, vehicle = daemon.loop, daemon.vehicle_side
    start = tuple(daemon.scenario.start_pos_enu_m)
    where = [(15.6, 16.0, 18.5), start]
    returns = []

    def fly_return():  # the way back, as if it arrived this time
        returns.append(vehicle.snapshot.pos_enu_m)
        where.pop(0)
        vehicle.snapshot = VehicleSnapshot(9100, where[0], (0.0, 0.0, 0.0), time.monotonic())

    loop.fly_return = fly_return
    vehicle.snapshot = VehicleSnapshot(9000, where[0], (0.0, 0.0, 0.0), time.monotonic())
    loop.ensure_at_start(2)
    assert returns == [(15.6, 16.0, 18.5)] and vehicle.snapshot.pos_enu_m == start
    assert [t for _, _, t in daemon.store.events("not_at_start")][0].endswith("before flight 2")
    assert any(t.endswith("from the start: flying back") for t in _texts(station))
    loop.ensure_at_start(2)  # at the start: nothing to do
    assert len(returns) == 1


def test_that_a_lost_vehicle_is_handshaken_again_whatever_the_stream_still_says(daemon_and_station):
    # the streamer's last reference is replaced on its next tick, so after a lost vehicle it could still
    # look "armed, offboard, streaming": the next flight then started mid-course without a handshake
    from companion.daemon.vehicle import VehicleLost

    daemon, _ = daemon_and_station
    loop = daemon.loop
    calls = []
    loop.station.started = True
    loop.settings = dataclasses.replace(loop.settings, gcs_required=False)
    loop._at_start_ready = lambda: True
    loop.on_vehicle_lost = lambda err, k: k
    loop.handshake = lambda: calls.append("handshake")
    flights = iter([VehicleLost("the vehicle rebooted")])

    def fly(k):
        calls.append(f"flight {k}")
        raise next(flights, None) or RuntimeError("stop here")

    loop.ensure_at_start = lambda k: None
    loop.fly_flight = fly
    with pytest.raises(RuntimeError, match="stop here"):
        loop._teach(2)
    assert calls == ["flight 2", "handshake", "flight 2"]


def _acks(station):
    return [m for m in _messages(station) if m.get_type() == "COMMAND_ACK"]


def test_that_a_sequence_number_reused_for_another_key_is_denied_not_acknowledged(daemon_and_station):
    # the fixture journaled press 7 (W, flight 1); a "resend" of 7 with another key used to be ACCEPTED
    # while its content was silently dropped
    daemon, station = daemon_and_station
    _from_station(daemon, pr.MAV_CMD_USER_1, int(Key.UP), 7, 2.0, 0)
    _from_station(daemon, pr.MAV_CMD_USER_1, int(Key.W), 7, 2.0, 0)  # a true resend: acknowledged again
    acks = _acks(station)
    assert [(a.result, a.progress) for a in acks] == [(pr.DENIED, pr.DenyReason.BAD_SEQUENCE), (pr.ACCEPTED, int(Key.W))]
    assert [p.key for p in daemon.store.presses(flight=1)] == [int(Key.W)]


def test_that_a_sequence_number_reused_for_the_same_key_at_another_time_is_another_press(daemon_and_station):
    # two stations share one identity: a second station's W under a number the journal already holds
    # for a W at 2.0 s is a different press (its time differs), denied so that it is sent again under
    # a new number (lfc.station.station reissues it), not taken for a resend and dropped
    daemon, station = daemon_and_station
    _from_station(daemon, pr.MAV_CMD_USER_1, int(Key.W), 7, 3.5, 0)
    _from_station(daemon, pr.MAV_CMD_USER_1, int(Key.W), 7, math.nan, 0)  # no time given: a resend
    acks = _acks(station)
    assert [(a.result, a.progress) for a in acks] == [(pr.DENIED, pr.DenyReason.BAD_SEQUENCE), (pr.ACCEPTED, int(Key.W))]
    assert [(p.key, p.t_s) for p in daemon.store.presses(flight=1)] == [(int(Key.W), 2.0)]


def test_that_command_int_and_broadcast_commands_for_the_companion_are_answered(daemon_and_station):
    from companion.daemon.link import mavlink

    daemon, station = daemon_and_station
    as_int = mavlink.MAVLink_command_int_message(1, pr.COMPANION_COMP_ID, 0, pr.MAV_CMD_USER_1, 0, 0,
                                                 int(Key.UP), 8, 1.0, 0, 0, 0, 0)
    daemon.station._on_gcs(_packed(as_int), time.monotonic())
    broadcast = mavlink.MAVLink_command_long_message(0, pr.COMPANION_COMP_ID, pr.MAV_CMD_USER_2, 0,
                                                     int(pr.Action.UNDO), 0, 0, 0, 0, 0, 0)
    daemon.station._on_gcs(_packed(broadcast), time.monotonic())
    acks = _acks(station)
    assert [(a.command, a.result) for a in acks] == [(pr.MAV_CMD_USER_1, pr.UNSUPPORTED),
                                                     (pr.MAV_CMD_USER_2, pr.DENIED)]  # nothing to undo
    assert acks[1].progress == pr.DenyReason.NOTHING_TO_UNDO


def test_that_an_abort_mid_flight_closes_the_press_window(daemon_and_station):
    # found by a review: the window stayed open after an abort, so presses during the landing and
    # after DONE were acknowledged and journaled under the flight, and a resume made them cuts
    from companion.daemon.offboard import VehicleSnapshot

    daemon, station = daemon_and_station
    loop, vehicle = daemon.loop, daemon.vehicle_side
    vehicle.snapshot = VehicleSnapshot(9000, tuple(daemon.scenario.start_pos_enu_m), (0.0, 0.0, 0.0),
                                       time.monotonic() + 60)
    vehicle.command = lambda *a, **kw: pr.ACCEPTED
    daemon.controls.put(pr.ControlRequest(pr.Action.ABORT))  # the operator aborts while flight 2 flies
    loop.station.started = True
    loop.settings = dataclasses.replace(loop.settings, exit_on_done=True)
    loop._teach = lambda k: loop.fly_flight(2)
    loop.run()
    assert daemon.announcer.state == pr.State.DONE and not daemon.station.window.open
    _from_station(daemon, pr.MAV_CMD_USER_1, int(Key.UP), 4242, float("nan"), 0)
    acks = [(a.result, a.progress) for a in _acks(station) if a.command == pr.MAV_CMD_USER_1]
    assert acks == [(pr.DENIED, pr.DenyReason.NOT_FLYING)] and daemon.store.press(4242) is None


def test_that_the_announcer_never_has_no_state_and_announces_each_flight(daemon_and_station):
    # a flight was announced by setting the state to None first: a publisher tick in between raised
    # in int(None) and stopped the heartbeats and state for the rest of the session
    daemon, station = daemon_and_station
    out = daemon.announcer
    seen = []
    out.publish_state = lambda: seen.append(out.state)
    out.set_state(pr.State.FLYING)
    out.set_state(pr.State.FLYING)  # no change: not announced again
    out.set_state(pr.State.FLYING, announce=True)  # the next flight: announced again
    assert seen == [pr.State.FLYING, pr.State.FLYING]
    assert "out.state = None" not in open(sys.modules["companion.daemon.teaching_loop"].__file__).read()



def test_that_a_journal_that_cannot_be_written_mid_session_lands_the_vehicle_and_exits_2(daemon_and_station):
    # a StoreError (disk full, read-only journal) from the main thread ended the daemon in a traceback
    # with the vehicle left in OFFBOARD holding its last setpoint
    from companion.daemon.offboard import VehicleSnapshot
    from companion.daemon.store import StoreError
    from companion.daemon.vehicle import OFFBOARD_CUSTOM_MODE, VehicleStatus

    daemon, station = daemon_and_station
    loop, vehicle = daemon.loop, daemon.vehicle_side
    vehicle.snapshot = VehicleSnapshot(9000, tuple(daemon.scenario.start_pos_enu_m), (0.0, 0.0, 0.0),
                                       time.monotonic() + 60)
    commands = []
    vehicle.command = lambda command, *a, **kw: commands.append(command) or pr.ACCEPTED
    loop.station.started = True
    loop.guard_since = time.monotonic() - 1.0  # handshaken: the companion flies it

    def teach(k):
        vehicle.status = VehicleStatus(True, OFFBOARD_CUSTOM_MODE, 1, time.monotonic())  # lands at once
        daemon.store.event = _fail  # the disk is full from now on
        raise StoreError("state file state.db: database or disk is full")

    def _fail(*a, **kw):
        raise StoreError("state file state.db: database or disk is full")

    loop._teach = teach
    assert loop.run() == 2
    from companion.daemon.link import mavlink
    assert commands == [mavlink.MAV_CMD_NAV_LAND] and daemon.announcer.state == pr.State.DONE
    assert "disk is full" in loop.journal_error
    assert any("journal write failed" in t for t in _texts(station))


@pytest.mark.parametrize("journal,ended", [
    ([], None),
    ([("control", "start")], None),
    ([("control", "start"), ("control", "finish")], (False, "the operator finished it")),
    ([("control", "start"), ("control", "finish"), ("control", "start")], None),
    ([("control", "start"), ("success", 1)], (True, "flight 1 succeeded")),
])
def test_that_a_restart_after_the_sessions_end_only_returns_and_lands(daemon_and_station, journal, ended):
    from companion.daemon.teaching_loop import Ending

    # found in review: a companion killed on the way back after a success (or an acknowledged finish)
    # resumed, handshook and flew flight 2, 3, ...: resume looked at the last flight's row only
    daemon, _ = daemon_and_station
    store = daemon.store
    for kind, what in journal:
        if kind == "control":
            store.event("control", what)
        else:
            store.end_flight(what, "flown", None, [True, True], 0.5, True)
    assert daemon.update.journaled_end() == ended
    loop = daemon.loop
    loop.station.started = True  # the operator's start on the restarted companion
    flown = []
    loop.handshake = lambda: None
    loop._at_start_ready = lambda: True
    loop.fly_flight = lambda k: flown.append(k) or daemon.session.check()
    loop.ensure_at_start = lambda k: None
    loop.update.decide = lambda k, whole_flight=True: None
    loop.fly_return = lambda: None
    loop.settings = dataclasses.replace(loop.settings, max_flights=2)
    loop.station.alive = lambda: True
    assert loop._teach(loop.resume()) is Ending.RETURN
    assert flown == ([] if ended else [2])  # an ended session flies no flight; one not ended flies the next
    assert loop.success == (ended is not None and ended[0])


@pytest.mark.parametrize("pos_enu_m,refused", [((-4.5, 0.0, 0.0), True), ((-16.0, 0.0, 0.0), False),
                                               ((10.5, -1.0, 0.0), False)])
def test_that_a_take_off_through_a_gate_frame_is_refused_before_anything_is_sent(daemon_and_station, pos_enu_m,
                                                                                 refused):
    # found in review: landed under gate A (x -4.5), the take-off climbed straight into the frame's bottom
    # bar (z 3.5-4.5 m); under gate B the climb to the start's 4 m stays below its frame (z >= 7.5 m)
    from companion.daemon.link import mavlink
    from companion.daemon.vehicle import HandshakeRefused

    daemon, station = daemon_and_station
    loop, sent, references = _on_the_ground_at(daemon, pos_enu_m)
    if not refused:
        loop.handshake()
        assert sent == [mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_CMD_COMPONENT_ARM_DISARM]
        assert references[-1].label == "takeoff"
        return
    with pytest.raises(HandshakeRefused, match="crosses a gate frame"):
        loop.handshake()
    assert sent == [] and references == []


def test_that_the_vehicle_leaving_the_region_is_announced_once_per_excursion(daemon_and_station):
    # found in review: sitl_mock's vehicle overshot a hold 7 m out of the region and nothing said so
    from companion.daemon.offboard import VehicleSnapshot

    daemon, station = daemon_and_station
    loop, vehicle = daemon.loop, daemon.vehicle_side
    track = [(0.0, 0.0, 5.0), (16.5, 0.0, 5.0), (22.6, 0.0, 5.0), (21.0, 0.0, 5.0), (15.0, 0.0, 5.0),
             (18.0, 0.0, 5.0)]  # inside, 0.5 m out (not yet), 6.6 m out, still out, back in, out again
    for pos in track:
        vehicle.snapshot = VehicleSnapshot(9000, pos, (0.0, 0.0, 0.0), time.monotonic() + 60)
        loop._watch_region()
    events = [text for _, _, text in daemon.store.events("left_region")]
    assert events == ["6.60 m out at [22.6, 0.0, 5.0]", "2.00 m out at [18.0, 0.0, 5.0]"]
    assert sum("out of the region" in t for t in _texts(station)) == 2


def test_that_a_signed_command_replayed_to_a_restarted_companion_is_refused(tmp_path):
    import socket
    import threading

    from companion.core.scenario import load_scenario
    from companion.core.teaching import TeachingSession
    from companion.daemon.link import Endpoint, mavlink
    from companion.daemon.main import Daemon
    from companion.daemon.settings import DaemonSettings
    from companion.daemon.store import Store
    from companion.filter import PassThroughFilter

    key = bytes(range(32))
    scenario = load_scenario("paper")
    station = Endpoint("udpin:127.0.0.1:0", pr.GCS_SYS_ID, 190, name="station")  # hears the companion
    settings = DaemonSettings.parse(["--vehicle", "udpin:127.0.0.1:0", "--gcs",
                                     f"udpout:127.0.0.1:{station.local_address[1]}", "--filter", "off"])
    store = Store(tmp_path / "state.db")
    mav = mavlink.MAVLink(None, srcSystem=pr.GCS_SYS_ID, srcComponent=190)
    mav.signing.secret_key, mav.signing.sign_outgoing, mav.signing.link_id = key, True, 0
    mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
    start = mavlink.MAVLink_command_long_message(1, pr.COMPANION_COMP_ID, pr.MAV_CMD_USER_2, 0,
                                                 float(pr.Action.START), 0, 0, 0, 0, 0, 0).pack(mav)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def deliver(daemon) -> None:
        stop = threading.Event()
        rx = threading.Thread(target=daemon.station.rx_loop, args=(stop,), daemon=True)
        rx.start()
        sender.sendto(start, ("127.0.0.1", daemon.gcs.local_address[1]))
        time.sleep(1.0)
        stop.set()
        rx.join(5)

    first = Daemon(settings, scenario, TeachingSession(scenario, "4d"), PassThroughFilter(), store, key)
    try:
        deliver(first)
        assert first.station.started  # the signed start was taken
    finally:
        _close(first)
    again = Daemon(settings, scenario, TeachingSession(scenario, "4d"), PassThroughFilter(), store, key)
    try:
        deliver(again)  # the same bytes, 1 s later, to the restarted companion
        assert not again.station.started
        assert again.gcs.counters["rx_bad_signature"] >= 1, dict(again.gcs.counters)
    finally:
        _close(again)
        sender.close()
        station.close()
        store.close()
