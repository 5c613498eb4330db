"""The ground-station side of the correction protocol (README.md, "Correction protocol"), shared by
`lfc teacher` and `lfc gcs`: one MAVLink endpoint as system 255, a 1 Hz GCS heartbeat,
the companion's published state, presses sent with sequence numbers and resent until
acknowledged.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

from companion import protocol as pr
from companion.link import Endpoint, mavlink

RESEND_S = 0.25  # resend an unacknowledged press after this long (wall)
MAX_TRIES = 8


@dataclass
class Pending:
    seq: int
    msg: object
    sent_wall: float
    tries: int = 1


@dataclass
class CompanionView:
    """What the station knows of the companion (from its NAMED_VALUE_FLOAT / STATUSTEXT)."""

    state: int | None = None
    flight: int = 0
    fl_t0_s: float = math.nan
    fl_dur_s: float = math.nan
    theta: dict = field(default_factory=dict)
    volume: float = math.nan
    cuts: int = 0
    heard_wall: float = -math.inf
    vehicle_heard_wall: float = -math.inf

    def update(self, name: str, value: float) -> bool:
        """Take one NAMED_VALUE_FLOAT of the companion; True if it changed the view."""
        if not math.isfinite(value):
            return False
        before = (self.state, self.flight, self.fl_t0_s, self.fl_dur_s, self.volume, self.cuts, dict(self.theta))
        if name == "state":
            self.state = int(value)
        elif name == "flight":
            self.flight = int(value)
        elif name == "fl_t0":
            self.fl_t0_s = float(value)
        elif name == "fl_dur":
            self.fl_dur_s = float(value)
        elif name.startswith("theta"):
            self.theta[name] = float(value)
        elif name == "volume":
            self.volume = float(value)
        elif name == "cuts":
            self.cuts = int(value)
        else:
            return False
        after = (self.state, self.flight, self.fl_t0_s, self.fl_dur_s, self.volume, self.cuts, self.theta)
        return repr(before) != repr(after)  # repr: NaN equals NaN


class Station:
    """A ground station on the companion's station link."""

    def __init__(self, url: str, signing_key: bytes | None = None, seq_base: int | None = None) -> None:
        self.ep = Endpoint(url, pr.GCS_SYS_ID, mavlink.MAV_COMP_ID_MISSIONPLANNER, name="station",
                           signing_key=signing_key, link_id=1, accept_unsigned=True)
        self.view = CompanionView()
        self.seq = seq_base if seq_base is not None else 1 + int(time.time() * 10) % (pr.MAX_SEQ // 2)
        self.pending: dict[int, Pending] = {}
        self.acks: dict[int, object] = {}  # seq -> last COMMAND_ACK for USER_1
        self.control_acks: list = []
        self.texts: list[str] = []
        self.positions: list = []  # LOCAL_POSITION_NED messages since the last drain
        self.sent = self.acked = self.denied = self.given_up = 0
        self._last_hb = -math.inf

    def heartbeat(self) -> None:
        now = time.monotonic()
        if now - self._last_hb >= 1.0:
            self._last_hb = now
            self.ep.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                                           0, 0, mavlink.MAV_STATE_ACTIVE, 3))

    def poll(self, timeout_s: float = 0.02) -> list:
        """Receive, update the view, resend what is due; returns the messages."""
        self.heartbeat()
        msgs = self.ep.receive(timeout_s)
        now = time.monotonic()
        for msg in msgs:
            kind = msg.get_type()
            src_comp = msg.get_srcComponent()
            if src_comp == pr.COMPANION_COMP_ID:
                self.view.heard_wall = now
            elif src_comp == 1:
                self.view.vehicle_heard_wall = now
            if kind == "NAMED_VALUE_FLOAT" and src_comp == pr.COMPANION_COMP_ID:
                self._on_value(msg.name.rstrip("\x00") if isinstance(msg.name, str) else msg.name, msg.value)
            elif kind == "COMMAND_ACK" and msg.target_system == pr.GCS_SYS_ID:
                self._on_ack(msg)
            elif kind == "STATUSTEXT":
                self.texts.append(msg.text)
            elif kind == "LOCAL_POSITION_NED":
                self.positions.append(msg)
        for p in list(self.pending.values()):
            if now - p.sent_wall >= RESEND_S:
                if p.tries >= MAX_TRIES:
                    del self.pending[p.seq]
                    self.given_up += 1
                    continue
                self.ep.send(p.msg)
                p.tries += 1
                p.sent_wall = now
        return msgs

    def _on_value(self, name: str, value: float) -> None:
        self.view.update(name, value)

    def _on_ack(self, msg) -> None:
        if msg.command == pr.MAV_CMD_USER_1:
            seq = int(msg.result_param2)
            if seq in self.pending:
                del self.pending[seq]
                if msg.result == pr.ACCEPTED:
                    self.acked += 1
                else:
                    self.denied += 1
            self.acks[seq] = msg
        elif msg.command == pr.MAV_CMD_USER_2:
            self.control_acks.append(msg)

    def press(self, key: int, t_s: float = math.nan, flight: int = 0) -> int:
        """Send a key press (resent until acknowledged); returns its sequence number."""
        seq = self.seq
        self.seq += 1
        msg = mavlink.MAVLink_command_long_message(1, pr.COMPANION_COMP_ID, pr.MAV_CMD_USER_1, 0, float(key),
                                                   float(seq), float(t_s), float(flight), 0.0, 0.0, 0.0)
        self.ep.send(msg)
        self.pending[seq] = Pending(seq, msg, time.monotonic())
        self.sent += 1
        return seq

    def control(self, action: pr.Action) -> None:
        self.ep.send(mavlink.MAVLink_command_long_message(1, pr.COMPANION_COMP_ID, pr.MAV_CMD_USER_2, 0,
                                                          float(int(action)), 0, 0, 0, 0, 0, 0))

    def close(self) -> None:
        self.ep.close()
