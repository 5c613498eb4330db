"""The session journal: one SQLite file (WAL, synchronous=FULL), schema versioned.

Written before anything is acknowledged or acted on, so that a kill -9 at any point loses
nothing acknowledged and a restart resumes the same theta and hypothesis set (DESIGN.md,
Persistence). Tables:

  schema_version(version)                          SCHEMA_VERSION
  meta(key, value)                                 scenario, cost, filter, created
  flights(k, theta, volume, cuts, plan_status, plan_ok, plan_x, plan_u, t0_boot_ms,
          started_wall, ended_wall, outcome, flown, gates_passed, landing_error_m, success,
          decided_wall)
  presses(id, seq, flight, key, t_s, step, rx_wall, rx_boot_ms, src_system, src_component,
          verdict, probability, next_key, interval_s, decided_wall)
  cuts(id, flight, normal, offset, steps, theta_at, active, reason, made_wall)
  events(id, wall, kind, text)

Arrays are JSON (small: a plan is 52 x 13 floats). Resume: `active_cuts()` in order
rebuild Omega_k; the last flight row not decided (decided_wall NULL) is decided on resume, and
one without an outcome is the interrupted flight. A flight's outcome says how it ended ("flown"
or "interrupted") and stays so once its presses are decided (version 1 overwrote it with
"decided"; opening a version-1 file migrates it, keeping "decided" where the end is unknown).
"""
from __future__ import annotations

import json
import math
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.hyperplane import Hyperplane
from companion.keys import Key

VALID_KEYS = frozenset(int(k) for k in Key)

SCHEMA_VERSION = 2

_SCHEMA = """
CREATE TABLE IF NOT EXISTS schema_version(version INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS meta(key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS flights(
    k INTEGER PRIMARY KEY, theta TEXT NOT NULL, volume REAL, cuts INTEGER NOT NULL,
    plan_status TEXT, plan_ok INTEGER, plan_x TEXT, plan_u TEXT, t0_boot_ms INTEGER,
    started_wall REAL, ended_wall REAL, outcome TEXT, flown TEXT, gates_passed TEXT,
    landing_error_m REAL, success INTEGER, decided_wall REAL);
CREATE TABLE IF NOT EXISTS presses(
    id INTEGER PRIMARY KEY AUTOINCREMENT, seq INTEGER NOT NULL UNIQUE, flight INTEGER NOT NULL,
    key INTEGER NOT NULL, t_s REAL NOT NULL, step INTEGER NOT NULL, rx_wall REAL NOT NULL,
    rx_boot_ms INTEGER, src_system INTEGER, src_component INTEGER, verdict TEXT,
    probability REAL, next_key INTEGER, interval_s REAL, decided_wall REAL);
CREATE TABLE IF NOT EXISTS cuts(
    id INTEGER PRIMARY KEY AUTOINCREMENT, flight INTEGER NOT NULL, normal TEXT NOT NULL,
    offset REAL NOT NULL, steps TEXT NOT NULL, theta_at TEXT NOT NULL, active INTEGER NOT NULL,
    reason TEXT, made_wall REAL NOT NULL);
CREATE TABLE IF NOT EXISTS events(
    id INTEGER PRIMARY KEY AUTOINCREMENT, wall REAL NOT NULL, kind TEXT NOT NULL, text TEXT NOT NULL);
"""


class StoreError(RuntimeError):
    """The journal cannot be opened or written (the message names the file)."""


@dataclass(frozen=True)
class PressRow:
    """A journaled press."""

    seq: int
    flight: int
    key: int
    t_s: float
    step: int
    verdict: str | None
    probability: float | None


@dataclass(frozen=True)
class FlightRow:
    """A journaled flight."""

    k: int
    theta: list
    volume: float
    cuts: int
    plan_status: str
    plan_x: np.ndarray | None
    plan_u: np.ndarray | None
    t0_boot_ms: int | None
    outcome: str | None
    flown: np.ndarray | None
    gates_passed: list | None
    landing_error_m: float | None
    success: bool | None
    decided: bool = False  # its presses have verdicts and its cuts are made


def _arr(text):
    """A journaled array, or None where there is none or it is not a rectangular array of numbers."""
    if text is None:
        return None
    try:
        arr = np.array(json.loads(text), dtype=float)
    except (ValueError, TypeError):  # broken JSON, ragged or non-numeric rows
        return None
    return arr if arr.ndim >= 1 else None  # 'null' or a bare number


class Store:
    """The journal. Every write method commits before it returns."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.lock = threading.RLock()  # the daemon's main and ground-station threads both write
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.db = sqlite3.connect(str(self.path), timeout=10.0, isolation_level=None,
                                      check_same_thread=False)
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("PRAGMA synchronous=FULL")
            self.db.executescript(_SCHEMA)
            row = self.db.execute("SELECT version FROM schema_version").fetchone()
            if row is None:
                self.db.execute("INSERT INTO schema_version(version) VALUES (?)", (SCHEMA_VERSION,))
            elif row[0] == 1:
                self._migrate_from_1()
            elif row[0] != SCHEMA_VERSION:
                raise StoreError(f"state file {self.path}: schema version {row[0]}, this companion "
                                 f"reads version {SCHEMA_VERSION}")
        except sqlite3.Error as err:
            raise StoreError(f"state file {self.path}: {err}") from None

    def _migrate_from_1(self) -> None:
        """Version 1 had no flights.decided_wall and set outcome = 'decided' when it decided a flight."""
        with self.lock, self.db:
            self.db.execute("ALTER TABLE flights ADD COLUMN decided_wall REAL")
            self.db.execute("UPDATE flights SET decided_wall = ended_wall WHERE outcome = 'decided'")
            self.db.execute("UPDATE schema_version SET version = ?", (SCHEMA_VERSION,))

    def _write(self, sql: str, args=()) -> sqlite3.Cursor:
        try:
            with self.lock, self.db:  # one transaction, committed (fsync: synchronous=FULL) on exit
                return self.db.execute(sql, args)
        except sqlite3.Error as err:
            raise StoreError(f"state file {self.path}: {err}") from None

    def close(self) -> None:
        self.db.close()

    # --- meta -------------------------------------------------------------------------
    def set_meta(self, key: str, value: str) -> None:
        self._write("INSERT OR REPLACE INTO meta(key, value) VALUES (?, ?)", (key, str(value)))

    def meta(self) -> dict[str, str]:
        return dict(self.db.execute("SELECT key, value FROM meta").fetchall())

    def event(self, kind: str, text: str) -> None:
        self._write("INSERT INTO events(wall, kind, text) VALUES (?, ?, ?)", (time.time(), kind, text))

    def events(self, kind: str | None = None) -> list[tuple[float, str, str]]:
        q = "SELECT wall, kind, text FROM events" + (" WHERE kind = ?" if kind else "") + " ORDER BY id"
        return self.db.execute(q, (kind,) if kind else ()).fetchall()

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
        rows = self.db.execute("SELECT k, theta, volume, cuts, plan_status, plan_x, plan_u, t0_boot_ms, outcome, "
                               "flown, gates_passed, landing_error_m, success, decided_wall FROM flights "
                               "ORDER BY k").fetchall()
        return [FlightRow(r[0], self._parse(f"flight {r[0]}'s theta", json.loads, r[1]), r[2], r[3], r[4], _arr(r[5]),
                          _arr(r[6]), r[7], r[8], _arr(r[9]),
                          None if r[10] is None else self._parse(f"flight {r[0]}'s gates_passed", json.loads, r[10]),
                          r[11], None if r[12] is None else bool(r[12]), r[13] is not None) for r in rows]

    def check_readable(self) -> None:
        """Read every row resume reads; StoreError naming the first corrupt one (checked before
        the daemon starts, so that a damaged journal is refused, and kept as it is)."""
        self.flights()
        self.presses()
        self.active_cuts()

    def _parse(self, what: str, parse, text):
        """parse(text), or StoreError naming the row: a journal edited or damaged by hand is
        refused with a message (and left as it is), never a traceback."""
        try:
            return parse(text)
        except (ValueError, TypeError) as err:
            raise StoreError(f"state file {self.path}: {what} is corrupt ({type(err).__name__}: {err})") from None

    # --- presses ----------------------------------------------------------------------
    def add_press(self, seq: int, flight: int, key: int, t_s: float, step: int, rx_boot_ms: int | None,
                  src_system: int, src_component: int) -> bool:
        """Journal a press; False if this sequence number is already journaled (a resend)."""
        try:
            with self.lock, self.db:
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
        r = self.db.execute("SELECT seq, flight, key, t_s, step, verdict, probability FROM presses WHERE seq = ?",
                            (seq,)).fetchone()
        return None if r is None else PressRow(*r)

    def presses(self, flight: int | None = None) -> list[PressRow]:
        q = "SELECT seq, flight, key, t_s, step, verdict, probability FROM presses"
        rows = self.db.execute(q + (" WHERE flight = ?" if flight is not None else "") + " ORDER BY t_s, id",
                               (flight,) if flight is not None else ()).fetchall()
        for r in rows:
            if r[2] not in VALID_KEYS or not isinstance(r[3], (int, float)) or not math.isfinite(r[3]):
                raise StoreError(f"state file {self.path}: press {r[0]} is corrupt (key {r[2]!r}, t_s {r[3]!r})")
        return [PressRow(*r) for r in rows]

    def decide_flight(self, k: int, verdicts: list[tuple[int, str, float, int | None, float | None]],
                      cuts: list[tuple[Hyperplane, bool, str]], theta_at) -> None:
        """One transaction: each press's verdict (seq, "accepted" | "rejected", probability,
        next_key, interval_s), the flight's cuts (hyperplane, applied?, reason), the flight decided
        (its outcome, "flown" or "interrupted", stays)."""
        now = time.time()
        rows = [(k, json.dumps(h.normal.tolist()), float(h.offset), json.dumps(list(map(int, h.steps))),
                 json.dumps([float(v) for v in theta_at]), int(ok), reason, now) for h, ok, reason in cuts]
        try:
            with self.lock, self.db:
                self.db.executemany("UPDATE presses SET verdict = ?, probability = ?, next_key = ?, interval_s = ?, "
                                    "decided_wall = ? WHERE seq = ?",
                                    [(v, p, nk, iv, now, s) for s, v, p, nk, iv in verdicts])
                self.db.executemany("INSERT INTO cuts(flight, normal, offset, steps, theta_at, active, reason, "
                                    "made_wall) VALUES (?, ?, ?, ?, ?, ?, ?, ?)", rows)
                self.db.execute("UPDATE flights SET decided_wall = ? WHERE k = ?", (now, k))
        except sqlite3.Error as err:
            raise StoreError(f"state file {self.path}: {err}") from None

    def active_cuts(self) -> list[Hyperplane]:
        """The applied cuts still in force, in the order they were applied."""
        rows = self.db.execute("SELECT id, normal, offset, steps FROM cuts WHERE active = 1 ORDER BY id").fetchall()

        def cut(row):
            _, n, o, s = row
            return Hyperplane(np.array(json.loads(n), dtype=float), float(o), tuple(map(int, json.loads(s))))

        return [self._parse(f"cut {r[0]}", cut, r) for r in rows]

    def undo_cut(self) -> bool:
        """Deactivate the last active cut; False if there is none."""
        with self.lock:
            row = self.db.execute("SELECT id FROM cuts WHERE active = 1 ORDER BY id DESC LIMIT 1").fetchone()
            if row is None:
                return False
            self._write("UPDATE cuts SET active = 0, reason = 'undone' WHERE id = ?", (row[0],))
            return True

    def reset_cuts(self) -> None:
        self._write("UPDATE cuts SET active = 0, reason = 'reset' WHERE active = 1")

    def counts(self) -> dict[str, int]:
        """Presses received / accepted / rejected / undecided, cuts applied."""
        q = self.db.execute
        return {"received": q("SELECT COUNT(*) FROM presses").fetchone()[0],
                "accepted": q("SELECT COUNT(*) FROM presses WHERE verdict = 'accepted'").fetchone()[0],
                "rejected": q("SELECT COUNT(*) FROM presses WHERE verdict = 'rejected'").fetchone()[0],
                "undecided": q("SELECT COUNT(*) FROM presses WHERE verdict IS NULL").fetchone()[0],
                "cuts": q("SELECT COUNT(*) FROM cuts WHERE active = 1").fetchone()[0]}
