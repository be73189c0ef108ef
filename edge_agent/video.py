"""Trial video files: Motion-JPEG AVI plus a `frame,t_ns` CSV beside it (DESIGN §3).

Encoding runs in its own thread (JPEG encoding releases the GIL) so the recorder's loop never
waits for it. Video header and CSV are synced whenever the queue runs empty, and at least every
`SYNC_INTERVAL_S` while an encoder slower than the camera never empties it, so a killed process
leaves a playable video and the timestamps of every frame in it up to the last sync. Both files are
created exclusively: a file already there (another recording's) is an error in `error`,
never overwritten.

The frames waiting for the encoder are bounded (`MAX_QUEUED_BYTES`). Unbounded, an encoder slower
than the camera (a 1280×720 frame takes milliseconds to JPEG-encode, a 200 fps OAK gives one every
5 ms) held every frame of the trial in memory until the box ran out of it. Past the bound a frame
is left out of the video and counted in `n_left_out`; the recorder stores its frame row, keypoints
and points as always. The timestamps CSV describes the video as it is: row `frame` is the video's
frame of that number, and its `t_ns` is the frame's stamp, which finds its row in the database.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from pathlib import Path

import numpy as np

from .avi import MjpegAviWriter

log = logging.getLogger(__name__)

SYNC_INTERVAL_S = 0.5
#: How long closing waits for the encoder to catch up before the trial says its video is short.
CLOSE_TIMEOUT_S = 30.0
#: Raw image bytes that may wait for the encoder: about 4.9 s of 640×480 at 60 fps, 0.5 s of
#: 1280×720 at 200 fps; enough to ride out a stalled disk, not enough to exhaust a clinic box.
MAX_QUEUED_BYTES = 256 * 1024 * 1024


class VideoSink:
    def __init__(self, video_path: Path, timestamps_path: Path, fps: float) -> None:
        self.video_path = Path(video_path)
        self.timestamps_path = Path(timestamps_path)
        self.fps = fps
        self.error: str | None = None
        self.n_left_out = 0  # frames not queued: the encoder was MAX_QUEUED_BYTES behind
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._queued_bytes = 0
        self._queued_lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name=f"video-{self.video_path.stem}",
                                        daemon=True)
        self._thread.start()

    def write(self, image: np.ndarray, t_ns: int) -> None:
        with self._queued_lock:
            if self._queued_bytes + image.nbytes > MAX_QUEUED_BYTES:
                self.n_left_out += 1
                if self.n_left_out == 1:
                    log.warning("video %s: the encoder is %d MiB of frames behind the camera; "
                                "frames are left out of the video until it catches up",
                                self.video_path, MAX_QUEUED_BYTES >> 20)
                return
            self._queued_bytes += image.nbytes
        self._q.put((image, t_ns))

    def _dequeued(self, image: np.ndarray) -> None:
        with self._queued_lock:
            self._queued_bytes -= image.nbytes

    def close(self) -> None:
        self._q.put(None)
        self._thread.join(timeout=CLOSE_TIMEOUT_S)
        if self._thread.is_alive():
            self.error = self.error or (
                f"{self.video_path}: still encoding {CLOSE_TIMEOUT_S:g} s after the trial ended "
                "(the encoder is slower than the camera); the video may end early")

    def _run(self) -> None:
        writer = None
        try:
            with open(self.timestamps_path, "x", encoding="ascii", newline="") as csv:
                csv.write("frame,t_ns\n")
                synced = time.monotonic()
                while True:
                    item = self._q.get()
                    if item is None:
                        break
                    image, t_ns = item
                    self._dequeued(image)
                    if writer is None:
                        h, w = image.shape[:2]
                        writer = MjpegAviWriter(self.video_path, self.fps, w, h)
                    csv_row = f"{writer.n_frames},{t_ns}\n"  # the number this frame gets
                    writer.write(image)
                    csv.write(csv_row)
                    if self._q.empty() or time.monotonic() - synced >= SYNC_INTERVAL_S:
                        writer.sync()
                        csv.flush()
                        synced = time.monotonic()
        except (OSError, ValueError) as exc:
            self.error = (f"{exc.filename}: already exists, not overwritten"
                          if isinstance(exc, FileExistsError) else str(exc))
            log.error("video %s: %s", self.video_path, self.error)
            while (item := self._q.get()) is not None:  # drained, so the recorder never blocks
                self._dequeued(item[0])
        finally:
            if writer is not None:
                try:
                    writer.close()
                except OSError as exc:
                    self.error = self.error or str(exc)
