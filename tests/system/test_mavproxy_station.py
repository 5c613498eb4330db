"""An off-the-shelf ground station (MAVProxy) on the companion's station port: it sees the vehicle
(1/1) and the companion (1/191), and its `long USER_1 ...` is a correction the companion acknowledges."""
import os
import queue
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tests.system.conftest import log_tail

pytestmark = pytest.mark.system


def _mavproxy() -> str | None:
    local = Path(sys.executable).with_name("mavproxy.py")
    return str(local) if local.exists() else shutil.which("mavproxy.py")


class MavProxy:
    """MAVProxy headless: commands on stdin, its console lines collected."""

    def __init__(self, exe, port, workdir):
        self.proc = subprocess.Popen([sys.executable, exe, f"--master=udpin:127.0.0.1:{port}",
                                      f"--state-basedir={workdir}"],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"), cwd=workdir)
        self.lines: queue.Queue = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=lambda: [self.lines.put(line) for line in self.proc.stdout], daemon=True).start()

    def _drain(self, timeout_s=0.0):
        try:
            self.seen.append(self.lines.get(timeout=timeout_s))
        except queue.Empty:
            return
        while True:
            try:
                self.seen.append(self.lines.get_nowait())
            except queue.Empty:
                return

    def has(self, text) -> bool:
        self._drain()
        return any(text in line for line in self.seen)

    def expect(self, text, timeout_s=30.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.has(text):
                return
            self._drain(0.1)
        raise AssertionError(f"MAVProxy never printed {text!r}; output:\n{''.join(self.seen)[-4000:]}")

    def say(self, command):
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def close(self):
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def test_that_mavproxy_sees_vehicle_and_companion_and_its_user_1_press_is_accepted(system, tmp_path):
    exe = _mavproxy()
    if exe is None:
        pytest.skip("MAVProxy is not installed (pip install MAVProxy, the dev extra)")
    system.sitl(speed="2")
    comp = system.companion("--max-flights", "3")
    mp = MavProxy(exe, system.gport, tmp_path)
    try:
        mp.expect("Detected vehicle 1:1 ")
        mp.expect("Detected vehicle 1:191 ")
        mp.say("set target_system 1")
        mp.say("set target_component 191")
        seq, deadline = 5000, time.monotonic() + 90
        while not mp.has("Got COMMAND_ACK: USER_1: ACCEPTED"):  # denied (not flying) until a flight flies
            assert time.monotonic() < deadline, "".join(mp.seen)[-4000:] + log_tail(comp)
            assert comp.poll() is None, log_tail(comp)
            mp.say(f"long USER_1 3 {seq} nan 0")  # key W, sequence number, arrival time, current flight
            seq += 1
            time.sleep(0.3)
        mp.say("long USER_2 5")  # abort: land now
        mp.expect("Got COMMAND_ACK: USER_2: ACCEPTED")
        assert comp.wait(timeout=60) == 1, log_tail(comp)  # aborted: done without success
    finally:
        mp.close()
    db = system.db()
    rows = db.execute("SELECT seq, key, src_system, src_component FROM presses").fetchall()
    assert rows and all(5000 <= s < seq and key == 3 and (src_sys, src_comp) == (255, 230)
                        for s, key, src_sys, src_comp in rows), rows
