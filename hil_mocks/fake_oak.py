"""An emulated camera driven by one scenario spec, in three flavours that cannot drift apart.

A `Scenario` is plain data: frame rate, size, device-clock drift, timestamp jitter, dropped
frames, stalls, and how each connection ends (unplugged, end of file, or idle). The same
scenario feeds

* `FakeOakPipeline`: pure Python, no depthai import. It mirrors the slice of depthai that the
  `depthai` source uses (`MessageQueue.get(timedelta)` returning None on timeout, a closed queue
  raising, drop-oldest non-blocking queues, `ImgFrame` getters returning `timedelta`s,
  `MessageGroup` indexing);
* `ReplayOakPipeline`: the real depthai package in host-only mode (`dai.Pipeline(False)`), with
  a `ThreadedHostNode` that sends genuine `dai.ImgFrame`s through a host-side `Sync` node and a
  real `MessageQueue`, so the source is exercised against depthai's own semantics without a
  device;
* the `v4l2` source's fake capture backend (host and driver-buffer timestamps per frame).

Every timestamp a scenario produces is a whole number of microseconds, because depthai carries
timestamps as `datetime.timedelta` (µs resolution); exact comparisons then hold on both paths.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass, field
from datetime import timedelta
from typing import Any, Callable, Iterator

import numpy as np

#: How a connection ends once its frames are delivered.
END_MODES = ("disconnect", "eof", "idle")

#: Host time between one connection's last frame and the next connection's first.
RECONNECT_GAP_NS = 1_000_000_000
_CHUNK = 4096


class NoDevice(RuntimeError):
    """Raised by `ScenarioDevice.connect`, with depthai's wording for the same condition."""

    def __init__(self, message: str = "No available devices") -> None:
        super().__init__(message)


@dataclass(frozen=True)
class Segment:
    """One connection of the emulated camera: it streams, then ends as `end` says.

    `dropped` and `stalls_s` are indexed by the frame's position within the segment (0-based,
    counting dropped frames too): a dropped frame was captured by the device (its sequence
    number and timestamps are consumed) but never reaches the host.
    """

    n_frames: int
    dropped: frozenset[int] = frozenset()
    stalls_s: dict[int, float] = field(default_factory=dict)
    end: str = "disconnect"
    absent_opens: int = 0  # opens that fail with "no device" before this connection succeeds
    first_seq: int = 0

    def __post_init__(self) -> None:
        if self.end not in END_MODES:
            raise ValueError(f"segment end must be one of {END_MODES}, not {self.end!r}")
        if self.n_frames < 0 or self.absent_opens < 0:
            raise ValueError("n_frames and absent_opens must not be negative")
        object.__setattr__(self, "dropped", frozenset(self.dropped))


@dataclass(frozen=True)
class ScenarioFrame:
    """One delivered frame, with everything each emulation needs to report about it."""

    segment: int
    index: int  # position within the segment, dropped frames included
    seq: int  # device sequence number (getSequenceNum)
    t_ns: int  # capture time on the host clock (getTimestamp, the V4L2 buffer timestamp)
    device_t_ns: int  # capture time on the device's own drifting clock (getTimestampDevice)
    arrival_t_ns: int  # when the frame reaches the host (what a host read stamps)
    stall_before_s: float = 0.0


@dataclass(frozen=True)
class Scenario:
    """Everything an emulated camera does, as data. See the module docstring."""

    segments: tuple[Segment, ...] = (Segment(n_frames=60, end="idle"),)
    width: int = 64
    height: int = 48
    fps: float = 60.0
    depth: bool = False  # also stream a depth frame aligned to colour (OAK stereo)
    frame_type: str = "BGR888i"  # or "NV12" (lossy colour, as the device sends it)
    drift_ppm: float = 0.0  # device clock runs fast by this much
    jitter_us: int = 0  # host-synced timestamps wobble by up to ± this much
    latency_us: int = 3000  # capture → host arrival
    seed: int = 0
    #: Host time of the first frame; None binds it to `time.monotonic_ns()` at connect, which a
    #: real-time run (a benchmark, a demo) needs so frame ages are real.
    host_t0_ns: int | None = 1_000_000_000_000
    device_t0_ns: int = 7_000_000_000
    realtime: bool = False  # pace delivery at `fps`; otherwise as fast as the consumer takes
    device_id: str = "FAKE-OAK-0001"
    depth_base_mm: int = 600

    def __post_init__(self) -> None:
        if self.fps <= 0 or self.width <= 0 or self.height <= 0:
            raise ValueError("fps, width and height must be positive")
        if self.frame_type not in ("BGR888i", "NV12"):
            raise ValueError("frame_type must be BGR888i or NV12")
        if self.jitter_us * 2_000 >= self.period_ns:
            raise ValueError("jitter_us must stay below half a frame period")
        object.__setattr__(self, "segments", tuple(self.segments))

    @property
    def period_ns(self) -> float:
        return 1e9 / self.fps

    @property
    def K(self) -> np.ndarray:
        """Intrinsics of the emulated colour camera (about 64° horizontal field of view)."""
        f_px = 0.8 * self.width
        return np.array([[f_px, 0.0, (self.width - 1) / 2],
                         [0.0, f_px, (self.height - 1) / 2],
                         [0.0, 0.0, 1.0]])

    def segment_start_ns(self, segment: int, host_t0_ns: int) -> int:
        """Host time of `segment`'s first frame when segment 0 starts at `host_t0_ns`."""
        start = host_t0_ns
        for seg in self.segments[:segment]:
            start += int(seg.n_frames * self.period_ns) + RECONNECT_GAP_NS
        return start

    def frames(self, segment: int, host_t0_ns: int | None = None) -> list[ScenarioFrame]:
        """The frames of `segment` that reach the host, in order."""
        return list(self.iter_frames(segment, host_t0_ns))

    def iter_frames(self, segment: int, host_t0_ns: int | None = None) -> Iterator[ScenarioFrame]:
        """`frames`, lazily: an emulated live camera may stream for hours.

        `host_t0_ns` is where this segment starts; without it the segment starts where the
        scenario's fixed `host_t0_ns` and the earlier segments put it.
        """
        if host_t0_ns is None:
            if self.host_t0_ns is None:
                raise ValueError("this scenario binds its start at connect: pass host_t0_ns")
            start = self.segment_start_ns(segment, self.host_t0_ns)
        else:
            start = host_t0_ns
        seg = self.segments[segment]
        rng = np.random.default_rng([self.seed, segment])
        jitter = np.zeros(0, dtype=np.int64)
        for i in range(seg.n_frames):
            if i % _CHUNK == 0:  # drawn in fixed chunks so the sequence never depends on length
                jitter = rng.integers(-self.jitter_us, self.jitter_us + 1, size=_CHUNK)
            nominal = i * self.period_ns
            t_ns = _us(start + nominal) + int(jitter[i % _CHUNK]) * 1000
            if i in seg.dropped:
                continue
            yield ScenarioFrame(
                segment=segment, index=i, seq=seg.first_seq + i, t_ns=t_ns,
                device_t_ns=_us(self.device_t0_ns + nominal * (1 + self.drift_ppm * 1e-6)),
                arrival_t_ns=t_ns + self.latency_us * 1000,
                stall_before_s=float(seg.stalls_s.get(i, 0.0)))

    def expected_drops(self, segment: int) -> int:
        """Drops a consumer can see: missing sequence numbers between delivered frames."""
        seqs = [f.seq for f in self.frames(segment, host_t0_ns=0)]
        return sum(b - a - 1 for a, b in zip(seqs, seqs[1:]))

    def image(self, frame: ScenarioFrame) -> np.ndarray:
        """A BGR image whose first four blue bytes carry `seq`, over a moving gradient."""
        h, w = self.height, self.width
        x = np.arange(w, dtype=np.int64)[None, :]
        y = np.arange(h, dtype=np.int64)[:, None]
        img = np.empty((h, w, 3), np.uint8)
        img[..., 0] = (x * 3 + frame.seq) % 256
        img[..., 1] = (y * 5) % 256
        img[..., 2] = ((x + y + 2 * frame.seq) % 256)
        if w >= 4:
            img[0, 0:4, 0] = np.frombuffer(int(frame.seq % 2**32).to_bytes(4, "little"), np.uint8)
        return img

    def depth_mm(self, frame: ScenarioFrame) -> np.ndarray:
        """A plane at `depth_base_mm + seq % 100` with an invalid (0) band on the left."""
        depth = np.full((self.height, self.width), self.depth_base_mm + frame.seq % 100, np.uint16)
        depth[:, : max(1, self.width // 8)] = 0
        return depth


def decode_seq(image: np.ndarray) -> int:
    """Read back the sequence number that `Scenario.image` wrote (lossless frames only)."""
    return int.from_bytes(bytes(image[0, 0:4, 0].tolist()), "little")


def _us(t_ns: float) -> int:
    return int(round(t_ns / 1000.0)) * 1000


def td_from_ns(t_ns: int) -> timedelta:
    return timedelta(microseconds=t_ns // 1000)


@dataclass
class Connection:
    """What one successful open of the emulated device gets."""

    segment_index: int
    segment: Segment
    frames: Iterator[ScenarioFrame]


class ScenarioDevice:
    """The emulated camera on its bus, shared by every open so reconnects follow the script.

    `images` paints what the camera sees (e.g. frames of `hil_mocks.synthetic_scene`);
    by default the scenario's own seq-carrying pattern.
    """

    def __init__(self, scenario: Scenario,
                 images: Callable[[ScenarioFrame], np.ndarray] | None = None) -> None:
        self.scenario = scenario
        self.image = images or scenario.image
        self._lock = threading.Lock()
        self._next = 0
        self._failed_opens = 0
        self._absent = False  # the last open failed: the device stays unlisted until the next

    def present(self) -> bool:
        """Whether a device would be listed now (as `getAllAvailableDevices` would)."""
        with self._lock:
            return not self._absent and self._next < len(self.scenario.segments)

    def connect(self) -> Connection:
        with self._lock:
            self._absent = False
            if self._next >= len(self.scenario.segments):
                self._absent = True
                raise NoDevice()
            seg = self.scenario.segments[self._next]
            if self._failed_opens < seg.absent_opens:
                self._failed_opens += 1
                self._absent = True
                raise NoDevice()
            index, self._failed_opens = self._next, 0
            self._next += 1
        t0 = None
        if self.scenario.host_t0_ns is None:
            t0 = time.monotonic_ns() + int(self.scenario.period_ns)
        return Connection(index, seg, self.scenario.iter_frames(index, host_t0_ns=t0))


class Pacer:
    """Releases frames at their scenario times (real-time mode) and honours stalls."""

    def __init__(self, scenario: Scenario, stop: threading.Event) -> None:
        self.realtime = scenario.realtime
        self.stop = stop
        self.first_arrival: int | None = None
        self.wall0 = time.monotonic_ns()
        self.stalled_ns = 0
        # A scenario bound to the host clock at connect is released when its frames arrive;
        # one with a fixed, artificial start is released at the same pace from now.
        self.absolute = scenario.host_t0_ns is None

    def due_ns(self, frame: ScenarioFrame) -> int:
        if self.absolute:
            return frame.arrival_t_ns + self.stalled_ns
        if self.first_arrival is None:
            self.first_arrival = frame.arrival_t_ns
        return self.wall0 + (frame.arrival_t_ns - self.first_arrival) + self.stalled_ns

    def wait(self, frame: ScenarioFrame) -> bool:
        """Sleep until `frame` is due; False when stopped meanwhile."""
        if frame.stall_before_s > 0:
            self.stalled_ns += int(frame.stall_before_s * 1e9)
            if self.stop.wait(frame.stall_before_s):
                return False
        if self.realtime:
            delay = (self.due_ns(frame) - time.monotonic_ns()) / 1e9
            if delay > 0 and self.stop.wait(delay):
                return False
        return not self.stop.is_set()


# -- pure-Python mirror of the depthai surface the source uses ----------------------------------


class FakeQueueClosed(RuntimeError):
    """What a closed `FakeMessageQueue` raises (depthai: `MessageQueue.QueueException`)."""


class FakeTransformation:
    def __init__(self, K: np.ndarray) -> None:
        self._K = K

    def isValid(self) -> bool:  # noqa: N802 - depthai's spelling
        return True

    def getIntrinsicMatrix(self) -> list[list[float]]:  # noqa: N802
        return self._K.tolist()


class FakeImgFrame:
    """The getters of `dai.ImgFrame` that the source calls, with the same return types."""

    def __init__(self, *, seq: int, t_ns: int, device_t_ns: int, data: np.ndarray,
                 K: np.ndarray | None = None) -> None:
        self._seq, self._t, self._dev = seq, td_from_ns(t_ns), td_from_ns(device_t_ns)
        self._data, self._K = data, K

    def getSequenceNum(self) -> int:  # noqa: N802
        return self._seq

    def getTimestamp(self, offset: Any = None) -> timedelta:  # noqa: N802
        return self._t

    def getTimestampDevice(self, offset: Any = None) -> timedelta:  # noqa: N802
        return self._dev

    def getCvFrame(self) -> np.ndarray:  # noqa: N802
        return self._data.copy()

    def getFrame(self) -> np.ndarray:  # noqa: N802
        return self._data

    def getTransformation(self) -> FakeTransformation | None:  # noqa: N802
        return FakeTransformation(self._K) if self._K is not None else None


class FakeMessageGroup:
    """`dai.MessageGroup`: messages by input name, with its own group counter."""

    def __init__(self, seq: int, messages: dict[str, FakeImgFrame]) -> None:
        self._seq, self._messages = seq, messages

    def __getitem__(self, name: str) -> FakeImgFrame:
        return self._messages[name]

    def getSequenceNum(self) -> int:  # noqa: N802
        return self._seq


class FakeMessageQueue:
    """`dai.MessageQueue` semantics: bounded, drop-oldest unless blocking, closable."""

    def __init__(self, max_size: int, blocking: bool) -> None:
        if max_size < 1:
            raise ValueError("max_size must be at least 1")
        self._items: collections.deque = collections.deque()
        self._max, self._blocking = max_size, blocking
        self._cond = threading.Condition()
        self._closed = False

    def send(self, msg: Any) -> None:
        with self._cond:
            while self._blocking and len(self._items) >= self._max and not self._closed:
                self._cond.wait(0.05)
            if self._closed:
                raise FakeQueueClosed("MessageQueue was closed")
            if len(self._items) >= self._max:
                self._items.popleft()
            self._items.append(msg)
            self._cond.notify_all()

    def get(self, timeout: timedelta | None = None) -> Any:
        deadline = None if timeout is None else time.monotonic() + timeout.total_seconds()
        with self._cond:
            while True:
                if self._closed:
                    raise FakeQueueClosed("MessageQueue was closed")
                if self._items:
                    msg = self._items.popleft()
                    self._cond.notify_all()
                    return msg
                if deadline is None:
                    self._cond.wait(0.05)
                    continue
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)

    def getSize(self) -> int:  # noqa: N802
        with self._cond:
            return len(self._items)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._items.clear()
            self._cond.notify_all()


def _wait_drained(size: Callable[[], int], stop: threading.Event) -> bool:
    """Block until the consumer took every sent frame (the queue is empty: a get takes the
    frame out), so an unplug loses none of them.

    A real unplug loses whatever was still queued; the emulation waits instead so that the
    frames a test expects are exactly the scenario's, independent of thread timing.
    """
    while not stop.is_set():
        if size() == 0:
            return True
        stop.wait(0.005)
    return False


class _EmulatedOak:
    """What both OAK emulations share: the scripted device on its bus and how they report."""

    kind = ""

    def __init__(self, device: ScenarioDevice, *, queue_size: int, blocking: bool) -> None:
        self.device = device
        self.scenario = device.scenario
        self.queue_size, self.blocking = queue_size, blocking
        self.connection: Connection | None = None
        self.finished = threading.Event()  # every frame of the connection has been sent

    @property
    def device_id(self) -> str:
        return self.scenario.device_id

    def list_devices(self) -> list[str]:
        return [self.scenario.device_id] if self.device.present() else []

    def info(self) -> dict[str, Any]:
        return {"emulation": self.kind, "device_id": self.device_id,
                "segment": self.connection.segment_index if self.connection else None}


class FakeOakPipeline(_EmulatedOak):
    """Pure-Python stand-in for the depthai adapter of the `depthai` source (same methods)."""

    kind = "fake"
    closed_errors: tuple[type[BaseException], ...] = (FakeQueueClosed,)

    def __init__(self, device: ScenarioDevice, *, queue_size: int = 8, blocking: bool = True):
        super().__init__(device, queue_size=queue_size, blocking=blocking)
        self.queue: FakeMessageQueue | None = None
        self._stop = threading.Event()
        self._running = False
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self.connection = self.device.connect()
        self.queue = FakeMessageQueue(self.queue_size, self.blocking)
        self._stop.clear()
        self._running = True
        self._thread = threading.Thread(target=self._emit, name="fake-oak", daemon=True)
        self._thread.start()

    def _emit(self) -> None:
        assert self.connection is not None and self.queue is not None
        sc, conn, q = self.scenario, self.connection, self.queue
        pacer = Pacer(sc, self._stop)
        try:
            for group_seq, f in enumerate(conn.frames):
                if not pacer.wait(f):
                    return
                color = FakeImgFrame(seq=f.seq, t_ns=f.t_ns, device_t_ns=f.device_t_ns,
                                     data=_colour_data(sc, self.device.image(f)), K=sc.K)
                msg: Any = color
                if sc.depth:
                    depth = FakeImgFrame(seq=f.seq, t_ns=f.t_ns, device_t_ns=f.device_t_ns,
                                         data=sc.depth_mm(f), K=sc.K)
                    msg = FakeMessageGroup(group_seq, {"color": color, "depth": depth})
                q.send(msg)
            self.finished.set()
            if conn.segment.end == "idle":
                return
            if _wait_drained(q.getSize, self._stop):
                self._running = False
                q.close()
        except FakeQueueClosed:
            return

    def is_running(self) -> bool:
        return self._running

    def clock_now(self) -> timedelta:
        return td_from_ns(time.monotonic_ns())

    def calibration_K(self, width: int, height: int) -> np.ndarray | None:
        return self.scenario.K if (width, height) == (self.scenario.width, self.scenario.height) else None

    def stop(self) -> None:
        self._stop.set()
        self._running = False
        if self.queue is not None:
            self.queue.close()
        if self._thread is not None:
            self._thread.join(timeout=2.0)


def _colour_data(sc: Scenario, img: np.ndarray) -> np.ndarray:
    """What `getCvFrame()` returns: BGR, after an NV12 round trip when the scenario sends NV12."""
    if sc.frame_type == "NV12":
        import cv2

        yuv = cv2.cvtColor(img, cv2.COLOR_BGR2YUV_I420)
        img = cv2.cvtColor(yuv, cv2.COLOR_YUV2BGR_I420)
    return img


# -- real depthai, host only ---------------------------------------------------------------------


class ReplayOakPipeline(_EmulatedOak):
    """The scenario through genuine depthai objects: `dai.Pipeline(False)`, a `ThreadedHostNode`
    emitting `dai.ImgFrame`s, a host-side `Sync` for colour+depth, a real `MessageQueue`.

    Device nodes (`Camera`, `StereoDepth`) cannot exist in a host-only pipeline, so this covers
    everything downstream of them: message types, timestamps, queue timeouts and closure.
    """

    kind = "replay"

    def __init__(self, device: ScenarioDevice, *, queue_size: int = 8, blocking: bool = True):
        import depthai as dai

        super().__init__(device, queue_size=queue_size, blocking=blocking)
        self._dai = dai
        self.closed_errors: tuple[type[BaseException], ...] = (dai.MessageQueue.QueueException,)
        self.queue: Any = None
        self.pipeline: Any = None
        self._delivered = 0

    def start(self) -> None:
        dai = self._dai
        self.connection = self.device.connect()
        self.pipeline = dai.Pipeline(False)
        emitter = self.pipeline.create(_emitter_class(dai))
        emitter.configure(self.scenario, self.connection, self)
        if self.scenario.depth:
            sync = self.pipeline.create(dai.node.Sync)
            sync.setRunOnHost(True)
            sync.setSyncThreshold(timedelta(microseconds=int(self.scenario.period_ns / 2000)))
            for name, out in (("color", emitter.color), ("depth", emitter.depth)):
                out.link(sync.inputs[name])
                # The sync inputs drop when full by default; emulation must not drop behind
                # the scenario's back, so they block like the output queue.
                sync.inputs[name].setBlocking(True)
                sync.inputs[name].setMaxSize(self.queue_size)
            self.queue = sync.out.createOutputQueue(maxSize=self.queue_size, blocking=self.blocking)
        else:
            self.queue = emitter.color.createOutputQueue(maxSize=self.queue_size,
                                                         blocking=self.blocking)
        self._delivered = 0
        self.queue.addCallback(self._on_delivered)
        self.pipeline.start()

    def _on_delivered(self, *args: Any) -> None:
        self._delivered += 1

    def delivered(self) -> int:
        return self._delivered

    def is_running(self) -> bool:
        return bool(self.pipeline is not None and self.pipeline.isRunning())

    def clock_now(self) -> timedelta:
        return self._dai.Clock.now()

    def calibration_K(self, width: int, height: int) -> np.ndarray | None:
        return None  # host-only pipelines have no device calibration; frames carry it

    def stop(self) -> None:
        if self.pipeline is not None:
            self.pipeline.stop()
            self.pipeline.wait()


_EMITTER: dict[int, type] = {}


def _emitter_class(dai: Any) -> type:
    """The `ThreadedHostNode` subclass, defined once depthai is imported (it is optional)."""
    if id(dai) in _EMITTER:
        return _EMITTER[id(dai)]

    class ScenarioEmitter(dai.node.ThreadedHostNode):
        def __init__(self) -> None:
            super().__init__()
            self.color = self.createOutput()
            self.depth = self.createOutput()

        def configure(self, scenario: Scenario, connection: Connection,
                      owner: ReplayOakPipeline) -> None:
            self.scenario, self.connection, self.owner = scenario, connection, owner
            self.halt = threading.Event()

        def run(self) -> None:
            sc, conn = self.scenario, self.connection
            pacer = _NodePacer(sc, self)
            kind = getattr(dai.ImgFrame.Type, sc.frame_type)
            sent = 0
            for f in conn.frames:
                if not pacer.wait(f):
                    return
                self.color.send(self._frame(f, self.owner.device.image(f), kind))
                if sc.depth:
                    self.depth.send(self._frame(f, sc.depth_mm(f), dai.ImgFrame.Type.RAW16))
                sent += 1
            self.owner.finished.set()
            if conn.segment.end == "idle":
                return
            while self.isRunning():
                if self.owner.delivered() >= sent and self.owner.queue.getSize() == 0:
                    self.stopPipeline()  # what an unplug looks like: queues close, not running
                    return
                time.sleep(0.005)

        def _frame(self, f: ScenarioFrame, data: np.ndarray, kind: Any) -> Any:
            msg = dai.ImgFrame()
            if kind == dai.ImgFrame.Type.RAW16:
                msg.setFrame(data)
                msg.setWidth(data.shape[1])
                msg.setHeight(data.shape[0])
                msg.setType(kind)
            else:
                msg.setCvFrame(data, kind)
            msg.setSequenceNum(f.seq)
            msg.setTimestamp(td_from_ns(f.t_ns))
            msg.setTimestampDevice(td_from_ns(f.device_t_ns))
            msg.setTransformation(dai.ImgTransformation(data.shape[1], data.shape[0],
                                                        self.scenario.K.tolist()))
            return msg

    _EMITTER[id(dai)] = ScenarioEmitter
    return ScenarioEmitter


class _NodePacer(Pacer):
    """`Pacer` for a host node: it stops when the pipeline stops."""

    def __init__(self, scenario: Scenario, node: Any) -> None:
        super().__init__(scenario, threading.Event())
        self.node = node

    def wait(self, frame: ScenarioFrame) -> bool:
        if frame.stall_before_s > 0:
            end = time.monotonic() + frame.stall_before_s
            while time.monotonic() < end:
                if not self.node.isRunning():
                    return False
                time.sleep(min(0.01, max(0.0, end - time.monotonic())))
            self.stalled_ns += int(frame.stall_before_s * 1e9)
        if self.realtime:
            due = self.due_ns(frame)
            while (delay := (due - time.monotonic_ns()) / 1e9) > 0:
                if not self.node.isRunning():
                    return False
                time.sleep(min(delay, 0.01))
        return bool(self.node.isRunning())


def emulated_pipeline(kind: str, scenario: Scenario, **kwargs: Any) -> Callable[[], Any]:
    """A factory of pipelines of one emulation over one shared device (kind: fake | replay)."""
    device = ScenarioDevice(scenario)
    cls = {"fake": FakeOakPipeline, "replay": ReplayOakPipeline}[kind]
    return lambda: cls(device, **kwargs)
