"""Source "synthetic": the marker-glove scene of `hil_mocks.synthetic_scene` as a camera.

It behaves like a camera on the host clock so the recorder, the demo and the benchmarks run
the same code path as with a webcam: frames are due at `start_ns + k/fps`, a frame is
rendered before it is due and stamped with its arrival on the host clock, which is its due
time, whether the reader was already waiting (and woke up a little late: a thread's wake-up
latency under load is not the camera's) or came late and found it in the queue. A camera's
host stamp is its arrival, not the moment someone reads it; stamping reads would fake speeds. A reader that falls behind by more than the queue
loses frames (gaps in `seq`) as it would with a real driver's small buffer queue. Scene time 0
is `start_ns`, so a trigger emulator given the same `start_ns` cues GO exactly at
`go_times_ns()`.
"""

from __future__ import annotations

import math
import time
from typing import Any

from edge_agent.hookspecs import hookimpl
from edge_agent.plugins import Option
from edge_agent.source_health import ArrivalMeter
from edge_agent.types import ClockPair, Frame, PluginContext, PluginError, SourceEnded, SourceHealth
from hil_mocks.synthetic_scene import Scenario

#: Frames a real driver keeps queued; a reader later than this loses the oldest.
QUEUE_FRAMES = 4

OPTIONS = {
    "fps": Option((int, float), 60, "frame rate (frames per second)"),
    "width": Option(int, 640, "image width (px)"),
    "height": Option(int, 480, "image height (px)"),
    "trials": Option(int, 5, "number of reach-to-grasp trials"),
    "period_s": Option((int, float), 8.0, "time between GO cues (s)"),
    "first_go_s": Option((int, float), 1.5, "scene time of the first GO (s)"),
    "seed": Option(int, 0, "seed of the per-trial variation and the sensor noise"),
    "realtime": Option(bool, True, "pace frames on the host clock (false: as fast as possible)"),
    "start_ns": Option(int, 0, "host monotonic ns of scene t=0 (0: the moment open() is called)"),
}


class SyntheticSource:
    def __init__(self, options: dict[str, Any], ctx: PluginContext) -> None:
        fps, width, height = float(options["fps"]), options["width"], options["height"]
        if not 0 < fps <= 1000:
            raise PluginError(f"synthetic: fps must be in (0, 1000], got {fps}")
        if not (16 <= width <= 7680 and 16 <= height <= 4320):
            raise PluginError(f"synthetic: image size {width}x{height} is out of range")
        if options["start_ns"] < 0:
            raise PluginError("synthetic: start_ns must not be negative")
        try:
            self.scenario = Scenario(n_trials=options["trials"], period_s=float(options["period_s"]),
                                     first_go_s=float(options["first_go_s"]), seed=options["seed"])
        except ValueError as exc:
            raise PluginError(f"synthetic: {exc}") from None
        self.fps, self.width, self.height = fps, width, height
        self.realtime = bool(options["realtime"])
        self._start_option = int(options["start_ns"])
        self._ctx = ctx
        self.start_ns: int | None = self._start_option or None
        self._n_total = math.ceil(self.scenario.end_s * fps - 1e-9)  # frames k with k/fps < end
        self._next = 0
        self._ready: tuple[int, Frame] | None = None
        self._n_frames = self._n_dropped = 0
        self._arrivals = ArrivalMeter()

    # -- the Source protocol -----------------------------------------------------------------

    def open(self) -> None:
        """Scene t=0 is now (or `start_ns`); the first frame is rendered here, building the
        renderer's caches, so that it is not late."""
        self._next, self._ready = 0, None
        self._arrivals.restart()
        if self.realtime:
            self._ready = (self._take_next(), self._render(0))
        self.start_ns = self._start_option or time.monotonic_ns()

    def read(self, timeout_s: float) -> Frame | None:
        if self.start_ns is None:
            raise PluginError("synthetic: read() before open()")
        if not self.realtime:
            k = self._take_next()
            return self._hand_out(self._render(k), self._due_ns(k))
        due_now = int((time.monotonic_ns() - self.start_ns) * self.fps // 1_000_000_000)
        oldest_kept = min(due_now - QUEUE_FRAMES + 1, self._n_total)
        if oldest_kept > self._next:  # the reader fell behind the queue: the oldest are lost
            self._n_dropped += oldest_kept - self._next
            self._next, self._ready = oldest_kept, None
        if self._ready is None:
            k = self._take_next()
            self._ready = (k, self._render(k))
        k, frame = self._ready
        wait_ns = self._due_ns(k) - time.monotonic_ns()
        if wait_ns > timeout_s * 1e9:
            time.sleep(max(timeout_s, 0.0))
            return None
        self._ready = None
        if wait_ns > 0:
            time.sleep(wait_ns / 1e9)
        return self._hand_out(frame, self._due_ns(k))

    def close(self) -> None:
        self._ready = None

    # -- what the recorder and the demo use --------------------------------------------------

    def go_times_ns(self) -> list[int]:
        """Host monotonic ns of each GO cue of the scene."""
        if self.start_ns is None:
            raise PluginError("synthetic: go times are known once start_ns is set or open() ran")
        return [self.start_ns + int(round(g * 1e9)) for g in self.scenario.go_times_s]

    def health(self) -> SourceHealth:
        return self._arrivals.health(self._n_frames, self._n_dropped)

    def info(self) -> dict[str, Any]:
        return {"plugin": "synthetic", "width": self.width, "height": self.height, "fps": self.fps,
                "trials": self.scenario.n_trials, "period_s": self.scenario.period_s,
                "first_go_s": self.scenario.first_go_s, "seed": self.scenario.seed,
                "realtime": self.realtime, "start_ns": self.start_ns,
                "ball_diameter_mm": self.scenario.ball_diameter_mm,
                "green_spacing_mm": self.scenario.green_spacing_mm}

    # -- internals ---------------------------------------------------------------------------

    def _due_ns(self, k: int) -> int:
        return self.start_ns + int(round(k * 1e9 / self.fps))

    def _take_next(self) -> int:
        if self._next >= self._n_total:
            raise SourceEnded(f"synthetic scene ended after {self._n_total} frames")
        self._next += 1
        return self._next - 1

    def _render(self, k: int) -> Frame:
        t_scene = k / self.fps
        image = self.scenario.render(t_scene, self.width, self.height)
        return Frame(image=image, t_ns=0, seq=k, device_t_ns=int(round(k * 1e9 / self.fps)),
                     truth=self.scenario.frame_truth(t_scene))

    def _hand_out(self, frame: Frame, t_ns: int) -> Frame:
        frame.t_ns = t_ns
        self._arrivals.arrived(t_ns)
        self._n_frames += 1
        if frame.seq % max(1, int(round(self.fps))) == 0:  # one raw pair a second is plenty
            self._ctx.emit_clock_pair(ClockPair(clock="synthetic", device_t=float(frame.device_t_ns),
                                                host_t_ns=t_ns))
        return frame


@hookimpl
def register_sources(register) -> None:
    register("synthetic", SyntheticSource, options=OPTIONS,
             summary="rendered marker-glove reach-to-grasp scene with ground truth")
