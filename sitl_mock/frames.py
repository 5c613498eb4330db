"""ENU/FLU (inside the simulator) <-> NED/FRD (on the wire, PX4's LOCAL_NED).

ENU: x east, y north, z up; NED: x north, y east, z down. For vectors
x_n = y_e, y_n = x_e, z_n = -z_e (the map is its own inverse); headings
yaw_ned = pi/2 - yaw_enu. Body frames: FLU inside, FRD on the wire (PX4).
All functions are pure and work on plain floats.
"""
from __future__ import annotations

import math

_S = math.sqrt(0.5)
# q_{NED<-ENU}: rotation by pi about (1, 1, 0)/sqrt(2); q_{FLU<-FRD}: pi about x.
_Q_NED_ENU = (0.0, _S, _S, 0.0)
_Q_FLU_FRD = (0.0, 1.0, 0.0, 0.0)


def enu_to_ned(v) -> tuple[float, float, float]:
    """A position, velocity or acceleration from ENU to NED (its own inverse)."""
    return (v[1], v[0], -v[2])


ned_to_enu = enu_to_ned


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """Heading from ENU (from +x east, counter-clockwise) to NED (from north, clockwise)."""
    return wrap_pi(0.5 * math.pi - yaw_enu_rad)


yaw_ned_to_enu = yaw_enu_to_ned


def wrap_pi(angle_rad: float) -> float:
    """Angle into [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def quat_mul(a, b) -> tuple[float, float, float, float]:
    """Hamilton product a (x) b of [w, x, y, z] quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def quat_enu_flu_to_ned_frd(q) -> tuple[float, float, float, float]:
    """Attitude body(FLU)->ENU as body(FRD)->NED, w >= 0 (what ATTITUDE_QUATERNION carries)."""
    out = quat_mul(quat_mul(_Q_NED_ENU, q), _Q_FLU_FRD)
    return out if out[0] >= 0.0 else (-out[0], -out[1], -out[2], -out[3])


def euler_zyx(q) -> tuple[float, float, float]:
    """Roll, pitch, yaw (rad, ZYX convention) of a [w, x, y, z] quaternion."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def rates_flu_to_frd(omega) -> tuple[float, float, float]:
    """Body rates FLU -> FRD (its own inverse)."""
    return (omega[0], -omega[1], -omega[2])
