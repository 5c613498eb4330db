"""The vehicle as the companion sees it (companion.vehicle): the pilot-override check on its HEARTBEAT,
and a rebooted vehicle told apart from an override."""
import collections
import math
import time

import pytest

from companion.offboard import VehicleSnapshot
from companion.vehicle import (OFFBOARD_CUSTOM_MODE, Vehicle, VehicleLost, VehicleStatus, override_of,
                               px4_mode_name)

POSCTL, LOITER, LAND, RTL, STABILIZED = 0x00030000, 0x03040000, 0x06040000, 0x05040000, 0x00070000


@pytest.mark.parametrize("custom_mode, name", [(OFFBOARD_CUSTOM_MODE, "OFFBOARD"), (POSCTL, "POSCTL"),
                                               (LOITER, "AUTO.LOITER"), (LAND, "AUTO.LAND"), (RTL, "AUTO.RTL"),
                                               (STABILIZED, "STABILIZED"), (0x00090000, "mode 0x00090000")])
def test_that_px4_mode_names_follow_the_custom_mode_layout(custom_mode, name):
    assert px4_mode_name(custom_mode) == name


@pytest.mark.parametrize("armed, custom_mode, reason", [
    (True, OFFBOARD_CUSTOM_MODE, None), (True, POSCTL, "POSCTL"), (True, LOITER, "AUTO.LOITER"),
    (True, LAND, "AUTO.LAND"), (False, OFFBOARD_CUSTOM_MODE, "disarmed"), (False, POSCTL, "disarmed")])
def test_that_anything_but_armed_in_offboard_is_an_override(armed, custom_mode, reason):
    assert override_of(VehicleStatus(armed, custom_mode, 2, 10.0), since_wall_s=9.0) == reason


def test_that_only_a_heartbeat_after_the_handshake_counts():
    status = VehicleStatus(True, POSCTL, 2, 10.0)
    assert override_of(status, since_wall_s=10.0) is None  # sent before the companion's commands took effect
    assert override_of(status, since_wall_s=-math.inf) == "POSCTL"
    assert override_of(None, since_wall_s=-math.inf) is None  # nothing heard yet


def test_that_a_rebooted_vehicles_first_heartbeat_is_a_lost_vehicle_not_an_override():
    v = Vehicle(None, None, None, collections.Counter())
    v.snapshot = VehicleSnapshot(60_000, (-16.0, 0.0, 4.0), (0.0, 0.0, 0.0), time.monotonic())
    v.status = VehicleStatus(False, LOITER, 1, time.monotonic() + 1e-6)  # the new vehicle: disarmed, on the ground
    assert v.override(-math.inf) is None  # no position since that heartbeat: undecided
    v.rebooted = True  # its first position, as Vehicle.rx_loop takes it: the clock went back
    v.snapshot = VehicleSnapshot(20, (-16.0, 0.0, 0.0), (0.0, 0.0, 0.0), time.monotonic() + 2e-6)
    with pytest.raises(VehicleLost, match="rebooted"):
        v.override(-math.inf)
    v.snapshot = VehicleSnapshot(40, (-16.0, 0.0, 0.0), (0.0, 0.0, 0.0), time.monotonic() + 3e-6)
    assert v.override(-math.inf) == "disarmed"  # no reboot: disarmed while the companion flew it
