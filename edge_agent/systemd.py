"""systemd readiness and watchdog notifications (sd_notify), without libsystemd.

`deploy/edge-agent.service` runs `record` as `Type=notify` with `WatchdogSec`: systemd starts
counting the agent as up only after READY=1 (devices open), and restarts it when the
recorder loop stops sending WATCHDOG=1, i.e. when it hangs rather than crashes.
"""

from __future__ import annotations

import os
import socket
import time


class Notifier:
    """Sends to $NOTIFY_SOCKET when systemd set it; does nothing otherwise."""

    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        addr = env.get("NOTIFY_SOCKET", "")
        self.address = "\0" + addr[1:] if addr.startswith("@") else addr
        usec = env.get("WATCHDOG_USEC", "")
        self.watchdog_interval_s = int(usec) / 2e6 if usec.isdigit() and int(usec) > 0 else None
        self._last_ping = 0.0

    @property
    def enabled(self) -> bool:
        return bool(self.address)

    def notify(self, message: str) -> None:
        if not self.address:
            return
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
            sock.setblocking(False)  # a full queue must never stall the recorder loop
            try:
                sock.sendto(message.encode(), self.address)
            except OSError:
                pass  # systemd is gone or not reading: recording must go on

    def ready(self) -> None:
        self.notify("READY=1")

    def heartbeat(self) -> None:
        """WATCHDOG=1, at most every half watchdog interval."""
        if self.watchdog_interval_s is None:
            return
        now = time.monotonic()
        if now - self._last_ping >= self.watchdog_interval_s:
            self._last_ping = now
            self.notify("WATCHDOG=1")

    def stopping(self) -> None:
        self.notify("STOPPING=1")
