"""The daemon's parameter table: every setting of `lfc companion` declared once (flag, unit,
range, default, meaning), parsed from the command line and validated at the door into one
frozen `DaemonSettings` that the daemon's parts read. Nothing else in the daemon sees argparse.
"""
from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

from companion.core.robust import DEFAULT_LEARNER, LEARNERS
from companion.daemon import protocol as pr
from companion.daemon.time_scale import MAX_DRAG_FF_PER_S, SETPOINT_PREVIEW_S

MAX_TAKEOVER_OUTSIDE_M = 30.0
"""How far outside the scenario region the vehicle may be when the companion takes it over, m."""


class SettingsError(ValueError):
    """A setting is out of its range; the message names the flag."""


@dataclass(frozen=True)
class DaemonSettings:
    """What `lfc companion` was told: links, journal, task, filter, and the session's rules."""

    vehicle_url: str = "udpin:0.0.0.0:14540"
    gcs_url: str = "udpout:127.0.0.1:14550"
    state_path: str = "lfc-state.db"
    scenario: str = "paper"
    cost: str = "4d"
    learner: str | None = None  # None: the journal's learner, else DEFAULT_LEARNER (`resolved_learner`)
    filter: str = "on"
    filter_model: str | None = None
    signing_key_path: str | None = None
    vehicle_signing_key_path: str | None = None
    autostart: bool = False
    max_flights: int = 20
    success: str = "flown"
    exit_on_done: bool = False
    gcs_required: bool = True
    max_takeover_m: float = MAX_TAKEOVER_OUTSIDE_M
    time_scale: float | None = None  # None: the least scale within the vehicle's limits, per plan
    setpoint_preview_s: float = SETPOINT_PREVIEW_S
    drag_ff_per_s: float = 0.0  # the airframe's linear drag / mass, fed forward (0: off)
    vehicle_system: int = 1
    verbose: bool = False

    def resolved_learner(self, journal_learner: str | None) -> str:
        """The learner to run: the one asked for, else the journal's, else DEFAULT_LEARNER."""
        return self.learner or journal_learner or DEFAULT_LEARNER

    def __post_init__(self) -> None:
        if self.cost not in ("4d", "7d"):
            raise SettingsError(f"--cost must be 4d or 7d, not {self.cost!r}")
        if self.learner is not None and self.learner not in LEARNERS:
            raise SettingsError(f"--learner must be one of {', '.join(LEARNERS)}, not {self.learner!r}")
        if self.filter not in ("on", "off"):
            raise SettingsError(f"--filter must be on or off, not {self.filter!r}")
        if self.success not in ("flown", "plan"):
            raise SettingsError(f"--success must be flown or plan, not {self.success!r}")
        if not 1 <= self.max_flights <= pr.MAX_FLIGHTS:
            raise SettingsError(f"--max-flights must be in 1..{pr.MAX_FLIGHTS}")
        if not (math.isfinite(self.max_takeover_m) and 0 <= self.max_takeover_m <= 10_000):
            raise SettingsError(f"--max-takeover-m must be a distance in [0, 10000] m, not {self.max_takeover_m}")
        if self.time_scale is not None and not (math.isfinite(self.time_scale) and 1.0 <= self.time_scale <= 10.0):
            raise SettingsError(f"--time-scale must be in [1, 10], not {self.time_scale}")
        if not (math.isfinite(self.setpoint_preview_s) and 0.0 <= self.setpoint_preview_s <= 2.0):
            raise SettingsError(f"--setpoint-preview must be in [0, 2] s, not {self.setpoint_preview_s}")
        if not (math.isfinite(self.drag_ff_per_s) and 0.0 <= self.drag_ff_per_s <= MAX_DRAG_FF_PER_S):
            raise SettingsError(f"--drag-ff must be in [0, {MAX_DRAG_FF_PER_S:g}] 1/s, not {self.drag_ff_per_s}")
        if not 1 <= self.vehicle_system <= 254:
            raise SettingsError(f"--vehicle-system must be a MAVLink system id in 1..254, not {self.vehicle_system}")

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "DaemonSettings":
        """The settings of a parsed `lfc companion` command line (SettingsError naming the flag)."""
        return cls(vehicle_url=args.vehicle, gcs_url=args.gcs, state_path=args.state, scenario=args.scenario,
                   cost=args.cost, learner=args.learner, filter=args.filter, filter_model=args.filter_model,
                   signing_key_path=args.signing_key, vehicle_signing_key_path=args.vehicle_signing_key,
                   autostart=args.autostart, max_flights=args.max_flights, success=args.success,
                   exit_on_done=args.exit_on_done, gcs_required=not args.no_gcs_required,
                   max_takeover_m=args.max_takeover_m, time_scale=args.time_scale,
                   setpoint_preview_s=args.setpoint_preview, drag_ff_per_s=args.drag_ff,
                   vehicle_system=args.vehicle_system,
                   verbose=args.verbose)

    @classmethod
    def parse(cls, argv: list[str]) -> "DaemonSettings":
        """Parse and validate a command line; argparse's exit 2 with the flag named on bad input."""
        parser = build_parser()
        args = parser.parse_args(argv)
        try:
            return cls.from_args(args)
        except SettingsError as err:
            parser.error(str(err))
            raise  # parser.error exits


def _distance_m(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and 0 <= v <= 10_000):
        raise argparse.ArgumentTypeError(f"must be a distance in [0, 10000] m: {text!r}")
    return v


def _bounded(kind, low, high, what):
    """An argparse type: a `kind` number in [low, high], else the error naming `what`."""
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            v = math.nan
        if not (math.isfinite(v) and low <= v <= high):
            raise argparse.ArgumentTypeError(f"must be {what} in [{low:g}, {high:g}]: {text!r}")
        return v
    return parse


def build_parser() -> argparse.ArgumentParser:
    """The command line of `lfc companion`: one flag per `DaemonSettings` field."""
    d = DaemonSettings()
    p = argparse.ArgumentParser(prog="lfc companion",
                                description="the companion-computer daemon (paper Fig. 1 over MAVLink)")
    p.add_argument("--vehicle", default=d.vehicle_url, metavar="URL", help="vehicle link (PX4 sends to 14540)")
    p.add_argument("--gcs", default=d.gcs_url, metavar="URL", help="ground-station link")
    p.add_argument("--state", default=d.state_path, metavar="PATH", help="SQLite journal (resumed if it exists)")
    p.add_argument("--scenario", default=d.scenario,
                   help="scenario name (companion/scenarios/NAME.toml) or path")
    p.add_argument("--cost", choices=("4d", "7d"), default=d.cost)
    p.add_argument("--learner", choices=LEARNERS, default=d.learner,
                   help="how corrections move theta: robust (a posterior in which any cut may be wrong), "
                        "cutting-plane (the paper's), or a research design (companion.core.robust). Default: "
                        f"the journal's learner, {DEFAULT_LEARNER} for a new journal; a journal resumes only "
                        "with its own")
    p.add_argument("--filter", choices=("on", "off"), default=d.filter,
                   help="correction filter (companion/models/filter.onnx)")
    p.add_argument("--filter-model", default=None, metavar="PATH")
    p.add_argument("--signing-key", default=None, metavar="FILE", help="MAVLink 2 signing on the station link")
    p.add_argument("--vehicle-signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing on the vehicle link (PX4 with a signing key on its SD card)")
    p.add_argument("--autostart", action="store_true", help="start the session without waiting for USER_2 start")
    p.add_argument("--max-flights", type=int, default=d.max_flights)
    p.add_argument("--success", choices=("flown", "plan"), default=d.success,
                   help="what must pass the gate check to end the session")
    p.add_argument("--exit-on-done", action="store_true", help="exit when the session is done (0 on success)")
    p.add_argument("--no-gcs-required", action="store_true", help="fly on without a station heartbeat")
    p.add_argument("--max-takeover-m", type=_distance_m, default=d.max_takeover_m, metavar="M",
                   help="refuse a vehicle further than this off the scenario region at the handshake "
                        f"(default {MAX_TAKEOVER_OUTSIDE_M:g}; a launch site beside the region needs more)")
    p.add_argument("--time-scale", type=_bounded(float, 1.0, 10.0, "a time scale"), default=None, metavar="S",
                   help="fly every plan S times slower than planned (default: the least S that keeps each "
                        "plan within the limits the vehicle reports; companion.daemon.time_scale)")
    p.add_argument("--setpoint-preview", type=_bounded(float, 0.0, 2.0, "a time in s"), default=d.setpoint_preview_s,
                   metavar="S", help=f"stream a flight's setpoints S seconds ahead of its plan, the vehicle's lag "
                                     f"in following them (default {SETPOINT_PREVIEW_S:g}, PX4's; 0: none)")
    p.add_argument("--drag-ff", type=_bounded(float, 0.0, MAX_DRAG_FF_PER_S, "a drag per mass in 1/s"),
                   default=d.drag_ff_per_s, metavar="K",
                   help="feed the airframe's linear drag forward: K (1/s, drag / mass) times the plan's velocity "
                        "is added to each acceleration setpoint (default 0: off; PX4 SIH's airframe: 0.7)")
    p.add_argument("--vehicle-system", type=_bounded(int, 1, 254, "a MAVLink system id"), default=d.vehicle_system,
                   metavar="N", help="the autopilot's MAVLink system id (PX4's MAV_SYS_ID; SITL instance i has i + 1)")
    p.add_argument("-v", "--verbose", action="store_true")
    return p
