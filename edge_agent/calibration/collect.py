"""Recording laser-calibration samples: tool pose from a tracker, spot pixel from a camera.

A sample is taken only while the tool is at rest (the tracked pose stayed within a tolerance
over a window) and after it moved to a new pose, and the spot comes from a frame taken inside
that rest window; so tracker and camera latency do not matter, and the pose is the mean over
the window, which averages the tracker noise. Each sample is appended to the CSV (and
flushed) as soon as it is taken: stopping half-way keeps everything recorded so far.
"""

from __future__ import annotations

import csv
import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..types import Frame, TrackerSample
from .laser import CSV_COLUMNS, csv_row, nearest_rotation, quat_to_matrix, rotation_angle

DIRECTIONS = 3
POSITIONS = 3


class CollectError(RuntimeError):
    """Collection cannot go on (no tracker data, no spot, the tool never came to rest)."""


@dataclass(frozen=True)
class Step:
    plane: int  # 1-based
    group: int  # 1-based, over all planes
    orientation: int  # 1-based within the plane
    direction: int  # 0 for the start pose, else 1..3
    position: int  # 0 for the start pose, else 1..3

    @property
    def prompt(self) -> str:
        where = f"plane {self.plane}, orientation {self.orientation}"
        if self.direction == 0:
            return (f"{where}: turn the tool to a new orientation, aim the dot at the plane and "
                    "hold still (start pose)")
        return (f"{where}: translate without turning along direction {self.direction} of "
                f"{DIRECTIONS}, position {self.position} of {POSITIONS}, and hold still")


def protocol_steps(n_planes: int, orientations: int) -> list[Step]:
    """Per orientation a start pose and three directions × three positions (DESIGN §10)."""
    steps, group = [], 0
    for plane in range(1, n_planes + 1):
        for o in range(1, orientations + 1):
            group += 1
            steps.append(Step(plane, group, o, 0, 0))
            steps += [Step(plane, group, o, d, m) for d in range(1, DIRECTIONS + 1)
                      for m in range(1, POSITIONS + 1)]
    return steps


@dataclass
class RestPose:
    R: np.ndarray
    p_mm: np.ndarray
    t_from_ns: int
    t_to_ns: int


class PoseBuffer:
    """Recent samples of one tracker sensor; fed from the tracker's thread."""

    def __init__(self, sensor: str | None = None, keep_s: float = 5.0) -> None:
        self.sensor = sensor
        self.keep_ns = int(keep_s * 1e9)
        self._samples: deque[TrackerSample] = deque()
        self._lock = threading.Lock()
        self.seen: set[str] = set()

    def on_sample(self, s: TrackerSample) -> None:
        with self._lock:
            self.seen.add(s.sensor)
            if self.sensor is None:
                self.sensor = s.sensor
            if s.sensor != self.sensor:
                return
            self._samples.append(s)
            while self._samples and s.t_ns - self._samples[0].t_ns > self.keep_ns:
                self._samples.popleft()

    def latest_t_ns(self) -> int | None:
        with self._lock:
            return self._samples[-1].t_ns if self._samples else None

    def rest(self, window_s: float, tol_mm: float, tol_deg: float) -> RestPose | None:
        """The mean pose if the newest `window_s` of samples stayed within the tolerances."""
        with self._lock:
            if not self._samples:
                return None
            end = self._samples[-1].t_ns
            recent = [s for s in self._samples if end - s.t_ns <= window_s * 1e9]
            covered = len(recent) < len(self._samples)
        if len(recent) < 3 or not covered:
            return None
        p = np.array([[s.x_mm, s.y_mm, s.z_mm] for s in recent])
        if np.max(np.linalg.norm(p - p.mean(axis=0), axis=1)) > tol_mm:
            return None
        Rs = [quat_to_matrix([s.qw, s.qx, s.qy, s.qz]) for s in recent]
        R = nearest_rotation(np.mean(Rs, axis=0))
        if max(math.degrees(rotation_angle(R.T @ Ri)) for Ri in Rs) > tol_deg:
            return None
        return RestPose(R, p.mean(axis=0), recent[0].t_ns, end)


class SamplesWriter:
    """The samples CSV, one row appended and flushed per sample."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.fh = path.open("w", newline="", encoding="utf-8")
        self.csv = csv.writer(self.fh)
        self.csv.writerow(CSV_COLUMNS)
        self.fh.flush()
        self.n = 0

    def add(self, step: Step, pose: RestPose, uv: tuple[float, float]) -> None:
        self.n += 1
        self.csv.writerow(csv_row(str(self.n), step.plane, step.group, pose.R, pose.p_mm, uv))
        self.fh.flush()

    def close(self) -> None:
        self.fh.close()


class Collector:
    """Walks the operator (or a scripted rig) through the protocol."""

    def __init__(self, source: Any, detector: Any, poses: PoseBuffer, *, say: Callable[[str], None],
                 wait_enter: Callable[[], bool] | None = None, rest_s: float = 0.5,
                 tol_mm: float = 0.5, tol_deg: float = 0.3, min_move_mm: float = 2.0,
                 min_turn_deg: float = 2.0, step_timeout_s: float = 60.0,
                 pure_translation_deg: float = 1.5) -> None:
        self.source, self.detector, self.poses = source, detector, poses
        self.say, self.wait_enter = say, wait_enter
        self.rest_s, self.tol_mm, self.tol_deg = rest_s, tol_mm, tol_deg
        self.min_move_mm, self.min_turn_deg = min_move_mm, min_turn_deg
        self.step_timeout_s = step_timeout_s
        self.pure_translation_deg = pure_translation_deg
        self.frames: deque[Frame] = deque(maxlen=8)
        self.image_size: tuple[int, int] | None = None

    def run(self, steps: list[Step], writer: SamplesWriter) -> int:
        previous: RestPose | None = None
        start_of_group: dict[int, RestPose] = {}
        for i, step in enumerate(steps, 1):
            if step.direction == 0 and step.orientation == 1 and step.plane > 1:
                self.say(f"move or replace the plane for plane {step.plane}")
            self.say(f"[{i}/{len(steps)}] {step.prompt}"
                     + (" — press Enter" if self.wait_enter else ""))
            if self.wait_enter is not None and not self.wait_enter():
                raise CollectError(f"stopped by the operator after {writer.n} samples")
            pose, uv = self.capture(previous)
            if step.direction == 0:
                start_of_group[step.group] = pose
            else:
                turned = math.degrees(rotation_angle(start_of_group[step.group].R.T @ pose.R))
                if turned > self.pure_translation_deg:
                    self.say(f"warning: sample {writer.n + 1}: the tool turned {turned:.1f}° "
                             "since the start pose; the protocol wants pure translations")
            writer.add(step, pose, uv)
            previous = pose
        return writer.n

    def _pump(self, timeout_s: float) -> None:
        frame = self.source.read(timeout_s)
        if frame is not None:
            self.frames.append(frame)
            h, w = frame.image.shape[:2]
            self.image_size = (w, h)

    def _moved(self, pose: RestPose, previous: RestPose | None) -> bool:
        if previous is None:
            return True
        return (np.linalg.norm(pose.p_mm - previous.p_mm) > self.min_move_mm
                or math.degrees(rotation_angle(previous.R.T @ pose.R)) > self.min_turn_deg)

    def capture(self, previous: RestPose | None) -> tuple[RestPose, tuple[float, float]]:
        """Wait for the tool to rest at a new pose, then take the spot from a frame taken
        during the rest."""
        deadline = time.monotonic() + self.step_timeout_s
        no_spot = 0
        while time.monotonic() < deadline:
            self._pump(0.05)
            last = self.poses.latest_t_ns()
            if last is None or time.monotonic_ns() - last > 1e9:
                raise CollectError("the tracker stopped sending samples for the tool sensor "
                                   f"{self.poses.sensor!r}")
            pose = self.poses.rest(self.rest_s, self.tol_mm, self.tol_deg)
            if pose is None or not self._moved(pose, previous):
                continue
            during = [f for f in self.frames if f.t_ns >= pose.t_from_ns]
            if not during:
                continue
            frame = during[-1]
            kp = self.detector.detect(frame).get("laser_spot")
            if kp is None:
                no_spot += 1
                if no_spot == 20:
                    self.say("no laser spot in view: aim the dot at the plane")
                continue
            # the frame must still be inside the rest: re-check now that it was used
            after = self.poses.rest(self.rest_s, self.tol_mm, self.tol_deg)
            if after is None or after.t_from_ns > frame.t_ns or not np.allclose(
                    after.p_mm, pose.p_mm, atol=self.tol_mm):
                continue
            return after, (kp.u_px, kp.v_px)
        raise CollectError(f"the tool did not come to rest at a new pose with the spot in view "
                           f"within {self.step_timeout_s:g} s")
