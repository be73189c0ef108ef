"""`ndi-aurora`: NDI Aurora over the Combined API on a serial port (PROTOCOLS §1.3, DESIGN §7).

Session: probe at 9600 baud with `INIT:` (then at the configured rate, for a unit left there by
an earlier session, then a serial break and up to 7 s for `RESET`), `COMM` to the configured
rate, `PHSR:02` → `PINIT` for each handle, `PHSR:03` → `PENA` (dynamic), `TSTART`, then `BX`
polled faster than the frame rate, and on close `TSTOP` and `COMM` back to 9600 so the next
probe finds the unit where a freshly powered one would be. Every command carries a CRC-16/ARC
and every reply's CRC is checked; a reply that fails is counted and skipped, the stream
resynchronised by flushing the input.

Timing: `BX` returns the newest frame, so a frame first seen in a reply was measured before the
unit began to send that reply, and the reply cannot have left the unit later than its read
time minus its wire time at the line rate. That difference is a hard upper bound of the
frame's true time whatever the USB or scheduling latency (which only make it later), like a
trigger line's read time, and the same `ClockFit` finds the lower envelope. (The poll's send
time plus its wire time is *not* a bound: USB latency delays when the unit sees the poll, and a
frame measured meanwhile would land below the envelope.) Polls are dithered so their phase
against the frame clock keeps moving; otherwise the envelope would sit a constant fraction of
a poll late.

Samples: one `TrackerSample` per tool per new frame, `sensor` mapped through the `sensors`
option (handle such as "0A" → keypoint name; an unmapped handle keeps its id). A MISSING tool
still yields a sample, with NaN coordinates and the MISSING flag, so gaps are visible in the
data rather than silent. `flags` = the BX port status (bit 0x40 out of volume, 0x80 partially
in volume, ...) | handle status << 16 (`FLAG_MISSING`). `quality` is the tool's RMS error.
"""

from __future__ import annotations

import math
import random
import struct
import time
from typing import Any

from edge_agent.hookspecs import hookimpl
from edge_agent.plugins import Option
from edge_agent.types import DeviceLost, PluginContext, PluginError, TrackerSample

from .sensor_names import sensor_map
from .serial_common import (DeviceClock, ProtocolError, SerialDevice,
                            clock_window_option, pyserial_missing, serial_options)

COMM_CODES = {9600: "0", 14400: "1", 19200: "2", 38400: "3", 57600: "4", 115200: "5",
              921600: "6", 1228739: "7", 230400: "A"}
HANDLE_VALID, HANDLE_MISSING, HANDLE_DISABLED = 0x01, 0x02, 0x04
FLAG_OUT_OF_VOLUME = 0x40
FLAG_MISSING = HANDLE_MISSING << 16
ERROR_INVALID_IN_MODE = 0x0C
RESET_TIMEOUT_S = 7.0
MAX_REPLY_BODY = 4096
#: Polls in a row without a usable reply after which the unit counts as gone.
MAX_SILENT_POLLS = 10
#: Beyond its wire time, how long a BX body may lag its header (USB latency timers are 1-16 ms).
BODY_MARGIN_S = 0.05


def crc16(data: bytes, crc: int = 0) -> int:
    """CRC-16/ARC (reflected 0xA001, init 0): what NDI calls its CRC; not CCITT."""
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def frame_command(text: str) -> bytes:
    """`NAME:params` → bytes with CRC and CR; `NAME params` (no colon) is sent without CRC."""
    if ":" in text:
        return f"{text}{crc16(text.encode()):04X}\r".encode()
    return f"{text}\r".encode()


def check_ascii_reply(raw: bytes) -> str:
    """Strip and verify the CRC of an ASCII reply (without its CR); raise ProtocolError."""
    if len(raw) < 4:
        raise ProtocolError(f"reply too short: {raw!r}")
    text, crc_text = raw[:-4], raw[-4:]
    try:
        ok = int(crc_text, 16) == crc16(text)
    except ValueError:
        ok = False
    if not ok:
        raise BadCrc(f"bad CRC in reply {raw[:40]!r}")
    return text.decode("ascii", "replace")


class BadCrc(ProtocolError):
    pass


class NdiError(ProtocolError):
    def __init__(self, code: int, command: str) -> None:
        super().__init__(f"{command.split(':')[0]} answered ERROR{code:02X}")
        self.code = code


def parse_bx(body: bytes) -> tuple[list[tuple[int, int, tuple | None, int | None, int | None]], int]:
    """BX body (option 0x0001, optionally 0x0800) → [(handle, status, transform, port, frame)].

    `transform` is (q0, qx, qy, qz, tx, ty, tz, err) for a valid tool. Raises ValueError when
    the lengths do not add up.
    """
    if not body:
        raise ValueError("empty BX body")
    count, off, out = body[0], 1, []
    for _ in range(count):
        if off + 2 > len(body):
            raise ValueError("BX body ends inside a handle")
        handle, status = body[off], body[off + 1]
        off += 2
        if status == HANDLE_DISABLED:
            out.append((handle, status, None, None, None))
            continue
        if status not in (HANDLE_VALID, HANDLE_MISSING):
            raise ValueError(f"handle status 0x{status:02X}")
        transform = None
        if status == HANDLE_VALID:
            transform = struct.unpack_from("<8f", body, off)
            off += 32
        port_status, frame = struct.unpack_from("<II", body, off)
        off += 8
        out.append((handle, status, transform, port_status, frame))
    if off + 2 != len(body):
        raise ValueError(f"BX body is {len(body)} bytes, handles account for {off + 2}")
    (system_status,) = struct.unpack_from("<H", body, off)
    return out, system_status


def _port_handle(key: str) -> str:
    """"a" and "0A" are handle 0x0A, as the replies print it."""
    number = int(key, 16)
    if not 1 <= number <= 0xFF:
        raise ValueError(key)
    return f"{number:02X}"


class NdiAurora(SerialDevice):
    plugin_name = "ndi-aurora"

    def __init__(self, options: dict[str, Any], ctx: PluginContext) -> None:
        super().__init__(options, ctx)
        if self.baudrate not in COMM_CODES:
            raise PluginError(f"{self.source}: baudrate {self.baudrate} is not one the Aurora "
                              f"offers ({', '.join(map(str, sorted(COMM_CODES)))})")
        self.sensors = sensor_map(options["sensors"], self.source, key=_port_handle,
                                  key_kind="a port handle from 01 to FF in hex, such as \"0A\"")
        self.frame_rate_hz: float = options["frame_rate_hz"]
        self.poll_interval_s: float = options["poll_interval_s"]
        self.reply_timeout_s: float = options["reply_timeout_s"]
        self.clock = DeviceClock(self, self.frame_rate_hz, options["clock_window_s"])
        self.handles: list[str] = []
        self._last_frame: dict[int, int] = {}
        self._newest = -1
        self._rng = random.Random()
        self._bx = frame_command("BX:0801")

    # -- commands ----------------------------------------------------------------------------

    def _wire_ns(self, ser: Any, n_bytes: int) -> int:
        return int(n_bytes * 10 * 1e9 / ser.baudrate)

    def _read_until_cr(self, ser: Any, timeout_s: float) -> bytes | None:
        deadline = time.monotonic() + timeout_s
        buf = bytearray()
        while time.monotonic() < deadline:
            buf += ser.read(ser.in_waiting or 1)
            end = buf.find(b"\r")
            if end >= 0:
                return bytes(buf[:end])
            if len(buf) > MAX_REPLY_BODY:
                break
        return None

    def _command(self, ser: Any, text: str, *, timeout_s: float | None = None,
                 attempts: int = 3) -> str:
        """Send one ASCII command, return the verified reply text; NdiError on ERRORnn."""
        last: Exception | None = None
        for _ in range(attempts):
            ser.reset_input_buffer()
            self._write(ser, frame_command(text))
            raw = self._read_until_cr(ser, timeout_s or self.reply_timeout_s)
            if raw is None:
                last = ProtocolError(f"no reply to {text.split(':')[0]}")
                continue
            try:
                reply = check_ascii_reply(raw)
            except BadCrc as exc:
                self.fault("crc_error", exc)
                last = exc
                continue
            if reply.startswith("ERROR"):
                raise NdiError(int(reply[5:7] or "0", 16), text)
            return reply
        assert last is not None
        raise last

    def _init(self, ser: Any, baud: int) -> bool:
        ser.baudrate = baud
        try:
            self._command(ser, "INIT:", timeout_s=1.0, attempts=1)
            return True
        except NdiError as exc:
            if exc.code != ERROR_INVALID_IN_MODE:
                return False
        except ProtocolError:
            return False
        # Still tracking from an earlier session: stop, then INIT is valid.
        try:
            self._command(ser, "TSTOP:", timeout_s=1.0, attempts=1)
            self._command(ser, "INIT:", timeout_s=1.0, attempts=1)
            return True
        except ProtocolError:
            return False

    def _probe(self, ser: Any) -> None:
        for baud in dict.fromkeys((9600, self.baudrate)):
            if self._init(ser, baud):
                return
        # Last resort, as ndicapi does: a break resets the unit to 9600 and it says RESET.
        ser.baudrate = 9600
        ser.reset_input_buffer()
        ser.send_break(0.25)
        raw = self._read_until_cr(ser, RESET_TIMEOUT_S)
        if raw is not None:
            try:
                if check_ascii_reply(raw) == "RESET" and self._init(ser, 9600):
                    return
            except ProtocolError:
                pass
        raise ProtocolError(f"no NDI device answered INIT at 9600 or {self.baudrate} baud, "
                            "nor RESET after a break")

    def _phsr(self, ser: Any, option: str) -> list[str]:
        reply = self._command(ser, f"PHSR:{option}")
        try:
            count = int(reply[:2], 16)
        except ValueError:
            raise ProtocolError(f"PHSR reply {reply!r}") from None
        if len(reply) < 2 + 5 * count:
            raise ProtocolError(f"PHSR reply {reply!r} is short of {count} handles")
        return [reply[2 + 5 * i: 4 + 5 * i] for i in range(count)]

    # -- device ------------------------------------------------------------------------------

    def _setup(self, ser: Any) -> None:
        self._probe(ser)
        if ser.baudrate != self.baudrate:
            self._command(ser, f"COMM:{COMM_CODES[self.baudrate]}0000")
            time.sleep(0.1)  # the unit answers at the old rate, then switches
            ser.baudrate = self.baudrate
        for h in self._phsr(ser, "02"):
            self._command(ser, f"PINIT:{h}")
        for h in self._phsr(ser, "03"):
            self._command(ser, f"PENA:{h}D")
        self.handles = self._phsr(ser, "04")
        if not self.handles:
            raise ProtocolError("no tools are plugged in")
        for h in set(self.sensors) - set(self.handles):
            self.fault("configured_handle_absent", h)
        self._command(ser, "TSTART:")
        self._last_frame.clear()
        self._newest = -1

    def _teardown(self, ser: Any) -> None:
        for command in ("TSTOP:", "COMM:00000"):
            try:
                self._command(ser, command, attempts=1)
            except ProtocolError as exc:
                self.log.info("%s: %s on close: %s", self.source, command, exc)

    def _loop(self, ser: Any) -> None:
        silent = 0
        frame_s = 1.0 / self.frame_rate_hz
        cycle_s = 0.0  # smoothed poll round trip
        while not self._stop.is_set():
            sent = self._write(ser, self._bx)
            if self._read_bx(ser):
                silent = 0
            else:
                silent += 1
                if silent >= MAX_SILENT_POLLS:
                    raise DeviceLost(f"no usable BX reply in {silent} polls")
            took = (time.monotonic_ns() - sent) / 1e9
            cycle_s = took if not cycle_s else 0.9 * cycle_s + 0.1 * took
            # Dither, but never so much that a poll cycle nears a frame: BX only ever returns
            # the newest frame, so a late poll loses one.
            dither_s = min(self.poll_interval_s, max(0.0, 0.6 * frame_s - cycle_s))
            if dither_s:
                self._stop.wait(self._rng.uniform(0.0, dither_s))

    def _read_exact(self, ser: Any, n: int, timeout_s: float | None = None) -> bytes:
        """`n` bytes, or what came within the timeout (default `reply_timeout_s`) plus their
        wire time. A read is made after waking however late, so bytes already buffered are
        never left behind by a descheduled thread."""
        timeout_s = self.reply_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s + self._wire_ns(ser, n) / 1e9
        buf = bytearray()
        while len(buf) < n:
            buf += ser.read(n - len(buf))
            if time.monotonic() >= deadline:
                break
        return bytes(buf)

    def _resync(self, ser: Any) -> None:
        time.sleep(0.02)  # let the rest of a broken reply arrive, then drop it
        ser.reset_input_buffer()

    def _read_bx(self, ser: Any) -> bool:
        header = self._read_exact(ser, 6)
        if len(header) < 6:  # every reply, ERRORnn included, is longer than this
            self.fault("reply_timeout", f"{len(header)} bytes")
            self._resync(ser)
            return False
        if header[:2] != b"\xc4\xa5":
            if header.startswith(b"ERROR"):
                tail = self._read_until_cr(ser, self.reply_timeout_s) or b""
                raw = (header + tail).split(b"\r")[0]
                try:
                    text = check_ascii_reply(raw)
                except BadCrc as exc:
                    self.fault("crc_error", exc)
                    return False
                except ProtocolError as exc:
                    self.fault("garbage", exc)
                    return False
                code = int(text[5:7] or "0", 16)
                if code == ERROR_INVALID_IN_MODE:
                    raise ProtocolError("the unit left tracking mode (ERROR0C to BX); "
                                        "it was probably reset")
                self.fault("error_reply", text)
                return False
            self.fault("garbage", header)
            self._resync(ser)
            return False
        (length,) = struct.unpack_from("<H", header, 2)
        if struct.unpack_from("<H", header, 4)[0] != crc16(header[:4]) or length > MAX_REPLY_BODY:
            self.fault("crc_error", "BX header")
            self._resync(ser)
            return False
        # The body follows the header at wire speed: waiting the whole reply timeout for a
        # byte lost on the wire would cost a second of frames (BX returns only the newest)
        rest = self._read_exact(ser, length + 2, BODY_MARGIN_S)
        t_read = time.monotonic_ns()
        if len(rest) < length + 2:
            self.fault("truncated_reply", f"{len(rest)} of {length + 2} bytes")
            self._resync(ser)
            return False
        body = rest[:length]
        if struct.unpack_from("<H", rest, length)[0] != crc16(body):
            self.fault("crc_error", "BX body")
            return False
        try:
            handles, _system_status = parse_bx(body)
        except (ValueError, struct.error) as exc:
            self.fault("malformed_reply", exc)
            return False
        self._samples(handles, t_read - self._wire_ns(ser, len(header) + len(rest)))
        return True

    def _samples(self, handles: list, bound_ns: int) -> None:
        """Emit new frames; `bound_ns`: host time by which the unit had evaluated the poll."""
        self._stats["replies"] += 1
        frames = [f for _, _, _, _, f in handles if f is not None]
        if not frames:
            return
        base = max(frames)
        newest = self.clock.unwrap(base, bound_ns)
        if newest <= self._newest and self.clock.plausible(newest, bound_ns):
            self._stats["repeated_replies"] += 1  # polled faster than the frame rate: expected
            return
        # a new frame, or one the clock rules out: the clock judges it, and may find that the
        # frame before was the bad one and start over from this one (as the Liberty does)
        verdict = self.clock.read(newest, bound_ns)
        if verdict == "rejected":
            return
        if verdict == "restarted":
            self._last_frame.clear()
        elif self._newest >= 0 and newest > self._newest + 1:
            self.fault("missed_frames", f"{self._newest} -> {newest}", n=newest - self._newest - 1)
        self._newest = newest
        self._stats["frames"] += 1
        for handle, status, transform, port_status, frame in handles:
            if frame is None:
                continue
            unwrapped = newest - (base - frame)
            if unwrapped <= self._last_frame.get(handle, -1):
                continue
            self._last_frame[handle] = unwrapped
            name = self.sensors.get(f"{handle:02X}", f"{handle:02X}")
            t_ns = self.clock.to_host(unwrapped, bound_ns)
            flags = (port_status or 0) | (status << 16)
            if transform is None:
                self._stats["missing"] += 1
                sample = TrackerSample(name, t_ns, unwrapped, math.nan, math.nan, math.nan,
                                       math.nan, math.nan, math.nan, math.nan, None, flags)
            else:
                q0, qx, qy, qz, tx, ty, tz, err = transform
                if (port_status or 0) & FLAG_OUT_OF_VOLUME:
                    self._stats["out_of_volume"] += 1
                sample = TrackerSample(name, t_ns, unwrapped, tx, ty, tz, q0, qx, qy, qz,
                                       err, flags)
            self._stats["samples"] += 1
            self.ctx.emit_sample(sample)


@hookimpl
def register_trackers(register):
    register(
        "ndi-aurora", NdiAurora,
        options={
            **serial_options(115200),
            "sensors": Option(dict, {}, 'port handle → keypoint, e.g. { "0A" = "thumb_tip" }'),
            "frame_rate_hz": Option(float, 40.0, "the unit's measurement rate", above=0),
            "poll_interval_s": Option(float, 0.005, "longest random pause between BX polls",
                                      at_least=0),
            "reply_timeout_s": Option(float, 1.0, "how long to wait for a reply", above=0),
            **clock_window_option("frame-clock"),
        },
        summary="NDI Aurora EM tracker (Combined API, BX polling, CRC-checked)",
        unavailable=pyserial_missing(),
    )
