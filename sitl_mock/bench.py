"""Simulation speed of the vehicle with telemetry on (what `lfc bench` / `lfc sitl --bench` report).

The vehicle runs as fast as it can (speed = inf) on one core, streaming its full
telemetry to a local UDP sink, while it takes off, holds and lands (the controller and
the commander busy as in flight). Goal: sim_speed_x >= 20 (DESIGN: one core).
"""
from __future__ import annotations

import math
import socket
import time

GOAL_SPEED_X = 20.0


def run(seconds_sim: float = 20.0) -> dict:
    """Simulate seconds_sim and return {'sim_speed_x', 'rk4_hz', 'telemetry_hz', ...} (wall-clock rates)."""
    from .commander import Mode
    from .vehicle import Vehicle, VehicleConfig

    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)
    vehicle = Vehicle(VehicleConfig(url=f"udpout:127.0.0.1:{sink.getsockname()[1]}", speed=math.inf))
    received = 0
    try:
        vehicle.commander.request_takeoff(0.0, 5.0)
        vehicle.commander.request_arm(0.0, True)
        wall0 = time.perf_counter()
        landing = False
        while vehicle.t_s < seconds_sim:
            for _ in range(50):
                vehicle.step()
            vehicle.poll()
            while True:
                try:
                    sink.recv(65535)
                    received += 1
                except BlockingIOError:
                    break
            if not landing and vehicle.t_s >= 0.6 * seconds_sim:
                vehicle.commander.request_mode(vehicle.t_s, Mode.LAND)
                landing = True
        wall = time.perf_counter() - wall0
    finally:
        vehicle.close()
        sink.close()
    return {
        "sim_seconds": round(vehicle.t_s, 3),
        "wall_seconds": round(wall, 4),
        "sim_speed_x": round(vehicle.t_s / wall, 2),
        "rk4_hz": round(vehicle.steps / wall, 1),
        "telemetry_hz": round(vehicle.tx_messages / wall, 1),
        "telemetry_per_sim_s": round(vehicle.tx_messages / vehicle.t_s, 1),
        "datagrams_received_by_sink": received,
        "goal_sim_speed_x": GOAL_SPEED_X,
    }
