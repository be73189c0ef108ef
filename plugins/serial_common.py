"""What the serial device plugins share: opening a port, one reader thread, reconnecting.

Not an entry point itself; `serial_trigger`, `ndi_aurora` and `polhemus_liberty` build on it.

Life of a device: `start()` opens the port and runs the device's setup in the caller's thread,
so a wrong path or a silent device fails the recording at once with a clear message. Then one
reader thread owns the port. If the port fails (unplugged adapter: the read raises; a device
that stops answering: the subclass raises `DeviceLost`) the device emits exactly one
`Event(kind="error")`, then reopens with exponential backoff and runs the setup again, so a
replugged device resumes without restarting the agent.

Ports are opened without hardware handshake and without waiting for DSR/CTS: pseudo-terminals
(and some adapters) have no modem lines, and the protocols here do not use them.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from typing import Any

from edge_agent.clock import ClockFit, Unwrapper, Verdict
from edge_agent.plugins import Option
from edge_agent.types import ClockPair, DeviceLost, Event, PluginContext, PluginError

#: How far off its configured rate a counter must be for `clock_rate`: 1 %. A crystal is within
#: 100 ppm, but the fit is judged when it is first ready, four one-second bins old, and its drift
#: then reads up to a few thousand ppm when replies are slow (an Aurora polled over 9600 baud);
#: a wrong rate option is off by tens of percent (a Patriot's 60 Hz set as 240 Hz: -75 %).
RATE_FAULT_PPM = 10_000.0
#: How long one read may block, so the thread notices `close()` promptly.
READ_TIMEOUT_S = 0.05


class ProtocolError(Exception):
    """A reply that makes no sense (bad CRC, wrong length, an error code) during setup."""


def serial_options(baudrate: int) -> dict[str, Option]:
    return {
        "port": Option(str, help="serial device path, e.g. /dev/ttyACM0 or a udev symlink"),
        "baudrate": Option(int, baudrate, "line speed", above=0),
        "reconnect_max_s": Option(float, 5.0,
                                  "longest wait between attempts to reopen a lost port",
                                  above=0),
    }


def clock_window_option(counter: str) -> dict[str, Option]:
    # the fit pairs bins half its window apart: it needs two one-second bins at least
    return {"clock_window_s": Option(float, 300.0,
                                     f"{counter} history the clock fit uses, in seconds",
                                     at_least=2)}


def pyserial_missing() -> str | None:
    """The `unavailable` reason of a serial plugin: None when pyserial can be imported."""
    import importlib.util

    return None if importlib.util.find_spec("serial") else "pyserial is not installed"


class FaultLog:
    """Counts bad input by kind and logs only the first of each kind.

    A noisy line at 1 kHz must not flood the log, but the first occurrence of each kind is
    worth a warning; the counts are exposed as `stats`.
    """

    def __init__(self, label: str, counts: Counter[str], logger: logging.Logger) -> None:
        self.label, self.counts, self.log = label, counts, logger
        self._logged: set[str] = set()

    def __call__(self, kind: str, detail: object = "", n: int = 1) -> None:
        self.counts[kind] += n
        if kind not in self._logged:
            self._logged.add(kind)
            self.log.warning("%s: %s%s (counted from now on, not logged again)", self.label,
                             kind.replace("_", " "), f": {detail!r}" if detail != "" else "")


class DeviceClock:
    """A device's wrapping 32-bit counter on the host clock, every raw pair kept.

    Each device reads a counter (the trigger box's microseconds, a tracker's frame number) next
    to the host time it read it at. The pair is fed to one `ClockFit` and emitted through
    `ctx.emit_clock_pair` under the device's current clock name, so the store can refit the
    map later. A pair the fit rejects as implausible (a corrupted counter value) is emitted
    too, since the store keeps what was read and a refit through `ClockFit` rejects it again;
    it is counted as the fault `implausible_counter`, and a fit that started over from a new
    run of values (the old reference was the bad one, or the counter restarted) as
    `counter_restart`. A time mapped onto the host clock is never later than the read that
    brought it, whatever the fit says.
    """

    def __init__(self, device: SerialDevice, units_per_s: float, window_s: float) -> None:
        self.device = device
        self.fit = ClockFit(1e9 / units_per_s, window_s=window_s)
        self.unwrapper = Unwrapper(32, self.fit.continuity)
        self._rate_checked = False

    def reset(self) -> None:
        """A new connection may be a restarted device: its counter starts over."""
        self.fit.reset()
        self._rate_checked = False

    def unwrap(self, counter: int, read_ns: int) -> int:
        """The counter unwrapped against the fit's reference; `read` then judges it."""
        return self.unwrapper.unwrap(counter, read_ns)

    def read(self, device_t: int, read_ns: int) -> Verdict:
        """A counter value and the host time right after it arrived."""
        verdict = self.fit.add(device_t, read_ns)
        self._report(verdict, device_t, read_ns)
        self._check_rate()
        self.device.ctx.emit_clock_pair(ClockPair(self.device.clock_name, float(device_t),
                                                  read_ns, "read"))
        return verdict

    def probe(self, device_t: int, sent_ns: int, received_ns: int) -> Verdict:
        """A counter value in the reply to a probe sent at `sent_ns`: a bounded round trip."""
        verdict = self.fit.add_probe(device_t, sent_ns, received_ns)
        self._report(verdict, device_t, received_ns)
        self._check_rate()
        self.device.ctx.emit_clock_pair(ClockPair(
            self.device.clock_name, float(device_t), (sent_ns + received_ns) // 2, "probe",
            rtt_ns=received_ns - sent_ns))
        return verdict

    def plausible(self, device_t: int, read_ns: int) -> bool:
        return self.fit.plausible(device_t, read_ns)

    def to_host(self, device_t: int, read_ns: int) -> int:
        """Host time of `device_t`; for an implausible value, the one bound left: its read."""
        if not self.fit.plausible(device_t, read_ns):
            return read_ns
        return min(self.fit.to_host(device_t), read_ns)

    def _check_rate(self) -> None:
        """Once the fit is ready: a counter far off its configured rate (a tracker set to
        another frame rate than `frame_rate_hz` says) was mapped at the wrong rate until then,
        by seconds; the fault says what the device really counts at."""
        if self._rate_checked or not self.fit.ready:
            return
        self._rate_checked = True
        if abs(self.fit.drift_ppm) > RATE_FAULT_PPM:
            configured = 1e9 / self.fit.nominal
            measured = configured * (1 + self.fit.drift_ppm * 1e-6)
            self.device.fault("clock_rate", f"the device counts {measured:.4g} per second, not "
                                            f"the configured {configured:g}; correct the rate "
                                            "option")

    def _report(self, verdict: Verdict, device_t: int, read_ns: int) -> None:
        if verdict == "rejected":
            expected = self.fit.to_device(read_ns)
            self.device.fault("implausible_counter", f"{device_t}, expected about {expected:.0f}")
        elif verdict == "restarted":
            self.device.fault("counter_restart", f"from {device_t}")


class SerialDevice:
    """Base of a serial device plugin; subclasses implement `_setup`, `_loop`, `_teardown`.

    A subclass whose device has a counter sets `clock` to a `DeviceClock`; it is reset on
    every reconnect.
    """

    plugin_name = "serial"
    clock: DeviceClock | None = None

    def __init__(self, options: dict[str, Any], ctx: PluginContext) -> None:
        self.port: str = options["port"]
        self.baudrate: int = options["baudrate"]
        self.reconnect_max_s: float = options["reconnect_max_s"]
        self.ctx = ctx
        self.log = ctx.log.getChild(self.plugin_name)
        self.source = f"{self.plugin_name}:{self.port}"
        self._stats: Counter[str] = Counter()
        self.fault = FaultLog(self.source, self._stats, self.log)
        self._ser: Any = None
        self._segment = 1  # clock segment: a reconnect may mean the device restarted
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._write_lock = threading.Lock()

    # -- public ----------------------------------------------------------------------------

    @property
    def stats(self) -> dict[str, int]:
        """Counters: faults by kind, plus lines/frames, disconnects and reconnects."""
        return dict(self._stats)

    @property
    def clock_name(self) -> str:
        return self.source if self._segment == 1 else f"{self.source}#{self._segment}"

    def start(self) -> None:
        if self._thread is not None:
            return
        try:
            ser = self._open_and_setup()
        except Exception as exc:  # noqa: BLE001 - every failure becomes one clear message
            raise PluginError(f"{self.source}: {_reason(exc)}") from None
        self._ser = ser
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=self.source, daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None

    # -- subclass hooks --------------------------------------------------------------------

    def _setup(self, ser: Any) -> None:
        """Bring the device to streaming state on a freshly opened port."""

    def _loop(self, ser: Any) -> None:
        """Read until `self._stop` is set; raise on a lost port or a lost device."""
        raise NotImplementedError

    def _teardown(self, ser: Any) -> None:
        """Leave the device idle before the port closes (best effort)."""

    def _on_reconnect(self) -> None:
        """Called before the setup after a loss: forget the state of the old connection."""

    # -- machinery -------------------------------------------------------------------------

    def _open(self) -> Any:
        import serial

        ser = serial.Serial()
        ser.port = self.port
        ser.baudrate = self.baudrate
        ser.timeout = READ_TIMEOUT_S
        ser.write_timeout = 2.0
        ser.rtscts = False
        ser.dsrdtr = False
        ser.xonxoff = False
        ser.exclusive = True
        ser.open()
        ser.reset_input_buffer()
        return ser

    def _open_and_setup(self) -> Any:
        ser = self._open()
        try:
            self._setup(ser)
        except BaseException:
            _close_quietly(ser)
            raise
        return ser

    def _write(self, ser: Any, data: bytes) -> int:
        """Write from any thread; returns the host time right before the bytes went out."""
        with self._write_lock:
            t = time.monotonic_ns()
            ser.write(data)
            return t

    def _run(self) -> None:
        ser = self._ser
        backoff = 0.1
        while not self._stop.is_set():
            if ser is None:
                try:
                    ser = self._open_and_setup()
                except Exception as exc:  # noqa: BLE001
                    self.log.debug("%s: reopen failed: %s", self.source, _reason(exc))
                    self._stop.wait(backoff)
                    backoff = min(backoff * 2, self.reconnect_max_s)
                    continue
                self._ser = ser
                backoff = 0.1
                self._stats["reconnects"] += 1
                self.log.warning("%s: device is back, recording resumes", self.source)
            try:
                self._loop(ser)
            except (OSError, DeviceLost, ProtocolError) as exc:  # SerialException is an OSError
                self._lost(ser, _reason(exc))
                ser = None
            except Exception as exc:  # noqa: BLE001 - a parser bug must not end the recording
                self.log.exception("%s: unexpected failure", self.source)
                self._lost(ser, f"unexpected failure: {_reason(exc)}")
                ser = None
        if ser is not None:
            try:
                self._teardown(ser)
            except Exception as exc:  # noqa: BLE001
                self.log.debug("%s: teardown failed: %s", self.source, _reason(exc))
            _close_quietly(ser)
        self._ser = None

    def _lost(self, ser: Any, reason: str) -> None:
        self._ser = None
        _close_quietly(ser)
        self._stats["disconnects"] += 1
        self.log.warning("%s: %s; retrying with backoff", self.source, reason)
        self.ctx.emit_event(Event(kind="error", t_ns=time.monotonic_ns(), source=self.source,
                                  detail=f"{self.port}: {reason}"))
        self._segment += 1
        if self.clock is not None:
            self.clock.reset()
        self._on_reconnect()


def _close_quietly(ser: Any) -> None:
    try:
        ser.close()
    except Exception:  # noqa: BLE001 - the port may already be gone
        pass


def _reason(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    return text.splitlines()[0]
