"""Source "file": a video file, with the host timestamps it was recorded with when present.

The recorder writes each trial's video beside a `frame,t_ns` CSV of host-clock stamps; replaying
that video must give back those stamps, not the container's nominal frame times, or speeds
computed offline would differ from the ones computed live (dropped frames, jitter). So the CSV
beside the video wins (`trial.timestamps.csv` or `trial.avi.timestamps.csv`). Without one,
times come from the container (`CAP_PROP_POS_MSEC`) and, where the container has none, from
frame index / fps; they start at t_ns = 0, since a file has no host clock of its own.
A frame the CSV has no row for is not given an invented time: the source ends there.

With `realtime = true` the file is replayed as a live camera: frames are handed out at their
recorded pace from `open()` on and stamped on the host clock of the replay (due time, as a
camera's arrival), the recorded time kept as `device_t_ns`. That is what `record` needs to
treat a file like a camera (GO cues and trial ends run on the host clock).
"""

from __future__ import annotations

import csv
import logging
import time
from pathlib import Path
from typing import Any

import cv2

from edge_agent.hookspecs import hookimpl
from edge_agent.plugins import Option
from edge_agent.source_health import ArrivalMeter
from edge_agent.types import Frame, PluginContext, PluginError, SourceEnded, SourceHealth

log = logging.getLogger(__name__)

OPTIONS = {
    "path": Option(str, help="video file, relative to the config file's folder"),
    "loop": Option(bool, False, "start again at the end (timestamps keep increasing)"),
    "realtime": Option(bool, False, "replay at the recorded pace, stamped on the host clock"),
    "start_ns": Option(int, 0, "realtime: host monotonic ns of the first frame (0: first read)"),
}


def timestamps_csv_for(video: Path) -> Path | None:
    """The timestamps CSV beside `video`, if there is one."""
    for candidate in (video.with_suffix(".timestamps.csv"), video.with_name(video.name + ".timestamps.csv")):
        if candidate.is_file():
            return candidate
    return None


def read_timestamps(path: Path) -> dict[int, int]:
    """`frame,t_ns` rows → {frame: t_ns}; a malformed file is a PluginError naming the line."""
    out: dict[int, int] = {}
    try:
        # a spreadsheet's byte-order mark is no part of the header
        with path.open(newline="", encoding="utf-8-sig") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if header is None or [h.strip() for h in header[:2]] != ["frame", "t_ns"]:
                raise PluginError(f"file: {path}:1: expected the header 'frame,t_ns', got {header!r}")
            for row in reader:
                if not row or not "".join(row).strip():
                    continue
                try:
                    out[int(row[0])] = int(row[1])
                except (ValueError, IndexError):
                    raise PluginError(f"file: {path}:{reader.line_num}: expected two integers "
                                      f"'frame,t_ns', got {','.join(row)!r}") from None
    except OSError as exc:
        raise PluginError(f"file: cannot read {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise PluginError(f"file: {path}: not UTF-8 text (byte 0x{exc.object[exc.start]:02X}); "
                          "save it as UTF-8") from None
    return out


class FileSource:
    def __init__(self, options: dict[str, Any], ctx: PluginContext) -> None:
        self.path = ctx.resolve(options["path"])
        self.loop = bool(options["loop"])
        self.realtime = bool(options["realtime"])
        self._pending: Frame | None = None
        self._replay_origin: tuple[int, int] | None = None  # (host ns, file ns) of frame 0
        self._start_ns = int(options["start_ns"])
        if not self.path.is_file():
            raise PluginError(f"file: no such video file: {self.path}")
        self.csv_path = timestamps_csv_for(self.path)
        self.timestamps = read_timestamps(self.csv_path) if self.csv_path else None
        self._cap: cv2.VideoCapture | None = None
        self._seq = 0  # across loops
        self._offset_ns = 0  # added to file times on each loop so that time keeps increasing
        self._first_file_ns: int | None = None
        self._last_ns: int | None = None
        self._fps = 0.0
        self._arrivals = ArrivalMeter()
        self._reset_position()

    def _reset_position(self) -> None:
        self._index = 0  # frame index within the file
        self._last_container_ns = -1
        self._container_times = True

    def open(self) -> None:
        self._open_capture()
        self._arrivals.restart()

    def _open_capture(self) -> None:
        self.close()
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise PluginError(f"file: cannot open {self.path} as a video (unknown format or "
                              "damaged file)")
        self._cap = cap
        self._fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self._reset_position()

    def read(self, timeout_s: float) -> Frame | None:
        if not self.realtime:
            return self._arrived(self._read_next())
        if self._pending is None:
            self._pending = self._read_next()
            if self._replay_origin is None:
                self._replay_origin = (self._start_ns or time.monotonic_ns(), self._pending.t_ns)
        host0, file0 = self._replay_origin
        due_ns = host0 + self._pending.t_ns - file0
        wait_s = (due_ns - time.monotonic_ns()) / 1e9
        if wait_s > timeout_s:
            time.sleep(max(timeout_s, 0.0))
            return None
        if wait_s > 0:
            time.sleep(wait_s)
        frame, self._pending = self._pending, None
        frame.device_t_ns, frame.t_ns = frame.t_ns, due_ns
        return self._arrived(frame)

    def _arrived(self, frame: Frame) -> Frame:
        self._arrivals.arrived(frame.t_ns)
        return frame

    def _read_next(self) -> Frame:
        if self._cap is None:
            raise PluginError("file: read() before open()")
        ok, image = self._cap.read()
        if not ok:
            if self._seq == 0:
                raise PluginError(f"file: {self.path} has no readable frames")
            if not self.loop or self._index == 0:
                raise SourceEnded(f"end of {self.path}")
            self._offset_ns = self._last_ns - self._first_file_ns + self._frame_interval_ns()
            self._open_capture()  # a loop goes on with the same stream: the meter keeps its stamps
            ok, image = self._cap.read()
            if not ok:
                raise SourceEnded(f"end of {self.path}")
        device_ns = self._container_ns(float(self._cap.get(cv2.CAP_PROP_POS_MSEC)))
        if self.timestamps is not None:
            if self._index not in self.timestamps:
                log.warning("file: %s has no timestamp for frame %d; ending there",
                            self.csv_path, self._index)
                raise SourceEnded(f"{self.csv_path} has no timestamp for frame {self._index}")
            file_ns = self.timestamps[self._index]
        else:
            file_ns = device_ns
        if self._first_file_ns is None:
            self._first_file_ns = file_ns
        frame = Frame(image=image, t_ns=self._offset_ns + file_ns, seq=self._seq, device_t_ns=device_ns)
        self._last_ns = frame.t_ns
        self._index += 1
        self._seq += 1
        return frame

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def health(self) -> SourceHealth:
        return self._arrivals.health(self._seq, 0)

    def info(self) -> dict[str, Any]:
        width = height = count = None
        if self._cap is not None:
            width = int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH))
            height = int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
            count = int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT))
        return {"plugin": "file", "path": str(self.path), "fps": self._fps, "width": width,
                "height": height, "frame_count": count, "loop": self.loop,
                "timestamps": str(self.csv_path) if self.csv_path else "container"}

    def _frame_interval_ns(self) -> int:
        return int(round(1e9 / self._fps)) if self._fps > 0 else 33_333_333

    def _container_ns(self, pos_ms: float) -> int:
        """The container's time of the frame just read. Some containers report 0 (or repeat
        a time) for every frame; from the first such frame on, frame index / fps is used."""
        ns = int(round(pos_ms * 1e6))
        if self._container_times and (self._index == 0 or ns > self._last_container_ns):
            self._last_container_ns = ns
            return ns
        if self._container_times:
            log.info("file: %s has no usable frame times; using frame / fps", self.path)
            self._container_times = False
        return self._index * self._frame_interval_ns()


@hookimpl
def register_sources(register) -> None:
    register("file", FileSource, options=OPTIONS,
             summary="video file; host timestamps from VIDEO.timestamps.csv when present")
