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
import queue
import sqlite3
import threading
import time
from concurrent.futures import Future
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import sqlite_utils

from ..types import SessionInfo, TrialInfo
from .migrations import migrate

log = logging.getLogger(__name__)

TRIAL_STATUSES = ("recording", "complete", "aborted", "incomplete")


class StoreError(Exception):
    """The database cannot be opened or written; the message says why and what is safe."""


def connect(path: Path) -> sqlite_utils.Database:
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        conn = sqlite3.connect(str(path), timeout=30, isolation_level=None,
                               check_same_thread=False)
        conn.execute("pragma journal_mode=wal")
        conn.execute("pragma synchronous=full")
        conn.execute("pragma foreign_keys=on")
        conn.execute("pragma busy_timeout=30000")
    except (sqlite3.Error, OSError) as exc:
        raise StoreError(f"{path}: cannot open database: {exc}") from None
    return sqlite_utils.Database(conn)


def utc_now_iso() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="milliseconds")


class Store:
    """Read access and the few synchronous writes that happen outside a recording."""

    def __init__(self, path: Path | str, *, create: bool = True) -> None:
        self.path = Path(path)
        if not create and not self.path.exists():
            raise StoreError(f"{self.path}: no such database")
        self.db = connect(self.path)
        try:
            migrate(self.db)
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"{self.path}: not an edge-agent database or corrupt: {exc}") from None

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
        rows = list(self.db.query(
            "select data_json from calibrations where kind = ? order by id desc limit 1", [kind]))
        return json.loads(rows[0]["data_json"]) if rows else None

    # -- reading -------------------------------------------------------------------------

    def sessions(self) -> list[dict[str, Any]]:
        return list(self.db.query(
            "select s.id, s.subject, s.started_utc, count(t.id) as n_trials from sessions s "
            "left join trials t on t.session_id = s.id group by s.id order by s.id"))

    def session(self, session_id: int) -> dict[str, Any]:
        rows = list(self.db.query("select * from sessions where id = ?", [session_id]))
        if not rows:
            raise StoreError(f"{self.path}: no session {session_id}")
        return rows[0]

    def session_plugins(self, session_id: int) -> list[dict[str, Any]]:
        return list(self.db.query(
            "select name, kind, version from session_plugins where session_id = ? "
            "order by kind, name", [session_id]))

    def trials(self, session_id: int) -> list[dict[str, Any]]:
        return list(self.db.query(
            "select * from trials where session_id = ? order by idx", [session_id]))

    def events(self, trial_id: int) -> list[dict[str, Any]]:
        return list(self.db.query(
            "select kind, t_ns, seq, device_t_us, source, detail from events where trial_id = ? "
            "order by t_ns", [trial_id]))

    def tracker_samples(self, trial_id: int) -> list[dict[str, Any]]:
        return list(self.db.query(
            "select sensor, t_ns, frame, x_mm, y_mm, z_mm, qw, qx, qy, qz from tracker_samples "
            "where trial_id = ? order by t_ns, sensor", [trial_id]))

    def metrics(self, trial_id: int) -> dict[str, float | None]:
        return {r["name"]: r["value"] for r in self.db.query(
            "select name, value from metrics where trial_id = ? order by name", [trial_id])}

    def points3d(self, trial_id: int) -> list[dict[str, Any]]:
        return list(self.db.query(
            "select p.frame_index, f.t_ns, p.name, p.x_mm, p.y_mm, p.z_mm, p.quality "
            "from points3d p join frames f on f.trial_id = p.trial_id and "
            "f.frame_index = p.frame_index where p.trial_id = ? order by p.frame_index",
            [trial_id]))

    def frames(self, trial_id: int) -> list[dict[str, Any]]:
        return list(self.db.query(
            "select frame_index, seq, t_ns, device_t_ns, dropped_before, hand, hand_score "
            "from frames where trial_id = ? order by frame_index", [trial_id]))


class Writer:
    """One thread, one connection, batched commits. Methods are safe to call from any thread."""

    _STOP = object()

    def __init__(self, path: Path | str, *, flush_interval_s: float = 0.25) -> None:
        self.path = Path(path)
        self.flush_interval_s = flush_interval_s
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self.error: str | None = None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name="store-writer", daemon=True)
        self._thread.start()
        self._ready.wait()
        if self.error:
            raise StoreError(self.error)

    # -- queueing ------------------------------------------------------------------------

    def insert(self, table: str, row: dict[str, Any]) -> None:
        self._q.put(("insert", table, row))

    def insert_many(self, table: str, rows: Iterable[dict[str, Any]]) -> None:
        rows = list(rows)
        if rows:
            self._q.put(("insert_many", table, rows))

    def call(self, fn: Callable[[sqlite_utils.Database], Any]) -> Future:
        """Run `fn(db)` in the writer's thread, inside the current batch's transaction."""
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
        try:
            self._db = connect(self.path)
            migrate(self._db)
        except Exception as exc:  # noqa: BLE001
            self.error = f"{self.path}: cannot open database: {exc}"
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
                        try:
                            futures.append((fut, fn(self._db)))
                        except Exception as exc:  # noqa: BLE001 - the caller sees it
                            futures.append((fut, exc))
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
    keeping whatever frames were committed."""
    cur = db.execute(
        "update trials set status = 'incomplete', end_reason = coalesce(end_reason, "
        "'recorder stopped before the trial finished') where status = 'recording'")
    return cur.rowcount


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
