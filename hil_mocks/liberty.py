"""Polhemus Liberty emulator: binary continuous mode on a pseudo-terminal (PROTOCOLS §1.4).

It powers up as the real tracker does, in ASCII output and inches, so an agent that forgets
`F1` or `U1` gets visibly wrong data. Commands: `F0`/`F1` (format), `U0`/`U1` (inches/cm),
`O<st>,<items>` (output list; items 0 space, 1 CR/LF, 2 position, 4 Euler angles,
7 quaternion, 8 timestamp ms, 9 frame count, 11 distortion), `C` (continuous), `P`/`p`
without CR (stop continuous; one record per station when not streaming), `Q0` (reset the
frame count); `H`, `X`, `Y` are accepted and ignored.

Frames are paced by the *device* crystal (period = 1 / (rate_hz · (1 + drift_ppm·1e-6))).
Faults: `garbage_prob` (random bytes before a record), `truncate_prob` (a record cut short),
`drop_prob` (a whole frame lost: a frame-count gap), `error_prob` (error byte ≠ 0), and
`pace_baud` (bytes leave no faster than the line rate, which shows the 115200 ceiling).

Truth: `frame_time_ns(frame)`, `pose_mm(frame, station)` (exactly what an agent that converts
the float32 centimetres to mm gets) and `sent` (what happened to each frame's records).
"""

from __future__ import annotations

import math
import random
import struct
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from .pty_link import EmulatorThread

Pose = tuple[float, float, float, float, float, float, float]  # x, y, z mm; qw, qx, qy, qz
_UNIT_MM = {"in": 25.4, "cm": 10.0}
_ITEMS = frozenset({0, 1, 2, 4, 7, 8, 9, 11})


def default_pose(t_s: float, station: int) -> Pose:
    """Each sensor moves on its own ellipse and turns slowly about x."""
    phase = station * 1.3
    x = 300.0 + 80.0 * math.sin(2 * math.pi * 0.3 * t_s + phase)
    y = 50.0 * station + 40.0 * math.cos(2 * math.pi * 0.3 * t_s + phase)
    z = 150.0 + 20.0 * math.sin(2 * math.pi * 0.9 * t_s + phase)
    a = 0.6 * math.sin(2 * math.pi * 0.25 * t_s + phase)
    return (x, y, z, math.cos(a / 2), math.sin(a / 2), 0.0, 0.0)


@dataclass
class SentFrame:
    frame: int
    t_ns: int  # true host time of the frame
    outcome: dict[int, str] = field(default_factory=dict)  # station -> ok|dropped|truncated|error


class Liberty(EmulatorThread):
    """Emulated Polhemus Liberty (or Patriot, with preamble=b"PA")."""

    def __init__(self, port: str | Path | None = None, *, stations: tuple[int, ...] = (1, 2, 3),
                 rate_hz: float = 240.0, drift_ppm: float = 0.0, frame0: int = 0,
                 pose_fn: Callable[[float, int], Pose] = default_pose,
                 garbage_prob: float = 0.0, truncate_prob: float = 0.0,
                 drop_prob: float = 0.0, error_prob: float = 0.0,
                 pace_baud: int | None = None, preamble: bytes = b"LY", seed: int = 0) -> None:
        super().__init__(port, name="liberty")
        self.stations = tuple(stations)
        self.rate_hz = rate_hz
        self.drift_ppm = drift_ppm
        self.pose_fn = pose_fn
        self.garbage_prob, self.truncate_prob = garbage_prob, truncate_prob
        self.drop_prob, self.error_prob = drop_prob, error_prob
        self.pace_baud = pace_baud
        self.preamble = preamble
        self._rng = random.Random(seed)
        self.binary = False
        self.units = "in"
        self.output: dict[int, list[int]] = {s: [2, 4, 1] for s in self.stations}
        self.continuous = False
        self.t0_ns = time.monotonic_ns()
        self.frame0 = frame0
        self._next_frame = frame0
        self.sent: list[SentFrame] = []
        self.commands: list[bytes] = []
        self.counts = {"unknown": 0, "bytes_lost_to_pacing": 0}
        self._rx = b""
        self._wire_free_ns = 0
        self._out: deque[tuple[int, bytes]] = deque()

    # -- truth -------------------------------------------------------------------------------

    def frame_time_ns(self, frame: int) -> int:
        return self.t0_ns + round((frame - self.frame0) * 1e9 / (self.rate_hz * (1 + self.drift_ppm * 1e-6)))

    def _frame_at(self, host_ns: int) -> int:
        return self.frame0 + math.floor((host_ns - self.t0_ns) / 1e9 * self.rate_hz
                                        * (1 + self.drift_ppm * 1e-6))

    def _pose_wire(self, frame: int, station: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
        x, y, z, qw, qx, qy, qz = self.pose_fn(frame / self.rate_hz, station)
        k = _UNIT_MM[self.units]
        pos = struct.unpack("<3f", struct.pack("<3f", x / k, y / k, z / k))
        quat = struct.unpack("<4f", struct.pack("<4f", qw, qx, qy, qz))
        return pos, quat

    def pose_mm(self, frame: int, station: int, units: str = "cm") -> Pose:
        """What the agent should report: the float32 on the wire, scaled to mm."""
        saved, self.units = self.units, units
        try:
            pos, quat = self._pose_wire(frame, station)
        finally:
            self.units = saved
        k = _UNIT_MM[units]
        return (pos[0] * k, pos[1] * k, pos[2] * k, *quat)

    # -- commands ----------------------------------------------------------------------------

    def _on_bytes(self, data: bytes, t_ns: int) -> None:
        self._rx += data
        while self._rx:
            if self._rx[:1] in (b"P", b"p"):
                self._rx = self._rx[1:]
                self.commands.append(b"P")
                if self.continuous:
                    self.continuous = False
                else:
                    self._frame_records(self._frame_at(t_ns), t_ns, cmd=b"P")
                continue
            if b"\r" not in self._rx:
                break
            line, self._rx = self._rx.split(b"\r", 1)
            self._command(line.strip(b"\n "))

    def _command(self, line: bytes) -> None:
        self.commands.append(line)
        text = line.decode("ascii", "replace").upper()
        if text in ("F0", "F1"):
            self.binary = text == "F1"
        elif text in ("U0", "U1"):
            self.units = "cm" if text == "U1" else "in"
        elif text == "C":
            self.continuous = True
            self._next_frame = self._frame_at(time.monotonic_ns()) + 1
        elif text == "Q0":
            self.t0_ns, self.frame0 = time.monotonic_ns(), 0
            self._next_frame = 1
        elif text.startswith("O"):
            try:
                station_text, *items = text[1:].split(",")
                codes = [int(i) for i in items]
            except ValueError:
                self.counts["unknown"] += 1
                return
            if not codes or any(c not in _ITEMS for c in codes):
                self.counts["unknown"] += 1
                return
            targets = self.stations if station_text == "*" else (int(station_text),)
            for s in targets:
                self.output[s] = codes
        elif text[:1] in ("H", "X", "Y"):
            pass
        else:
            self.counts["unknown"] += 1

    # -- output ------------------------------------------------------------------------------

    def _record(self, frame: int, station: int, cmd: bytes, error: int) -> bytes:
        pos, quat = self._pose_wire(frame, station)
        t_ms = int((frame - self.frame0) * 1000 / self.rate_hz) & 0xFFFFFFFF
        if not self.binary:
            fields = [f"{v:9.4f}" for v in pos + quat]
            return f"{station:2d}{''.join(fields)}\r\n".encode()
        body = b""
        for code in self.output[station]:
            if code == 0:
                body += b" "
            elif code == 1:
                body += b"\r\n"
            elif code == 2:
                body += struct.pack("<3f", *pos)
            elif code == 4:
                body += struct.pack("<3f", *_euler_deg(quat))
            elif code == 7:
                body += struct.pack("<4f", *quat)
            elif code == 8:
                body += struct.pack("<I", t_ms)
            elif code == 9:
                body += struct.pack("<I", frame & 0xFFFFFFFF)
            elif code == 11:
                body += struct.pack("<I", 0)
        return self.preamble + bytes([station]) + cmd + bytes([error, 0]) \
            + struct.pack("<H", len(body)) + body

    def _frame_records(self, frame: int, t_ns: int, cmd: bytes = b"C") -> None:
        sent = SentFrame(frame, self.frame_time_ns(frame))
        self.sent.append(sent)
        if self.drop_prob and self._rng.random() < self.drop_prob:
            sent.outcome = {s: "dropped" for s in self.stations}
            return
        for s in self.stations:
            error = 0
            if self.error_prob and self._rng.random() < self.error_prob:
                error = 0x10
            record = self._record(frame, s, cmd, error)
            outcome = "error" if error else "ok"
            if self.garbage_prob and self._rng.random() < self.garbage_prob:
                self._write(bytes(self._rng.randrange(256) for _ in range(self._rng.randint(1, 30))))
            if self.truncate_prob and self._rng.random() < self.truncate_prob:
                record = record[: self._rng.randint(1, len(record) - 1)]
                outcome = "truncated"
            sent.outcome[s] = outcome
            self._write(record)

    def _write(self, data: bytes) -> None:
        if not self.pace_baud:
            self.link.write(data)
            return
        now = time.monotonic_ns()
        start = max(now, self._wire_free_ns)
        if start - now > 1e9:  # more than a second queued: the device's buffer overflows
            self.counts["bytes_lost_to_pacing"] += len(data)
            return
        self._wire_free_ns = start + int(len(data) * 10 * 1e9 / self.pace_baud)
        self._out.append((self._wire_free_ns, data))

    def _tick(self, now_ns: int) -> int | None:
        if self.continuous:
            while self.frame_time_ns(self._next_frame) <= now_ns:
                self._frame_records(self._next_frame, now_ns)
                self._next_frame += 1
        while self._out and self._out[0][0] <= now_ns:
            self.link.write(self._out.popleft()[1])
        deadlines = []
        if self.continuous:
            deadlines.append(self.frame_time_ns(self._next_frame))
        if self._out:
            deadlines.append(self._out[0][0])
        return min(deadlines) if deadlines else None


def _euler_deg(quat: tuple[float, ...]) -> tuple[float, float, float]:
    """Azimuth, elevation, roll (Z-Y-X) in degrees, as the Liberty's item 4 reports them."""
    w, x, y, z = quat
    az = math.degrees(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
    el = math.degrees(math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x)))))
    ro = math.degrees(math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)))
    return az, el, ro
