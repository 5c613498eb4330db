"""An off-the-shelf ground station (MAVProxy, from PyPI) flies the simulated vehicle."""
import os
import queue
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from sitl_mock.vehicle import BackgroundVehicle, VehicleConfig

pytestmark = pytest.mark.system


def _mavproxy() -> str | None:
    local = Path(sys.executable).with_name("mavproxy.py")
    return str(local) if local.exists() else shutil.which("mavproxy.py")


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_that_mavproxy_connects_sees_the_mode_arms_and_reads_the_position(tmp_path):
    exe = _mavproxy()
    if exe is None:
        pytest.skip("MAVProxy is not installed (pip install MAVProxy)")
    port = _free_udp_port()
    proc = subprocess.Popen([sys.executable, exe, f"--master=udpin:127.0.0.1:{port}",
                             f"--state-basedir={tmp_path}"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"), cwd=tmp_path)
    lines: queue.Queue = queue.Queue()
    seen: list[str] = []
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True).start()

    def expect(text, timeout_s=20.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(text in line for line in seen):
                return next(line for line in seen if text in line)
            try:
                seen.append(lines.get(timeout=0.1))
            except queue.Empty:
                pass
        raise AssertionError(f"MAVProxy never printed {text!r}; output:\n{''.join(seen)}")

    def say(command):
        proc.stdin.write(command + "\n")
        proc.stdin.flush()

    try:
        with BackgroundVehicle(VehicleConfig(url=f"udpout:127.0.0.1:{port}", speed=1.0)) as vehicle:
            expect("Detected vehicle 1:1")
            expect("Mode LOITER")  # PX4's AUTO.LOITER, decoded by MAVProxy from custom_mode
            say("status LOCAL_POSITION_NED")
            line = expect("LOCAL_POSITION_NED {")
            assert "y : -16.0" in line and "x : 0.0" in line
            say("arm throttle")
            expect("ARMED")
            assert vehicle.commander.armed
            say("status HEARTBEAT")
            assert "base_mode : 129" in expect("HEARTBEAT {")
            say("disarm")
            expect("DISARMED")
            assert not vehicle.commander.armed
    finally:
        try:
            proc.stdin.close()
        except OSError:
            pass
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
