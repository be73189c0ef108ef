"""Open a device within a deadline without leaving it held when the deadline passes.

A camera driver or a USB device can hang in its open call for many seconds. The open runs in
a worker thread so the caller can give up with a clear error, but a device that comes up
after that (or fails half way) would stay claimed, and the next attempt would find it busy.
Here the worker itself releases it in those cases.
"""

from __future__ import annotations

import logging
import threading
from typing import Callable, TypeVar

T = TypeVar("T")


class OpenTimeout(Exception):
    """`open` did not return within the deadline; it is released if it ever does."""


def open_within(open: Callable[[], T], timeout_s: float, *, release: Callable[[], None],
                name: str) -> T:
    """`open()`'s result, or its exception re-raised here, or OpenTimeout after `timeout_s`.

    `release()` runs in the worker when `open` raised or returned after the caller gave up;
    an error from `release` is only logged (at debug level): there is no caller left to
    tell, but a device that stays claimed should leave a trace of why.
    """
    outcome: dict[str, object] = {}
    abandoned = threading.Event()
    lock = threading.Lock()

    def run() -> None:
        try:
            result = open()
        except BaseException as exc:  # noqa: BLE001 - re-raised in the caller's thread
            outcome["error"] = exc
        else:
            with lock:
                late = abandoned.is_set()
                outcome["ok"] = result
            if not late:
                return
        try:
            release()
        except Exception as exc:  # noqa: BLE001 - nothing more can be released
            logging.getLogger(__name__).debug("%s: release after a failed or late open "
                                              "failed: %s", name, exc)

    worker = threading.Thread(target=run, name=name, daemon=True)
    worker.start()
    worker.join(timeout_s)
    with lock:
        if "ok" not in outcome and "error" not in outcome:
            abandoned.set()
            raise OpenTimeout(f"{name} did not return within {timeout_s:g} s")
    if "error" in outcome:
        raise outcome["error"]  # type: ignore[misc]
    return outcome["ok"]  # type: ignore[return-value]
