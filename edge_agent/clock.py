"""Device clocks mapped onto the host clock (DESIGN §3).

Every device that stamps its own data (the trigger box's `micros()` counter, an EM tracker's
frame number, a camera's device timestamp) is related to `time.monotonic_ns()` by a line:
``host_ns = a + slope * device``. The host only ever sees *upper bounds* of that line: a line
or frame is read some time after the device stamped it (wire time, USB latency, scheduling),
never before. So the line is fitted to the lower envelope of the (device, host-read) pairs,
not through their middle: latency spikes (a reader thread that was late, a burst of lines read
in one chunk) sit above the envelope and cannot bend it.

How the envelope is found, and why this way:

* First each pair is checked against the last one read fresh (`Continuity`): the device time
  must have advanced as much as the host time, less any extra read latency (which may be long:
  a stall) and give or take the device's rate error. A corrupted counter value far off (a bit
  error, a garbled line) is rejected there and changes nothing; otherwise one value far ahead
  would open a bin far in the future, push every real bin out of the window and stop the fit
  until device time caught up.
* Pairs are grouped in bins of ``bin_s`` seconds of device time and only the pair with the
  smallest residual (least latency) is kept per bin. Insertion is O(1) and memory is bounded
  by the window, however many pairs arrive (a 1 kHz trigger box gives 1000 pairs a second).
* The slope is a Theil–Sen estimate over the bin minima, pairing each bin with the one half a
  window later: every slope has a long baseline (so floor jitter of tens of µs becomes a drift
  error of a few ppm after 30 s), the cost is O(bins), and a corrupted value that passed the
  continuity check (off by less than its bounds) spoils one bin and one slope, which the median
  ignores.
* The intercept is the median of the bin minima's residuals: the typical *floor* latency.
* PING/PONG probes bound the line from both sides (the device answered between send and
  receive). The probes with the shortest round trips (at most twice the shortest, once three
  are in) estimate how far the floor latency puts the envelope above the true line, and that
  correction is subtracted. Only short round trips are used because a long one says little
  about where inside it the device answered.
* Refits happen when a bin completes (at most once per ``bin_s``) or a probe arrives; between
  them mapping a device time is two multiplications.

Until ``min_bins`` bins are complete the slope is the nominal one and the offset the smallest
residual seen so far: the read time corrected by the best estimate available. A corrupted value
that passed the continuity check can pull that offset down by up to ``MAX_EARLY_S`` until the
fit is ready.

The module is plugin-agnostic: units of the device clock are whatever the caller says
(`nominal_ns_per_unit`: 1000 for a µs counter, 1e9/40 for a 40 Hz frame counter).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from statistics import median
from typing import Literal

#: Probes needed before they correct the envelope: one alone may have been unlucky.
MIN_PROBES = 3
#: How much later than its reference a value may be read: a stalled reader gets what the tty
#: buffered meanwhile in one burst, each value late by up to the stall. A value read later
#: than this is taken for corrupted (or for a counter that went back).
MAX_LATE_S = 10.0
#: How much earlier than its reference a value may be read. The reference was read fresh, so
#: a later value can be early only by the reference's own latency; one further ahead is
#: corrupted. Generous, because the very first reference may have been read late.
MAX_EARLY_S = 1.0
#: Latency jitter within which a value counts as read fresh, and so becomes the reference.
FRESH_S = 0.05
#: How far a device clock may run from its nominal rate: crystals are within 100 ppm. It only
#: matters across long gaps between values, where the bounds above alone would be too strict.
MAX_DRIFT_PPM = 1000.0
#: How long values must keep disagreeing with the reference before they replace it: rejected
#: values that agree with each other, or values that are all read late (see `Continuity`).
RESTART_S = 2.0

#: What `Continuity.judge` (and so `ClockFit.add`) made of a pair.
Verdict = Literal["accepted", "rejected", "restarted"]
Pair = tuple[float, int]  # (device value, host ns)


class Continuity:
    """Judges a (device, host) pair against the reference: the last pair read fresh.

    A value is stamped by the device before the host reads it, after a latency that is
    usually small but can be long (a stalled reader, a tty backlog) and is never negative. So,
    against a reference read fresh, a genuine value can be read late by a lot but early only
    by a little (the reference's own latency and the clock's rate error). A value outside that
    carries a corrupted counter: it is rejected and the reference stays, so it misplaces only
    itself. A value read late but within `MAX_LATE_S` is accepted (its time comes from the
    fit, not from its read) and does not become the reference, and the fit keeps it out of its
    bins (`read_late`): a bin of a stall's backlog alone has a minimum late by the stall. A
    value read fresh or early becomes the reference.

    A value read early, but by less than `MAX_EARLY_S`, is rejected unless the next value agrees
    with it: then the reference had been read late, and the agreeing value replaces it. So a
    value garbled by less than a second costs only itself.

    The reference may be the odd one out, though (the first value of a connection was
    corrupted or read late), or the device restarted its counter without the port noticing.
    Then the values keep disagreeing with it, and they replace it ("restarted"): rejected
    values that agree with each other once they outnumber the values accepted since the
    reference was set, or have gone on for `RESTART_S`; values that are all read late, with
    none read fresh among them, once they outnumber the values read fresh over `FRESH_S` of
    host time or more, or have gone on for `RESTART_S`. A stall's backlog is read in a burst
    spanning almost no host time, so it restarts nothing, however early in a connection.
    """

    def __init__(self, ns_per_unit: float) -> None:
        self.ns_per_unit = ns_per_unit
        self.reset()

    def reset(self) -> None:
        self.reference: Pair | None = None
        self.run: Pair | None = None  # first pair of the current run of rejected pairs
        self._late_since_ns: int | None = None  # first of the values read late since a fresh one
        self._n_accepted = 0  # since the reference was set
        self._n_fresh = 0  # of them, read fresh
        self._n_late = 0  # read late since the last one read fresh
        self._n_run = 0
        self._early: Pair | None = None  # a value read too early to trust alone
        #: the last accepted value was read late (a stall's backlog, a latency spike): its
        #: read time says nothing about the clock, so the fit keeps it out of its bins
        self.read_late = False

    def _early_ns(self, device: float, host_ns: int, ref: Pair) -> tuple[float, float]:
        """How much earlier than `ref` predicts the pair was read, and the drift allowance."""
        elapsed_ns = host_ns - ref[1]
        return ((device - ref[0]) * self.ns_per_unit - elapsed_ns,
                MAX_DRIFT_PPM * 1e-6 * abs(elapsed_ns))

    def plausible(self, device: float, host_ns: int, reference: Pair | None = None) -> bool:
        """Could `device` have been read at `host_ns`, given `reference` (default: the last)?"""
        ref = reference or self.reference
        if ref is None:
            return True
        early_ns, drift_ns = self._early_ns(device, host_ns, ref)
        return -(MAX_LATE_S * 1e9 + drift_ns) <= early_ns <= MAX_EARLY_S * 1e9 + drift_ns

    def judge(self, device: float, host_ns: int) -> Verdict:
        if self.reference is None:
            self._restart(device, host_ns, accepted=1)
            return "accepted"
        if self.plausible(device, host_ns):
            self.run = None
            early_ns, drift_ns = self._early_ns(device, host_ns, self.reference)
            fresh_ns = FRESH_S * 1e9 + drift_ns
            if early_ns > fresh_ns:
                # Earlier than a fresh read allows: the reference was read late, and then the
                # next value agrees with this one, or this one is corrupted (a garbled digit)
                # and must not become the reference. It waits for that second value.
                pending, self._early = self._early, (device, host_ns)
                if pending is None or abs(self._early_ns(device, host_ns, pending)[0]) > fresh_ns:
                    return "rejected"
                self._early = None
            else:
                self._early = None
            self._n_accepted += 1
            self.read_late = early_ns < -fresh_ns
            if not self.read_late:
                self.reference, self._late_since_ns, self._n_late = (device, host_ns), None, 0
                self._n_fresh += 1
                return "accepted"
            if self._late_since_ns is None:
                self._late_since_ns = host_ns
            self._n_late += 1
            # Values read late over a stretch of host time say the reference is wrong; a
            # stall's backlog, however many values, is read in a burst spanning almost none
            late_for_ns = host_ns - self._late_since_ns
            if ((self._n_late > self._n_fresh and late_for_ns >= FRESH_S * 1e9)
                    or late_for_ns >= RESTART_S * 1e9):
                return self._restart(device, host_ns, accepted=1)
            return "accepted"
        if self.run is None or not self.plausible(device, host_ns, self.run):
            self.run, self._n_run = (device, host_ns), 0
        self._n_run += 1
        if self._n_run > self._n_accepted or host_ns - self.run[1] >= RESTART_S * 1e9:
            return self._restart(device, host_ns, accepted=self._n_run)
        return "rejected"

    def _restart(self, device: float, host_ns: int, *, accepted: int) -> Verdict:
        self.reset()
        self.reference, self._n_accepted, self._n_fresh = (device, host_ns), accepted, accepted
        return "restarted"


class Unwrapper:
    """Turn a wrapping ``bits``-bit counter into a monotonic integer.

    The wrap count is chosen so that the unwrapped value is closest to what the host clock
    predicts from the reference of `continuity`, the one its `ClockFit` judges the values by
    (`ClockFit.continuity`): a plain "it went backwards, so it wrapped" rule would shift every
    later value by a whole period after one corrupted reading. The unwrapper judges nothing
    itself. A value the fit rejects does not move the reference, so one half a period off (bit
    31 flipped) cannot make the wrap of the next good value a coin toss; and values that keep
    disagreeing with the reference are unwrapped against their own run, so that they can
    replace it.
    """

    def __init__(self, bits: int, continuity: Continuity) -> None:
        self.period = 1 << bits
        self.continuity = continuity
        self.units_per_ns = 1.0 / continuity.ns_per_unit

    def unwrap(self, raw: int, host_ns: int) -> int:
        if not 0 <= raw < self.period:
            raise ValueError(f"counter value {raw} outside 0..{self.period - 1}")
        c = self.continuity
        value = self._nearest(raw, host_ns, c.reference)
        if c.run is not None and not c.plausible(value, host_ns):
            value = self._nearest(raw, host_ns, c.run)
        return value

    def _nearest(self, raw: int, host_ns: int, reference: Pair | None) -> int:
        if reference is None:
            return raw
        last, last_host = reference
        predicted = last + (host_ns - last_host) * self.units_per_ns
        return raw + round((predicted - raw) / self.period) * self.period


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
        #: judges every pair; an `Unwrapper` of the same counter reads its reference
        self.continuity = Continuity(self.nominal)
        self.reset()

    def reset(self) -> None:
        """Forget everything: the device may have restarted its clock."""
        self.continuity.reset()
        self.n_pairs = 0
        self.n_probes_seen = 0
        self.n_rejected = 0
        self.n_restarts = 0
        self._forget()

    def _forget(self) -> None:
        self._d0: float | None = None  # device reference, keeps the floats small
        self._h0 = 0
        self._bins: deque[tuple[int, float, float]] = deque()  # (bin, x, y) minima, from d0/h0
        self._probes: deque[tuple[int, _Probe]] = deque()  # shortest-RTT probe per bin
        self._slope = self.nominal
        self._offset = 0.0  # host - h0 at device d0, on the envelope
        self._correction = 0.0  # envelope minus true line, from probes (ns)
        self._ready = False
        self._min_residual: float | None = None

    # -- input --------------------------------------------------------------------------

    def add(self, device: float, host_ns: int) -> Verdict:
        """A read pair: the device stamped `device` at or before host time `host_ns`.

        A pair that `Continuity` rejects changes nothing. When it restarts (the pairs before
        were the odd ones out), the line is fitted afresh from this pair on.
        """
        self.n_pairs += 1
        verdict = self.continuity.judge(device, host_ns)
        if verdict == "rejected":
            self.n_rejected += 1
            return verdict
        if verdict == "restarted":
            self.n_restarts += 1
            self._forget()
        if verdict == "accepted" and self.continuity.read_late:
            # a bin of backlog alone would have a minimum late by the stall and bend the fit
            return verdict
        self._insert(device, host_ns)
        return verdict

    def _insert(self, device: float, host_ns: int) -> None:
        if self._d0 is None:
            self._d0, self._h0 = float(device), int(host_ns)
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
            # Older than the newest bin (out of order, or a bad value that Continuity let
            # through): it may still lower the envelope of the bin it falls in, but it never
            # starts a bin.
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

    def add_probe(self, device: float, sent_ns: int, received_ns: int) -> Verdict:
        """A round trip: the device stamped `device` between `sent_ns` and `received_ns`.

        The receive time is also an ordinary read pair, so it is added, and judged, as one.
        """
        if received_ns < sent_ns:
            raise ValueError("a probe cannot be received before it was sent")
        verdict = self.add(device, received_ns)
        self.n_probes_seen += 1
        if verdict == "rejected":
            return verdict
        probe = _Probe(float(device), int(sent_ns), int(received_ns))
        index = math.floor((probe.device - self._d0) / self.bin_units)
        if self._probes and self._probes[-1][0] == index:
            if probe.rtt_ns < self._probes[-1][1].rtt_ns:
                self._probes[-1] = (index, probe)
        else:
            self._probes.append((index, probe))
        self._update_correction()
        return verdict

    # -- fitting ------------------------------------------------------------------------

    def refit(self) -> None:
        """Fit again now; `add` already does this whenever a bin completes."""
        self._refit()

    def _refit(self) -> None:
        # The newest bin has only just started: its minimum is not a minimum yet.
        bins = list(self._bins)[:-1]
        if len(bins) < self.min_bins:
            if self._ready:
                # A pause longer than the window emptied it: until new bins can be fitted, the
                # last fit (its slope carries the drift) maps better than the nominal rate
                # from a minimum taken long ago
                return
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

    def plausible(self, device: float, host_ns: int) -> bool:
        """Could the device have read `device` at `host_ns`? (See `Continuity`.)"""
        return self.continuity.plausible(device, host_ns)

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
                "rejected": self.n_rejected, "restarts": self.n_restarts,
                "bins": len(self._bins), "drift_ppm": self.drift_ppm,
                "correction_ns": self._correction}
