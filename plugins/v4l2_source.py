"""The `v4l2` source: a UVC webcam through OpenCV's V4L2 backend.

The camera is read by a capture thread that stamps `time.monotonic_ns()` right after `grab()`
and takes the driver's buffer timestamp (`CAP_PROP_POS_MSEC`: the dequeued `v4l2_buffer`'s
timestamp, CLOCK_MONOTONIC for UVC), so a slow reader never delays the stamp. OpenCV's V4L2
backend does not expose the driver's buffer sequence number (`v4l2_buffer.sequence`; no
property returns it), so drops are found from timestamp gaps: a gap of more than 1.5 frame
periods means `round(gap / period) − 1` frames were lost, and the synthesized `seq` skips by as
many, so the recorder's per-trial seq-gap count sees them too.

The period is the one the camera delivers, not the negotiated one: with auto-exposure priority
(`exposure_dynamic_framerate`) a UVC camera negotiated at 60 fps runs at 30 in dim light, and
judging its gaps by 1/60 s would count every frame as a drop. Timestamps alone cannot tell a
lower rate from a steady loss of every other frame; a rate that holds for half of
`RATE_WINDOW_INTERVALS` is taken as the rate.

All device access goes through a `CaptureBackend` (OpenCV V4L2, a video file, or the scenario
fake of `hil_mocks.fake_oak`), so everything above it is tested without a camera; no fake
/dev/video can exist on the build machines (no V4L2 in their kernels).
"""

from __future__ import annotations

import collections
import glob
import logging
import os
import re
import statistics
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Protocol

import numpy as np

from edge_agent.hookspecs import hookimpl
from edge_agent.deadline import OpenTimeout, open_within
from edge_agent.plugins import Option
from edge_agent.source_health import ArrivalMeter
from edge_agent.types import (ClockPair, DeviceLost, Frame, PluginContext, PluginError,
                              SourceEnded, SourceHealth)

log = logging.getLogger(__name__)

#: Where device nodes live; tests point it at a temporary tree.
DEV_DIR = "/dev"
#: A gap longer than this many frame periods means frames were lost.
DROP_GAP_PERIODS = 1.5
#: Recent frame intervals whose median says which rate the camera runs at. A slower rate is
#: followed once it fills half of them, so each slow-down costs `RATE_WINDOW_INTERVALS // 2`
#: false drops.
RATE_WINDOW_INTERVALS = 7
#: Recent frame intervals whose one-frame members at that rate are averaged into the period:
#: enough of them that timestamp jitter cannot miscount a gap of tens of frames.
PERIOD_WINDOW_INTERVALS = 30
#: A buffer timestamp counts as CLOCK_MONOTONIC when it is at most this far before the read…
BUFFER_CLOCK_MAX_AGE_NS = 1_000_000_000
#: …and not after it by more than this (POS_MSEC is rounded to the microsecond).
BUFFER_CLOCK_SLACK_NS = 1_000_000
#: Consecutive failed grabs, with the device node still present, that mean the camera is gone.
MAX_GRAB_FAILURES = 3

OPTIONS = {
    "device": Option(str, "auto", "/dev/v4l/by-id/... (stable across replugging), /dev/videoN, "
                                  "or 'auto': the first capture device by id"),
    "fourcc": Option(str, "MJPG", "pixel format requested from the camera"),
    "width": Option(int, 1280, "frame width (px)"),
    "height": Option(int, 720, "frame height (px)"),
    "fps": Option(float, 60.0, "frame rate requested"),
    "buffers": Option(int, 2, "driver buffers, 1-10: fewer means less latency"),
    "queue_size": Option(int, 8, "frames held for the reader; when full the oldest is dropped "
                                 "and counted"),
    "open_timeout_s": Option(float, 10.0, "give up opening the device after this long"),
    "emulate": Option(str, "", "'fake': an emulated webcam streaming at the configured size "
                               "and rate instead of a device", choices=("", "fake")),
}


@dataclass(frozen=True)
class CaptureConfig:
    """What the source asks the camera for."""

    device: str  # as resolved: /dev/videoN (the by-id link's target) or a file path
    fourcc: str
    width: int
    height: int
    fps: float
    buffers: int


@dataclass(frozen=True)
class Negotiated:
    """What the camera actually runs at, read back after opening."""

    fourcc: str
    width: int
    height: int
    fps: float
    buffers: int | None  # None when the backend cannot tell


@dataclass(frozen=True)
class Capture:
    """One grabbed frame: host stamp taken right after the grab, plus the driver's stamp."""

    image: np.ndarray
    t_host_ns: int
    t_buf_ns: int | None  # driver buffer timestamp; None when there is none


class CaptureBackend(Protocol):
    """The device seam. `read` blocks for at most about a frame period or the driver's timeout."""

    name: str

    def open(self, cfg: CaptureConfig) -> Negotiated: ...  # PluginError when it cannot
    def read(self) -> Capture | None: ...  # None: nothing this time; DeviceLost / SourceEnded
    def close(self) -> None: ...


def fourcc_str(code: float) -> str:
    value = int(code)
    return "".join(chr((value >> (8 * i)) & 0xFF) for i in range(4)).rstrip("\x00")


def negotiated_by(cap: Any, buffers: int | None) -> Negotiated:
    """What an opened `cv2.VideoCapture` reports it delivers."""
    import cv2

    return Negotiated(fourcc=fourcc_str(cap.get(cv2.CAP_PROP_FOURCC)),
                      width=int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
                      height=int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
                      fps=float(cap.get(cv2.CAP_PROP_FPS)), buffers=buffers)


class OpenCVV4L2Backend:
    """`cv2.VideoCapture(device, CAP_V4L2, params)`: settings at open time, one stream reset."""

    name = "opencv-v4l2"

    def __init__(self) -> None:
        self.cap: Any = None
        self.path = ""
        self._failures = 0

    def open(self, cfg: CaptureConfig) -> Negotiated:
        import cv2

        self.path = cfg.device
        params = [cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*cfg.fourcc),
                  cv2.CAP_PROP_FRAME_WIDTH, cfg.width, cv2.CAP_PROP_FRAME_HEIGHT, cfg.height,
                  cv2.CAP_PROP_FPS, int(round(cfg.fps)), cv2.CAP_PROP_BUFFERSIZE, cfg.buffers]
        cap = cv2.VideoCapture(cfg.device, cv2.CAP_V4L2, params)
        match = re.fullmatch(r"/dev/video(\d+)", cfg.device)
        if not cap.isOpened() and match:
            # Some OpenCV builds open V4L2 only by index ("can't be used to capture by name").
            cap = cv2.VideoCapture(int(match.group(1)), cv2.CAP_V4L2, params)
        if not cap.isOpened():
            hint = ""
            if not os.access(cfg.device, os.R_OK | os.W_OK):
                hint = " (no read/write permission: add the user to group 'video', see " \
                       "deploy/udev/99-edge-agent.rules)"
            raise PluginError(f"v4l2: cannot open {cfg.device}{hint}")
        self.cap = cap
        self._failures = 0
        buffers = cap.get(cv2.CAP_PROP_BUFFERSIZE)
        return negotiated_by(cap, buffers=int(buffers) if buffers > 0 else None)

    def read(self) -> Capture | None:
        import cv2

        ok = self.cap.grab()
        t_host_ns = time.monotonic_ns()
        if not ok:
            self._failures += 1
            if not os.path.exists(self.path):
                raise DeviceLost(f"v4l2: {self.path} disappeared (unplugged?)")
            if self._failures >= MAX_GRAB_FAILURES:
                raise DeviceLost(f"v4l2: {self.path}: {self._failures} grabs in a row failed")
            return None
        self._failures = 0
        t_buf_ms = self.cap.get(cv2.CAP_PROP_POS_MSEC)
        ok, image = self.cap.retrieve()
        if not ok or image is None:
            return None
        return Capture(image=image, t_host_ns=t_host_ns,
                       t_buf_ns=int(round(t_buf_ms * 1e6)) if t_buf_ms > 0 else None)

    def close(self) -> None:
        if self.cap is not None:
            self.cap.release()
            self.cap = None


class FileBackend:
    """A video file through FFMPEG: the real OpenCV decode path, for logic tests.

    A file has no driver clock. With a `scenario` its frames take the scenario's timestamps
    (host arrival and buffer time) in order, so gap and clock handling can be tested exactly;
    without one the host stamp is the read time and there is no buffer stamp.
    """

    name = "file"

    def __init__(self, path: str | Path, scenario: Any = None) -> None:
        self.path = str(path)
        self.scenario = scenario
        self.cap: Any = None
        self._stamps: Any = None

    def open(self, cfg: CaptureConfig) -> Negotiated:
        import cv2

        cap = cv2.VideoCapture(self.path, cv2.CAP_FFMPEG)
        if not cap.isOpened():
            raise PluginError(f"v4l2: cannot open video file {self.path}")
        self.cap = cap
        self._stamps = iter(self.scenario.frames(0)) if self.scenario is not None else None
        return negotiated_by(cap, buffers=None)

    def read(self) -> Capture | None:
        ok, image = self.cap.read()
        t_host_ns = time.monotonic_ns()
        if not ok:
            raise SourceEnded(f"{self.path}: end of file")
        if self._stamps is None:
            return Capture(image=image, t_host_ns=t_host_ns, t_buf_ns=None)
        stamp = next(self._stamps, None)
        if stamp is None:
            raise SourceEnded(f"{self.path}: scenario has no more timestamps")
        return Capture(image=image, t_host_ns=stamp.arrival_t_ns, t_buf_ns=stamp.t_ns)

    def close(self) -> None:
        if self.cap is not None:
            self.cap.release()
            self.cap = None


class FakeBackend:
    """An emulated webcam following a `hil_mocks.fake_oak` scenario, reconnects included.

    It reports the scenario's size and rate as negotiated, whatever was asked, which is how a
    driver clamps; buffer timestamps are the scenario's capture times (CLOCK_MONOTONIC-like),
    host stamps its arrival times.
    """

    name = "fake"

    def __init__(self, device: Any) -> None:
        self.device = device  # hil_mocks.fake_oak.ScenarioDevice, shared by every open
        self._frames: Any = None
        self._conn: Any = None
        self._pacer: Any = None
        self._stop = threading.Event()

    def open(self, cfg: CaptureConfig) -> Negotiated:
        from hil_mocks.fake_oak import NoDevice, Pacer

        try:
            self._conn = self.device.connect()
        except NoDevice:
            raise PluginError(f"v4l2: {cfg.device} does not exist (emulated camera unplugged)") \
                from None
        sc = self.device.scenario
        self._frames = self._conn.frames
        self._stop.clear()
        self._pacer = Pacer(sc, self._stop)
        return Negotiated(fourcc=cfg.fourcc, width=sc.width, height=sc.height, fps=sc.fps,
                          buffers=cfg.buffers)

    def read(self) -> Capture | None:
        frame = next(self._frames, None)
        if frame is None:
            end = self._conn.segment.end
            if end == "disconnect":
                raise DeviceLost("v4l2: emulated camera unplugged")
            if end == "eof":
                raise SourceEnded("emulated camera: end of scenario")
            self._frames = iter(())
            self._stop.wait(0.05)  # idle: a camera that stopped sending
            return None
        if not self._pacer.wait(frame):
            return None
        return Capture(image=self.device.image(frame), t_host_ns=frame.arrival_t_ns,
                       t_buf_ns=frame.t_ns)

    def close(self) -> None:
        self._stop.set()


# -- device paths ------------------------------------------------------------------------------


def _by_id_dir() -> str:
    return os.path.join(DEV_DIR, "v4l", "by-id")


def _video_nodes() -> list[str]:
    return sorted(glob.glob(os.path.join(DEV_DIR, "video*")), key=lambda p: (len(p), p))


def by_id_links() -> dict[str, str]:
    """{/dev/v4l/by-id/<link>: /dev/videoN}: the names that survive replugging."""
    return {link: os.path.realpath(link) for link in sorted(glob.glob(os.path.join(_by_id_dir(), "*")))}


def existing_devices() -> list[str]:
    """Every V4L2 node present, by-id names first, for error messages."""
    links = by_id_links()
    named = [f"{link} -> {target}" for link, target in links.items()]
    targets = set(links.values())
    return named + [n for n in _video_nodes() if os.path.realpath(n) not in targets]


def resolve_device(device: str) -> tuple[str, str | None]:
    """(node to open, its by-id name) for a configured device, or a PluginError listing cameras."""
    if device == "auto":
        links = by_id_links()
        capture = [link for link in links if link.endswith("-video-index0")] or list(links)
        if capture:
            return links[capture[0]], capture[0]
        nodes = _video_nodes()
        if nodes:
            return nodes[0], None
        raise PluginError("v4l2: no camera found: there is no /dev/video* device "
                          "(is the webcam plugged in and the uvcvideo driver loaded?)")
    if device.isdigit():
        device = os.path.join(DEV_DIR, f"video{device}")
    if not os.path.exists(device):
        found = existing_devices()
        raise PluginError(f"v4l2: {device} does not exist; cameras present: "
                          f"{', '.join(found) if found else 'none'}")
    real = os.path.realpath(device)
    if os.path.dirname(os.path.abspath(device)) == _by_id_dir():
        return real, device
    alias = next((link for link, target in by_id_links().items() if target == real), None)
    if alias:
        log.info("v4l2: %s is also %s, which survives replugging", device, alias)
    return real, alias


# -- the source --------------------------------------------------------------------------------


class V4L2Source:
    """Frames from a capture backend, host-stamped, with drops found from timestamp gaps."""

    def __init__(self, options: dict[str, Any], ctx: PluginContext,
                 backend_factory: Callable[[], CaptureBackend], *,
                 resolve: Callable[[str], tuple[str, str | None]] = resolve_device,
                 blocking: bool = False) -> None:
        """`blocking` makes a full hand-off queue hold the capture thread instead of dropping
        the oldest frame; only emulations that are not paced in real time want that."""
        self.opts = options
        self.ctx = ctx
        self._factory = backend_factory
        self._resolve = resolve
        self._blocking = blocking
        self._cond = threading.Condition()
        self._queue: collections.deque[Frame] = collections.deque()
        self._end: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._seq = -1
        self._period_ns = 1e9 / options["fps"]
        self.n_frames = 0
        self.n_dropped_device = 0
        self.n_dropped_host = 0
        self.n_bad_buffer_stamps = 0
        self._arrivals = ArrivalMeter()
        self._info: dict[str, Any] = {}
        self._buffer_clock = "unknown"

    # -- lifecycle -----------------------------------------------------------------------------

    def open(self) -> None:
        self.close()
        path, by_id = self._resolve(self.opts["device"])
        cfg = CaptureConfig(device=path, fourcc=self.opts["fourcc"], width=self.opts["width"],
                            height=self.opts["height"], fps=self.opts["fps"],
                            buffers=self.opts["buffers"])
        backend = self._factory()
        negotiated = self._open_within_deadline(backend, cfg)
        clamped = _clamped(cfg, negotiated)
        for key, change in clamped.items():
            log.warning("v4l2 %s: asked for %s=%s, the camera runs %s", path, key,
                        change["requested"], change["actual"])
        self._nominal_period_ns = 1e9 / (negotiated.fps if negotiated.fps > 0 else cfg.fps)
        self._period_ns = self._nominal_period_ns
        self._intervals_ns = collections.deque([self._nominal_period_ns],
                                               maxlen=PERIOD_WINDOW_INTERVALS)
        self._prev_host_ns: int | None = None
        self._prev_buf_ns: int | None = None
        self._arrivals.restart()
        self._end = None
        self._queue.clear()
        self._info = {
            "plugin": "v4l2", "device": self.opts["device"], "path": path, "by_id": by_id,
            "backend": backend.name,
            "requested": {k: v for k, v in asdict(cfg).items() if k != "device"},
            "negotiated": asdict(negotiated), "clamped": clamped,
        }
        self._label = by_id or path
        self._stop.clear()
        self._thread = threading.Thread(target=self._capture, args=(backend,),
                                        name=f"v4l2:{path}", daemon=True)
        self._thread.start()

    def _open_within_deadline(self, backend: CaptureBackend, cfg: CaptureConfig) -> Negotiated:
        try:
            return open_within(lambda: backend.open(cfg), self.opts["open_timeout_s"],
                               release=backend.close, name="v4l2-open")
        except OpenTimeout:
            raise PluginError(f"v4l2: {cfg.device} did not open within "
                              f"{self.opts['open_timeout_s']:g} s") from None
        except PluginError:
            raise
        except Exception as exc:  # noqa: BLE001 - whatever the backend raised, said once
            raise PluginError(f"v4l2: cannot open {cfg.device}: {exc}") from None

    def close(self) -> None:
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        thread.join(timeout=2.0)
        if thread.is_alive():
            log.warning("v4l2: capture thread of %s is stuck in the driver; abandoning it",
                        self._info.get("path"))

    # -- capture thread ------------------------------------------------------------------------

    def _capture(self, backend: CaptureBackend) -> None:
        end: BaseException | None = None
        try:
            while not self._stop.is_set():
                cap = backend.read()
                if cap is not None:
                    self._hand_off(self._stamp(cap))
        except (DeviceLost, SourceEnded) as exc:
            end = exc
        except Exception as exc:  # noqa: BLE001 - any driver fault ends this connection
            end = DeviceLost(f"v4l2 {self._label}: capture failed: {exc}")
        finally:
            try:
                backend.close()
            finally:
                with self._cond:
                    self._end = end
                    self._cond.notify_all()

    def _stamp(self, cap: Capture) -> Frame:
        """Validate the buffer clock, count the frames a gap hides, and number the frame."""
        buf_ok = (cap.t_buf_ns is not None
                  and cap.t_host_ns - BUFFER_CLOCK_MAX_AGE_NS <= cap.t_buf_ns
                  <= cap.t_host_ns + BUFFER_CLOCK_SLACK_NS
                  and (self._prev_buf_ns is None or cap.t_buf_ns > self._prev_buf_ns))
        if cap.t_buf_ns is not None and not buf_ok:
            self.n_bad_buffer_stamps += 1
            if self._buffer_clock != "unusable":
                log.warning("v4l2 %s: driver timestamps are not CLOCK_MONOTONIC; drops are "
                            "judged from host read times", self._label)
            self._buffer_clock = "unusable"
        elif buf_ok and self._buffer_clock == "unknown":
            self._buffer_clock = "monotonic"
        if buf_ok and self._prev_buf_ns is not None:
            gap = cap.t_buf_ns - self._prev_buf_ns
        elif self._prev_host_ns is not None:
            gap = cap.t_host_ns - self._prev_host_ns
        else:
            gap = 0
        missed = 0
        if gap > 0:
            self._period_ns = self._delivered_period_ns(gap)
            if gap > DROP_GAP_PERIODS * self._period_ns:
                missed = int(round(gap / self._period_ns)) - 1
        self.n_dropped_device += missed
        self._seq += 1 + missed
        self._prev_host_ns = cap.t_host_ns
        self._prev_buf_ns = cap.t_buf_ns if buf_ok else None
        if buf_ok:
            self.ctx.emit_clock_pair(ClockPair(clock=f"v4l2:{self._label}",
                                               device_t=float(cap.t_buf_ns),
                                               host_t_ns=cap.t_host_ns))
        return Frame(image=cap.image, t_ns=cap.t_host_ns, seq=self._seq,
                     device_t_ns=cap.t_buf_ns if buf_ok else None)

    def _delivered_period_ns(self, gap_ns: int) -> float:
        """The period the camera runs at now, from recent intervals including this gap.

        A median picks the rate, so a lone drop does not stretch the period while a new rate
        wins once it holds for half of the last few intervals; the period is then the mean of
        the intervals at that rate, as a median's jitter would miscount long gaps. The
        negotiated period seeds the window as one vote and the gap being judged votes too, so a
        camera that starts below its negotiated rate opens without false drops. A UVC camera
        slows down from its negotiated rate, never speeds up, so that is also the floor: a burst
        of bunched host reads cannot shrink the period and turn every later frame into drops.
        """
        self._intervals_ns.append(gap_ns)
        recent_ns = list(self._intervals_ns)[-RATE_WINDOW_INTERVALS:]
        typical_ns = statistics.median_high(recent_ns)
        singles_ns = [d for d in self._intervals_ns if abs(d - typical_ns) < typical_ns / 3]
        return max(sum(singles_ns) / len(singles_ns), self._nominal_period_ns)

    def _hand_off(self, frame: Frame) -> None:
        with self._cond:
            while (self._blocking and len(self._queue) >= self.opts["queue_size"]
                   and not self._stop.is_set()):
                self._cond.wait(0.05)
            if len(self._queue) >= self.opts["queue_size"]:
                self._queue.popleft()
                self.n_dropped_host += 1
            self._queue.append(frame)
            self.n_frames += 1
            self._arrivals.arrived(frame.device_t_ns or frame.t_ns)
            self._cond.notify_all()

    # -- reader side ---------------------------------------------------------------------------

    def read(self, timeout_s: float) -> Frame | None:
        if self._thread is None and self._end is None:
            raise PluginError("v4l2: read() before open()")
        deadline = time.monotonic() + max(timeout_s, 0.0)
        with self._cond:
            while True:
                if self._queue:
                    frame = self._queue.popleft()
                    self._cond.notify_all()
                    return frame
                if self._end is not None:
                    raise self._end
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)

    # -- reporting -----------------------------------------------------------------------------

    @property
    def n_dropped(self) -> int:
        return self.n_dropped_device + self.n_dropped_host

    @property
    def fps(self) -> float:
        """The rate the camera delivers, negotiated until frames tell otherwise: the recorder
        writes it into the trial video's header, so a camera slowed by dim light does not play
        back fast."""
        return 1e9 / self._period_ns

    def health(self) -> SourceHealth:
        """Cumulative since the source was created; per trial, the recorder counts seq gaps."""
        return self._arrivals.health(self.n_frames, self.n_dropped)

    def info(self) -> dict[str, Any]:
        return {**self._info, "buffer_clock": self._buffer_clock, "delivered_fps": self.fps,
                "dropped": {"device": self.n_dropped_device, "host": self.n_dropped_host}}


def _clamped(cfg: CaptureConfig, got: Negotiated) -> dict[str, dict[str, Any]]:
    """Every setting the driver did not honour, as {name: {requested, actual}}."""
    out = {}
    pairs = [("fourcc", cfg.fourcc, got.fourcc), ("width", cfg.width, got.width),
             ("height", cfg.height, got.height)]
    for key, want, have in pairs:
        if want != have:
            out[key] = {"requested": want, "actual": have}
    if abs(got.fps - cfg.fps) > 0.5:
        out["fps"] = {"requested": cfg.fps, "actual": got.fps}
    if got.buffers is not None and got.buffers != cfg.buffers:
        out["buffers"] = {"requested": cfg.buffers, "actual": got.buffers}
    return out


def _validate(options: dict[str, Any]) -> None:
    if options["width"] < 1 or options["height"] < 1:
        raise PluginError("v4l2: width and height must be positive")
    if options["fps"] <= 0:
        raise PluginError(f"v4l2: fps must be positive, not {options['fps']}")
    if not 1 <= options["buffers"] <= 10:
        raise PluginError(f"v4l2: buffers must be 1-10 (OpenCV's V4L2 limit), not "
                          f"{options['buffers']}")
    if len(options["fourcc"]) != 4:
        raise PluginError(f"v4l2: fourcc must be 4 characters such as MJPG or YUYV, not "
                          f"{options['fourcc']!r}")
    if options["queue_size"] < 1 or options["open_timeout_s"] <= 0:
        raise PluginError("v4l2: queue_size and open_timeout_s must be positive")


def _factory(options: dict[str, Any], ctx: PluginContext) -> V4L2Source:
    _validate(options)
    if options["emulate"] == "fake":
        from hil_mocks.fake_oak import Scenario, ScenarioDevice, Segment

        scenario = Scenario(segments=(Segment(n_frames=10**9, end="idle"),),
                            width=options["width"], height=options["height"],
                            fps=options["fps"], host_t0_ns=None, realtime=True,
                            device_id="fake-webcam")
        device = ScenarioDevice(scenario)
        return V4L2Source(options, ctx, lambda: FakeBackend(device),
                          resolve=lambda name: ("/dev/video-fake", None))
    return V4L2Source(options, ctx, OpenCVV4L2Backend)


@hookimpl
def register_sources(register: Any) -> None:
    register("v4l2", _factory, options=OPTIONS,
             summary="UVC webcam via OpenCV V4L2 (host + driver timestamps, drop counting)")
