"""Outgoing telemetry as PX4 sends it: pure builders of pymavlink messages from the state.

Every timestamp is simulation time: time_boot_ms = t_sim * 1e3, time_usec = t_sim * 1e6,
so a client that follows the vehicle's clock stays consistent at any `--speed`. Rates
(STREAM_INTERVALS_S) are per simulated second: 50 Hz of LOCAL_POSITION_NED at --speed 10
are 500 datagrams per wall-clock second. Wire frames: LOCAL_NED, body FRD.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .frames import enu_to_ned, euler_zyx, quat_enu_flu_to_ned_frd, rates_flu_to_frd
from .link import mavlink

EARTH_RADIUS_M = 6378137.0
MAV_TYPE_QUADROTOR = 2
MAV_AUTOPILOT_PX4 = 12

# message id -> default interval in simulated seconds (PX4's onboard-link rates, rounded)
STREAM_INTERVALS_S: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.02,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 0.02,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 0.02,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.2,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.1,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 0.2,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 2.0,
}

_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
            | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_AHRS
            | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY | mavlink.MAV_SYS_STATUS_PREARM_CHECK)
CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # "v1.15.0 official", PX4's encoding


@dataclass(frozen=True)
class GeoOrigin:
    """Where local (0, 0, 0) is on the Earth (PX4 SITL's default: Zurich, 488 m AMSL)."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_amsl_m: float = 488.0

    def to_global(self, pos_ned_m) -> tuple[int, int, int]:
        """Local NED -> (lat 1e7 deg, lon 1e7 deg, alt AMSL mm), flat-Earth."""
        lat = self.lat_deg + math.degrees(pos_ned_m[0] / EARTH_RADIUS_M)
        lon = self.lon_deg + math.degrees(pos_ned_m[1] / (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))))
        return int(round(lat * 1e7)), int(round(lon * 1e7)), int(round((self.alt_amsl_m - pos_ned_m[2]) * 1e3))


def t_boot_ms(t_sim_s: float) -> int:
    """time_boot_ms of a simulation time (wraps at 2^32 as the field does)."""
    return int(t_sim_s * 1e3) & 0xFFFFFFFF


def heartbeat(armed: bool, custom_mode: int, system_status: int):
    """HEARTBEAT: quadrotor, PX4, CUSTOM_MODE_ENABLED (+ SAFETY_ARMED)."""
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return mavlink.MAVLink_heartbeat_message(MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, base, custom_mode,
                                             system_status, 3)


def local_position_ned(t_s: float, x):
    """LOCAL_POSITION_NED from an ENU state."""
    p, v = enu_to_ned(x[0:3]), enu_to_ned(x[3:6])
    return mavlink.MAVLink_local_position_ned_message(t_boot_ms(t_s), p[0], p[1], p[2], v[0], v[1], v[2])


def attitude(t_s: float, x):
    """ATTITUDE (roll, pitch, yaw of body FRD in NED) from an ENU/FLU state."""
    roll, pitch, yaw = euler_zyx(quat_enu_flu_to_ned_frd(x[6:10]))
    w = rates_flu_to_frd(x[10:13])
    return mavlink.MAVLink_attitude_message(t_boot_ms(t_s), roll, pitch, yaw, w[0], w[1], w[2])


def attitude_quaternion(t_s: float, x):
    """ATTITUDE_QUATERNION (body FRD -> NED) from an ENU/FLU state."""
    q = quat_enu_flu_to_ned_frd(x[6:10])
    w = rates_flu_to_frd(x[10:13])
    return mavlink.MAVLink_attitude_quaternion_message(t_boot_ms(t_s), q[0], q[1], q[2], q[3], w[0], w[1], w[2],
                                                       [0.0, 0.0, 0.0, 0.0])


def global_position_int(t_s: float, x, origin: GeoOrigin, home_ned_m):
    """GLOBAL_POSITION_INT around the fixed origin; relative_alt above home."""
    p, v = enu_to_ned(x[0:3]), enu_to_ned(x[3:6])
    lat, lon, alt = origin.to_global(p)
    hdg = euler_zyx(quat_enu_flu_to_ned_frd(x[6:10]))[2]
    cdeg = int(round(math.degrees(hdg) * 100)) % 36000
    return mavlink.MAVLink_global_position_int_message(
        t_boot_ms(t_s), lat, lon, alt, int(round((home_ned_m[2] - p[2]) * 1e3)),
        _i16(v[0] * 100), _i16(v[1] * 100), _i16(v[2] * 100), cdeg)


def gps_raw_int(t_s: float, x, origin: GeoOrigin):
    """GPS_RAW_INT: a 3D fix with 12 satellites at the true position."""
    p, v = enu_to_ned(x[0:3]), enu_to_ned(x[3:6])
    lat, lon, alt = origin.to_global(p)
    speed = math.hypot(v[0], v[1])
    cog = int(round(math.degrees(math.atan2(v[1], v[0])) * 100)) % 36000 if speed > 0.1 else 65535
    return mavlink.MAVLink_gps_raw_int_message(int(t_s * 1e6), 3, lat, lon, alt, 70, 100,
                                               min(int(speed * 100), 65534), cog, 12)


def home_position(t_s: float, home_ned_m, origin: GeoOrigin):
    """HOME_POSITION at the vehicle's start."""
    lat, lon, alt = origin.to_global(home_ned_m)
    return mavlink.MAVLink_home_position_message(lat, lon, alt, home_ned_m[0], home_ned_m[1], home_ned_m[2],
                                                 [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(t_s * 1e6))


def sys_status(load_permille: int):
    """SYS_STATUS: all sensors present, enabled and healthy (pre-arm checks pass)."""
    return mavlink.MAVLink_sys_status_message(_SENSORS, _SENSORS, _SENSORS, max(0, min(load_permille, 1000)),
                                              16000, 500, 90, 0, 0, 0, 0, 0, 0)


def extended_sys_state(landed_state: int):
    """EXTENDED_SYS_STATE: not a VTOL; PX4's land-detector state."""
    return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, landed_state)


def autopilot_version(sys_id: int):
    """AUTOPILOT_VERSION: PX4-like capabilities (bytewise parameters, MAVLink 2)."""
    return mavlink.MAVLink_autopilot_version_message(
        CAPABILITIES, FLIGHT_SW_VERSION, FLIGHT_SW_VERSION, 0, 0, [0] * 8, [0] * 8, [0] * 8,
        0, 0, 0x4C46435349544C00 | sys_id, [0] * 18)


def statustext(severity: int, text: str):
    """STATUSTEXT with the text cut to the field's 50 characters."""
    return mavlink.MAVLink_statustext_message(severity, text.encode("ascii", "replace")[:50], 0, 0)


def _i16(v: float) -> int:
    return int(max(-32767, min(32767, round(v))))
