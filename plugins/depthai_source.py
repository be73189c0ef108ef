"""The `depthai` source: a Luxonis OAK camera on the depthai 3.x API, optionally with depth.

Two layers. `DepthAIPipeline` is the only code that builds depthai nodes (colour `Camera`, the
two mono `Camera`s, `StereoDepth` aligned to colour, a `Sync` pairing colour with depth) and
starts the device. `DepthAISource` consumes what any pipeline object gives it — a message queue
with depthai's semantics and `ImgFrame`-like messages — and does the bookkeeping the recorder
relies on: host-clock timestamps, device timestamps, sequence-gap counting, `DeviceLost` when
the device goes away. The emulations in `hil_mocks.fake_oak` (pure-Python fake, and real
depthai in host-only mode) plug in at the pipeline seam, so the source's own code is what the
tests run.

Timestamps: `ImgFrame.getTimestamp()` is already on the host's steady clock (depthai keeps the
device clock synced to it), which on Linux is CLOCK_MONOTONIC, i.e. `time.monotonic_ns()`.
`open()` checks that against `dai.Clock.now()` and corrects by the measured offset if the two
ever differ, rather than trusting it silently.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import time
from datetime import timedelta
from typing import Any, Callable, Protocol

import numpy as np

from edge_agent.hookspecs import hookimpl
from edge_agent.deadline import OpenTimeout, open_within
from edge_agent.plugins import Option
from edge_agent.source_health import ArrivalMeter
from edge_agent.types import (ClockPair, DeviceLost, Frame, PluginContext, PluginError,
                              SourceHealth)

log = logging.getLogger(__name__)

#: Above this, dai.Clock and time.monotonic_ns are different clocks and t_ns gets corrected.
CLOCK_TOLERANCE_NS = 1_000_000
SOCKETS = ("CAM_A", "CAM_B", "CAM_C", "CAM_D")
EMULATIONS = ("", "fake", "replay")

OPTIONS = {
    "device": Option(str, "", "OAK device id (MxID), name or IP; empty: the first one found"),
    "width": Option(int, 1280, "colour width (px)"),
    "height": Option(int, 720, "colour height (px)"),
    "fps": Option(float, 60.0, "colour frame rate"),
    "socket": Option(str, "CAM_A", "colour camera board socket", choices=SOCKETS),
    "depth": Option(bool, False, "also stream stereo depth aligned to colour (Frame.depth_mm)"),
    "mono_width": Option(int, 640, "mono camera width for stereo (px)"),
    "mono_height": Option(int, 400, "mono camera height for stereo (px)"),
    "queue_size": Option(int, 8, "host queue length; when full the oldest frame is dropped"),
    "search_timeout_s": Option(float, 3.0, "how long to look for a device (DEPTHAI_SEARCH_TIMEOUT)"),
    "open_timeout_s": Option(float, 20.0, "hard limit on connecting and booting the device"),
    "emulate": Option(str, "", "run on an emulated OAK instead: 'fake' (pure Python) or "
                               "'replay' (real depthai, host only)", choices=EMULATIONS),
}


class OakPipeline(Protocol):
    """What `DepthAISource` needs from a pipeline: the real one or an emulation."""

    kind: str
    device_id: str
    closed_errors: tuple[type[BaseException], ...]
    queue: Any  # get(timedelta) -> message | None; raises one of closed_errors once closed

    def start(self) -> None: ...  # raises RuntimeError when there is no device
    def stop(self) -> None: ...
    def is_running(self) -> bool: ...
    def clock_now(self) -> timedelta: ...
    def list_devices(self) -> list[str]: ...
    def calibration_K(self, width: int, height: int) -> np.ndarray | None: ...
    def info(self) -> dict[str, Any]: ...


def td_ns(td: timedelta) -> int:
    """A depthai timestamp as integer ns, exactly (timedelta holds whole microseconds)."""
    return ((td.days * 86_400 + td.seconds) * 1_000_000 + td.microseconds) * 1000


class DepthAIPipeline:
    """The one place that talks to depthai's device API and builds nodes."""

    kind = "device"

    def __init__(self, options: dict[str, Any]) -> None:
        import depthai as dai

        self._dai = dai
        self.opts = options
        self.closed_errors = (dai.MessageQueue.QueueException,)
        self.queue: Any = None
        self.pipeline: Any = None
        self.device: Any = None
        self.device_id = options["device"] or ""

    def list_devices(self) -> list[str]:
        return [f"{d.getDeviceId()} ({d.name}, {d.state.name})"
                for d in self._dai.Device.getAllAvailableDevices()]

    def start(self) -> None:
        dai, o = self._dai, self.opts
        # depthai reads this at every search; without it a missing device costs ~11 s.
        os.environ["DEPTHAI_SEARCH_TIMEOUT"] = str(int(o["search_timeout_s"] * 1000))
        self.device = dai.Device(o["device"]) if o["device"] else dai.Device()
        self.device_id = self.device.getDeviceId()
        p = dai.Pipeline(self.device)
        socket = getattr(dai.CameraBoardSocket, o["socket"])
        cam = p.create(dai.node.Camera).build(socket)
        colour = cam.requestOutput((o["width"], o["height"]), type=dai.ImgFrame.Type.NV12,
                                   resizeMode=dai.ImgResizeMode.CROP, fps=o["fps"])
        if o["depth"]:
            mono = (o["mono_width"], o["mono_height"])
            left = p.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_B)
            right = p.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_C)
            stereo = p.create(dai.node.StereoDepth).build(
                left.requestOutput(mono, fps=o["fps"]), right.requestOutput(mono, fps=o["fps"]))
            stereo.setDepthAlign(socket)
            stereo.setOutputSize(o["width"], o["height"])
            sync = p.create(dai.node.Sync)
            sync.setSyncThreshold(timedelta(seconds=0.5 / o["fps"]))
            colour.link(sync.inputs["color"])
            stereo.depth.link(sync.inputs["depth"])
            self.queue = sync.out.createOutputQueue(maxSize=o["queue_size"], blocking=False)
        else:
            self.queue = colour.createOutputQueue(maxSize=o["queue_size"], blocking=False)
        self.pipeline = p
        p.start()

    def is_running(self) -> bool:
        return bool(self.pipeline is not None and self.pipeline.isRunning())

    def clock_now(self) -> timedelta:
        return self._dai.Clock.now()

    def calibration_K(self, width: int, height: int) -> np.ndarray | None:
        """Colour intrinsics at the output size, from the calibration stored on the device."""
        if self.device is None:
            return None
        calib = self.device.readCalibration()
        socket = getattr(self._dai.CameraBoardSocket, self.opts["socket"])
        return np.array(calib.getCameraIntrinsics(socket, width, height), dtype=float)

    def stop(self) -> None:
        try:
            if self.pipeline is not None:
                self.pipeline.stop()
        finally:
            if self.device is not None:
                self.device.close()
            self.pipeline = self.device = None

    def info(self) -> dict[str, Any]:
        if self.device is None:
            return {"device_id": self.device_id}
        return {"device_id": self.device_id, "device_name": self.device.getDeviceName(),
                "usb_speed": self.device.getUsbSpeed().name}


class DepthAISource:
    """Frames from an OAK pipeline, on the host clock, with sequence gaps counted as drops."""

    def __init__(self, options: dict[str, Any], ctx: PluginContext,
                 pipeline_factory: Callable[[], OakPipeline]) -> None:
        self.opts = options
        self.ctx = ctx
        self._factory = pipeline_factory
        self._pipe: OakPipeline | None = None
        self._last_seq: int | None = None
        self._clock_offset_ns = 0
        self._K: np.ndarray | None = None
        self._K_source = ""
        self.n_frames = 0
        self.n_dropped = 0
        self.n_opens = 0
        self._arrivals = ArrivalMeter()
        self._info: dict[str, Any] = {}

    # -- lifecycle -----------------------------------------------------------------------------

    def open(self) -> None:
        self.close()
        pipe = self._factory()
        self._start_within_deadline(pipe)
        self._pipe = pipe
        self._clock_offset_ns = self._measure_clock_offset(pipe)
        self._last_seq = None
        self._arrivals.restart()
        self._K, self._K_source = None, ""
        self.n_opens += 1
        self._info = {
            "plugin": "depthai", "pipeline": pipe.kind, **pipe.info(),
            "width": self.opts["width"], "height": self.opts["height"], "fps": self.opts["fps"],
            "depth": self.opts["depth"], "socket": self.opts["socket"],
            "queue_size": self.opts["queue_size"], "clock_offset_ns": self._clock_offset_ns,
        }

    def _start_within_deadline(self, pipe: OakPipeline) -> None:
        """Start `pipe`, turning "no device" and a hang into one PluginError that lists devices."""
        want = self.opts["device"] or "any OAK device"
        try:
            open_within(pipe.start, self.opts["open_timeout_s"], release=pipe.stop,
                        name="depthai-open")
        except OpenTimeout:
            raise PluginError(f"depthai: {want} did not start within "
                              f"{self.opts['open_timeout_s']:g} s; {self._devices_text(pipe)}") \
                from None
        except Exception as exc:  # noqa: BLE001 - whatever depthai raised, with the devices
            raise PluginError(f"depthai: cannot open {want}: {exc}; "
                              f"{self._devices_text(pipe)}") from None

    @staticmethod
    def _devices_text(pipe: OakPipeline) -> str:
        try:
            found = pipe.list_devices()
        except Exception as exc:  # noqa: BLE001 - listing is a courtesy in an error message
            return f"listing devices failed: {exc}"
        return f"devices found: {', '.join(found) if found else 'none'}"

    @staticmethod
    def _measure_clock_offset(pipe: OakPipeline) -> int:
        """dai.Clock − monotonic_ns, from the tightest of a few bracketed reads."""
        best: tuple[int, int] | None = None
        for _ in range(5):
            before = time.monotonic_ns()
            now = td_ns(pipe.clock_now())
            after = time.monotonic_ns()
            sample = (after - before, now - (before + after) // 2)
            best = sample if best is None or sample[0] < best[0] else best
        assert best is not None
        offset = best[1]
        if abs(offset) <= CLOCK_TOLERANCE_NS:
            return 0
        log.warning("depthai clock differs from time.monotonic_ns by %.3f ms; correcting",
                    offset / 1e6)
        return offset

    def close(self) -> None:
        pipe, self._pipe = self._pipe, None
        if pipe is not None:
            try:
                pipe.stop()
            except Exception as exc:  # noqa: BLE001 - closing a lost device may fail; it is gone
                log.debug("depthai stop failed: %s", exc)

    # -- frames --------------------------------------------------------------------------------

    def read(self, timeout_s: float) -> Frame | None:
        pipe = self._pipe
        if pipe is None:
            raise PluginError("depthai: read() before open()")
        try:
            msg = pipe.queue.get(timedelta(seconds=max(timeout_s, 0.0)))
        except pipe.closed_errors as exc:
            raise DeviceLost(f"depthai {pipe.device_id}: {exc}") from None
        arrival_ns = time.monotonic_ns()
        if msg is None:
            if not pipe.is_running():
                raise DeviceLost(f"depthai {pipe.device_id}: pipeline stopped")
            return None
        colour = msg["color"] if self.opts["depth"] else msg
        seq = colour.getSequenceNum()
        if self._last_seq is not None:
            if seq > self._last_seq + 1:
                self.n_dropped += seq - self._last_seq - 1
            elif seq <= self._last_seq:
                log.warning("depthai %s: sequence went back from %d to %d", pipe.device_id,
                            self._last_seq, seq)
        self._last_seq = seq
        t_ns = td_ns(colour.getTimestamp()) - self._clock_offset_ns
        device_t_ns = td_ns(colour.getTimestampDevice())
        image = colour.getCvFrame()
        depth = msg["depth"].getFrame() if self.opts["depth"] else None
        if self._K is None:
            self._K = self._intrinsics(pipe, colour, image.shape[1], image.shape[0])
        self.n_frames += 1
        self._arrivals.arrived(t_ns, arrival_ns)
        self.ctx.emit_clock_pair(ClockPair(clock=f"depthai:{pipe.device_id}",
                                           device_t=float(device_t_ns), host_t_ns=arrival_ns))
        return Frame(image=image, t_ns=t_ns, seq=seq, device_t_ns=device_t_ns, depth_mm=depth,
                     intrinsics=self._K)

    def _intrinsics(self, pipe: OakPipeline, colour: Any, width: int, height: int) -> np.ndarray | None:
        """K as the frame's own transformation carries it, else from the device calibration."""
        tr = colour.getTransformation()
        if tr is not None and tr.isValid():
            K = np.array(tr.getIntrinsicMatrix(), dtype=float)
            if not np.allclose(K, np.eye(3)):
                self._K_source = "frame"
                return K
        K = pipe.calibration_K(width, height)
        self._K_source = "device calibration" if K is not None else ""
        return K

    # -- reporting -----------------------------------------------------------------------------

    @property
    def fps(self) -> float:
        """The configured colour rate (what the recorder writes into the trial video's header)."""
        return float(self.opts["fps"])

    def health(self) -> SourceHealth:
        """Cumulative since the source was created; per trial, the recorder counts seq gaps."""
        return self._arrivals.health(self.n_frames, self.n_dropped)

    def info(self) -> dict[str, Any]:
        return {**self._info, "intrinsics_from": self._K_source or None,
                "K": self._K.tolist() if self._K is not None else None}


def _validate(options: dict[str, Any]) -> None:
    for key in ("width", "height", "queue_size", "mono_width", "mono_height"):
        if options[key] < 1:
            raise PluginError(f"depthai: {key} must be positive, not {options[key]}")
    if options["fps"] <= 0:
        raise PluginError(f"depthai: fps must be positive, not {options['fps']}")
    if options["search_timeout_s"] <= 0 or options["open_timeout_s"] <= 0:
        raise PluginError("depthai: search_timeout_s and open_timeout_s must be positive")


def _emulated_factory(options: dict[str, Any]) -> Callable[[], OakPipeline]:
    """A live-looking emulated OAK at the configured size and rate, streaming until closed."""
    from hil_mocks.fake_oak import Scenario, Segment, emulated_pipeline

    scenario = Scenario(segments=(Segment(n_frames=10**9, end="idle"),),
                        width=options["width"], height=options["height"], fps=options["fps"],
                        depth=options["depth"], host_t0_ns=None, realtime=True)
    return emulated_pipeline(options["emulate"], scenario, queue_size=options["queue_size"],
                             blocking=False)


def _factory(options: dict[str, Any], ctx: PluginContext) -> DepthAISource:
    _validate(options)
    if options["emulate"]:
        return DepthAISource(options, ctx, _emulated_factory(options))
    return DepthAISource(options, ctx, lambda: DepthAIPipeline(options))


@hookimpl
def register_sources(register: Any) -> None:
    missing = None
    if importlib.util.find_spec("depthai") is None:
        missing = "depthai is not installed: pip install 'edge-agent[depthai]'"
    register("depthai", _factory, options=OPTIONS, unavailable=missing,
             summary="Luxonis OAK colour (+ stereo depth aligned to it) on depthai 3.x")
