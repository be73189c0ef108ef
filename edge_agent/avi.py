"""A minimal Motion-JPEG AVI writer.

Why not `cv2.VideoWriter`: OpenCV's built-in MJPG encoder costs about 4 ms per 640×480 frame
on this class of machine, `cv2.imencode` (libjpeg-turbo) about 0.8 ms, and the recording
budget at 120 fps is 8 ms for everything. The container is plain RIFF/AVI 1.0 with an `idx1`
index, readable by OpenCV/FFmpeg and every player. The header's sizes and frame count are
rewritten on every `sync()`, so a file cut short by a killed process is still a valid AVI
holding every frame written before the last sync (players index it by scanning `movi`).
The file is created exclusively (`FileExistsError` if it exists): a recording never
overwrites a video.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import BinaryIO

import cv2
import numpy as np

_AVIF_HASINDEX = 0x10
_AVIIF_KEYFRAME = 0x10
#: RIFF sizes are 32-bit: an AVI 1.0 file, its index included, ends before 4 GiB.
MAX_FILE_BYTES = 2**32 - 1


class MjpegAviWriter:
    def __init__(self, path: Path, fps: float, width: int, height: int, quality: int = 90) -> None:
        self.path = Path(path)
        self.width, self.height, self.quality = width, height, quality
        self.rate = max(1, int(round(fps * 1000)))
        self.n_frames = 0
        self._index: list[tuple[int, int]] = []  # (offset from 'movi', size)
        self._max_chunk = 0
        self._f: BinaryIO = open(self.path, "xb")
        self._write_headers()

    def write(self, image: np.ndarray) -> None:
        if image.shape[1] != self.width or image.shape[0] != self.height:
            raise ValueError(f"frame is {image.shape[1]}x{image.shape[0]}, video is "
                             f"{self.width}x{self.height}")
        ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if not ok:
            raise OSError(f"{self.path}: JPEG encoding failed")
        size = jpeg.size
        end = self._f.tell() + 8 + size + size % 2 + 8 + 16 * (len(self._index) + 1)
        if end > MAX_FILE_BYTES:  # the file as it stands stays a valid AVI of the frames so far
            raise OSError(f"{self.path}: the video reached the 4 GiB limit of an AVI file at "
                          f"frame {self.n_frames}; later frames have no video")
        offset = self._f.tell() - self._movi_fourcc_at
        self._f.write(b"00dc" + struct.pack("<I", size))
        self._f.write(jpeg)  # the encoder's buffer as it is, not copied into bytes
        if size % 2:
            self._f.write(b"\0")
        self._index.append((offset, size))
        self._max_chunk = max(self._max_chunk, size)
        self.n_frames += 1

    def sync(self) -> None:
        """Make the file on disk a valid AVI of the frames written so far."""
        end = self._f.tell()
        self._patch_sizes(end, end)
        self._f.flush()

    def close(self) -> None:
        if self._f.closed:
            return
        movi_end = self._f.tell()
        self._f.write(b"idx1" + struct.pack("<I", 16 * len(self._index)))
        for offset, size in self._index:
            self._f.write(b"00dc" + struct.pack("<III", _AVIIF_KEYFRAME, offset, size))
        self._patch_sizes(movi_end, self._f.tell())
        self._f.close()

    # -- layout --------------------------------------------------------------------------

    def _write_headers(self) -> None:
        f = self._f
        f.write(b"RIFF\0\0\0\0AVI ")
        strl = self._chunk(b"strh", self._strh(0)) + self._chunk(b"strf", self._strf())
        hdrl_body = b"hdrl" + self._chunk(b"avih", self._avih(0)) + \
            b"LIST" + struct.pack("<I", 4 + len(strl)) + b"strl" + strl
        self._hdrl_at = f.tell()
        f.write(b"LIST" + struct.pack("<I", len(hdrl_body)) + hdrl_body)
        self._avih_at = self._hdrl_at + 12 + 8  # LIST hdr + 'hdrl', then 'avih' + size
        self._strh_at = self._avih_at + 56 + 12 + 8  # avih body, LIST strl hdr, 'strh' + size
        self._movi_list_at = f.tell()
        f.write(b"LIST\0\0\0\0")
        self._movi_fourcc_at = f.tell()
        f.write(b"movi")

    def _patch_sizes(self, movi_end: int, file_end: int) -> None:
        f = self._f
        here = f.tell()
        f.seek(4)
        f.write(struct.pack("<I", file_end - 8))
        f.seek(self._avih_at)
        f.write(self._avih(self.n_frames))
        f.seek(self._strh_at)
        f.write(self._strh(self.n_frames))
        f.seek(self._movi_list_at + 4)
        f.write(struct.pack("<I", movi_end - self._movi_list_at - 8))
        f.seek(here)

    def _avih(self, n_frames: int) -> bytes:
        us_per_frame = int(round(1e9 / self.rate))
        return struct.pack("<14I", us_per_frame, 0, 0, _AVIF_HASINDEX, n_frames, 0, 1,
                           self._max_chunk, self.width, self.height, 0, 0, 0, 0)

    def _strh(self, n_frames: int) -> bytes:
        return (b"vidsMJPG" + struct.pack("<IHHIIIIIIiI", 0, 0, 0, 0, 1000, self.rate, 0,
                                          n_frames, self._max_chunk, -1, 0)
                + struct.pack("<4h", 0, 0, self.width, self.height))

    def _strf(self) -> bytes:
        return struct.pack("<IiiHH4sIiiII", 40, self.width, self.height, 1, 24, b"MJPG",
                           self.width * self.height * 3, 0, 0, 0, 0)

    @staticmethod
    def _chunk(fourcc: bytes, body: bytes) -> bytes:
        return fourcc + struct.pack("<I", len(body)) + body + (b"\0" if len(body) % 2 else b"")
