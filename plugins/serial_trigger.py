"""`serial-trigger`: the trigger box of DESIGN §6 over a serial port.

The box speaks ASCII lines at 115200 8N1: `T,<seq>,<dev_us>` (TTL edge), `GO,<seq>,<dev_us>`
(the GO cue was given) and `PONG,<token>,<dev_us>`; the host sends `GO` and `PING,<token>`.
`<dev_us>` is the box's `micros()`, unsigned 32-bit, wrapping every 71.6 minutes; `<seq>`
counts the lines of its kind, so a gap means lines were lost on the way.

Timing: the reader thread stamps `time.monotonic_ns()` right after the read that completed a
line. That stamp is late by wire time, USB latency and scheduling, so events are not stamped
with it: the counter is unwrapped and mapped to host time through a `ClockFit` over every
(counter, read time) pair plus PING/PONG round trips (see `edge_agent.clock`). Until the fit
has enough data, the mapping uses the nominal rate and the best offset so far, which is still
the read time corrected for the smallest latency seen. The port is read with
`read(in_waiting or 1)` and a short timeout rather than pyserial's `readline`, which reads one
byte per call and, on a timeout, returns half a line with no way to tell.

Every raw pair is emitted through `ctx.emit_clock_pair` (kind "read", or "probe" with the
round-trip time at the probe's midpoint) so the map can be refitted offline.
"""

from __future__ import annotations

import time
from typing import Any

from edge_agent.hookspecs import hookimpl
from edge_agent.plugins import Option
from edge_agent.types import DeviceLost, Event, PluginContext, PluginError

from .serial_common import (DeviceClock, SerialDevice, clock_window_option,
                            pyserial_missing, serial_options)

MAX_LINE = 128
#: Consecutive unanswered pings after which a box that did answer before counts as lost.
MAX_UNANSWERED_PINGS = 5
#: How long the box has to answer the first PING when the port opens: a wrong port or a box
#: without the firmware would otherwise record a whole session without a GO or an error.
SETUP_REPLY_S = 2.0


class SerialTrigger(SerialDevice):
    plugin_name = "serial-trigger"

    def __init__(self, options: dict[str, Any], ctx: PluginContext) -> None:
        super().__init__(options, ctx)
        self.ping_interval_s: float = options["ping_interval_s"]
        self.clock = DeviceClock(self, 1e6, options["clock_window_s"])
        self._last_seq: dict[bytes, int] = {}
        self._pending: dict[str, int] = {}  # ping token -> host ns sent
        self._token = 0
        self._answered = False
        self._unanswered = 0
        self._buf = bytearray()  # the part of a line read so far
        self._skipping = False  # inside a line that already overflowed MAX_LINE

    # -- public ----------------------------------------------------------------------------

    def send_go(self) -> None:
        """Ask the box to give the cue; the box answers with its own GO line (a `go` event)."""
        ser = self._ser
        if ser is None:
            raise PluginError(f"{self.source}: cannot send GO, the trigger box is disconnected")
        try:
            t = self._write(ser, b"GO\n")
        except OSError as exc:  # pyserial's SerialException is an OSError
            raise PluginError(f"{self.source}: cannot send GO: {exc}") from None
        self._stats["cues"] += 1
        self.ctx.emit_event(Event(kind="cue", t_ns=t, source=self.source,
                                  detail="GO sent to the trigger box"))

    # -- device ----------------------------------------------------------------------------

    def _on_reconnect(self) -> None:
        # The box may have rebooted (USB power): its seqs start over with its counter.
        self._last_seq.clear()
        self._pending.clear()
        self._answered = False
        self._unanswered = 0

    def _setup(self, ser: Any) -> None:
        """With probes on, the box must answer a PING before the recording relies on it.
        Lines it sends meanwhile (a TTL edge, a GO) are handled as the loop would."""
        self._buf.clear()
        self._skipping = False
        if not self.ping_interval_s:
            return
        self._ping(ser)
        deadline = time.monotonic() + SETUP_REPLY_S
        while not self._answered:
            if time.monotonic() > deadline:
                raise PluginError(f"no PONG within {SETUP_REPLY_S:g} s: is a trigger box with "
                                  f"the edge-agent firmware on {self.port}?")
            self._feed(ser.read(ser.in_waiting or 1), time.monotonic_ns())

    def _loop(self, ser: Any) -> None:
        next_ping = time.monotonic()
        while not self._stop.is_set():
            if self.ping_interval_s and time.monotonic() >= next_ping:
                self._ping(ser)
                next_ping = time.monotonic() + self.ping_interval_s
            data = ser.read(ser.in_waiting or 1)
            if data:
                self._feed(data, time.monotonic_ns())

    def _feed(self, data: bytes, t_ns: int) -> None:
        """Each complete line, after what came before, to `_line`; a line longer than
        MAX_LINE is counted and skipped to its end."""
        buf = self._buf
        buf += data
        while (end := buf.find(b"\n")) >= 0:
            line = bytes(buf[:end])
            del buf[: end + 1]
            if self._skipping:
                self._skipping = False
            elif len(line) > MAX_LINE:
                self.fault("overlong_line", line[:40])
            else:
                self._line(line, t_ns)
        if len(buf) > MAX_LINE and not self._skipping:
            self.fault("overlong_line", bytes(buf[:40]))
            self._skipping = True
        if self._skipping:
            buf.clear()

    def _ping(self, ser: Any) -> None:
        if self._pending and self._answered:
            self._unanswered += 1
            if self._unanswered > MAX_UNANSWERED_PINGS:
                raise DeviceLost(f"no PONG to the last {MAX_UNANSWERED_PINGS} pings")
        stale = [k for k, t in self._pending.items()
                 if time.monotonic_ns() - t > 10 * max(self.ping_interval_s, 1.0) * 1e9]
        for k in stale:
            del self._pending[k]
            self._stats["pings_unanswered"] += 1
        self._token += 1
        token = str(self._token)
        self._pending[token] = self._write(ser, f"PING,{token}\n".encode())
        self._stats["pings"] += 1

    # -- parsing ---------------------------------------------------------------------------

    def _line(self, raw: bytes, t_ns: int) -> None:
        line = raw.strip(b"\r ")
        parts = line.split(b",")
        self._stats["lines"] += 1
        if len(parts) != 3 or not parts[2].isdigit() or int(parts[2]) >= 1 << 32:
            self.fault("malformed_line", line[:40])
            return
        kind, field, counter = parts[0], parts[1], int(parts[2])
        if kind in (b"T", b"GO"):
            if not field.isdigit():
                self.fault("malformed_line", line[:40])
                return
            self._edge(kind, int(field), counter, t_ns)
        elif kind == b"PONG" and field:
            self._pong(field.decode("ascii", "replace"), counter, t_ns)
        else:
            self.fault("malformed_line", line[:40])

    def _edge(self, kind: bytes, seq: int, counter: int, t_ns: int) -> None:
        dev_us = self.clock.unwrap(counter, t_ns)
        self.clock.read(dev_us, t_ns)
        last = self._last_seq.get(kind)
        if last is not None:
            if seq > last + 1:
                self.fault("dropped_lines", f"{kind.decode()} seq {last} -> {seq}",
                           n=seq - last - 1)
            elif seq <= last:
                self.fault("seq_restart", f"{kind.decode()} seq {last} -> {seq}")
        self._last_seq[kind] = seq
        event_t = self.clock.to_host(dev_us, t_ns)
        name = "go" if kind == b"GO" else "ttl"
        self._stats[name] += 1
        self.ctx.emit_event(Event(kind=name, t_ns=event_t, seq=seq, device_t_us=dev_us,
                                  source=self.source))

    def _pong(self, token: str, counter: int, t_ns: int) -> None:
        dev_us = self.clock.unwrap(counter, t_ns)
        self._stats["pongs"] += 1
        sent = self._pending.pop(token, None)
        if sent is None:
            self.fault("unexpected_pong", token)
            self.clock.read(dev_us, t_ns)
            return
        self._answered = True
        self._unanswered = 0
        self.clock.probe(dev_us, sent, t_ns)


@hookimpl
def register_triggers(register):
    register(
        "serial-trigger", SerialTrigger,
        options={
            **serial_options(115200),
            "ping_interval_s": Option(float, 1.0,
                                      "seconds between PING clock probes (0 turns them off)",
                                      at_least=0),
            **clock_window_option("device-clock"),
        },
        summary="trigger box over serial: GO cues and TTL edges on the host clock",
        unavailable=pyserial_missing(),
    )
