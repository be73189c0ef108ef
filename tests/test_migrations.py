import os
import sqlite3
import sys
import threading
import time

import pytest

from edge_agent.store import MIGRATIONS, Store, applied, connect, migrate


def test_migrate_from_blank_applies_every_migration_once(tmp_path):
    db = connect(tmp_path / "a.db")
    ran = migrate(db)
    assert ran == [m.__name__ for m in MIGRATIONS]
    assert migrate(db) == []
    assert applied(db) == ran
    tables = set(db.table_names())
    assert {"sessions", "trials", "frames", "keypoints", "points3d", "events", "tracker_samples",
            "clock_pairs", "calibrations", "metrics", "session_plugins"} <= tables
    assert "end_reason" in db["trials"].columns_dict


def test_migrate_from_first_schema_keeps_data(tmp_path):
    db = connect(tmp_path / "v1.db")
    first = MIGRATIONS[0].__name__
    assert migrate(db, upto=first) == [first]
    db.execute("insert into sessions (subject, started_utc, anchor_t_ns, anchor_utc_ns) "
               "values ('old', 'then', 1, 2)")
    db.execute("insert into trials (session_id, idx, status, go_t_ns, start_t_ns) "
               "values (1, 1, 'complete', 10, 0)")
    db.conn.commit()
    assert "end_reason" not in db["trials"].columns_dict
    store = Store(tmp_path / "v1.db")
    assert applied(store.db) == [m.__name__ for m in MIGRATIONS]
    assert store.trials(1)[0]["status"] == "complete" and store.trials(1)[0]["end_reason"] is None
    assert store.sessions()[0]["n_trials"] == 1


def test_a_failing_migration_leaves_no_trace(tmp_path, monkeypatch):
    from edge_agent.store import migrations as m

    def m999_broken(db):
        db.execute("create table half_done (x)")
        raise RuntimeError("boom")

    monkeypatch.setattr(m, "MIGRATIONS", MIGRATIONS + [m999_broken])
    db = connect(tmp_path / "b.db")
    with pytest.raises(RuntimeError, match="boom"):
        m.migrate(db)
    assert "half_done" not in db.table_names()
    assert "m999_broken" not in applied(db)


def test_wal_mode_and_integrity(tmp_path):
    store = Store(tmp_path / "w.db")
    assert store.db.execute("pragma journal_mode").fetchone()[0] == "wal"
    store.close()
    assert sqlite3.connect(tmp_path / "w.db").execute("pragma integrity_check").fetchone()[0] == "ok"


def test_calibrations_round_trip(tmp_path):
    with Store(tmp_path / "c.db") as store:
        assert store.latest_calibration("camera") is None
        store.add_calibration("camera", {"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}, name="a")
        store.add_calibration("camera", {"K": "second"}, name="b")
        assert store.latest_calibration("camera") == {"K": "second"}


def test_full_database_is_a_clear_error_and_keeps_committed_rows(tmp_path):
    from edge_agent.store import StoreError, Writer
    from edge_agent.store import store as st

    writer = Writer(tmp_path / "full.db")
    session = writer.run(lambda db: st.create_session(db, subject="F", config={}, plugins=[],
                                                      workdir=tmp_path))
    pages = writer.run(lambda db: db.execute("pragma page_count").fetchone()[0])
    writer.run(lambda db: db.execute(f"pragma max_page_count = {pages + 2}"))
    for i in range(5000):
        writer.insert("events", {"session_id": session.id, "kind": "ttl", "t_ns": i,
                                 "detail": "x" * 200})
    try:
        writer.flush()
    except StoreError as exc:
        assert "full" in str(exc) and "committed before is safe" in str(exc)
    else:
        raise AssertionError("a full database must be reported")
    writer.close()
    with Store(tmp_path / "full.db") as store:
        assert store.sessions()[0]["subject"] == "F"


def test_run_commits_at_once_not_at_the_end_of_the_batch_interval(tmp_path):
    from edge_agent.store import Writer

    writer = Writer(tmp_path / "fast.db", flush_interval_s=2.0)
    t0 = time.monotonic()
    assert writer.run(lambda db: db.execute("select 41 + 1").fetchone()[0]) == 42
    assert time.monotonic() - t0 < 1.0
    writer.close()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice is Linux's")
def test_the_writer_thread_runs_nicer_than_the_recorder_and_nothing_else_does(tmp_path):
    """Its batched commits must not take a core from the detector's thread pool mid-frame."""
    from edge_agent.store import Writer
    from edge_agent.store import store as st

    mine = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    writer = Writer(tmp_path / "nice.db")
    try:
        assert os.getpriority(os.PRIO_PROCESS, writer._thread.native_id) == \
            min(19, mine + st.WRITER_NICE_INCREMENT)
        assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == mine
    finally:
        writer.close()


def test_a_failing_call_undoes_its_own_writes_and_the_batch_keeps_the_rest(tmp_path):
    from edge_agent.store import Writer
    from edge_agent.store import store as st

    writer = Writer(tmp_path / "calls.db", flush_interval_s=2.0)
    session = writer.run(lambda db: st.create_session(db, subject="A", config={}, plugins=[],
                                                      workdir=tmp_path))

    def half_done(db):
        st.create_session(db, subject="B", config={}, plugins=[], workdir=tmp_path)
        raise OSError("no room for the videos")

    writer.insert("events", {"session_id": session.id, "kind": "go", "t_ns": 1})
    failed = writer.call(half_done)
    writer.insert("events", {"session_id": session.id, "kind": "go", "t_ns": 2})
    writer.flush()
    with pytest.raises(OSError, match="no room"):
        failed.result(timeout=5)
    writer.close()
    with Store(tmp_path / "calls.db") as store:
        assert [s["subject"] for s in store.sessions()] == ["A"]
        rows = store.db.execute("select t_ns from events where session_id = ? order by t_ns",
                                [session.id]).fetchall()
        assert [r[0] for r in rows] == [1, 2]


def test_a_full_database_inside_a_call_is_reported_as_full(tmp_path):
    """SQLite rolls the whole batch back on SQLITE_FULL; undoing the call's savepoint then
    failed, and the error said 'no such savepoint' instead of the full disk."""
    from edge_agent.store import StoreError, Writer
    from edge_agent.store import store as st

    writer = Writer(tmp_path / "capped.db", flush_interval_s=2.0)
    session = writer.run(lambda db: st.create_session(db, subject="A", config={}, plugins=[],
                                                      workdir=tmp_path))
    pages = writer.run(lambda db: db.execute("pragma page_count").fetchone()[0])
    writer.run(lambda db: db.execute(f"pragma max_page_count = {pages}"))
    writer.insert("events", {"session_id": session.id, "kind": "go", "t_ns": 1})
    big = writer.call(lambda db: st.create_session(db, subject="B", config={"x": "y" * 20000},
                                                   plugins=[], workdir=tmp_path))
    with pytest.raises(StoreError, match=r"write failed \(database or disk is full\)"):
        writer.flush()
    with pytest.raises(StoreError, match="disk is full"):
        big.result(timeout=5)
    writer.close()
    with Store(tmp_path / "capped.db") as store:
        assert [s["subject"] for s in store.sessions()] == ["A"]

def test_two_openers_at_once_apply_a_pending_migration_once(tmp_path, monkeypatch):
    """The second opener read the applied list before the first took the write lock; it must
    look again under the lock, not add the column a second time."""
    from edge_agent.store import migrations as m

    path = tmp_path / "race.db"
    migrate(connect(path))
    in_migration = threading.Event()

    def m900_slow_column(db):
        in_migration.set()
        time.sleep(0.5)  # the second opener reads the applied list meanwhile, then waits
        db["trials"].add_column("slow", str)

    monkeypatch.setattr(m, "MIGRATIONS", MIGRATIONS + [m900_slow_column])
    results = {}

    def opener(name):
        try:
            results[name] = m.migrate(connect(path))
        except Exception as exc:  # noqa: BLE001 - the assertion below shows it
            results[name] = exc

    first = threading.Thread(target=opener, args=("first",))
    first.start()
    assert in_migration.wait(10)
    opener("second")
    first.join(10)
    assert results == {"first": ["m900_slow_column"], "second": []}
    assert applied(connect(path)).count("m900_slow_column") == 1


def test_wal_setup_waits_for_a_concurrent_opener(tmp_path):
    """A new database's journal mode cannot change while another connection writes to it, and
    SQLite says so at once instead of through the busy timeout."""
    path = tmp_path / "new.db"
    other = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    other.execute("begin immediate")
    other.execute("create table t (x)")
    threading.Timer(0.3, lambda: other.execute("commit")).start()
    db = connect(path)
    assert db.execute("pragma journal_mode").fetchone()[0] == "wal"


@pytest.mark.parametrize("create", [False, True])
def test_a_foreign_database_is_refused_and_left_unchanged(foreign_db, create):
    from edge_agent.store import StoreError, Writer

    path = foreign_db
    with pytest.raises(StoreError, match=r"crm.db: not an edge-agent database \(no _edge_agent_migrations"):
        Store(path, create=create)
    if create:
        with pytest.raises(StoreError, match="not an edge-agent database"):
            Writer(path)
    con = sqlite3.connect(path)
    assert [r[0] for r in con.execute("select name from sqlite_master")] == ["customers"]
    assert con.execute("pragma journal_mode").fetchone()[0] == "delete"


def test_read_only_open_wants_an_edge_agent_database_and_migrates_an_older_one(tmp_path):
    from edge_agent.store import StoreError

    (tmp_path / "empty.db").write_bytes(b"")
    with pytest.raises(StoreError, match="not an edge-agent database"):
        Store(tmp_path / "empty.db", create=False)
    db = connect(tmp_path / "old.db")
    migrate(db, upto=MIGRATIONS[0].__name__)
    db.conn.close()
    with Store(tmp_path / "old.db", create=False) as store:
        assert applied(store.db) == [m.__name__ for m in MIGRATIONS]
