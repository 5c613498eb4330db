"""Process-level helpers: `lfc sitl`, `lfc companion`, `lfc teacher` as real processes over UDP."""
import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import time

import pytest

LFC = [sys.executable, "-m", "lfc.main"]
SPEED = "8"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def env() -> dict:
    e = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    return e


class System:
    """Starts the processes on free ports; kills whatever is left in `close`."""

    def __init__(self, tmp_path):
        self.tmp = tmp_path
        self.vport, self.gport = free_port(), free_port()
        self.state = tmp_path / "state.db"
        self.procs = []

    def start(self, name, args):
        log = open(self.tmp / f"{name}.{len(self.procs)}.log", "w")
        p = subprocess.Popen(LFC + args, stdout=subprocess.PIPE if name == "teacher" else log,
                             stderr=log, env=env(), text=True)
        p.log_path = log.name
        self.procs.append(p)
        return p

    def sitl(self, speed=SPEED):
        return self.start("sitl", ["sitl", "--speed", speed, "--mavlink", f"udpout:127.0.0.1:{self.vport}"])

    def companion(self, *extra):
        return self.start("companion", ["companion", "--vehicle", f"udpin:127.0.0.1:{self.vport}", "--gcs",
                                        f"udpout:127.0.0.1:{self.gport}", "--state", str(self.state),
                                        "--autostart", "--exit-on-done", *extra])

    def teacher(self, *extra):
        return self.start("teacher", ["teacher", "--gcs", f"udpin:127.0.0.1:{self.gport}", "--json", *extra])

    def db(self):
        return sqlite3.connect(str(self.state), timeout=10)

    def close(self):
        for p in self.procs:
            if p.poll() is None:
                p.kill()
                p.wait(5)


def teacher_summary(proc, timeout_s):
    out, _ = proc.communicate(timeout=timeout_s)
    return json.loads(out.strip().splitlines()[-1])


def log_tail(proc, n=2000):
    with open(proc.log_path) as f:
        return f.read()[-n:]


@pytest.fixture
def system(tmp_path):
    s = System(tmp_path)
    try:
        yield s
    finally:
        s.close()
