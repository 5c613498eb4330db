"""End to end over real UDP (three processes) and kill -9 of the companion mid-flight."""
import json
import os
import re
import signal
import time

import pytest

from lfc.station.demo import DEMO_TEACHER_SEED
from tests.system.conftest import log_tail, teacher_summary

pytestmark = pytest.mark.system


def test_that_a_live_session_journals_every_acknowledged_press_and_ends(system):
    system.sitl()
    comp = system.companion("--max-flights", "4")
    teacher = system.teacher("--slip-rate", "0.2")
    rc = comp.wait(timeout=150)
    summary = teacher_summary(teacher, 30)
    assert rc in (0, 1), log_tail(comp)
    assert summary["done"], summary
    db = system.db()
    rows = dict(db.execute("SELECT seq, verdict FROM presses").fetchall())
    assert summary["acked_seqs"], "the teacher pressed nothing"
    assert set(summary["acked_seqs"]) <= set(rows), "an acknowledged press is missing from the journal"
    assert all(rows[s] is not None for s in summary["acked_seqs"]), "an acknowledged press was never decided"
    flights = db.execute("SELECT k, outcome, decided_wall FROM flights ORDER BY k").fetchall()
    assert flights and all(o == "flown" and d is not None for _, o, d in flights), flights
    assert db.execute("SELECT COUNT(*) FROM events WHERE kind = 'done'").fetchone()[0] == 1


def test_that_the_paper_scenario_is_learnt_with_20_percent_slips_and_the_filter_on(system):
    # `make demo`'s set-up: sitl at 5x (at 8x a loaded machine's scheduling gaps reach PX4's
    # 0.5 s offboard timeout in sim time), the demo's teacher seed, up to 20 flights.
    # Learning is chaotic in press timing (issue 2 notes), and live timing is never the offline
    # one, so the seed is one whose offline session learns under every timing perturbation
    # tried (as flown, 50 Hz samples, 3 draws of 0.05 s jitter: 8 flights each, with the 0.7 s
    # gate look-ahead) and that learnt in each of its live runs (8 flights with the 0.5 s
    # look-ahead, 9 with 0.7 s); the teacher's seed 0 learnt in about half of its live runs.
    system.sitl(speed="5")
    comp = system.companion("--max-flights", "20", "--filter", "on")
    teacher = system.teacher("--slip-rate", "0.2", "--seed", str(DEMO_TEACHER_SEED))
    rc = comp.wait(timeout=320)
    teacher_summary(teacher, 30)
    assert rc == 0, log_tail(comp)


def _wait_for(cond, timeout_s, what):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if cond():
                return
        except Exception:  # the journal may not exist yet
            pass
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.mark.parametrize("learner", ["cutting-plane", "robust"])
def test_that_kill_9_during_a_flight_resumes_the_same_theta_and_loses_no_acknowledged_press(system, learner):
    system.sitl()
    comp = system.companion("--max-flights", "4", "--learner", learner)
    teacher = system.teacher("--slip-rate", "0.2")
    db = system.db()
    # flight 2 is flying and has a journaled (hence acknowledged or about to be) press
    _wait_for(lambda: db.execute("SELECT COUNT(*) FROM presses WHERE flight = 2").fetchone()[0] >= 1, 90,
              "a press in flight 2")
    os.kill(comp.pid, signal.SIGKILL)
    comp.wait(5)
    theta_before = json.loads(db.execute("SELECT theta FROM flights WHERE k = 2").fetchone()[0])
    cuts_before = db.execute("SELECT COUNT(*) FROM cuts WHERE active = 1").fetchone()[0]
    undecided = db.execute("SELECT COUNT(*) FROM presses WHERE flight = 2 AND verdict IS NULL").fetchone()[0]
    assert undecided >= 1
    comp2 = system.companion("--max-flights", "4", "--learner", learner)
    rc = comp2.wait(timeout=240)
    summary = teacher_summary(teacher, 30)
    assert rc in (0, 1), log_tail(comp2)
    text = db.execute("SELECT text FROM events WHERE kind = 'resume' ORDER BY id LIMIT 1").fetchone()[0]
    m = re.match(r"theta=\[([^\]]*)\] cuts=(\d+) last_flight=2", text)
    assert m, text
    assert [float(v) for v in m.group(1).split(",")] == pytest.approx(theta_before, abs=1e-4)
    assert int(m.group(2)) == cuts_before
    rows = dict(db.execute("SELECT seq, verdict FROM presses").fetchall())
    assert set(summary["acked_seqs"]) <= set(rows)
    assert all(rows[s] is not None for s in summary["acked_seqs"])
    assert db.execute("SELECT COUNT(*) FROM events WHERE kind = 'done'").fetchone()[0] == 1
    assert db.execute("SELECT MAX(k) FROM flights").fetchone()[0] >= 3
    _assert_the_journal_rebuilds_every_theta_to_the_bit(system.state, learner)


def _assert_the_journal_rebuilds_every_theta_to_the_bit(state, learner: str) -> None:
    """Each journaled theta_k (k >= 2) is the learner restored from the cuts of flights before k
    (with their journaled trust) and the silent flights since the last of them, bit for bit: what
    a restart at any flight resumes to."""
    from companion.core.cost import cost_family
    from companion.core.robust import make_learner
    from companion.daemon.store import Store

    s = Store(state, read_only=True)
    try:
        cuts, flights = s.active_cuts_with_flights()
        rows = s.flights()
        silent = [int(text) for _, _, text in s.events("silent_flight")]
    finally:
        s.close()
    assert cuts, "the session made no cut to restore"
    for row in rows[1:]:
        before = [(c, k) for c, k in zip(cuts, flights) if k < row.k]
        last_cut = max([k for _, k in before], default=0)
        fresh = make_learner(learner, cost_family("4d"))
        fresh.restore([c for c, _ in before], [k for _, k in before],
                      silent=sum(last_cut < k < row.k for k in silent))
        assert fresh.theta.tolist() == row.theta, (row.k, fresh.theta.tolist(), row.theta)
