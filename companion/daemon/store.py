"""The session journal: one SQLite file (WAL, synchronous=FULL), schema versioned.

Written before anything is acknowledged or acted on, so that a kill -9 at any point loses
nothing acknowledged and a restart resumes the same theta and hypothesis set (DESIGN.md,
Persistence). The tables are in companion.daemon.store_schema.

Arrays are JSON (small: a plan is 52 x 13 floats). Resume: `active_cuts()` in order
rebuild Omega_k; the last flight row not decided (decided_wall NULL) is decided on resume, and
one without an outcome is the interrupted flight. A flight's outcome says how it ended ("flown"
or "interrupted") and stays so once its presses are decided (version 1 overwrote it with
"decided"; opening a version-1 file migrates it, keeping "decided" where the end is unknown;
versions 1 and 2 have no cut trust, which reads as 1).
A file that has tables but is not a journal (another program's SQLite file, a table with other
columns) is refused before anything is written to it, and left as it was. Readers that only look
(`lfc report`, the demo's table) open `Store(path, read_only=True)`, an in-memory copy: the file is
never written, not even to migrate it. SQLite may create PATH-wal (empty) and PATH-shm (its 32 KB
index) beside a WAL journal to read it, as any WAL reader does, and leave them there; on storage
it cannot write, a journal without WAL content is read as it stands (immutable).
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import sqlite3
import threading
import time
from pathlib import Path

import numpy as np

from companion.core.hyperplane import Hyperplane
from companion.daemon.protocol import MAX_FLIGHTS
from companion.daemon.store_schema import (COLUMNS, FLIGHT_COL, FLIGHT_COLUMNS, MAX_PRESS_T_S, OUTCOMES,
                                           SCHEMA_SQL, SCHEMA_VERSION, SQLITE_HEADER, VALID_KEYS, VERDICTS,
                                           FlightRow, PressRow, StoreError, is_integer, is_number, json_array,
                                           table_columns)
from companion.daemon.store_extras import JournalExtras

_ABANDONED: list[sqlite3.Connection] = []  # connections that must not be closed (Store.close)


def _backup_into_memory(uri: str) -> sqlite3.Connection:
    """An in-memory copy of the SQLite database at `uri` (SQLite's backup, which reads the WAL too)."""
    source = sqlite3.connect(uri, uri=True, timeout=10.0)
    copy = sqlite3.connect(":memory:", isolation_level=None, check_same_thread=False)
    copied = False
    try:
        source.backup(copy)
        copied = True
        return copy
    finally:
        source.close()
        if not copied:
            copy.close()


class Store(JournalExtras):
    """The journal. Every write method commits before it returns."""

    def __init__(self, path: str | Path, read_only: bool = False) -> None:
        """Open (or create) the journal at `path`. With `read_only`, the journal is copied into memory
        through a read-only connection and the copy is opened (`lfc report`, a journal pulled off the
        vehicle, or one a running companion writes): the file is never written, a version-1 journal is
        migrated in the copy only, a missing file is a StoreError, and every write method raises
        StoreError."""
        self.path = Path(path)
        self._shm_path = None if read_only else Path(str(self.path) + "-shm")  # a copy maps no file
        self.abandoned = False  # see close()
        self._frozen = False  # a read-only copy, once opened (its migration is written to the copy)
        self.lock = threading.RLock()  # the daemon's main and ground-station threads both write
        if read_only:
            self.db = self._copy_into_memory()
        else:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as err:
                raise StoreError(f"state file {self.path}: cannot create the folder "
                                 f"{err.filename or self.path.parent} ({err.strerror or err})") from None
            self._check_header()
            try:
                self.db = sqlite3.connect(str(self.path), timeout=10.0, isolation_level=None,
                                          check_same_thread=False)
            except sqlite3.Error as err:
                raise StoreError(f"state file {self.path}: {err}") from None
        try:
            version = self._check_ours()  # before anything is written: a file not ours is left as it is
            if not read_only:
                self.db.execute("PRAGMA journal_mode=WAL")
                self.db.execute("PRAGMA synchronous=FULL")
            if version in (1, 2):
                self._migrate(version)
            else:
                self.db.executescript(SCHEMA_SQL)
                if version is None:
                    self.db.execute("INSERT INTO schema_version(version) VALUES (?)", (SCHEMA_VERSION,))
            if read_only:
                self.db.execute("PRAGMA query_only=ON")
                self._frozen = True
        except sqlite3.Error as err:
            self.db.close()
            raise StoreError(f"state file {self.path}: {err}") from None
        except StoreError:
            self.db.close()
            raise

    def _copy_into_memory(self) -> sqlite3.Connection:
        """An in-memory copy of the journal file, read through a read-only connection (SQLite's
        backup, which also reads what the WAL holds); StoreError for a missing or foreign file."""
        if not self.path.is_file():
            raise StoreError(f"state file {self.path}: no journal there")
        self._check_header()
        uri = self.path.resolve().as_uri()
        try:
            try:
                return _backup_into_memory(f"{uri}?mode=ro")
            except sqlite3.OperationalError:
                # read-only storage (a card mounted read-only, a folder the reader may not write): SQLite
                # reads a WAL journal through PATH-shm, which it then cannot create. Without WAL content
                # the file is the whole journal, and immutable=1 reads it as it stands (with WAL content
                # it would read a journal without its last writes: refused)
                wal = Path(str(self.path) + "-wal")
                if wal.is_file() and wal.stat().st_size > 0:
                    raise
                return _backup_into_memory(f"{uri}?mode=ro&immutable=1")
        except sqlite3.Error as err:
            raise StoreError(f"state file {self.path}: cannot be read ({err}; it is left as it is)") from None

    def _check_header(self) -> None:
        """StoreError for a file that has bytes but is not SQLite's (SQLite takes a file shorter than its
        header as empty, and would make a journal of it over what was there)."""
        try:
            with open(self.path, "rb") as f:
                head = f.read(len(SQLITE_HEADER))
        except FileNotFoundError:
            return
        except OSError as err:
            raise StoreError(f"state file {self.path} cannot be read ({err.strerror or err})") from None
        if head and head != SQLITE_HEADER:
            raise StoreError(f"state file {self.path} is not an lfc journal (not an SQLite file); it is left as it is")

    def _check_ours(self) -> int | None:
        """The file's schema version, read without writing anything (None: no version row yet,
        a new journal); StoreError where the file has tables but is not an lfc journal: no
        schema_version, a version this companion does not read, or one of our tables with
        other columns than that version has."""
        tables = table_columns(self.db)
        if not tables:
            return None
        if "schema_version" not in tables:
            raise StoreError(f"state file {self.path} is not an lfc journal (no schema_version table; "
                             f"it has {', '.join(sorted(tables))})")
        if tables["schema_version"] != COLUMNS[SCHEMA_VERSION]["schema_version"]:
            raise StoreError(f"state file {self.path} is not an lfc journal (its schema_version table has "
                             f"columns {', '.join(sorted(tables['schema_version']))})")
        row = self.db.execute("SELECT version FROM schema_version").fetchone()
        version = None if row is None else row[0]
        if version is not None and version not in COLUMNS:
            raise StoreError(f"state file {self.path}: schema version {version!r}, this companion "
                             f"reads version {SCHEMA_VERSION}")
        expected = COLUMNS[SCHEMA_VERSION if version is None else version]
        for table in sorted(tables.keys() & expected.keys()):  # a table not there yet (events, meta) is created
            have = tables[table]
            if have != expected[table]:
                missing, extra = sorted(expected[table] - have), sorted(have - expected[table])
                why = "; ".join(([f"no column {', '.join(missing)}"] if missing else [])
                                + ([f"unknown column {', '.join(extra)}"] if extra else []))
                raise StoreError(f"state file {self.path} is not an lfc journal (table {table}: {why})")
        taught = [t for t in ("flights", "presses", "cuts") if t not in tables]
        if version == SCHEMA_VERSION and taught:  # made empty again, the session would resume as if untaught
            raise StoreError(f"state file {self.path}: a journal of version {version} without its table "
                             f"{', '.join(taught)} (what was taught would be lost); it is left as it is")
        if version is None and "flights" in tables and self.db.execute("SELECT 1 FROM flights LIMIT 1").fetchone():
            raise StoreError(f"state file {self.path}: a journal with flights but no schema version row; "
                             "it is left as it is")
        return version

    def _migrate(self, version: int) -> None:
        """Version 1 had no flights.decided_wall and set outcome = 'decided' when it decided a flight;
        versions 1 and 2 had no cuts.trust (NULL reads as 1: the live path weighed no cut then).
        One transaction, which also reads back every row resume reads (`check_readable`): a damaged
        journal is rolled back, and so left as it was, and a kill midway leaves the old version."""
        with self._transaction():
            # the tables an old version may lack, one statement at a time: executescript would commit first
            for statement in filter(str.strip, SCHEMA_SQL.split(";")):
                self.db.execute(statement)
            if version == 1:
                self.db.execute("ALTER TABLE flights ADD COLUMN decided_wall REAL")
                self.db.execute("UPDATE flights SET decided_wall = ended_wall WHERE outcome = 'decided'")
            if "trust" not in table_columns(self.db)["cuts"]:  # a cuts table made just now has it
                self.db.execute("ALTER TABLE cuts ADD COLUMN trust REAL")
            self.db.execute("UPDATE schema_version SET version = ?", (SCHEMA_VERSION,))
            self.check_readable()

    def _write(self, sql: str, args=()) -> sqlite3.Cursor:
        try:
            with self._transaction():
                return self.db.execute(sql, args)
        except sqlite3.Error as err:
            raise StoreError(f"state file {self.path}: {err}") from None

    def _read(self, sql: str, args=()) -> list[tuple]:
        """The rows of a query; StoreError naming the file where SQLite cannot read them."""
        try:
            self._check_shm()
            with self.lock:
                return self.db.execute(sql, args).fetchall()
        except sqlite3.Error as err:
            raise StoreError(f"state file {self.path}: {err}") from None

    @contextlib.contextmanager
    def _transaction(self):
        """One write transaction under the lock (BEGIN IMMEDIATE: the connection is in autocommit
        mode, where `with db` would commit each statement on its own), committed (fsync:
        synchronous=FULL) on exit and rolled back on any exception, after the shared-memory check
        (`_check_shm`): every write goes through here."""
        self._check_shm()
        if self._frozen:
            raise StoreError(f"state file {self.path} was opened read-only: nothing is written to it")
        with self.lock:
            self.db.execute("BEGIN IMMEDIATE")
            committed = False
            try:
                yield
                self.db.execute("COMMIT")
                committed = True
            finally:
                if not committed and self.db.in_transaction:
                    with contextlib.suppress(sqlite3.Error):
                        self.db.execute("ROLLBACK")

    def _shm_writable(self) -> bool:
        return self._shm_path is None or os.access(self._shm_path, os.W_OK) or not os.path.lexists(self._shm_path)

    def _check_shm(self) -> None:
        """StoreError if the WAL's shared-memory file (PATH-shm) exists and can no longer be written
        (a file system gone read-only, an immutable file). SQLite maps that file into memory, and
        reads and writes both touch it: a write to the mapping then is a SIGBUS that kills the
        process (measured: exit 135, no error), where this check (one access() call) lets the
        caller land the vehicle as after any failed journal write."""
        if not self._shm_writable():
            raise sqlite3.OperationalError(f"{self._shm_path.name} (the journal's shared memory) is not writable: "
                                           "the file system may have gone read-only")

    def close(self) -> None:
        """Close the journal. If its shared-memory file can no longer be written, the connection is
        left open instead (`abandoned`): closing checkpoints through that mapping, a SIGBUS; a
        process that holds an abandoned store ends with os._exit (the companion's main does), as
        the interpreter's own exit would close it. What was committed is in the WAL either way."""
        if not self._shm_writable():
            self.abandoned = True
            _ABANDONED.append(self.db)  # never deallocated (that would close it) before os._exit
            return
        self.db.close()

    # --- meta -------------------------------------------------------------------------
    def set_meta(self, key: str, value: str) -> None:
        self._write("INSERT OR REPLACE INTO meta(key, value) VALUES (?, ?)", (key, str(value)))

    def meta(self) -> dict[str, str]:
        """The session's key/value facts; StoreError for a row that is not text (damaged by hand)."""
        rows = self._read("SELECT key, value FROM meta")
        for key, value in rows:
            if not (isinstance(key, str) and isinstance(value, str)):
                raise StoreError(f"state file {self.path}: meta {key!r} is corrupt (value {value!r} is not text)")
        return dict(rows)

    def event(self, kind: str, text: str) -> None:
        self._write("INSERT INTO events(wall, kind, text) VALUES (?, ?, ?)", (time.time(), kind, text))

    def events(self, kind: str | None = None) -> list[tuple[float, str, str]]:
        q = "SELECT wall, kind, text FROM events" + (" WHERE kind = ?" if kind else "") + " ORDER BY id"
        return self._read(q, (kind,) if kind else ())

    # --- flights ----------------------------------------------------------------------
    def begin_flight(self, k: int, theta, volume: float, cuts: int, plan_status: str, plan_ok: bool,
                     plan_x: np.ndarray, plan_u: np.ndarray) -> None:
        """Journal theta_k and its plan before flying it (a re-flown k replaces its row)."""
        self._write("INSERT OR REPLACE INTO flights(k, theta, volume, cuts, plan_status, plan_ok, plan_x, plan_u, "
                    "started_wall) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (k, json.dumps([float(v) for v in theta]), float(volume), int(cuts), plan_status, int(plan_ok),
                     json.dumps(np.round(plan_x, 6).tolist()), json.dumps(np.asarray(plan_u, dtype=float).tolist()),
                     time.time()))

    def set_flight_start(self, k: int, t0_boot_ms: int) -> None:
        self._write("UPDATE flights SET t0_boot_ms = ? WHERE k = ?", (int(t0_boot_ms), k))

    def end_flight(self, k: int, outcome: str, flown: np.ndarray | None, gates_passed, landing_error_m,
                   success: bool) -> None:
        """The flight is over ("flown" or "interrupted"), with the flown trajectory and its gate check."""
        self._write("UPDATE flights SET ended_wall = ?, outcome = ?, flown = ?, gates_passed = ?, "
                    "landing_error_m = ?, success = ? WHERE k = ?",
                    (time.time(), outcome, None if flown is None else json.dumps(np.round(flown, 3).tolist()),
                     json.dumps(gates_passed), None if landing_error_m is None else float(landing_error_m),
                     int(bool(success)), k))


    def flights(self) -> list[FlightRow]:
        rows = self._read(f"SELECT {', '.join(FLIGHT_COLUMNS)} FROM flights ORDER BY k")
        return [self._flight_row(r) for r in rows]

    def _flight_row(self, r) -> FlightRow:
        """A flight row checked as the live path writes it: a value damaged by hand (a success of
        'yes', a landing error of -3, an outcome no companion writes) is refused naming the field,
        never taken (a resume would take the task as learnt, or report what was never flown)."""
        k = r[0]

        def check(field, ok):
            if not ok:
                raise StoreError(f"state file {self.path}: flight {k}'s {field} is corrupt ({r[FLIGHT_COL[field]]!r})")

        check("volume", r[2] is None or (is_number(r[2]) and r[2] >= 0))
        check("cuts", is_integer(r[3]) and r[3] >= 0)
        check("plan_status", r[4] is None or isinstance(r[4], str))
        check("t0_boot_ms", r[7] is None or (is_integer(r[7]) and r[7] >= 0))
        check("outcome", r[8] in OUTCOMES)
        check("landing_error_m", r[11] is None or (is_number(r[11]) and r[11] >= 0))  # inf: no track to check
        check("success", r[12] in (None, 0, 1) and not isinstance(r[12], float))
        theta = self._parse(f"flight {k}'s theta", json.loads, r[1])
        check("theta", isinstance(theta, list) and len(theta) > 0 and all(is_number(v) and math.isfinite(v) for v in theta))
        gates = None if r[10] is None else self._parse(f"flight {k}'s gates_passed", json.loads, r[10])
        check("gates_passed", gates is None or (isinstance(gates, list) and all(isinstance(g, bool) for g in gates)))
        return FlightRow(k, theta, r[2], r[3], r[4], json_array(r[5]), json_array(r[6]), r[7], r[8], json_array(r[9]), gates,
                         r[11], None if r[12] is None else bool(r[12]), r[13] is not None)

    def check_readable(self) -> None:
        """Read every row resume reads; StoreError naming the first corrupt one (checked before
        the daemon starts, so that a damaged journal is refused, and kept as it is)."""
        bad = [f.k for f in self.flights() if not 1 <= f.k <= MAX_FLIGHTS]
        if bad:  # flights are numbered from 1: a resume would fly flight k + 1 = 0, -4, ..., 10^15 + 1
            raise StoreError(f"state file {self.path}: flight number {bad[0]} is corrupt (flights count from 1 "
                             f"to at most {MAX_FLIGHTS})")
        self.meta()
        self.presses()
        self.active_cuts()

    def check_weights(self, omega0_lo, omega0_hi) -> None:
        """StoreError unless every journaled theta lies in the cost family's box Omega_0 (where
        every theta_k of the learner lies) and every cut has its dimension: a theta of 1e308 or of
        another length was damaged by hand (a journal of the other cost is refused before this,
        by its meta)."""
        lo, hi = np.asarray(omega0_lo, dtype=float), np.asarray(omega0_hi, dtype=float)
        tol = 1e-9 * (hi - lo)
        for f in self.flights():
            theta = np.asarray(f.theta, dtype=float)
            if theta.shape != lo.shape or np.any(theta < lo - tol) or np.any(theta > hi + tol):
                raise StoreError(f"state file {self.path}: flight {f.k}'s theta is corrupt ({f.theta!r} is not in "
                                 f"the cost's box Omega_0 [{lo.tolist()}, {hi.tolist()}])")
        for i, cut in enumerate(self.active_cuts(), 1):
            if cut.normal.shape != lo.shape:
                raise StoreError(f"state file {self.path}: active cut {i} is corrupt (a normal of "
                                 f"{cut.normal.size} entries, the cost has {lo.size})")

    def _parse(self, what: str, parse, text):
        """parse(text), or StoreError naming the row: a journal edited or damaged by hand is
        refused with a message (and left as it is), never a traceback."""
        try:
            return parse(text)
        except (ValueError, TypeError, OverflowError) as err:  # OverflowError: int(1e999)
            raise StoreError(f"state file {self.path}: {what} is corrupt ({type(err).__name__}: {err})") from None

    # --- presses ----------------------------------------------------------------------
    def add_press(self, seq: int, flight: int, key: int, t_s: float, step: int, rx_boot_ms: int | None,
                  src_system: int, src_component: int) -> bool:
        """Journal a press; False if this sequence number is already journaled (a resend)."""
        try:
            with self._transaction():
                self.db.execute("INSERT INTO presses(seq, flight, key, t_s, step, rx_wall, rx_boot_ms, src_system, "
                                "src_component) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                                (seq, flight, key, float(t_s), step, time.time(), rx_boot_ms, src_system,
                                 src_component))
            return True
        except sqlite3.IntegrityError:
            return False
        except sqlite3.Error as err:
            raise StoreError(f"state file {self.path}: {err}") from None

    def press(self, seq: int) -> PressRow | None:
        rows = self._read("SELECT seq, flight, key, t_s, step, verdict, probability FROM presses WHERE seq = ?",
                          (seq,))
        return self._press_row(rows[0]) if rows else None

    def presses(self, flight: int | None = None) -> list[PressRow]:
        q = "SELECT seq, flight, key, t_s, step, verdict, probability FROM presses"
        rows = self._read(q + (" WHERE flight = ?" if flight is not None else "") + " ORDER BY t_s, id",
                          (flight,) if flight is not None else ())
        return [self._press_row(r) for r in rows]

    def _press_row(self, r) -> PressRow:
        """A press row checked as the live path would have written it (numbers, a known key, a time
        within MAX_PRESS_T_S): a row damaged by hand is refused, never a traceback on resume."""
        seq, flight, key, t_s, step, verdict, probability = r
        if not (is_integer(seq) and is_integer(flight) and is_integer(step) and key in VALID_KEYS
                and is_number(t_s) and 0.0 <= t_s <= MAX_PRESS_T_S):
            raise StoreError(f"state file {self.path}: press {seq!r} is corrupt (flight {flight!r}, key {key!r}, "
                             f"t_s {t_s!r}, step {step!r})")
        if verdict not in VERDICTS or not (
                probability is None or (is_number(probability) and 0.0 <= probability <= 1.0)):
            raise StoreError(f"state file {self.path}: press {seq!r} is corrupt (verdict {verdict!r}, "
                             f"probability {probability!r})")
        return PressRow(*r)

    def decide_flight(self, k: int, verdicts: list[tuple[int, str, float, int | None, float | None]],
                      cuts: list[tuple[Hyperplane, bool, str]], theta_at, silent: bool = False) -> None:
        """One transaction: each press's verdict (seq, "accepted" | "rejected", probability,
        next_key, interval_s), the flight's cuts (hyperplane, applied?, reason), the flight decided
        (its outcome, "flown" or "interrupted", stays), and with `silent` a "silent_flight" event
        (a whole failed flight without an applied cut, `silent_flights`)."""
        now = time.time()
        rows = [(k, json.dumps(h.normal.tolist()), float(h.offset), json.dumps(list(map(int, h.steps))),
                 json.dumps([float(v) for v in theta_at]), int(ok), reason, now, float(h.trust))
                for h, ok, reason in cuts]
        try:
            with self._transaction():
                self.db.executemany("UPDATE presses SET verdict = ?, probability = ?, next_key = ?, interval_s = ?, "
                                    "decided_wall = ? WHERE seq = ?",
                                    [(v, p, nk, iv, now, s) for s, v, p, nk, iv in verdicts])
                self.db.executemany("INSERT INTO cuts(flight, normal, offset, steps, theta_at, active, reason, "
                                    "made_wall, trust) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)", rows)
                self.db.execute("UPDATE flights SET decided_wall = ? WHERE k = ?", (now, k))
                if silent:
                    self.db.execute("INSERT INTO events(wall, kind, text) VALUES (?, 'silent_flight', ?)", (now, str(int(k))))
        except sqlite3.Error as err:
            raise StoreError(f"state file {self.path}: {err}") from None

    def active_cuts(self) -> list[Hyperplane]:
        """The applied cuts still in force, in the order they were applied."""
        return self.active_cuts_with_flights()[0]

    def active_cuts_with_flights(self) -> tuple[list[Hyperplane], list[int]]:
        """`active_cuts` and the flight each was made in (`Learner.restore` applies a flight's
        cuts together, as they were applied)."""
        rows = self._read("SELECT id, normal, offset, steps, flight, trust FROM cuts WHERE active = 1 ORDER BY id")

        def cut(row):
            _, n, o, s, flight, trust = row
            trust = 1.0 if trust is None else trust  # journaled before cuts carried a trust
            if not (is_number(trust) and 0.0 <= trust <= 1.0):
                raise ValueError(f"trust {trust!r} is not a probability")
            if not is_integer(flight):
                raise ValueError(f"flight {flight!r} is not a flight number")
            normal, steps = np.array(json.loads(n), dtype=float), json.loads(s)
            if normal.ndim != 1 or not np.all(np.isfinite(normal)) or not is_number(o) or not math.isfinite(o):
                raise ValueError(f"normal {n!r} and offset {o!r} are not a finite hyperplane")
            if not isinstance(steps, list) or not steps or not all(is_integer(t) and t >= 0 for t in steps):
                raise ValueError(f"steps {s!r} are not sample numbers")
            return Hyperplane(normal, float(o), tuple(steps), float(trust)), flight

        parsed = [self._parse(f"cut {r[0]}", cut, r) for r in rows]
        return [c for c, _ in parsed], [k for _, k in parsed]

    def silent_flights(self) -> int:
        """Silent flights (decide_flight's `silent`) since the cut set last changed: after the last
        flight that applied a cut (active, or undone or reset since) and the last undo or reset.
        The robust learner's `restore(..., silent=)`: with it theta_k is rebuilt to the bit."""
        last_cut = self._read("SELECT COALESCE(MAX(flight), 0) FROM cuts "
                              "WHERE active = 1 OR reason IN ('undone', 'reset')")[0][0]
        last_change = self._read("SELECT COALESCE(MAX(id), 0) FROM events "
                                 "WHERE kind = 'control' AND text IN ('undo', 'reset')")[0][0]
        rows = self._read("SELECT id, text FROM events WHERE kind = 'silent_flight' AND id > ?", (last_change,))
        if not is_integer(last_cut):
            raise StoreError(f"state file {self.path}: a cut's flight is corrupt ({last_cut!r})")
        return sum(self._parse(f"event {event_id}", int, text) > last_cut for event_id, text in rows)

    def undo_cut(self) -> bool:
        """Deactivate the last active cut; False if there is none."""
        with self.lock:
            rows = self._read("SELECT id FROM cuts WHERE active = 1 ORDER BY id DESC LIMIT 1")
            if not rows:
                return False
            self._write("UPDATE cuts SET active = 0, reason = 'undone' WHERE id = ?", (rows[0][0],))
            return True

    def reset_cuts(self) -> None:
        self._write("UPDATE cuts SET active = 0, reason = 'reset' WHERE active = 1")

    def counts(self) -> dict[str, int]:
        """Presses received / accepted / rejected / undecided, cuts applied."""
        def q(sql):
            return self._read(sql)[0][0]

        return {"received": q("SELECT COUNT(*) FROM presses"),
                "accepted": q("SELECT COUNT(*) FROM presses WHERE verdict = 'accepted'"),
                "rejected": q("SELECT COUNT(*) FROM presses WHERE verdict = 'rejected'"),
                "undecided": q("SELECT COUNT(*) FROM presses WHERE verdict IS NULL"),
                "cuts": q("SELECT COUNT(*) FROM cuts WHERE active = 1")}
