"""`lfc gcs` driven through a pty (keys in, screen out) against a real `lfc companion` and `lfc sitl --speed 5`."""
import fcntl
import os
import re
import struct
import subprocess
import termios
import threading
import time

import pytest

from tests.system.conftest import LFC, env, log_tail

pytestmark = pytest.mark.system

ANSI = re.compile(rb"\x1b\[[0-9;?]*[A-Za-z]")


class Pty:
    """A child on a pseudo-terminal: what it draws is collected, keys are written to it."""

    def __init__(self, args):
        master, slave = os.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 50, 160, 0, 0))
        self.master = master
        self.proc = subprocess.Popen(args, stdin=slave, stdout=slave, stderr=slave, env=env(), start_new_session=True)
        os.close(slave)
        self.raw = bytearray()
        self.lock = threading.Lock()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        while True:
            try:
                data = os.read(self.master, 65536)
            except OSError:  # EIO: the child closed the terminal
                return
            if not data:
                return
            with self.lock:
                self.raw.extend(data)

    def text(self) -> str:
        with self.lock:
            return ANSI.sub(b"", bytes(self.raw)).decode("utf-8", "replace")

    def screen(self) -> str:
        """The last full frame drawn (frames start with cursor-home)."""
        with self.lock:
            raw = bytes(self.raw)
        return ANSI.sub(b"", raw[raw.rfind(b"\x1b[H"):]).decode("utf-8", "replace")

    def key(self, data: bytes):
        os.write(self.master, data)

    def wait_for(self, pattern, timeout_s, what, on_wait=None):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = re.search(pattern, self.screen())
            if m:
                return m
            if on_wait is not None:
                on_wait()
            time.sleep(0.02)
        raise AssertionError(f"the gcs never showed {what}; last screen:\n{self.screen()}")

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        os.close(self.master)


def test_that_keys_typed_into_lfc_gcs_start_the_session_and_a_press_is_accepted_with_a_verdict(system):
    system.sitl(speed="5")
    comp = system.start("companion", ["companion", "--vehicle", f"udpin:127.0.0.1:{system.vport}", "--gcs",
                                      f"udpout:127.0.0.1:{system.gport}", "--state", str(system.state),
                                      "--exit-on-done", "--max-flights", "4"])
    gcs = Pty(LFC + ["gcs", "--gcs", f"udpin:127.0.0.1:{system.gport}"])
    try:
        gcs.wait_for(r"state: idle", 60, "the companion idle")
        gcs.wait_for(r"theta \[[-\d.]+, .*\]   volume \d", 10, "theta_1 and its ellipsoid's volume")
        gcs.key(b"s")  # start (the companion is idle)
        gcs.wait_for(r"controls: start ACCEPTED", 10, "start acknowledged")
        pressed = set()

        def press_once_per_flight():
            m = re.search(r"state: flying\s+flight (\d+)", gcs.screen())
            if m and m.group(1) not in pressed:
                pressed.add(m.group(1))
                gcs.key(b"\x1b[A")  # up arrow
                gcs.key(b"w")

        m = gcs.wait_for(r"#(\d+) W t=[\d.]+ flight \d+ ACCEPTED", 90, "an ACCEPTED W press", press_once_per_flight)
        assert re.search(r"#\d+ UP t=[\d.]+ flight \d+ ", gcs.screen())
        seq = int(m.group(1))
        gcs.wait_for(rf"#{seq} W .*ACCEPTED  verdict (kept|filtered out)", 60, "the filter's verdict")
        gcs.key(b"q")  # abort: land now; the tool leaves once the session is done
        assert gcs.proc.wait(timeout=90) == 0, gcs.text()[-3000:]
        assert comp.wait(timeout=60) in (0, 1), log_tail(comp)
    finally:
        gcs.close()
    db = system.db()
    rows = db.execute("SELECT key, src_system, verdict FROM presses WHERE seq = ?", (seq,)).fetchall()
    assert rows == [(3, 255, rows[0][2])] and rows[0][2] in ("accepted", "rejected")
    assert db.execute("SELECT text FROM events WHERE kind = 'control'").fetchall()[:1] == [("start",)]
    assert ("abort",) in db.execute("SELECT text FROM events WHERE kind = 'control'").fetchall()
