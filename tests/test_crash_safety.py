"""SIGKILL mid-trial: the database stays sound, completed trials stay, the cut one is never
complete. A real `edge-agent record` subprocess on the synthetic scene, GO cued by SIGUSR1;
and the recovery of a cut trial's row on its own."""

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time

import pytest

from edge_agent.export import session_export
from edge_agent.store import Store, Writer
from edge_agent.store import store as st


def _sleep_until(t_ns):
    delay = (t_ns - time.monotonic_ns()) / 1e9
    if delay > 0:
        time.sleep(delay)


@pytest.mark.slow
def test_sigkill_mid_trial_loses_nothing_committed(tmp_path):
    from hil_mocks.synthetic_scene import MIN_PERIOD_S, Scenario

    period = MIN_PERIOD_S
    scenario = Scenario(n_trials=5, period_s=period, first_go_s=0.6, seed=3)
    (tmp_path / "cam.json").write_text(json.dumps(scenario.camera_calibration(640, 480)))
    start_ns = time.monotonic_ns() + int(3e9)
    (tmp_path / "agent.toml").write_text(f"""
[store]
path = "crash.db"
[source]
plugin = "synthetic"
fps = 60
trials = 5
period_s = {period}
first_go_s = 0.6
seed = 3
start_ns = {start_ns}
[detector]
plugin = "color-markers"
[estimator]
plugin = "marker-depth"
calibration = "cam.json"
[session]
subject = "CRASH"
trials = 5
trial_duration_s = {period - 0.6}
pre_roll_s = 0.4
""")
    proc = subprocess.Popen([sys.executable, "-m", "edge_agent", "record", "--config",
                             str(tmp_path / "agent.toml")], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        for go_s in scenario.go_times_s[:3]:
            _sleep_until(start_ns + int(go_s * 1e9))
            assert proc.poll() is None, proc.stderr.read()
            proc.send_signal(signal.SIGUSR1)
        _sleep_until(start_ns + int((scenario.go_times_s[2] + 2.0) * 1e9))
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    db = tmp_path / "crash.db"
    con = sqlite3.connect(db)
    assert con.execute("pragma integrity_check").fetchone()[0] == "ok"
    rows = con.execute("select idx, status, n_frames from trials order by idx").fetchall()
    con.close()
    assert [r[:2] for r in rows] == [(1, "complete"), (2, "complete"), (3, "recording")]
    with Store(db) as store:
        cut = store.trials(1)[2]
        frames = store.frames(cut["id"])
        # frames of the cut trial up to about 0.5 s before the kill were committed
        assert len(frames) >= 60 * 2.4 - 35
        assert [t["status"] for t in session_export(store, 1)["trials"]] == \
            ["complete", "complete", "incomplete"]
        for t in store.trials(1)[:2]:
            assert store.metrics(t["id"])["peak_speed_mm_s"] > 0
        assert store.mark_unfinished_incomplete() == 1
        cut = store.trials(1)[2]
        assert cut["status"] == "incomplete"
        assert (cut["n_frames"], cut["end_t_ns"]) == (len(frames), frames[-1]["t_ns"])
        assert session_export(store, 1)["trials"][2]["n_frames"] == len(frames)


def test_recovery_takes_a_cut_trials_counts_and_end_from_its_stored_frames(tmp_path):
    """The killed recorder never wrote what its `finish_trial` would have."""
    writer = Writer(tmp_path / "cut.db")
    session = writer.run(lambda db: st.create_session(db, subject="CUT", config={}, plugins=[],
                                                      workdir=tmp_path))
    trial = lambda idx: writer.run(lambda db: st.start_trial(
        db, session_id=session.id, index=idx, go_t_ns=1000, start_t_ns=0, kinematics={},
        video_path="", timestamps_path=""))
    cut, _, done = trial(1), trial(2), trial(3)  # trial 2 stores no frame
    seqs, dropped = [3, 4, 5, 8, 9, 12], [0, 0, 0, 2, 0, 2]
    writer.insert_many("frames", [
        {"trial_id": cut.id, "frame_index": i, "seq": s, "t_ns": 100 + 10 * s, "dropped_before": d}
        for i, (s, d) in enumerate(zip(seqs, dropped))])
    writer.run(lambda db: st.finish_trial(db, trial_id=done.id, status="complete", end_t_ns=5000,
                                          n_frames=7, n_dropped=1, metrics={}, end_reason=None,
                                          source_health=None))
    writer.close()  # as if killed: trials 1 and 2 are still `recording`
    with Store(tmp_path / "cut.db") as store:
        # read before any recorder starts again: the stored frames already give the counts
        exported = session_export(store, session.id)["trials"][0]
        assert (exported["status"], exported["n_frames"], exported["n_dropped"],
                exported["end_t_ns"]) == ("incomplete", 6, 4, 220)
        assert store.mark_unfinished_incomplete() == 2
        rows = {t["idx"]: t for t in store.trials(session.id)}
        summary = lambda t: (t["status"], t["n_frames"], t["n_dropped"], t["end_t_ns"])
        assert summary(rows[1]) == ("incomplete", 6, 4, 220)
        assert summary(rows[2]) == ("incomplete", 0, 0, None)
        assert summary(rows[3]) == ("complete", 7, 1, 5000)
        exported = session_export(store, session.id)["trials"][0]
        assert (exported["n_frames"], exported["n_dropped"], exported["end_t_ns"]) == (6, 4, 220)


@pytest.mark.slow
def test_sigterm_ends_the_current_trial_cleanly(tmp_path):
    from hil_mocks.synthetic_scene import MIN_PERIOD_S, Scenario

    scenario = Scenario(n_trials=2, period_s=MIN_PERIOD_S, first_go_s=0.5, seed=1)
    (tmp_path / "cam.json").write_text(json.dumps(scenario.camera_calibration(320, 240)))
    start_ns = time.monotonic_ns() + int(3e9)
    (tmp_path / "agent.toml").write_text(f"""
[store]
path = "term.db"
[source]
plugin = "synthetic"
width = 320
height = 240
trials = 2
period_s = {MIN_PERIOD_S}
first_go_s = 0.5
start_ns = {start_ns}
[estimator]
plugin = "marker-depth"
calibration = "cam.json"
[session]
trial_duration_s = 4.0
pre_roll_s = 0.3
""")
    proc = subprocess.Popen([sys.executable, "-m", "edge_agent", "record", "--config",
                             str(tmp_path / "agent.toml")], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        _sleep_until(start_ns + int(0.5e9))
        proc.send_signal(signal.SIGUSR1)
        _sleep_until(start_ns + int(2.0e9))
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    with Store(tmp_path / "term.db") as store:
        (trial,) = store.trials(1)
        assert trial["status"] == "complete" and trial["end_reason"] == "stop requested"
        assert 1.3e9 < trial["end_t_ns"] - trial["go_t_ns"] < 2.5e9
        kinds = [e["kind"] for e in store.events(trial["id"])]
        assert kinds[0] == "go" and kinds[-1] == "stop"
        assert store.metrics(trial["id"])["reaction_time_s"] > 0.2
