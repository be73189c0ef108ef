"""Device clocks mapped onto the host clock (DESIGN §3).

Every device that stamps its own data (the trigger box's `micros()` counter, an EM tracker's
frame number, a camera's device timestamp) is related to `time.monotonic_ns()` by a line:
``host_ns = a + slope * device``. The host only ever sees *upper bounds* of that line: a line
or frame is read some time after the device stamped it (wire time, USB latency, scheduling),
never before. So the line is fitted to the lower envelope of the (device, host-read) pairs,
not through their middle: latency spikes (a reader thread that was late, a burst of lines read
in one chunk) sit above the envelope and cannot bend it.

How the envelope is found, and why this way:

* Pairs are grouped in bins of ``bin_s`` seconds of device time and only the pair with the
  smallest residual (least latency) is kept per bin. Insertion is O(1) and memory is bounded
  by the window, however many pairs arrive (a 1 kHz trigger box gives 1000 pairs a second).
* The slope is a Theil–Sen estimate over the bin minima, pairing each bin with the one half a
  window later: every slope has a long baseline (so floor jitter of tens of µs becomes a drift
  error of a few ppm after 30 s), the cost is O(bins), and a corrupted counter value spoils one
  bin and one slope, which the median ignores.
* The intercept is the median of the bin minima's residuals: the typical *floor* latency.
* PING/PONG probes bound the line from both sides (the device answered between send and
  receive). The probes with the shortest round trips (at most twice the shortest, once three
  are in) estimate how far the floor latency puts the envelope above the true line, and that
  correction is subtracted. Only short round trips are used because a long one says little
  about where inside it the device answered.
* Refits happen when a bin completes (at most once per ``bin_s``) or a probe arrives; between
  them mapping a device time is two multiplications.

Until ``min_bins`` bins are complete the slope is the nominal one and the offset the smallest
residual seen so far: the read time corrected by the best estimate available.

The module is plugin-agnostic: units of the device clock are whatever the caller says
(`nominal_ns_per_unit`: 1000 for a µs counter, 1e9/40 for a 40 Hz frame counter).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from statistics import median

#: Probes needed before they correct the envelope: one alone may have been unlucky.
MIN_PROBES = 3


class Unwrapper:
    """Turn a wrapping ``bits``-bit counter into a monotonic integer.

    The wrap count is chosen so that the unwrapped value is closest to what the host clock
    predicts from the previous value: a plain "it went backwards, so it wrapped" rule would
    shift every later value by a whole period after one corrupted reading, whereas this way a
    bad value only misplaces itself.
    """

    def __init__(self, bits: int = 32, units_per_s: float = 1e6) -> None:
        self.period = 1 << bits
        self.units_per_ns = units_per_s / 1e9
        self._last: tuple[int, int] | None = None  # (unwrapped, host_ns)

    def reset(self) -> None:
        self._last = None

    def unwrap(self, raw: int, host_ns: int) -> int:
        if not 0 <= raw < self.period:
            raise ValueError(f"counter value {raw} outside 0..{self.period - 1}")
        if self._last is None:
            value = raw
        else:
            last, last_host = self._last
            predicted = last + (host_ns - last_host) * self.units_per_ns
            wraps = round((predicted - raw) / self.period)
            value = raw + wraps * self.period
        self._last = (value, host_ns)
        return value


@dataclass(slots=True)
class _Probe:
    device: float
    sent_ns: int
    received_ns: int

    @property
    def rtt_ns(self) -> int:
        return self.received_ns - self.sent_ns


class ClockFit:
    """Robust device→host line, refitted as pairs arrive (see the module docstring)."""

    def __init__(self, nominal_ns_per_unit: float, *, bin_s: float = 1.0,
                 window_s: float = 300.0, min_bins: int = 4, n_probes: int = 5) -> None:
        if nominal_ns_per_unit <= 0 or bin_s <= 0 or window_s < 2 * bin_s:
            raise ValueError("need nominal_ns_per_unit > 0, bin_s > 0 and window_s >= 2 * bin_s")
        self.nominal = float(nominal_ns_per_unit)
        self.bin_units = bin_s * 1e9 / self.nominal
        self.window_bins = int(window_s / bin_s)
        # Four completed bins pair up at a distance of two, so every slope has a baseline of at
        # least one bin; adjacent minima can be a few µs of device time apart.
        self.min_bins = max(4, min_bins)
        self.n_probes = n_probes
        self.reset()

    def reset(self) -> None:
        """Forget everything: the device may have restarted its clock."""
        self._d0: float | None = None  # device reference, keeps the floats small
        self._h0 = 0
        self._bins: deque[tuple[int, float, float]] = deque()  # (bin, x, y) minima, from d0/h0
        self._probes: deque[tuple[int, _Probe]] = deque()  # shortest-RTT probe per bin
        self.n_pairs = 0
        self.n_probes_seen = 0
        self._slope = self.nominal
        self._offset = 0.0  # host - h0 at device d0, on the envelope
        self._correction = 0.0  # envelope minus true line, from probes (ns)
        self._ready = False
        self._min_residual: float | None = None

    # -- input --------------------------------------------------------------------------

    def add(self, device: float, host_ns: int) -> None:
        """A read pair: the device stamped `device` at or before host time `host_ns`."""
        if self._d0 is None:
            self._d0, self._h0 = float(device), int(host_ns)
        self.n_pairs += 1
        x, y = float(device) - self._d0, float(host_ns - self._h0)
        index = math.floor(x / self.bin_units)
        slope = self._slope if self._ready else self.nominal
        residual = y - slope * x
        if self._min_residual is None or residual < self._min_residual:
            self._min_residual = residual
        if self._bins and index == self._bins[-1][0]:
            _, bx, by = self._bins[-1]
            if residual < by - slope * bx:
                self._bins[-1] = (index, x, y)
            if not self._ready:
                self._offset = self._min_residual
            return
        if self._bins and index < self._bins[-1][0]:
            # Older than the newest bin (out of order, or a bad value): it may still lower
            # the envelope of the bin it falls in, but it never starts a bin.
            for i, (bi, bx, by) in enumerate(self._bins):
                if bi == index and residual < by - slope * bx:
                    self._bins[i] = (index, x, y)
            return
        self._bins.append((index, x, y))
        while self._bins and self._bins[0][0] <= index - self.window_bins:
            self._bins.popleft()
        while self._probes and self._probes[0][0] <= index - self.window_bins:
            self._probes.popleft()
        self._refit()

    def add_probe(self, device: float, sent_ns: int, received_ns: int) -> None:
        """A round trip: the device stamped `device` between `sent_ns` and `received_ns`.

        The receive time is also an ordinary read pair, so it is added as one.
        """
        if received_ns < sent_ns:
            raise ValueError("a probe cannot be received before it was sent")
        self.add(device, received_ns)
        self.n_probes_seen += 1
        probe = _Probe(float(device), int(sent_ns), int(received_ns))
        index = math.floor((probe.device - self._d0) / self.bin_units)
        if self._probes and self._probes[-1][0] == index:
            if probe.rtt_ns < self._probes[-1][1].rtt_ns:
                self._probes[-1] = (index, probe)
        else:
            self._probes.append((index, probe))
        self._update_correction()

    # -- fitting ------------------------------------------------------------------------

    def refit(self) -> None:
        """Fit again now; `add` already does this whenever a bin completes."""
        self._refit()

    def _refit(self) -> None:
        # The newest bin has only just started: its minimum is not a minimum yet.
        bins = list(self._bins)[:-1]
        if len(bins) < self.min_bins:
            self._ready = False
            self._slope = self.nominal
            self._offset = self._min_residual or 0.0
            self._update_correction()
            return
        xs = [b[1] for b in bins]
        ys = [b[2] for b in bins]
        half = max(1, len(bins) // 2)
        slopes = [(ys[i + half] - ys[i]) / (xs[i + half] - xs[i])
                  for i in range(len(bins) - half) if xs[i + half] != xs[i]]
        if not slopes:
            return
        slope = median(slopes)
        self._slope = slope
        self._offset = median(y - slope * x for x, y in zip(xs, ys))
        self._ready = True
        self._update_correction()

    def _update_correction(self) -> None:
        if len(self._probes) < MIN_PROBES:
            self._correction = 0.0
            return
        # A probe only says the device answered somewhere inside its round trip: a long one
        # (a descheduled reader, a busy device) says little, and its midpoint can be off by
        # half of it. Only the shortest round trips are used.
        ranked = sorted((p for _, p in self._probes), key=lambda p: p.rtt_ns)
        best = [p for p in ranked[: self.n_probes] if p.rtt_ns <= 2 * ranked[0].rtt_ns]
        corrections = []
        for p in best:
            line = self._envelope_ns(p.device)
            mid = (p.sent_ns + p.received_ns) / 2
            # The true line passes between send and receive; the envelope cannot be below it.
            low, high = max(0.0, line - p.received_ns), line - p.sent_ns
            corrections.append(min(max(line - mid, low), high))
        self._correction = median(corrections)

    def _envelope_ns(self, device: float) -> float:
        assert self._d0 is not None
        return self._h0 + self._offset + self._slope * (float(device) - self._d0)

    # -- output -------------------------------------------------------------------------

    @property
    def ready(self) -> bool:
        """True once the slope is fitted rather than assumed nominal."""
        return self._ready

    @property
    def drift_ppm(self) -> float:
        """How much faster than nominal the device clock runs (positive: device fast)."""
        return (self.nominal / self._slope - 1.0) * 1e6

    @property
    def correction_ns(self) -> float:
        """Floor latency removed from the envelope, estimated from the probes."""
        return self._correction

    def to_host(self, device: float) -> int:
        """Host monotonic ns at which the device clock read `device`."""
        if self._d0 is None:
            raise RuntimeError("no clock pairs yet")
        return int(round(self._envelope_ns(device) - self._correction))

    def to_device(self, host_ns: int) -> float:
        if self._d0 is None:
            raise RuntimeError("no clock pairs yet")
        return self._d0 + (host_ns - self._h0 - self._offset + self._correction) / self._slope

    def summary(self) -> dict[str, float | int | bool]:
        return {"ready": self._ready, "pairs": self.n_pairs, "probes": self.n_probes_seen,
                "bins": len(self._bins), "drift_ppm": self.drift_ppm,
                "correction_ns": self._correction}
