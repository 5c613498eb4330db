"""`lfc eval --robustness --cluster`: the sweep on a real Dask distributed scheduler and workers
(separate processes over TCP), the same sessions as on local workers."""
import json
import subprocess
import sys
import time

import pytest

from tests.system.conftest import LFC, env

pytest.importorskip("distributed")
pytestmark = pytest.mark.system

GRID = ["--robustness", "--seeds", "2", "--seed-base", "100", "--teachers", "sim,eq6-planted",
        "--learners", "cutting-plane", "--costs", "4d", "--slips", "0.2", "--json"]


def _tcp_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _lines(path):
    return [json.loads(x) for x in path.read_text().splitlines()]


def test_a_sweep_on_a_dask_cluster_gives_the_sessions_of_local_workers(tmp_path):
    port = _tcp_port()
    address = f"tcp://127.0.0.1:{port}"
    logs = [open(tmp_path / name, "w") for name in ("scheduler.log", "worker.log")]
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                               "--port", str(port), "--no-dashboard"], stdout=logs[0], stderr=logs[0], env=env())]
    try:
        time.sleep(2.0)
        procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nworkers", "2",
                                       "--nthreads", "1", "--no-dashboard"], stdout=logs[1], stderr=logs[1],
                                      env=env()))
        cl = subprocess.run(LFC + ["eval", *GRID, "--cluster", address, "--out", str(tmp_path / "cluster")],
                            capture_output=True, text=True, env=env(), timeout=300)
        assert cl.returncode == 0, cl.stderr[-2000:]
        summary = json.loads(cl.stdout.strip().splitlines()[-1])
        assert summary["engine"] == f"dask {address}"
        local = subprocess.run(LFC + ["eval", *GRID, "--workers", "1", "--out", str(tmp_path / "local")],
                               capture_output=True, text=True, env=env(), timeout=300)
        assert local.returncode == 0, local.stderr[-2000:]
        assert _lines(tmp_path / "cluster" / "robustness.jsonl") == _lines(tmp_path / "local" / "robustness.jsonl")
        assert len(_lines(tmp_path / "cluster" / "robustness.jsonl")) == 4
        worker_log = (tmp_path / "worker.log").read_text()
        assert "Registered to" in worker_log, worker_log[-2000:]
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()


def test_an_unreachable_cluster_is_a_clear_error_and_writes_nothing(tmp_path):
    out = tmp_path / "r"
    r = subprocess.run(LFC + ["eval", *GRID, "--cluster", f"tcp://127.0.0.1:{_tcp_port()}", "--out", str(out)],
                       capture_output=True, text=True, env=env(), timeout=120)
    assert r.returncode == 2
    assert "no Dask scheduler answered" in r.stderr
    assert not out.exists()


def test_bad_grid_arguments_are_refused_with_the_choices():
    for bad, what in ((["--teachers", "sim,nobody"], "nobody"), (["--learners", "magic"], "magic"),
                      (["--slips", "0.2,x"], "--slips"), (["--costs", "9d"], "9d")):
        r = subprocess.run(LFC + ["eval", "--robustness", *bad, "--json"], capture_output=True, text=True,
                           env=env(), timeout=60)
        assert r.returncode != 0 and what in r.stderr, (bad, r.stderr)
        assert "Traceback" not in r.stderr
