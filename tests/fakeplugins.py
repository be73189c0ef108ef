"""Deterministic test plugins: a scripted source whose truth is carried on each frame and a
pass-through detector/estimator, so recorder tests check the state machine and the store,
not vision. Registered on a test PluginHost exactly like a third-party plugin."""

from __future__ import annotations

import time

import numpy as np

from edge_agent.hookspecs import hookimpl
from edge_agent.plugins import Option
from edge_agent.source_health import ArrivalMeter
from edge_agent.types import (DeviceLost, Event, Frame, Keypoint2D, Keypoints2D, PluginError,
                              Point3D, Points3D, SourceEnded, TrackerSample)


def min_jerk(t, t0, duration, distance):
    """Position along a minimum-jerk reach of `distance` mm starting at t0."""
    tau = np.clip((np.asarray(t, dtype=float) - t0) / duration, 0.0, 1.0)
    return distance * (10 * tau**3 - 15 * tau**4 + 6 * tau**5)


class ScriptedHand:
    """Wrist moves 300 mm in 1.0 s starting `reaction_s` after each GO; aperture opens to
    80 mm at 70% of the reach and closes to 60 mm."""

    def __init__(self, go_s, reaction_s=0.3, duration_s=1.0, distance_mm=300.0):
        self.go_s, self.reaction_s, self.duration_s, self.distance_mm = go_s, reaction_s, duration_s, distance_mm

    def points(self, t_s):
        x = sum(min_jerk(t_s, g + self.reaction_s, self.duration_s, self.distance_mm)
                - min_jerk(t_s, g + 1.8, self.duration_s, self.distance_mm) for g in self.go_s)
        wrist = np.array([x, 0.0, 500.0])
        tau = 0.0
        for g in self.go_s:
            r = (t_s - g - self.reaction_s) / self.duration_s
            if 0 <= r <= 1.0:
                tau = r
        ap = 20.0 + 60.0 * np.sin(np.pi * min(tau / 0.7, 1.0) / 2) if tau <= 0.7 else \
            80.0 - 20.0 * (tau - 0.7) / 0.3
        thumb = wrist + np.array([80.0, -ap / 2, 0.0])
        index = wrist + np.array([80.0, ap / 2, 0.0])
        return {"thumb_tip": thumb, "index_tip": index, "wrist": wrist}


class ScriptedSource:
    """Frames at `fps` on the host clock from `start_ns`; `drop_seqs` are skipped; from frame
    `stall_after_frames` on (when set) nothing more arrives, as from a camera that hung, and
    the first read there takes `hang_s` (a driver stuck in a call) instead of its timeout;
    `fail_open` makes `open` fail (a camera not plugged in)."""

    def __init__(self, options, ctx):
        self.fps = options["fps"]
        self.n_frames = options["n_frames"]
        self.start_ns = options["start_ns"] or time.monotonic_ns()
        self.drop = set(options["drop_seqs"])
        self.hand = ScriptedHand([g for g in options["go_s"]])
        self.realtime = options["realtime"]
        self.stall_after = options["stall_after_frames"]
        self.hang_s = options["hang_s"]
        self.fail_open = options["fail_open"]
        self.k = 0
        self.opened = 0
        self.opened_ns = self.first_read_ns = 0
        self._arrivals = ArrivalMeter()

    def open(self):
        if self.fail_open:
            raise DeviceLost("no camera at /dev/video9")
        self.opened += 1
        self.opened_ns = time.monotonic_ns()

    def read(self, timeout_s):
        self.first_read_ns = self.first_read_ns or time.monotonic_ns()
        if self.stall_after and self.k >= self.stall_after:
            time.sleep(self.hang_s or timeout_s)
            self.hang_s = 0.0
            return None
        while self.k in self.drop:
            self.k += 1
        if self.k >= self.n_frames:
            raise SourceEnded()
        t_ns = self.start_ns + int(self.k * 1e9 / self.fps)
        if self.realtime:
            wait = (t_ns - time.monotonic_ns()) / 1e9
            if wait > timeout_s:
                time.sleep(timeout_s)
                return None
            if wait > 0:
                time.sleep(wait)
        t_s = (t_ns - self.start_ns) / 1e9
        img = np.zeros((48, 64, 3), np.uint8)
        f = Frame(img, t_ns, self.k, device_t_ns=t_ns - self.start_ns,
                  truth={"points_mm": self.hand.points(t_s)})
        self._arrivals.arrived(t_ns)
        self.k += 1
        return f

    def close(self):
        pass

    def health(self):
        dropped = sum(1 for d in self.drop if d < self.k)
        return self._arrivals.health(self.k - dropped, dropped)


class TruthDetector:
    """Reports the scripted points (and the right hand); fails from frame `fail_after` + 1 on,
    with a PluginError or, as a careless third-party plugin would, a ValueError; takes
    `delay_s` per frame (a detector slower than the camera); `float32` hands over numpy
    scalars, as an ONNX model's outputs are."""

    def __init__(self, fail_after=0, delay_s=0.0, fail_with="plugin", float32=False):
        self.fail_after, self.delay_s, self.n = fail_after, delay_s, 0
        self.fail_with, self.number = fail_with, np.float32 if float32 else float

    def detect(self, frame):
        self.n += 1
        time.sleep(self.delay_s)
        if self.fail_after and self.n > self.fail_after:
            if self.fail_with == "value":
                raise ValueError("operands could not be broadcast")
            raise PluginError("truth: scripted detector failure")
        pts = {n: Keypoint2D(n, self.number(p[0]), self.number(p[1]), self.number(1.0))
               for n, p in frame.truth["points_mm"].items()}
        return Keypoints2D(frame.t_ns, frame.seq, pts, hand="right", hand_score=1.0)


class TruthEstimator:
    def estimate(self, kps, frame):
        return Points3D(frame.t_ns, frame.seq, {
            n: Point3D(n, *map(float, p)) for n, p in frame.truth["points_mm"].items()})


class ScriptedTracker:
    """Emits wrist samples at 100 Hz from the scripted hand while started."""

    def __init__(self, options, ctx):
        self.ctx, self.options = ctx, options
        self.hand = ScriptedHand(options["go_s"])
        import threading
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self):
        self._thread.start()

    def _run(self):
        start = self.options["start_ns"]
        k = 0
        while not self._stop.is_set():
            t_ns = start + k * 10_000_000
            if t_ns > time.monotonic_ns():
                time.sleep(0.002)
                continue
            p = self.hand.points((t_ns - start) / 1e9)["wrist"]
            self.ctx.emit_sample(TrackerSample("wrist", t_ns, k, *map(float, p)))
            k += 1

    def close(self):
        self._stop.set()
        self._thread.join()


class FaultyTrigger:
    """Emits a device error `fault_after_s` after start (an unplugged trigger box)."""

    def __init__(self, options, ctx):
        self.ctx, self.options = ctx, options
        self.timer = None

    def start(self):
        import threading
        self.timer = threading.Timer(self.options["fault_after_s"], lambda: self.ctx.emit_event(
            Event("error", time.monotonic_ns(), source="faulty:/dev/null", detail="/dev/null: gone")))
        self.timer.start()

    def close(self):
        self.timer.cancel()


@hookimpl
def register_sources(register):
    register("scripted", ScriptedSource, options={
        "fps": Option(float, 100.0), "n_frames": Option(int, 1000), "start_ns": Option(int, 0),
        "drop_seqs": Option(list, []), "go_s": Option(list, []), "realtime": Option(bool, True),
        "stall_after_frames": Option(int, 0), "hang_s": Option(float, 0.0),
        "fail_open": Option(bool, False)})


@hookimpl
def register_detectors(register):
    register("truth", lambda o, c: TruthDetector(o["fail_after_frames"], o["delay_s"],
                                                 o["fail_with"], o["float32"]),
             provides={"markers", "landmarks21"},
             options={"mode": Option(str, "exact", choices=("exact", "rough")),
                      "fail_after_frames": Option(int, 0), "delay_s": Option(float, 0.0),
                      "fail_with": Option(str, "plugin", choices=("plugin", "value")),
                      "float32": Option(bool, False)})


@hookimpl
def register_estimators(register):
    register("truth", lambda o, c: TruthEstimator(), requires={"markers"})
    register("needs-world", lambda o, c: TruthEstimator(), requires={"world_landmarks"})


@hookimpl
def register_trackers(register):
    register("scripted-em", ScriptedTracker, options={"start_ns": Option(int, 0),
                                                      "go_s": Option(list, [])})


@hookimpl
def register_triggers(register):
    register("faulty", FaultyTrigger, options={"fault_after_s": Option(float, 1.0)})
