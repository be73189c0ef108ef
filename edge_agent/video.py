"""Trial video files: Motion-JPEG AVI plus a `frame,t_ns` CSV beside it (DESIGN §3).

Encoding runs in its own thread (JPEG encoding releases the GIL) so the recorder's loop never
waits for it. Video header and CSV are synced whenever the queue runs empty, and at least every
`SYNC_INTERVAL_S` while an encoder slower than the camera never empties it, so a killed process
leaves a playable video and the timestamps of every frame in it up to the last sync. Both files are
created exclusively: a file already there (another recording's) is an error in `error`,
never overwritten.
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


class VideoSink:
    def __init__(self, video_path: Path, timestamps_path: Path, fps: float) -> None:
        self.video_path = Path(video_path)
        self.timestamps_path = Path(timestamps_path)
        self.fps = fps
        self.error: str | None = None
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name=f"video-{self.video_path.stem}",
                                        daemon=True)
        self._thread.start()

    def write(self, image: np.ndarray, frame_index: int, t_ns: int) -> None:
        self._q.put((image, frame_index, t_ns))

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
                    image, index, t_ns = item
                    if writer is None:
                        h, w = image.shape[:2]
                        writer = MjpegAviWriter(self.video_path, self.fps, w, h)
                    writer.write(image)
                    csv.write(f"{index},{t_ns}\n")
                    if self._q.empty() or time.monotonic() - synced >= SYNC_INTERVAL_S:
                        writer.sync()
                        csv.flush()
                        synced = time.monotonic()
        except (OSError, ValueError) as exc:
            self.error = (f"{exc.filename}: already exists, not overwritten"
                          if isinstance(exc, FileExistsError) else str(exc))
            log.error("video %s: %s", self.video_path, self.error)
            while self._q.get() is not None:  # keep draining so the recorder never blocks
                pass
        finally:
            if writer is not None:
                try:
                    writer.close()
                except OSError as exc:
                    self.error = self.error or str(exc)
