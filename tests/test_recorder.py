import json
import sqlite3
import threading
import time

import numpy as np
import pytest
from fakeplugins import ScriptedHand

from edge_agent import kinematics as kin

from edge_agent import config as config_mod
from edge_agent.recorder import Recorder
from edge_agent.store import Store
from edge_agent.types import PluginError


def dense_truth_metrics(go_s):
    """The metric definitions applied to the noiseless scripted hand sampled at 1 kHz."""
    hand = ScriptedHand([go_s])
    t = np.arange(go_s - 0.3, go_s + 2.5, 0.001)
    pts = [hand.points(x) for x in t]
    k = kin.compute(t, np.array([p["thumb_tip"] for p in pts]), np.array([p["index_tip"] for p in pts]),
                    np.array([p["wrist"] for p in pts]))
    return kin.trial_metrics(k, go_s)


def make_config(tmp_path, host, *, go_s, n_frames, trials=None, drop=(), duration=2.5,
                pre_roll=0.3, start_ns, triggers=(), trackers=(), detector=None):
    raw = {
        "store": {"path": str(tmp_path / "rec.db")},
        "source": {"plugin": "scripted", "fps": 100.0, "n_frames": n_frames, "start_ns": start_ns,
                   "drop_seqs": list(drop), "go_s": list(go_s)},
        "detector": detector or {"plugin": "truth"},
        "estimator": {"plugin": "truth"},
        "session": {"subject": "T1", "trial_duration_s": duration, "pre_roll_s": pre_roll},
        "trigger": list(triggers), "tracker": list(trackers),
    }
    if trials:
        raw["session"]["trials"] = trials
    return config_mod.parse(raw, host, base_dir=tmp_path)


def test_two_trials_complete_with_metrics_frames_events_and_samples(tmp_path, host):
    start = time.monotonic_ns() + int(0.2e9)
    go_s = [0.4, 3.4]
    cfg = make_config(tmp_path, host, go_s=go_s, n_frames=700, trials=2, start_ns=start,
                      drop=[150, 151], trackers=[{"plugin": "scripted-em", "start_ns": start,
                                                  "go_s": go_s}])
    rec = Recorder(cfg, host, go_schedule_ns=[start + int(g * 1e9) for g in go_s])
    results = rec.run()
    assert [r.status for r in results] == ["complete", "complete"]
    truth = dense_truth_metrics(go_s[0])
    assert truth["peak_speed_mm_s"] == pytest.approx(1.875 * 300.0, rel=0.01)
    for r in results:
        for name in ("reaction_time_s", "movement_time_s", "peak_speed_mm_s", "peak_aperture_mm"):
            assert r.metrics[name] == pytest.approx(truth[name], rel=0.03), name
    # first trial spans 0.1..2.9 s: frames 10..290 minus the two dropped ones
    assert results[0].n_dropped == 2
    assert results[0].n_frames == 281 - 2
    with Store(cfg.store_path) as store:
        trials = store.trials(rec.session.id)
        assert [t["status"] for t in trials] == ["complete", "complete"]
        frames = store.frames(trials[0]["id"])
        assert frames[0]["t_ns"] >= trials[0]["start_t_ns"]
        assert frames[-1]["t_ns"] <= trials[0]["end_t_ns"]
        assert sum(f["dropped_before"] for f in frames) == 2
        events = store.events(trials[0]["id"])
        assert [e["kind"] for e in events] == ["go"]
        samples = store.tracker_samples(trials[0]["id"])
        # 100 Hz over the 2.8 s span, pre-roll included
        assert 270 <= len(samples) <= 282
        assert all(trials[0]["start_t_ns"] <= s["t_ns"] <= trials[0]["end_t_ns"] for s in samples)
        assert store.metrics(trials[0]["id"])["peak_speed_mm_s"] == pytest.approx(
            results[0].metrics["peak_speed_mm_s"])
        video = cfg.store_path.parent / trials[0]["video_path"]
        csv_lines = (cfg.store_path.parent / trials[0]["timestamps_path"]).read_text().splitlines()
        assert video.stat().st_size > 0
        assert csv_lines[0] == "frame,t_ns" and len(csv_lines) == 1 + results[0].n_frames
        health = [json.loads(t["source_health_json"]) for t in trials]
        # the source's own count runs for the session; the trial's own is trials.n_dropped
        assert health[1]["n_dropped"] == 2 and trials[1]["n_dropped"] == 0
        plugins = {(p["kind"], p["name"]) for p in store.session_plugins(rec.session.id)}
        assert ("source", "scripted") in plugins and ("tracker", "scripted-em") in plugins


def test_device_fault_aborts_the_trial_in_progress(tmp_path, host):
    start = time.monotonic_ns() + int(0.2e9)
    cfg = make_config(tmp_path, host, go_s=[0.3], n_frames=250, start_ns=start,
                      triggers=[{"plugin": "faulty", "fault_after_s": 1.2}])
    rec = Recorder(cfg, host, go_schedule_ns=[start + int(0.3e9)])
    results = rec.run()
    assert [r.status for r in results] == ["aborted"]
    assert results[0].metrics == {}
    with Store(cfg.store_path) as store:
        t = store.trials(rec.session.id)[0]
        assert t["status"] == "aborted" and "gone" in t["end_reason"]
        assert t["n_frames"] > 50
        assert "error" in [e["kind"] for e in store.events(t["id"])]


def test_stop_request_ends_the_current_trial_cleanly(tmp_path, host):
    start = time.monotonic_ns() + int(0.2e9)
    cfg = make_config(tmp_path, host, go_s=[0.3], n_frames=2000, start_ns=start, duration=6.0)
    rec = Recorder(cfg, host, go_schedule_ns=[start + int(0.3e9)])
    threading.Timer(1.5, rec.request_stop).start()
    results = rec.run()
    assert [r.status for r in results] == ["complete"]
    with Store(cfg.store_path) as store:
        t = store.trials(rec.session.id)[0]
        assert t["end_reason"] == "stop requested"
        assert t["end_t_ns"] - t["go_t_ns"] < 2e9
        assert [e["kind"] for e in store.events(t["id"])] == ["go", "stop"]


def test_frames_keep_the_hand_and_a_failing_detector_loses_no_frame(tmp_path, host):
    start = time.monotonic_ns() + int(0.2e9)
    cfg = make_config(tmp_path, host, go_s=[0.3], n_frames=250, start_ns=start,
                      detector={"plugin": "truth", "fail_after_frames": 40})
    rec = Recorder(cfg, host, go_schedule_ns=[start + int(0.3e9)])
    with pytest.raises(PluginError, match="scripted detector failure"):
        rec.run()
    with Store(cfg.store_path) as store:
        frames = store.frames(store.trials(rec.session.id)[0]["id"])
    assert len(frames) == 41  # the 40 detected and the one the detector failed on
    assert {(f["hand"], f["hand_score"]) for f in frames[:40]} == {("right", 1.0)}
    assert (frames[40]["hand"], frames[40]["hand_score"]) == (None, None)


def test_unfinished_trials_become_incomplete_on_next_start(tmp_path, host):
    start = time.monotonic_ns() + int(0.1e9)
    cfg = make_config(tmp_path, host, go_s=[], n_frames=20, start_ns=start)
    with Store(cfg.store_path) as store:
        with store.db.conn:
            store.db.execute("insert into sessions (subject, started_utc, anchor_t_ns, anchor_utc_ns)"
                             " values ('X', 'now', 0, 0)")
            store.db.execute("insert into trials (session_id, idx, status, go_t_ns, start_t_ns) "
                             "values (1, 1, 'recording', 5, 0)")
    Recorder(cfg, host).run()
    with Store(cfg.store_path) as store:
        assert store.trials(1)[0]["status"] == "incomplete"
        assert sqlite3.connect(cfg.store_path).execute("pragma integrity_check").fetchone()[0] == "ok"


def test_a_trial_whose_video_failed_says_so(tmp_path, host, monkeypatch):
    from edge_agent import video

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(video, "MjpegAviWriter", full_disk)
    start = time.monotonic_ns() + int(0.2e9)
    cfg = make_config(tmp_path, host, go_s=[0.3], n_frames=250, start_ns=start)
    rec = Recorder(cfg, host, go_schedule_ns=[start + int(0.3e9)])
    assert [r.status for r in rec.run()] == ["complete"]  # keypoints and metrics still stand
    with Store(cfg.store_path) as store:
        (trial,) = store.trials(rec.session.id)
    assert "video failed" in trial["end_reason"] and "No space left" in trial["end_reason"]
