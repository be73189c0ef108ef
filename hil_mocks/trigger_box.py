"""Trigger-box emulator (DESIGN §6) on a pseudo-terminal, with a truth log for tests.

The box's counter is `micros()`: unsigned 32-bit, wrapping, running `drift_ppm` fast against
the host clock and starting at `start_us` (by default five seconds before the wrap, so any test
longer than that crosses it). An edge or cue latches the counter at its scheduled host time,
as an interrupt would, and its line is written up to `jitter_us` later (firmware, UART queue),
or later still when the emulator thread is descheduled; lines leave in order. The truth log
keeps both host times (`event_ns`: the instant the counter value belongs to, i.e. the
schedule; `sent_ns`: right before the write), so the agent can be checked against either, and
a scene sharing `go_schedule_ns` moves exactly at the box's GO.

Usage::

    with TriggerBox(go_schedule_ns=[t1, t2], ttl_interval_s=0.01, drift_ppm=50) as box:
        ...open box.port with the serial-trigger plugin...
        box.truth  # every line the box sent, with its true host time

`go_schedule_ns` is in host monotonic ns so a synthetic camera scene can share the schedule.
"""

from __future__ import annotations

import heapq
import random
import time
from dataclasses import dataclass
from pathlib import Path

from .pty_link import EmulatorThread

WRAP = 1 << 32

_MALFORMED = (b"T,12\n", b"GO,x,17\n", b"HELLO\n", b"T,-1,5\n", b"\xff\xfe\x00garbage\n",
              b"PONG,,\n", b"T,3,99999999999\n")


@dataclass(slots=True)
class TruthLine:
    """One line the box meant to send. `event_ns`: host time its counter value belongs to."""

    kind: str  # "T", "GO", "PONG" or "malformed"
    seq: int | None
    device_us: int | None  # unwrapped counter
    event_ns: int
    sent_ns: int | None = None  # host time right before the write; None when dropped
    delivered: bool = False
    text: bytes = b""


class TriggerBox(EmulatorThread):
    """Emulated trigger box. Knobs are attributes; the truth log is `truth`."""

    def __init__(self, port: str | Path | None = None, *, start_us: int = WRAP - 5_000_000,
                 drift_ppm: float = 0.0, jitter_us: float = 0.0,
                 go_schedule_ns: list[int] | tuple[int, ...] = (),
                 ttl_interval_s: float | None = None,
                 ttl_schedule_ns: list[int] | tuple[int, ...] = (),
                 go_delay_us: float = 200.0, drop_prob: float = 0.0,
                 malformed_prob: float = 0.0, seed: int = 0) -> None:
        super().__init__(port, name="trigger-box")
        self.t0_ns = time.monotonic_ns()
        self.start_us = start_us
        self.drift_ppm = drift_ppm
        self.jitter_us = jitter_us
        self.go_delay_us = go_delay_us
        self.drop_prob = drop_prob
        self.malformed_prob = malformed_prob
        self.ttl_interval_ns = int(ttl_interval_s * 1e9) if ttl_interval_s else None
        self._rng = random.Random(seed)
        self.truth: list[TruthLine] = []
        self.commands: list[tuple[int, bytes]] = []  # (host ns read, line) from the agent
        self.unknown_commands = 0
        self.answer_pings = True  # False: firmware that hung but still holds the port open
        self._seq = {"T": 0, "GO": 0}
        self._rx = b""
        # (deadline ns, order, kind, stamped line or None while not yet due)
        self._queue: list[tuple[int, int, str, TruthLine | None]] = []
        self._order = 0
        self._fifo_ns = 0  # when the last stamped line leaves the UART
        for t in go_schedule_ns:
            self._push(int(t), "GO")
        for t in ttl_schedule_ns:
            self._push(int(t), "T")
        self._next_ttl_ns = self.t0_ns + self.ttl_interval_ns if self.ttl_interval_ns else None

    # -- device clock ----------------------------------------------------------------------

    def device_us(self, host_ns: int) -> int:
        """The unwrapped counter at host time `host_ns`."""
        return self.start_us + int((host_ns - self.t0_ns) * (1.0 + self.drift_ppm * 1e-6) / 1000)

    # -- schedule --------------------------------------------------------------------------

    def schedule_go(self, host_ns: int) -> None:
        """Give a GO (button press) at host time `host_ns`."""
        with self._lock:
            self._push(host_ns, "GO")

    def inject(self, line: bytes) -> None:
        """Send `line` as is, now (for malformed-line tests); logged as kind "malformed"."""
        with self._lock:
            self._send(TruthLine("malformed", None, None, time.monotonic_ns(), text=line))

    def _push(self, due_ns: int, kind: str) -> None:
        self._order += 1
        heapq.heappush(self._queue, (int(due_ns), self._order, kind, None))

    def _tick(self, now_ns: int) -> int | None:
        while self._next_ttl_ns is not None and self._next_ttl_ns <= now_ns:
            self._push(self._next_ttl_ns, "T")
            self._next_ttl_ns += self.ttl_interval_ns  # type: ignore[operator]
        while self._queue and self._queue[0][0] <= now_ns:
            due_ns, _, kind, line = heapq.heappop(self._queue)
            if line is None:
                # The counter is latched at the edge (an interrupt), however late this thread
                # woke; the line leaves up to jitter_us later, in order (one UART).
                line = self._stamp(kind, due_ns)
                if line is None:
                    continue
                delay = int(self._rng.uniform(0.0, self.jitter_us) * 1000) if self.jitter_us else 0
                self._fifo_ns = max(self._fifo_ns, due_ns + delay)
                if self._fifo_ns > now_ns:
                    self._order += 1
                    heapq.heappush(self._queue, (self._fifo_ns, self._order, kind, line))
                    continue
            self._send(line)
        deadlines = [d for d in (self._queue[0][0] if self._queue else None, self._next_ttl_ns)
                     if d is not None]
        return min(deadlines) if deadlines else None

    def _stamp(self, kind: str, event_ns: int, token: str | None = None) -> TruthLine | None:
        """Read the counter for a line; None when the line is lost before it is written."""
        if self.malformed_prob and self._rng.random() < self.malformed_prob:
            bad = self._rng.choice(_MALFORMED)
            self._send(TruthLine("malformed", None, None, event_ns, text=bad))
        dev = self.device_us(event_ns)
        if kind == "PONG":
            return TruthLine("PONG", None, dev, event_ns,
                             text=f"PONG,{token},{dev % WRAP}\n".encode())
        self._seq[kind] += 1
        seq = self._seq[kind]
        line = TruthLine(kind, seq, dev, event_ns, text=f"{kind},{seq},{dev % WRAP}\n".encode())
        if self.drop_prob and self._rng.random() < self.drop_prob:
            self.truth.append(line)  # sent by the firmware, lost on the way
            return None
        return line

    def _send(self, line: TruthLine) -> None:
        line.sent_ns = time.monotonic_ns()
        line.delivered = self.link.write(line.text) == len(line.text)
        self.truth.append(line)

    # -- host commands ---------------------------------------------------------------------

    def _on_bytes(self, data: bytes, t_ns: int) -> None:
        self._rx += data
        while b"\n" in self._rx:
            raw, self._rx = self._rx.split(b"\n", 1)
            cmd = raw.strip()
            self.commands.append((t_ns, cmd))
            if cmd == b"GO":
                self._push(t_ns + int(self.go_delay_us * 1000), "GO")
            elif cmd.startswith(b"PING,") and len(cmd) > 5 and self.answer_pings:
                # Answer at once: the PONG's counter value is read as it is written.
                line = self._stamp("PONG", time.monotonic_ns(), cmd[5:].decode("ascii", "replace"))
                if line is not None:
                    self._send(line)
            else:
                self.unknown_commands += 1

    # -- truth helpers ---------------------------------------------------------------------

    def delivered(self, kind: str) -> list[TruthLine]:
        return [t for t in self.truth if t.kind == kind and t.delivered]
