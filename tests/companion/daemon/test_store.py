"""The journal: resends counted once, verdicts and cuts in one transaction, undo, reopen."""
import contextlib
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.core.hyperplane import Hyperplane
from companion.daemon.store import SCHEMA_VERSION, Store, StoreError


@pytest.fixture
def store(tmp_path):
    s = Store(tmp_path / "s.db")
    yield s
    s.close()


def test_that_a_resent_sequence_number_is_journaled_once(store):
    assert store.add_press(7, 1, 3, 1.2, 12, 1000, 255, 190)
    assert not store.add_press(7, 1, 3, 1.2, 12, 1000, 255, 190)
    assert store.counts()["received"] == 1


def test_that_a_decided_flight_rebuilds_the_same_cuts_after_reopening(tmp_path):
    s = Store(tmp_path / "s.db")
    s.begin_flight(1, [0, 0, 0, 0.25], 1.0, 0, "converged", True, np.zeros((52, 13)), np.zeros((51, 4)))
    s.add_press(1, 1, 3, 1.0, 10, None, 255, 190)
    h = Hyperplane(np.array([0.6, 0.8, 0.0, 0.0]), 0.5, (10,))
    s.decide_flight(1, [(1, "accepted", 0.9, None, None)], [(h, True, "applied")], [0, 0, 0, 0.25])
    s.close()
    s = Store(tmp_path / "s.db")
    cuts = s.active_cuts()
    assert len(cuts) == 1 and np.allclose(cuts[0].normal, h.normal) and cuts[0].steps == (10,)
    assert s.active_cuts_with_flights()[1] == [1]
    assert s.flights()[0].decided and s.press(1).verdict == "accepted"
    assert s.undo_cut() and not s.undo_cut() and s.active_cuts() == []
    assert s.db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    s.close()


def test_that_another_schema_version_is_refused(tmp_path):
    path = tmp_path / "old.db"
    Store(path).close()
    db = sqlite3.connect(str(path))
    db.execute("UPDATE schema_version SET version = ?", (SCHEMA_VERSION + 1,))
    db.commit()
    db.close()
    with pytest.raises(StoreError, match="schema version"):
        Store(path)


@pytest.mark.parametrize("damage, says", [("DROP TABLE cuts", "without its table cuts"),
                                           ("DELETE FROM schema_version", "no schema version row")])
def test_that_a_journal_missing_what_was_taught_is_refused_not_resumed_as_untaught(tmp_path, damage, says):
    # a dropped cuts table was created again, empty, and the session resumed with 0 cuts
    path = tmp_path / "s.db"
    s = Store(path)
    s.begin_flight(1, [0, 0, 0, 0.25], 1.0, 0, "converged", True, np.zeros((52, 13)), np.zeros((51, 4)))
    s.decide_flight(1, [], [(Hyperplane(np.array([0.6, 0.8, 0.0, 0.0]), 0.5, (10,)), True, "applied")], [0, 0, 0, 0.25])
    s.close()
    db = sqlite3.connect(str(path))
    db.execute(damage)
    db.commit()
    db.close()
    before = path.read_bytes()
    with pytest.raises(StoreError, match=says):
        Store(path)
    assert path.read_bytes() == before  # left as it is


def test_that_deciding_a_flight_keeps_how_it_ended(tmp_path):
    s = Store(tmp_path / "s.db")
    for k, outcome in ((1, "flown"), (2, "interrupted")):
        s.begin_flight(k, [0, 0, 0, 0.25], 1.0, 0, "converged", True, np.zeros((52, 13)), np.zeros((51, 4)))
        s.end_flight(k, outcome, None, None, None, False)
    s.decide_flight(2, [], [], [0, 0, 0, 0.25])
    assert [(f.outcome, f.decided) for f in s.flights()] == [("flown", False), ("interrupted", True)]
    s.close()


_V1_SCHEMA = """
    CREATE TABLE schema_version(version INTEGER NOT NULL); INSERT INTO schema_version VALUES (1);
    CREATE TABLE flights(k INTEGER PRIMARY KEY, theta TEXT NOT NULL, volume REAL, cuts INTEGER NOT NULL,
        plan_status TEXT, plan_ok INTEGER, plan_x TEXT, plan_u TEXT, t0_boot_ms INTEGER, started_wall REAL,
        ended_wall REAL, outcome TEXT, flown TEXT, gates_passed TEXT, landing_error_m REAL, success INTEGER);
    INSERT INTO flights(k, theta, cuts, ended_wall, outcome) VALUES (1, '[0, 0, 0, 0.25]', 0, 5.0, 'decided');
"""


def test_that_a_version_1_journal_is_migrated_and_resumes_the_same(tmp_path):
    path = tmp_path / "v1.db"
    db = sqlite3.connect(str(path))
    db.executescript(_V1_SCHEMA + """
        INSERT INTO flights(k, theta, cuts, ended_wall, outcome) VALUES (2, '[0, 0, 0, 0.25]', 0, 9.0, NULL);
    """)
    db.close()
    s = Store(path)
    assert [(f.k, f.outcome, f.decided) for f in s.flights()] == [(1, "decided", True), (2, None, False)]
    assert s.db.execute("SELECT version FROM schema_version").fetchone()[0] == SCHEMA_VERSION == 3
    s.close()
    assert [f.decided for f in Store(path).flights()] == [True, False]  # reopening does not migrate again


def test_that_a_cut_keeps_its_trust_across_a_reopen(tmp_path):
    s = Store(tmp_path / "s.db")
    s.begin_flight(1, [0, 0, 0, 0.25], 1.0, 0, "converged", True, np.zeros((52, 13)), np.zeros((51, 4)))
    cuts = [Hyperplane(np.array([0.6, 0.8, 0.0, 0.0]), 0.5, (10,), 0.62),
            Hyperplane(np.array([0.0, 0.6, 0.8, 0.0]), 0.1, (20,), 0.97)]
    s.decide_flight(1, [], [(h, True, "applied") for h in cuts], [0, 0, 0, 0.25])
    s.close()
    s = Store(tmp_path / "s.db")
    assert [c.trust for c in s.active_cuts()] == [0.62, 0.97]  # what the robust learners weigh a cut by
    s.close()


def test_that_a_version_2_journal_is_migrated_and_its_cuts_read_as_fully_trusted(tmp_path):
    from companion.daemon.store_schema import SCHEMA_SQL

    path = tmp_path / "v2.db"
    db = sqlite3.connect(str(path))
    db.executescript(SCHEMA_SQL.replace(", trust REAL", "") + """
        INSERT INTO schema_version VALUES (2);
        INSERT INTO flights(k, theta, cuts, ended_wall, outcome, decided_wall) VALUES (1, '[0, 0, 0, 0.25]', 0, 5.0,
            'flown', 6.0);
        INSERT INTO cuts(flight, normal, offset, steps, theta_at, active, reason, made_wall)
            VALUES (1, '[0.6, 0.8, 0, 0]', 0.5, '[10]', '[0, 0, 0, 0.25]', 1, 'applied', 6.0);
    """)
    db.close()
    s = Store(path)
    assert s.db.execute("SELECT version FROM schema_version").fetchone()[0] == SCHEMA_VERSION
    (cut,) = s.active_cuts()
    assert cut.trust == 1.0 and cut.steps == (10,)  # the live path weighed no cut before version 3
    s.close()


def test_that_a_damaged_version_1_journal_is_refused_before_it_is_migrated(tmp_path):
    # the migration used to commit before the rows were read: the file was changed, then refused
    path = tmp_path / "v1.db"
    db = sqlite3.connect(str(path))
    db.executescript("PRAGMA journal_mode=WAL;" + _V1_SCHEMA + "UPDATE flights SET success = 'yes';")  # as v1 wrote
    db.close()
    before = path.read_bytes()
    with pytest.raises(StoreError, match="flight 1's success is corrupt"):
        Store(path)
    assert path.read_bytes() == before
    db = sqlite3.connect(str(path))
    assert db.execute("SELECT version FROM schema_version").fetchone()[0] == 1
    assert "decided_wall" not in {r[1] for r in db.execute("PRAGMA table_info(flights)")}
    db.close()


def test_that_a_read_only_copy_reads_a_live_journal_and_writes_nothing(tmp_path):
    path = tmp_path / "s.db"
    writer = Store(path)
    for k in (1, 2):  # still in the WAL: the writer is open and has not checkpointed
        writer.begin_flight(k, [0, 0, 0, 0.25], 1.0, 0, "converged", True, np.zeros((52, 13)), np.zeros((51, 4)))
    wal = tmp_path / "s.db-wal"
    before = path.read_bytes(), wal.read_bytes()
    copy = Store(path, read_only=True)
    assert [f.k for f in copy.flights()] == [1, 2]
    with pytest.raises(StoreError, match="opened read-only"):
        copy.set_meta("scenario", "paper")
    with pytest.raises(StoreError, match="opened read-only"):
        copy.begin_flight(3, [0, 0, 0, 0.25], 1.0, 0, "converged", True, np.zeros((52, 13)), np.zeros((51, 4)))
    assert (path.read_bytes(), wal.read_bytes()) == before  # a write would have gone to the WAL
    writer.begin_flight(3, [0, 0, 0, 0.25], 1.0, 0, "converged", True, np.zeros((52, 13)), np.zeros((51, 4)))
    assert [f.k for f in writer.flights()] == [1, 2, 3]  # the open copy holds no lock that stops the writer
    assert [f.k for f in copy.flights()] == [1, 2]  # a copy: as the journal was when it was opened
    copy.close()
    writer.close()
    missing = tmp_path / "none" / "s.db"
    with pytest.raises(StoreError, match="no journal there"):
        Store(missing, read_only=True)
    assert not missing.parent.exists()


@contextlib.contextmanager
def _read_only_mount(source: Path, target: Path):
    """`source` bind-mounted read-only at `target` (storage the reader cannot write: a card mounted
    read-only); the test is skipped where this machine does not let it mount."""
    target.mkdir()
    if subprocess.run(["mount", "--bind", str(source), str(target)], capture_output=True).returncode != 0:
        pytest.skip("cannot bind-mount here (needs root)")
    try:
        if subprocess.run(["mount", "-o", "remount,ro,bind", str(target)], capture_output=True).returncode != 0:
            pytest.skip("cannot remount read-only here")
        yield target
    finally:
        subprocess.run(["umount", "--lazy", str(target)], capture_output=True, check=True)


@pytest.mark.system
def test_that_a_journal_on_read_only_storage_is_read_as_it_stands(tmp_path):
    # SQLite reads a WAL journal through PATH-shm, which it cannot create on read-only storage
    # ("unable to open database file"); a journal without WAL content is the file alone
    (tmp_path / "card").mkdir()
    s = Store(tmp_path / "card" / "s.db")
    s.begin_flight(1, [0, 0, 0, 0.25], 1.0, 0, "converged", True, np.zeros((52, 13)), np.zeros((51, 4)))
    s.close()
    with _read_only_mount(tmp_path / "card", tmp_path / "mnt") as mnt:
        con = sqlite3.connect(f"file:{mnt / 's.db'}?mode=ro", uri=True)
        try:
            with pytest.raises(sqlite3.OperationalError):
                con.execute("SELECT * FROM flights").fetchall()
        finally:
            con.close()
        copy = Store(mnt / "s.db", read_only=True)
        assert [f.k for f in copy.flights()] == [1]
        copy.close()
        assert sorted(p.name for p in mnt.iterdir()) == ["s.db"]


@pytest.mark.system
def test_that_a_journal_with_wal_content_on_read_only_storage_is_refused_not_read_stale(tmp_path):
    live = Store(tmp_path / "s.db")
    for k in (1, 2):  # flight 2 only in the WAL
        live.begin_flight(k, [0, 0, 0, 0.25], 1.0, 0, "converged", True, np.zeros((52, 13)), np.zeros((51, 4)))
    (tmp_path / "card").mkdir()
    for name in ("s.db", "s.db-wal"):  # pulled off the vehicle mid-session, without the -shm
        shutil.copyfile(tmp_path / name, tmp_path / "card" / name)
    live.close()
    with _read_only_mount(tmp_path / "card", tmp_path / "mnt") as mnt:
        with pytest.raises(StoreError, match=f"state file {mnt / 's.db'}: cannot be read"):
            Store(mnt / "s.db", read_only=True)


def test_that_a_version_1_journal_read_only_is_migrated_in_the_copy_and_left_as_it_was(tmp_path):
    path = tmp_path / "v1.db"
    db = sqlite3.connect(str(path))
    db.executescript("PRAGMA journal_mode=WAL;" + _V1_SCHEMA)
    db.close()
    before = path.read_bytes()
    copy = Store(path, read_only=True)
    assert [(f.k, f.decided) for f in copy.flights()] == [(1, True)]
    copy.close()
    assert path.read_bytes() == before
    db = sqlite3.connect(str(path))
    assert db.execute("SELECT version FROM schema_version").fetchone()[0] == 1
    db.close()


@pytest.mark.system
def test_that_a_migration_killed_midway_leaves_version_1_and_migrates_on_the_next_start(tmp_path):
    # each statement used to commit on its own: a kill between them left a file no companion could open
    path = tmp_path / "v1.db"
    db = sqlite3.connect(str(path))
    db.executescript(_V1_SCHEMA)
    db.close()
    kill = (
        "import os, sqlite3, sys\n"
        "real = sqlite3.connect\n"
        "def connect(*a, **k):\n"
        "    db = real(*a, **k)\n"
        "    db.set_trace_callback(lambda sql: os._exit(9) if sql.startswith('UPDATE schema_version') else None)\n"
        "    return db\n"
        "sqlite3.connect = connect\n"
        "from companion.daemon.store import Store\n"
        "Store(sys.argv[1])\n")
    res = subprocess.run([sys.executable, "-c", kill, str(path)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 9, res.stderr
    s = Store(path)  # no "unknown column decided_wall"
    assert [(f.k, f.decided) for f in s.flights()] == [(1, True)]
    assert s.db.execute("SELECT version FROM schema_version").fetchone()[0] == SCHEMA_VERSION
    s.close()


def test_that_a_decision_that_fails_midway_writes_nothing(tmp_path):
    # decide_flight's verdicts, cuts and decided flag are one transaction: a cut that cannot be
    # written (here a NaN offset, NULL in a NOT NULL column) leaves the verdicts undecided too
    s = Store(tmp_path / "s.db")
    s.begin_flight(1, [0, 0, 0, 0.25], 1.0, 0, "converged", True, np.zeros((52, 13)), np.zeros((51, 4)))
    s.add_press(1, 1, 3, 1.0, 10, None, 255, 190)
    bad = Hyperplane(np.array([0.6, 0.8, 0.0, 0.0]), float("nan"), (10,))
    with pytest.raises(StoreError):
        s.decide_flight(1, [(1, "accepted", 0.9, None, None)], [(bad, True, "applied")], [0, 0, 0, 0.25])
    assert s.presses()[0].verdict is None and not s.flights()[0].decided and s.active_cuts() == []
    s.add_press(2, 1, 4, 2.0, 20, None, 255, 190)  # the journal is still writable
    assert len(s.presses()) == 2
    s.close()


def test_that_what_the_live_path_writes_at_a_success_and_an_unchecked_landing_reads_back(tmp_path):
    # presses of the flight that succeeded are journaled "ignored"; a flown track too short to check
    # has landing error inf: both were refused as corrupt by the first version of the row checks
    s = Store(tmp_path / "s.db")
    s.begin_flight(1, [0, 0, 0, 0.25], 1.0, 0, "converged", True, np.zeros((52, 13)), np.zeros((51, 4)))
    s.add_press(1, 1, 3, 1.0, 10, None, 255, 190)
    s.end_flight(1, "flown", np.zeros((1, 3)), [False, False], float("inf"), False)
    s.decide_flight(1, [(1, "ignored", None, None, None)], [], [0, 0, 0, 0.25])
    s.check_readable()
    assert s.presses()[0].verdict == "ignored" and s.flights()[0].landing_error_m == float("inf")
    s.close()


def _journal_with_one_decided_flight(path):
    s = Store(path)
    s.begin_flight(1, [0, 0, 0, 0.25], 1.0, 0, "converged", True, np.zeros((52, 13)), np.zeros((51, 4)))
    s.add_press(1, 1, 3, 1.0, 10, None, 255, 190)
    h = Hyperplane(np.array([0.6, 0.8, 0.0, 0.0]), 0.5, (10,))
    s.decide_flight(1, [(1, "accepted", 0.9, None, None)], [(h, True, "applied")], [0, 0, 0, 0.25])
    s.close()


@pytest.mark.parametrize("sql,what", [
    ("UPDATE cuts SET normal = '[0.6, 0.8'", "cut 1"),
    ("UPDATE cuts SET normal = '\"abc\"'", "cut 1"),
    ("UPDATE cuts SET steps = '[\"x\"]'", "cut 1"),
    ("UPDATE cuts SET flight = 'two'", "cut 1"),  # restore groups a flight's cuts by this number
    ("UPDATE flights SET theta = 'not json'", "flight 1's theta"),
    ("UPDATE flights SET gates_passed = '[tru'", "flight 1's gates_passed"),
    ("UPDATE presses SET key = 99", "press 1"),
    ("UPDATE presses SET t_s = 'soon'", "press 1"),
    ("UPDATE flights SET k = -5", "flight number -5"),  # resumed as flight -4
    ("UPDATE flights SET k = 1000000000000000", "flight number 1000000000000000"),  # beyond MAX_FLIGHTS
    # found in a second review: each of these ended resume (or lfc report) in a traceback
    ("UPDATE cuts SET steps = '[1e999]'", "cut 1"),  # int(inf): OverflowError
    ("UPDATE presses SET seq = 'abc'", "press 'abc'"),
    ("UPDATE presses SET t_s = 1.7e308", "press 1"),  # t_s / dt overflowed to inf in step_of
    ("UPDATE presses SET t_s = -1.0", "press 1"),
    ("UPDATE flights SET volume = 'big'", "flight 1's volume"),
    ("INSERT INTO meta(key, value) VALUES ('scenario', x'00ff')", "meta 'scenario'"),
    # a third review: these were taken as they were (a success of 'yes' resumed a session as learnt)
    ("UPDATE flights SET success = 'yes'", "flight 1's success"),
    ("UPDATE flights SET success = 7", "flight 1's success"),
    ("UPDATE flights SET landing_error_m = -3.0", "flight 1's landing_error_m"),
    ("UPDATE flights SET landing_error_m = 'far'", "flight 1's landing_error_m"),
    ("UPDATE flights SET outcome = 'landed?'", "flight 1's outcome"),
    ("UPDATE flights SET cuts = -1", "flight 1's cuts"),
    ("UPDATE flights SET cuts = 2.5", "flight 1's cuts"),
    ("UPDATE flights SET t0_boot_ms = 'then'", "flight 1's t0_boot_ms"),
    ("UPDATE flights SET theta = '[0, \"a\", 0, 0.25]'", "flight 1's theta"),
    ("UPDATE flights SET theta = '{\"a\": 1}'", "flight 1's theta"),
    ("UPDATE flights SET gates_passed = '[1, 0]'", "flight 1's gates_passed"),
    ("UPDATE presses SET verdict = 'maybe'", "press 1"),
    ("UPDATE presses SET probability = 1.5", "press 1"),
    ("UPDATE presses SET probability = 'high'", "press 1"),
    ("UPDATE cuts SET steps = '[2.7]'", "cut 1"),  # was truncated to sample 2
    ("UPDATE cuts SET steps = '[-3]'", "cut 1"),
    ("UPDATE cuts SET normal = '[NaN, 0.8, 0, 0]'", "cut 1"),
    ("UPDATE cuts SET offset = 'x'", "cut 1"),
    ("UPDATE cuts SET trust = 1.5", "cut 1"),
    ("UPDATE cuts SET trust = 'sure'", "cut 1"),
])
def test_that_a_damaged_journal_is_refused_naming_the_row_and_kept(tmp_path, sql, what):
    # each of these ended resume in a traceback (a fuzzing review edited the journal by hand)
    path = tmp_path / "s.db"
    _journal_with_one_decided_flight(path)
    db = sqlite3.connect(str(path))
    db.execute(sql)
    db.commit()
    db.close()
    before = path.read_bytes()
    s = Store(path)
    with pytest.raises(StoreError, match=f"{what} is corrupt"):
        s.check_readable()
    s.close()
    assert path.read_bytes() == before  # nothing rewritten: the integrator can inspect or repair it


def test_that_a_sound_journal_reads_back(tmp_path):
    path = tmp_path / "s.db"
    _journal_with_one_decided_flight(path)
    s = Store(path)
    s.check_readable()
    assert len(s.active_cuts()) == 1 and s.presses()[0].key == 3
    s.close()


def _tables(path):
    db = sqlite3.connect(str(path))
    try:
        return sorted(r[0] for r in db.execute("SELECT name FROM sqlite_master"))
    finally:
        db.close()


@pytest.mark.parametrize("sql", [
    "CREATE TABLE flights(a)",
    "CREATE TABLE meta(x)",
    "CREATE TABLE presses(x)",
    "CREATE TABLE notes(text); INSERT INTO notes VALUES ('keep me')",
    "CREATE TABLE schema_version(version); INSERT INTO schema_version VALUES (2); CREATE TABLE flights(a)",
    "CREATE TABLE schema_version(v); INSERT INTO schema_version VALUES (2)",
])
def test_that_a_file_that_is_not_a_journal_is_refused_and_left_byte_for_byte(tmp_path, sql):
    # another program's SQLite file was switched to WAL and given our tables before the SQL failed
    path = tmp_path / "foreign.db"
    db = sqlite3.connect(str(path))
    db.executescript(sql)
    db.close()
    before, tables = path.read_bytes(), _tables(path)
    with pytest.raises(StoreError, match=f"state file {path} is not an lfc journal"):
        Store(path)
    assert path.read_bytes() == before and _tables(path) == tables
    assert sorted(p.name for p in tmp_path.iterdir()) == ["foreign.db"]  # no -wal / -shm left beside it


@pytest.mark.parametrize("content", [b"x", b"not a journal\n", b"SQLite format 2\x00"])
def test_that_a_short_or_foreign_file_is_refused_and_left_byte_for_byte(tmp_path, content):
    # SQLite takes a 1-byte file as empty and made a journal of it over what was there
    path = tmp_path / "notes.txt"
    path.write_bytes(content)
    with pytest.raises(StoreError, match="not an lfc journal"):
        Store(path)
    assert path.read_bytes() == content and sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_that_an_empty_file_becomes_a_journal(tmp_path):
    path = tmp_path / "empty.db"
    path.touch()
    s = Store(path)
    assert s.db.execute("SELECT version FROM schema_version").fetchone()[0] == SCHEMA_VERSION
    assert s.flights() == [] and s.meta() == {}
    s.close()


def test_that_a_journal_under_a_regular_file_is_refused_naming_it(tmp_path):
    (tmp_path / "file").write_text("not a folder")
    with pytest.raises(StoreError, match=f"state file {tmp_path / 'file' / 's.db'}: cannot create the folder"):
        Store(tmp_path / "file" / "s.db")


def test_that_a_read_sqlite_cannot_answer_is_a_store_error(tmp_path):
    path = tmp_path / "s.db"
    _journal_with_one_decided_flight(path)
    s = Store(path)
    db = sqlite3.connect(str(path))  # the tables replaced under an open journal
    db.executescript("DROP TABLE cuts; CREATE TABLE cuts(x); DROP TABLE flights; CREATE TABLE flights(x); "
                     "DROP TABLE meta; CREATE TABLE meta(x); DROP TABLE presses; CREATE TABLE presses(x)")
    db.close()
    for read in (s.active_cuts, s.flights, s.meta, s.presses, s.counts, lambda: s.press(1), s.undo_cut):
        with pytest.raises(StoreError, match=f"state file {path}: no such column"):
            read()
    s.close()


@pytest.mark.system
def test_that_a_journal_whose_shared_memory_goes_unwritable_is_a_store_error_not_a_sigbus(tmp_path):
    # SQLite maps PATH-db-shm: once it cannot be written (a file system gone read-only; here chattr +i),
    # a read or write through the mapping killed the companion with SIGBUS (exit 135, no error, no landing)
    import subprocess
    import sys

    db = tmp_path / "s.db"
    script = f"""
import os, subprocess, sys
from companion.daemon.store import Store, StoreError
s = Store({str(db)!r})
s.event("x", "before")
if subprocess.run(["chattr", "+i", {str(db) + "-shm"!r}], capture_output=True).returncode != 0:
    s.close()
    os._exit(77)
errors = []
for call in (lambda: s.event("x", "after"), s.events, lambda: s.add_press(1, 1, 1, 0.5, 5, None, 255, 190)):
    try:
        call()
    except StoreError as err:
        errors.append(str(err))
s.close()
print(len(errors), s.abandoned, errors[0] if errors else "", flush=True)
os._exit(0 if s.abandoned else 3)
"""
    try:
        res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    finally:
        subprocess.run(["chattr", "-i", str(db) + "-shm"], capture_output=True)
    if res.returncode == 77:
        pytest.skip("chattr +i is not available here (needs root and a file system that has it)")
    assert res.returncode == 0, (res.returncode, res.stdout, res.stderr)
    n_errors, abandoned, message = res.stdout.split(" ", 2)
    assert n_errors == "3" and abandoned == "True" and "not writable" in message, res.stdout


def test_that_silent_flights_count_since_the_cut_set_last_changed(store):
    """decide_flight(silent=True) journals a silent flight; the count restarts after a flight that
    applied a cut, an undo or a reset (the robust learner's `restore(..., silent=)`)."""
    theta = [0, 0, 0, 0.25]
    cut = (Hyperplane(np.array([0.6, 0.8, 0.0, 0.0]), 0.5, (10,)), True, "applied")
    refused = (Hyperplane(np.array([0.0, 0.0, 0.0, 1.0]), 0.1, (3,)), False, "bounds only the effort weight")

    def decide(k, cuts, silent):
        store.begin_flight(k, theta, 1.0, 0, "converged", True, np.zeros((52, 13)), np.zeros((51, 4)))
        store.end_flight(k, "flown", None, None, None, False)
        store.decide_flight(k, [], cuts, theta, silent=silent)

    decide(1, [], True)
    decide(2, [refused], True)
    assert store.silent_flights() == 2
    decide(3, [cut], False)
    assert store.silent_flights() == 0
    decide(4, [], True)
    assert store.silent_flights() == 1
    store.undo_cut()
    store.event("control", "undo")
    assert store.silent_flights() == 0  # the undone cut's flight and the undo both reset it
    decide(5, [], True)
    decide(6, [], False)  # decided without being silent (cut short): not counted
    assert store.silent_flights() == 1
    store.reset_cuts()
    store.event("control", "reset")
    assert store.silent_flights() == 0
    decide(7, [], True)
    assert store.silent_flights() == 1
