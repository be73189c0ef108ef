"""The session/trial state machine (DESIGN §6).

Threads: the source is read by its own capture thread, so a slow detector never makes the
camera drop frames; trigger and tracker plugins call `emit_*` from their reader threads.
Everything lands in one inbox that this recorder's loop consumes in arrival order, so the
state machine itself is single-threaded. A trial spans `[go - pre_roll, go + duration]`:
frames and tracker samples are kept in short ring buffers so the pre-roll exists when GO
arrives. All writes go through the store's `Writer`.

When a trial ends: a detector slower than the camera leaves frames waiting in the inbox, and
those of the span were captured, so they are stored before the trial is finished (a frame
that waited more than `MAX_BACKLOG_S` is stored without detection, which bounds the backlog).
A trial therefore ends, `SETTLE_S` after its span (late tracker samples), once a frame stamped
past the span or captured after that settling time has been handled (all earlier ones have),
or at the source's end. A source that gives nothing for `SOURCE_SILENT_S` is a fault where
its frames stopped, which aborts the trial there; one stuck inside a call for `STALL_S`
aborts it too, and after `CAPTURE_HUNG_S` the watchdog is no longer fed. A GO cue asked of
the recorder (`cue_go`) is taken ahead of the inbox. A stop request ends the trial at the
request: frames from before it, waiting in the inbox or still held by the source, are stored
first, for at most `STOP_BACKLOG_S` so SIGTERM stays prompt; if that runs out, `end_t_ns` is
the last stored frame and `end_reason` says so. A device fault after the span aborts nothing.
A GO after the current trial's span, while that trial still settles or works off
its backlog, is the next trial's cue (the patient was cued): that trial starts as soon as the
current one ends. Its pre-roll may overlap the previous span; those frames are stored in both
trials, analysed once. A failure computing metrics leaves the trial finished without metrics,
the failure in `end_reason`, and the recording goes on.
"""

from __future__ import annotations

import collections
import datetime as dt
import fcntl
import logging
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, TextIO

import numpy as np

from . import kinematics as kin
from . import source_health, video
from .config import Config
from .plugins import PluginHost, Provider, call_plugin
from .store import Writer
from .store import store as st
from .types import (CLINICAL_POINTS, ClockPair, DeviceLost, Event, Frame, Keypoints2D,
                    PluginContext, PluginError, Points3D, SessionInfo, SourceEnded,
                    TrackerSample, TrialInfo, canonical_name)
from .video import VideoSink

if TYPE_CHECKING:
    import sqlite_utils

log = logging.getLogger(__name__)

#: Frames and samples are buffered this much longer than the pre-roll, so a GO that is
#: handled a little late (its device time maps before its arrival; the loop was busy) still
#: finds its whole pre-roll.
BUFFER_MARGIN_NS = int(0.5e9)
#: How long after a trial's end the recorder waits for late frames and samples.
SETTLE_S = 0.4
#: A trial whose span is over ends without a later frame once no frame has arrived for this
#: long and none waits in the inbox (stalled source).
STALL_S = 2.0
#: At most this long is spent storing the frames a stop request finds waiting: systemd allows
#: 30 s (TimeoutStopSec) for the whole shutdown.
STOP_BACKLOG_S = 5.0
#: A source that gives no frame for this long (since the last one, or since it was opened) is
#: taken as lost and reopened: a wedged camera driver returns nothing rather than failing.
SOURCE_SILENT_S = 2.0
#: The watchdog is fed only while the capture thread has come back from the source within
#: this long (a read, or a reopen attempt between backoff waits of up to 10 s): a source
#: stuck inside a call gets the process restarted instead of looking alive.
CAPTURE_HUNG_S = 15.0
#: A frame that has waited longer than this for the detector (one slower than the camera) is
#: stored and written to the video without detection, so the backlog, and the memory its
#: images hold, stays bounded; the trial's `end_reason` counts such frames. Long enough that a
#: passing stall (a slow disk sync) costs no detection; about 280 MB at 640x480 and 60 fps,
#: half what the longest pre-roll the config allows holds.
MAX_BACKLOG_S = 5.0


@dataclass
class TrialRecord:
    """In-memory state of the trial being recorded."""

    info: TrialInfo
    end_t_ns: int
    video: VideoSink
    n_frames: int = 0
    n_dropped: int = 0
    t_ns: list[int] = field(default_factory=list)
    points: dict[str, list[list[float]]] = field(
        default_factory=lambda: {name: [] for name in CLINICAL_POINTS})
    last_seq: int | None = None
    n_undetected: int = 0  # frames stored without detection: the detector fell behind

    def contains(self, t_ns: int) -> bool:
        return self.info.start_t_ns <= t_ns <= self.end_t_ns


@dataclass
class BufferedFrame:
    """A handled frame in the ring buffer. Its analysis stays with it, so a trial whose
    pre-roll overlaps the previous trial stores those frames without detecting them again."""

    frame: Frame
    #: it waited in the inbox longer than MAX_BACKLOG_S (a pre-roll frame that waited in the
    #: ring buffer for its GO is not late: it was handled on time)
    late: bool = False
    keypoints: Keypoints2D | None = None
    points: Points3D | None = None


@dataclass
class TrialResult:
    index: int
    id: int
    status: str
    metrics: dict[str, float | None]
    n_frames: int
    n_dropped: int


class Recorder:
    """Runs one session: opens the configured plugins, records trials, stores everything."""

    def __init__(self, config: Config, host: PluginHost, *, workdir: Path | None = None,
                 go_schedule_ns: list[int] | None = None,
                 on_ready: Callable[[], None] | None = None,
                 on_tick: Callable[[], None] | None = None) -> None:
        self.config = config
        self.host = host
        self.workdir = workdir or config.store_path.parent
        self.go_schedule_ns = sorted(go_schedule_ns or [])
        self._on_ready = on_ready or (lambda: None)
        self._on_tick = on_tick or (lambda: None)
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.stop_requested = threading.Event()
        self.results: list[TrialResult] = []
        self.trial: TrialRecord | None = None
        self._frames: collections.deque[BufferedFrame] = collections.deque()
        self._samples: collections.deque[TrackerSample] = collections.deque()
        self._late_samples = 0
        self._last_finished: TrialRecord | None = None
        self._next_go: Event | None = None
        self._stop_t_ns = 0
        self._latest_frame_t_ns = 0
        self._latest_arrival_handled_ns = 0
        self._cue_requests: queue.SimpleQueue[int] = queue.SimpleQueue()
        self._capture_finished = False  # capture returned on purpose: the source ended, or a stop
        self._last_arrival_ns = 0  # written by the capture thread alone
        self._capture_beat_ns = 0  # the capture thread's last return from the source
        self._source_ended = False
        self._capture_thread: threading.Thread | None = None
        self._triggers: list[Any] = []
        self._trackers: list[Any] = []
        self._log_once: set[str] = set()
        s = config.session
        self.pre_roll_ns = int(s.pre_roll_s * 1e9)
        self.duration_ns = int(s.trial_duration_s * 1e9)

    # -- public ------------------------------------------------------------------------------

    def request_stop(self) -> None:
        if not self.stop_requested.is_set():
            self._stop_t_ns = time.monotonic_ns()  # before the flag, which the capture reads
        self.stop_requested.set()
        self.inbox.put(("wake",))

    def cue_go(self) -> None:
        """Give a GO cue now: through a trigger box when one can send it, else directly.

        Taken ahead of the inbox, where a slow detector's backlog may wait: the patient is cued
        within one loop step, and a host GO is stamped when it was asked for."""
        self._cue_requests.put(time.monotonic_ns())

    def run(self) -> list[TrialResult]:
        cfg = self.config
        self.writer = Writer(cfg.store_path)
        try:
            lock = _hold_recorder_lock(cfg.store_path)
        except RecorderError:
            self.writer.close()
            raise
        failure: str | None = None  # why the recording stopped, when it failed
        try:
            self.writer.run(st.mark_unfinished_incomplete)
            ctx = self._context()
            providers = self._providers()
            self.source, self.detector, self.estimator = (
                p.create(choice.options, ctx)
                for p, choice in zip(providers, (cfg.source, cfg.detector, cfg.estimator)))
            plugins = [{"name": p.name, "kind": p.kind, "version": p.version, "origin": p.origin}
                       for p in providers]
            # Devices first: one that cannot start fails the run before a session exists, so
            # a service retrying until a camera is plugged in leaves no empty sessions behind.
            # Capture starts at once, into the inbox: a camera's own queue is short.
            self._open_devices(ctx)
            self._start_capture()
            if self.stop_requested.is_set():
                # stopped (SIGTERM) while the devices opened: nothing was recorded, so no
                # session is left behind either
                return self.results
            self.session, self.video_dir = self.writer.run(
                lambda db: self._open_session(db, plugins))
            import scipy.signal  # noqa: F401 - the metrics' filter, loaded before a trial ends
            self.host.call_each("session_started", session=self.session, config=cfg.snapshot())
            self._on_ready()
            self._loop()
        except Exception as exc:
            failure = str(exc)
            raise
        finally:
            try:
                self._shutdown(failure)
            finally:
                lock.close()
        return self.results

    # -- set-up ------------------------------------------------------------------------------

    def _providers(self) -> list[Provider]:
        """Every configured plugin: source, detector, estimator, then triggers and trackers."""
        cfg = self.config
        return ([self.host.get(kind, getattr(cfg, kind).plugin)
                 for kind in ("source", "detector", "estimator")]
                + [self.host.get("trigger", t.plugin) for t in cfg.triggers]
                + [self.host.get("tracker", t.plugin) for t in cfg.trackers])

    def _context(self) -> PluginContext:
        return PluginContext(
            config_dir=self.config.base_dir, data_dir=self.workdir,
            emit_event=lambda e: self.inbox.put(("event", e)),
            emit_sample=lambda s: self.inbox.put(("sample", s)),
            emit_clock_pair=lambda p: self.inbox.put(("pair", p)),
            logger=logging.getLogger("edge_agent.plugin"))

    def _open_session(self, db: sqlite_utils.Database,
                      plugins: list[dict[str, str]]) -> tuple[SessionInfo, Path]:
        """The session row, with what the source negotiated, and its video folder, together in
        one commit: a folder that cannot be made undoes the row (the store's call rolls back),
        so no session exists without one."""
        cfg = self.config
        session = st.create_session(db, subject=cfg.session.subject, config=cfg.snapshot(),
                                    plugins=plugins, workdir=self.workdir)
        info = source_health.report(self.source, "info")
        if info is not None:
            st.set_source_info(db, session.id, info)
        return session, self._make_video_dir(session)

    def _make_video_dir(self, session: SessionInfo) -> Path:
        """A folder of its own for this database's session: session ids restart in every
        database and several databases may share a folder (one per subject); the start time
        keeps a re-created database off the old one's videos. An existing folder is an error,
        so no video is ever overwritten."""
        started = dt.datetime.fromisoformat(session.started_utc).astimezone(dt.timezone.utc)
        path = (self.workdir / "videos" / self.config.store_path.stem
                / f"session-{session.id}-{started:%Y%m%dT%H%M%SZ}")
        try:
            path.mkdir(parents=True)
        except FileExistsError:
            raise RecorderError(f"{path}: already exists; its videos are not overwritten") from None
        except OSError as exc:
            raise RecorderError(f"{path}: cannot create the video folder: {exc}") from None
        return path

    def _open_devices(self, ctx: PluginContext) -> None:
        """Every trigger and tracker is created (options checked, files read) before any
        starts: a configuration error in the last one must not come after a port was opened."""
        groups = (("trigger", self.config.triggers, self._triggers),
                  ("tracker", self.config.trackers, self._trackers))
        for kind, choices, opened in groups:
            opened.extend(self.host.get(kind, c.plugin).create(c.options, ctx) for c in choices)
        for kind, choices, opened in groups:
            for choice, dev in zip(choices, opened):
                _start_or_fail(f"{kind} {choice.plugin!r}", dev.start)

    def _start_capture(self) -> None:
        _start_or_fail(f"source {self.config.source.plugin!r}", self.source.open)
        self._capture_beat_ns = time.monotonic_ns()
        self._capture_thread = threading.Thread(target=self._capture, name="capture", daemon=True)
        self._capture_thread.start()

    def _capture(self) -> None:
        """Read frames as fast as the source gives them; reconnect with backoff when lost or
        silent (the backoff grows while reopening brings no frame)."""
        backoff_s = 0.5
        waiting_since_ns = time.monotonic_ns()  # the last frame, or the source's (re)opening
        while True:
            frame = None
            lost = None
            try:
                frame = self.source.read(0.5)
            except SourceEnded:
                self._capture_finished = True
                self.inbox.put(("ended",))
                return
            except DeviceLost as exc:
                lost = Event("error", time.monotonic_ns(), source="source",
                             detail=f"source lost: {exc}")
            except Exception as exc:  # noqa: BLE001 - a source fault must not end the session
                lost = Event("error", time.monotonic_ns(), source="source",
                             detail=f"source read failed: {exc}")
            now = self._capture_beat_ns = time.monotonic_ns()
            if frame is not None:
                self._last_arrival_ns = waiting_since_ns = now
                self.inbox.put(("frame", frame, now))
                backoff_s = 0.5
            elif (lost is None and not self.stop_requested.is_set()
                  and now - waiting_since_ns > int(SOURCE_SILENT_S * 1e9)):
                # stamped when frames stopped: a trial's span is cut there
                lost = Event("error", waiting_since_ns, source="source",
                             detail=f"source silent: no frame for {SOURCE_SILENT_S:g} s")
            if lost is not None:
                self.inbox.put(("event", lost))
                self._reopen_source(backoff_s)
                backoff_s = min(backoff_s * 2, 10.0)
                waiting_since_ns = time.monotonic_ns()
            if self._capture_done(frame):
                self._capture_finished = True
                return

    def _capture_done(self, frame: Frame | None) -> bool:
        """Reading stops at a stop request, but only once the source gives no frame from
        before the request any more: frames it still held (a driver's queue, a slow read)
        belong to the trial being stopped. Bounded, for a source whose stamps lag."""
        if not self.stop_requested.is_set():
            return False
        return (frame is None or frame.t_ns > self._stop_t_ns
                or time.monotonic_ns() > self._stop_t_ns + int(STOP_BACKLOG_S * 1e9))

    def _reopen_source(self, backoff_s: float) -> None:
        try:
            self.source.close()
        except Exception:  # noqa: BLE001
            pass
        while not self.stop_requested.wait(backoff_s):
            self._capture_beat_ns = time.monotonic_ns()
            try:
                self.source.open()
                log.warning("source reopened")
                return
            except Exception as exc:  # noqa: BLE001
                log.warning("source still unavailable: %s", exc)
                backoff_s = min(backoff_s * 2, 10.0)

    # -- the loop ----------------------------------------------------------------------------

    def _loop(self) -> None:
        while True:
            if self.writer.error:
                raise RecorderError(self.writer.error)
            try:
                item = self.inbox.get(timeout=0.05)
            except queue.Empty:
                item = None
            if item is not None:
                self._handle(item)
            while not self._cue_requests.empty():
                self._give_cue(self._cue_requests.get())
            self._tick()
            now = time.monotonic_ns()
            self._run_schedule(now)
            if self.trial is not None:
                self._finish_if_due(now)
            if self.stop_requested.is_set():
                if self.trial is not None:
                    self._stop_trial()
                return
            if self.trial is None and self._next_go is not None:
                self._start_queued_trial()
            if self.trial is None and (self._enough_trials() or self._source_ended):
                return

    def _handle(self, item: tuple) -> None:
        kind = item[0]
        if kind == "frame":
            self._on_frame(item[1], item[2])
        elif kind == "event":
            self._on_event(item[1])
        elif kind == "sample":
            self._on_sample(item[1])
        elif kind == "pair":
            self._on_pair(item[1])
        elif kind == "ended":
            self._source_ended = True
            if self.trial is not None:
                end = min(self.trial.end_t_ns, self._latest_frame_t_ns)
                self._finish("complete", end, "source ended")

    def _run_schedule(self, now: int) -> None:
        while self.go_schedule_ns and self.go_schedule_ns[0] <= now:
            t = self.go_schedule_ns.pop(0)
            self._on_event(Event("go", t, source="schedule"))

    def _give_cue(self, requested_ns: int) -> None:
        """A trigger box that can give the cue does (and reports its own `cue` and `go`
        events); without one the host's GO, stamped when it was asked for, starts the trial."""
        senders = [t for t in self._triggers if hasattr(t, "send_go")]
        for dev in senders:
            try:
                dev.send_go()
                return
            except Exception as exc:  # noqa: BLE001 - a box that is unplugged: try the next
                self._warn_once(f"cue:{exc}", f"cannot give the cue: {exc}")
        self._on_event(Event("go", requested_ns, source="host",
                             detail="GO from the host" + (" (trigger box unavailable)" if senders else "")))

    def _finish_if_due(self, now: int) -> None:
        trial = self.trial
        assert trial is not None
        settled_ns = trial.end_t_ns + int(SETTLE_S * 1e9)
        if now <= settled_ns:
            return
        # A frame stamped past the span, or one captured after the settling time: a source
        # whose stamps lag the host clock (a file replayed as fast as it decodes) has none of
        # the first kind, but every frame captured before the second has been handled.
        if self._latest_frame_t_ns > trial.end_t_ns or self._latest_arrival_handled_ns > settled_ns:
            self._finish("complete", trial.end_t_ns, None)
        elif (self._capture_thread is not None and self._capture_thread.is_alive()
              and self._source_silent() and now - self._last_arrival_ns > int(STALL_S * 1e9)):
            # the source is stuck in a call (a silent one would have been reported): the
            # span was captured only up to the last frame
            self._finish("aborted", max(self._last_arrival_ns, trial.info.start_t_ns),
                         f"source stalled: no frame for {STALL_S:g} s")

    def _source_silent(self) -> bool:
        """No captured frame waits in the inbox. Stalls are timed from arrivals, not from
        handling, so a backlog behind a slow detector is never taken for a stall."""
        return self._latest_arrival_handled_ns == self._last_arrival_ns

    def _span_handled(self) -> bool:
        """Every frame that can fall in the current trial's span has been handled: a later
        one has, or capture has stopped and nothing it captured still waits."""
        assert self.trial is not None and self._capture_thread is not None
        return self._latest_frame_t_ns > self.trial.end_t_ns or (
            not self._capture_thread.is_alive() and self._source_silent())

    def _stop_trial(self) -> None:
        """End the current trial at the stop request, after storing the frames of its span
        that were captured by then (bounded by STOP_BACKLOG_S; see the module docstring)."""
        trial = self.trial
        assert trial is not None
        self._store_event(Event("stop", self._stop_t_ns, source="host", detail="stop requested"))
        trial.end_t_ns = min(trial.end_t_ns, self._stop_t_ns)
        deadline_s = time.monotonic() + STOP_BACKLOG_S
        while self.trial is trial and not self._span_handled() and time.monotonic() < deadline_s:
            try:
                item = self.inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            self._handle(item)
            self._tick()
        if self.trial is not trial:  # a device fault or the source's end finished it meanwhile
            return
        if self._span_handled():
            self._finish("complete", trial.end_t_ns, "stop requested")
        else:
            last_t_ns = trial.t_ns[-1] if trial.t_ns else trial.info.start_t_ns
            self._finish("complete", last_t_ns, "stop requested; frames captured after the last "
                         f"stored one were not stored within {STOP_BACKLOG_S:g} s")

    # -- items -------------------------------------------------------------------------------

    def _on_frame(self, frame: Frame, arrived_ns: int) -> None:
        self._latest_frame_t_ns = max(self._latest_frame_t_ns, frame.t_ns)
        self._latest_arrival_handled_ns = max(self._latest_arrival_handled_ns, arrived_ns)
        buffered = BufferedFrame(
            frame, late=time.monotonic_ns() - arrived_ns > int(MAX_BACKLOG_S * 1e9))
        if self.trial is not None and self.trial.contains(frame.t_ns):
            self._process(buffered)
        self._frames.append(buffered)
        horizon = frame.t_ns - self.pre_roll_ns - BUFFER_MARGIN_NS
        while self._frames and self._frames[0].frame.t_ns < horizon:
            self._frames.popleft()

    def _on_event(self, event: Event) -> None:
        if event.kind == "go" and self.trial is None and not self._enough_trials():
            self._start_trial(event)
            self._store_event(event)
            return
        if event.kind == "go" and self.trial is not None:
            self._queue_go(event)
        self._store_event(event)
        if event.kind == "error":
            self._warn_once(event.detail or event.source, f"device fault: {event.detail}")
            # a fault after the span (the trial still working off its backlog) cut nothing
            if self.trial is not None and event.t_ns <= self.trial.end_t_ns:
                self._finish("aborted", max(event.t_ns, self.trial.info.start_t_ns),
                             event.detail or "device fault")

    def _on_sample(self, sample: TrackerSample) -> None:
        """Stored with every trial whose span holds it (two when a pre-roll overlaps the
        previous trial), and buffered for the pre-roll of the next."""
        for trial in (self.trial, self._last_finished):
            if trial is not None and trial.contains(sample.t_ns):
                self.writer.insert("tracker_samples", _sample_row(trial.info.id, sample))
                if trial is self._last_finished:
                    self._late_samples += 1
        self._samples.append(sample)
        horizon = sample.t_ns - self.pre_roll_ns - BUFFER_MARGIN_NS
        while self._samples and self._samples[0].t_ns < horizon:
            self._samples.popleft()

    def _on_pair(self, pair: ClockPair) -> None:
        self.writer.insert("clock_pairs", {
            "session_id": self.session.id, "clock": pair.clock, "device_t": pair.device_t,
            "host_t_ns": pair.host_t_ns, "kind": pair.kind, "rtt_ns": pair.rtt_ns})

    def _store_event(self, event: Event) -> None:
        trial_id = None
        if self.trial is not None and self.trial.contains(event.t_ns):
            trial_id = self.trial.info.id
        self.writer.insert("events", {
            "session_id": self.session.id, "trial_id": trial_id, "kind": event.kind,
            "t_ns": event.t_ns, "seq": event.seq, "device_t_us": event.device_t_us,
            "source": event.source, "detail": event.detail})

    # -- trials ------------------------------------------------------------------------------

    def _enough_trials(self) -> bool:
        want = self.config.session.trials
        return want is not None and len(self.results) >= want

    def _queue_go(self, go: Event) -> None:
        """A GO after the current trial's span is the next trial's cue; it starts once the
        current trial has ended. Any other GO during a trial starts nothing: say so."""
        trial = self.trial
        assert trial is not None
        if go.t_ns > trial.end_t_ns and self._next_go is None:
            self._next_go = go
            return
        _drop_go(go, f"trial {trial.info.index} was recording" if go.t_ns <= trial.end_t_ns
                 else "the next trial is already cued")

    def _start_queued_trial(self) -> None:
        go, self._next_go = self._next_go, None
        assert go is not None
        if self._enough_trials() or self._source_ended:
            _drop_go(go, "session.trials reached" if self._enough_trials()
                     else "the source has ended")
            return
        self._start_trial(go)  # its GO event is stored already; assign_events attaches it

    def _start_trial(self, go: Event) -> None:
        index = len(self.results) + 1
        start = go.t_ns - self.pre_roll_ns
        video_path = self.video_dir / f"trial-{index:03d}.avi"
        ts_path = self.video_dir / f"trial-{index:03d}.timestamps.csv"
        rel = lambda p: str(p.relative_to(self.config.store_path.parent)) \
            if p.is_relative_to(self.config.store_path.parent) else str(p)
        info = self.writer.run(lambda db: st.start_trial(
            db, session_id=self.session.id, index=index, go_t_ns=go.t_ns, start_t_ns=start,
            kinematics=self.config.kinematics.as_dict(), video_path=rel(video_path),
            timestamps_path=rel(ts_path)))
        fps = float(getattr(self.source, "fps", 0) or 30.0)
        end = go.t_ns + self.duration_ns
        self.trial = TrialRecord(info, end, VideoSink(video_path, ts_path, fps))
        self.host.call_each("trial_started", trial=info)
        self.writer.run(lambda db: st.assign_events(db, self.session.id, info.id, start, end))
        for buffered in [b for b in self._frames if self.trial.contains(b.frame.t_ns)]:
            self._process(buffered)
        rows = [_sample_row(info.id, s) for s in self._samples if self.trial.contains(s.t_ns)]
        self.writer.insert_many("tracker_samples", rows)

    def _process(self, buffered: BufferedFrame) -> None:
        trial = self.trial
        assert trial is not None
        frame = buffered.frame
        index = trial.n_frames
        dropped = 0
        if trial.last_seq is not None and frame.seq > trial.last_seq + 1:
            dropped = frame.seq - trial.last_seq - 1
        trial.last_seq = frame.seq
        trial.n_frames += 1
        trial.n_dropped += dropped
        tid = trial.info.id
        row = {"trial_id": tid, "frame_index": index, "seq": frame.seq, "t_ns": frame.t_ns,
               "device_t_ns": frame.device_t_ns, "dropped_before": dropped}
        if buffered.keypoints is None and buffered.late:
            buffered.keypoints = Keypoints2D(t_ns=frame.t_ns, seq=frame.seq)
            buffered.points = Points3D(t_ns=frame.t_ns, seq=frame.seq)
            trial.n_undetected += 1
        try:
            if buffered.keypoints is None:
                buffered.keypoints = self._plugin_call("detector", self.detector.detect, frame)
            kps = buffered.keypoints
            row.update(hand=kps.hand, hand_score=kps.hand_score)
        finally:  # a frame whose detection failed is still recorded, in the video too
            # encoded after detection, so the encoder does not take the second core from a
            # detector whose thread pool uses both (benchmarks/bench_hands_recorder.py)
            trial.video.write(frame.image, frame.t_ns)
            self.writer.insert("frames", row)
        self.writer.insert_many("keypoints", [
            {"trial_id": tid, "frame_index": index, "name": canonical_name(k.name),
             "u_px": k.u_px, "v_px": k.v_px, "confidence": k.confidence, "radius_px": k.radius_px}
            for k in kps.points.values()])
        if buffered.points is None:
            buffered.points = self._plugin_call("estimator", self.estimator.estimate, kps, frame)
        pts = buffered.points
        self.writer.insert_many("points3d", [
            {"trial_id": tid, "frame_index": index, "name": canonical_name(p.name),
             "x_mm": p.x_mm, "y_mm": p.y_mm, "z_mm": p.z_mm, "quality": p.quality}
            for p in pts.points.values()])
        by_name = {canonical_name(p.name): p for p in pts.points.values()}
        trial.t_ns.append(frame.t_ns)
        for name in CLINICAL_POINTS:
            p = by_name.get(name)
            trial.points[name].append([p.x_mm, p.y_mm, p.z_mm] if p else [np.nan] * 3)

    def _plugin_call(self, kind: str, call: Callable[..., Any], *args: Any) -> Any:
        """The recording ends with the plugin named (and the trial says it), not a traceback."""
        return call_plugin(kind, getattr(self.config, kind).plugin, call, *args)

    def _finish(self, status: str, end_t_ns: int, reason: str | None) -> None:
        trial = self.trial
        assert trial is not None
        self.trial = None
        trial.end_t_ns = min(trial.end_t_ns, end_t_ns)
        trial.video.close()
        notes = [reason] if reason else []
        if trial.video.error:  # the data stands; the trial must say its video does not
            notes.append(f"video failed: {trial.video.error}")
        if trial.video.n_left_out:
            notes.append(f"{trial.video.n_left_out} frames left out of the video: the encoder "
                         f"fell {video.MAX_QUEUED_BYTES >> 20} MiB of frames behind the camera "
                         "(their keypoints and points are stored)")
        if trial.n_undetected:
            notes.append(f"{trial.n_undetected} frames stored without detection: the detector "
                         f"fell more than {MAX_BACKLOG_S:g} s behind the camera")
        metrics: dict[str, float | None] = {}
        if status == "complete":
            try:
                metrics = trial_metrics(trial.t_ns, trial.points, trial.info.go_t_ns,
                                        self.config.kinematics)
            except Exception as exc:  # noqa: BLE001 - frames and video stand without metrics
                failure = f"metrics failed: {type(exc).__name__}: {exc}"
                log.error("trial %d: %s", trial.info.index, failure)
                notes.append(failure)
        health = self._source_health()
        self.writer.run(lambda db: st.finish_trial(
            db, trial_id=trial.info.id, status=status, end_t_ns=trial.end_t_ns,
            n_frames=trial.n_frames, n_dropped=trial.n_dropped, metrics=metrics,
            end_reason="; ".join(notes) or None, source_health=health))
        trial.info.status, trial.info.end_t_ns = status, trial.end_t_ns
        self._last_finished = trial
        self.results.append(TrialResult(trial.info.index, trial.info.id, status, metrics,
                                        trial.n_frames, trial.n_dropped))
        log.info("trial %d %s: %d frames, %d dropped", trial.info.index, status, trial.n_frames,
                 trial.n_dropped)
        self.host.call_each("trial_finished", trial=trial.info, metrics=metrics)

    # -- teardown ----------------------------------------------------------------------------

    def _source_health(self) -> dict[str, Any] | None:
        """The source's own health (cumulative since it opened), when it reports one."""
        return source_health.report(self.source, "health")

    def _shutdown(self, failure: str | None) -> None:
        self.stop_requested.set()
        if self.trial is not None:
            self._finish("aborted", time.monotonic_ns(),
                         f"recorder failed: {failure}" if failure else "recorder failed")
        if self._next_go is not None:
            _drop_go(self._next_go, "the recording stopped first")
        if self._capture_thread is not None:
            self._capture_thread.join(timeout=5)
        for dev in self._triggers + self._trackers:
            try:
                dev.close()
            except Exception as exc:  # noqa: BLE001
                log.warning("closing %s failed: %s", type(dev).__name__, exc)
        source = getattr(self, "source", None)
        if source is not None:
            try:
                source.close()
            except Exception as exc:  # noqa: BLE001
                log.warning("closing the source failed: %s", exc)
        if hasattr(self, "session"):
            # Samples, pairs and events still in the inbox belong to the session: keep them
            # (a GO among them starts nothing now, but it was given).
            while True:
                try:
                    item = self.inbox.get_nowait()
                except queue.Empty:
                    break
                if item[0] in ("sample", "pair"):
                    self._handle(item)
                elif item[0] == "event":
                    self._store_event(item[1])
            self.writer.run(lambda db: st.end_session(db, session_id=self.session.id,
                                                      t_ns=time.monotonic_ns()))
            self.host.call_each("session_finished", session=self.session)
        if self._late_samples:
            log.info("%d tracker samples arrived after their trial ended", self._late_samples)
        self.writer.close()

    def _tick(self) -> None:
        """Feed the watchdog, unless the capture thread is stuck inside the source (or died
        other than by the source's end or a stop)."""
        if (self._capture_finished
                or time.monotonic_ns() - self._capture_beat_ns <= int(CAPTURE_HUNG_S * 1e9)):
            self._on_tick()
        else:
            self._warn_once("capture hung", f"the source has not returned for {CAPTURE_HUNG_S:g} "
                            "s; the watchdog is no longer fed")


    def _warn_once(self, key: str, message: str) -> None:
        if key not in self._log_once:
            self._log_once.add(key)
            log.warning(message)


class RecorderError(Exception):
    """Recording cannot go on (e.g. the database cannot be written); committed data is safe."""



def _hold_recorder_lock(store_path: Path) -> TextIO:
    """The open lock file that makes this the one recorder of `store_path`, released when it
    is closed or the process dies. A second recorder would take the first one's live trial
    for a dead one's and mark it incomplete."""
    path = store_path.with_name(store_path.name + ".recorder.lock")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fh = open(path, "a+", encoding="ascii")
    except OSError as exc:
        raise RecorderError(f"{path}: cannot create the recorder lock: {exc}") from None
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.seek(0)
        owner = fh.read().strip() or "unknown"
        fh.close()
        raise RecorderError(f"{store_path}: another recorder (pid {owner}) is recording into "
                            "this database; stop it first") from None
    fh.seek(0)
    fh.truncate()
    fh.write(f"{os.getpid()}\n")
    fh.flush()
    return fh

def _drop_go(go: Event, why: str) -> None:
    log.warning("GO at t_ns=%d starts no trial (%s); stored as an event", go.t_ns, why)


def _start_or_fail(what: str, start: Callable[[], None]) -> None:
    """A device that cannot start is a runtime failure (exit 1), not a config error."""
    try:
        start()
    except (PluginError, OSError, DeviceLost) as exc:
        raise RecorderError(f"{what} cannot start: {exc}") from None


def trial_metrics(t_ns: list[int], points: dict[str, list[list[float]]], go_t_ns: int,
                  params: kin.KinematicsParams) -> dict[str, float | None]:
    """Metrics of one trial from its per-frame clinical points; time origin is GO."""
    if len(t_ns) < 4:
        return {}
    t_s = (np.asarray(t_ns, dtype=np.int64) - go_t_ns) / 1e9
    k = kin.compute(t_s, np.asarray(points["thumb_tip"]), np.asarray(points["index_tip"]),
                    np.asarray(points["wrist"]), params)
    return kin.trial_metrics(k, 0.0, params)


def _sample_row(trial_id: int, s: TrackerSample) -> dict[str, Any]:
    # named as keypoints are (an `index_finger_tip` sensor is the clinical `index_tip`)
    return {"trial_id": trial_id, "sensor": canonical_name(s.sensor), "t_ns": s.t_ns,
            "frame": s.frame,
            "x_mm": s.x_mm, "y_mm": s.y_mm, "z_mm": s.z_mm, "qw": s.qw, "qx": s.qx,
            "qy": s.qy, "qz": s.qz, "quality": s.quality, "flags": s.flags}
