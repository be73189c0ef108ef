"""The SQLite store: sessions, trials, frames, keypoints, points, events, tracker samples,
clock pairs, calibrations and metrics (DESIGN §3, §8).

All writes of a recording go through one `Writer` thread that owns its own connection and
commits a batch at least every `flush_interval_s` (0.25 s), so a killed process loses at most
that much. A trial is marked `complete` by an operation queued after its last data, so it is
committed in the same batch as (or after) that data, never before.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import os
import queue
import sqlite3
import sys
import threading
import time
from concurrent.futures import Future
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np
import sqlite_utils

from ..types import SessionInfo, TrialInfo
from .migrations import MIGRATIONS_TABLE, migrate

log = logging.getLogger(__name__)

TRIAL_STATUSES = ("recording", "complete", "aborted", "incomplete")


# A plugin may hand over numpy scalars (an ONNX model's float32 outputs, a tracker's <f4
# records): sqlite3 would store them as raw bytes, so they go in as the numbers they are.
for _type in (np.float16, np.float32, np.float64):
    sqlite3.register_adapter(_type, float)
for _type in (np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint16, np.uint32,
              np.uint64):
    sqlite3.register_adapter(_type, int)
sqlite3.register_adapter(np.bool_, bool)

class StoreError(Exception):
    """The database cannot be opened or written (a full disk, read-only media, an I/O error):
    a runtime failure. The message says why and what is safe."""


class BadDatabase(StoreError):
    """The file is no edge-agent database, or a corrupt one, or lacks what was asked for:
    bad input, which retrying cannot mend."""


def database_error(path: Path, exc: sqlite3.DatabaseError, doing: str) -> StoreError:
    """SQLite's error as the store's: only a file SQLite calls no database or corrupt is bad
    input; a disk that is full, read-only or failing is a runtime failure, and says so."""
    code = getattr(exc, "sqlite_errorcode", 0) & 0xFF
    if code == sqlite3.SQLITE_NOTADB:
        return BadDatabase(f"{path}: not an edge-agent database or corrupt: {exc}")
    if code == sqlite3.SQLITE_CORRUPT:
        return BadDatabase(f"{path}: the database is corrupt: {exc}")
    return StoreError(f"{path}: cannot {doing} the database: {exc}")


def connect(path: Path) -> sqlite_utils.Database:
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        conn = sqlite3.connect(str(path), timeout=30, isolation_level=None,
                               check_same_thread=False)
        conn.execute("pragma busy_timeout=30000")
        _use_wal(conn)
        conn.execute("pragma synchronous=full")
        conn.execute("pragma foreign_keys=on")
    except (sqlite3.Error, OSError) as exc:
        raise StoreError(f"{path}: cannot open database: {exc}") from None
    return sqlite_utils.Database(conn)


def _use_wal(conn: sqlite3.Connection, timeout_s: float = 30) -> None:
    """Switch to WAL, waiting out another process that opens the same database at the same
    moment: SQLite reports that one as busy at once here, without the busy timeout."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            conn.execute("pragma journal_mode=wal")
            return
        except sqlite3.OperationalError as exc:
            busy = getattr(exc, "sqlite_errorcode", 0) & 0xFF == sqlite3.SQLITE_BUSY
            if not busy or time.monotonic() > deadline:
                raise
        time.sleep(0.01)


def open_database(path: Path, *, create: bool) -> sqlite_utils.Database:
    """Connect and bring the schema up to date.

    Read-only commands migrate an older edge-agent database too: their queries are written
    for the current schema, and migrations only add. A file that is not an edge-agent
    database is refused before anything is written to it (not even WAL mode)."""
    refuse_foreign(path, create=create)
    db = connect(path)
    try:
        migrate(db)
    except sqlite3.DatabaseError as exc:
        db.conn.close()
        raise database_error(path, exc, "update") from None
    return db


def refuse_foreign(path: Path, *, create: bool) -> None:
    """Raise unless `path` holds an edge-agent database or, when `create`, no table at all
    (a new file or none yet). Read through a read-only connection: another application's
    database must be left as it was."""
    if not path.exists():
        if create:
            return
        raise BadDatabase(f"{path}: no such database")
    try:
        conn = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
        try:
            tables = {r[0] for r in conn.execute(
                "select name from sqlite_master where type = 'table'")}
        finally:
            conn.close()
    except sqlite3.DatabaseError as exc:
        raise database_error(path, exc, "read") from None
    if MIGRATIONS_TABLE not in tables and (tables or not create):
        raise BadDatabase(f"{path}: not an edge-agent database (no {MIGRATIONS_TABLE} table); "
                          "left unchanged")


def utc_now_iso() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="milliseconds")


class Store:
    """Read access and the few synchronous writes that happen outside a recording."""

    def __init__(self, path: Path | str, *, create: bool = True) -> None:
        self.path = Path(path)
        self.db = open_database(self.path, create=create)

    def close(self) -> None:
        self.db.conn.close()

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- recovery ------------------------------------------------------------------------

    def mark_unfinished_incomplete(self) -> int:
        with self.db.conn:
            return mark_unfinished_incomplete(self.db)

    # -- calibrations --------------------------------------------------------------------

    def add_calibration(self, kind: str, data: dict[str, Any], *, name: str = "",
                        session_id: int | None = None) -> int:
        with self.db.conn:
            cur = self.db.execute(
                "insert into calibrations (session_id, kind, name, created_utc, data_json) "
                "values (?, ?, ?, ?, ?)",
                [session_id, kind, name, utc_now_iso(), json.dumps(data)])
        return int(cur.lastrowid)

    def latest_calibration(self, kind: str) -> dict[str, Any] | None:
        rows = self._rows(
            "select data_json from calibrations where kind = ? order by id desc limit 1", [kind])
        return json.loads(rows[0]["data_json"]) if rows else None

    # -- reading -------------------------------------------------------------------------

    def _rows(self, sql: str, params: list[Any] | None = None) -> list[dict[str, Any]]:
        """A damaged page shows only when a query reaches it, long after the open succeeded:
        it is the store's error then too, not a traceback."""
        try:
            return list(self.db.query(sql, params))
        except sqlite3.DatabaseError as exc:
            raise database_error(self.path, exc, "read") from None

    def sessions(self) -> list[dict[str, Any]]:
        return self._rows(
            "select s.id, s.subject, s.started_utc, count(t.id) as n_trials from sessions s "
            "left join trials t on t.session_id = s.id group by s.id order by s.id")

    def session(self, session_id: int) -> dict[str, Any]:
        rows = self._rows("select * from sessions where id = ?", [session_id])
        if not rows:
            raise BadDatabase(f"{self.path}: no session {session_id}")
        return rows[0]

    def session_plugins(self, session_id: int) -> list[dict[str, Any]]:
        return self._rows(
            "select name, kind, version from session_plugins where session_id = ? "
            "order by kind, name", [session_id])

    def trials(self, session_id: int) -> list[dict[str, Any]]:
        """The session's trials; one still `recording` (live, or its recorder died and none
        has started since) has the counts of its stored frames, not the row's empty ones."""
        rows = self._rows(
            "select * from trials where session_id = ? order by idx", [session_id])
        so_far = "select " + ", ".join(f"({query.format(trial='?')}) as {column}"
                                       for column, query in _SO_FAR.items())
        for row in rows:
            if row["status"] == "recording":
                row.update(self._rows(so_far, [row["id"]] * len(_SO_FAR))[0])
        return rows

    def events(self, trial_id: int) -> list[dict[str, Any]]:
        return self._rows(
            "select kind, t_ns, seq, device_t_us, source, detail from events where trial_id = ? "
            "order by t_ns", [trial_id])

    def tracker_samples(self, trial_id: int) -> list[dict[str, Any]]:
        return self._rows(
            "select sensor, t_ns, frame, x_mm, y_mm, z_mm, qw, qx, qy, qz from tracker_samples "
            "where trial_id = ? order by t_ns, sensor", [trial_id])

    def metrics(self, trial_id: int) -> dict[str, float | None]:
        return {r["name"]: r["value"] for r in self._rows(
            "select name, value from metrics where trial_id = ? order by name", [trial_id])}

    def points3d(self, trial_id: int) -> list[dict[str, Any]]:
        return self._rows(
            "select p.frame_index, f.t_ns, p.name, p.x_mm, p.y_mm, p.z_mm, p.quality "
            "from points3d p join frames f on f.trial_id = p.trial_id and "
            "f.frame_index = p.frame_index where p.trial_id = ? order by p.frame_index",
            [trial_id])

    def frames(self, trial_id: int) -> list[dict[str, Any]]:
        return self._rows(
            "select frame_index, seq, t_ns, device_t_ns, dropped_before, hand, hand_score "
            "from frames where trial_id = ? order by frame_index", [trial_id])


#: How much nicer than the recorder the writer's thread runs. It commits in bursts (a batch per
#: flush interval), and a burst that takes the second core in the middle of a frame stalls a
#: detector whose thread pool needs both (`benchmarks/bench_hands_recorder.py`); behind in CPU,
#: it only commits a little later, as its queue holds everything.
WRITER_NICE_INCREMENT = 10


def _lower_own_priority(increment: int) -> None:
    """Linux keeps a nice value per thread (setpriority(2) on the thread's id); elsewhere the
    call would renice the whole process, so it is left alone."""
    if not sys.platform.startswith("linux"):
        return
    tid = threading.get_native_id()
    try:
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid)
                                                 + increment))
    except OSError as exc:  # a sandbox without the call: slower commits, nothing lost
        log.warning("store writer keeps its priority: %s", exc)


class Writer:
    """One thread, one connection, batched commits. Methods are safe to call from any thread."""

    _STOP = object()

    def __init__(self, path: Path | str, *, flush_interval_s: float = 0.25) -> None:
        self.path = Path(path)
        self.flush_interval_s = flush_interval_s
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self.error: str | None = None
        self._open_error: StoreError | None = None  # as raised, so its kind survives
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name="store-writer", daemon=True)
        self._thread.start()
        self._ready.wait()
        if self._open_error is not None:
            raise self._open_error

    # -- queueing ------------------------------------------------------------------------

    def insert(self, table: str, row: dict[str, Any]) -> None:
        self._q.put(("insert", table, row))

    def insert_many(self, table: str, rows: Iterable[dict[str, Any]]) -> None:
        rows = list(rows)
        if rows:
            self._q.put(("insert_many", table, rows))

    def call(self, fn: Callable[[sqlite_utils.Database], Any]) -> Future:
        """Run `fn(db)` in the writer's thread, inside the current batch's transaction; if it
        raises, its own writes are undone and the rest of the batch is kept (unless the store
        itself failed, a full disk: then the batch fails as a whole and says why)."""
        fut: Future = Future()
        self._q.put(("call", fn, fut))
        return fut

    def run(self, fn: Callable[[sqlite_utils.Database], Any], timeout_s: float = 30) -> Any:
        """`call` and wait for the batch that ran it to be committed. The flush is queued
        right behind the call so the batch commits now, not at the end of its interval."""
        fut = self.call(fn)
        self.flush(timeout_s)
        return fut.result(timeout=timeout_s)

    def flush(self, timeout_s: float = 30) -> None:
        done = threading.Event()
        self._q.put(("flush", done))
        if not done.wait(timeout_s):
            raise StoreError(f"{self.path}: writer did not flush within {timeout_s} s")
        if self.error:
            raise StoreError(self.error)

    def close(self) -> None:
        if self._thread.is_alive():
            self._q.put(self._STOP)
            self._thread.join(timeout=60)

    # -- the thread ----------------------------------------------------------------------

    def _run(self) -> None:
        _lower_own_priority(WRITER_NICE_INCREMENT)
        try:
            self._db = open_database(self.path, create=True)
        except Exception as exc:  # noqa: BLE001 - the opener waits on _ready and must hear why
            self._open_error = (exc if isinstance(exc, StoreError)
                                else StoreError(f"{self.path}: cannot open database: {exc}"))
            self.error = str(self._open_error)
            self._ready.set()
            return
        self._ready.set()
        stop = False
        while not stop:
            batch: list[tuple] = []
            deadline = None
            while True:
                timeout = None if deadline is None else max(0.0, deadline - time.monotonic())
                try:
                    item = self._q.get(timeout=timeout)
                except queue.Empty:
                    break
                if item is self._STOP:
                    stop = True
                    break
                batch.append(item)
                if deadline is None:
                    deadline = time.monotonic() + self.flush_interval_s
                if item[0] == "flush":
                    break
            if batch:
                self._commit(batch)
        self._db.conn.close()

    def _commit(self, batch: list[tuple]) -> None:
        flushes = [item[1] for item in batch if item[0] == "flush"]
        futures: list[tuple[Future, Any]] = []
        if self.error is None:
            try:
                self._db.execute("begin immediate")
                for item in self._group(batch):
                    kind = item[0]
                    if kind == "rows":
                        _, table, rows = item
                        cols = list(rows[0])
                        sql = (f"insert into [{table}] ({', '.join(f'[{c}]' for c in cols)}) "
                               f"values ({', '.join('?' for _ in cols)})")
                        self._db.conn.executemany(sql, [[r.get(c) for c in cols] for r in rows])
                    elif kind == "call":
                        _, fn, fut = item
                        futures.append((fut, self._call(fn)))
                self._db.execute("commit")
            except sqlite3.Error as exc:
                try:
                    self._db.execute("rollback")
                except sqlite3.Error:
                    pass
                self.error = (f"{self.path}: write failed ({exc}); everything committed before "
                              "is safe, the last batch was not stored")
                log.error(self.error)
        for fut, result in futures:
            if isinstance(result, Exception):
                fut.set_exception(result)
            else:
                fut.set_result(result)
        for item in batch:
            if item[0] == "call" and not item[2].done():
                item[2].set_exception(StoreError(self.error or "not run"))
        for done in flushes:
            done.set()

    def _call(self, fn: Callable[[sqlite_utils.Database], Any]) -> Any:
        """`fn(db)`'s result, or the exception it raised, having undone its writes: a call
        that fails leaves nothing half-done in the batch that commits around it."""
        self._db.execute("savepoint call")
        try:
            result = fn(self._db)
        except Exception as exc:  # noqa: BLE001 - the caller sees it
            if not self._db.conn.in_transaction:
                # SQLite rolled the whole batch back itself (a full disk does): the write
                # failed, and `_commit` must say so with this cause, not a missing savepoint
                if isinstance(exc, sqlite3.Error):
                    raise
                raise sqlite3.OperationalError(f"the batch was rolled back: {exc}") from exc
            self._db.execute("rollback to call")
            result = exc
        self._db.execute("release call")
        return result

    @staticmethod
    def _group(batch: list[tuple]) -> Iterator[tuple]:
        """Coalesce consecutive inserts into the same table with the same columns."""
        pending: tuple[str, tuple, list] | None = None
        for item in batch:
            if item[0] in ("insert", "insert_many"):
                rows = [item[2]] if item[0] == "insert" else item[2]
                for row in rows:
                    key = (item[1], tuple(row))
                    if pending is not None and (pending[0], pending[1]) == key:
                        pending[2].append(row)
                    else:
                        if pending is not None:
                            yield ("rows", pending[0], pending[2])
                        pending = (item[1], tuple(row), [row])
            else:
                if pending is not None:
                    yield ("rows", pending[0], pending[2])
                    pending = None
                if item[0] == "call":
                    yield item
        if pending is not None:
            yield ("rows", pending[0], pending[2])


# -- the writes a recording makes, as functions the writer runs ------------------------------


def mark_unfinished_incomplete(db: sqlite_utils.Database) -> int:
    """Trials still `recording` belong to a process that died: they become `incomplete`,
    keeping whatever frames were committed. The dead recorder never wrote the counts and end
    its `finish_trial` would have, so they are taken from those frames: the frame count,
    the drops the recorder saw before each frame (`dropped_before`, from seq gaps) and the
    last frame's time (left empty when no frame was stored)."""
    so_far = ", ".join(f"{column} = ({query.format(trial='trials.id')})"
                       for column, query in _SO_FAR.items())
    cur = db.execute(
        "update trials set status = 'incomplete', end_reason = coalesce(end_reason, "
        f"'recorder stopped before the trial finished'), {so_far} where status = 'recording'")
    return cur.rowcount


#: What a trial's stored frames say of it, for a trial whose row was never finished: its frame
#: count, the drops seen before each frame (seq gaps) and its last frame's time.
_SO_FAR = {
    "n_frames": "select count(*) from frames f where f.trial_id = {trial}",
    "n_dropped": "select coalesce(sum(f.dropped_before), 0) from frames f "
                 "where f.trial_id = {trial}",
    "end_t_ns": "select max(f.t_ns) from frames f where f.trial_id = {trial}",
}


def create_session(db: sqlite_utils.Database, *, subject: str, config: dict[str, Any],
                   plugins: list[dict[str, str]], workdir: Path) -> SessionInfo:
    started = utc_now_iso()
    anchor_t_ns, anchor_utc_ns = time.monotonic_ns(), time.time_ns()
    cur = db.execute(
        "insert into sessions (subject, started_utc, anchor_t_ns, anchor_utc_ns, config_json, "
        "workdir) values (?, ?, ?, ?, ?, ?)",
        [subject, started, anchor_t_ns, anchor_utc_ns, json.dumps(config, default=str),
         str(workdir)])
    session_id = int(cur.lastrowid)
    for p in plugins:
        db.execute("insert or replace into session_plugins (session_id, name, kind, version, "
                   "origin) values (?, ?, ?, ?, ?)",
                   [session_id, p["name"], p["kind"], p.get("version", ""), p.get("origin", "")])
    return SessionInfo(session_id, subject, started, Path(workdir))


def set_source_info(db: sqlite_utils.Database, session_id: int, info: dict[str, Any]) -> None:
    """What the source negotiated (size, rate, format, device), once per session."""
    db.execute("update sessions set source_info_json = ? where id = ?",
               [json.dumps(info, default=str), session_id])


def assign_events(db: sqlite_utils.Database, session_id: int, trial_id: int, start_t_ns: int,
                  end_t_ns: int) -> None:
    """Events stored before a trial started but inside its span (its pre-roll) belong to it."""
    db.execute("update events set trial_id = ? where session_id = ? and trial_id is null and "
               "t_ns between ? and ?", [trial_id, session_id, start_t_ns, end_t_ns])


def start_trial(db: sqlite_utils.Database, *, session_id: int, index: int, go_t_ns: int,
                start_t_ns: int, kinematics: dict[str, Any], video_path: str,
                timestamps_path: str) -> TrialInfo:
    cur = db.execute(
        "insert into trials (session_id, idx, status, go_t_ns, start_t_ns, kinematics_json, "
        "video_path, timestamps_path) values (?, ?, 'recording', ?, ?, ?, ?, ?)",
        [session_id, index, go_t_ns, start_t_ns, json.dumps(kinematics), video_path,
         timestamps_path])
    return TrialInfo(int(cur.lastrowid), session_id, index, go_t_ns, start_t_ns)


def finish_trial(db: sqlite_utils.Database, *, trial_id: int, status: str, end_t_ns: int,
                 n_frames: int, n_dropped: int, metrics: dict[str, float | None],
                 end_reason: str | None, source_health: dict[str, Any] | None) -> None:
    if status not in TRIAL_STATUSES[1:]:
        raise ValueError(f"bad trial status {status!r}")
    db.execute(
        "update trials set status = ?, end_t_ns = ?, n_frames = ?, n_dropped = ?, "
        "end_reason = ?, source_health_json = ? where id = ?",
        [status, end_t_ns, n_frames, n_dropped, end_reason,
         json.dumps(source_health) if source_health else None, trial_id])
    db.conn.executemany(
        "insert or replace into metrics (trial_id, name, value) values (?, ?, ?)",
        [(trial_id, k, v) for k, v in metrics.items()])


def end_session(db: sqlite_utils.Database, *, session_id: int, t_ns: int) -> None:
    db.execute("update sessions set ended_t_ns = ? where id = ?", [t_ns, session_id])
