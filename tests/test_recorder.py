import json
import sqlite3
import threading
import time

import numpy as np
import pytest
from fakeplugins import ScriptedHand
from serial_sink import wait_for

from edge_agent import kinematics as kin

from edge_agent import config as config_mod
from edge_agent import recorder as recorder_mod
from edge_agent.recorder import Recorder
from edge_agent.store import Store
from edge_agent.types import PluginError, TrackerSample


def dense_truth_metrics(go_s):
    """The metric definitions applied to the noiseless scripted hand sampled at 1 kHz."""
    hand = ScriptedHand([go_s])
    t = np.arange(go_s - 0.3, go_s + 2.5, 0.001)
    pts = [hand.points(x) for x in t]
    k = kin.compute(t, np.array([p["thumb_tip"] for p in pts]), np.array([p["index_tip"] for p in pts]),
                    np.array([p["wrist"] for p in pts]))
    return kin.trial_metrics(k, go_s)


def make_config(tmp_path, host, *, go_s, n_frames, trials=None, drop=(), duration=2.5,
                pre_roll=0.3, start_ns, triggers=(), trackers=(), detector=None, db="rec.db",
                **source_options):
    raw = {
        "store": {"path": str(tmp_path / db)},
        "source": {"plugin": "scripted", "fps": 100.0, "n_frames": n_frames, "start_ns": start_ns,
                   "drop_seqs": list(drop), "go_s": list(go_s), **source_options},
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


def test_a_device_fault_after_the_span_aborts_nothing(tmp_path, host):
    start = time.monotonic_ns() + int(0.2e9)
    # the fault comes 1.35..1.55 s after `start`: after the span (1.3 s), while it settles
    cfg = make_config(tmp_path, host, go_s=[0.3], n_frames=250, trials=1, duration=1.0,
                      start_ns=start, triggers=[{"plugin": "faulty", "fault_after_s": 1.55}])
    rec = Recorder(cfg, host, go_schedule_ns=[start + int(0.3e9)])
    assert [r.status for r in rec.run()] == ["complete"]
    with Store(cfg.store_path) as store:
        (trial,) = store.trials(rec.session.id)
        assert trial["end_reason"] is None and trial["n_frames"] == 131
    faults = sqlite3.connect(cfg.store_path).execute(
        "select trial_id from events where kind = 'error'").fetchall()
    assert faults == [(None,)]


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
    with Store(cfg.store_path) as store:
        (trial,) = store.trials(rec.session.id)
    lines = (cfg.store_path.parent / trial["timestamps_path"]).read_text().splitlines()
    assert len(lines) == 1 + 41  # the video has the failed frame too


def test_each_frame_goes_to_the_video_after_its_detection(tmp_path, host, monkeypatch):
    """The encoder, started before detection, took the second core from a detector whose
    thread pool needs both (benchmarks/bench_hands_recorder.py)."""
    import fakeplugins

    from edge_agent import video

    order = []
    detect, write = fakeplugins.TruthDetector.detect, video.VideoSink.write

    def logged_detect(self, frame):
        order.append(("detect", frame.t_ns))
        return detect(self, frame)

    def logged_write(self, image, t_ns):
        order.append(("video", t_ns))
        write(self, image, t_ns)

    monkeypatch.setattr(fakeplugins.TruthDetector, "detect", logged_detect)
    monkeypatch.setattr(video.VideoSink, "write", logged_write)
    start = time.monotonic_ns() + int(0.2e9)
    cfg = make_config(tmp_path, host, go_s=[0.3], n_frames=100, start_ns=start, duration=0.4)
    rec = Recorder(cfg, host, go_schedule_ns=[start + int(0.3e9)])
    (result,) = rec.run()
    assert result.n_frames > 30
    assert [kind for kind, _ in order] == ["detect", "video"] * result.n_frames
    assert order[0::2] == [("detect", t) for _, t in order[1::2]]  # each frame's own pair



def test_a_detector_raising_any_error_is_named_in_one_line_and_in_the_trial(tmp_path, host):
    """A ValueError from a third-party detector was a 37-line traceback, and the trial said
    only 'recorder failed'."""
    start = time.monotonic_ns() + int(0.2e9)
    cfg = make_config(tmp_path, host, go_s=[0.3], n_frames=250, start_ns=start,
                      detector={"plugin": "truth", "fail_after_frames": 40, "fail_with": "value"})
    rec = Recorder(cfg, host, go_schedule_ns=[start + int(0.3e9)])
    message = "detector 'truth' failed: ValueError: operands could not be broadcast"
    with pytest.raises(PluginError, match=f"^{message}$"):
        rec.run()
    with Store(cfg.store_path) as store:
        (trial,) = store.trials(rec.session.id)
        assert trial["end_reason"] == f"recorder failed: {message}"
        assert len(store.frames(trial["id"])) == 41


def test_numpy_numbers_from_a_plugin_are_stored_as_numbers(tmp_path, host):
    """np.float32 coordinates were stored as 4-byte blobs, and export then crashed."""
    start = time.monotonic_ns() + int(0.2e9)
    cfg = make_config(tmp_path, host, go_s=[0.3], n_frames=120, trials=1, duration=0.5,
                      start_ns=start, detector={"plugin": "truth", "float32": True})
    rec = Recorder(cfg, host, go_schedule_ns=[start + int(0.3e9)])
    rec.run()
    db = sqlite3.connect(cfg.store_path)
    kinds = db.execute("select distinct typeof(u_px), typeof(v_px), typeof(confidence) "
                       "from keypoints").fetchall()
    assert kinds == [("real", "real", "real")]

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


def test_frames_the_encoder_cannot_keep_up_with_are_left_out_of_the_video_only(
        tmp_path, host, monkeypatch):
    from edge_agent import video
    from edge_agent.avi import MjpegAviWriter

    monkeypatch.setattr(video, "MAX_QUEUED_BYTES", 3 * 48 * 64 * 3)  # three scripted frames
    real_write = MjpegAviWriter.write
    monkeypatch.setattr(MjpegAviWriter, "write",
                        lambda self, image: (time.sleep(0.03), real_write(self, image)))
    start = time.monotonic_ns() + int(0.2e9)
    cfg = make_config(tmp_path, host, go_s=[0.3], n_frames=150, start_ns=start, duration=0.8)
    rec = Recorder(cfg, host, go_schedule_ns=[start + int(0.3e9)])
    (result,) = rec.run()
    assert result.status == "complete"
    with Store(cfg.store_path) as store:
        (trial,) = store.trials(rec.session.id)
        frames = store.frames(trial["id"])
    assert len(frames) == trial["n_frames"] > 80  # every frame of the span is stored
    rows = [tuple(map(int, line.split(","))) for line in
            (cfg.store_path.parent / trial["timestamps_path"]).read_text().splitlines()[1:]]
    left_out = len(frames) - len(rows)
    assert left_out > 20
    assert f"{left_out} frames left out of the video" in trial["end_reason"]
    # the CSV numbers the video's frames; each stamp finds the frame's row in the database
    assert [frame for frame, _ in rows] == list(range(len(rows)))
    assert {t for _, t in rows} < {f["t_ns"] for f in frames}


def slow_detector_recording(tmp_path, host, *, delay_s, n_frames, on_tick=None, **kwargs):
    """A detector `delay_s` per frame against the 100 fps camera, so frames queue up behind
    it; the scripted scene starts 0.2 s from now, GO 0.3 s into it. (recorder, config, start)"""
    start = time.monotonic_ns() + int(0.2e9)
    cfg = make_config(tmp_path, host, detector={"plugin": "truth", "delay_s": delay_s},
                      go_s=[0.3], n_frames=n_frames, start_ns=start, **kwargs)
    return Recorder(cfg, host, go_schedule_ns=[start + int(0.3e9)], on_tick=on_tick), cfg, start


def assert_every_frame_of_the_span(frames, trial):
    """The scripted camera gives a frame every 10 ms from the span's start: all are stored."""
    expected = (trial["end_t_ns"] - trial["start_t_ns"]) // 10_000_000 + 1
    assert frames[0]["t_ns"] == trial["start_t_ns"]  # the pre-roll, from the ring buffer
    assert [f["seq"] for f in frames] == list(range(frames[0]["seq"], frames[0]["seq"] + expected))
    assert trial["n_frames"] == expected and trial["n_dropped"] == 0


def test_frames_queued_behind_a_slow_detector_are_stored_before_the_trial_ends(tmp_path, host,
                                                                              monkeypatch):
    monkeypatch.setattr(recorder_mod, "MAX_BACKLOG_S", 10.0)  # every frame waits its turn
    # 30 ms per frame at 100 fps: the 131 frames of the span need 3.9 s, the span lasts 1.3 s
    rec, cfg, _ = slow_detector_recording(
        tmp_path, host, delay_s=0.03, n_frames=200, trials=1, duration=1.0)
    (result,) = rec.run()
    with Store(cfg.store_path) as store:
        (trial,) = store.trials(rec.session.id)
        frames = store.frames(trial["id"])
    assert trial["status"] == "complete" and trial["end_reason"] is None
    assert trial["end_t_ns"] == trial["go_t_ns"] + int(1.0e9)
    assert_every_frame_of_the_span(frames, trial)
    assert result.n_frames == 131
    csv_lines = (cfg.store_path.parent / trial["timestamps_path"]).read_text().splitlines()
    assert len(csv_lines) == 1 + 131


def test_a_detector_far_behind_leaves_frames_undetected_not_unstored(tmp_path, host, monkeypatch):
    monkeypatch.setattr(recorder_mod, "MAX_BACKLOG_S", 0.5)
    rec, cfg, _ = slow_detector_recording(
        tmp_path, host, delay_s=0.03, n_frames=200, trials=1, duration=1.0)
    t0 = time.monotonic()
    rec.run()
    assert time.monotonic() - t0 < 3.0  # not the 3.9 s that detecting all 131 would take
    with Store(cfg.store_path) as store:
        (trial,) = store.trials(rec.session.id)
        frames = store.frames(trial["id"])
        detected = {r["frame_index"] for r in store.db.query(
            "select distinct frame_index from keypoints where trial_id = ?", [trial["id"]])}
    assert_every_frame_of_the_span(frames, trial)
    undetected = len(frames) - len(detected)
    assert undetected > 30
    assert trial["end_reason"] == (f"{undetected} frames stored without detection: the "
                                   "detector fell more than 0.5 s behind the camera")


def test_a_pre_roll_longer_than_the_backlog_bound_is_detected_whole(tmp_path, host,
                                                                   monkeypatch):
    monkeypatch.setattr(recorder_mod, "MAX_BACKLOG_S", 1.0)
    start = time.monotonic_ns() + int(0.2e9)
    cfg = make_config(tmp_path, host, go_s=[3.2], n_frames=400, trials=1, duration=0.3,
                      pre_roll=3.0, start_ns=start)
    rec = Recorder(cfg, host, go_schedule_ns=[start + int(3.2e9)])
    rec.run()
    with Store(cfg.store_path) as store:
        (trial,) = store.trials(rec.session.id)
        n_detected = store.db.execute("select count(distinct frame_index) from keypoints "
                                      "where trial_id = ?", [trial["id"]]).fetchone()[0]
    assert trial["end_reason"] is None and n_detected == trial["n_frames"] > 300


def test_the_source_ending_behind_a_slow_detector_completes_the_trial(tmp_path, host,
                                                                     monkeypatch):
    monkeypatch.setattr(recorder_mod, "MAX_BACKLOG_S", 10.0)
    monkeypatch.setattr(recorder_mod, "CAPTURE_HUNG_S", 0.5)
    # the source's last frame is at 1.0 s, inside the span; handling it takes until 3.2 s
    ticks = []
    rec, cfg, _ = slow_detector_recording(
        tmp_path, host, delay_s=0.03, n_frames=100, trials=1, duration=1.0,
        on_tick=lambda: ticks.append(time.monotonic_ns()))
    (result,) = rec.run()
    returned_ns = time.monotonic_ns()
    with Store(cfg.store_path) as store:
        (trial,) = store.trials(rec.session.id)
    assert (trial["status"], trial["end_reason"]) == ("complete", "source ended")
    assert result.n_frames == 100
    # A source that ended is not a hung one: the watchdog was fed through the backlog, to
    # the end (taken for hung, feeding would have stopped 0.5 s after the source's end, 1.6 s
    # before the backlog was worked off).
    assert returned_ns - max(ticks) < int(0.6e9)


def test_a_host_cue_is_stamped_when_given_behind_a_backlog(tmp_path, host, monkeypatch):
    monkeypatch.setattr(recorder_mod, "MAX_BACKLOG_S", 10.0)
    rec, cfg, start = slow_detector_recording(
        tmp_path, host, delay_s=0.03, n_frames=400, trials=2, duration=0.5)
    cued = []

    def cue():
        cued.append(time.monotonic_ns())
        rec.cue_go()

    threading.Timer((start - time.monotonic_ns()) / 1e9 + 1.0, cue).start()
    results = rec.run()
    with Store(cfg.store_path) as store:
        second = store.trials(rec.session.id)[1]
    assert len(results) == 2
    assert abs(second["go_t_ns"] - cued[0]) < int(0.05e9)  # not when the loop reached it


def test_events_still_waiting_when_the_recording_ends_are_stored(tmp_path, host):
    import types

    from edge_agent.hookspecs import hookimpl
    from edge_agent.types import Event

    start = time.monotonic_ns() + int(0.2e9)
    cfg = make_config(tmp_path, host, go_s=[0.3], n_frames=200, trials=1, duration=0.5,
                      start_ns=start)
    rec = Recorder(cfg, host, go_schedule_ns=[start + int(0.3e9)])
    # an edge that arrives as the last trial finishes, with nothing left to record
    late = types.ModuleType("late")
    late.trial_finished = hookimpl(lambda trial: rec.inbox.put(
        ("event", Event("ttl", time.monotonic_ns(), seq=7, source="box"))),
        specname="trial_finished")
    host.add(late, name="late", origin="tests")
    rec.run()
    con = sqlite3.connect(cfg.store_path)
    assert con.execute("select seq from events where kind = 'ttl'").fetchall() == [(7,)]


def stop_during_backlog(tmp_path, host):
    """Stop 1 s after GO while a 20 ms detector is about 0.8 s of frames behind the camera."""
    rec, cfg, start = slow_detector_recording(
        tmp_path, host, delay_s=0.02, n_frames=2000, duration=6.0)
    threading.Timer((start - time.monotonic_ns()) / 1e9 + 1.3, rec.request_stop).start()
    rec.run()
    with Store(cfg.store_path) as store:
        (trial,) = store.trials(rec.session.id)
        return trial, store.frames(trial["id"]), [e["kind"] for e in store.events(trial["id"])]


def test_a_stop_stores_the_frames_captured_before_it(tmp_path, host):
    trial, frames, events = stop_during_backlog(tmp_path, host)
    assert trial["status"] == "complete" and trial["end_reason"] == "stop requested"
    assert 0.9e9 < trial["end_t_ns"] - trial["go_t_ns"] < 1.5e9  # ends at the stop, not later
    assert_every_frame_of_the_span(frames, trial)
    assert events == ["go", "stop"]


def test_a_stop_spends_at_most_stop_backlog_s_on_waiting_frames(tmp_path, host, monkeypatch):
    monkeypatch.setattr(recorder_mod, "STOP_BACKLOG_S", 0.1)
    t0 = time.monotonic()
    trial, frames, _ = stop_during_backlog(tmp_path, host)
    assert time.monotonic() - t0 < 2.8  # 1.5 s to the stop, a short drain, the shutdown
    assert trial["status"] == "complete"
    assert trial["end_reason"].startswith("stop requested; frames captured after the last stored")
    # the trial claims only what it holds
    assert trial["end_t_ns"] == frames[-1]["t_ns"]
    assert_every_frame_of_the_span(frames, trial)


def test_a_silent_source_aborts_the_trial_where_frames_stopped_and_is_reopened(tmp_path, host):
    start = time.monotonic_ns() + int(0.2e9)
    cfg = make_config(tmp_path, host, go_s=[0.3], n_frames=500, duration=1.0,
                      start_ns=start, stall_after_frames=80)  # nothing arrives after 0.79 s
    rec = Recorder(cfg, host, go_schedule_ns=[start + int(0.3e9)])
    # silent from 0.99 s, reported at 2.99 s, reopened 0.5 s later
    threading.Timer(4.0, rec.request_stop).start()
    (result,) = rec.run()
    assert result.status == "aborted" and result.n_frames == 80
    with Store(cfg.store_path) as store:
        (trial,) = store.trials(rec.session.id)
        frames = store.frames(trial["id"])
    assert trial["end_reason"] == "source silent: no frame for 2 s"
    assert trial["end_t_ns"] - frames[-1]["t_ns"] < int(0.1e9)  # where the frames stopped
    assert rec.source.opened == 2  # a silent camera is reopened, as a lost one is


def test_a_source_stuck_in_a_call_ends_the_trial_and_starves_the_watchdog(tmp_path, host,
                                                                         monkeypatch):
    monkeypatch.setattr(recorder_mod, "CAPTURE_HUNG_S", 0.5)
    start = time.monotonic_ns() + int(0.2e9)
    cfg = make_config(tmp_path, host, go_s=[0.3], n_frames=500, trials=1, duration=0.6,
                      start_ns=start, stall_after_frames=80, hang_s=4.0)
    ticks = []
    rec = Recorder(cfg, host, go_schedule_ns=[start + int(0.3e9)],
                   on_tick=lambda: ticks.append(time.monotonic_ns()))
    (result,) = rec.run()
    assert result.status == "aborted" and result.n_frames == 80
    with Store(cfg.store_path) as store:
        (trial,) = store.trials(rec.session.id)
    assert trial["end_reason"] == "source stalled: no frame for 2 s"
    hung_at = start + int(0.8e9)
    assert max(ticks) < hung_at + int(0.9e9)  # fed until 0.5 s into the hang, then not


def test_capture_reads_the_source_as_soon_as_it_is_open(tmp_path, host):
    """A camera's own queue holds a few frames: set-up after the open (the session row, a
    slow session_started listener) must not leave it unread."""
    import types

    from edge_agent.hookspecs import hookimpl

    slow = types.ModuleType("slow")
    slow.session_started = hookimpl(lambda session, config: time.sleep(0.5),
                                    specname="session_started")
    host.add(slow, name="slow", origin="tests")
    start = time.monotonic_ns()
    cfg = make_config(tmp_path, host, go_s=[0.3], n_frames=100, trials=1, duration=0.3,
                      start_ns=start)
    rec = Recorder(cfg, host, go_schedule_ns=[start + int(0.3e9)])
    rec.run()
    assert rec.source.first_read_ns - rec.source.opened_ns < int(0.2e9)


def test_a_source_that_cannot_start_leaves_no_session(tmp_path, host):
    cfg = make_config(tmp_path, host, go_s=[0.3], n_frames=100, start_ns=0, fail_open=True)
    with pytest.raises(recorder_mod.RecorderError, match="cannot start: no camera"):
        Recorder(cfg, host).run()
    with Store(cfg.store_path) as store:
        assert store.sessions() == []



def test_a_video_folder_that_cannot_be_made_leaves_no_session(tmp_path, host):
    (tmp_path / "videos").write_text("a file where the videos folder should be")
    cfg = make_config(tmp_path, host, go_s=[0.3], n_frames=100, start_ns=0)
    with pytest.raises(recorder_mod.RecorderError, match="cannot create the video folder"):
        Recorder(cfg, host).run()
    with Store(cfg.store_path) as store:
        assert store.sessions() == []


def test_a_stop_during_start_up_leaves_no_session(tmp_path, host):
    """SIGTERM while a slow device started left an empty session and video folder."""
    cfg = make_config(tmp_path, host, go_s=[0.3], n_frames=100, start_ns=0)
    rec = Recorder(cfg, host)
    rec.request_stop()  # as the signal handler does, before the session exists
    assert rec.run() == []
    with Store(cfg.store_path) as store:
        assert store.sessions() == []
    assert not (tmp_path / "videos").exists()


def test_a_second_recorder_on_one_database_is_refused_and_leaves_the_first_alone(tmp_path,
                                                                                 host):
    """It marked the first recorder's live trial incomplete, as if its recorder had died."""
    start = time.monotonic_ns() + int(0.2e9)
    cfg = make_config(tmp_path, host, go_s=[0.3], n_frames=400, trials=1, duration=3.0,
                      start_ns=start)
    first = Recorder(cfg, host, go_schedule_ns=[start + int(0.3e9)])
    runner = threading.Thread(target=first.run)
    runner.start()
    try:
        assert wait_for(lambda: first.trial is not None, 10)
        with pytest.raises(recorder_mod.RecorderError, match="another recorder .* is recording"):
            Recorder(cfg, host).run()
        with Store(cfg.store_path) as store:
            assert [t["status"] for t in store.trials(first.session.id)] == ["recording"]
    finally:
        runner.join(timeout=30)
    assert [r.status for r in first.results] == ["complete"]
    Recorder(cfg, host).run()  # the lock goes with the first recorder

def test_two_databases_in_one_folder_keep_their_own_videos(tmp_path, host):
    paths = {}
    for name in ("P001.db", "P002.db"):
        start = time.monotonic_ns() + int(0.2e9)
        cfg = make_config(tmp_path, host, go_s=[0.3], n_frames=120, trials=1, duration=0.5,
                          start_ns=start, db=name)
        rec = Recorder(cfg, host, go_schedule_ns=[start + int(0.3e9)])
        rec.run()
        with Store(cfg.store_path) as store:
            (trial,) = store.trials(rec.session.id)
            frames = store.frames(trial["id"])
        paths[name] = trial["video_path"], trial["timestamps_path"], [f["t_ns"] for f in frames]
    assert paths["P001.db"][0] != paths["P002.db"][0]
    for video, timestamps, t_ns in paths.values():
        lines = (tmp_path / timestamps).read_text().splitlines()[1:]
        assert [int(line.split(",")[1]) for line in lines] == t_ns
        assert (tmp_path / video).stat().st_size > 0


def test_a_metrics_failure_finishes_the_trial_and_the_recording_goes_on(tmp_path, host,
                                                                        monkeypatch):
    def bad_params(*args, **kwargs):
        raise ValueError("filter order must be >= 1")

    monkeypatch.setattr(recorder_mod, "trial_metrics", bad_params)
    start = time.monotonic_ns() + int(0.2e9)
    go_s = [0.3, 1.6]
    cfg = make_config(tmp_path, host, go_s=go_s, n_frames=300, trials=2, duration=0.8,
                      start_ns=start)
    rec = Recorder(cfg, host, go_schedule_ns=[start + int(g * 1e9) for g in go_s])
    results = rec.run()
    assert [(r.status, r.metrics) for r in results] == [("complete", {})] * 2
    with Store(cfg.store_path) as store:
        for trial in store.trials(rec.session.id):
            assert trial["status"] == "complete"
            assert trial["end_reason"] == "metrics failed: ValueError: filter order must be >= 1"
            assert store.metrics(trial["id"]) == {}
            assert len(store.frames(trial["id"])) == trial["n_frames"] == 111
            assert (cfg.store_path.parent / trial["video_path"]).stat().st_size > 0


def test_a_go_just_after_a_trial_starts_the_next_with_its_whole_pre_roll(tmp_path, host):
    start = time.monotonic_ns() + int(0.2e9)
    go_s = [0.3, 1.4]  # the second 0.1 s after the first trial's span, while it settles
    cfg = make_config(tmp_path, host, go_s=go_s, n_frames=300, trials=2, duration=1.0,
                      start_ns=start, trackers=[{"plugin": "scripted-em", "start_ns": start,
                                                 "go_s": go_s}])
    rec = Recorder(cfg, host, go_schedule_ns=[start + int(g * 1e9) for g in go_s])
    results = rec.run()
    assert [r.status for r in results] == ["complete", "complete"]
    with Store(cfg.store_path) as store:
        first, second = store.trials(rec.session.id)
        assert second["go_t_ns"] == start + int(1.4e9)
        for trial in (first, second):
            assert trial["end_reason"] is None
            assert_every_frame_of_the_span(store.frames(trial["id"]), trial)
            assert [e["kind"] for e in store.events(trial["id"])] == ["go"]
            samples = store.tracker_samples(trial["id"])
            assert 125 <= len(samples) <= 131
            assert all(trial["start_t_ns"] <= s["t_ns"] <= trial["end_t_ns"] for s in samples)
    # the pre-roll 1.1..1.3 s is in both trials, and its 21 frames were detected once
    assert second["start_t_ns"] < first["end_t_ns"]
    assert rec.detector.n == 131 + 131 - 21


def test_every_device_is_created_before_any_starts(tmp_path, host):
    """A tracker whose file was malformed failed after the trigger box's port had been opened
    and pinged."""
    from hil_mocks.trigger_box import TriggerBox

    (tmp_path / "em.csv").write_text("time,sensor,x,y,z\n0,wrist,1,2,3\n")
    with TriggerBox() as box:
        cfg = make_config(tmp_path, host, go_s=[0.3], n_frames=100, start_ns=0,
                          triggers=[{"plugin": "serial-trigger", "port": box.port}],
                          trackers=[{"plugin": "em-csv", "path": "em.csv"}])
        with pytest.raises(PluginError, match="no column 't_s'"):
            Recorder(cfg, host).run()
        assert box.commands == []


def test_tracker_samples_are_stored_under_the_clinical_names():
    """A sensor named index_finger_tip was stored so, and compare looks for index_tip."""
    sample = TrackerSample("index_finger_tip", 1, 0, 1.0, 2.0, 3.0, 1.0, 0.0, 0.0, 0.0)
    assert recorder_mod._sample_row(7, sample)["sensor"] == "index_tip"
