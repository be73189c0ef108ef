"""NDI Aurora emulator: the Combined API over a pseudo-terminal (PROTOCOLS §1.3).

What is modelled, because the agent must cope with it on real hardware:

* Line speed. The device starts at 9600 baud; `COMM` is answered at the old rate and then the
  device switches. The emulator reads the speed the agent set on its end of the pty and treats
  a mismatch as on a real line: bytes it receives are noise (ignored) and bytes it sends arrive
  as garbage. Replies are paced at the line rate (10 bits per byte), and a command is acted on
  only once its last byte would have arrived, so throughput and timing are the wire's.
* Every command and reply is CRC-16/ARC checked; `ERROR04` for a bad CRC, `ERROR01` for an
  unknown command, `ERROR0C` for a command that is invalid in the current mode (e.g. `BX`
  before `TSTART`; also `INIT` while tracking, which is this emulator's choice), `ERROR2B` for a
  handle that does not exist.
* Port handles go through PHSR → PINIT → PENA; `TSTART` starts the frame counter at `rate_hz`
  on the *device* crystal (`drift_ppm` fast), `BX` returns the newest frame (the same one when
  polled faster than the rate), `TSTOP` stops.
* Faults on demand: `set_missing(handle)`, `set_out_of_volume(handle)`, `corrupt_next(n)` (a
  flipped byte after the CRC was computed), `line_break()` (what a serial break does: reset to
  9600, send `RESETBE6F`; a pty cannot carry a real break, so tests call this where the agent
  sends one), `unplug()`/`replug()`.

Truth: `frame_time_ns(frame)` is the host time a frame was measured, `pose(frame, handle)` the
pose it reports (float32, exactly what goes on the wire), `served` every BX reply.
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

COMM_RATES = {"0": 9600, "1": 14400, "2": 19200, "3": 38400, "4": 57600, "5": 115200,
              "6": 921600, "7": 1228739, "A": 230400}

VALID, MISSING, DISABLED = 0x01, 0x02, 0x04
PORT_OCCUPIED, PORT_INITIALISED, PORT_ENABLED = 0x01, 0x10, 0x20
PORT_OUT_OF_VOLUME = 0x40

Pose = tuple[float, float, float, float, float, float, float]  # x, y, z mm; qw, qx, qy, qz


def crc16(data: bytes) -> int:
    """CRC-16/ARC, table-driven (the plugin has its own bitwise one: they check each other)."""
    crc = 0
    for b in data:
        crc = (crc >> 8) ^ _TABLE[(crc ^ b) & 0xFF]
    return crc


def _table() -> list[int]:
    out = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0xA001 if c & 1 else c >> 1
        out.append(c)
    return out


_TABLE = _table()


def default_pose(t_s: float, handle: str) -> Pose:
    """A hand-like motion: each tool circles at its own phase and turns about z."""
    phase = int(handle, 16) * 0.7
    x = 120.0 + 60.0 * math.sin(2 * math.pi * 0.4 * t_s + phase)
    y = -40.0 + 30.0 * math.cos(2 * math.pi * 0.4 * t_s + phase)
    z = -250.0 + 10.0 * math.sin(2 * math.pi * 1.1 * t_s)
    a = 0.5 * math.sin(2 * math.pi * 0.2 * t_s + phase)
    return (x, y, z, math.cos(a / 2), 0.0, 0.0, math.sin(a / 2))


@dataclass
class Served:
    eval_ns: int  # host time the device evaluated the BX
    frame: int
    status: dict[str, int] = field(default_factory=dict)
    corrupted: bool = False


class Aurora(EmulatorThread):
    """Emulated NDI Aurora system control unit with wired tools (no ROM files needed)."""

    def __init__(self, port: str | Path | None = None, *,
                 tools: tuple[str, ...] = ("0A", "0B", "0C"), rate_hz: float = 40.0,
                 drift_ppm: float = 0.0, frame0: int = 4_000_000_000,
                 pose_fn: Callable[[float, str], Pose] = default_pose,
                 start_baud: int = 9600, start_tracking: bool = False,
                 corrupt_prob: float = 0.0, seed: int = 0) -> None:
        super().__init__(port, name="aurora")
        self.tools = tuple(t.upper() for t in tools)
        self.rate_hz = rate_hz
        self.drift_ppm = drift_ppm
        self.frame0 = frame0
        self.pose_fn = pose_fn
        self.corrupt_prob = corrupt_prob
        self._rng = random.Random(seed)
        self.baud = start_baud
        self.mode = "setup"
        self.port_state = {h: PORT_OCCUPIED for h in self.tools}
        self.missing: set[str] = set()
        self.out_of_volume: set[str] = set()
        self._corrupt = 0
        self._track_t0_ns = 0
        self.served: list[Served] = []
        self.commands: list[tuple[int, str]] = []
        self.replies: list[bytes] = []
        self.counts = {"noise_bytes": 0, "bad_crc": 0, "unknown": 0, "resets": 0}
        self._rx = b""
        self._pending: deque[tuple[int, bytes]] = deque()  # (act-at ns, command) in order
        self._out: deque[tuple[int, bytes, int | None]] = deque()  # (write-at, chunk, new baud)
        if start_tracking:
            for h in self.tools:
                self.port_state[h] = PORT_OCCUPIED | PORT_INITIALISED | PORT_ENABLED
            self.mode = "tracking"
            self._track_t0_ns = time.monotonic_ns()

    # -- truth -------------------------------------------------------------------------------

    def frame_at(self, host_ns: int) -> int:
        elapsed = (host_ns - self._track_t0_ns) / 1e9
        return self.frame0 + math.floor(elapsed * self.rate_hz * (1 + self.drift_ppm * 1e-6))

    def frame_time_ns(self, frame: int) -> int:
        """Host time at which `frame` was measured."""
        per_frame_s = 1.0 / (self.rate_hz * (1 + self.drift_ppm * 1e-6))
        return self._track_t0_ns + round((frame - self.frame0) * per_frame_s * 1e9)

    def pose(self, frame: int, handle: str) -> Pose:
        """The pose reported for `handle` in `frame`, rounded to float32 as on the wire."""
        values = self.pose_fn((frame % (1 << 32)) / self.rate_hz, handle)
        return struct.unpack("<7f", struct.pack("<7f", *values))  # type: ignore[return-value]

    # -- fault knobs -------------------------------------------------------------------------

    def set_missing(self, handle: str, missing: bool = True) -> None:
        with self._lock:
            (self.missing.add if missing else self.missing.discard)(handle.upper())

    def set_out_of_volume(self, handle: str, out: bool = True) -> None:
        with self._lock:
            (self.out_of_volume.add if out else self.out_of_volume.discard)(handle.upper())

    def corrupt_next(self, n: int = 1) -> None:
        with self._lock:
            self._corrupt += n

    def line_break(self) -> None:
        """A serial break: reset to power-up state and announce it with RESET at 9600."""
        with self._lock:
            self._reset()
            self.counts["resets"] += 1
            self._out.clear()
            self._pending.clear()
            self._queue_reply(time.monotonic_ns() + 300_000_000, b"RESET")

    def _reset(self) -> None:
        self.baud = 9600
        self.mode = "setup"
        self.port_state = {h: PORT_OCCUPIED for h in self.tools}

    # -- wire --------------------------------------------------------------------------------

    def _wire_ns(self, n_bytes: int) -> int:
        return int(n_bytes * 10 * 1e9 / self.baud)

    def _on_bytes(self, data: bytes, t_ns: int) -> None:
        if self.link.host_baud() != self.baud:
            self.counts["noise_bytes"] += len(data)  # framing errors at the UART: lost
            return
        self._rx += data
        while b"\r" in self._rx:
            cmd, self._rx = self._rx.split(b"\r", 1)
            # Acted on when its last byte would have arrived over the wire.
            self._pending.append((t_ns + self._wire_ns(len(cmd) + 1), cmd))

    def _tick(self, now_ns: int) -> int | None:
        while self._pending and self._pending[0][0] <= now_ns and not self._out:
            act_ns, cmd = self._pending.popleft()
            self._command(cmd, act_ns)
        while self._out and self._out[0][0] <= now_ns:
            _, chunk, new_baud = self._out.popleft()
            if self.link.host_baud() != self.baud:
                chunk = bytes(self._rng.randrange(256) for _ in chunk)  # wrong rate: noise
            self.link.write(chunk)
            if new_baud is not None:
                self.baud = new_baud
        deadlines = [q[0][0] for q in (self._pending, self._out) if q]
        return min(deadlines) if deadlines else None

    def _queue_reply(self, at_ns: int, payload: bytes, *, ascii_crc: bool = True,
                     new_baud: int | None = None) -> None:
        data = payload + (f"{crc16(payload):04X}\r".encode() if ascii_crc else b"")
        self.replies.append(data)
        # A chunk reaches the host once its last bit is on the wire, not before: so the host
        # can rely on "reply read at t" meaning "evaluated no later than t - wire time".
        chunk = 16
        for start in range(0, len(data), chunk):
            end = min(start + chunk, len(data))
            last = end == len(data)
            self._out.append((at_ns + self._wire_ns(end), data[start:end],
                              new_baud if last else None))

    # -- commands ----------------------------------------------------------------------------

    def _command(self, raw: bytes, t_ns: int) -> None:
        text = raw.decode("ascii", "replace")
        self.commands.append((t_ns, text))
        if ":" in text:
            name, rest = text.split(":", 1)
            if len(rest) < 4:
                return self._error(t_ns, 0x03)
            params, crc_text = rest[:-4], rest[-4:]
            try:
                ok = int(crc_text, 16) == crc16(f"{name}:{params}".encode())
            except ValueError:
                ok = False
            if not ok:
                self.counts["bad_crc"] += 1
                return self._error(t_ns, 0x04)
        elif " " in text:
            name, params = text.split(" ", 1)
        else:
            name, params = text, ""
        handler = getattr(self, f"_cmd_{name.upper()}", None)
        if handler is None or not name.isalnum():
            self.counts["unknown"] += 1
            return self._error(t_ns, 0x01)
        handler(params, t_ns)

    def _ok(self, t_ns: int, text: str = "OKAY", **kw) -> None:
        self._queue_reply(t_ns, text.encode(), **kw)

    def _error(self, t_ns: int, code: int) -> None:
        self._queue_reply(t_ns, f"ERROR{code:02X}".encode())

    def _cmd_INIT(self, params: str, t: int) -> None:
        if self.mode == "tracking":
            return self._error(t, 0x0C)
        self.port_state = {h: PORT_OCCUPIED for h in self.tools}
        self._ok(t)

    def _cmd_COMM(self, params: str, t: int) -> None:
        if len(params) != 5 or params[0] not in COMM_RATES or params[1:4] != "000" \
                or params[4] not in "01":
            return self._error(t, 0x06)
        self._ok(t, new_baud=COMM_RATES[params[0]])

    def _cmd_VER(self, params: str, t: int) -> None:
        self._ok(t, "Aurora emulator (edge-agent hil_mocks)\nFreeze Tag: 008.000\n")

    def _cmd_BEEP(self, params: str, t: int) -> None:
        self._ok(t, "1")

    def _cmd_PHSR(self, params: str, t: int) -> None:
        want = params or "00"
        wanted = {
            "00": lambda s: True,
            "01": lambda s: False,
            "02": lambda s: not s & PORT_INITIALISED,
            "03": lambda s: s & PORT_INITIALISED and not s & PORT_ENABLED,
            "04": lambda s: bool(s & PORT_ENABLED),
        }.get(want)
        if wanted is None:
            return self._error(t, 0x03)
        handles = [(h, s) for h, s in self.port_state.items() if wanted(s)]
        self._ok(t, f"{len(handles):02X}" + "".join(f"{h}{s:03X}" for h, s in handles))

    def _handle(self, params: str, t: int) -> str | None:
        h = params[:2].upper()
        if h not in self.port_state:
            self._error(t, 0x2B)
            return None
        if self.mode == "tracking":
            self._error(t, 0x0C)
            return None
        return h

    def _cmd_PINIT(self, params: str, t: int) -> None:
        if (h := self._handle(params, t)) is not None:
            self.port_state[h] |= PORT_INITIALISED
            self._ok(t)

    def _cmd_PENA(self, params: str, t: int) -> None:
        if (h := self._handle(params, t)) is not None:
            if len(params) != 3 or params[2] not in "DSB" \
                    or not self.port_state[h] & PORT_INITIALISED:
                return self._error(t, 0x0C)
            self.port_state[h] |= PORT_ENABLED
            self._ok(t)

    def _cmd_PDIS(self, params: str, t: int) -> None:
        if (h := self._handle(params, t)) is not None:
            self.port_state[h] &= ~PORT_ENABLED
            self._ok(t)

    def _cmd_PHF(self, params: str, t: int) -> None:
        if (h := self._handle(params, t)) is not None:
            self.port_state[h] = PORT_OCCUPIED
            self._ok(t)

    def _cmd_TSTART(self, params: str, t: int) -> None:
        if self.mode == "tracking":
            return self._error(t, 0x0C)
        self.mode = "tracking"
        self._track_t0_ns = t
        self._ok(t)

    def _cmd_TSTOP(self, params: str, t: int) -> None:
        if self.mode != "tracking":
            return self._error(t, 0x0C)
        self.mode = "setup"
        self._ok(t)

    def _cmd_BX(self, params: str, t: int) -> None:
        if self.mode != "tracking":
            return self._error(t, 0x0C)
        try:
            option = int(params or "0001", 16)
        except ValueError:
            return self._error(t, 0x03)
        frame = self.frame_at(t)
        wire_frame = frame % (1 << 32)
        body = bytearray()
        enabled = [h for h, s in self.port_state.items() if s & PORT_ENABLED]
        body.append(len(enabled))
        served = Served(t, frame)
        for h in enabled:
            port_status = self.port_state[h] | PORT_OCCUPIED
            oov = h in self.out_of_volume
            if oov:
                port_status |= PORT_OUT_OF_VOLUME
            status = MISSING if h in self.missing or (oov and not option & 0x0800) else VALID
            served.status[h] = status
            body += bytes([int(h, 16), status])
            if status == VALID:
                x, y, z, qw, qx, qy, qz = self.pose(frame, h)
                body += struct.pack("<8f", qw, qx, qy, qz, x, y, z, 0.12)
            body += struct.pack("<II", port_status, wire_frame)
        body += struct.pack("<H", 0)
        header = b"\xc4\xa5" + struct.pack("<H", len(body))
        header += struct.pack("<H", crc16(header))
        reply = bytearray(header + body + struct.pack("<H", crc16(bytes(body))))
        if self._corrupt or (self.corrupt_prob and self._rng.random() < self.corrupt_prob):
            self._corrupt = max(0, self._corrupt - 1)
            reply[7 + self._rng.randrange(len(body) - 1)] ^= 0x5A
            served.corrupted = True
        self.served.append(served)
        self._queue_reply(t, bytes(reply), ascii_crc=False)
