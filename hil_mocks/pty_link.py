"""A pseudo-terminal that plugins open like a real serial port, and can be unplugged.

The device side (an emulator) holds the master; the agent opens the slave through a stable
symlink (`PtyLink.port`), exactly as it would open a udev name such as `/dev/rtg-trigger`.
`unplug()` closes the pair and removes the symlink, so a reader on the slave sees the same
I/O error a vanished USB adapter gives; `replug()` makes a new pair behind the same path.

The link also keeps a slave descriptor of its own: without one, the master reads EIO whenever
the agent has the port closed (between retries), and the emulator could not tell which baud
rate the agent set (the speed lives in the slave's termios, which this descriptor can read).
Writes from the device side are non-blocking: when nobody drains the port the bytes are lost,
as they are in a real adapter's buffer, instead of stalling the emulator's clock.
"""

from __future__ import annotations

import errno
import logging
import os
import select
import tempfile
import termios
import threading
import time
import tty
from pathlib import Path

log = logging.getLogger(__name__)

#: termios speed constant -> baud rate, for the rates a pty accepts.
_SPEEDS = {getattr(termios, f"B{rate}"): rate for rate in (
    300, 1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000,
    576000, 921600, 1000000, 1152000, 1500000, 2000000, 3000000, 4000000)
    if hasattr(termios, f"B{rate}")}


class PtyLink:
    """One emulated serial cable: master fd on the device side, a symlinked slave for the host."""

    def __init__(self, port: str | Path | None = None, *, name: str = "tty") -> None:
        self._tmpdir: tempfile.TemporaryDirectory[str] | None = None
        if port is None:
            self._tmpdir = tempfile.TemporaryDirectory(prefix="edge-agent-pty-")
            port = Path(self._tmpdir.name) / name
        self.port = str(port)
        self.master: int | None = None
        self._slave: int | None = None
        self.bytes_lost = 0
        self._lock = threading.Lock()
        self.plug()

    # -- cable -----------------------------------------------------------------------------

    @property
    def plugged(self) -> bool:
        return self.master is not None

    def plug(self) -> None:
        """Create a new pty pair behind `port` (a no-op when already plugged)."""
        with self._lock:
            if self.master is not None:
                return
            master, slave = os.openpty()
            tty.setraw(master)
            tty.setraw(slave)  # no echo, no CR/LF translation until the agent configures it
            os.set_blocking(master, False)
            link = Path(self.port)
            if link.is_symlink() or link.exists():
                link.unlink()
            link.symlink_to(os.ttyname(slave))
            self.master, self._slave = master, slave

    replug = plug

    def unplug(self) -> None:
        """Close the pair and remove the path: the agent's next read fails, its next open too."""
        with self._lock:
            if self.master is None:
                return
            try:
                Path(self.port).unlink()
            except FileNotFoundError:
                pass
            for fd in (self.master, self._slave):
                try:
                    os.close(fd)
                except OSError:
                    pass
            self.master = self._slave = None

    def close(self) -> None:
        self.unplug()
        if self._tmpdir is not None:
            self._tmpdir.cleanup()
            self._tmpdir = None

    def __enter__(self) -> "PtyLink":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- bytes -----------------------------------------------------------------------------

    def write(self, data: bytes) -> int:
        """Write what fits; the rest is lost (counted in `bytes_lost`), as on a real UART."""
        fd = self.master
        if fd is None or not data:
            if data:
                self.bytes_lost += len(data)
            return 0
        try:
            n = os.write(fd, data)
        except BlockingIOError:
            n = 0
        except OSError as exc:
            if exc.errno not in (errno.EIO, errno.EBADF):
                raise
            n = 0
        self.bytes_lost += len(data) - n
        return n

    def read(self, timeout_s: float) -> bytes:
        """Bytes the host sent, waiting at most `timeout_s`; b"" on timeout or when unplugged."""
        fd = self.master
        if fd is None:
            time.sleep(max(0.0, timeout_s))
            return b""
        try:
            ready, _, _ = select.select([fd], [], [], max(0.0, timeout_s))
            if not ready:
                return b""
            return os.read(fd, 4096)
        except (BlockingIOError, InterruptedError):
            return b""
        except (OSError, ValueError):  # closed under us by unplug()
            return b""

    def host_baud(self) -> int | None:
        """The baud rate the agent set on its end, or None when unplugged or non-standard."""
        fd = self._slave
        if fd is None:
            return None
        try:
            speed = termios.tcgetattr(fd)[5]
        except (termios.error, OSError):
            return None
        return _SPEEDS.get(speed)


class EmulatorThread:
    """Base of the emulators: one thread that answers commands and writes on a schedule.

    A subclass implements `_on_bytes(data, t_ns)` (bytes the host sent, read at host time
    `t_ns`) and `_tick(now_ns) -> next_deadline_ns | None` (write whatever is due, say when
    next to wake). The thread sleeps in `select` between deadlines, so it never holds the GIL
    while the agent's reader wants it.
    """

    def __init__(self, port: str | Path | None = None, *, name: str = "tty") -> None:
        self.link = PtyLink(port, name=name)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.RLock()

    @property
    def port(self) -> str:
        return self.link.port

    def start(self) -> "EmulatorThread":
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name=type(self).__name__,
                                            daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        self.link.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def unplug(self) -> None:
        self.link.unplug()

    def replug(self) -> None:
        self.link.replug()

    def _run(self) -> None:
        deadline: int | None = None
        while not self._stop.is_set():
            now = time.monotonic_ns()
            wait_s = 0.05 if deadline is None else min(0.05, max(0.0, (deadline - now) / 1e9))
            # Sleep for the coarse part, spin-free: select wakes on host bytes or the deadline.
            data = self.link.read(wait_s)
            t = time.monotonic_ns()
            with self._lock:
                if data:
                    self._on_bytes(data, t)
                deadline = self._tick(time.monotonic_ns())

    def _on_bytes(self, data: bytes, t_ns: int) -> None:
        raise NotImplementedError

    def _tick(self, now_ns: int) -> int | None:
        raise NotImplementedError
