"""`lfc sitl`: run the simulated PX4 vehicle over MAVLink (or benchmark it with --bench).

    lfc sitl [--mavlink URL] [--speed N] [--seed N] [--wind M] [--noise] [--home-enu X Y Z]
             [--yaw-enu RAD] [--param NAME=VALUE ...] [--signing-key FILE] [--duration S]
             [--bench [--json]]

URL: udpout:HOST:PORT (default PX4's udpout:127.0.0.1:14540) or udpin:HOST:PORT.
--speed N runs N simulated seconds per wall second; every timestamp sent is simulation
time. --signing-key FILE: MAVLink 2 signing, as PX4 with a key on its SD card (outgoing signed,
incoming must be signed but HEARTBEAT and RADIO_STATUS; key file as `lfc companion`'s).
Exit codes: 0 done (also on SIGTERM / SIGINT), 1 bench below its goal, 2 bad usage.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
import threading

from .link import LinkError, read_key_file
from .physics import NoiseParams, WindParams


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):
        """Exit 2 with a clear message on stderr (argparse's convention, with our prefix)."""
        self.print_usage(sys.stderr)
        print(f"lfc sitl: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _positive(text: str) -> float:
    value = float(text)
    if not (value > 0.0 and math.isfinite(value) and value <= 1000.0):
        raise argparse.ArgumentTypeError(f"must be in (0, 1000], got {text}")
    return value


def _seed(text: str) -> int:
    """A seed numpy's generators take: a non-negative integer (as every `lfc` --seed)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0: {text!r}")
    return value


def _wind(text: str) -> float:
    value = float(text)
    if not (0.0 <= value <= 30.0):
        raise argparse.ArgumentTypeError(f"wind gust std must be in [0, 30] m/s, got {text}")
    return value


def _param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    return name.strip().upper(), float(value)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of `lfc sitl`."""
    p = _Parser(prog="lfc sitl", description="Simulated PX4 quadrotor over MAVLink 2 (paper eq. 1-2 physics).")
    p.add_argument("--mavlink", default="udpout:127.0.0.1:14540", metavar="URL",
                   help="pymavlink connection string: udpout:HOST:PORT or udpin:HOST:PORT")
    p.add_argument("--speed", type=_positive, default=1.0, help="simulated seconds per wall second")
    p.add_argument("--seed", type=_seed, default=0, help="seed of wind and sensor noise (>= 0)")
    p.add_argument("--wind", type=_wind, default=0.0, metavar="M", help="gust std in m/s (0: calm)")
    p.add_argument("--noise", action="store_true", help="add typical EKF-like estimate noise")
    p.add_argument("--home-enu", type=float, nargs=3, default=(-16.0, 0.0, 0.0), metavar=("X", "Y", "Z"),
                   help="start position on the ground, ENU m (default: below the paper's start)")
    p.add_argument("--yaw-enu", type=float, default=0.0, metavar="RAD", help="start heading, ENU")
    p.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE",
                   help="set a PX4 parameter at start (e.g. COM_OF_LOSS_T=0.5)")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing key file (32 bytes, 64 hex digits or a passphrase)")
    p.add_argument("--duration", type=_positive, default=None, metavar="S",
                   help="stop after S simulated seconds")
    p.add_argument("--bench", action="store_true", help="measure simulation speed instead of serving")
    p.add_argument("--json", action="store_true", help="with --bench: print the result as JSON (last line)")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of `lfc sitl`; returns the exit code."""
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(message)s")
    if args.bench:
        from .bench import GOAL_SPEED_X, run
        result = run()
        print(json.dumps(result) if args.json else
              f"sim speed {result['sim_speed_x']:.1f}x real time, RK4 {result['rk4_hz']:.0f} Hz, "
              f"telemetry {result['telemetry_hz']:.0f} msg/s")
        return 0 if result["sim_speed_x"] >= GOAL_SPEED_X else 1
    from .vehicle import Vehicle, VehicleConfig
    try:
        key = None if args.signing_key is None else read_key_file(args.signing_key)
        config = VehicleConfig(
            url=args.mavlink, speed=args.speed, seed=args.seed, home_enu_m=tuple(args.home_enu),
            yaw_enu_rad=args.yaw_enu, wind=WindParams(gust_std_m_s=args.wind),
            noise=NoiseParams(pos_std_m=0.02, vel_std_m_s=0.02, att_std_rad=0.002, gyro_std_rad_s=0.005)
            if args.noise else NoiseParams(),
            params=dict(args.param), signing_key=key)
        vehicle = Vehicle(config)
    except (ValueError, LinkError) as err:
        print(f"lfc sitl: error: {err}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def _on_signal(signum, _frame):
        stop.set()

    previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    logging.getLogger("sitl_mock").info("sitl_mock: serving %s at %gx real time, home ENU %s, socket %s",
                                        args.mavlink, args.speed, tuple(args.home_enu), vehicle.link.local_address)
    try:
        vehicle.run(stop=stop, sim_duration_s=args.duration)
    finally:
        vehicle.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return 0
