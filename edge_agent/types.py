"""Public types shared by the core and every plugin.

Plugins see only these types and the hook specifications; everything is in host-clock
nanoseconds (`t_ns`, from `time.monotonic_ns()`), millimetres and pixels, as DESIGN §3-§4 fix.
The plugin interfaces are `typing.Protocol`s so a third-party package needs no base class.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol, runtime_checkable

import numpy as np

CLINICAL_POINTS = ("thumb_tip", "index_tip", "wrist")

#: MediaPipe `HandLandmark` names in lower case, in landmark order (DESIGN §5).
HAND_LANDMARKS = (
    "wrist",
    "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip",
    "index_finger_mcp", "index_finger_pip", "index_finger_dip", "index_finger_tip",
    "middle_finger_mcp", "middle_finger_pip", "middle_finger_dip", "middle_finger_tip",
    "ring_finger_mcp", "ring_finger_pip", "ring_finger_dip", "ring_finger_tip",
    "pinky_mcp", "pinky_pip", "pinky_dip", "pinky_tip",
)

#: Ball names of the study's marker glove (DESIGN §9).
MARKER_NAMES = ("thumb_tip", "index_tip", "wrist", "dorsum_1", "dorsum_2")

#: Clinical aliases: a detector may name a point either way.
ALIASES = {"index_finger_tip": "index_tip"}

#: Every point name the core knows: what an EM sensor may be named, so that its samples line
#: up with a detector's points.
KEYPOINT_NAMES = frozenset(HAND_LANDMARKS) | frozenset(MARKER_NAMES) | frozenset(ALIASES.values())


@dataclass(slots=True)
class Frame:
    """One image from a source, stamped on the host clock when it was read."""

    image: np.ndarray  # H×W×3 BGR uint8
    t_ns: int  # host monotonic ns at the moment of reading (or mapped from the device)
    seq: int  # source sequence number; gaps mean drops
    device_t_ns: int | None = None  # device/driver timestamp, raw, when the source has one
    depth_mm: np.ndarray | None = None  # H×W uint16/float depth aligned to image, if any
    truth: dict[str, Any] | None = None  # ground truth from synthetic sources only
    #: 3×3 intrinsic matrix K (px) of `image` when the source knows it (OAK device calibration);
    #: estimators prefer a calibration file when they are given one.
    intrinsics: np.ndarray | None = None


@dataclass(slots=True)
class Keypoint2D:
    """A detected image point; `radius_px` is the apparent radius of a ball marker."""

    name: str
    u_px: float
    v_px: float
    confidence: float = 1.0
    radius_px: float | None = None


@dataclass(slots=True)
class Keypoints2D:
    """Everything a detector found in one frame."""

    t_ns: int
    seq: int
    points: dict[str, Keypoint2D] = field(default_factory=dict)
    #: Optional metric model points in a hand frame (mm), e.g. MediaPipe world landmarks.
    world_mm: dict[str, tuple[float, float, float]] | None = None
    #: Which of the subject's hands the points belong to, "left" or "right" (camera image not
    #: mirrored), and the detector's confidence in that label in [0, 1]; None when the
    #: detector does not tell hands apart.
    hand: str | None = None
    hand_score: float | None = None

    def get(self, name: str) -> Keypoint2D | None:
        return self.points.get(name) or self.points.get(_reverse_alias(name))


@dataclass(slots=True)
class Point3D:
    """A 3D point in the camera frame (mm) with a quality in [0, 1]."""

    name: str
    x_mm: float
    y_mm: float
    z_mm: float
    quality: float = 1.0

    def as_array(self) -> np.ndarray:
        return np.array([self.x_mm, self.y_mm, self.z_mm])


@dataclass(slots=True)
class Points3D:
    """3D points of one frame; a point an estimator could not place is simply absent."""

    t_ns: int
    seq: int
    points: dict[str, Point3D] = field(default_factory=dict)


@dataclass(slots=True)
class Event:
    """A trigger event (DESIGN §6). `device_t_us` is the raw, unwrapped device counter."""

    kind: str
    t_ns: int
    seq: int | None = None
    device_t_us: int | None = None
    source: str = ""
    detail: str = ""


@dataclass(slots=True)
class TrackerSample:
    """One EM sensor sample on the host clock; quaternion is (w, x, y, z)."""

    sensor: str  # keypoint name the sensor is mapped to (or the raw id when unmapped)
    t_ns: int
    frame: int | None
    x_mm: float
    y_mm: float
    z_mm: float
    qw: float = 1.0
    qx: float = 0.0
    qy: float = 0.0
    qz: float = 0.0
    quality: float | None = None  # RMS error or distortion level, device-specific
    flags: int = 0  # device status bits (e.g. Aurora out-of-volume)


@dataclass(slots=True)
class ClockPair:
    """One raw (device, host) observation, stored so a clock map can be refitted later."""

    clock: str  # e.g. "serial-trigger:/dev/ttyACM0"
    device_t: float  # device units (µs, frame number, ns)
    host_t_ns: int
    kind: str = "read"  # "read" (arrival) or "probe" (ping midpoint)
    rtt_ns: int | None = None


@dataclass(slots=True)
class SourceHealth:
    fps: float
    n_frames: int
    n_dropped: int
    last_frame_age_s: float | None


@dataclass(slots=True)
class SessionInfo:
    id: int
    subject: str
    started_utc: str
    workdir: Path


@dataclass(slots=True)
class TrialInfo:
    id: int
    session_id: int
    index: int
    go_t_ns: int
    start_t_ns: int
    end_t_ns: int | None = None
    status: str = "recording"


class PluginContext:
    """What a plugin factory receives besides its options: where to put things, how to report.

    `emit_event`, `emit_sample` and `emit_clock_pair` are set by the recorder before devices
    start; a device plugin calls them from its own reader thread.
    """

    def __init__(
        self,
        *,
        config_dir: Path,
        data_dir: Path,
        emit_event: Callable[[Event], None] | None = None,
        emit_sample: Callable[[TrackerSample], None] | None = None,
        emit_clock_pair: Callable[[ClockPair], None] | None = None,
        logger: logging.Logger | None = None,
    ) -> None:
        self.config_dir = config_dir
        self.data_dir = data_dir
        self.emit_event = emit_event or (lambda event: None)
        self.emit_sample = emit_sample or (lambda sample: None)
        self.emit_clock_pair = emit_clock_pair or (lambda pair: None)
        self.log = logger or logging.getLogger("edge_agent")

    def resolve(self, path: str | Path) -> Path:
        """Config paths are relative to the config file's folder (DESIGN §8)."""
        p = Path(path).expanduser()
        return p if p.is_absolute() else self.config_dir / p


@runtime_checkable
class Source(Protocol):
    """A frame source. `read` returns None on timeout and raises `SourceEnded` at the end."""

    def open(self) -> None: ...
    def read(self, timeout_s: float) -> Frame | None: ...
    def close(self) -> None: ...


@runtime_checkable
class Detector(Protocol):
    def detect(self, frame: Frame) -> Keypoints2D: ...


@runtime_checkable
class Estimator(Protocol):
    def estimate(self, keypoints: Keypoints2D, frame: Frame) -> Points3D: ...


@runtime_checkable
class Device(Protocol):
    """A trigger box or tracker: started with a context whose emit_* it calls, then closed."""

    def start(self) -> None: ...
    def close(self) -> None: ...


@runtime_checkable
class Exporter(Protocol):
    def export(self, session_export: dict[str, Any], out: Path) -> None: ...


class SourceEnded(Exception):
    """Raised by `Source.read` when a finite source (a file) has no more frames."""


class DeviceLost(Exception):
    """A device stopped answering (unplugged); the recorder aborts the trial and retries."""


class PluginError(Exception):
    """A plugin cannot do what was asked; the message is shown to the user as is."""


def _reverse_alias(name: str) -> str:
    for long, short in ALIASES.items():
        if name == short:
            return long
    return ALIASES.get(name, name)


def canonical_name(name: str) -> str:
    """Map a detector's point name to the clinical name where one exists."""
    return ALIASES.get(name, name)
