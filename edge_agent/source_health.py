"""The live part of a source's `health()`: frame rate over recent stamps and the age of the
last arrival, computed one way for every source, and read one way by the recorder and
`doctor`, so the per-trial records and the doctor report compare like with like."""

from __future__ import annotations

import collections
import dataclasses
import time
from typing import Any

from .types import SourceHealth


class ArrivalMeter:
    def __init__(self, window: int = 61) -> None:
        self._recent_t_ns: collections.deque[int] = collections.deque(maxlen=window)
        self._last_rx_ns: int | None = None

    def arrived(self, t_ns: int, rx_ns: int | None = None) -> None:
        """A frame stamped `t_ns` arrived at host time `rx_ns` (now when omitted)."""
        self._recent_t_ns.append(t_ns)
        self._last_rx_ns = time.monotonic_ns() if rx_ns is None else rx_ns

    def restart(self) -> None:
        """After a reopen the old stamps say nothing about the new stream's rate."""
        self._recent_t_ns.clear()

    def health(self, n_frames: int, n_dropped: int) -> SourceHealth:
        recent = self._recent_t_ns
        fps = 0.0
        if len(recent) >= 2 and recent[-1] > recent[0]:
            fps = (len(recent) - 1) * 1e9 / (recent[-1] - recent[0])
        age = None if self._last_rx_ns is None else (time.monotonic_ns() - self._last_rx_ns) / 1e9
        return SourceHealth(fps=fps, n_frames=n_frames, n_dropped=n_dropped, last_frame_age_s=age)


def report(source: Any, what: str) -> dict[str, Any] | None:
    """`source.health()` or `source.info()` as a plain dict.

    None when the source has no such method; `{"error": ...}` when asking fails, because a
    report must stop neither a recording nor a doctor run.
    """
    method = getattr(source, what, None)
    if method is None:
        return None
    try:
        value = method()
    except Exception as exc:  # noqa: BLE001 - see above
        return {"error": str(exc) or type(exc).__name__}
    return dataclasses.asdict(value) if dataclasses.is_dataclass(value) else dict(value)
