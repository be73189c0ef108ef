"""`polhemus-liberty`: Polhemus Liberty / Patriot in binary continuous mode (PROTOCOLS §1.4).

Setup, never trusting what an earlier session left: `P` (leave continuous mode), flush, `F1`
(binary), `U1` (centimetres), `O*,9,11,2,7` (frame count, distortion, position, quaternion:
a 36-byte body), `C` (continuous). The tracker does not acknowledge these, so the setup waits
for the first valid record and fails with a clear message if none comes.

The records have no checksum, so the parser trusts nothing it has not checked: the preamble
(`LY`, `PA` or `LU`), the station (1 to 16; one that is not in `sensors` keeps its number as
its name, as the docs promise, rather than being thrown away as garbage), the initiating command
(`C` or `P`), the body size (exactly what the output list gives) and plausible values (finite,
within 10 m, a unit quaternion). A record that was cut short shows up as another record's
header inside its body, and the parser resynchronises there; garbage is skipped up to the next
preamble. Each kind of fault is counted in `stats` and logged once.

Timing: the frame count (item 9, at `frame_rate_hz`) is the device clock; (frame, read time of
the frame's first record) pairs go through the same `ClockFit` as the trigger box's counter.
Nothing guards the frame count itself, and one bit error in it must not become the newest
frame (every later record of that station would look repeated, and the clock would stop):
so each record's frame must fit what the last accepted frame and the host time elapsed since
predict (`DeviceClock.plausible`). One that does not is handed to the clock, which rejects it
(`implausible_counter`) or, when such frames keep agreeing with each other, starts over from
them (the frame before was the bad one). A real gap agrees with the host clock and is counted
as `dropped_frames`.
Positions are converted from cm to mm; `quality` is the distortion level (0 none, 1 minor,
2 significant).
"""

from __future__ import annotations

import math
import struct
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

from edge_agent.hookspecs import hookimpl
from edge_agent.plugins import Option
from edge_agent.types import DeviceLost, PluginContext, TrackerSample

from .sensor_names import sensor_map
from .serial_common import (DeviceClock, ProtocolError, SerialDevice,
                            clock_window_option, pyserial_missing, serial_options)

PREAMBLES = (b"LY", b"PA", b"LU")
COMMANDS = (ord("C"), ord("P"))  # the command that made a record: continuous or single
OUTPUT_LIST = "O*,9,11,2,7"
BODY = struct.Struct("<II3f4f")  # frame count, distortion, x y z (cm), qw qx qy qz
HEADER = 8
CM_TO_MM = 10.0
MAX_POSITION_CM = 1000.0
#: Seconds without a valid record, while streaming, after which the tracker counts as gone.
SILENCE_S = 2.0


@dataclass(slots=True)
class Record:
    station: int
    command: int
    error: int
    frame: int
    distortion: int
    x_cm: float
    y_cm: float
    z_cm: float
    qw: float
    qx: float
    qy: float
    qz: float
    t_ns: int  # host time of the read that completed the record


class LibertyParser:
    """Binary record stream → `Record`s, resynchronising on the preamble.

    `feed(data, t_ns)` takes the bytes of one read and the host time right after it; each
    record carries the time of the read that delivered its last byte. Faults are reported to
    `fault(kind, detail, n=1)`.
    """

    def __init__(self, fault: Any) -> None:
        self.fault = fault
        self._buf = bytearray()
        self._start = 0  # stream position of _buf[0]
        self._reads: deque[tuple[int, int]] = deque()  # (stream end position, t_ns) per read

    def _header_ok(self, at: int) -> bool | None:
        """Does a plausible header start at `at`? None when too few bytes to tell."""
        b = self._buf
        n = len(b)
        if b[at:at + 2] not in PREAMBLES:
            return False
        if at + 2 >= n:
            return None
        if not 1 <= b[at + 2] <= 16:
            return False
        if at + 3 >= n:
            return None
        if b[at + 3] not in COMMANDS:
            return False
        if at + HEADER > n:
            return None
        return struct.unpack_from("<H", b, at + 6)[0] == BODY.size

    def feed(self, data: bytes, t_ns: int) -> list[Record]:
        self._buf += data
        self._reads.append((self._start + len(self._buf), t_ns))
        out: list[Record] = []
        while True:
            # Fast path: in a clean stream the buffer starts with the next record's preamble.
            start = 0 if self._buf[:2] in PREAMBLES else self._find_preamble(0)
            if start < 0:
                keep = 1 if self._buf[-1:] in (b"L", b"P") else 0
                self._skip(len(self._buf) - keep, "garbage")
                break
            self._skip(start, "garbage")
            ok = self._header_ok(0)
            if ok is None:
                break
            if not ok:
                self.fault("bad_header", bytes(self._buf[:HEADER]))
                self._drop(2)
                continue
            end = HEADER + BODY.size
            if len(self._buf) < end:
                break
            # A record cut short: the next header begins inside this one's body.
            cut = self._inner_header(end)
            if cut is None:
                break  # a preamble near the end: wait for the bytes that settle it
            if cut > 0:
                self.fault("truncated_record", f"{cut} of {end} bytes")
                self._drop(cut)
                continue
            record = self._parse(end)
            self._drop(end)
            if record is not None:
                out.append(record)
        self._forget_reads()
        return out

    def _find_preamble(self, frm: int, before: int | None = None) -> int:
        """Start of the first preamble at `frm` or later (and before `before`), else -1."""
        b = self._buf
        limit = len(b) if before is None else min(len(b), before + 1)
        best = -1
        for p in PREAMBLES:
            i = b.find(p, frm, limit)
            if i >= 0:
                best, limit = i, i + 1  # another preamble only matters if it starts earlier
        return best

    def _inner_header(self, end: int) -> int | None:
        """Offset of a plausible header inside the candidate record, 0 if none, None if unsure."""
        if self._buf[end:end + 2] in PREAMBLES and self._header_ok(end):
            return 0  # the next record starts exactly where this one should end
        at = 2
        while (at := self._find_preamble(at, end)) >= 0:
            ok = self._header_ok(at)
            if ok:
                return at
            if ok is None:
                return None
            at += 1
        return 0

    def _parse(self, end: int) -> Record | None:
        b = self._buf
        station, command, error = b[2], b[3], b[4]
        values = BODY.unpack_from(b, HEADER)
        frame, distortion, x, y, z, qw, qx, qy, qz = values
        if error:
            self.fault("device_error", f"station {station} error 0x{error:02X}")
            return None
        floats = (x, y, z, qw, qx, qy, qz)
        norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz) if all(map(math.isfinite, floats)) else 0
        if abs(norm - 1) > 0.01 or max(abs(x), abs(y), abs(z)) > MAX_POSITION_CM or distortion > 2:
            self.fault("implausible_record", f"station {station} frame {frame}")
            return None
        pos = self._start + end - 1
        t_ns = next(t for stop, t in self._reads if stop > pos)
        return Record(station, command, error, frame, distortion, x, y, z, qw, qx, qy, qz, t_ns)

    def _skip(self, n: int, kind: str) -> None:
        if n > 0:
            self.fault(kind, bytes(self._buf[: min(n, 16)]), n=n)
            self._drop(n)

    def _drop(self, n: int) -> None:
        del self._buf[:n]
        self._start += n

    def _forget_reads(self) -> None:
        while len(self._reads) > 1 and self._reads[0][0] <= self._start:
            self._reads.popleft()


def _station(key: str) -> str:
    """"01" is station 1, as the records number it."""
    number = int(key)
    if not 1 <= number <= 16:
        raise ValueError(key)
    return str(number)


class PolhemusLiberty(SerialDevice):
    plugin_name = "polhemus-liberty"

    def __init__(self, options: dict[str, Any], ctx: PluginContext) -> None:
        super().__init__(options, ctx)
        self.sensors = sensor_map(options["sensors"], self.source, key=_station,
                                  key_kind="a station number from 1 to 16, such as \"1\"")
        self.frame_rate_hz: float = options["frame_rate_hz"]
        needed = self.frame_rate_hz * len(self.sensors or [1]) * (HEADER + BODY.size) * 10
        if needed > self.baudrate:
            self.log.info("%s: the stream needs %.0f bit/s, more than %d baud: fine over USB, "
                          "but on RS-232 frames will back up", self.source, needed, self.baudrate)
        self.clock = DeviceClock(self, self.frame_rate_hz, options["clock_window_s"])
        # per connection, set by _setup
        self._parser: LibertyParser
        self._frame = -1
        self._last_by_station: dict[int, int] = {}

    def _setup(self, ser: Any) -> None:
        ser.write(b"P")
        time.sleep(0.1)
        ser.reset_input_buffer()
        for command in ("F1", "U1", OUTPUT_LIST, "C"):
            ser.write(command.encode() + b"\r")
        # a new connection: a fresh parser, and no frame seen yet (the unit may have restarted)
        self._parser = LibertyParser(self.fault)
        self._frame = -1
        self._last_by_station.clear()
        deadline = time.monotonic() + SILENCE_S
        while time.monotonic() < deadline:
            if self._pump(ser):
                return
        raise ProtocolError(f"no Liberty records within {SILENCE_S:.0f} s after F1, U1, "
                            f"{OUTPUT_LIST}, C")

    def _teardown(self, ser: Any) -> None:
        ser.write(b"P")

    def _loop(self, ser: Any) -> None:
        last_record = time.monotonic()
        while not self._stop.is_set():
            if self._pump(ser):
                last_record = time.monotonic()
            elif time.monotonic() - last_record > SILENCE_S:
                raise DeviceLost(f"no valid record for {SILENCE_S:.0f} s")

    def _pump(self, ser: Any) -> bool:
        """Read what has arrived, stamped at the read; True when it completed a valid record."""
        data = ser.read(ser.in_waiting or 1)
        t = time.monotonic_ns()
        records = self._parser.feed(data, t) if data else []
        for r in records:
            self._record(r)
        return bool(records)

    def _record(self, r: Record) -> None:
        frame = self.clock.unwrap(r.frame, r.t_ns)
        if frame > self._frame or not self.clock.plausible(frame, r.t_ns):
            # A new frame, or one the clock rules out: the clock judges it, and may find that
            # the frame before was the bad one and start over from this one.
            verdict = self.clock.read(frame, r.t_ns)
            if verdict == "rejected":
                return
            if verdict == "restarted":
                self._last_by_station.clear()
            elif self._frame >= 0 and frame > self._frame + 1:
                self.fault("dropped_frames", f"{self._frame} -> {frame}", n=frame - self._frame - 1)
            self._frame = frame
            self._stats["frames"] += 1
        elif frame <= self._last_by_station.get(r.station, -1):
            self.fault("repeated_frame", f"station {r.station} frame {frame}")
            return
        self._last_by_station[r.station] = frame
        name = self.sensors.get(str(r.station), str(r.station))
        t_ns = self.clock.to_host(frame, r.t_ns)
        self._stats["samples"] += 1
        self.ctx.emit_sample(TrackerSample(
            name, t_ns, frame, r.x_cm * CM_TO_MM, r.y_cm * CM_TO_MM, r.z_cm * CM_TO_MM,
            r.qw, r.qx, r.qy, r.qz, float(r.distortion), 0))


@hookimpl
def register_trackers(register):
    register(
        "polhemus-liberty", PolhemusLiberty,
        options={
            **serial_options(115200),
            "sensors": Option(dict, {}, 'station → keypoint, e.g. { "1" = "thumb_tip" }'),
            "frame_rate_hz": Option(float, 240.0, "the tracker's update rate", above=0),
            **clock_window_option("frame-clock"),
        },
        summary="Polhemus Liberty/Patriot EM tracker (binary continuous mode)",
        unavailable=pyserial_missing(),
    )
