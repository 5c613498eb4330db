"""A minimal offboard client of the simulated vehicle, for tests, the bench and manual checks.

Not the companion's link (that lives in `companion/`): a small, blocking, single-thread
MAVLink 2 endpoint that binds a UDP port (the vehicle is started with
`udpout:127.0.0.1:<port>`), learns the vehicle's address from its first datagram, keeps
the latest message of each type, and streams SET_POSITION_TARGET_LOCAL_NED converted
from ENU. `Reference` turns a plan sampled every dt (ENU positions and velocities) into
smooth position + velocity + acceleration setpoints (a clamped cubic spline).
"""
from __future__ import annotations

import collections
import math
import socket
import time

import numpy as np
from scipy.interpolate import CubicSpline

from .frames import enu_to_ned, yaw_enu_to_ned
from .link import mavlink

MASK_POS_VEL_ACC_YAW = 2048  # ignore yaw rate only (PX4-NOTES.md)


class Client:
    """Blocking MAVLink client: `recv`, `wait_for`, `command`, `send_setpoint_enu`."""

    def __init__(self, sys_id: int = 1, comp_id: int = 191, host: str = "127.0.0.1") -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.vehicle_addr: tuple[str, int] | None = None
        self._mav = mavlink.MAVLink(None, srcSystem=sys_id, srcComponent=comp_id)
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self.latest: dict[str, object] = {}
        self.counts: collections.Counter = collections.Counter()
        self.statustexts: list[str] = []
        self.acks: list = []
        self.params: dict[str, object] = {}  # param_id -> last PARAM_VALUE
        self.positions_enu: list[tuple[float, tuple]] = []  # (vehicle time s, ENU position m)
        self._follow = None
        self.follow_lead_s = 0.01

    @property
    def vehicle_url(self) -> str:
        """The --mavlink URL a vehicle must be started with to talk to this client."""
        return f"udpout:127.0.0.1:{self.port}"

    def recv(self, timeout_s: float = 0.05) -> list:
        """Messages that arrive within timeout_s (returns after the first datagram batch)."""
        out = []
        deadline = time.monotonic() + timeout_s
        while True:
            self.sock.settimeout(max(deadline - time.monotonic(), 0.0005))
            try:
                data, addr = self.sock.recvfrom(65535)
            except (socket.timeout, BlockingIOError):
                return out
            except OSError:
                continue
            self.vehicle_addr = addr
            for msg in self._parser.parse_buffer(data) or []:
                kind = msg.get_type()
                self.latest[kind] = msg
                self.counts[kind] += 1
                if kind == "STATUSTEXT":
                    self.statustexts.append(msg.text)
                elif kind == "COMMAND_ACK":
                    self.acks.append(msg)
                elif kind == "PARAM_VALUE":
                    self.params[msg.param_id] = msg
                elif kind == "LOCAL_POSITION_NED":
                    self._on_position(msg)
                out.append(msg)
            self.sock.settimeout(0.0)
            deadline = time.monotonic()  # drain what is queued, then return

    def follow(self, setpoint_at) -> None:
        """Stream on the vehicle's clock: for each LOCAL_POSITION_NED (time t) send
        setpoint_at(t + follow_lead_s) -> (pos, vel, acc, yaw) ENU, or nothing if it returns None.
        `follow(None)` stops the stream."""
        self._follow = setpoint_at

    def _on_position(self, msg) -> None:
        t_s = msg.time_boot_ms * 1e-3
        self.positions_enu.append((t_s, (msg.y, msg.x, -msg.z)))
        if self._follow is not None:
            sp = self._follow(t_s + self.follow_lead_s)
            if sp is not None:
                self.send_setpoint_enu(msg.time_boot_ms, *sp)

    def vehicle_time_s(self) -> float:
        """The vehicle's clock as last heard (LOCAL_POSITION_NED.time_boot_ms)."""
        return self.positions_enu[-1][0] if self.positions_enu else 0.0

    def run_for(self, sim_s: float, timeout_s: float = 60.0) -> None:
        """Keep receiving (and following) for sim_s of the vehicle's time."""
        self.wait_until(lambda: True, sim_s, timeout_s)

    def wait_until(self, cond, min_sim_s: float = 0.0, timeout_s: float = 60.0) -> None:
        """Receive until cond() holds and min_sim_s of vehicle time has passed; raises TimeoutError."""
        self.recv(0.01)
        start = self.vehicle_time_s()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.recv(0.02)
            if self.vehicle_time_s() - start >= min_sim_s and cond():
                return
        raise TimeoutError("condition not reached")

    def wait_for(self, kind: str, timeout_s: float = 5.0, cond=None):
        """The next message of a type (satisfying cond); raises TimeoutError."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for msg in self.recv(0.05):
                if msg.get_type() == kind and (cond is None or cond(msg)):
                    return msg
        raise TimeoutError(f"no {kind} within {timeout_s} s")

    def send(self, msg) -> None:
        """Send one message to the vehicle (after its first datagram has been heard)."""
        if self.vehicle_addr is None:
            self.wait_for("HEARTBEAT")
        self.sock.sendto(msg.pack(self._mav), self.vehicle_addr)
        self._mav.seq = (self._mav.seq + 1) % 256

    def command(self, command: int, *params: float, target=(1, 1), timeout_s: float = 2.0,
                during=None) -> int:
        """COMMAND_LONG and its COMMAND_ACK result; `during()` is called while waiting."""
        p = list(params) + [0.0] * (7 - len(params))
        self.send(mavlink.MAVLink_command_long_message(target[0], target[1], command, 0, *p))
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if during is not None:
                during()
            for msg in self.recv(0.02):
                if msg.get_type() == "COMMAND_ACK" and msg.command == command:
                    return msg.result
        raise TimeoutError(f"no COMMAND_ACK for {command}")

    def send_setpoint_enu(self, t_boot_ms: int, pos_enu_m, vel_enu_m_s=(0.0, 0.0, 0.0),
                          acc_enu_m_s2=(0.0, 0.0, 0.0), yaw_enu_rad: float = 0.0,
                          type_mask: int = MASK_POS_VEL_ACC_YAW, target=(1, 1)) -> None:
        """SET_POSITION_TARGET_LOCAL_NED from ENU values (converted here, in one place)."""
        p, v, a = enu_to_ned(pos_enu_m), enu_to_ned(vel_enu_m_s), enu_to_ned(acc_enu_m_s2)
        self.send(mavlink.MAVLink_set_position_target_local_ned_message(
            t_boot_ms & 0xFFFFFFFF, target[0], target[1], mavlink.MAV_FRAME_LOCAL_NED, type_mask,
            p[0], p[1], p[2], v[0], v[1], v[2], a[0], a[1], a[2], yaw_enu_to_ned(yaw_enu_rad), 0.0))

    def close(self) -> None:
        """Close the socket."""
        self.sock.close()


class Reference:
    """A smooth ENU reference through plan samples: pos, vel, acc at any time (clamped spline)."""

    def __init__(self, pos_enu_m, vel_enu_m_s, dt_s: float, t0_s: float = 0.0) -> None:
        pos = np.asarray(pos_enu_m, dtype=float)
        vel = np.asarray(vel_enu_m_s, dtype=float)
        if pos.ndim != 2 or pos.shape[1] != 3 or pos.shape != vel.shape or len(pos) < 2:
            raise ValueError("Reference: need (N, 3) positions and velocities, N >= 2")
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))):
            raise ValueError("Reference: non-finite plan")
        self.t0_s, self.dt_s = t0_s, dt_s
        self.duration_s = dt_s * (len(pos) - 1)
        times = t0_s + dt_s * np.arange(len(pos))
        self._spline = CubicSpline(times, pos, bc_type=((1, vel[0]), (1, vel[-1])))
        self._end = (pos[-1], vel[-1])

    def sample(self, t_s: float) -> tuple[tuple, tuple, tuple]:
        """(pos, vel, acc) at time t_s; before the start the first sample, after the end the last at rest."""
        t = min(max(t_s, self.t0_s), self.t0_s + self.duration_s)
        s = self._spline
        if t_s > self.t0_s + self.duration_s:
            return tuple(self._end[0]), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        return tuple(s(t)), tuple(s(t, 1)), tuple(s(t, 2))


def min_jerk(p0, p1, duration_s: float, n: int = 51):
    """Samples (positions, velocities, dt) of a minimum-jerk move from p0 to p1 at rest."""
    tau = np.linspace(0.0, 1.0, n)[:, None]
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    shape = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    dshape = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / duration_s
    return p0 + (p1 - p0) * shape, (p1 - p0) * dshape, duration_s / (n - 1)


def rms(errors) -> float:
    """Root mean square of a sequence of error norms."""
    e = np.asarray(errors, dtype=float)
    return float(math.sqrt(np.mean(e * e))) if e.size else math.nan
